"""``deftransfer demo``: the bundled horse gallop transferred onto the camel, from ``assets/``."""

from __future__ import annotations

import os
import time
from pathlib import Path

from .. import geometry as geo
from ..errors import InputError
from ..io._atomic import check_destination
from ..transfer import DeformationTransfer
from .common import Log, quiet

#: The bundled marker file the demo uses.
DEMO_MARKERS = "Golevka/horse_camel.cons"


def _demo_correspondence(out: Path, say: Log):
    """The demo's first step: markers → correspondence, stored as ``out/horse_camel.npz``."""
    from .. import datasets
    from ..correspondence import compute_correspondence
    from ..io import save_correspondence
    from ..markers import read_markers

    horse, camel = datasets.load_horse(), datasets.load_camel()
    markers = read_markers(
        datasets.marker_path(DEMO_MARKERS), n_source=horse.V.shape[0], n_target=camel.V.shape[0]
    )
    say(
        f"horse {horse.V.shape[0]} v / {horse.F.shape[0]} f → camel {camel.V.shape[0]} v / {camel.F.shape[0]} f, "
        f"{markers.shape[0]} markers ({DEMO_MARKERS})"
    )
    res = compute_correspondence(
        horse.V,
        horse.F,
        camel.V,
        camel.F,
        markers,
        progress=lambda s: (
            say(
                f"  correspondence level {s.level} (w_C={s.w_C:g}) solve {s.resolve + 1}: "
                f"valid closest points {100 * s.valid_fraction:.1f}%"
            )
            if s.resolve == 0
            else None
        ),
    )
    say(
        f"correspondence: {res.pairs.shape[0]} triangle pairs in {res.time_s:.2f} s; coverage "
        f"{100 * res.coverage_source:.1f}% horse, {100 * res.coverage_target:.1f}% camel"
    )
    save_correspondence(
        out / "horse_camel.npz",
        horse.V,
        horse.F,
        camel.V,
        camel.F,
        res.pairs,
        {"method": "markers", "markers_file": DEMO_MARKERS, **res.stats()["params"]},
    )
    return horse, camel, res


#: What the demo writes into ``OUT/data`` for the command-line examples (the README's).
DATA_FILES = (
    "horse.obj",
    "camel.obj",
    "horse_camel.cons",
    "gallop.npz",
    *(f"poses/horse-{i:02d}.obj" for i in range(1, 11)),
)


def _check_demo_outputs(out: Path) -> None:
    """The demo's folders and files, checked by the output policy before any work."""
    for folder in (out, out / "camel-gallop", out / "data", out / "data" / "poses"):
        if os.path.lexists(folder) and not folder.is_dir():
            raise InputError(f"output folder {folder} exists and is not a folder")
    names = [
        "horse_camel.npz",
        "summary.json",
        *(f"camel-gallop/camel-gallop-{i:02d}.obj" for i in range(1, 49)),
        *(f"data/{n}" for n in DATA_FILES),
    ]
    for name in names:
        check_destination(out / name)


def _write_data(out: Path, horse, camel) -> None:
    """The bundled data as files, in ``out/data``: the two rest meshes, the markers, horse-01..10 and
    the 48-frame gallop as one sequence."""
    from .. import datasets
    from ..io import atomic_write, write_mesh, write_sequence

    d = out / "data"
    (d / "poses").mkdir(parents=True, exist_ok=True)
    write_mesh(d / "horse.obj", horse.V, horse.F)
    write_mesh(d / "camel.obj", camel.V, camel.F)
    with atomic_write(d / "horse_camel.cons", "wb") as fh:
        fh.write(datasets.marker_path(DEMO_MARKERS).read_bytes())
    for i, X in enumerate(horse.poses, start=1):
        write_mesh(d / "poses" / f"horse-{i:02d}.obj", X, horse.F)
    names = [f"horse-gallop-{i:02d}" for i in range(1, 49)]
    write_sequence(
        d / "gallop.npz", horse.gallop, horse.F, names, fps=24.0, meta={"source": "the bundled horse gallop"}
    )


def run_demo(out_dir: str | os.PathLike, log: Log | None = None) -> dict:
    """``deftransfer demo``: markers → correspondence → the horse gallop on the camel, from ``assets/``.

    Writes ``out_dir/horse_camel.npz`` (the correspondence), ``out_dir/camel-gallop/*.obj`` (the 48
    transferred frames), ``out_dir/summary.json`` (horse-01..10 transferred against the paper's
    own camel-01..10, ÷ the bounding-box diagonal) and ``out_dir/data/`` (:data:`DATA_FILES`: the
    bundled meshes, markers and poses as files, for the command-line examples). The data are Sumner &
    Popović 2004's (research use; cite the paper).

    Parameters
    ----------
    out_dir : path
        Output folder (created if missing).
    log : callable, optional
        Receives progress lines.

    Returns
    -------
    dict
        The summary written to ``summary.json``.
    """
    from ..io import write_json, write_mesh

    say = log or quiet
    out = Path(out_dir)
    _check_demo_outputs(out)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InputError(f"cannot create output folder {out}: {exc.strerror or exc}") from None
    horse, camel, res = _demo_correspondence(out, say)
    dt = DeformationTransfer(horse.V, horse.F, camel.V, camel.F, res.pairs)
    say(
        f"transfer: factored {dt.report.n_unknowns} unknowns ({dt.report.backend}, {dt.report.kernels} kernels) "
        f"in {dt.report.factor_s:.3f} s"
    )
    t = time.perf_counter()
    gallop = dt.transfer(horse.gallop)
    per_pose = (time.perf_counter() - t) / gallop.shape[0]
    gdir = out / "camel-gallop"
    gdir.mkdir(exist_ok=True)
    for i, V in enumerate(gallop, start=1):
        write_mesh(gdir / f"camel-gallop-{i:02d}.obj", V, camel.F)
    say(
        f"gallop: {gallop.shape[0]} frames in one batch, {1000 * per_pose:.2f} ms per pose (the first batch "
        f"of a new solver; the benchmarks time the steady state); wrote {gdir}/"
    )
    rms, mx = geo.pose_errors(dt.transfer(horse.poses), camel.poses)
    say(
        f"against the paper's camel-01..10: mean RMS {rms.mean():.4f}, mean max {mx.mean():.4f} (÷ bounding-box diagonal)"
    )
    summary = {
        "correspondence_s": res.time_s,
        "n_pairs": int(res.pairs.shape[0]),
        "factor_s": dt.report.factor_s,
        "per_pose_s": per_pose,
        "backend": dt.report.backend,
        "kernels": dt.report.kernels,
        "rms_per_frame": rms.tolist(),
        "max_per_frame": mx.tolist(),
        "mean_rms": float(rms.mean()),
        "mean_max": float(mx.mean()),
    }
    write_json(out / "summary.json", summary)
    _write_data(out, horse, camel)
    say(
        f"results in {out}/ (correspondence horse_camel.npz, camel-gallop/*.obj, summary.json); the bundled "
        f"horse, camel, markers and poses as files for the command-line examples in {out / 'data'}/"
    )
    return summary
