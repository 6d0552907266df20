"""Markers without a marker file: a global alignment, feature points, and their matching.

Three steps, each a function of its own:

1. :func:`align_meshes` finds the similarity that maps the source onto the target from the meshes
   alone: the principal axes of both surfaces give 24 candidate rotations (every proper signed
   permutation of the axes), each is refined by a symmetric similarity ICP, and the best fit wins.
   How much better it is than the best *different* rotation is the alignment's ambiguity.
2. :func:`feature_points` finds the extremities of one mesh (tips of limbs, ears, nose, tail): the
   local maxima of the average geodesic distance.
3. :func:`propose_markers` matches the two meshes' extremities under the alignment
   (:func:`match_features`: mutual nearest, agreement of the average geodesic distance, consistency
   of the geodesic distances between the matched pairs), adds the midpoints of the shortest paths
   between matched extremities (checked the same way, and by their normals), and gives each pair a
   confidence in [0, 1] and the proposal a verdict; :func:`correspond_auto` runs the paper's
   correspondence with the proposals as soft markers.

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
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import dijkstra

from . import geometry as geo
from ._checks import InputError, as_mesh
from .alignment import (
    Alignment,
    _extent,
    _vertex_areas,
    _vertex_normals,
    align_meshes,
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
    "MIN_PAIR_CONFIDENCE",
    "Alignment",
    "FeaturePoints",
    "MarkerProposal",
    "AutoCorrespondence",
    "align_meshes",
    "feature_points",
    "match_features",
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

#: Pairs below this confidence are not proposed.
MIN_PAIR_CONFIDENCE = 0.3
#: Largest distance (÷ the target's extent) of two matched extremities under the alignment.
_TIP_MAX_DIST = 0.15
#: Scales of the confidence factors: aligned distance (÷ extent), geodesic discrepancy, AGD disagreement.
_SIGMA_DIST, _SIGMA_GEO, _SIGMA_AGD = 0.1, 0.25, 0.25
#: ... and of the normals' disagreement ``1 − cos`` (0.5: normals 60° apart).
_SIGMA_NORMAL = 0.5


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
    source_features, target_features : FeaturePoints
        The candidates on each mesh.
    time_s : float
    """

    markers: np.ndarray
    confidence: np.ndarray
    alignment: Alignment
    reliable: bool
    reason: str
    source_features: FeaturePoints
    target_features: FeaturePoints
    time_s: float = 0.0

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


def _edge_graph(V: np.ndarray, F: np.ndarray) -> sp.csr_matrix:
    """Symmetric sparse (n, n) matrix of edge lengths (the mesh's edge graph)."""
    E = np.sort(np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]]), axis=1)
    E = geo.unique_pairs(E[E[:, 0] != E[:, 1]], V.shape[0])
    w = np.linalg.norm(V[E[:, 0]] - V[E[:, 1]], axis=1)
    n = V.shape[0]
    G = sp.coo_matrix((np.r_[w, w], (np.r_[E[:, 0], E[:, 1]], np.r_[E[:, 1], E[:, 0]])), shape=(n, n))
    return G.tocsr()


def _geodesic_samples(G: sp.csr_matrix, start: int, k: int) -> tuple[np.ndarray, np.ndarray]:
    """Geodesic farthest-point sampling on the edge graph: k vertices and their (k, n) distances."""
    idx = [start]
    D = [dijkstra(G, indices=start)]
    d = D[0].copy()
    for _ in range(1, k):
        nxt = int(np.argmax(np.where(np.isfinite(d), d, -1.0)))
        idx.append(nxt)
        D.append(dijkstra(G, indices=nxt))
        np.minimum(d, D[-1], out=d)
    return np.asarray(idx, np.int64), np.asarray(D)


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
    G = _edge_graph(V, F)
    unit = float(np.sqrt(0.5 * geo.double_areas(V, F).sum()))
    w = _vertex_areas(V, F)
    start = int(np.argmin(np.linalg.norm(V - w @ V / w.sum(), axis=1)))
    _, D = _geodesic_samples(G, start, samples)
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


def _path_markers(V_src, F_src, V_tgt, F_tgt, tips: np.ndarray, tip_agd: np.ndarray, fractions, diag):
    """Marker candidates along the shortest paths between matched extremities, with confidences.

    For every two tip pairs (a, b) and fraction f, the vertex at arc length f of the path a → b on
    each mesh. Each candidate (and each tip pair, against the others) is scored by its distance under
    the similarity fitted to the tips and by :func:`_geodesic_discrepancy`; a tip pair's confidence
    also carries its AGD factor ``tip_agd``; a path point's the angle between its two normals (the
    source's turned by the similarity) and the geometric mean of its two tips' confidences.
    """
    Ds, ps = _tip_distances(_edge_graph(V_src, F_src), tips[:, 0])
    Dt, pt = _tip_distances(_edge_graph(V_tgt, F_tgt), tips[:, 1])
    K = len(tips)
    off = ~np.eye(K, dtype=bool)
    Ds = Ds / Ds[:, tips[:, 0]][off].mean()
    Dt = Dt / Dt[:, tips[:, 1]][off].mean()
    sim = fit_similarity(V_src[tips[:, 0]], V_tgt[tips[:, 1]])
    tip_dist = np.linalg.norm(sim.apply(V_src[tips[:, 0]]) - V_tgt[tips[:, 1]], axis=1) / diag
    tip_c = tip_agd * _confidence(tip_dist, _geodesic_discrepancy(Ds, Dt, tips[:, 0], tips[:, 1]))
    rows, base = [tips], [np.ones(K)]
    for a, b in itertools.combinations(range(K), 2):
        for f in fractions:
            u = _path_point(V_src, ps[a], tips[a, 0], tips[b, 0], f)
            v = _path_point(V_tgt, pt[a], tips[a, 1], tips[b, 1], f)
            rows.append(np.array([[u, v]]))
            base.append(np.array([np.sqrt(tip_c[a] * tip_c[b])]))
    M, c0 = np.concatenate(rows).astype(np.int64), np.concatenate(base)
    dist = np.linalg.norm(sim.apply(V_src[M[:, 0]]) - V_tgt[M[:, 1]], axis=1) / diag
    n_disc = 1.0 - np.sum(
        (_vertex_normals(V_src, F_src)[M[:, 0]] @ sim.R.T) * _vertex_normals(V_tgt, F_tgt)[M[:, 1]], 1
    )
    # No normal check at the tips themselves: there the normal is the direction a protrusion points
    # in (an ear turned forward or back), not a property of the place.
    n_disc[:K] = 0.0
    conf = _confidence(dist, _geodesic_discrepancy(Ds, Dt, M[:, 0], M[:, 1]), normal_disc=n_disc)
    conf[K:] *= c0[K:]
    conf[:K] = tip_c
    return M, conf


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
    fractions: tuple = (0.5,),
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
        Axis hints for :func:`align_meshes`.
    fractions : tuple of float
        Where along the shortest path between two matched extremities further pairs are placed.
    min_pair_confidence : float
        Pairs below this confidence are dropped.

    Returns
    -------
    MarkerProposal
        ``reliable`` is False, with a one-line ``reason``, when the alignment residual exceeds
        :data:`MAX_RESIDUAL`, its ambiguity exceeds :data:`MAX_AMBIGUITY`, fewer than 3 extremities or
        :data:`MIN_MARKERS` pairs are matched, or the median confidence is below :data:`MIN_CONFIDENCE`.

    Notes
    -----
    :func:`align_meshes` aligns the meshes, :func:`feature_points` finds each one's extremities and
    :func:`match_features` pairs them. Between every two matched extremities the vertices at the
    given fractions of the shortest path on each mesh make further candidates (a knee between hoof
    and hoof, the chest between the front legs), scored by their distance under the similarity of
    the matched extremities and by the agreement of their geodesic distances to them.
    """
    t0 = time.perf_counter()
    V_src, F_src = as_mesh(V_src, F_src, "source")
    V_tgt, F_tgt = as_mesh(V_tgt, F_tgt, "target")
    al = align_meshes(V_src, F_src, V_tgt, F_tgt, up=up, forward=forward)
    fs, ft = feature_points(V_src, F_src), feature_points(V_tgt, F_tgt)
    diag = _extent(V_tgt, F_tgt)
    i, j, c = match_features(fs, ft, al.similarity.apply(V_src[fs.vertices]), V_tgt[ft.vertices], diag)
    ok = c >= min_pair_confidence
    i, j, tip_conf = i[ok], j[ok], c[ok]
    tips = np.c_[fs.vertices[i], ft.vertices[j]].astype(np.int64)
    if len(tips) >= 3:
        a_s, a_t = fs.agd[i], ft.agd[j]
        agd_c = _confidence(0.0, 0.0, np.abs(a_s - a_t) / (0.5 * (a_s + a_t)))
        M, conf = _path_markers(V_src, F_src, V_tgt, F_tgt, tips, agd_c, fractions, diag)
        keep = conf >= min_pair_confidence
        M, conf = _dedupe(M[keep], conf[keep])
    else:
        M, conf = tips, tip_conf
    reason = _verdict(al, len(tips), conf)
    return MarkerProposal(
        markers=M,
        confidence=conf,
        alignment=al,
        reliable=not reason,
        reason=reason,
        source_features=fs,
        target_features=ft,
        time_s=time.perf_counter() - t0,
    )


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
    res = compute_correspondence(
        V_src, F_src, V_tgt, F_tgt, prop.markers, params, names=("source", "target", "proposed markers")
    )
    return AutoCorrespondence(proposal=prop, result=res)
