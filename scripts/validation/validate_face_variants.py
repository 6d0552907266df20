"""Automatic markers on copies of the face made to differ from the one the method was developed on.

    python scripts/validation/validate_face_variants.py DATA_DIR [--out DIR] [--only NAME,NAME] [--smoke]

The partial-to-whole proposal (:func:`deftransfer.landmarks.correspond_auto`) was developed on the
paper's face mask onto its head (``scripts/validation/validate_faces.py --auto``). Each variant here is built
from that face deterministically, the proposal and the correspondence are run on it with no marker
file, its expressions are transferred onto the head and compared with the paper's heads (RMS, max and
moving-part error as in ``validate_faces.py``):

* ``as given``: the face itself;
* ``moved``: rotated (a fixed random rotation), scaled by 3.7 and translated; the triangle pairs refer
  to the same triangles, so the face's own expressions are transferred through them;
* ``reversed``: every triangle's orientation reversed (normals pointing the other way);
* ``laughing``: the proposal and the correspondence on the face's own laugh (face-05, mouth wide
  open) instead of its rest shape; the triangle pairs refer to the same triangles, so the four
  expressions are transferred from the rest shape through them (no hand-marker baseline here: the
  correspondence from the 40 markers on the laughing face ran out of memory, above 18 GB, in its
  triangle matching);
* ``decimated``: quadric edge collapse to about half the triangles
  (:func:`deftransfer.preprocess.remesh`, ``method="decimate"``), and ``remeshed``: isotropic
  remeshing at 0.8 % of the diagonal (a new, coarser triangulation); the expressions are carried onto
  the new vertices by their closest points' barycentric coordinates on the rest face
  (:func:`deftransfer.devtools.carry`);
* the same variant with the 40 hand markers moved to its nearest vertices gives the level the variant
  itself allows (a decimated face's expressions are coarser; a cropped face moves less of the head);
* ``cropped tight``: only the vertices within 80 % of the mask's radius of its centre, in its
  principal plane (the forehead, the cheeks' edges and the chin's tip cut away); ``cropped on one
  side``: the quarter of the mask beyond 50 % of its half-width on one side cut away (no longer
  symmetric).

Writes ``validate_face_variants.md`` and ``.json``. Data: Sumner & Popović, "Deformation Transfer for
Triangle Meshes", SIGGRAPH 2004 (research use).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

from deftransfer import geometry as geo
from deftransfer.devtools import carry, closest_barycentrics, load_faces, pose_scores, write_report
from deftransfer.errors import DeftransferError
from deftransfer.landmarks import correspond_auto
from deftransfer.transfer import DeformationTransfer

VARIANTS = (
    "as given",
    "moved",
    "reversed",
    "laughing",
    "decimated",
    "remeshed",
    "cropped tight",
    "cropped on one side",
)


def _rotation(seed: int) -> np.ndarray:
    q = np.random.default_rng(seed).normal(size=4)
    a, b, c, d = q / np.linalg.norm(q)
    return np.array(
        [
            [a * a + b * b - c * c - d * d, 2 * (b * c - a * d), 2 * (b * d + a * c)],
            [2 * (b * c + a * d), a * a - b * b + c * c - d * d, 2 * (c * d - a * b)],
            [2 * (b * d - a * c), 2 * (c * d + a * b), a * a - b * b - c * c + d * d],
        ]
    )


def _keep(V, F, X, mask):
    """The sub-mesh of the vertices in ``mask`` (triangles with all three in it; its largest piece)."""
    Fk = F[np.all(mask[F], axis=1)]
    _, lab = geo.face_components(Fk, len(V))
    lab = lab[Fk[:, 0]]
    Fk = Fk[lab == np.argmax(np.bincount(lab))]
    used = np.unique(Fk)
    new = np.full(len(V), -1, np.int64)
    new[used] = np.arange(len(used))
    return V[used], new[Fk], X[:, used]


def _principal(V):
    mu = V.mean(axis=0)
    _, _, Wt = np.linalg.svd(V - mu, full_matrices=False)
    return (V - mu) @ Wt.T


def variant(name: str, V, F, X):
    """(V_correspond, F, V_transfer, X_transfer) of one variant: the mesh proposed and corresponded on,
    and the rest mesh and expressions transferred through its triangle pairs."""
    if name == "as given":
        return V, F, V, X
    if name == "moved":
        return 3.7 * V @ _rotation(11).T + np.array([2.0, -1.0, 0.5]), F, V, X
    if name == "reversed":
        Fr = F[:, [0, 2, 1]]
        return V, Fr, V, X
    if name == "laughing":  # another shape of the face: its laugh (mouth open), same triangles
        return X[-1], F, V, X
    if name in ("decimated", "remeshed"):
        from deftransfer.preprocess import remesh

        if name == "decimated":  # half the triangles: the edge of an equilateral mesh of that many
            area = 0.5 * geo.double_areas(V, F).sum()
            edge = np.sqrt(area / (np.sqrt(3) / 4 * len(F) / 2)) / geo.bounding_box_diagonal(V)
            r = remesh(V, F, edge_length=float(edge), method="decimate")
        else:
            r = remesh(V, F, edge_length=0.008, method="isotropic")
        face, bary = closest_barycentrics(V, F, r.V)
        return r.V, r.F, r.V, carry(X, F, face, bary)
    Y = _principal(V)
    if name == "cropped tight":
        rad = np.linalg.norm(Y[:, :2], axis=1)
        Vk, Fk, Xk = _keep(V, F, X, rad <= 0.8 * rad.max())
    else:  # cropped on one side
        Vk, Fk, Xk = _keep(V, F, X, Y[:, 0] <= 0.5 * Y[:, 0].max())
    return Vk, Fk, Vk, Xk


def _hand_baseline(V_s, Vc, Fc, Vx, Xx, V_t, F_t, M, G, name) -> dict:
    """The same variant corresponded with the 40 hand markers, each moved to the variant's vertex
    nearest its face vertex (dropped where the crop took it away): the level the variant itself allows."""
    from scipy.spatial import cKDTree

    from deftransfer.correspondence import compute_correspondence

    d, j = cKDTree(Vx).query(V_s[M[:, 0]])
    keep = d <= 0.01 * geo.bounding_box_diagonal(V_s)
    res = compute_correspondence(Vc, Fc, V_t, F_t, np.c_[j[keep], M[keep, 1]])
    Y = DeformationTransfer(Vx, Fc, V_t, F_t, res.pairs).transfer(Xx)
    means = {k: v for k, v in pose_scores(Y, G, V_t).items() if k.startswith("mean_")}
    return {"hand_markers": int(keep.sum()), **{f"hand_{k}": v for k, v in means.items()}}


def run(d: Path, names) -> list[dict]:
    f = load_faces(d)
    V_s, F_s, V_t, F_t, X, G, M = f.V_src, f.F_src, f.V_tgt, f.F_tgt, f.poses_src, f.poses_tgt, f.markers
    rows = []
    for name in names:
        Vc, Fc, Vx, Xx = variant(name, V_s, F_s, X)
        t = time.perf_counter()
        row = {"variant": name, "vertices": int(len(Vc)), "triangles": int(len(Fc))}
        if name != "laughing":  # see the module's docstring
            row.update(_hand_baseline(V_s, Vc, Fc, Vx, Xx, V_t, F_t, M, G, name))
        try:
            auto = correspond_auto(Vc, Fc, V_t, F_t)
        except DeftransferError as exc:
            rows.append({**row, "reliable": False, "reason": str(exc)})
            print(_row(rows[-1]), flush=True)
            continue
        p = auto.proposal
        Y = DeformationTransfer(Vx, Fc, V_t, F_t, auto.pairs).transfer(Xx)
        rows.append(
            {
                **row,
                "reliable": p.reliable,
                "reason": p.reason,
                "part": p.part,
                "n_markers": int(len(p.markers)),
                "confidence_median": float(np.median(p.confidence)),
                "residual": p.alignment.residual,
                "ambiguity": p.alignment.ambiguity,
                **pose_scores(Y, G, V_t),
                "time_s": time.perf_counter() - t,
            }
        )
        print(_row(rows[-1]), flush=True)
    return rows


def _row(r: dict) -> str:
    hand = "not run"
    if "hand_mean_rms" in r:
        hand = f"{r['hand_mean_rms']:.4f} / {r['hand_mean_max']:.4f} / {r['hand_mean_moving']:.3f}"
    if "mean_rms" not in r:
        return f"| {r['variant']} | {r['vertices']} / {r['triangles']} | refused: {r['reason']} | | | | | | | {hand} |"
    return (
        f"| {r['variant']} | {r['vertices']} / {r['triangles']} | {r['part']} | {r['n_markers']} | "
        f"{r['confidence_median']:.2f} | {r['residual']:.4f} / {r['ambiguity']:.2f} | {r['mean_rms']:.4f} | "
        f"{r['mean_max']:.4f} | {r['mean_moving']:.3f} | {hand} |"
    )


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("data_dir", type=Path)
    ap.add_argument("--out", type=Path, default=Path("out"))
    ap.add_argument("--only", help="comma-separated variant names (default: all)")
    ap.add_argument("--smoke", action="store_true", help="the first variant only: does it run")
    args = ap.parse_args(argv)
    if args.smoke:
        args.only = args.only or VARIANTS[0]
    names = VARIANTS if not args.only else tuple(n.strip() for n in args.only.split(","))
    unknown = [n for n in names if n not in VARIANTS]
    if unknown:
        print(
            f"error: --only: unknown variant {unknown[0]!r} (known: {', '.join(VARIANTS)})", file=sys.stderr
        )
        return 2
    head = [
        "# Automatic markers on variants of the face (scripts/validation/validate_face_variants.py)",
        "",
        "Each variant's expressions onto the paper's head, no marker file; means over the four expressions. "
        "Last column: the same variant with the 40 hand markers (guyafeng/face_head_40.txt) moved to its "
        "nearest vertices, RMS / max / moving.",
        "",
        "| variant | vertices / triangles | part | pairs | confidence | residual / ambiguity | RMS | max | moving "
        "| hand markers |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    print("\n".join(head), flush=True)
    try:
        rows = run(args.data_dir, names)
    except DeftransferError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    text = "\n".join(head + [_row(r) for r in rows]) + "\n"
    write_report(args.out, "validate_face_variants", text, rows)
    return 0


if __name__ == "__main__":
    sys.exit(main())
