"""The views of a part against its whole: the face mask and the full head, as ``deftransfer view``
shows them.

    python scripts/figures/fig_part_view.py --data DIR --out DIR [--smoke]

The markers are proposed from the two meshes (:func:`deftransfer.landmarks.correspond_auto`: the face
is found to be a part of the head) and the correspondence is solved from them; left
``view meshes`` with the proposed markers, right ``view matches`` (matched-triangle colours). The
views draw the face aligned into the head's coordinates, at its scale, beside the head and seen from
the front (:func:`deftransfer.viz.part_frame`). Rendered headless (polyscope, EGL) with the views'
fixed camera. Writes ``view_part.png``.

Data (``DIR``: ``sumner-face-poses-rescaled/``, ``sumner-head-poses/``): Sumner & Popović,
"Deformation Transfer for Triangle Meshes", SIGGRAPH 2004 (research use; cite the paper).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from deftransfer.devtools import figures as fig


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", type=Path, required=True, help="folder with the face and head data")
    ap.add_argument("--out", type=Path, default=Path("out"))
    ap.add_argument("--smoke", action="store_true", help="small images: does it run")
    args = ap.parse_args(argv)
    from deftransfer import viz
    from deftransfer.errors import DeftransferError
    from deftransfer.io import read_mesh
    from deftransfer.landmarks import correspond_auto

    try:
        V_s, F_s = read_mesh(args.data / "sumner-face-poses-rescaled" / "face-reference.obj")
        V_t, F_t = read_mesh(args.data / "sumner-head-poses" / "head-reference.obj")
    except DeftransferError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    args.out.mkdir(parents=True, exist_ok=True)
    auto = correspond_auto(V_s, F_s, V_t, F_t)
    fig.say(" ".join(auto.proposal.describe()) + f"; {len(auto.proposal.markers)} proposed markers")
    fig.start_renderer()
    size = (300, 186) if args.smoke else (900, 560)
    viz.clear()
    viz.show_meshes(V_s, F_s, V_t, F_t, auto.proposal.markers)
    left = viz.render(size=size)[..., :3].copy()
    viz.clear()
    viz.show_matches(V_s, F_s, V_t, F_t, auto.pairs)
    right = viz.render(size=size)[..., :3].copy()
    path = fig.save_png(fig.crop_rows(np.concatenate([left, right], axis=1)), args.out / "view_part.png")
    fig.say(f"wrote {path} ({fig.describe(path)})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
