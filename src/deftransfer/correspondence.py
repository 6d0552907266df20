"""Triangle correspondence from a few marker pairs (paper §5).

The source mesh is deformed onto the target: per-triangle affine transforms that are smooth
(E_S), close to the identity (E_I) and pull the source vertices to the closest valid point of the
target surface (E_C), with the markers as constraints, over a schedule of rising closest-point
weights. Then triangles are matched both ways by closest compatible centroid.

Steps, each a function of its own:

1. :func:`fit_similarity` pre-aligns the source to the target from the markers and
   :func:`compute_correspondence` expresses both in a unit where the target's bounding-box diagonal
   is 1, so weights and thresholds do not depend on the meshes' units;
2. :class:`CorrespondenceSolver` factors the fixed part of the energy once and deforms the source;
3. :func:`match_triangles` pairs triangles of the deformed source and of the target.

References
----------
.. [1] R. W. Sumner and J. Popović, "Deformation Transfer for Triangle Meshes", ACM Transactions on
   Graphics 23(3) (SIGGRAPH 2004), §5, eq. 11-13.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass, field

import igl
import numpy as np
import scipy.sparse as sp
from scipy.spatial import cKDTree
from threadpoolctl import threadpool_limits

from . import geometry as geo
from ._checks import InputError, as_mesh, check_coordinate_range
from ._closest import (
    HintedTree,
    closest_valid_points,
    morton_order,
    overlaps,
    target_aabb,
    vertex_face_incidence,
    vertex_normals,
)
from .geometry import nearest_compatible_faces as _nearest_compatible
from .geometry import pair_coverage
from .linalg import CholeskyFactor, default_backend
from .markers import validate_markers

#: The correspondence factors once per weight level and solves three columns: CHOLMOD's supernodal
#: factorization (reused symbolic analysis, one solve for x, y, z) does that fastest; cholespy, then
#: scipy, otherwise.
_FACTOR_PREFERENCE = ("cholmod", "cholespy", "scipy")

#: The energies of an iteration that no progress callback asked for.
_NO_ENERGIES = (float("nan"),) * 3

__all__ = [
    "CorrespondenceParams",
    "IterationStats",
    "Similarity",
    "CorrespondenceResult",
    "CorrespondenceSolver",
    "fit_similarity",
    "closest_valid_points",
    "match_triangles",
    "projects_on_boundary",
    "pair_coverage",
    "check_correspondence_inputs",
    "compute_correspondence",
]


@dataclass(frozen=True)
class CorrespondenceParams:
    """Weights and schedule of the correspondence solve; the defaults are the documented ones.

    Attributes
    ----------
    w_S : float
        Smoothness weight (paper: 1.0).
    w_I : float
        Identity weight (paper: 0.001).
    w_C : tuple of float
        Closest-point weights, one per level, after a first solve with w_C = 0 (paper: 1 → 5000).
        Default: 1, 10, 100, 1000, 5000.
    resolves : int or tuple of int
        Closest-point updates (re-solves) per w_C level, the factor of the level reused. The deformed
        source has to slide along the target to settle; one solve per level leaves it stuck, and the
        high levels need the most. Default: 1, 1, 4, 12, 10 (29 solves in all; on horse → camel 0.0090
        mean RMS against the paper's results, scripts/validation/validate_paper.py). One solve per level, with
        hard markers, gives 0.0151.
    markers : {"soft", "hard"}
        Hard markers are eliminated from the system (the paper); soft ones are pulled with weight
        ``w_M`` and so can give way where a marker is placed inaccurately.
    w_M : float
        Weight of a soft marker (per marker, against the per-vertex closest-point weight).
    match_threshold : float
        Largest centroid distance of a matched triangle pair, as a fraction of the target's
        bounding-box diagonal.
    candidates : int
        Nearest target triangles examined when the closest point's normal is not compatible, and
        when matching triangles.
    anderson : int
        History length of the Anderson acceleration of the re-solves within a level (0: off).
    reject_boundary : bool
        When a target triangle looks for its closest source triangle, drop the match if the
        target centroid's closest point on the deformed source lies on the source's boundary: that
        part of the target lies beyond the source's edge (a face mask onto a full head), and the
        triangle is left unmatched rather than given the deformation of the rim
        (:func:`match_triangles`). A closed source has no boundary, so this changes nothing there.
    """

    w_S: float = 1.0
    w_I: float = 0.001
    w_C: tuple = (1.0, 10.0, 100.0, 1000.0, 5000.0)
    resolves: tuple = (1, 1, 4, 12, 10)
    markers: str = "soft"
    w_M: float = 100.0
    match_threshold: float = 0.05
    candidates: int = 64
    anderson: int = 5
    reject_boundary: bool = True

    def __post_init__(self):
        if self.markers not in ("soft", "hard"):
            raise InputError(f"markers should be 'soft' or 'hard', got {self.markers!r}")
        for name in ("w_S", "w_I", "w_M", "match_threshold"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise InputError(f"{name} should be a positive number, got {v!r}")
        wc = tuple(float(x) for x in self.w_C)
        if not all(np.isfinite(x) and x > 0 for x in wc):
            raise InputError(f"w_C should be positive numbers, got {self.w_C!r}")
        object.__setattr__(self, "w_C", wc)
        r = (self.resolves,) * len(wc) if np.ndim(self.resolves) == 0 else tuple(self.resolves)
        if len(r) != len(wc) or any(int(x) != x or x < 1 for x in r):
            raise InputError(
                f"resolves should be a whole number ≥ 1 or one per w_C level, got {self.resolves!r}"
            )
        object.__setattr__(self, "resolves", tuple(int(x) for x in r))
        if int(self.candidates) < 1:
            raise InputError("candidates should be at least 1")


@dataclass(frozen=True)
class IterationStats:
    """One solve of the correspondence schedule: its level and w_C, the energy terms after the solve
    (E_C without its weight; computed only for a progress callback, NaN without one), the share of
    vertices with a valid closest point, their mean distance to it, and the time, whole and by part
    (closest points, factorization, solve)."""

    level: int
    w_C: float
    resolve: int
    E_S: float
    E_I: float
    E_C: float
    valid_fraction: float
    mean_distance: float
    time_s: float
    closest_s: float = 0.0
    factor_s: float = 0.0
    solve_s: float = 0.0


@dataclass(frozen=True)
class Similarity:
    """``x ↦ s R x + t`` (rotation R, uniform scale s, translation t)."""

    R: np.ndarray
    s: float
    t: np.ndarray

    def apply(self, V: np.ndarray) -> np.ndarray:
        """Apply to points (n, 3)."""
        return self.s * V @ self.R.T + self.t


@dataclass(frozen=True)
class CorrespondenceResult:
    """The result of :func:`compute_correspondence`.

    Attributes
    ----------
    pairs : (k, 2) int64
        (source face, target face), sorted, unique.
    V_src_deformed : (n_s, 3) float64
        The source deformed onto the target, in the target's coordinates.
    similarity : Similarity
        The marker pre-alignment of the source into the target's coordinates.
    coverage_source, coverage_target : float
        Share of source / target triangles in at least one pair.
    marker_rms_before, marker_rms_after : float
        RMS marker distance (source marker vertex to target marker vertex) before and after the
        pre-alignment, ÷ the target's bounding-box diagonal.
    marker_rms_deformed : float
        The same on the deformed source (0 for hard markers).
    iterations : list of IterationStats
    time_s : float
        Whole correspondence, pre-alignment to matching.
    params : CorrespondenceParams
    timings : dict
        Seconds by stage: ``setup_s`` (operators, fixed normal matrix, AABB), ``solve_s`` (the
        schedule), ``match_s`` (triangle matching).
    """

    pairs: np.ndarray
    V_src_deformed: np.ndarray
    similarity: Similarity
    coverage_source: float
    coverage_target: float
    marker_rms_before: float
    marker_rms_after: float
    marker_rms_deformed: float
    iterations: list = field(default_factory=list)
    time_s: float = 0.0
    params: CorrespondenceParams = field(default_factory=CorrespondenceParams)
    timings: dict = field(default_factory=dict)

    def stats(self) -> dict:
        """A JSON-ready summary."""
        return {
            "time_s": self.time_s,
            "n_pairs": int(self.pairs.shape[0]),
            "coverage_source": self.coverage_source,
            "coverage_target": self.coverage_target,
            "marker_rms_before": self.marker_rms_before,
            "marker_rms_after": self.marker_rms_after,
            "marker_rms_deformed": self.marker_rms_deformed,
            "iterations": [asdict(it) for it in self.iterations],
            "params": asdict(self.params),
            "timings": dict(self.timings),
        }


def fit_similarity(P: np.ndarray, Q: np.ndarray) -> Similarity:
    """Least-squares similarity ``Q ≈ s R P + t`` (Umeyama 1991), a proper rotation.

    Parameters
    ----------
    P, Q : (l, 3) float64
        Corresponding points, l ≥ 3 and not all collinear.

    Notes
    -----
    With centred points ``P̄, Q̄`` and ``Σ = Q̄ᵀ P̄ / l = U D Wᵀ``: ``R = U diag(1, 1, det(U Wᵀ)) Wᵀ``,
    ``s = tr(diag(d) D) / σ_P²``, ``t = μ_Q − s R μ_P``.

    Examples
    --------
    >>> import numpy as np
    >>> P = np.eye(3); Q = 2 * P + 1
    >>> S = fit_similarity(np.r_[P, [[0, 0, 0]]], np.r_[Q, [[1, 1, 1]]])
    >>> round(S.s, 12), np.allclose(S.R, np.eye(3))
    (2.0, True)
    """
    mp, mq = P.mean(axis=0), Q.mean(axis=0)
    Pc, Qc = P - mp, Q - mq
    var_p = float(np.mean(np.sum(Pc**2, axis=1)))
    if P.shape[0] < 3 or var_p <= 0:
        raise InputError("at least 3 distinct markers are needed to align the meshes")
    U, D, Wt = np.linalg.svd(Qc.T @ Pc / P.shape[0])
    d = np.ones(3)
    if np.linalg.det(U @ Wt) < 0:
        d[2] = -1.0
    R = U @ np.diag(d) @ Wt
    s = float(np.sum(D * d) / var_p)
    if not s > 0:
        raise InputError("the markers do not determine an alignment (they are collinear or coincident)")
    return Similarity(R=R, s=s, t=mq - s * R @ mp)


class CorrespondenceSolver:
    """Deform a source mesh onto a target surface (Sumner & Popović 2004, §5), factor reused per level.

    The unknowns are the deformed source vertices and one fourth vertex per source triangle. The
    fixed part of the normal matrix, ``w_S A_Sᵀ A_S + w_I A_Iᵀ A_I`` (+ soft markers), is assembled once;
    each w_C level adds ``w_C`` on the diagonal of the vertices whose closest point is valid at the
    level's start and is factored once; its re-solves update only the closest points (right-hand side).
    A vertex whose closest point turns invalid during a level is held where it is for the rest of it.

    Parameters
    ----------
    V_src : (n_s, 3) float64
        Source rest pose, already in the working frame (aligned and scaled).
    F_src : (m_s, 3) int64
    V_tgt : (n_t, 3) float64
        Target surface in the same frame.
    F_tgt : (m_t, 3) int64
    markers : (l, 2) int64
        (source vertex, target vertex) pairs.
    params : CorrespondenceParams

    Attributes
    ----------
    centroid_tree : scipy.spatial.cKDTree
        On the target's face centroids (the fallback of the closest-point queries; the matching
        reuses it).
    setup_s : float
        Time of the setup (operators, normal matrix, target queries), wall clock. The first
        factorization and solve (w_C = 0) run during it (on a second thread from 100,000
        unknowns) and are timed in the first :class:`IterationStats` as well.
    backend : str
        The factorization backend (:mod:`deftransfer.linalg`).

    Notes
    -----
    With ``T_j`` the transform of source triangle j (linear in the unknowns, eq. 5-8 of the paper)
    and ``c_i`` the closest valid target point of deformed vertex ``ṽ_i``:

    .. math:: E = w_S \\sum_{i \\sim j} \\lVert T_i - T_j \\rVert_F^2 + w_I \\sum_j \\lVert T_j - I \\rVert_F^2
              + w_C \\sum_i \\lVert ṽ_i - c_i \\rVert^2 \\;(+\\; w_M \\sum_{markers} \\lVert ṽ_s - v_t \\rVert^2)

    where ``i ∼ j`` runs over triangles sharing an edge. x, y and z share the matrix.
    """

    def __init__(self, V_src, F_src, V_tgt, F_tgt, markers, params: CorrespondenceParams | None = None):
        self.params = params or CorrespondenceParams()
        self.V_src, self.F_src, self.V_tgt, self.F_tgt = V_src, F_src, V_tgt, F_tgt
        self.markers = markers
        n, m = V_src.shape[0], F_src.shape[0]
        self.n, self.m, self.N = n, m, n + m
        pr = self.params
        t0 = time.perf_counter()
        A = geo.frame_operator(V_src, F_src)  # (3m, N)
        adj = _edge_adjacency(F_src, n)
        rows_i = (3 * adj[:, 0][:, None] + np.arange(3)).ravel()
        rows_j = (3 * adj[:, 1][:, None] + np.arange(3)).ravel()
        A_S = (A[rows_i] - A[rows_j]).tocsr()
        self._adj, self._A_I = adj, A
        K0 = pr.w_S * (A_S.T @ A_S) + pr.w_I * (A.T @ A)
        # Identity target: row 3j+l of A applied to coordinate c should be δ_lc.
        I_rhs = np.zeros((3 * m, 3))
        I_rhs[np.arange(3 * m), np.tile(np.arange(3), m)] = 1.0
        self._I_rhs = I_rhs
        b0 = pr.w_I * (A.T @ I_rhs)
        self._marker_src = markers[:, 0]
        self._marker_pos = V_tgt[markers[:, 1]]
        if pr.markers == "soft":
            K0 = K0 + sp.coo_matrix(
                (np.full(len(markers), pr.w_M), (self._marker_src, self._marker_src)), shape=(self.N, self.N)
            )
            b0 = b0.copy()
            b0[self._marker_src] += pr.w_M * self._marker_pos
            self._free = np.arange(self.N)
        else:
            free = np.ones(self.N, bool)
            free[self._marker_src] = False
            self._free = np.flatnonzero(free)
        K0 = K0.tocsc()
        self._K0, self._b0 = K0, b0
        if pr.markers == "hard":
            fixed = self._marker_src
            self._Kfc = K0[self._free][:, fixed].tocsr()
            self._b0 = b0[self._free] - self._Kfc @ self._marker_pos
            self._K0 = K0[self._free][:, self._free].tocsc()
        self._K0.sort_indices()
        # On a large system (overlaps) the first factorization and solve (w_C = 0) run on a second
        # thread while this one builds the target's query structures (CHOLMOD, called through
        # ctypes, does not hold the GIL).
        backend = default_backend(_FACTOR_PREFERENCE)
        overlap = overlaps(self._K0.shape[0])
        with threadpool_limits(limits=1, user_api="blas"), ThreadPoolExecutor(1) as ex:
            first = ex.submit(_factor_and_solve, self._K0, self._b0, backend) if overlap else None
            self._diag_pos = _diagonal_positions(self._K0)
            self._incid = vertex_face_incidence(F_src, n)
            self._order = morton_order(V_src)  # the order of the closest-point queries
            # Free-row index of each vertex (-1 if eliminated).
            self._row = -np.ones(self.N, np.int64)
            self._row[self._free] = np.arange(self._free.size)
            # Surface queries on the target: built once (the target does not move).
            self._tn = geo.face_normals(V_tgt, F_tgt)
            # Unshrunk node boxes: the fallback's queries, off the surface, run a third faster
            # (docs/performance.md).
            self.centroid_tree = cKDTree(V_tgt[F_tgt].mean(axis=1), balanced_tree=False, compact_nodes=False)
            self._tgt_incid = vertex_face_incidence(F_tgt, V_tgt.shape[0])
            # Last: libigl holds the GIL while it builds the tree, and the other thread needs it to
            # prepare the factorization (its factorization proper does not).
            self._tree = target_aabb(V_tgt, F_tgt)
            self._hint = None  # the faces the next closest-point query starts from (_closest)
            self._first = first.result() if overlap else _factor_and_solve(self._K0, self._b0, backend)
        self.backend = self._first[0].backend
        self.setup_s = time.perf_counter() - t0

    def _full(self, y: np.ndarray) -> np.ndarray:
        """All unknowns (N, 3) from the free ones."""
        if self.params.markers == "soft":
            return y
        x = np.empty((self.N, 3))
        x[self._free] = y
        x[self._marker_src] = self._marker_pos
        return x

    def energies(self, x: np.ndarray, C=None, valid=None):
        """(E_S, E_I, E_C) of the unknowns x (N, 3), the E_C part without its weight."""
        T = self._A_I @ x  # (3m, 3): every triangle's transform, once
        e_i = float(np.sum((T - self._I_rhs) ** 2))
        T = T.reshape(self.m, 9)
        D = np.take(T, self._adj[:, 0], axis=0)
        D -= np.take(T, self._adj[:, 1], axis=0)
        e_s = float(np.einsum("ij,ij->", D, D))
        e_c = 0.0 if C is None else float(np.sum((x[: self.n][valid] - C[valid]) ** 2))
        return e_s, e_i, e_c

    def _accelerate(self, Vq: np.ndarray, G: np.ndarray, hist: _AndersonHistory) -> np.ndarray:
        """Next query positions for the fixed-point map ``G(Vq)`` (solve with the closest points of Vq).

        Anderson acceleration (type II, history ``params.anderson``): with residuals ``f = G − Vq``,
        take ``G_k − ΔG γ`` where ``γ`` minimises ``‖f_k − ΔF γ‖``. Closest-point iterations creep
        along the surface; extrapolating over the last few steps moves the mesh there in far fewer
        solves. The history restarts when the residual grows (a safeguard against the closest-point
        map's jumps). With ``anderson=0`` this is the plain iteration ``Vq ← G``.
        """
        if self.params.anderson <= 0:
            return G
        g = G.ravel()
        f = g - Vq.ravel()
        if not hist.push(f, g):
            return G
        gamma = _regularized_solve(hist.gram, np.array([d @ f for d in hist.dF]))
        out = g.copy()
        for c, d in zip(gamma, hist.dG):
            out -= c * d
        return out.reshape(G.shape)

    def solve(self, progress: Callable[[IterationStats], None] | None = None):
        """Run the schedule; return the deformed source vertices (n_s, 3) and the iteration stats.

        The energies of the stats are computed only when ``progress`` is given (NaN otherwise).
        """
        return self._solve(progress)

    def _closest(self, V: np.ndarray):
        """Closest valid target points of the deformed source vertices V (n_s, 3).

        The vertices are queried in the Morton order of the source's rest pose (``_order``): each
        answer is the same in any order, and nearby queries in a row walk the same part of the
        target's trees (maintainers/design.md). Each query starts from the vertex's closest face of
        the last call (:class:`HintedTree`; the first call has none).
        """
        o = self._order
        P, N = np.take(V, o, axis=0), np.take(vertex_normals(V, self.F_src, self._incid), o, axis=0)
        if isinstance(self._tree, HintedTree):
            Co, _, valid_o, self._hint = self._tree.closest_valid(
                P, N, self._tn, self._tgt_incid, self.params.candidates, self._hint
            )  # the closest faces are where the next query starts (in the same order)
        else:
            Co, _, valid_o = closest_valid_points(
                P, N, self.V_tgt, self.F_tgt, self._tree, self._tn, self.centroid_tree,
                self.params.candidates, self._tgt_incid,
            )  # fmt: skip
        C, valid = np.empty_like(Co), np.empty_like(valid_o)
        C[o], valid[o] = Co, valid_o
        return C, valid

    def _solve(self, progress):
        pr = self.params
        stats = []
        clock = time.perf_counter
        t0 = clock()
        # The factor and solution of w_C = 0 from the setup (a second run factors K0 again).
        fac, y, t_fac, t_sol = self._first or _factor_and_solve(self._K0, self._b0, self.backend)
        self._first = None
        x = self._full(y)
        e = self.energies(x) if progress else _NO_ENERGIES
        stats.append(IterationStats(0, 0.0, 0, *e, 0.0, float("nan"), t_fac + t_sol, 0.0, t_fac, t_sol))
        if progress:
            progress(stats[-1])
        rows_of = self._row[np.arange(self.n)]
        for level, wc in enumerate(pr.w_C, start=1):
            Vq = x[: self.n]  # where the closest points are queried
            hist = _AndersonHistory(pr.anderson)
            for r in range(pr.resolves[level - 1]):
                t0 = clock()
                Cn, valid = self._closest(Vq)
                t1 = clock()
                if r == 0:
                    # The level's matrix: w_C on the vertices whose closest point is valid now.
                    active = valid.copy()
                    if pr.markers == "hard":
                        active[self._marker_src] = False
                    rows = rows_of[active]
                    K = self._K0.copy()
                    K.data[self._diag_pos[rows]] += wc  # same pattern: the symbolic analysis is reused
                    fac.refactor(K)
                    C = Cn
                else:
                    # Vertices active in this level's matrix whose point turned invalid stay put.
                    C = np.where(valid[:, None], Cn, Vq)
                t2 = clock()
                b = self._b0.copy()
                b[rows] += wc * C[active]
                x = self._full(fac.solve(b))
                t3 = clock()
                Vq = self._accelerate(Vq, x[: self.n], hist)
                e = self.energies(x, C, active & valid) if progress else _NO_ENERGIES
                dist = (
                    float(np.mean(np.linalg.norm(x[: self.n][active] - C[active], axis=1)))
                    if active.any()
                    else 0.0
                )
                stats.append(
                    IterationStats(
                        level, wc, r, *e, float(valid.mean()), dist, clock() - t0, t1 - t0, t2 - t1, t3 - t2
                    )
                )
                if progress:
                    progress(stats[-1])
        return x[: self.n].copy(), stats


def _factor_and_solve(K: sp.csc_matrix, b: np.ndarray, backend: str):
    """Factor K and solve ``K y = b``: (factor, y, seconds factoring, seconds solving)."""
    t0 = time.perf_counter()
    fac = CholeskyFactor(K, backend)
    t1 = time.perf_counter()
    y = fac.solve(b)
    return fac, y, t1 - t0, time.perf_counter() - t1


class _AndersonHistory:
    """The last ``m`` differences of the residuals ``ΔF`` and of the map's values ``ΔG`` of an
    Anderson iteration (:meth:`CorrespondenceSolver._accelerate`), with their Gram matrix
    ``ΔF ΔFᵀ`` kept up to date one row at a time (each step costs O(m) dot products, not a rebuild
    of the history and its product)."""

    def __init__(self, m: int):
        self.m = int(m)
        self.dF: list = []
        self.dG: list = []
        self.gram = np.zeros((0, 0))
        self._last = None  # (f, g, f·f) of the previous step

    def push(self, f: np.ndarray, g: np.ndarray) -> bool:
        """Add a step's residual f and value g (1-D); False if there is no difference to use yet.

        The history restarts when the residual grows: ``f·f`` above the previous step's.
        """
        ff = float(f @ f)
        if self._last is not None and ff > self._last[2]:
            self.dF, self.dG, self.gram, self._last = [], [], np.zeros((0, 0)), None
        if self._last is not None:
            df, dg = f - self._last[0], g - self._last[1]
            row = np.array([d @ df for d in self.dF] + [df @ df])
            k = len(self.dF)
            gram = np.empty((k + 1, k + 1))
            gram[:k, :k], gram[k, :], gram[:, k] = self.gram, row, row
            self.dF.append(df)
            self.dG.append(dg)
            self.gram = gram
            if k + 1 > self.m:
                del self.dF[0], self.dG[0]
                self.gram = self.gram[1:, 1:]
        self._last = (f, g, ff)
        return bool(self.dF)


def _regularized_solve(gram: np.ndarray, r: np.ndarray, rel: float = 1e-2) -> np.ndarray:
    """``argmin_γ ‖f − ΔFᵀ γ‖² + λ‖γ‖²`` from the Gram matrix ``gram = ΔF ΔFᵀ`` and ``r = ΔF f``,
    with ``λ = rel · tr(ΔF ΔFᵀ)``: the small normal equations ``(gram + λ I) γ = r``.

    The Tikhonov term damps the extrapolation along nearly dependent directions of the history.
    Without it (a plain least squares, or a much smaller ``rel``) the accelerated iteration
    amplifies round-off, and the result then depends on the order of the faces; with ``rel = 1e-2``
    it does not beyond round-off (tests/test_properties.py; the accuracy cost is in
    docs/correspondence.md).
    """
    lam = rel * max(float(np.trace(gram)), np.finfo(float).tiny)
    return np.linalg.solve(gram + lam * np.eye(gram.shape[0]), r)


def _diagonal_positions(K: sp.csc_matrix) -> np.ndarray:
    """Index into ``K.data`` of each diagonal entry (K in CSC with sorted indices, full diagonal)."""
    cols = np.repeat(np.arange(K.shape[1]), np.diff(K.indptr))
    pos = np.flatnonzero(K.indices == cols)
    assert pos.size == K.shape[0], "every unknown has a diagonal entry (the identity term)"
    return pos


def _edge_adjacency(F: np.ndarray, n_vertices: int) -> np.ndarray:
    """Pairs of triangles sharing an edge: libigl's triangle_triangle_adjacency on an edge-manifold
    mesh, :func:`geometry.face_adjacency` otherwise (libigl's routine assumes manifold edges)."""
    manifold = bool(igl.is_edge_manifold(F)[0])
    if not manifold:
        return geo.face_adjacency(F, n_vertices)
    TT, _ = igl.triangle_triangle_adjacency(F)
    i = np.repeat(np.arange(F.shape[0]), 3)
    j = TT.ravel()
    keep = (j >= 0) & (i < j)
    return np.stack([i[keep], j[keep]], axis=1).astype(np.int64)


#: Barycentric tolerance of "the closest point lies on the boundary" (:func:`projects_on_boundary`).
_BOUNDARY_EPS = 1e-6


def _boundary_edges(F: np.ndarray) -> np.ndarray:
    """(b, 2) int64: the edges (sorted vertex pairs) that belong to exactly one face."""
    E = np.sort(np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]]), axis=1)
    key = E[:, 0] * (int(F.max()) + 1) + E[:, 1]
    u, count = np.unique(key, return_counts=True)
    once = u[count == 1]
    return np.stack([once // (int(F.max()) + 1), once % (int(F.max()) + 1)], axis=1)


#: Most face indices :func:`_faces_within` gathers at once (8 bytes each, with Python's list overhead).
_NEAR_BUDGET = 1 << 22


def _faces_within(
    P: np.ndarray, radius: np.ndarray, V: np.ndarray, F: np.ndarray, centroid_tree
) -> np.ndarray:
    """The faces of (V, F) that may hold a point within ``radius[i]`` of ``P[i]`` for some i, sorted.

    A face with centroid ``g`` and corners at most ``r`` from it has all its points within ``r`` of
    ``g``; so it can come within ``radius`` of ``p`` only if ``|p − g| ≤ radius + max r``.
    ``centroid_tree`` is a cKDTree on the face centroids, in face order.
    """
    g = centroid_tree.data
    r = np.sqrt(max(float(np.max(np.sum((np.take(V, F[:, j], axis=0) - g) ** 2, axis=1))) for j in range(3)))
    reach = radius + r
    # Far points (shapes far apart) can each reach most faces: the lists are counted first and
    # gathered in groups of at most _NEAR_BUDGET entries, so memory stays bounded.
    counts = centroid_tree.query_ball_point(P, reach, workers=-1, return_length=True)
    if counts.sum() <= _NEAR_BUDGET:
        near = centroid_tree.query_ball_point(P, reach, workers=-1, return_sorted=False)
        return geo.unique_ints(np.concatenate([np.asarray(x, dtype=np.int64) for x in near]))
    hit = np.zeros(F.shape[0], bool)
    before = np.concatenate([[0], np.cumsum(counts)])  # entries of the points before point i
    start = 0
    while start < P.shape[0] and not hit.all():
        end = max(start + 1, int(np.searchsorted(before, before[start] + _NEAR_BUDGET, side="right")) - 1)
        near = centroid_tree.query_ball_point(P[start:end], reach[start:end], workers=-1, return_sorted=False)
        hit[np.concatenate([np.asarray(x, dtype=np.int64) for x in near])] = True
        start = end
    return np.flatnonzero(hit)


def projects_on_boundary(
    P: np.ndarray,
    V: np.ndarray,
    F: np.ndarray,
    d_max: np.ndarray | None = None,
    centroid_tree=None,
) -> np.ndarray:
    """Which points' closest point on the surface (V, F) lies on its boundary.

    Parameters
    ----------
    P : (q, 3) float64
        Query points.
    V, F : (n, 3) float64, (m, 3) int64
        The surface.
    d_max : (q,) float64, optional
        An upper bound of each point's distance to the surface (e.g. the distance to some point of
        it); only the points that can then be nearest to the boundary are queried.
    centroid_tree : scipy.spatial.cKDTree, optional
        On the face centroids of (V, F), in face order. With it and ``d_max``, the closest points are
        looked for only among the faces that can come within ``d_max`` of a queried point
        (:func:`_faces_within`), the same answer as on the whole surface.

    Returns
    -------
    (q,) bool
        True where the closest point is on a boundary edge or at a boundary vertex; all False on a
        closed surface.

    Notes
    -----
    The closest point ``c`` of ``p`` lies in face ``f`` with barycentric coordinates ``λ``; it is on
    the boundary if ``λ_j < ε`` for a corner ``j`` whose opposite edge is a boundary edge, or
    ``λ_j > 1 − ε`` for a boundary vertex ``j`` (``ε`` = 1e-6). If ``c`` is on the boundary, the
    nearest boundary vertex is at most ``|p − c| + ℓ/2 ≤ d_max + ℓ/2`` away (``ℓ`` the longest
    boundary edge): points farther from every boundary vertex are not queried.

    Examples
    --------
    >>> import numpy as np
    >>> V = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0]])
    >>> F = np.array([[0, 1, 2]])
    >>> projects_on_boundary(np.array([[0.2, 0.2, 1.0], [2.0, 0.5, 0.0]]), V, F).tolist()
    [False, True]
    """
    out = np.zeros(P.shape[0], bool)
    E = _boundary_edges(F)
    if E.shape[0] == 0 or P.shape[0] == 0:
        return out
    q = np.arange(P.shape[0])
    if d_max is not None:
        ell = float(np.linalg.norm(V[E[:, 0]] - V[E[:, 1]], axis=1).max())
        bverts = geo.unique_ints(E.ravel())
        B, reach = V[bverts], d_max + 0.5 * ell
        # Only points within reach of the boundary vertices' bounding box can be within reach of one.
        lo, hi = B.min(axis=0), B.max(axis=0)
        q = np.flatnonzero(np.all((P >= lo - reach[:, None]) & (P <= hi + reach[:, None]), axis=1))
        d_b, _ = cKDTree(B).query(P[q], workers=-1)
        q = q[d_b <= reach[q]]
        if q.size == 0:
            return out
    faces = np.arange(F.shape[0])
    if d_max is not None and centroid_tree is not None:
        faces = _faces_within(P[q], d_max[q], V, F, centroid_tree)
    _, I, C = igl.point_mesh_squared_distance(np.ascontiguousarray(P[q]), V, F[faces])
    T = F[faces[np.asarray(I, dtype=np.int64).ravel()]]
    L = np.asarray(igl.barycentric_coordinates(np.ascontiguousarray(C), V[T[:, 0]], V[T[:, 1]], V[T[:, 2]]))
    n = V.shape[0]
    bkeys = E[:, 0] * n + E[:, 1]
    is_bvert = np.zeros(n, bool)
    is_bvert[E.ravel()] = True
    hit = np.zeros(q.size, bool)
    for j in range(3):
        a, b = T[:, (j + 1) % 3], T[:, (j + 2) % 3]
        opposite = np.isin(np.minimum(a, b) * n + np.maximum(a, b), bkeys)
        hit |= (opposite & (L[:, j] < _BOUNDARY_EPS)) | (is_bvert[T[:, j]] & (L[:, j] > 1 - _BOUNDARY_EPS))
    out[q] = hit
    return out


def match_triangles(
    V_a,
    F_a,
    V_b,
    F_b,
    threshold: float,
    candidates: int = 16,
    tree_b=None,
    reject_boundary: bool = False,
    normals_b: np.ndarray | None = None,
):
    """Match triangles of two overlapping surfaces both ways by closest compatible centroid.

    Parameters
    ----------
    V_a, F_a : the deformed source.
    V_b, F_b : the target.
    threshold : float
        Largest centroid distance, in the meshes' units.
    candidates : int
        How many nearest centroids to examine for a compatible one.
    tree_b : scipy.spatial.cKDTree, optional
        On the centroids of (V_b, F_b), in face order, if one is at hand (its points are then the
        centroids).
    reject_boundary : bool
        Drop a triangle of b's match when its centroid's closest point on (V_a, F_a) lies on a's
        boundary (:func:`projects_on_boundary`): that triangle lies beyond a's edge.
    normals_b : (m_b, 3) float64, optional
        The unit face normals of (V_b, F_b) (:func:`deftransfer.geometry.face_normals`), if at hand.

    Returns
    -------
    pairs : (k, 2) int64
        Unique, sorted (face of a, face of b).
    coverage_a, coverage_b : float
        Share of the faces of a / of b that are in at least one pair.

    Notes
    -----
    Compatible: centroid distance ≤ ``threshold`` and normals within 90° (``n_a · n_b > 0``). Each
    triangle of a takes its closest compatible triangle of b and each triangle of b its closest
    compatible triangle of a; the union of both lists, without duplicates, is the correspondence
    (Sumner & Popović 2004, §5).
    """
    ca = V_a[F_a].mean(axis=1)
    cb = V_b[F_b].mean(axis=1) if tree_b is None else tree_b.data
    na = geo.face_normals(V_a, F_a)
    nb = geo.face_normals(V_b, F_b) if normals_b is None else normals_b

    def one_way(cq, nq, tree, nr):
        # Queried in Morton order (the same answers; nearby queries in a row walk the same part of
        # the tree: maintainers/design.md), returned in the order of the query faces.
        o = morton_order(cq)
        found, j = _nearest_compatible(cq[o], nq[o], tree, nr, threshold, int(candidates))
        i, j = o[found], j[found]
        s = np.argsort(i)
        return i[s], j[s]

    # Unbalanced trees: faster to build, as fast to query (maintainers/design.md, centroid tree).
    ia, ja = one_way(ca, na, cKDTree(cb, balanced_tree=False) if tree_b is None else tree_b, nb)
    tree_a = cKDTree(ca, balanced_tree=False)
    ib, jb = one_way(cb, nb, tree_a, na)
    if reject_boundary and ib.size:
        d = np.linalg.norm(cb[ib] - ca[jb], axis=1)
        keep = ~projects_on_boundary(cb[ib], V_a, F_a, d_max=d, centroid_tree=tree_a)
        ib, jb = ib[keep], jb[keep]
    pairs = geo.unique_pairs(np.r_[np.c_[ia, ja], np.c_[jb, ib]], F_b.shape[0])
    return (pairs, *pair_coverage(pairs, F_a.shape[0], F_b.shape[0]))


def check_correspondence_inputs(
    V_src, F_src, V_tgt, F_tgt, markers, names: tuple[str, str, str] = ("source", "target", "markers")
) -> None:
    """Refuse meshes and markers the correspondence solve (paper §5) cannot handle, saying why.

    The arrays must already have passed :func:`deftransfer._checks.as_mesh` and
    :func:`deftransfer.markers.validate_markers` (shapes, finiteness, index ranges).

    Parameters
    ----------
    V_src, F_src : ndarray (n_s, 3), (m_s, 3)
        Source rest mesh.
    V_tgt, F_tgt : ndarray (n_t, 3), (m_t, 3)
        Target rest mesh.
    markers : ndarray (l, 2) int64
        (source vertex, target vertex) pairs.
    names : (str, str, str)
        How the messages call the source, the target and the markers (file names on the command line).

    Raises
    ------
    InputError
        If a coordinate exceeds :data:`deftransfer._checks.MAX_COORDINATE`; there are fewer than 3 markers; a source
        vertex lies on no triangle (its unknowns would have no energy term: the system is singular);
        a source triangle is degenerate (:func:`deftransfer.geometry.degenerate_faces`: its frame has
        no inverse, and the stand-in would pull its vertices towards a wrong shape);
        a connected component of the source holds no marker (its translation would be free: singular);
        or the source or the target marker vertices all lie on one line or at one point (the
        pre-alignment is then undetermined).

    Notes
    -----
    The deformed source's unknowns are its vertices and fourth vertices (eq. 5-8); the smoothness and
    identity terms (eq. 11-12) only see differences of positions within a connected component, so
    each component needs a positional term, and only the markers give one before the first
    closest-point level. Unreferenced vertices and parts without a marker can be removed with
    ``deftransfer clean``.
    """
    src, tgt, mk = names
    check_coordinate_range(V_src, src)
    check_coordinate_range(V_tgt, tgt)
    markers = np.asarray(markers)
    if markers.shape[0] < 3:
        raise InputError(
            f"{mk}: at least 3 marker pairs are needed to align the meshes, got {markers.shape[0]}"
        )
    n_s = V_src.shape[0]
    used = np.zeros(n_s, bool)
    used[np.asarray(F_src).ravel()] = True
    if not used.all():
        free = np.flatnonzero(~used)
        raise InputError(
            f"{src}: {free.size} vertices lie on no triangle (first: vertex {int(free[0])}); the "
            "correspondence cannot place them. Remove them with `deftransfer clean`"
        )
    deg = geo.degenerate_faces(V_src, np.asarray(F_src))
    if deg.any():
        raise InputError(
            f"{src}: {int(deg.sum())} triangles are degenerate (zero or almost zero area; first: face "
            f"{int(np.argmax(deg))}); their identity and smoothness terms would distort the correspondence. "
            "Remove them with `deftransfer clean`"
        )
    n_comp, label = geo.face_components(np.asarray(F_src), n_s)
    if n_comp > 1:
        bare = np.setdiff1d(np.arange(n_comp), label[markers[:, 0]])
        if bare.size:
            c = int(bare[0])
            members = np.flatnonzero(label == c)
            of = "" if mk == "markers" else f" of {mk}"
            raise InputError(
                f"{src}: {bare.size} of its {n_comp} connected components hold no marker{of} "
                f"(first: the part with vertex {int(members[0])}, {members.size} vertices); give every "
                "part a marker, or remove the extra parts with `deftransfer clean`"
            )
    for role, V, col in (("source", V_src, 0), ("target", V_tgt, 1)):
        P = V[markers[:, col]]
        sv = np.linalg.svd(P - P.mean(axis=0), compute_uv=False)
        if not sv[0] > 0:
            raise InputError(
                f"{mk}: the {role} marker vertices all sit at one point; they cannot align the meshes"
            )
        if not sv[1] > 1e-9 * sv[0]:
            raise InputError(
                f"{mk}: the {role} marker vertices all lie on one line; at least 3 markers that are "
                "not on a line are needed to align the meshes"
            )


def compute_correspondence(
    V_src,
    F_src,
    V_tgt,
    F_tgt,
    markers,
    params: CorrespondenceParams | None = None,
    progress: Callable[[IterationStats], None] | None = None,
    names: tuple[str, str, str] = ("source", "target", "markers"),
) -> CorrespondenceResult:
    """Triangle correspondence between a source and a target rest mesh from marker pairs.

    Parameters
    ----------
    V_src, F_src : (n_s, 3) float64, (m_s, 3) int64
        Source rest mesh.
    V_tgt, F_tgt : (n_t, 3) float64, (m_t, 3) int64
        Target rest mesh.
    markers : (l, 2) int64
        (source vertex, target vertex) pairs, l ≥ 3.
    params : CorrespondenceParams, optional
        Weights and schedule (defaults documented there).
    progress : callable, optional
        Called with an :class:`IterationStats` after every solve.
    names : (str, str, str)
        What error messages call the source, the target and the markers (e.g. their file names).

    Returns
    -------
    CorrespondenceResult

    Notes
    -----
    The source is pre-aligned by the similarity that best maps its marker vertices onto the
    target's (:func:`fit_similarity`), then both meshes are expressed in a unit where the target's
    bounding-box diagonal is 1 (so the weights and the matching threshold mean the same for a mesh
    in millimetres and one in metres). The source is deformed onto the target
    (:class:`CorrespondenceSolver`), and the triangles are matched (:func:`match_triangles`).
    """
    t0 = time.perf_counter()
    params = params or CorrespondenceParams()
    V_src, F_src = as_mesh(V_src, F_src, "source")
    V_tgt, F_tgt = as_mesh(V_tgt, F_tgt, "target")
    markers = validate_markers(markers, V_src.shape[0], V_tgt.shape[0])
    check_correspondence_inputs(V_src, F_src, V_tgt, F_tgt, markers, names)
    diag = geo.bounding_box_diagonal(V_tgt)
    P, Q = V_src[markers[:, 0]], V_tgt[markers[:, 1]]
    sim = fit_similarity(P, Q)

    def rms(a, b):
        return float(np.sqrt(np.mean(np.sum((a - b) ** 2, axis=1))) / diag)

    before = rms(P, Q)
    Vs_al = sim.apply(V_src)
    after = rms(Vs_al[markers[:, 0]], Q)
    # Working frame: target bounding box centred at 0, diagonal 1.
    centre = 0.5 * (V_tgt.max(axis=0) + V_tgt.min(axis=0))
    Vs_w = (Vs_al - centre) / diag
    Vt_w = (V_tgt - centre) / diag
    solver = CorrespondenceSolver(Vs_w, F_src, Vt_w, F_tgt, markers, params)
    t1 = time.perf_counter()
    Vd_w, iters = solver.solve(progress)
    t2 = time.perf_counter()
    pairs, cov_s, cov_t = match_triangles(
        Vd_w,
        F_src,
        Vt_w,
        F_tgt,
        params.match_threshold,
        params.candidates,
        tree_b=solver.centroid_tree,
        reject_boundary=params.reject_boundary,
        normals_b=solver._tn,
    )
    timings = {"setup_s": solver.setup_s, "solve_s": t2 - t1, "match_s": time.perf_counter() - t2}
    V_def = Vd_w * diag + centre
    deformed = rms(V_def[markers[:, 0]], Q)
    return CorrespondenceResult(
        pairs=pairs,
        V_src_deformed=V_def,
        similarity=sim,
        coverage_source=cov_s,
        coverage_target=cov_t,
        marker_rms_before=before,
        marker_rms_after=after,
        marker_rms_deformed=deformed,
        iterations=iters,
        time_s=time.perf_counter() - t0,
        params=params,
        timings=timings,
    )
