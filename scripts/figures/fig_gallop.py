"""Filmstrip: horse gallop frames above, the camel doing the same below (the paper's first figure).

    python scripts/figures/fig_gallop.py [--data DIR] --out DIR [--frames N]

The correspondence is computed from the markers ``Golevka/horse_camel.cons`` with
:func:`deftransfer.correspondence.compute_correspondence` (default parameters), the 48-frame gallop is
transferred with :class:`deftransfer.transfer.DeformationTransfer` (one factorization, one batch solve),
and N evenly spaced frames of one stride (24 frames) of both are rendered headless (polyscope, EGL) with one fixed camera per
row. Writes ``fig_gallop.png``.

Data: Sumner & Popović, "Deformation Transfer for Triangle Meshes", SIGGRAPH 2004 (research use; cite
the paper).
"""

from __future__ import annotations

import sys

import numpy as np

from deftransfer.devtools import figures as fig

GALLOP_PERIOD = 24


def main(argv=None) -> int:
    ap = fig.parser(__doc__)
    ap.add_argument("--frames", type=int, default=8, help="frames in the strip (default 8)")
    ap.add_argument("--tile", type=int, default=240, help="tile width in pixels (default 240)")
    args = ap.parse_args(argv)
    if args.smoke:
        args.frames, args.tile = 2, 64
    from deftransfer.transfer import DeformationTransfer

    args.out.mkdir(parents=True, exist_ok=True)
    data = fig.load(args.data)
    fig.say(f"data: {data.origin}")
    res = fig.correspondence(data, fig.say, args.smoke)
    dt = DeformationTransfer(data.V_src, data.F_src, data.V_tgt, data.F_tgt, res.pairs)
    camel = dt.transfer(data.gallop)
    # The gallop repeats every 24 frames (frame 4 = 28, 12 = 36, ...): show one stride.
    idx = np.linspace(0, GALLOP_PERIOD, args.frames + 1)[:-1].round().astype(int)
    fig.say(f"transferred {len(camel)} frames; showing frames {', '.join(str(i + 1) for i in idx)}")
    fig.start_renderer()
    # One box for both rows, so the horse and the camel are drawn at the same scale.
    box = fig.union_box(data.gallop[idx], camel[idx])
    size = (args.tile, int(args.tile * 0.9))
    rows = []
    for frames, F, color, name in (
        (data.gallop, data.F_src, fig.HORSE_COLOR, "horse"),
        (camel, data.F_tgt, fig.CAMEL_COLOR, "camel"),
    ):
        tiles = [fig.render_mesh(name, frames[i], F, size, box, color=color) for i in idx]
        rows.append(np.concatenate(tiles, axis=1))
    img = np.concatenate([fig.crop_rows(r) for r in rows], axis=0)
    path = fig.save_png(img, args.out / "fig_gallop.png")
    fig.say(f"wrote {path} ({fig.describe(path)})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
