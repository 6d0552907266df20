"""Automatic markers between characters that share a layout but not proportions: the horse onto itself
with its head and legs rescaled, on the same and on a coarser triangulation.

    python scripts/validation/validate_proportions.py [DATA_DIR] [--out DIR] [--only NAME,NAME] [--family body]
        [--smoke]

The targets are built from the horse (the bundled one, or ``DATA_DIR/sumner-horse-poses/``)
deterministically, by a smooth map of its rest pose: the legs (below the belly, 45 % of the height)
shortened or lengthened vertically by a factor, and the head grown or shrunk on its neck by another,
each blended in smoothly so that nothing folds
(:func:`reshape`). ``coarse`` copies are the same targets decimated to 40 % of the triangles
(:func:`deftransfer.preprocess.remesh`, quadric edge collapse).

``--family body``: a procedural human instead (``deftransfer.devtools.bodies``, no data read): the adult, its ten
poses by skinning, onto a child (0.62 of the height, the head a fifth of it), a baby (a third of the
height, the head a quarter of it, short limbs) and a big-headed adult (the development cases), and a
toddler, a teen and an infant (added afterwards as checks), each made by a smooth map of the adult.

Ground truth. On the same triangulation, the paper's transfer of horse-01..10 through the exact
identity correspondence (triangle i with triangle i): what the method gives with a perfect
correspondence. On a coarse copy, that result evaluated at the coarse vertices by their closest
points' barycentric coordinates on the fine target (:func:`deftransfer.devtools.carry`).

For each target: the proposal (``deftransfer.landmarks.correspond_auto``, no marker file, default
thresholds), the transfer of horse-01..10 through its correspondence, and against the truth the RMS
and max vertex distance (÷ the target's diagonal, after the best translation) and the moving-part
error (0 perfect, 1 = the target left at rest). Also the do-nothing baseline (the target at rest).
Writes ``validate_proportions.md`` and ``.json``. ``--smoke``: the first case (or ``--only``'s) and
poses 01, 02 (the test suite's run).

Data: Sumner & Popović, "Deformation Transfer for Triangle Meshes", SIGGRAPH 2004 (research use).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

from deftransfer import geometry as geo
from deftransfer.devtools import bodies as _bodies
from deftransfer.devtools import carry, closest_barycentrics, pose_scores, write_report
from deftransfer.errors import DeftransferError

#: name → (leg factor, head factor): a foal's short legs and large head, a child's milder ones, a
#: cartoon's big head, and long legs with a small head (the other way round).
CASES = {
    "child": (0.75, 1.3),
    "baby": (0.5, 1.7),
    "stylised": (1.0, 2.0),
    "lanky": (1.35, 0.8),
}
#: Share of the triangles kept in the coarse copies.
COARSE = 0.4


def _smoothstep(x: np.ndarray) -> np.ndarray:
    """0 below 0, 1 above 1, ``3x² − 2x³`` between (C¹)."""
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


def reshape(V: np.ndarray, F: np.ndarray, legs: float, head: float) -> np.ndarray:
    """The horse's rest pose with its legs and head rescaled smoothly (Y up, head towards +Z).

    Legs: heights below the belly ``y_b = y_min + 0.45 H`` (H the height) are mapped by
    ``g(y) = y_b − ∫_y^{y_b} g'``, ``g' = k + (1 − k) S((y − y_b)/b + 1)``, S a smooth step and
    b = 0.1 H: a factor k far below the belly, 1 above it, C¹ in between; the feet are put back on
    the ground. Head: grown (or shrunk) on its neck, ``v' = p + (v − p)(1 + (k − 1) w)`` with
    ``w = S(s / (0.1 d))``, s = (v − p)·a the distance along the neck axis a (from the centroid to
    the head's centre c, the centroid of the top-front tenth of the box), p = c − 0.12 d a the base of
    the head and d the diagonal: the body untouched, the head scaled by k, the neck tapering between;
    along a, ds'/ds = 1 + (k − 1)(w + s w') > 0 for the factors used here, so nothing folds.
    """
    V = np.array(V, dtype=np.float64)
    lo, hi = V.min(axis=0), V.max(axis=0)
    H = hi[1] - lo[1]
    y_b, b = lo[1] + 0.45 * H, 0.1 * H
    grid = np.linspace(lo[1] - 0.01 * H, y_b, 2001)
    slope = legs + (1.0 - legs) * _smoothstep((grid - y_b) / b + 1.0)
    # g(y) = y_b − ∫_y^{y_b} g'(u) du, by the trapezoid rule on the grid
    cum = np.r_[0.0, np.cumsum(0.5 * (slope[1:] + slope[:-1]) * np.diff(grid))]
    g = y_b - (cum[-1] - cum)
    below = V[:, 1] < y_b
    V[below, 1] = np.interp(V[below, 1], grid, g)
    V[:, 1] += lo[1] - V[:, 1].min()
    diag = float(np.linalg.norm(hi - lo))
    top_front = (V[:, 2] > lo[2] + 0.9 * (hi[2] - lo[2])) | (
        (V[:, 1] > V[:, 1].max() - 0.1 * H) & (V[:, 2] > lo[2] + 0.75 * (hi[2] - lo[2]))
    )
    c = V[top_front].mean(axis=0)
    a = (c - V.mean(axis=0)) / np.linalg.norm(c - V.mean(axis=0))
    p = c - 0.12 * diag * a
    w = _smoothstep(((V - p) @ a) / (0.1 * diag))
    return p + (V - p) * (1.0 + (head - 1.0) * w)[:, None]


def _horse(data: Path | None):
    """Horse rest mesh and poses 01..10: from ``DATA_DIR`` if given, else the bundled copy."""
    if data is None:
        from deftransfer import datasets

        h = datasets.load_horse()
        return np.array(h.V), np.array(h.F), np.array(h.poses)
    from deftransfer.io import read_mesh, read_poses

    d = data / "sumner-horse-poses"
    V, F = read_mesh(d / "horse-reference.obj")
    X = read_poses([d / f"horse-{i:02d}.obj" for i in range(1, 11)], V, F)
    return V, F, X


def _body():
    """The procedural adult's rest mesh and its ten poses (``deftransfer.devtools.bodies``)."""
    V, F = _bodies.adult()
    return V, F, _bodies.poses(V)


def targets(V, F, X, names, make=None):
    """Each target: (name, V_t, F_t, truth poses) on the same and on the coarse triangulation;
    ``make(name)`` the target's rest vertices (default: the reshaped horse of ``CASES``)."""
    from deftransfer.preprocess import remesh
    from deftransfer.transfer import DeformationTransfer

    identity = np.c_[np.arange(len(F)), np.arange(len(F))]
    for name in names:
        Vt = reshape(V, F, *CASES[name]) if make is None else make(name)
        G = DeformationTransfer(V, F, Vt, F, identity).transfer(X)
        yield name, Vt, F, G
        area = 0.5 * geo.double_areas(Vt, F).sum()
        edge = np.sqrt(area / (np.sqrt(3) / 4 * COARSE * len(F))) / geo.bounding_box_diagonal(Vt)
        r = remesh(Vt, F, edge_length=float(edge), method="decimate")
        face, bary = closest_barycentrics(Vt, F, r.V)
        yield f"{name}, coarse", r.V, r.F, carry(G, F, face, bary)


def run(V, F, X, names, make=None) -> list[dict]:
    from deftransfer.landmarks import correspond_auto
    from deftransfer.transfer import DeformationTransfer

    rows = []
    for name, Vt, Ft, G in targets(V, F, X, names, make):
        t = time.perf_counter()
        row = {"target": name, "vertices": int(len(Vt)), "triangles": int(len(Ft))}
        rest = np.broadcast_to(Vt, G.shape)
        row["baseline_moving"] = float(np.mean(geo.moving_part_error(rest, G, Vt)))
        try:
            auto = correspond_auto(V, F, Vt, Ft)
        except DeftransferError as exc:
            rows.append({**row, "accepted": False, "reason": str(exc)})
            print(_row(rows[-1]), flush=True)
            continue
        p = auto.proposal
        Y = DeformationTransfer(V, F, Vt, Ft, auto.pairs).transfer(X)
        rows.append(
            {
                **row,
                "accepted": True,
                "n_markers": int(len(p.markers)),
                "confidence_median": float(np.median(p.confidence)),
                "residual": p.alignment.residual,
                "ambiguity": p.alignment.ambiguity,
                "part": p.part,
                **pose_scores(Y, G, Vt),
                "time_s": time.perf_counter() - t,
            }
        )
        print(_row(rows[-1]), flush=True)
    return rows


def _row(r: dict) -> str:
    if not r["accepted"]:
        return f"| {r['target']} | {r['vertices']} / {r['triangles']} | refused: {r['reason']} | | | | | | {r['baseline_moving']:.3f} |"
    return (
        f"| {r['target']} | {r['vertices']} / {r['triangles']} | {r['n_markers']} | {r['confidence_median']:.2f} | "
        f"{r['residual']:.4f} / {r['ambiguity']:.2f} | {r['mean_rms']:.4f} | {r['mean_max']:.4f} | "
        f"{r['mean_moving']:.3f} | {r['baseline_moving']:.3f} |"
    )


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("data_dir", type=Path, nargs="?", help="default: the bundled horse")
    ap.add_argument("--out", type=Path, default=Path("out"))
    ap.add_argument("--only", help="comma-separated case names (default: all)")
    ap.add_argument("--family", choices=("horse", "body"), default="horse", help="default: horse")
    ap.add_argument("--smoke", action="store_true", help="the first case, two poses: does it run")
    args = ap.parse_args(argv)
    cases = CASES if args.family == "horse" else _bodies.SHAPES
    if args.smoke:
        args.only = args.only or next(iter(cases))
    names = tuple(cases) if not args.only else tuple(n.strip() for n in args.only.split(","))
    unknown = [n for n in names if n not in cases]
    if unknown:
        print(f"error: --only: unknown case {unknown[0]!r} (known: {', '.join(cases)})", file=sys.stderr)
        return 2
    head = [
        "# Automatic markers between unlike proportions (scripts/validation/validate_proportions.py)",
        "",
        "The horse's poses 01..10 onto rescaled copies of it, no marker file; against the transfer through "
        "the exact correspondence. Means over the ten poses; do-nothing = the target at rest.",
        "",
        "| target (legs, head) | vertices / triangles | pairs | confidence | residual / ambiguity | RMS | max "
        "| moving | do-nothing moving |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    make = None
    try:
        V, F, X = _horse(args.data_dir) if args.family == "horse" else _body()
        X = X[:2] if args.smoke else X
    except DeftransferError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if args.family == "body":
        head[2] = (
            "The procedural adult's ten poses onto its reshaped copies"
            + head[2][head[2].index(", no marker") :]
        )

        def make(name):
            return _bodies.reshape(V, _bodies.SHAPES[name])

    print("\n".join(head), flush=True)
    rows = run(V, F, X, names, make)
    acc = [r for r in rows if r["accepted"]]
    summary = []
    for label, sel in (
        ("same triangulation", [r for r in acc if "coarse" not in r["target"]]),
        ("coarse", [r for r in acc if "coarse" in r["target"]]),
    ):
        if sel:
            summary.append(
                f"{label}: {len(sel)} accepted, mean moving-part error {np.mean([r['mean_moving'] for r in sel]):.3f}, "
                f"mean RMS {np.mean([r['mean_rms'] for r in sel]):.4f}, mean max {np.mean([r['mean_max'] for r in sel]):.4f}"
            )
    summary.append(f"{len(rows) - len(acc)} of {len(rows)} targets refused")
    print("\n".join([""] + summary))
    text = "\n".join(head + [_row(r) for r in rows] + [""] + summary) + "\n"
    stem = "validate_proportions" + ("" if args.family == "horse" else "_body")
    write_report(args.out, stem, text, {"cases": cases, "coarse": COARSE, "rows": rows})
    return 0


if __name__ == "__main__":
    sys.exit(main())
