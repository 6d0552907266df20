"""How far deformation transfer is from additive, on the paper's face → head data.

    python scripts/validation/blendshape_additivity.py [--out DIR] [--data DIR]

Blendshape rigs add deltas: shape a + shape b = neutral + Δa + Δb. Deformation transfer is not
linear in the source vertices (the fourth vertex v4 = v1 + (v2−v1)×(v3−v1)/sqrt(|(v2−v1)×(v3−v1)|)
is not), so the transferred delta of a sum, DT(N + Δa + Δb) − N_t, differs from the sum of the
transferred deltas, (DT(N + Δa) − N_t) + (DT(N + Δb) − N_t). For every pair of the four face
expressions (01 anger, 03 fury, 04 grin, 05 laugh) this reports the difference's largest and RMS
vertex distance ÷ the head's bounding-box diagonal and its size relative to the summed deltas
(Frobenius norms), and the same for half an expression against half its transfer. It also reports
how far transferring the expressions as a set (neutral + deltas) lands from transferring them as
poses, and how many offsets a USD set stores at the default sparsity threshold.

The correspondence comes from the 40 markers (``deftransfer correspond`` with the defaults) and is
kept in ``DIR/work``. Needs the real data (``--data``, default the shared data folder beside the
checkout). Writes ``additivity.json`` and ``additivity.md`` to --out.
"""

from __future__ import annotations

import argparse
import itertools
import sys
from pathlib import Path

import numpy as np

from deftransfer.devtools import shared_data, write_report

EXPRESSIONS = ["face-01-anger", "face-03-fury", "face-04-grin", "face-05-laugh"]


def _gap(Y: np.ndarray, Z: np.ndarray, diag: float) -> dict:
    """Distance between two (n, 3) delta fields: max and RMS per vertex ÷ diag, and relative."""
    d = np.linalg.norm(Y - Z, axis=1)
    return {
        "max": float(d.max() / diag),
        "rms": float(np.sqrt((d**2).mean()) / diag),
        "relative": float(np.linalg.norm(Y - Z) / max(np.linalg.norm(Z), 1e-300)),
    }


def measure(data: Path, work: Path) -> dict:
    from deftransfer import geometry as geo
    from deftransfer.io import load_correspondence, read_poses
    from deftransfer.io.sequences import BlendshapeSet, write_blendshapes
    from deftransfer.options import CorrespondOptions
    from deftransfer.transfer import DeformationTransfer
    from deftransfer.workflows import correspond_files

    face, head = data / "sumner-face-poses-rescaled", data / "sumner-head-poses"
    corr_path = work / "face_head.npz"
    if not corr_path.is_file():
        correspond_files(
            face / "face-reference.obj",
            head / "head-reference.obj",
            corr_path,
            CorrespondOptions(markers=data / "markers" / "guyafeng" / "face_head_40.txt"),
        )
    c = load_correspondence(corr_path)
    E = read_poses([face / f"{e}.obj" for e in EXPRESSIONS], c.V_src, c.F_src)
    D = E - c.V_src
    dt = DeformationTransfer(c.V_src, c.F_src, c.V_tgt, c.F_tgt, c.pairs)
    diag = geo.bounding_box_diagonal(c.V_tgt)
    single = dt.transfer(c.V_src + D) - c.V_tgt
    as_poses = dt.transfer(E) - c.V_tgt
    pairs = list(itertools.combinations(range(len(EXPRESSIONS)), 2))
    summed = dt.transfer(np.stack([c.V_src + D[i] + D[j] for i, j in pairs])) - c.V_tgt
    half = dt.transfer(c.V_src + 0.5 * D) - c.V_tgt
    out = {
        "pairs": [
            {"a": EXPRESSIONS[i], "b": EXPRESSIONS[j], **_gap(s, single[i] + single[j], diag)}
            for (i, j), s in zip(pairs, summed)
        ],
        "half": [{"a": e, **_gap(h, 0.5 * s, diag)} for e, h, s in zip(EXPRESSIONS, half, single)],
        "set_vs_poses_max": float(np.linalg.norm(single - as_poses, axis=2).max() / diag),
        "n_target_vertices": int(c.V_tgt.shape[0]),
    }
    written = write_blendshapes(work / "head-set.usdc", BlendshapeSet(c.V_tgt, c.F_tgt, single, EXPRESSIONS))
    out["usd_offsets"] = dict(zip(EXPRESSIONS, written["n_offsets"]))
    out["usd_sparse_tol"] = written["sparse_tol"]
    # What larger thresholds would keep (the writer's rule: offsets longer than tol × diagonal).
    length = np.linalg.norm(single, axis=2) / geo.bounding_box_diagonal(c.V_tgt)
    out["offsets_kept_by_tol"] = {
        f"{t:g}": (length > t).sum(axis=1).tolist() for t in (1e-6, 1e-5, 1e-4, 1e-3)
    }
    return out


def table(r: dict) -> str:
    lines = [
        "| a + b | max ÷ diag | RMS ÷ diag | relative to DT(a) + DT(b) |",
        "|---|---|---|---|",
    ]
    lines += [
        f"| {p['a']} + {p['b']} | {p['max']:.2e} | {p['rms']:.2e} | {p['relative']:.2%} |" for p in r["pairs"]
    ]
    lines += ["", "| ½ a | max ÷ diag | RMS ÷ diag | relative to ½ DT(a) |", "|---|---|---|---|"]
    lines += [f"| ½ {h['a']} | {h['max']:.2e} | {h['rms']:.2e} | {h['relative']:.2%} |" for h in r["half"]]
    lines += [
        "",
        f"Set (neutral + deltas) against the same expressions as poses: largest difference "
        f"{r['set_vs_poses_max']:.1e} of the diagonal.",
        f"USD offsets stored at sparse_tol {r['usd_sparse_tol']:g} (of {r['n_target_vertices']} vertices): "
        + ", ".join(f"{k} {v}" for k, v in r["usd_offsets"].items()),
        "",
        "| --sparse-tol | offsets kept per shape (" + ", ".join(EXPRESSIONS) + ") |",
        "|---|---|",
    ]
    lines += [f"| {t} | {', '.join(map(str, v))} |" for t, v in r["offsets_kept_by_tol"].items()]
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, default=Path("out"))
    ap.add_argument(
        "--data", type=Path, help="the real data folder (default: shared/data beside the checkout)"
    )
    args = ap.parse_args(argv)
    args.data = args.data or shared_data() or Path("shared/data")
    if not (args.data / "sumner-face-poses-rescaled").is_dir():
        print(f"error: {args.data} has no sumner-face-poses-rescaled/ (pass --data)", file=sys.stderr)
        return 2
    (args.out / "work").mkdir(parents=True, exist_ok=True)
    r = measure(args.data, args.out / "work")
    md = table(r)
    print(md)
    write_report(args.out, "additivity", md, r)
    return 0


if __name__ == "__main__":
    sys.exit(main())
