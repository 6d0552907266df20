"""Screenshots of the debug views of :mod:`deftransfer.viz`, as ``deftransfer view ... --screenshot``
makes them.

    python scripts/figures/fig_views.py [--data DIR] --out DIR [--pose N]

Writes ``view_meshes.png`` (horse, camel and the horse deformed onto the camel by the correspondence
solve, with the markers), ``view_matches.png`` (matched-triangle colours) and ``view_transforms.png``
(horse-NN with its per-triangle rotation angle and axis arrows, and the camel result with the residual
‖S − T‖_F). Correspondence from the markers ``Golevka/horse_camel.cons``, default parameters. Rendered
headless (polyscope, EGL) with the views' fixed camera.

Data: Sumner & Popović, "Deformation Transfer for Triangle Meshes", SIGGRAPH 2004 (research use; cite
the paper).
"""

from __future__ import annotations

import sys

import numpy as np

from deftransfer.devtools import figures as fig


def main(argv=None) -> int:
    ap = fig.parser(__doc__)
    ap.add_argument("--pose", type=int, default=1, help="horse pose for the transforms view (default 1)")
    args = ap.parse_args(argv)
    scale = 8 if args.smoke else 1
    from deftransfer import viz
    from deftransfer.transfer import DeformationTransfer

    args.out.mkdir(parents=True, exist_ok=True)
    d = fig.load(args.data)
    fig.say(f"data: {d.origin}")
    res = fig.correspondence(d, fig.say, args.smoke)
    fig.start_renderer()

    def shot(name, size):
        img = viz.render(size=(size[0] // scale, size[1] // scale))[..., :3].copy()
        path = fig.save_png(fig.crop_rows(img), args.out / name)
        fig.say(f"wrote {path} ({fig.describe(path)})")

    viz.clear()
    viz.show_meshes(d.V_src, d.F_src, d.V_tgt, d.F_tgt, d.markers, res.V_src_deformed)
    shot("view_meshes.png", (1500, 460))
    viz.clear()
    viz.show_matches(d.V_src, d.F_src, d.V_tgt, d.F_tgt, res.pairs)
    shot("view_matches.png", (1100, 460))
    viz.clear()
    X = d.poses_src[args.pose - 1]
    Y = DeformationTransfer(d.V_src, d.F_src, d.V_tgt, d.F_tgt, res.pairs).transfer(X)
    ft = viz.show_transforms(d.V_src, d.F_src, X, d.V_tgt, d.F_tgt, Y, res.pairs, max_vectors=1500 // scale)
    fig.say(
        f"horse-{args.pose:02d}: rotation angle median {np.degrees(np.median(ft.angle)):.1f}°, "
        f"stretch σ in [{ft.stretch.min():.2f}, {ft.stretch.max():.2f}]"
    )
    shot("view_transforms.png", (1100, 460))
    return 0


if __name__ == "__main__":
    sys.exit(main())
