"""Aligning two meshes without markers: the whole of one onto the whole of the other, or a part onto a whole.

Two searches, each a function of its own:

1. :func:`align_meshes` finds the similarity that maps the source onto the target when both are whole
   shapes: the principal axes of both surfaces give 24 candidate rotations (every proper signed
   permutation of the axes), each is refined by a symmetric similarity ICP, and the best fit wins.
2. :func:`align_part` finds where one shape lies on a larger one that it covers only partly (a face
   mask on a full head, a hand on an arm): many placements of the part on the whole are ranked by a
   one-sided trimmed distance looked up in a distance field of the whole, the best ones are refined by
   a trimmed point-to-plane similarity ICP, and the one-sided residual, measured in the part's own
   size, picks the winner. :func:`align_partial` tries either mesh as the part and says which one fits.

How much better the winner is than the best *different* candidate is the alignment's ambiguity.
Measurements and failure modes: ``docs/landmarks.md``.

References
----------
.. [1] P. J. Besl and N. D. McKay, "A Method for Registration of 3-D Shapes", IEEE TPAMI 14(2), 1992.
.. [2] Y. Chen and G. Medioni, "Object Modelling by Registration of Multiple Range Images", Image and
   Vision Computing 10(3), 1992 (the point-to-plane distance).
.. [3] D. Chetverikov, D. Svirko, D. Stepanov and P. Krsek, "The Trimmed Iterative Closest Point
   Algorithm", ICPR 2002 (fitting and scoring on the closest share of the points).
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.ndimage import distance_transform_edt, map_coordinates
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from . import geometry as geo
from ._checks import InputError, as_mesh
from .correspondence import Similarity, fit_similarity

__all__ = [
    "Alignment",
    "PartialAlignment",
    "align_meshes",
    "align_part",
    "align_partial",
    "could_be_part",
    "MIN_RIM",
]

#: Points sampled on each surface for the alignment's ICP.
_ICP_SAMPLES = 800
#: Two candidate rotations differing by less than this angle (degrees) count as the same alignment.
_SAME_ROTATION_DEG = 30.0


@dataclass(frozen=True)
class Alignment:
    """A similarity mapping the source onto the target, found without markers.

    Attributes
    ----------
    similarity : Similarity
        ``x ↦ s R x + t`` from source coordinates into the target's.
    residual : float
        Symmetric RMS closest-point distance of the aligned samples ÷ the target's extent (the diagonal
        of its bounding box in its principal frame, which does not depend on its orientation).
    ambiguity : float
        ``residual`` ÷ the residual of the best candidate whose rotation differs by more than 30°
        (in (0, 1]; near 1 means another orientation fits about as well). 0 if there is none.
    residuals : (c,) float64
        The residuals of the distinct candidates refined (at most 4, rotations more than 30° apart),
        best first; ``residuals[0] == residual``.
    """

    similarity: Similarity
    residual: float
    ambiguity: float
    residuals: np.ndarray


def vertex_areas(V: np.ndarray, F: np.ndarray) -> np.ndarray:
    """Lumped (barycentric) vertex areas (n,): a third of the incident triangles' areas."""
    a = 0.5 * geo.double_areas(V, F)
    return np.bincount(F.ravel(), weights=np.repeat(a / 3.0, 3), minlength=V.shape[0])


def _principal_frame(V: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Area-weighted centroid (3,) and principal axes (3, 3), columns by decreasing variance."""
    mu = w @ V / w.sum()
    X = V - mu
    C = (X * w[:, None]).T @ X / w.sum()
    evals, E = np.linalg.eigh(C)
    return mu, E[:, ::-1]


def extent(V: np.ndarray, F: np.ndarray) -> float:
    """Diagonal of the mesh's bounding box in its principal frame: the usual bounding-box diagonal,
    but independent of the mesh's orientation (the unit of every distance in this module)."""
    mu, E = _principal_frame(V, vertex_areas(V, F))
    X = (V - mu) @ E
    return float(np.linalg.norm(X.max(axis=0) - X.min(axis=0)))


def _signed_permutations() -> list[np.ndarray]:
    """All 48 signed permutation matrices of 3 axes."""
    out = []
    for perm in itertools.permutations(range(3)):
        for signs in itertools.product((1.0, -1.0), repeat=3):
            P = np.zeros((3, 3))
            P[np.arange(3), perm] = signs
            out.append(P)
    return out


def _farthest_points(V: np.ndarray, k: int, pool: int = 4000) -> np.ndarray:
    """k vertex indices by Euclidean farthest-point sampling, from the vertex nearest the centroid.

    The sampling runs over at most ``pool`` vertices picked by index stride, so it depends on the
    vertex order and the shape only (not on a rotation, translation, scale or the face order).
    """
    cand = np.unique(np.linspace(0, V.shape[0] - 1, min(pool, V.shape[0])).astype(np.int64))
    X = V[cand]
    k = min(k, X.shape[0])
    idx = np.empty(k, np.int64)
    idx[0] = int(np.argmin(np.einsum("ij,ij->i", X - X.mean(axis=0), X - X.mean(axis=0))))
    d = np.einsum("ij,ij->i", X - X[idx[0]], X - X[idx[0]])
    for i in range(1, k):
        idx[i] = int(np.argmax(d))
        D = X - X[idx[i]]
        np.minimum(d, np.einsum("ij,ij->i", D, D), out=d)
    return cand[idx]


def _icp(
    P: np.ndarray, Q: np.ndarray, tree_P, tree_Q, sim: Similarity, iters: int
) -> tuple[Similarity, float]:
    """Symmetric point-to-point similarity ICP of samples P (source) onto Q (target).

    Returns the refined similarity and the RMS of both closest-point distance sets (target units).
    """
    for _ in range(iters):
        _, j = tree_Q.query(sim.apply(P))
        _, i = tree_P.query((Q - sim.t) @ sim.R / sim.s)
        sim = fit_similarity(np.r_[P, P[i]], np.r_[Q[j], Q])
    d1, _ = tree_Q.query(sim.apply(P))
    d2, _ = tree_P.query((Q - sim.t) @ sim.R / sim.s)
    return sim, float(np.sqrt(0.5 * (np.mean(d1**2) + np.mean(sim.s**2 * d2**2))))


def _rotations(E_s: np.ndarray, E_t: np.ndarray) -> list[np.ndarray]:
    """The 24 proper rotations ``E_t P E_sᵀ`` mapping the source's principal axes onto the target's."""
    Rs = [E_t @ P @ E_s.T for P in _signed_permutations()]
    return [R for R in Rs if np.linalg.det(R) > 0]


def _candidates(P, Q, starts: list[Similarity], iters: int, coarse: int = 300, keep: int = 4):
    """ICP from every start on the first ``coarse`` samples (10 iterations); then the ``keep`` best
    distinct results (rotations more than 30° apart) again on all samples (``iters`` iterations).

    Returns the refined similarities and their residuals (target units), best first.
    """
    Pc, Qc = P[:coarse], Q[:coarse]
    tPc, tQc = cKDTree(Pc), cKDTree(Qc)
    out = sorted((_icp(Pc, Qc, tPc, tQc, s, 10) for s in starts), key=lambda o: o[1])
    reps: list[Similarity] = []
    for sim, _ in out:
        if all(_rotation_angle_deg(sim.R, r.R) > _SAME_ROTATION_DEG for r in reps):
            reps.append(sim)
    tP, tQ = cKDTree(P), cKDTree(Q)
    fine = sorted((_icp(P, Q, tP, tQ, s, iters) for s in reps[:keep]), key=lambda o: o[1])
    return [o[0] for o in fine], np.array([o[1] for o in fine])


def _rotation_angle_deg(R1: np.ndarray, R2: np.ndarray) -> float:
    """Angle of the rotation ``R1ᵀ R2`` in degrees."""
    c = np.clip(0.5 * (np.trace(R1.T @ R2) - 1.0), -1.0, 1.0)
    return float(np.degrees(np.arccos(c)))


def _hint_ok(R: np.ndarray, hints: list[np.ndarray]) -> bool:
    """Whether R keeps each hinted axis within 45° of itself (the axis shared by both meshes)."""
    return all(float(h @ R @ h) > np.cos(np.pi / 4) for h in hints)


def _unit_hint(h, name: str) -> np.ndarray:
    """A hint axis as a unit (3,) vector, or raise InputError naming it."""
    a = np.asarray(h, dtype=np.float64).reshape(-1)
    if a.shape != (3,) or not np.all(np.isfinite(a)) or np.linalg.norm(a) == 0:
        raise InputError(f"{name} should be a non-zero 3-vector, got {h!r}")
    return a / np.linalg.norm(a)


def align_meshes(
    V_src, F_src, V_tgt, F_tgt, *, up=None, forward=None, samples: int = _ICP_SAMPLES, iters: int = 30
) -> Alignment:
    """Similarity mapping the source onto the target from the two meshes alone.

    Parameters
    ----------
    V_src, F_src : (n_s, 3) float64, (m_s, 3) int64
    V_tgt, F_tgt : (n_t, 3) float64, (m_t, 3) int64
    up, forward : (3,) array_like, optional
        An axis that points the same way in both meshes' coordinates (e.g. ``(0, 1, 0)`` for two Y-up
        characters). Candidates that turn it by more than 45° are discarded; use it where a symmetry
        of the shapes leaves the orientation ambiguous.
    samples : int
        Points sampled on each surface (Euclidean farthest-point sampling) for the ICP.
    iters : int
        ICP iterations per candidate.

    Returns
    -------
    Alignment

    Notes
    -----
    With area-weighted centroids ``μ``, principal axes ``E`` (columns by decreasing variance) and
    areas ``A``, each candidate starts from ``R₀ = E_t P E_sᵀ``, ``s₀ = √(A_t / A_s)``,
    ``t₀ = μ_t − s₀ R₀ μ_s`` for the 24 signed permutations ``P`` with ``det R₀ = +1``. Each is refined
    by ICP whose every step fits ``fit_similarity`` to the closest points both ways, and scored by
    the symmetric RMS closest-point distance of the samples.
    """
    V_src, F_src = as_mesh(V_src, F_src, "source")
    V_tgt, F_tgt = as_mesh(V_tgt, F_tgt, "target")
    hints = [_unit_hint(h, n) for h, n in ((up, "up"), (forward, "forward")) if h is not None]
    w_s, w_t = vertex_areas(V_src, F_src), vertex_areas(V_tgt, F_tgt)
    mu_s, E_s = _principal_frame(V_src, w_s)
    mu_t, E_t = _principal_frame(V_tgt, w_t)
    s0 = float(np.sqrt(w_t.sum() / w_s.sum()))
    P = V_src[_farthest_points(V_src, samples)]
    Q = V_tgt[_farthest_points(V_tgt, samples)]
    starts = [Similarity(R=R, s=s0, t=mu_t - s0 * R @ mu_s) for R in _rotations(E_s, E_t)]
    if hints:  # the axes the meshes share: their own frames, unrotated, are one more start
        starts = [s for s in starts if _hint_ok(s.R, hints)]
        starts.append(Similarity(R=np.eye(3), s=s0, t=mu_t - s0 * mu_s))
    sims, res = _candidates(P, Q, starts, iters)
    ok = [i for i, s in enumerate(sims) if _hint_ok(s.R, hints)]
    if not ok:
        raise InputError("no candidate alignment keeps the given up/forward axes within 45°")
    sims, res = [sims[i] for i in ok], res[ok] / extent(V_tgt, F_tgt)
    amb = float(res[0] / res[1]) if len(res) > 1 and res[1] > 0 else 0.0
    return Alignment(similarity=sims[0], residual=float(res[0]), ambiguity=amb, residuals=res)


def vertex_normals(V: np.ndarray, F: np.ndarray) -> np.ndarray:
    """Area-weighted unit vertex normals (n, 3); zero where undefined."""
    N = geo.cross_rows(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])
    out = np.stack(
        [np.bincount(F.ravel(), weights=np.repeat(N[:, k], 3), minlength=len(V)) for k in range(3)], 1
    )
    norm = np.linalg.norm(out, axis=1, keepdims=True)
    return np.divide(out, norm, out=np.zeros_like(out), where=norm > 0)


# ----------------------------------------------------------------------------------------------------
# A part onto a whole
# ----------------------------------------------------------------------------------------------------

#: A mesh may be a part of another only if its boundary is at least this share of its extent long (a cut
#: has a rim; a mesh with a few small holes, as the paper's horse, is a whole).
MIN_RIM = 0.25
#: Share of the part's samples that enter each trimmed fit and residual (the rest may lie beyond the
#: whole).
KEEP = 0.9
#: The part's samples keep this far (÷ its extent) from its boundary: a scan's rim is ragged and may
#: reach beyond the whole (hair, the inside of the lips).
RIM = 0.05
#: Part samples per placement in the two rankings, in the coarse ICP and in the fine ICP.
_RANK_POINTS, _COARSE_POINTS, _FINE_POINTS = (24, 64), 150, 400
#: Samples of the last refinement.
_DENSE_POINTS = 1500
#: A hole vertex of the part pairs with a boundary vertex of the whole within this share of the part's
#: size, and all such pairs together weigh this much against the surface's terms in the refinement.
HOLE_TOL, _HOLE_WEIGHT = 0.05, 0.3
#: Placements ranked again on more samples.
_RANK_KEEP = 3000
#: Anchors on the whole where the part's centre is placed, and turns of the part about the normal there.
_ANCHORS, _TURNS = 200, 24
#: Normals are smoothed over this share of the part's size, at its centre and at the whole's anchors.
_NORMAL_RADIUS = 0.2
#: Scales tried: the part's size as this share of the size the areas would give (``√(A_whole/A_part)``,
#: which is right for a whole); 1 down to 0.18 covers parts from all of the whole's area to 3 % of it.
_SCALE_SHARES = (1.0, 0.75, 0.56, 0.42, 0.32, 0.24, 0.18)
#: Placements refined by the coarse ICP, and of those, by the fine one.
_COARSE_KEEP, _FINE_KEEP = 30, 6
#: Two placements differ if their rotations are this far apart (degrees) or their part centres are this
#: share of the part's size apart, or their scales differ by this factor (log).
_DIFFERENT_DEG, _DIFFERENT_SHIFT, _DIFFERENT_LOG_SCALE = 30.0, 0.2, 0.25
#: Residuals are compared with this added (÷ the part's size): two exact fits (a piece of a symmetric
#: whole) are equally good, not in the ratio of their round-off.
_RESIDUAL_FLOOR = 1e-4
#: Distance (÷ the part's size) within which a point counts as covered by the other surface.
_COVER_TOL = 0.03


@dataclass(frozen=True)
class PartialAlignment:
    """Where one mesh lies on another that it covers only partly, found without markers.

    Attributes
    ----------
    similarity : Similarity
        ``x ↦ s R x + t`` from the *source's* coordinates into the target's, whichever is the part.
    part : {"source", "target"}
        Which mesh was taken as the part.
    residual : float
        Trimmed RMS distance of the part's samples to the whole's surface (the closest :data:`KEEP` of
        them) ÷ the part's extent mapped into the whole (the part's own size: shrinking the part does
        not make it smaller).
    ambiguity : float
        ``(residual + 10⁻⁴) / (r₁ + 10⁻⁴)`` with r₁ the residual of the best *different* placement
        (rotation 30° or more apart, or the part's centre 20 % of its size away, or the scale 25 % off),
        both before the last refinement; near 1: another placement fits about as well. 0 if there is none.
    coverage_part, coverage_whole : float
        Area shares of the part within 3 % of the part's size of the whole, and of the whole within that
        distance of the part, under the alignment.
    residuals : (c,) float64
        The residuals of the different placements refined, best first.
    """

    similarity: Similarity
    part: str
    residual: float
    ambiguity: float
    coverage_part: float
    coverage_whole: float
    residuals: np.ndarray


def _stride(n: int, k: int) -> np.ndarray:
    """At most k indices of range(n) by even stride (depends on the order of the vertices only)."""
    return np.unique(np.linspace(0, n - 1, min(k, n)).astype(np.int64))


class _DistanceField:
    """Unsigned distance to a point set, sampled on a grid in its principal frame.

    The grid is symmetric about the centroid along each principal axis, so flipping an axis (the sign
    of a principal axis is arbitrary) gives the same grid. Each grid point holds its distance to the
    nearest grid point that has a point of the set in its cell (a Euclidean distance transform: within
    half a cell diagonal of the true distance); lookups are trilinear, and a point outside the grid gets
    the value at the nearest grid point plus its distance to the grid.
    """

    def __init__(self, X: np.ndarray, w: np.ndarray, cells: int = 64, margin: float = 0.15):
        self.mu, self.E = _principal_frame(X, w)
        Y = (X - self.mu) @ self.E
        half = np.abs(Y).max(axis=0)
        half = half + margin * half.max()
        self.h = 2.0 * half.max() / (cells - 1)
        n = 2 * np.ceil(half / self.h).astype(np.int64) + 1
        self.lo = -0.5 * self.h * (n - 1)
        self.hi = -self.lo
        occupied = np.ones(tuple(n), bool)
        ijk = np.rint((Y - self.lo) / self.h).astype(np.int64)
        occupied[ijk[:, 0], ijk[:, 1], ijk[:, 2]] = False
        self.D = distance_transform_edt(occupied, sampling=self.h)
        self.G = np.gradient(self.D, self.h)  # in the principal frame

    def __call__(self, X: np.ndarray) -> np.ndarray:
        """Distances (...) of points (..., 3)."""
        Y = (X - self.mu) @ self.E
        Yc = np.clip(Y, self.lo, self.hi)
        out = np.linalg.norm(Y - Yc, axis=-1)
        idx = ((Yc - self.lo) / self.h).reshape(-1, 3).T
        return out + map_coordinates(self.D, idx, order=1, mode="nearest").reshape(Y.shape[:-1])

    def nearest(self, X: np.ndarray) -> np.ndarray:
        """Approximate nearest points of the set to points X (..., 3): each moved by its distance down
        the field's gradient (points beyond the grid first to the grid)."""
        Y = (X - self.mu) @ self.E
        Yc = np.clip(Y, self.lo, self.hi)
        idx = ((Yc - self.lo) / self.h).reshape(-1, 3).T
        d = map_coordinates(self.D, idx, order=1, mode="nearest")
        g = np.stack([map_coordinates(G, idx, order=1, mode="nearest") for G in self.G], axis=-1)
        g /= np.maximum(np.linalg.norm(g, axis=-1, keepdims=True), 1e-12)
        Q = Yc.reshape(-1, 3) - d[:, None] * g
        return (Q @ self.E.T + self.mu).reshape(X.shape)


def _tangent_frames(n: np.ndarray, ref: np.ndarray, alt: np.ndarray) -> np.ndarray:
    """Right-handed frames (k, 3, 3), columns ``[u, n × u, n]``, u the projection of ``ref`` onto the
    plane ⊥ n (``alt`` where ``ref`` is nearly parallel to n)."""
    n = n / np.linalg.norm(n, axis=-1, keepdims=True)
    ref = np.broadcast_to(ref, n.shape)
    alt = np.broadcast_to(alt, n.shape)
    r = np.where(np.abs(np.sum(n * ref, axis=-1, keepdims=True)) < 0.9, ref, alt)
    u = r - np.sum(n * r, axis=-1, keepdims=True) * n
    u = u / np.linalg.norm(u, axis=-1, keepdims=True)
    return np.stack([u, np.cross(n, u), n], axis=-1)


@dataclass(frozen=True)
class _Part:
    """What the search needs of the part: samples centred on its centre point, its size, its frame."""

    P: np.ndarray  # (k, 3) farthest-point samples, minus the centre point
    centre: np.ndarray  # (3,) the vertex nearest the area centroid
    extent: float
    area: float
    frame: np.ndarray  # (3, 3) [u, v, n]: n the mean normal (or the least principal axis), u ⊥ n
    axes: np.ndarray  # (3, 3) principal axes
    dense: np.ndarray  # (k', 3) more samples (same rim rule), for the last refinement, not centred
    holes: np.ndarray  # (h, 3) the vertices of its holes (:func:`_holes`), not centred


def _interior(V: np.ndarray, F: np.ndarray, margin: float) -> np.ndarray:
    """Vertices farther than ``margin`` from every boundary vertex (all of them on a closed mesh)."""
    b = boundary_vertices(F)
    if not b.size:
        return np.arange(len(V))
    d, _ = cKDTree(V[b]).query(V, distance_upper_bound=margin)
    return np.flatnonzero(~np.isfinite(d) | (d > margin))


def _part(V: np.ndarray, F: np.ndarray) -> _Part:
    """The part's samples (away from its rim, :data:`RIM`), centre, size and frames."""
    w = vertex_areas(V, F)
    mu, E = _principal_frame(V, w)
    i_c = int(np.argmin(np.linalg.norm(V - mu, axis=1)))
    c = V[i_c]
    N = vertex_normals(V, F)
    ext = extent(V, F)
    n = _smoothed_normals(V, N, w, np.array([i_c]), [_NORMAL_RADIUS * ext])[0][0]
    frame = _tangent_frames(n[None], E[:, 0], E[:, 1])[0]
    used = np.unique(F)
    inner = np.intersect1d(_interior(V, F, RIM * ext), used)
    if inner.size < 0.25 * used.size:  # a narrow part: keep its rim rather than lose most of it
        inner = used
    P = V[inner[_farthest_points(V[inner], _FINE_POINTS)]] - c
    dense = V[inner[_farthest_points(V[inner], _DENSE_POINTS)]]
    return _Part(
        P=P,
        centre=c,
        extent=ext,
        area=float(w.sum()),
        frame=frame,
        axes=E,
        dense=dense,
        holes=V[_holes(V, F)],
    )


def _smoothed_normals(V, N, w, anchors: np.ndarray, radii) -> list[np.ndarray]:
    """Area-weighted mean normal of the whole within each distance r of ``radii`` of each anchor: a
    list of (k, 3) unit normals, one per radius.

    The vertices are first gathered into at most 4000 clusters about vertices picked by index stride
    (each vertex to its nearest centre, normals summed with their areas), so that a large radius
    stays cheap.
    """
    C = _stride(len(V), 4000)
    _, lab = cKDTree(V[C]).query(V)
    M = np.stack([np.bincount(lab, weights=w * N[:, k], minlength=len(C)) for k in range(3)], axis=1)
    tree = cKDTree(V[C])
    out = []
    for r in radii:
        nb = tree.query_ball_point(V[anchors], r)
        m = np.stack([M[b].sum(axis=0) for b in nb])
        out.append(m / np.maximum(np.linalg.norm(m, axis=1, keepdims=True), 1e-300))
    return out


def _placements(part: _Part, V, F, hints) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Rotations (k, 3, 3), scales (k,) and anchor points (k, 3): the part's centre on an anchor.

    At each anchor and scale: the part's normal turned onto the whole's (smoothed over the part's
    size there), either way round, in :data:`_TURNS` turns about it; and the 24 rotations of the
    part's principal axes onto the whole's. With axis hints, only rotations keeping them within 45°,
    and the meshes' own frames (no rotation) at every anchor.
    """
    w = vertex_areas(V, F)
    N = vertex_normals(V, F)
    _, E_w = _principal_frame(V, w)
    A = _farthest_points(V, _ANCHORS)
    th = 2.0 * np.pi * np.arange(_TURNS) / _TURNS
    Rz = np.zeros((_TURNS, 3, 3))
    Rz[:, 0, 0], Rz[:, 0, 1], Rz[:, 1, 0], Rz[:, 1, 1], Rz[:, 2, 2] = (
        np.cos(th),
        -np.sin(th),
        np.sin(th),
        np.cos(th),
        1,
    )
    principal = np.stack(_rotations(part.axes, E_w))
    s_area = np.sqrt(w.sum() / part.area)
    scales = [s_area * f for f in _SCALE_SHARES]
    normals = _smoothed_normals(V, N, w, A, [_NORMAL_RADIUS * s * part.extent for s in scales])
    Rs, ss, Ts = [], [], []
    for s, n_w in zip(scales, normals):
        for sign in (1.0, -1.0):
            B = _tangent_frames(sign * n_w, E_w[:, 0], E_w[:, 1])  # (a, 3, 3)
            R = np.einsum("aij,tjk,lk->atil", B, Rz, part.frame).reshape(-1, 3, 3)
            Rs.append(R)
            Ts.append(np.repeat(V[A], _TURNS, axis=0))
        Rs.append(np.tile(principal, (len(A), 1, 1)))
        Ts.append(np.repeat(V[A], len(principal), axis=0))
        if hints:
            Rs.append(np.tile(np.eye(3), (len(A), 1, 1)))
            Ts.append(V[A])
        ss.append(np.full(sum(len(r) for r in Rs) - sum(len(x) for x in ss), s))
    R, s, T = np.concatenate(Rs), np.concatenate(ss), np.concatenate(Ts)
    if hints:
        ok = np.all([np.einsum("i,kij,j->k", h, R, h) > np.cos(np.pi / 4) for h in hints], axis=0)
        R, s, T = R[ok], s[ok], T[ok]
    return R, s, T


def _rank(field: _DistanceField, part: _Part, R, s, T, points: int, chunk: int = 4096) -> np.ndarray:
    """Trimmed RMS distance (÷ the part's mapped size) of the first ``points`` part samples to the whole
    under each placement (k,), looked up in the whole's distance field."""
    P = part.P[:points]
    n = max(int(KEEP * len(P)), 1)
    out = np.empty(len(R))
    for a in range(0, len(R), chunk):
        b = min(a + chunk, len(R))
        X = s[a:b, None, None] * (P @ R[a:b].transpose(0, 2, 1)) + T[a:b, None, :]
        d = field(X) / (s[a:b, None] * part.extent)
        out[a:b] = np.sqrt(np.mean(np.partition(d**2, n - 1, axis=1)[:, :n], axis=1))
    return out


def _settle(field: _DistanceField, part: _Part, R, s, T, points: int, iters: int = 5):
    """A few point-to-point similarity ICP steps of many placements at once, on the field's nearest
    points (:meth:`_DistanceField.nearest`): the placements (R, s, T) moved into their basins, so that
    ranking them compares fits rather than starting points. Each step fits, per placement, the
    similarity that best maps the closest :data:`KEEP` of its mapped samples onto their nearest points
    (Umeyama's, batched; the scale change clamped to [0.8, 1.25])."""
    P = part.P[:points]
    n = max(int(KEEP * len(P)), 3)
    R, s, T = R.copy(), s.copy(), T.copy()
    for _ in range(iters):
        X = s[:, None, None] * (P @ R.transpose(0, 2, 1)) + T[:, None, :]
        Q = field.nearest(X)
        d = np.linalg.norm(Q - X, axis=-1)
        w = (d <= np.partition(d, n - 1, axis=1)[:, n - 1 : n]).astype(float)
        w /= w.sum(axis=1, keepdims=True)
        mx, mq = np.einsum("kp,kpi->ki", w, X), np.einsum("kp,kpi->ki", w, Q)
        Xc, Qc = X - mx[:, None], Q - mq[:, None]
        U, S, Wt = np.linalg.svd(np.einsum("kp,kpi,kpj->kij", w, Qc, Xc))
        D = np.ones((len(R), 3))
        D[:, 2] = np.sign(np.linalg.det(U @ Wt))
        dR = U @ (D[:, :, None] * Wt)
        var = np.einsum("kp,kp->k", w, np.sum(Xc**2, axis=-1))
        f = np.clip(np.sum(S * D, axis=1) / np.maximum(var, 1e-300), 0.8, 1.25)
        R = dR @ R
        T = f[:, None] * np.einsum("kij,kj->ki", dR, T - mx) + mq
        s = f * s
    return R, s, T


def _different(sims: list, sim: Similarity, part: _Part) -> bool:
    """Whether the placement ``sim`` of the part differs from every one of ``sims``: rotations
    :data:`_DIFFERENT_DEG` apart, or the part's centre :data:`_DIFFERENT_SHIFT` of its mapped size away,
    or scales :data:`_DIFFERENT_LOG_SCALE` apart (log)."""
    c = sim.apply(part.centre[None])[0]
    size = sim.s * part.extent
    for o in sims:
        if (
            _rotation_angle_deg(o.R, sim.R) < _DIFFERENT_DEG
            and np.linalg.norm(o.apply(part.centre[None])[0] - c) < _DIFFERENT_SHIFT * size
            and abs(np.log(o.s / sim.s)) < _DIFFERENT_LOG_SCALE
        ):
            return False
    return True


def _rodrigues(w: np.ndarray) -> np.ndarray:
    """The rotation matrix of a rotation vector (3,)."""
    a = float(np.linalg.norm(w))
    if a < 1e-15:
        return np.eye(3)
    k = w / a
    K = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + np.sin(a) * K + (1.0 - np.cos(a)) * (K @ K)


@dataclass(frozen=True)
class _Whole:
    """What the search needs of the whole: its vertices, normals, a tree on them, its surface."""

    V: np.ndarray
    F: np.ndarray
    N: np.ndarray
    tree: cKDTree
    extent: float
    aabb: object  # libigl's AABB on (V, F), for exact distances
    boundary: np.ndarray  # (b, 3) boundary vertices
    boundary_tree: cKDTree | None


def _whole(V: np.ndarray, F: np.ndarray) -> _Whole:
    import igl

    aabb = igl.AABB()
    aabb.init(V, F)
    B = V[boundary_vertices(F)]
    return _Whole(
        V=V,
        F=F,
        N=vertex_normals(V, F),
        tree=cKDTree(V),
        extent=extent(V, F),
        aabb=aabb,
        boundary=B,
        boundary_tree=cKDTree(B) if len(B) else None,
    )


def _hole_rows(H: np.ndarray, whole: _Whole, sim: Similarity, c: np.ndarray, size: float):
    """Point-to-point rows of the ICP step pairing the part's hole vertices H (mapped by sim) with the
    whole's nearest boundary vertex within :data:`HOLE_TOL` of the part's size: (A, b) with 3 rows
    per pair, or None when fewer than 3 pairs."""
    if not len(H) or whole.boundary_tree is None:
        return None
    X = sim.apply(H)
    d, j = whole.boundary_tree.query(X, distance_upper_bound=HOLE_TOL * size)
    ok = np.isfinite(d)
    if ok.sum() < 3:
        return None
    X, Q = X[ok], whole.boundary[j[ok]]
    Y = X - c
    A = np.concatenate([np.c_[np.cross(Y, e), np.tile(e, (len(Y), 1)), Y @ e] for e in np.eye(3)])
    return A, np.concatenate([-(X - Q) @ e for e in np.eye(3)])


def _icp_part(
    P: np.ndarray, whole: _Whole, sim: Similarity, iters: int, holes=None, extent=1.0
) -> Similarity:
    """Trimmed point-to-plane similarity ICP of part samples P onto the whole.

    Each step pairs every mapped sample with its closest vertex of the whole, keeps the closest
    :data:`KEEP` of the pairs and solves the linearised ``min Σ (n_j · (x_i' − q_j))²`` for a small
    rotation ω, translation δ and scale change σ about the samples' mean c:
    ``x' = (1 + σ)(I + [ω]×)(x − c) + c + δ`` (the scale change clamped to [0.8, 1.25] per step, and
    the scale to within a factor 2 of the start's: the starts' scales are 1.33 apart, and a part that
    keeps shrinking or growing has found no place).
    With ``holes`` (the part's hole vertices), each one within :data:`HOLE_TOL` of the part's
    ``extent`` (in its own units) of a boundary of the whole also adds the point-to-point term
    ``|x' − b|²`` to that boundary vertex b, all of them together weighing :data:`_HOLE_WEIGHT` times
    the surface's terms.
    """
    n = max(int(KEEP * len(P)), 7)
    s0 = sim.s
    for _ in range(iters):
        X = sim.apply(P)
        d, j = whole.tree.query(X)
        k = np.argpartition(d, min(n, len(d)) - 1)[:n]
        X, Q, N = X[k], whole.V[j[k]], whole.N[j[k]]
        c = X.mean(axis=0)
        Y = X - c
        A = np.c_[np.cross(Y, N), N, np.einsum("ij,ij->i", N, Y)]
        b = -np.einsum("ij,ij->i", N, X - Q)
        rows = _hole_rows(holes, whole, sim, c, sim.s * extent) if holes is not None else None
        if rows is not None:
            w = np.sqrt(_HOLE_WEIGHT * len(b) / (len(rows[1]) / 3))
            A, b = np.r_[A, w * rows[0]], np.r_[b, w * rows[1]]
        x = np.linalg.lstsq(A, b, rcond=None)[0]
        f = float(np.clip(1.0 + x[6], 0.8, 1.25))
        f = float(np.clip(f * sim.s, 0.5 * s0, 2.0 * s0) / sim.s)  # within a factor 2 of the start
        dR = _rodrigues(x[:3])
        sim = Similarity(R=dR @ sim.R, s=f * sim.s, t=f * dR @ (sim.t - c) + c + x[3:6])
        if np.linalg.norm(x[:3]) < 1e-6 and abs(x[6]) < 1e-6 and np.linalg.norm(x[3:6]) < 1e-6 * whole.extent:
            break
    return sim


def _surface_distances(whole: _Whole, X: np.ndarray) -> np.ndarray:
    """Exact distances of points X (k, 3) to the whole's surface (libigl's AABB)."""
    d2 = whole.aabb.squared_distance(whole.V, whole.F, np.ascontiguousarray(X))[0]
    return np.sqrt(np.maximum(d2, 0.0))


def _trimmed_residual(part: _Part, whole: _Whole, sim: Similarity) -> float:
    """Trimmed RMS surface distance of the part's samples ÷ the part's mapped size."""
    d = _surface_distances(whole, sim.apply(part.P + part.centre))
    n = max(int(KEEP * len(d)), 1)
    return float(np.sqrt(np.mean(np.partition(d**2, n - 1)[:n])) / (sim.s * part.extent))


def _refine(part: _Part, whole: _Whole, starts: list, points: int, iters: int, keep: int):
    """ICP from each start on the first ``points`` part samples; the ``keep`` best *different* results
    (:func:`_different`) with their trimmed residuals, best first."""
    P = part.P[:points] + part.centre
    out = []
    for st in starts:
        sim = _icp_part(P, whole, st, iters)
        if sim.s > 0 and np.isfinite(sim.s):
            out.append((_trimmed_residual(part, whole, sim), sim))
    out.sort(key=lambda o: o[0])
    kept: list = []
    for r, sim in out:
        if _different([o[1] for o in kept], sim, part):
            kept.append((r, sim))
        if len(kept) == keep:
            break
    return kept


def _covered(d: np.ndarray, w: np.ndarray, tol: float) -> float:
    """Area share (weights w) of the points whose distance d is within tol."""
    return float(w[d <= tol].sum() / w.sum())


def _coverages(V_p, F_p, whole: _Whole, sim: Similarity, part: _Part) -> tuple[float, float]:
    """Area shares of the part near the whole and of the whole near the part (:data:`_COVER_TOL`)."""
    import igl

    tol = _COVER_TOL * sim.s * part.extent
    X = sim.apply(V_p)
    i, j = _stride(len(X), 5000), _stride(len(whole.V), 5000)
    c_p = _covered(_surface_distances(whole, X[i]), vertex_areas(V_p, F_p)[i], tol)
    d2 = igl.point_mesh_squared_distance(whole.V[j], np.ascontiguousarray(X), F_p)[0]
    c_w = _covered(np.sqrt(np.maximum(d2, 0.0)), vertex_areas(whole.V, whole.F)[j], tol)
    return c_p, c_w


def inverse(sim: Similarity) -> Similarity:
    """``y ↦ (Rᵀ (y − t)) / s``, the inverse similarity."""
    return Similarity(R=sim.R.T, s=1.0 / sim.s, t=-(sim.R.T @ sim.t) / sim.s)


def align_part(V_part, F_part, V_whole, F_whole, *, up=None, forward=None) -> PartialAlignment:
    """Where a mesh lies on a larger one that it covers only partly: a similarity found without markers.

    Parameters
    ----------
    V_part, F_part : (n_p, 3) float64, (m_p, 3) int64
        The part (a face mask, a hand, a torso scan); taken as the source.
    V_whole, F_whole : (n_w, 3) float64, (m_w, 3) int64
        The whole (a head, an arm, a body); taken as the target.
    up, forward : (3,) array_like, optional
        An axis that points the same way in both meshes' coordinates; placements that turn it by more
        than 45° are discarded, and the unrotated frame is tried at every anchor.

    Returns
    -------
    PartialAlignment
        With ``part="source"``: the similarity maps the part into the whole's coordinates.

    Notes
    -----
    The part's samples ``p_i`` are placed with their centre ``c`` (the vertex nearest the area
    centroid) on each of 200 farthest-point anchors ``a`` of the whole, at scales
    ``s = f √(A_w / A_p)`` for the shares ``f`` of :data:`_SCALE_SHARES`, turned so that the part's
    mean normal meets the whole's normal at ``a`` (smoothed over the part's size, either way round) in
    24 turns about it, or by the 24 rotations of principal axes ``E_w P E_pᵀ``. Each placement
    ``x_i = s R (p_i − c) + a`` is ranked by the trimmed RMS ``√(mean of the smallest 80 % of
    d(x_i)²) / (s ℓ_p)``, with ``d`` looked up in a distance field of the whole and ``ℓ_p`` the part's
    extent; dividing by the part's mapped size ``s ℓ_p`` keeps a shrunken part from fitting anywhere.
    The 30 best different placements are refined by a trimmed point-to-plane similarity ICP (Chen &
    Medioni 1992; Chetverikov et al. 2002) on 150 samples, the 6 best different results again on 400,
    and scored by the same trimmed residual with exact surface distances.
    """
    V_p, F_p = as_mesh(V_part, F_part, "part")
    V_w, F_w = as_mesh(V_whole, F_whole, "whole")
    hints = [_unit_hint(h, n) for h, n in ((up, "up"), (forward, "forward")) if h is not None]
    part = _part(V_p, F_p)
    whole = _whole(V_w, F_w)
    R, s, T = _placements(part, V_w, F_w, hints)
    field = _DistanceField(V_w, vertex_areas(V_w, F_w))
    # Ranked on a few samples first; the best share settled into their basins and ranked again on more.
    best = np.argsort(_rank(field, part, R, s, T, _RANK_POINTS[0]), kind="stable")[:_RANK_KEEP]
    R, s, T = _settle(field, part, R[best], s[best], T[best], _RANK_POINTS[0])
    score = _rank(field, part, R, s, T, _RANK_POINTS[1])
    starts: list = []
    for i in np.argsort(score, kind="stable"):
        sim = Similarity(R=R[i], s=float(s[i]), t=T[i] - s[i] * R[i] @ part.centre)
        if _different(starts, sim, part):
            starts.append(sim)
        if len(starts) == _COARSE_KEEP:
            break
    coarse = _refine(part, whole, starts, _COARSE_POINTS, 10, _FINE_KEEP)
    fine = _refine(part, whole, [o[1] for o in coarse], _FINE_POINTS, 30, _FINE_KEEP)
    fine = [o for o in fine if _hint_ok(o[1].R, hints)]
    if not fine:
        raise InputError("no placement of the part keeps the given up/forward axes within 45°")
    res = np.array([o[0] for o in fine])
    amb = float((res[0] + _RESIDUAL_FLOOR) / (res[1] + _RESIDUAL_FLOOR)) if len(res) > 1 else 0.0
    # The best placement, refined on more samples with the holes' pairs (the ambiguity compares the
    # placements before this step, all refined alike).
    sim = _icp_part(part.dense, whole, fine[0][1], 30, holes=part.holes, extent=part.extent)
    res[0] = _trimmed_residual(part, whole, sim)
    c_p, c_w = _coverages(V_p, F_p, whole, sim, part)
    return PartialAlignment(
        similarity=sim,
        part="source",
        residual=float(res[0]),
        ambiguity=amb,
        coverage_part=c_p,
        coverage_whole=c_w,
        residuals=res,
    )


def align_partial(V_src, F_src, V_tgt, F_tgt, *, up=None, forward=None) -> PartialAlignment:
    """:func:`align_part` with either mesh as the part; the one whose part fits best.

    Only a mesh that :func:`could_be_part` is tried as the part (a closed surface is no part of another).

    Parameters
    ----------
    V_src, F_src, V_tgt, F_tgt
        Source and target meshes.
    up, forward : (3,) array_like, optional
        Axis hints (:func:`align_part`).

    Returns
    -------
    PartialAlignment
        ``similarity`` maps the source into the target's coordinates; ``part`` says which was the part.

    Raises
    ------
    InputError
        When neither mesh could be a part.
    """
    V_src, F_src = as_mesh(V_src, F_src, "source")
    V_tgt, F_tgt = as_mesh(V_tgt, F_tgt, "target")
    out = []
    if could_be_part(V_src, F_src):
        out.append(align_part(V_src, F_src, V_tgt, F_tgt, up=up, forward=forward))
    if could_be_part(V_tgt, F_tgt):
        a = align_part(V_tgt, F_tgt, V_src, F_src, up=up, forward=forward)
        out.append(
            PartialAlignment(
                similarity=inverse(a.similarity),
                part="target",
                residual=a.residual,
                ambiguity=a.ambiguity,
                coverage_part=a.coverage_part,
                coverage_whole=a.coverage_whole,
                residuals=a.residuals,
            )
        )
    if not out:
        raise InputError(
            f"neither mesh has a boundary of {MIN_RIM} of its extent or more, so neither can be a part of the other"
        )
    return min(out, key=lambda a: a.residual)


def _boundary_edges(F: np.ndarray) -> np.ndarray:
    """Edges (k, 2) that belong to one triangle only, each as (smaller, larger) vertex."""
    E = np.sort(np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]]), axis=1)
    n = int(F.max()) + 1 if F.size else 1
    u, counts = np.unique(E[:, 0] * n + E[:, 1], return_counts=True)
    once = u[counts == 1]
    return np.c_[once // n, once % n].astype(np.int64)


def boundary_vertices(F: np.ndarray) -> np.ndarray:
    """Vertices on an edge that belongs to one triangle only (sorted, int64)."""
    return np.unique(_boundary_edges(F)).astype(np.int64)


def boundary_pieces(V: np.ndarray, F: np.ndarray) -> list[np.ndarray]:
    """The connected pieces of a mesh's boundary as vertex arrays, longest first (by edge length)."""
    E = _boundary_edges(F)
    if not len(E):
        return []
    n = len(V)
    G = sp.coo_matrix((np.ones(len(E)), (E[:, 0], E[:, 1])), shape=(n, n))
    k, lab = connected_components(G, directed=False)
    length = np.bincount(lab[E[:, 0]], weights=np.linalg.norm(V[E[:, 0]] - V[E[:, 1]], axis=1), minlength=k)
    on = np.unique(E)
    pieces = [on[lab[on] == c] for c in np.argsort(-length, kind="stable") if length[c] > 0]
    return [p.astype(np.int64) for p in pieces]


def _holes(V: np.ndarray, F: np.ndarray) -> np.ndarray:
    """Vertices of the part's holes: every connected piece of its boundary but the longest (the rim).

    A mask's rim is where the scan ends; a hole inside it (a mouth slit, an eye) is a feature that
    the whole may have too. Vertices (k,) int64; empty with fewer than two boundary pieces.
    """
    pieces = boundary_pieces(V, F)
    return np.concatenate(pieces[1:]) if len(pieces) > 1 else np.zeros(0, np.int64)


def could_be_part(V: np.ndarray, F: np.ndarray) -> bool:
    """Whether a mesh may be a part cut from a larger surface: its boundary is at least
    :data:`MIN_RIM` of its extent long (a closed mesh, or one with a few small holes, is not).

    Examples
    --------
    >>> from deftransfer import datasets
    >>> h = datasets.load_horse()
    >>> could_be_part(h.V, h.F), could_be_part(h.V, h.F[h.V[h.F[:, 0], 2] > 0])
    (False, True)
    """
    E = _boundary_edges(F)
    length = float(np.linalg.norm(V[E[:, 0]] - V[E[:, 1]], axis=1).sum()) if len(E) else 0.0
    return length >= MIN_RIM * extent(V, F)
