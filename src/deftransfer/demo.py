"""The bundled example end to end: markers → correspondence → the horse gallop on the camel.

Uses only the data in ``assets/`` (Sumner & Popović 2004's horse and camel, research use; cite the
paper). Writes the correspondence, the 48 transferred gallop frames, and a comparison of
horse-01..10 transferred against the paper's own camel-01..10.
"""

from __future__ import annotations

import time
from pathlib import Path

from . import datasets
from . import geometry as geo
from .correspondence import compute_correspondence
from .io import save_correspondence, write_json, write_mesh
from .markers import read_markers
from .transfer import DeformationTransfer

MARKERS = "Golevka/horse_camel.cons"


def run_demo(out_dir, log=None) -> dict:
    """Run the demo; return its summary (also written to ``out_dir/summary.json``).

    Parameters
    ----------
    out_dir : path
        Output folder (created if missing).
    log : callable, optional
        Receives progress lines.
    """
    say = log or (lambda _m: None)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    horse, camel = datasets.load_horse(), datasets.load_camel()
    markers = read_markers(
        datasets.marker_path(MARKERS), n_source=horse.V.shape[0], n_target=camel.V.shape[0]
    )
    say(
        f"horse {horse.V.shape[0]} v / {horse.F.shape[0]} f → camel {camel.V.shape[0]} v / {camel.F.shape[0]} f, "
        f"{markers.shape[0]} markers ({MARKERS})"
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
    corr_path = out / "horse_camel.npz"
    save_correspondence(
        corr_path,
        horse.V,
        horse.F,
        camel.V,
        camel.F,
        res.pairs,
        {"method": "markers", "markers_file": MARKERS, **res.stats()["params"]},
    )
    dt = DeformationTransfer(horse.V, horse.F, camel.V, camel.F, res.pairs)
    say(
        f"transfer: factored {dt.report.n_unknowns} unknowns ({dt.report.backend}) in {dt.report.factor_s:.3f} s"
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
        f"of a new solver; scripts/bench_transfer.py times the steady state); wrote {gdir}/"
    )
    poses = dt.transfer(horse.poses)
    rms, mx = geo.pose_errors(poses, camel.poses)
    say(
        f"against the paper's camel-01..10: mean RMS {rms.mean():.4f}, mean max {mx.mean():.4f} "
        f"(÷ bounding-box diagonal)"
    )
    summary = {
        "correspondence_s": res.time_s,
        "n_pairs": int(res.pairs.shape[0]),
        "factor_s": dt.report.factor_s,
        "per_pose_s": per_pose,
        "backend": dt.report.backend,
        "rms_per_frame": rms.tolist(),
        "max_per_frame": mx.tolist(),
        "mean_rms": float(rms.mean()),
        "mean_max": float(mx.mean()),
    }
    write_json(out / "summary.json", summary)
    say(f"results in {out}/ (correspondence horse_camel.npz, camel-gallop/*.obj, summary.json)")
    return summary
