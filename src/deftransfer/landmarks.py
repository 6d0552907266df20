"""Markers without a marker file: a global alignment, feature points, and their matching.

Two whole shapes, in three steps, each a function of its own:

1. :func:`~deftransfer.alignment.align_meshes` finds the similarity that maps the source onto the
   target from the meshes alone (principal axes, symmetric similarity ICP; :mod:`deftransfer.alignment`).
2. :func:`feature_points` finds the extremities of one mesh (tips of limbs, ears, nose, tail): the
   local maxima of the average geodesic distance.
3. :func:`propose_markers` matches the two meshes' extremities under the alignment
   (:func:`match_features`: mutual nearest, agreement of the average geodesic distance, consistency
   of the geodesic distances between the matched pairs), adds points along the shortest paths
   between neighbouring matched extremities (checked the same way against the extremities around
   them, and by their normals), and gives each pair a confidence in [0, 1] and the proposal a verdict.

A second proposal is made for shapes of unlike proportions (a body whose front and back fit alike
rigidly, a head much larger than the source's, short legs), taken when the first is unreliable, or
when both are reliable and its correspondence fits the target closer: the alignment refined by a non-rigid map
(:class:`~deftransfer.alignment.EmbeddedDeformation`), extremities matched under it and checked by
geodesic distances that allow each limb its own length, path points placed part by part between the
places where the other extremities branch off.

When that fails too and one mesh has a rim, it may be a part of the other (a face mask on a full head):
:func:`~deftransfer.alignment.align_partial` places it, :func:`surface_landmarks` finds where it is
distinctive (bumps and pits of its surface at a scale, :func:`surface_heights`), and those places
and the ends of its holes are paired with the whole; the proposal names the part.
:func:`correspond_auto` runs the paper's correspondence with the proposals as soft markers.

Measurements and failure modes: ``docs/landmarks.md``.

References
----------
.. [1] R. W. Sumner and J. Popović, "Deformation Transfer for Triangle Meshes", ACM Transactions on
   Graphics 23(3) (SIGGRAPH 2004), §5 (the correspondence the proposals feed); its discussion names an
   automatic matching as the logical extension.
.. [2] M. Hilaga, Y. Shinagawa, T. Kohmura and T. L. Kunii, "Topology Matching for Fully Automatic
   Similarity Estimation of 3D Shapes", SIGGRAPH 2001 (the average geodesic distance).
.. [3] P. J. Besl and N. D. McKay, "A Method for Registration of 3-D Shapes", IEEE TPAMI 14(2), 1992.

Examples
--------
>>> from deftransfer import datasets
>>> from deftransfer.landmarks import propose_markers
>>> horse, camel = datasets.load_horse(), datasets.load_camel()
>>> p = propose_markers(horse.V, horse.F, camel.V, camel.F)
>>> p.reliable, p.markers.shape[1], bool(((p.confidence >= 0) & (p.confidence <= 1)).all())
(True, 2, True)
"""

from __future__ import annotations

import itertools
import time
from dataclasses import dataclass, replace

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import dijkstra, minimum_spanning_tree
from scipy.spatial import cKDTree

from . import geometry as geo
from ._checks import InputError, as_mesh
from .alignment import (
    Alignment,
    Deformation,
    EmbeddedDeformation,
    PartialAlignment,
    align_meshes,
    align_partial,
    central_vertex,
    could_be_part,
    edge_graph,
    extent,
    geodesic_samples,
    inverse,
    vertex_areas,
    vertex_normals,
)
from .correspondence import (
    CorrespondenceParams,
    CorrespondenceResult,
    compute_correspondence,
    fit_similarity,
)

__all__ = [
    "MIN_CONFIDENCE",
    "MAX_AMBIGUITY",
    "MIN_MARKERS",
    "MAX_RESIDUAL",
    "MAX_PART_RESIDUAL",
    "MAX_PART_COVERAGE",
    "MIN_LANDMARK_SHARE",
    "MIN_PAIR_CONFIDENCE",
    "Alignment",
    "PartialAlignment",
    "FeaturePoints",
    "SurfaceLandmarks",
    "MarkerProposal",
    "AutoCorrespondence",
    "align_meshes",
    "feature_points",
    "match_features",
    "surface_heights",
    "surface_landmarks",
    "propose_markers",
    "correspond_auto",
]

#: A proposal is reliable only if its median pair confidence reaches this level.
MIN_CONFIDENCE = 0.5
#: ... and if the best alignment's residual is at most this fraction of the best different rotation's.
MAX_AMBIGUITY = 0.8
#: ... and if the alignment's residual is at most this fraction of the target's extent (the
#: correspondence's default matching threshold: beyond it, closest points are not trusted).
MAX_RESIDUAL = 0.05
#: ... and if at least this many pairs were proposed (a similarity needs 3 points; a few more to spare).
MIN_MARKERS = 5

#: A part fits a whole only if its trimmed residual is at most this share of its own size (a scan of
#: the same kind of surface lies within 1 % of it; :class:`~deftransfer.alignment.PartialAlignment`).
MAX_PART_RESIDUAL = 0.01

#: A mesh is taken as a part of the other only if it covers less than this share of the other's area
#: (else the two are whole shapes, whatever their fit).
MAX_PART_COVERAGE = 0.9
#: ... and if at least this share of the part's landmarks find a partner on the whole: a part that lies on
#: the whole has most of its distinctive places there too.
MIN_LANDMARK_SHARE = 0.5

#: The meshes' and the markers' names in the correspondence's messages.
_NAMES = ("source", "target", "proposed markers")

#: Pairs below this confidence are not proposed.
MIN_PAIR_CONFIDENCE = 0.3
#: Largest distance (÷ the target's extent) of two matched extremities under the alignment.
_TIP_MAX_DIST = 0.15
#: Branch points of a path closer than this share of its length are one.
_KNOT_MERGE = 0.05
#: Proposed pairs keep this far apart (÷ each mesh's bounding-box diagonal).
_MARKER_SPACING = 0.02
#: Pairs at least this confident guide the refit of the deformation that scores them all.
_REFIT_CONFIDENCE = 0.5
#: Radius (÷ √area) of the ball about an extremity whose centroid gives the protrusion's axis.
_TIP_AXIS_RADIUS = 0.1
#: Scales of the confidence factors: aligned distance (÷ extent), geodesic discrepancy, AGD disagreement.
_SIGMA_DIST, _SIGMA_GEO, _SIGMA_AGD = 0.1, 0.25, 0.25
#: ... and of the normals' disagreement ``1 − cos`` (0.5: normals 60° apart).
_SIGMA_NORMAL = 0.5
#: Radii of the surface heights (÷ the part's extent); the middle one is the landmarks' scale.
_HEIGHT_RADII = (0.03, 0.05, 0.08)
#: Scales of a surface landmark's confidence: its distance to its partner (÷ the part's size) and the
#: RMS difference of the two heights.
_SIGMA_PART_DIST, _SIGMA_HEIGHT = 0.05, 0.1


@dataclass(frozen=True)
class FeaturePoints:
    """Extremities of one mesh.

    Attributes
    ----------
    vertices : (k,) int64
        Vertex indices, by decreasing ``agd``.
    agd : (k,) float64
        Average geodesic distance of each, ÷ the square root of the mesh's area (scale-free).
    geodesic : (k, k) float64
        Geodesic (edge-graph) distances between them, ÷ the square root of the area.
    """

    vertices: np.ndarray
    agd: np.ndarray
    geodesic: np.ndarray


@dataclass(frozen=True)
class SurfaceLandmarks:
    """Distinctive places of a surface: the strongest bumps and pits at a scale.

    Attributes
    ----------
    vertices : (k,) int64
        By decreasing ``|heights[:, 1]|`` (surface landmarks), then the holes' ends.
    heights : (k, r) float64
        :func:`surface_heights` at the radii of :data:`_HEIGHT_RADII` (NaN at a hole's end).
    """

    vertices: np.ndarray
    heights: np.ndarray


@dataclass(frozen=True)
class MarkerProposal:
    """Proposed marker pairs between a source and a target mesh.

    Attributes
    ----------
    markers : (l, 2) int64
        (source vertex, target vertex) pairs.
    confidence : (l,) float64
        In [0, 1], one per pair.
    alignment : Alignment
        The marker-free alignment the pairs were matched under.
    reliable : bool
        Whether the proposal passes the documented checks (:data:`MIN_MARKERS`, :data:`MIN_CONFIDENCE`,
        :data:`MAX_AMBIGUITY`).
    reason : str
        One line saying why not when ``reliable`` is False; empty otherwise.
    source_features, target_features : FeaturePoints or SurfaceLandmarks
        The candidates on each mesh: extremities of whole shapes, or the landmarks of a part and their
        partners on the whole.
    time_s : float
    part : {None, "source", "target"}
        Which mesh was taken as a part of the other (then ``alignment`` is a
        :class:`~deftransfer.alignment.PartialAlignment`); None for two whole shapes.
    note : str
        When the rigid and the proportion-aware proposals were both reliable: which was kept and why.
    correspondence : CorrespondenceResult or None
        The correspondence (default parameters) that choice computed from these markers, if any:
        :func:`correspond_auto` reuses it.
    """

    markers: np.ndarray
    confidence: np.ndarray
    alignment: Alignment | PartialAlignment
    reliable: bool
    reason: str
    source_features: FeaturePoints | SurfaceLandmarks
    target_features: FeaturePoints | SurfaceLandmarks
    time_s: float = 0.0
    part: str | None = None
    note: str = ""
    correspondence: CorrespondenceResult | None = None

    def describe(self) -> list[str]:
        """Lines for a log: which of two reliable proposals was kept and why, which mesh was taken as a
        part of the other and how much of it it covers."""
        if self.part is None:
            return [self.note] if self.note else []
        other = "target" if self.part == "source" else "source"
        return [
            f"the {self.part} was taken as a part of the {other}: it covers "
            f"{100 * self.alignment.coverage_whole:.0f}% of the {other}'s area, fits it with a residual "
            f"of {self.alignment.residual:.4f} of its size"
        ]

    def stats(self) -> dict:
        """A JSON-ready summary (no per-vertex arrays)."""
        c = self.confidence
        return {
            "n_markers": int(len(self.markers)),
            "reliable": bool(self.reliable),
            "reason": self.reason,
            "confidence_median": float(np.median(c)) if c.size else 0.0,
            "confidence_min": float(c.min()) if c.size else 0.0,
            "alignment_residual": self.alignment.residual,
            "alignment_ambiguity": self.alignment.ambiguity,
            "alignment_scale": self.alignment.similarity.s,
            "n_extremities": [
                int(len(self.source_features.vertices)),
                int(len(self.target_features.vertices)),
            ],
            "part": self.part,
            "note": self.note,
            "part_covers": None if self.part is None else self.alignment.coverage_whole,
            "time_s": self.time_s,
        }


@dataclass(frozen=True)
class AutoCorrespondence:
    """The result of :func:`correspond_auto`: the proposal and the correspondence computed from it."""

    proposal: MarkerProposal
    result: CorrespondenceResult

    @property
    def pairs(self) -> np.ndarray:
        """(k, 2) int64 triangle pairs (source face, target face)."""
        return self.result.pairs


def feature_points(V, F, *, samples: int = 24, radius: float = 0.1, min_agd: float = 0.3) -> FeaturePoints:
    """Extremities of a mesh: the local maxima of its average geodesic distance.

    Parameters
    ----------
    V, F : (n, 3) float64, (m, 3) int64
    samples : int
        Geodesic farthest-point samples the average is taken over.
    radius : float
        A maximum is kept only if no vertex within this geodesic distance (÷ √area) has a larger average.
    min_agd : float
        ... and if its average lies at least this far between the mesh's smallest (0) and largest (1).

    Returns
    -------
    FeaturePoints

    Notes
    -----
    ``AGD(v) = (1/k) Σ_j d(v, s_j)`` over farthest-point samples ``s_j`` of the edge-graph geodesic
    distance ``d`` (Hilaga et al. 2001 use all vertices; the samples make it cheap). It is smallest
    at the middle of the shape and has its local maxima at the tips of its protrusions. Everything is
    ÷ √area, so the result does not depend on position, orientation, scale or face order.
    """
    V, F = as_mesh(V, F, "mesh")
    G = edge_graph(V, F)
    unit = float(np.sqrt(0.5 * geo.double_areas(V, F).sum()))
    _, D = geodesic_samples(G, central_vertex(V, F), samples)
    finite = np.all(np.isfinite(D), axis=0)
    agd = np.where(finite, D.mean(axis=0), -np.inf) / unit
    lo, hi = agd[finite].min(), agd[finite].max()
    # One-ring maxima above the level, then kept greedily by decreasing AGD unless a kept one is near.
    nb_max = np.asarray(G.maximum(G.T).astype(bool).multiply(agd[None, :]).max(axis=1).todense()).ravel()
    cand = np.flatnonzero(finite & (agd >= nb_max) & (agd >= lo + min_agd * (hi - lo)))
    cand = cand[np.argsort(-agd[cand], kind="stable")]
    kept: list[int] = []
    for v in cand:
        if kept:
            near = dijkstra(G, indices=int(v), limit=radius * unit)
            if np.any(np.isfinite(near[kept])):
                continue
        kept.append(int(v))
    kept_a = np.asarray(kept, np.int64)
    Dk = dijkstra(G, indices=kept_a)[:, kept_a] / unit
    return FeaturePoints(vertices=kept_a, agd=agd[kept_a], geodesic=Dk)


def _tip_distances(G: sp.csr_matrix, tips: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Edge-graph distances (K, n) from each tip and the shortest-path predecessors (K, n)."""
    D, pred = dijkstra(G, indices=tips, return_predecessors=True)
    return D, pred


def _path_point(V: np.ndarray, pred: np.ndarray, a: int, b: int, frac: float) -> int:
    """The vertex at arc-length fraction ``frac`` of the shortest edge path from a (the root of
    ``pred``, a predecessor row) to b."""
    p = [b]
    while p[-1] != a and p[-1] >= 0:
        p.append(int(pred[p[-1]]))
    p = np.asarray(p[::-1])
    L = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(V[p], axis=0), axis=1))]
    return int(p[min(np.searchsorted(L, frac * L[-1]), p.size - 1)])


def _geodesic_discrepancy(Ds: np.ndarray, Dt: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Median relative disagreement of the distances of u (source) and v (target) to the matched tips.

    ``Ds`` (K, n_s), ``Dt`` (K, n_t): distances from the K matched tips, each mesh ÷ the mean distance
    between its tips. Tips closer than 5% of that to the point on both meshes are left out (the
    relative error of a near-zero distance says nothing)."""
    a, b = Ds[:, u], Dt[:, v]
    rel = np.abs(a - b) / np.maximum(0.5 * (a + b), 1e-12)
    rel = np.where((a < 0.05) & (b < 0.05), np.nan, rel)
    out = np.nanmedian(np.where(np.all(np.isnan(rel), axis=0), 0.0, rel), axis=0)
    return out


def _dedupe(M: np.ndarray, conf: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Keep, by decreasing confidence, pairs whose source and target vertices are both still unused."""
    order = np.argsort(-conf, kind="stable")
    used_s, used_t, keep = set(), set(), []
    for i in order:
        s, t = int(M[i, 0]), int(M[i, 1])
        if s not in used_s and t not in used_t:
            used_s.add(s)
            used_t.add(t)
            keep.append(i)
    keep = np.asarray(keep, np.int64)
    return M[keep].reshape(-1, 2), conf[keep]


def _confidence(dist, geo_disc, agd_disc=0.0, normal_disc=0.0) -> np.ndarray:
    """``exp(−(d/σ_d)² − (δ_g/σ_g)² − (δ_a/σ_a)² − (δ_n/σ_n)²)``: one factor per check, each in (0, 1]."""
    z = (np.asarray(dist) / _SIGMA_DIST) ** 2 + (np.asarray(geo_disc) / _SIGMA_GEO) ** 2
    z = z + (np.asarray(normal_disc) / _SIGMA_NORMAL) ** 2
    return np.exp(-(z + (np.asarray(agd_disc) / _SIGMA_AGD) ** 2))


def match_features(fs: FeaturePoints, ft: FeaturePoints, X: np.ndarray, Y: np.ndarray, diag: float):
    """Match two meshes' extremities: mutual nearest under an alignment, scored by three checks.

    Parameters
    ----------
    fs, ft : FeaturePoints
        Source and target extremities.
    X : (k_s, 3) float64
        The source extremities' positions mapped into the target's coordinates.
    Y : (k_t, 3) float64
        The target extremities' positions.
    diag : float
        The unit of distances (:func:`propose_markers` passes the target's extent).

    Returns
    -------
    i, j : (l,) int64
        Indices into ``fs`` and ``ft`` of the matched pairs.
    confidence : (l,) float64

    Notes
    -----
    A pair (i, j) is kept if each is the other's nearest and ``d = |x_i − y_j| / diag ≤ 0.15``. Its
    confidence is ``exp(−(d/0.1)² − (δ_g/0.25)² − (δ_a/0.25)²)``, with ``δ_a`` the relative
    difference of the two average geodesic distances and ``δ_g`` the median over the other pairs k of
    ``|g_s(i,k) − g_t(j,k)| / mean(g_s, g_t)``, the geodesic distances between extremities on each mesh
    ÷ their mean over the matched ones (so that the shapes' proportions may differ).
    """
    if len(X) == 0 or len(Y) == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0)
    D = np.linalg.norm(X[:, None, :] - Y[None, :, :], axis=2) / diag
    i2j, j2i = D.argmin(axis=1), D.argmin(axis=0)
    i = np.flatnonzero((j2i[i2j] == np.arange(len(X))) & (D.min(axis=1) <= _TIP_MAX_DIST))
    j = i2j[i]
    gs, gt = fs.geodesic[np.ix_(i, i)], ft.geodesic[np.ix_(j, j)]
    if len(i) > 1:
        off = ~np.eye(len(i), dtype=bool)
        gs, gt = gs / gs[off].mean(), gt / gt[off].mean()
        rel = np.where(off, np.abs(gs - gt) / np.maximum(0.5 * (gs + gt), 1e-12), np.nan)
        geo_disc = np.nanmedian(rel, axis=1)
    else:
        geo_disc = np.zeros(len(i))
    a_s, a_t = fs.agd[i], ft.agd[j]
    agd_disc = np.abs(a_s - a_t) / (0.5 * (a_s + a_t))
    return i.astype(np.int64), j.astype(np.int64), _confidence(D[i, j], geo_disc, agd_disc)


def _tree_discrepancy(gs: np.ndarray, gt: np.ndarray) -> np.ndarray:
    """Per matched tip, the median relative disagreement of its geodesic distances to the others once
    every tip's own limb may have changed length.

    ``gs``, ``gt`` (K, K): distances between the matched tips on the source and on the target. On a
    tree whose trunk keeps its shape up to a scale c and whose limbs each grow or shrink on their own,
    ``g_t(i, k) = c g_s(i, k) + β_i + β_k`` exactly (β_i the change of tip i's limb); c and β are
    fitted by least squares over the K(K − 1)/2 pairs, and the discrepancy of tip i is the median over
    k of ``|r_ik| / g_t(i, k)``, r the residual. A tip matched to the wrong extremity is far from
    the others in the wrong way, which no β_i absorbs. With fewer than 4 tips (no more pairs than
    unknowns) the distances ÷ their mean are compared as in :func:`match_features`.
    """
    K = len(gs)
    off = ~np.eye(K, dtype=bool)
    if K < 2:
        return np.zeros(K)
    if K < 4:
        a, b = gs / gs[off].mean(), gt / gt[off].mean()
        rel = np.where(off, np.abs(a - b) / np.maximum(0.5 * (a + b), 1e-12), np.nan)
        return np.nanmedian(rel, axis=1)
    r, k = np.triu_indices(K, 1)
    A = np.zeros((len(r), K + 1))
    A[:, 0] = gs[r, k]
    A[np.arange(len(r)), 1 + r] = 1.0
    A[np.arange(len(r)), 1 + k] = 1.0
    x, *_ = np.linalg.lstsq(A, gt[r, k], rcond=None)
    R = np.full((K, K), np.nan)
    R[r, k] = R[k, r] = np.abs(gt[r, k] - A @ x) / np.maximum(gt[r, k], 1e-12)
    return np.nanmedian(R, axis=1)


def _match_tips(fs: FeaturePoints, ft: FeaturePoints, X: np.ndarray, Y: np.ndarray, diag: float):
    """Extremities matched as in :func:`match_features` (mutual nearest, ``X`` the source's mapped into
    the target's coordinates), scored ``exp(−(d/σ_d)² − (δ/σ_g)²)`` with δ the :func:`_tree_discrepancy`:
    no average-geodesic-distance term, which moves with the length of the tip's own limb."""
    if len(X) == 0 or len(Y) == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0)
    D = np.linalg.norm(X[:, None, :] - Y[None, :, :], axis=2) / diag
    i2j, j2i = D.argmin(axis=1), D.argmin(axis=0)
    i = np.flatnonzero((j2i[i2j] == np.arange(len(X))) & (D.min(axis=1) <= _TIP_MAX_DIST))
    j = i2j[i]
    delta = _tree_discrepancy(fs.geodesic[np.ix_(i, i)], ft.geodesic[np.ix_(j, j)])
    return i.astype(np.int64), j.astype(np.int64), _confidence(D[i, j], delta)


def _nearest_tips(D: np.ndarray, k: int | None) -> np.ndarray:
    """(K, K) bool: whether tip b is among the k geodesically nearest other tips of a, or a of b
    (``D`` the distances between the tips); every pair when k is None."""
    K = len(D)
    if k is None or k >= K - 1:
        return ~np.eye(K, dtype=bool)
    order = np.argsort(D + np.diag(np.full(K, np.inf)), axis=1, kind="stable")[:, :k]
    near = np.zeros((K, K), bool)
    near[np.repeat(np.arange(K), k), order.ravel()] = True
    return near | near.T


def _path_markers(
    V_src, F_src, V_tgt, F_tgt, tips: np.ndarray, tip_agd: np.ndarray, fractions, diag, neighbours=None
):
    """Marker candidates along the shortest paths between matched extremities, with confidences.

    For every two tip pairs (a, b) that are among each other's ``neighbours`` geodesically nearest
    matched extremities on both meshes (all pairs if None), and fraction f, the vertex at arc length
    f of the path a → b on each mesh. Each tip pair is scored, against the others, by its distance under
    the similarity fitted to all tips, by :func:`_geodesic_discrepancy` and by its AGD factor
    ``tip_agd``; a path point by :func:`_path_confidence` against the tips around its path (a and b
    and their nearest; all tips when ``neighbours`` is None) and the geometric mean of its two tips'
    confidences.
    """
    Ds, ps = _tip_distances(edge_graph(V_src, F_src), tips[:, 0])
    Dt, pt = _tip_distances(edge_graph(V_tgt, F_tgt), tips[:, 1])
    K = len(tips)
    off = ~np.eye(K, dtype=bool)
    Ds = Ds / Ds[:, tips[:, 0]][off].mean()
    Dt = Dt / Dt[:, tips[:, 1]][off].mean()
    sim = fit_similarity(V_src[tips[:, 0]], V_tgt[tips[:, 1]])
    tip_dist = np.linalg.norm(sim.apply(V_src[tips[:, 0]]) - V_tgt[tips[:, 1]], axis=1) / diag
    tip_c = tip_agd * _confidence(tip_dist, _geodesic_discrepancy(Ds, Dt, tips[:, 0], tips[:, 1]))
    rows, base, local = [tips], [np.ones(K)], [np.arange(K)] * K
    near = _nearest_tips(Ds[:, tips[:, 0]], neighbours) & _nearest_tips(Dt[:, tips[:, 1]], neighbours)
    for a, b in itertools.combinations(range(K), 2):
        if not near[a, b]:
            continue
        # Scored against the tips around the path only: far parts may be scaled differently.
        around = np.flatnonzero(near[a] | near[b]) if neighbours is not None else np.arange(K)
        around = np.union1d(around, [a, b])
        for f in fractions:
            u = _path_point(V_src, ps[a], tips[a, 0], tips[b, 0], f)
            v = _path_point(V_tgt, pt[a], tips[a, 1], tips[b, 1], f)
            rows.append(np.array([[u, v]]))
            base.append(np.array([np.sqrt(tip_c[a] * tip_c[b])]))
            local.append(around)
    M, c0 = np.concatenate(rows).astype(np.int64), np.concatenate(base)
    conf = np.empty(len(M))
    conf[:K] = tip_c
    N_s, N_t = vertex_normals(V_src, F_src), vertex_normals(V_tgt, F_tgt)
    for r in range(K, len(M)):
        conf[r] = c0[r] * _path_confidence(V_src, V_tgt, Ds, Dt, N_s, N_t, tips, local[r], M[r], diag)
    return M, conf


def _path_confidence(V_src, V_tgt, Ds, Dt, N_s, N_t, tips, around, pair, diag) -> float:
    """Confidence of one path point (u, v) against the tips ``around`` it: its distance under the
    similarity fitted to them (the global one if fewer than 3), the agreement of its geodesic distances
    to them (each mesh's ÷ their mean distance between those tips) and of the two normals."""
    if len(around) < 3:
        around = np.arange(len(tips))
    sim = fit_similarity(V_src[tips[around, 0]], V_tgt[tips[around, 1]])
    u, v = int(pair[0]), int(pair[1])
    dist = np.linalg.norm(sim.apply(V_src[u][None])[0] - V_tgt[v]) / diag
    off = ~np.eye(len(around), dtype=bool)
    ds, dt = Ds[around], Dt[around]
    ds = ds / ds[:, tips[around, 0]][off].mean()
    dt = dt / dt[:, tips[around, 1]][off].mean()
    g = _geodesic_discrepancy(ds, dt, np.array([u]), np.array([v]))[0]
    n_disc = 1.0 - float((N_s[u] @ sim.R.T) @ N_t[v])
    return float(_confidence(dist, g, normal_disc=n_disc))


def _spanning_tips(D_s: np.ndarray, D_t: np.ndarray) -> np.ndarray:
    """(K, K) bool: the edges of the minimum spanning tree of the tips, their distances on each mesh
    ÷ that mesh's mean and averaged. Nearest neighbours alone can leave clusters of tips unlinked (a
    horse's ears and nose apart from its hooves), and the neck between them without path points."""
    K = len(D_s)
    off = ~np.eye(K, dtype=bool)
    if K < 2:
        return np.zeros((K, K), dtype=bool)
    W = 0.5 * (D_s / D_s[off].mean() + D_t / D_t[off].mean())
    T = minimum_spanning_tree(np.where(off, np.maximum(W, 1e-12), 0.0)).toarray() > 0
    return T | T.T


def _branch_points(D: np.ndarray, a: int, b: int) -> np.ndarray:
    """Where each other tip c branches off the path from tip a to tip b: fractions of its length (one
    per c ≠ a, b, in order).

    ``D`` (K, K) are the geodesic distances between the tips. On a tree the path to c leaves the path
    a → b at distance ``(d_ab + d_ac − d_bc) / 2`` from a (the Gromov product): three distances
    between tips, so the place does not hang on where a thick body's surface happens to pass nearest c.
    """
    others = [c for c in range(len(D)) if c not in (a, b)]
    d_ab = max(float(D[a, b]), 1e-300)
    return np.array([0.5 * (d_ab + D[a, c] - D[b, c]) / d_ab for c in others])


def _knot_map(xs: np.ndarray, ys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Matching knots (x, y), both rising from 0 to 1, from the branch points of one path on the source
    (``xs``) and on the target (``ys``), one per other tip: knots closer than 0.05 on the source
    are merged, and the target's are made non-decreasing in the source's order."""
    x, y = np.clip(np.asarray(xs, float), 0, 1), np.clip(np.asarray(ys, float), 0, 1)
    order = np.argsort(x, kind="stable")
    x, y = x[order], np.maximum.accumulate(y[order]) if len(y) else y
    keep_x, keep_y = [0.0], [0.0]
    for group in np.split(np.arange(len(x)), np.flatnonzero(np.diff(x) > _KNOT_MERGE) + 1):
        if len(group) and _KNOT_MERGE < x[group].mean() < 1 - _KNOT_MERGE:
            keep_x.append(float(x[group].mean()))
            keep_y.append(float(np.clip(y[group].mean(), keep_y[-1], 1.0)))
    return np.r_[keep_x, 1.0], np.r_[keep_y, 1.0]


def _branch_fractions(x: np.ndarray, y: np.ndarray, fractions) -> tuple[np.ndarray, np.ndarray]:
    """Matching fractions of a path on the source and the target: the inner knots (the branch points)
    and ``fractions`` of every piece between two knots, the target's by the piecewise-linear map
    through the knots (the arm, the shoulders, the torso and the leg each keep their own share)."""
    f = [x[1:-1]] + [x[k] + np.asarray(fractions) * (x[k + 1] - x[k]) for k in range(len(x) - 1)]
    f = np.unique(np.concatenate(f))
    return f, np.interp(f, x, y)


def _spread(M: np.ndarray, conf: np.ndarray, V_src, V_tgt, spacing: float):
    """Keep, by decreasing confidence, pairs whose source and target vertices both lie at least
    ``spacing`` (÷ each mesh's extent) from those kept."""
    order = np.argsort(-conf, kind="stable")
    es, et = geo.bounding_box_diagonal(V_src), geo.bounding_box_diagonal(V_tgt)
    keep: list[int] = []
    for i in order:
        if keep:
            ds = np.linalg.norm(V_src[M[keep, 0]] - V_src[M[i, 0]], axis=1).min() / es
            dt = np.linalg.norm(V_tgt[M[keep, 1]] - V_tgt[M[i, 1]], axis=1).min() / et
            if min(ds, dt) < spacing:
                continue
        keep.append(int(i))
    keep = np.asarray(keep, np.int64)
    return M[keep].reshape(-1, 2), conf[keep]


def _branch_markers(V_src, F_src, V_tgt, F_tgt, tips, tip_conf, dm: Deformation, fractions, neighbours=None):
    """Marker candidates along the shortest paths between matched extremities that are among each
    other's ``neighbours`` geodesically nearest on both meshes (every two if None), placed by the
    branch points of the paths (:func:`_knot_map`, :func:`_branch_fractions`), with confidences
    ``√(c_a c_b) exp(−(d/σ_d)² − (δ_n/σ_n)²)``: c_a, c_b the two tips', d the distance of the target
    vertex from the deformed source vertex (÷ extent) and δ_n = 1 − cos of their normals' angle."""
    Ds, ps = _tip_distances(edge_graph(V_src, F_src), tips[:, 0])
    Dt, pt = _tip_distances(edge_graph(V_tgt, F_tgt), tips[:, 1])
    D_s, D_t = Ds[:, tips[:, 0]], Dt[:, tips[:, 1]]
    rows, base = [tips], [tip_conf]
    near = (_nearest_tips(D_s, neighbours) & _nearest_tips(D_t, neighbours)) | _spanning_tips(D_s, D_t)
    for a, b in itertools.combinations(range(len(tips)), 2):
        if not near[a, b]:
            continue
        x, y = _knot_map(
            _branch_points(D_s, a, b),
            _branch_points(D_t, a, b),
        )
        for fs_, ft_ in zip(*_branch_fractions(x, y, fractions)):
            u = _path_point(V_src, ps[a], tips[a, 0], tips[b, 0], fs_)
            v = _path_point(V_tgt, pt[a], tips[a, 1], tips[b, 1], ft_)
            rows.append(np.array([[u, v]]))
            base.append(np.array([np.sqrt(tip_conf[a] * tip_conf[b])]))
    M, c0 = np.concatenate(rows).astype(np.int64), np.concatenate(base)
    N_s = vertex_normals(V_src, F_src)[M[:, 0]] @ dm.similarity.R.T
    n_disc = 1.0 - np.sum(N_s * vertex_normals(V_tgt, F_tgt)[M[:, 1]], axis=1)
    conf = c0 * np.exp(-((n_disc / _SIGMA_NORMAL) ** 2))
    conf[: len(tips)] = tip_conf
    return M, conf


def _tip_balls(V, F, tips: np.ndarray, radius: float) -> list[tuple[np.ndarray, np.ndarray]]:
    """Each tip's geodesic ball: its vertices within ``radius`` (edge graph) and their areas."""
    D = dijkstra(edge_graph(V, F), indices=tips, limit=radius)
    w = vertex_areas(V, F)
    return [(np.flatnonzero(np.isfinite(d)), w[np.isfinite(d)]) for d in np.atleast_2d(D)]


def _tip_axes(X: np.ndarray, tips: np.ndarray, balls) -> np.ndarray:
    """Unit axes (K, 3) of the protrusions: from each tip to the area centroid of its ball, with the
    vertices at X (a mesh's own positions, or the source's mapped by a deformation)."""
    A = np.array([w @ X[b] / w.sum() - X[t] for t, (b, w) in zip(tips, balls)]).reshape(-1, 3)
    n = np.linalg.norm(A, axis=1, keepdims=True)
    return np.divide(A, n, out=np.zeros_like(A), where=n > 0)


def _mutual_nearest(X: np.ndarray, Y: np.ndarray, limit: float) -> tuple[np.ndarray, np.ndarray]:
    """Index pairs (i, j) of points X and Y that are each other's nearest, at most ``limit`` apart."""
    if len(X) == 0 or len(Y) == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    D = np.linalg.norm(X[:, None, :] - Y[None, :, :], axis=2)
    i2j, j2i = D.argmin(axis=1), D.argmin(axis=0)
    i = np.flatnonzero((j2i[i2j] == np.arange(len(X))) & (D.min(axis=1) <= limit))
    return i.astype(np.int64), i2j[i].astype(np.int64)


def _orient(
    V_src, F_src, V_tgt, F_tgt, fs, ft, al: Alignment
) -> tuple[EmbeddedDeformation, Deformation, Alignment]:
    """The candidate alignment whose non-rigid refinement fits best, with its deformation.

    Every candidate of ``al`` whose residual is within a factor 2 of the best is refined by
    :class:`~deftransfer.alignment.EmbeddedDeformation` and scored by ``r / a``: r the deformation's
    residual, a the agreement of the extremities' protrusions, ``Σ max(0, cos θ_i)² / max(K_s, K_t)``
    over the extremities matched under the deformation (mutual nearest, :data:`_TIP_MAX_DIST` apart),
    θ_i the angle between the axes of the two protrusions (:func:`_tip_axes`, balls of radius
    :data:`_TIP_AXIS_RADIUS` √area; 1 without extremities). A shape nearly symmetric under a turn (a
    body, front and back) fits both ways about as well; its feet, pointing forward, do not. The
    alignment's ``ambiguity`` becomes the best score ÷ the second's, unless the best is another
    candidate than the rigid fit's best: the refinement is not trusted to overturn the rigid fit, and
    the larger of the two ambiguities is kept (the horse onto a camel in another pose, its turned
    candidate fitting best non-rigidly, stays ambiguous).
    """
    ed = EmbeddedDeformation(V_src, F_src)
    diag = extent(V_tgt, F_tgt)
    r_s = _TIP_AXIS_RADIUS * np.sqrt(0.5 * geo.double_areas(V_src, F_src).sum())
    r_t = _TIP_AXIS_RADIUS * np.sqrt(0.5 * geo.double_areas(V_tgt, F_tgt).sum())
    balls_s = _tip_balls(V_src, F_src, fs.vertices, r_s)
    axes_t = _tip_axes(V_tgt, ft.vertices, _tip_balls(V_tgt, F_tgt, ft.vertices, r_t))
    scored = []
    for k, sim in enumerate(al.candidates or (al.similarity,)):
        if k and al.residuals[0] < 0.5 * al.residuals[k]:
            break
        dm = ed.fit(V_tgt, F_tgt, sim)
        i, j = _mutual_nearest(dm.V[fs.vertices], V_tgt[ft.vertices], _TIP_MAX_DIST * diag)
        cos = np.sum(_tip_axes(dm.V, fs.vertices, balls_s)[i] * axes_t[j], axis=1)
        n = max(len(fs.vertices), len(ft.vertices))
        agree = float(np.sum(np.clip(cos, 0, None) ** 2) / n) if n else 1.0
        scored.append((dm.residual / max(agree, 1e-3), k, dm))
    scored.sort(key=lambda x: x[0])
    best, k, dm = scored[0]
    amb = best / scored[1][0] if len(scored) > 1 else al.ambiguity
    if k != 0:  # the refinement overturns the rigid fit's choice: it is not trusted over it
        amb = max(amb, al.ambiguity)
    res = float(al.residuals[k]) if len(al.residuals) else al.residual
    return ed, dm, replace(al, similarity=dm.similarity, residual=res, ambiguity=float(amb))


def _verdict(al: Alignment, n_tips: int, conf: np.ndarray) -> str:
    """Why a proposal is unreliable (one line), or '' if it passes every check."""
    if al.residual > MAX_RESIDUAL:
        return (
            f"the shapes do not align: residual {al.residual:.3f} of the target's extent after ICP "
            f"(at most {MAX_RESIDUAL} expected); different rest poses or a partial mesh?"
        )
    if al.ambiguity > MAX_AMBIGUITY:
        return (
            f"the alignment is ambiguous: another orientation fits nearly as well (residual ratio "
            f"{al.ambiguity:.2f}, at most {MAX_AMBIGUITY}); give an up or forward axis"
        )
    if n_tips < 3:
        return f"only {n_tips} extremities matched (at least 3 needed)"
    if conf.size < MIN_MARKERS:
        return f"only {conf.size} marker pairs passed the checks (at least {MIN_MARKERS} needed)"
    med = float(np.median(conf))
    if med < MIN_CONFIDENCE:
        return f"median pair confidence {med:.2f} is below {MIN_CONFIDENCE}"
    return ""


def propose_markers(
    V_src,
    F_src,
    V_tgt,
    F_tgt,
    *,
    up=None,
    forward=None,
    fractions: tuple = (0.25, 0.5, 0.75),
    neighbours: int | None = 2,
    min_pair_confidence: float = MIN_PAIR_CONFIDENCE,
) -> MarkerProposal:
    """Propose marker pairs between two meshes without any hand-placed marker.

    Parameters
    ----------
    V_src, F_src : (n_s, 3) float64, (m_s, 3) int64
        Source rest mesh.
    V_tgt, F_tgt : (n_t, 3) float64, (m_t, 3) int64
        Target rest mesh.
    up, forward : (3,) array_like, optional
        Axis hints for :func:`align_meshes` and :func:`~deftransfer.alignment.align_part`.
    fractions : tuple of float
        Where along the shortest path between two matched extremities further pairs are placed.
    neighbours : int, optional
        Only between extremities that are among each other's this many geodesically nearest matched
        ones on both meshes (None: between every two).
    min_pair_confidence : float
        Pairs below this confidence are dropped.

    Returns
    -------
    MarkerProposal
        ``reliable`` is False, with a one-line ``reason``, when the alignment residual exceeds
        :data:`MAX_RESIDUAL`, its ambiguity exceeds :data:`MAX_AMBIGUITY`, fewer than 3 extremities or
        :data:`MIN_MARKERS` pairs are matched, or the median confidence is below
        :data:`MIN_CONFIDENCE`, and no mesh is a part of the other. ``part`` names the mesh taken as
        a part of the other, if one was.

    Notes
    -----
    :func:`align_meshes` aligns the meshes, :func:`feature_points` finds each one's extremities and
    :func:`match_features` pairs them. Between neighbouring matched extremities the vertices at the
    given fractions of the shortest path on each mesh make further candidates (a knee between hoof
    and hoof, the chest between the front legs), scored against the extremities around the path by
    their distance under the similarity fitted to those and by the agreement of their geodesic
    distances to them. The proportion-aware proposal (:func:`_proportional_proposal`: extremities
    matched under a non-rigid map, path points placed between branch points) takes its place when it
    is reliable and the rigid one is not; when both are, the one whose correspondence deforms the
    source closer onto the target is kept (:func:`_closer_fit`; the correspondence it computed goes
    with it, ``note`` says which). If neither is reliable and either mesh
    :func:`~deftransfer.alignment.could_be_part`, :func:`~deftransfer.alignment.align_partial`
    places one on the other; when a part fits (residual at most :data:`MAX_PART_RESIDUAL` of its size,
    unambiguous, covering less than :data:`MAX_PART_COVERAGE` of the whole), its
    :func:`surface_landmarks` and the ends of its holes are paired with the whole instead
    (:func:`_partial_markers`), and refused if fewer than :data:`MIN_LANDMARK_SHARE` of its landmarks
    find a partner.
    """
    t0 = time.perf_counter()
    V_src, F_src = as_mesh(V_src, F_src, "source")
    V_tgt, F_tgt = as_mesh(V_tgt, F_tgt, "target")
    al = align_meshes(V_src, F_src, V_tgt, F_tgt, up=up, forward=forward)
    feats = feature_points(V_src, F_src), feature_points(V_tgt, F_tgt)
    args = (al, feats, fractions, min_pair_confidence, neighbours)
    prop = _whole_proposal(V_src, F_src, V_tgt, F_tgt, *args)
    alt = _proportional_proposal(V_src, F_src, V_tgt, F_tgt, *args)
    if alt.reliable and not prop.reliable:
        prop = alt
    elif alt.reliable:
        prop = _closer_fit(V_src, F_src, V_tgt, F_tgt, prop, alt)
    if not prop.reliable and (could_be_part(V_src, F_src) or could_be_part(V_tgt, F_tgt)):
        pa = align_partial(V_src, F_src, V_tgt, F_tgt, up=up, forward=forward)
        why = _why_not_part(pa)
        if not why:
            prop = _part_proposal(V_src, F_src, V_tgt, F_tgt, pa, min_pair_confidence)
        else:
            prop = replace(prop, reason=f"{prop.reason}; {why}")
    return replace(prop, time_s=time.perf_counter() - t0)


def _fit_distance(V_src, F_src, V_tgt, F_tgt, markers) -> tuple[float, CorrespondenceResult | None]:
    """How close the paper's correspondence from ``markers`` (default parameters) deforms the source
    onto the target: the symmetric RMS distance between the deformed source's vertices and the
    target's, each to the other's nearest, ÷ the target's extent (inf if it finds no pairs)."""
    try:
        res = compute_correspondence(V_src, F_src, V_tgt, F_tgt, markers, names=_NAMES)
    except InputError:
        return float("inf"), None
    d1, _ = cKDTree(V_tgt).query(res.V_src_deformed)
    d2, _ = cKDTree(res.V_src_deformed).query(V_tgt)
    return float(np.sqrt(0.5 * (np.mean(d1**2) + np.mean(d2**2)))) / extent(V_tgt, F_tgt), res


def _closer_fit(V_src, F_src, V_tgt, F_tgt, prop: MarkerProposal, alt: MarkerProposal) -> MarkerProposal:
    """Of two reliable proposals, the one whose correspondence fits the target closer
    (:func:`_fit_distance`), with that correspondence and a line saying so."""
    d_p, r_p = _fit_distance(V_src, F_src, V_tgt, F_tgt, prop.markers)
    d_a, r_a = _fit_distance(V_src, F_src, V_tgt, F_tgt, alt.markers)
    best, res, kind = (alt, r_a, "proportion-aware") if d_a < d_p else (prop, r_p, "rigid")
    note = (
        f"of two reliable proposals the {kind} one was kept: its correspondence fits the target closer "
        f"({min(d_p, d_a):.4f} against {max(d_p, d_a):.4f} of its extent)"
    )
    return replace(best, correspondence=res, note=note)


def _confident_tips(fs: FeaturePoints, ft: FeaturePoints, i, j, c, min_pair_confidence: float):
    """Of the matched extremities ``fs.vertices[i]`` ↔ ``ft.vertices[j]`` with confidences c, those at
    least ``min_pair_confidence``: their indices i, j, the vertex pairs (K, 2) and the confidences."""
    ok = c >= min_pair_confidence
    i, j = i[ok], j[ok]
    return i, j, np.c_[fs.vertices[i], ft.vertices[j]].astype(np.int64), c[ok]


def _judged(M, conf, al, reason: str, features, part: str | None = None) -> MarkerProposal:
    """The proposal of the pairs M with confidences conf, reliable unless ``reason`` says why not;
    ``features`` the source's and the target's."""
    return MarkerProposal(
        markers=np.ascontiguousarray(M),
        confidence=conf,
        alignment=al,
        reliable=not reason,
        reason=reason,
        source_features=features[0],
        target_features=features[1],
        part=part,
    )


def _whole_proposal(
    V_src, F_src, V_tgt, F_tgt, al, feats, fractions, min_pair_confidence, neighbours
) -> MarkerProposal:
    """Extremities and path points matched under the alignment of two whole shapes; ``feats`` the
    two meshes' :func:`feature_points`."""
    fs, ft = feats
    diag = extent(V_tgt, F_tgt)
    i, j, c = match_features(fs, ft, al.similarity.apply(V_src[fs.vertices]), V_tgt[ft.vertices], diag)
    i, j, tips, tip_conf = _confident_tips(fs, ft, i, j, c, min_pair_confidence)
    if len(tips) >= 3:
        a_s, a_t = fs.agd[i], ft.agd[j]
        agd_c = _confidence(0.0, 0.0, np.abs(a_s - a_t) / (0.5 * (a_s + a_t)))
        M, conf = _path_markers(V_src, F_src, V_tgt, F_tgt, tips, agd_c, fractions, diag, neighbours)
        keep = conf >= min_pair_confidence
        M, conf = _dedupe(M[keep], conf[keep])
    else:
        M, conf = tips, tip_conf
    return _judged(M, conf, al, _verdict(al, len(tips), conf), feats)


def _proportional_proposal(
    V_src, F_src, V_tgt, F_tgt, al, feats, fractions, min_pair_confidence, neighbours
) -> MarkerProposal:
    """Extremities and path points matched under a non-rigid map of the source onto the target, for
    shapes that share a layout but not proportions (an adult onto a child: a larger head, shorter limbs).

    :func:`_orient` refines the candidate alignments of ``al`` by an embedded deformation and keeps the
    one that fits best (and, when the rigid fit's best, with the refinement's ambiguity); the
    extremities are matched under that deformation (:func:`_match_tips`: no check that a limb's
    length changes), path points are placed piece by piece between the branch points of each path
    (:func:`_branch_markers`), the deformation is refitted through the confident pairs and every pair's
    confidence multiplied by ``exp(−(d/σ_d)²)``, d its distance under the refitted map (÷ the target's
    extent); pairs closer than :data:`_MARKER_SPACING` to a more confident one are dropped (:func:`_spread`).
    ``feats``: the two meshes' :func:`feature_points`.
    """
    fs, ft = feats
    diag = extent(V_tgt, F_tgt)
    ed, dm, al = _orient(V_src, F_src, V_tgt, F_tgt, fs, ft, al)
    i, j, c = _match_tips(fs, ft, dm.V[fs.vertices], V_tgt[ft.vertices], diag)
    _, _, tips, tip_conf = _confident_tips(fs, ft, i, j, c, min_pair_confidence)
    if len(tips) >= 3:
        M, conf = _branch_markers(V_src, F_src, V_tgt, F_tgt, tips, tip_conf, dm, fractions, neighbours)
        # The deformation refitted through the confident pairs scores every pair by its distance.
        dm = ed.fit(V_tgt, F_tgt, dm.similarity, pairs=M[conf >= _REFIT_CONFIDENCE])
        d = np.linalg.norm(dm.V[M[:, 0]] - V_tgt[M[:, 1]], axis=1) / diag
        conf = conf * np.exp(-((d / _SIGMA_DIST) ** 2))
        keep = conf >= min_pair_confidence
        M, conf = _spread(M[keep], conf[keep], V_src, V_tgt, _MARKER_SPACING)
    else:
        M, conf = tips, tip_conf
    return _judged(M, conf, al, _verdict(al, len(tips), conf), feats)


def _why_not_part(pa: PartialAlignment) -> str:
    """Why neither mesh counts as a part of the other (one clause), or '' if one does: it fits
    (:data:`MAX_PART_RESIDUAL`) in one place (:data:`MAX_AMBIGUITY`) and covers less than
    :data:`MAX_PART_COVERAGE` of the other."""
    if pa.residual > MAX_PART_RESIDUAL:
        return (
            f"nor does either fit onto the other as a part (residual {pa.residual:.3f} of the part's size, "
            f"at most {MAX_PART_RESIDUAL})"
        )
    if pa.coverage_whole >= MAX_PART_COVERAGE:
        return f"the {pa.part} covers {pa.coverage_whole:.0%} of the other: two whole shapes"
    if pa.ambiguity > MAX_AMBIGUITY:
        return (
            f"as a part, the {pa.part} fits in several places nearly as well (residual ratio "
            f"{pa.ambiguity:.2f}, at most {MAX_AMBIGUITY}); give an up or forward axis"
        )
    return ""


def _part_proposal(V_src, F_src, V_tgt, F_tgt, pa: PartialAlignment, min_pair_confidence) -> MarkerProposal:
    """Surface landmarks and hole ends of the part paired with the whole (:func:`_partial_markers`)."""
    if pa.part == "source":
        M, conf, lm_s, lm_t, facing = _partial_markers(V_src, F_src, V_tgt, F_tgt, pa.similarity)
    else:
        M, conf, lm_t, lm_s, facing = _partial_markers(V_tgt, F_tgt, V_src, F_src, inverse(pa.similarity))
        M = M[:, ::-1]
    keep = conf >= min_pair_confidence
    found = (int(keep.sum()), int(keep.size))
    M, conf = _dedupe(M[keep], conf[keep])
    return _judged(M, conf, pa, _part_verdict(pa, conf, facing, found), (lm_s, lm_t), pa.part)


def _part_verdict(pa: PartialAlignment, conf: np.ndarray, facing: float = 1.0, found=(1, 1)) -> str:
    """Why a part's proposal is unreliable (one line), or '' if it passes every check. ``facing``: the
    median cosine between the paired landmarks' normals; ``found``: how many of the part's landmarks
    found a partner of at least the pair confidence, out of how many."""
    if facing < 0:
        return (
            f"the part fits, but its triangles face the other way from the whole's (median angle between "
            f"paired normals {np.degrees(np.arccos(np.clip(facing, -1, 1))):.0f}°): reverse the orientation "
            f"of the {pa.part}'s triangles"
        )
    if found[0] < MIN_LANDMARK_SHARE * found[1]:
        return (
            f"only {found[0]} of the {pa.part}'s {found[1]} landmarks have a counterpart on the other mesh "
            f"(at least {MIN_LANDMARK_SHARE:.0%} expected): the shapes do not share a layout"
        )
    if conf.size < MIN_MARKERS:
        return f"only {conf.size} marker pairs passed the checks (at least {MIN_MARKERS} needed)"
    med = float(np.median(conf))
    if med < MIN_CONFIDENCE:
        return f"median pair confidence {med:.2f} is below {MIN_CONFIDENCE}"
    return ""


def correspond_auto(
    V_src, F_src, V_tgt, F_tgt, params: CorrespondenceParams | None = None, *, force: bool = False, **kwargs
) -> AutoCorrespondence:
    """Propose markers (:func:`propose_markers`), then run the paper's correspondence with them.

    Parameters
    ----------
    V_src, F_src, V_tgt, F_tgt
        Source and target rest meshes.
    params : CorrespondenceParams, optional
        Of the correspondence; soft markers (the default) let an imprecise proposal give way.
    force : bool
        Run the correspondence even when the proposal is unreliable.
    **kwargs
        Passed to :func:`propose_markers` (``up``, ``forward``, ...).

    Returns
    -------
    AutoCorrespondence

    Raises
    ------
    InputError
        When the proposal is unreliable and ``force`` is False (the message is its reason).
    """
    prop = propose_markers(V_src, F_src, V_tgt, F_tgt, **kwargs)
    if not prop.reliable and not force:
        raise InputError(f"automatic markers are unreliable: {prop.reason}")
    if len(prop.markers) < 3:
        raise InputError(f"automatic markers: only {len(prop.markers)} pairs, the correspondence needs 3")
    if params is None and prop.correspondence is not None:
        res = prop.correspondence
    else:
        res = compute_correspondence(V_src, F_src, V_tgt, F_tgt, prop.markers, params, names=_NAMES)
    return AutoCorrespondence(proposal=prop, result=res)


# ----------------------------------------------------------------------------------------------------
# A part onto a whole: landmarks where both surfaces are distinctive
# ----------------------------------------------------------------------------------------------------


def _cluster_sums(V: np.ndarray, F: np.ndarray, clusters: int = 6000):
    """Vertices gathered about ``clusters`` stride-picked centres: per cluster the area, the area-weighted
    position sum and normal sum, and the clusters' centroids."""
    w, N = vertex_areas(V, F), vertex_normals(V, F)
    C = np.unique(np.linspace(0, len(V) - 1, min(clusters, len(V))).astype(np.int64))
    _, lab = cKDTree(V[C]).query(V)
    a = np.bincount(lab, weights=w, minlength=len(C))
    ax = np.stack([np.bincount(lab, weights=w * V[:, k], minlength=len(C)) for k in range(3)], axis=1)
    an = np.stack([np.bincount(lab, weights=w * N[:, k], minlength=len(C)) for k in range(3)], axis=1)
    return a, ax, an, ax / np.maximum(a, 1e-300)[:, None]


def surface_heights(V, F, radii, vertices=None) -> np.ndarray:
    """Signed height of vertices above the mean plane of their surroundings, ÷ the radius.

    Parameters
    ----------
    V, F : (n, 3) float64, (m, 3) int64
    radii : sequence of float
        Radii of the surroundings, in the mesh's units.
    vertices : (k,) int64, optional
        Where (default: every vertex).

    Returns
    -------
    (k, len(radii)) float64
        ``h = n̄ · (v − m̄) / r``: positive on a bump (a nose tip, a chin), negative in a pit (an eye's
        corner, a nostril), near 0 on a flat or saddle-free smooth patch.

    Notes
    -----
    ``m̄`` and ``n̄`` are the area-weighted mean position and unit mean normal of the surface within
    distance r of v (the vertices gathered into 6000 clusters first). On a sphere of radius ρ ≫ r,
    ``h ≈ r / (4ρ)``: a curvature measured at the scale r, unchanged by a rigid motion or a uniform
    scale of the mesh and its radii.
    """
    V, F = as_mesh(V, F, "mesh")
    q = np.arange(len(V)) if vertices is None else np.asarray(vertices, np.int64)
    a, ax, an, cen = _cluster_sums(V, F)
    tq, tc = cKDTree(V[q]), cKDTree(cen)
    out = np.empty((len(q), len(radii)))
    for k, r in enumerate(radii):
        S = tq.sparse_distance_matrix(tc, r, output_type="coo_matrix")
        S = sp.csr_matrix((np.ones_like(S.data), (S.row, S.col)), shape=(len(q), len(cen)))
        m = (S @ ax) / np.maximum(S @ a, 1e-300)[:, None]
        n = S @ an
        n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)
        out[:, k] = np.einsum("ij,ij->i", n, V[q] - m) / r
    return out


def surface_landmarks(V, F, radius: float, *, level: float = 0.1, exclude=None, samples: int = 5000):
    """The strongest bumps and pits of a surface at a scale: local extrema of :func:`surface_heights`.

    Parameters
    ----------
    V, F : (n, 3) float64, (m, 3) int64
    radius : float
        The scale, in the mesh's units: heights at ``radius × (0.6, 1, 1.6)`` are returned, extrema
        are those of the middle one and no two of one sign lie within ``radius``.
    level : float
        Smallest ``|h|`` kept.
    exclude : (n,) bool, optional
        Vertices that may not be landmarks (a scan's rim).
    samples : int
        Heights are computed at this many vertices picked by index stride.

    Returns
    -------
    SurfaceLandmarks
    """
    V, F = as_mesh(V, F, "mesh")
    q = np.unique(np.linspace(0, len(V) - 1, min(samples, len(V))).astype(np.int64))
    if exclude is not None:
        q = q[~np.asarray(exclude, bool)[q]]
    radii = radius * np.asarray(_HEIGHT_RADII) / _HEIGHT_RADII[1]
    H = surface_heights(V, F, radii, q)
    h = H[:, 1]
    tree = cKDTree(V[q])
    taken = np.zeros(len(q), bool)
    keep = []
    for i in np.argsort(-np.abs(h), kind="stable"):
        if abs(h[i]) < level:
            break
        if taken[i]:
            continue
        nb = np.asarray(tree.query_ball_point(V[q[i]], radius), np.int64)
        taken[nb[np.sign(h[nb]) == np.sign(h[i])]] = True
        keep.append(i)
    keep = np.asarray(keep, np.int64)
    return SurfaceLandmarks(vertices=q[keep], heights=H[keep])


def _hole_ends(V_p: np.ndarray, F_p: np.ndarray, V_w: np.ndarray, F_w: np.ndarray, sim, size: float):
    """Marker pairs at the two ends of each of the part's holes (a mouth slit's corners) and of the
    whole's boundary near the mapped hole, along the mapped hole's principal axis: (l, 2) int64 (part,
    whole) and their distances ÷ the part's size. Holes with fewer than 2 whole boundary vertices
    within :data:`~deftransfer.alignment.HOLE_TOL` of the size are skipped."""
    from .alignment import HOLE_TOL, boundary_pieces, boundary_vertices

    B = boundary_vertices(F_w)
    rows, dist = [], []
    if not len(B):
        return np.zeros((0, 2), np.int64), np.zeros(0)
    tree = cKDTree(V_w[B])
    for hole in boundary_pieces(V_p, F_p)[1:]:
        X = sim.apply(V_p[hole])
        near = np.unique(np.concatenate(tree.query_ball_point(X, HOLE_TOL * size)).astype(np.int64))
        if len(hole) < 3 or len(near) < 2:
            continue
        axis = np.linalg.svd(X - X.mean(axis=0), full_matrices=False)[2][0]
        a, b = X @ axis, V_w[B[near]] @ axis
        for i, j in ((np.argmin(a), np.argmin(b)), (np.argmax(a), np.argmax(b))):
            rows.append((hole[i], B[near[j]]))
            dist.append(np.linalg.norm(X[i] - V_w[B[near[j]]]) / size)
    return np.asarray(rows, np.int64).reshape(-1, 2), np.asarray(dist)


def _partial_markers(V_p, F_p, V_w, F_w, sim):
    """Marker pairs (part vertex, whole vertex) of a part aligned onto a whole, with confidences, the
    landmarks of each (:class:`SurfaceLandmarks`) and the median cosine between the paired normals.

    The part's :func:`surface_landmarks` (away from its rim) are paired with the whole's vertex
    nearest to where the alignment maps them; a pair's confidence is
    ``exp(−(d/0.05)² − (δ_h/0.1)² − (δ_n/0.5)²)``, d its distance ÷ the part's size, δ_h the RMS
    difference of the two vertices' heights at the three radii (the whole's scaled by the alignment),
    δ_n = 1 − cos of the angle between their normals. Each hole's two ends (:func:`_hole_ends`) are
    paired too, with ``exp(−(d/0.05)²)``.
    """
    from .alignment import RIM, boundary_pieces

    ext = extent(V_p, F_p)
    size = sim.s * ext
    radii = ext * np.asarray(_HEIGHT_RADII)
    pieces = boundary_pieces(V_p, F_p)
    exclude = None
    if pieces:  # keep a scale's radius (and the rim's margin) away from the rim: heights are one-sided there
        d, _ = cKDTree(V_p[pieces[0]]).query(V_p)
        exclude = d < RIM * ext + radii[1]
    lm_p = surface_landmarks(V_p, F_p, radii[1], exclude=exclude)
    X = sim.apply(V_p[lm_p.vertices])
    d, j = cKDTree(V_w).query(X)
    H_w = surface_heights(V_w, F_w, sim.s * radii, j)
    dh = np.sqrt(np.mean((lm_p.heights - H_w) ** 2, axis=1))
    n_disc = 1.0 - np.sum(
        (vertex_normals(V_p, F_p)[lm_p.vertices] @ sim.R.T) * vertex_normals(V_w, F_w)[j], 1
    )
    conf = np.exp(
        -((d / size / _SIGMA_PART_DIST) ** 2) - (dh / _SIGMA_HEIGHT) ** 2 - (n_disc / _SIGMA_NORMAL) ** 2
    )
    M_h, d_h = _hole_ends(V_p, F_p, V_w, F_w, sim, size)
    M = np.r_[np.c_[lm_p.vertices, j], M_h].astype(np.int64)
    conf = np.r_[conf, np.exp(-((d_h / _SIGMA_PART_DIST) ** 2))]
    nan = np.full((len(M_h), len(radii)), np.nan)
    facing = float(np.median(1.0 - n_disc)) if n_disc.size else 1.0
    lm_p = SurfaceLandmarks(np.r_[lm_p.vertices, M_h[:, 0]], np.r_[lm_p.heights, nan])
    lm_w = SurfaceLandmarks(M[:, 1].copy(), np.r_[H_w, nan])
    return M, conf, lm_p, lm_w, facing
