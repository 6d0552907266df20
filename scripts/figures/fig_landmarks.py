"""Automatically proposed markers on the horse and the camel: coloured by pair, sized by confidence.

    python scripts/figures/fig_landmarks.py [--data DIR] --out DIR

No marker file is used: :func:`deftransfer.landmarks.propose_markers` aligns the meshes, finds their
extremities, matches them and adds points along the paths between them. Each pair has one colour on
both animals; a dot's area grows with the pair's confidence, and the extremity pairs are ringed.
Both animals from their right side (looking along −x) and from the front, drawn with matplotlib
(painter's algorithm, Lambert shading; no GL context needed). Writes ``fig_landmarks.png``.

Data: Sumner & Popović, "Deformation Transfer for Triangle Meshes", SIGGRAPH 2004 (research use; cite
the paper).
"""

from __future__ import annotations

import sys

import numpy as np

from deftransfer.devtools import figures as fig

#: Views as (horizontal axis, vertical axis, depth axis, depth sign): the right side, then the front.
_VIEWS = ((2, 1, 0, 1.0), (0, 1, 2, 1.0))


def _draw_mesh(ax, V, F, view, color):
    """Shaded triangles, far to near, seen along the view's depth axis."""
    from matplotlib.collections import PolyCollection

    h, v, d, sgn = view
    N = np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])
    N /= np.maximum(np.linalg.norm(N, axis=1, keepdims=True), 1e-300)
    shade = 0.35 + 0.65 * np.abs(N[:, d])
    order = np.argsort(sgn * V[F].mean(axis=1)[:, d], kind="stable")
    P = V[F[order]][:, :, [h, v]]
    rgb = np.clip(np.asarray(color)[None, :3] * shade[order, None], 0, 1)
    ax.add_collection(PolyCollection(P, facecolors=rgb, edgecolors="none", antialiased=False))


def _draw_markers(ax, V, idx, conf, is_tip, view, colors):
    """Markers in front of the mesh: one colour per pair, area ∝ confidence, extremities ringed."""
    h, v, _, _ = view
    ax.scatter(V[idx, h], V[idx, v], s=10 + 70 * conf, c=colors, edgecolors="none", zorder=3)
    ax.scatter(
        V[idx[is_tip], h], V[idx[is_tip], v], s=160, facecolors="none", edgecolors="k", lw=0.8, zorder=4
    )


def main(argv=None) -> int:
    args = fig.parser(__doc__).parse_args(argv)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from deftransfer.landmarks import propose_markers

    args.out.mkdir(parents=True, exist_ok=True)
    data = fig.load(args.data)
    fig.say(f"data: {data.origin}")
    p = propose_markers(data.V_src, data.F_src, data.V_tgt, data.F_tgt)
    fig.say(f"{len(p.markers)} pairs, reliable: {p.reliable} {p.reason} ({p.time_s:.1f} s)")
    colors = plt.get_cmap("tab20")(np.arange(len(p.markers)) % 20)
    tips_s = np.isin(p.markers[:, 0], p.source_features.vertices)
    tips_t = np.isin(p.markers[:, 1], p.target_features.vertices)
    f, axes = plt.subplots(2, 2, figsize=(10, 7.5), gridspec_kw={"width_ratios": (1.6, 1.0)})
    meshes = (
        (data.V_src, data.F_src, fig.HORSE_COLOR, 0, tips_s),
        (data.V_tgt, data.F_tgt, fig.CAMEL_COLOR, 1, tips_t),
    )
    for row, (V, F, col, k, tips) in enumerate(meshes):
        for c, view in enumerate(_VIEWS):
            ax = axes[row, c]
            _draw_mesh(ax, V, F, view, col)
            _draw_markers(ax, V, p.markers[:, k], p.confidence, tips & tips_s & tips_t, view, colors)
            ax.set_aspect("equal")
            ax.autoscale_view()
            ax.set_axis_off()
    axes[0, 0].set_title(
        f"horse (source): {len(p.markers)} proposed pairs, dot area ∝ confidence", fontsize=9
    )
    axes[1, 0].set_title(
        "camel (target): the same pairs, same colours; rings: matched extremities", fontsize=9
    )
    f.tight_layout()
    fig.save_figure(f, args.out / "fig_landmarks.png")
    return 0


if __name__ == "__main__":
    sys.exit(main())
