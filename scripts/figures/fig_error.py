"""Error map: the camel poses we transfer, coloured by the distance to the paper's own camel-NN.

    python scripts/figures/fig_error.py [--data DIR] --out DIR

The correspondence is computed from the markers ``Golevka/horse_camel.cons`` (default parameters),
horse-01..10 are transferred onto the camel, and each result is compared with the paper's camel-NN
(Sumner & Popović's own transfer of horse-NN): per vertex, the distance after the best translation
(:func:`deftransfer.geometry.translation_free_errors`) ÷ the bounding-box diagonal of camel-NN. One
colour scale for all ten poses, with a colour bar. Rendered headless (polyscope, EGL), composed with
matplotlib. Writes ``fig_error.png``.

Data: Sumner & Popović, "Deformation Transfer for Triangle Meshes", SIGGRAPH 2004 (research use; cite
the paper).
"""

from __future__ import annotations

import sys

import numpy as np

from deftransfer.devtools import figures as fig


def main(argv=None) -> int:
    ap = fig.parser(__doc__)
    ap.add_argument("--tile", type=int, default=360, help="rendered tile width in pixels (default 360)")
    ap.add_argument("--cmap", default="magma_r", help="matplotlib colour map (default magma_r)")
    args = ap.parse_args(argv)
    if args.smoke:
        args.tile = 64
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import Normalize

    from deftransfer import geometry as geo
    from deftransfer.transfer import DeformationTransfer

    args.out.mkdir(parents=True, exist_ok=True)
    data = fig.load(args.data)
    fig.say(f"data: {data.origin}")
    res = fig.correspondence(data, fig.say, args.smoke)
    Y = DeformationTransfer(data.V_src, data.F_src, data.V_tgt, data.F_tgt, res.pairs).transfer(
        data.poses_src
    )
    E = geo.pose_vertex_errors(Y, data.poses_tgt)  # (10, n_t)
    rms = np.sqrt(np.mean(E**2, axis=1))
    fig.say("RMS per pose ÷ diagonal: " + ", ".join(f"{r:.4f}" for r in rms))
    vmax = float(np.percentile(E, 99.5))
    norm, cmap = Normalize(0.0, vmax, clip=True), plt.get_cmap(args.cmap)

    fig.start_renderer()
    # Each result moved by its best translation onto camel-NN, all framed by one box (one scale).
    Y_al = Y - (Y - data.poses_tgt).mean(axis=1, keepdims=True)
    box = fig.union_box(Y_al)
    size = (args.tile, int(args.tile * 0.85))
    tiles = [
        fig.render_mesh("camel", Y_al[i], data.F_tgt, size, box, vertex_colors=cmap(norm(E[i]))[:, :3])
        for i in range(len(Y))
    ]
    tiles = fig.crop_common(tiles)
    cols = 5
    rows = -(-len(tiles) // cols)
    h, w = tiles[0].shape[:2]
    dpi = 100
    f = plt.figure(figsize=(cols * w / dpi + 0.9, rows * (h + 24) / dpi), dpi=dpi)
    gs = f.add_gridspec(rows, cols + 1, width_ratios=[1] * cols + [0.06], wspace=0.02, hspace=0.12)
    for i, t in enumerate(tiles):
        ax = f.add_subplot(gs[i // cols, i % cols])
        ax.imshow(t, interpolation="lanczos")
        ax.set_axis_off()
        ax.set_title(f"camel-{i + 1:02d}: RMS {rms[i]:.4f}", fontsize=9)
    cax = f.add_subplot(gs[:, cols])
    cb = f.colorbar(plt.cm.ScalarMappable(norm=norm, cmap=cmap), cax=cax, extend="max")
    cb.set_label("distance to the paper's camel-NN ÷ bounding-box diagonal", fontsize=9)
    cb.ax.tick_params(labelsize=8)
    f.subplots_adjust(left=0.005, right=0.94, top=0.94, bottom=0.01)
    fig.save_figure(f, args.out / "fig_error.png", dpi)
    return 0


if __name__ == "__main__":
    sys.exit(main())
