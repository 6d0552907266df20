"""Matched-triangle colouring: horse triangles coloured by position, camel triangles like their partners.

    python scripts/figures/fig_correspondence.py [--data DIR] --out DIR

The correspondence is computed from the markers ``Golevka/horse_camel.cons``
(:func:`deftransfer.correspondence.compute_correspondence`, default parameters). Each horse triangle
gets a colour from its position (:func:`deftransfer.viz.position_colors`), each camel triangle the mean
colour of the horse triangles it is matched to; triangles in no pair are dark grey
(:func:`deftransfer.viz.match_colors`). Both sides of both animals, rendered headless (polyscope, EGL).
Writes ``fig_correspondence.png``.

Data: Sumner & Popović, "Deformation Transfer for Triangle Meshes", SIGGRAPH 2004 (research use; cite
the paper).
"""

from __future__ import annotations

import sys

import numpy as np

from deftransfer.devtools import figures as fig


def main(argv=None) -> int:
    ap = fig.parser(__doc__)
    ap.add_argument("--tile", type=int, default=480, help="tile width in pixels (default 480)")
    args = ap.parse_args(argv)
    if args.smoke:
        args.tile = 64
    from deftransfer import viz

    args.out.mkdir(parents=True, exist_ok=True)
    data = fig.load(args.data)
    fig.say(f"data: {data.origin}")
    res = fig.correspondence(data, fig.say, args.smoke)
    mc = viz.match_colors(data.V_src, data.F_src, data.F_tgt, res.pairs, len(data.V_tgt))
    fig.say(
        f"unmatched: {(mc.count_source == 0).sum()} horse, {(mc.count_target == 0).sum()} camel triangles; "
        f"most pairs on one camel triangle: {mc.count_target.max()}"
    )
    fig.start_renderer()
    box = fig.union_box(data.V_src, data.V_tgt)
    size = (args.tile, int(args.tile * 0.75))
    rows = []
    for view in ((1.0, 0.0, 0.0), (-1.0, 0.0, 0.0)):  # right side, then left side
        tiles = [
            fig.render_mesh("horse", data.V_src, data.F_src, size, box, view, face_colors=mc.source),
            fig.render_mesh("camel", data.V_tgt, data.F_tgt, size, box, view, face_colors=mc.target),
        ]
        rows.append(fig.crop_rows(np.concatenate(tiles, axis=1)))
    img = np.concatenate(rows, axis=0)
    path = fig.save_png(img, args.out / "fig_correspondence.png")
    fig.say(f"wrote {path} ({fig.describe(path)})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
