"""Captured poses with spikes: horse-01..10 with vertices thrown out of the surface, onto the camel.

    python scripts/validation/validate_spikes.py [DATA_DIR] [--out DIR] [--spikes 8] [--amount 0.1] [--seed 0]
        [--smoke]

DATA_DIR holds the paper's horse and camel (``sumner-horse-poses/``, ``sumner-camel-poses/``) and
``markers/Golevka/horse_camel.cons`` (without it, the bundled copy of the same; ``--smoke``: two
poses and a short correspondence schedule, the test suite's run). The markers give the correspondence (default settings); each of
horse-01..10 gets ``--spikes`` random vertices pushed out by ``--amount`` of the bounding-box diagonal
(seeded), along ± the vertex normal and, in a second set, in a random direction; both sets and the
clean poses are transferred (default settings, then without the robust check) and compared with the
paper's camel-01..10: mean RMS and mean max vertex distance ÷ the diagonal after removing the best
translation (:func:`geometry.pose_errors`), and the largest distance from the clean pose's camel.
Writes ``validate_spikes.md`` and ``validate_spikes.json`` (atomically).

Data: Sumner & Popović, "Deformation Transfer for Triangle Meshes", SIGGRAPH 2004 (research use).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from deftransfer import geometry as geo
from deftransfer.correspondence import CorrespondenceParams, compute_correspondence
from deftransfer.devtools import load_horse_camel, write_report
from deftransfer.errors import DeftransferError
from deftransfer.transfer import DeformationTransfer


def spiked(X: np.ndarray, F: np.ndarray, rng, k: int, amount: float, along_normal: bool) -> np.ndarray:
    """X (n, 3) with k random vertices pushed out by ``amount`` of its diagonal."""
    idx = rng.choice(len(X), k, replace=False)
    if along_normal:
        d = geo.vertex_normals(X, F)[idx] * rng.choice([-1.0, 1.0], size=(k, 1))
    else:
        d = rng.normal(size=(k, 3))
    out = X.copy()
    out[idx] += amount * geo.bounding_box_diagonal(X) * d / np.linalg.norm(d, axis=1, keepdims=True)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("data_dir", type=Path, nargs="?", help="default: the bundled horse and camel")
    ap.add_argument("--out", type=Path, default=Path("out"))
    ap.add_argument("--smoke", action="store_true", help="two poses, a short schedule: does it run")
    ap.add_argument("--spikes", type=int, default=8, help="spiked vertices per pose (8)")
    ap.add_argument("--amount", type=float, default=0.1, help="how far, ÷ the diagonal (0.1)")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    try:
        hc = load_horse_camel(args.data_dir)
    except (DeftransferError, OSError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    V_s, F_s, V_t, F_t, X, G, M = (
        hc.V_src,
        hc.F_src,
        hc.V_tgt,
        hc.F_tgt,
        hc.poses_src,
        hc.poses_tgt,
        hc.markers,
    )
    params = None
    if args.smoke:
        X, G, params = X[:2], G[:2], CorrespondenceParams(w_C=(1.0, 1000.0), resolves=1)
    pairs = compute_correspondence(V_s, F_s, V_t, F_t, M, params).pairs
    rng = np.random.default_rng(args.seed)
    sets = {
        "clean": X,
        "spikes along the normal": np.stack([spiked(x, F_s, rng, args.spikes, args.amount, True) for x in X]),
        "spikes in random directions": np.stack(
            [spiked(x, F_s, rng, args.spikes, args.amount, False) for x in X]
        ),
    }
    diag = geo.bounding_box_diagonal(V_t)
    rows, doc = [], {"spikes": args.spikes, "amount": args.amount, "seed": args.seed, "sets": {}}
    for robust in (True, False):
        solver = DeformationTransfer(V_s, F_s, V_t, F_t, pairs, robust=robust)
        clean = solver.transfer(X)
        for name, P in sets.items():
            Y = solver.transfer(P)
            rms, mx = geo.pose_errors(Y, G)
            off = float(np.linalg.norm(Y - clean, axis=2).max() / diag)
            rep = int(solver.last_replaced.sum())
            key = f"{name}{'' if robust else ' (no robust check)'}"
            doc["sets"][key] = {
                "mean_rms": float(rms.mean()),
                "mean_max": float(mx.mean()),
                "max_from_clean": off,
                "replaced": rep,
            }
            rows.append(f"| {key} | {rms.mean():.4f} | {mx.mean():.4f} | {off:.4f} | {rep} |")
    text = "\n".join(
        [
            "# Spiked horse poses onto the camel",
            "",
            f"horse-01..{len(X):02d}, {args.spikes} vertices each pushed out by {args.amount:g} of the diagonal (seed "
            f"{args.seed}); against the paper's camel-01..10, ÷ the diagonal. Data: Sumner & Popović 2004.",
            "",
            "| poses | mean RMS | mean max | largest distance from the clean pose's camel | gradients replaced |",
            "|---|---|---|---|---|",
            *rows,
            "",
        ]
    )
    write_report(args.out, "validate_spikes", text, doc)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
