"""Face → head: each captured expression, the paper's head and ours, coloured by the error.

    python scripts/figures/fig_faces.py --data DIR --out DIR [--view X,Y,Z] [--head-view X,Y,Z] [--smoke]

Two correspondences (default parameters): from the 40 markers ``guyafeng/face_head_40.txt``, and
from no marker file at all (:func:`deftransfer.landmarks.correspond_auto`, the face found to be a part
of the head); the four expressions (anger, fury, grin, laugh) are transferred through each with
default settings. Per row: the source expression, the paper's own head (ground truth) and ours with
each correspondence, coloured by the per-vertex distance to the paper's head after the best
translation ÷ its bounding-box diagonal (one colour scale for all, with a colour bar). Rendered
headless (polyscope, EGL), composed with matplotlib. Writes ``fig_faces.png``.

Data (``DIR``: ``sumner-face-poses-rescaled/``, ``sumner-head-poses/``, ``markers/``): Sumner & Popović,
"Deformation Transfer for Triangle Meshes", SIGGRAPH 2004 (research use; cite the paper).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from deftransfer.devtools import EXPRESSIONS, load_faces
from deftransfer.devtools import figures as fig


def _axis(text: str) -> tuple[float, float, float]:
    v = tuple(float(x) for x in text.split(","))
    if len(v) != 3 or not any(v):
        raise argparse.ArgumentTypeError(f"expected X,Y,Z (not all zero), got {text!r}")
    return v


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", type=Path, required=True, help="folder with the face and head data")
    ap.add_argument("--out", type=Path, default=Path("out"))
    ap.add_argument("--view", type=_axis, default=(0.0, 0.0, 1.0), help="face view direction (default 0,0,1)")
    ap.add_argument(
        "--head-view", type=_axis, default=(0.0, 0.0, -1.0), help="head view direction (default 0,0,-1)"
    )
    ap.add_argument("--tile", type=int, default=300, help="rendered tile width in pixels (default 300)")
    ap.add_argument("--smoke", action="store_true", help="80-pixel tiles: does it run")
    args = ap.parse_args(argv)
    if args.smoke:
        args.tile = 80
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import Normalize

    from deftransfer import geometry as geo
    from deftransfer.correspondence import compute_correspondence
    from deftransfer.landmarks import correspond_auto
    from deftransfer.transfer import DeformationTransfer

    args.out.mkdir(parents=True, exist_ok=True)
    d = load_faces(args.data)
    V_s, F_s, V_t, F_t, X, G, M = d.V_src, d.F_src, d.V_tgt, d.F_tgt, d.poses_src, d.poses_tgt, d.markers
    runs = []  # (label, aligned heads, per-vertex errors, rms, moving)
    for label, pairs in (
        ("40 markers", compute_correspondence(V_s, F_s, V_t, F_t, M).pairs),
        ("no markers", correspond_auto(V_s, F_s, V_t, F_t).pairs),
    ):
        Y = DeformationTransfer(V_s, F_s, V_t, F_t, pairs).transfer(X)
        rms, mov = geo.pose_errors(Y, G)[0], geo.moving_part_error(Y, G, V_t)
        fig.say(
            f"{label}: rms "
            + ", ".join(f"{r:.4f}" for r in rms)
            + "; moving "
            + ", ".join(f"{m:.3f}" for m in mov)
        )
        runs.append((label, Y - (Y - G).mean(axis=1, keepdims=True), geo.pose_vertex_errors(Y, G), rms, mov))
    E_all = np.concatenate([r[2] for r in runs])
    norm, cmap = Normalize(0.0, float(np.percentile(E_all, 99.5)), clip=True), plt.get_cmap("magma_r")

    fig.start_renderer()
    size = (args.tile, args.tile)
    box_s, box_t = fig.union_box(X), fig.union_box(G, *[r[1] for r in runs])
    rows = []
    for k in range(len(EXPRESSIONS)):
        row = [
            fig.render_mesh("face", X[k], F_s, size, box_s, args.view, color=fig.HORSE_COLOR),
            fig.render_mesh("head", G[k], F_t, size, box_t, args.head_view, color=fig.CAMEL_COLOR),
        ]
        for _, Y_al, E, _, _ in runs:
            colors = cmap(norm(E[k]))[:, :3]
            row.append(
                fig.render_mesh("ours", Y_al[k], F_t, size, box_t, args.head_view, vertex_colors=colors)
            )
        rows.append(row)
    ncol = len(rows[0])
    tiles = fig.crop_common([t for r in rows for t in r])
    h, w = tiles[0].shape[:2]
    dpi = 100
    f = plt.figure(figsize=(ncol * w / dpi + 0.9, 4 * (h + 40) / dpi), dpi=dpi)
    gs = f.add_gridspec(4, ncol + 1, width_ratios=[1] * ncol + [0.06], wspace=0.02, hspace=0.22)
    for k, e in enumerate(EXPRESSIONS):
        titles = [f"source: {e}", "the paper's head\n(ground truth)"]
        titles += [f"ours, {lab}\nRMS {rms[k]:.4f}, moving {mov[k]:.2f}" for lab, _, _, rms, mov in runs]
        for j in range(ncol):
            ax = f.add_subplot(gs[k, j])
            ax.imshow(tiles[ncol * k + j], interpolation="lanczos")
            ax.set_axis_off()
            ax.set_title(titles[j], fontsize=9)
    cax = f.add_subplot(gs[:, ncol])
    cb = f.colorbar(plt.cm.ScalarMappable(norm=norm, cmap=cmap), cax=cax, extend="max")
    cb.set_label("distance to the paper's head ÷ bounding-box diagonal", fontsize=9)
    cb.ax.tick_params(labelsize=8)
    f.subplots_adjust(left=0.005, right=0.92, top=0.96, bottom=0.01)
    fig.save_figure(f, args.out / "fig_faces.png", dpi)
    return 0


if __name__ == "__main__":
    sys.exit(main())
