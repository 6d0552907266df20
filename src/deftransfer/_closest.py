"""Closest valid points on the target for the correspondence's closest-point term (paper §5.2):
for each vertex of the deformed source, the nearest point of the target whose triangle's normal is
within 90° of the vertex normal. Two ways to find them: libigl's AABB (with a Morton-sorted and
parallel query for large targets), and where the compiled kernels build, a bounding-volume hierarchy
whose queries start from the face found by the last solve (:class:`HintedTree`)."""

from __future__ import annotations

import math
import os

import igl
import numpy as np
import scipy.sparse as sp

from . import _kernels, _native
from . import geometry as geo


def vertex_normals(V: np.ndarray, F: np.ndarray, incidence: sp.csr_matrix | None = None) -> np.ndarray:
    """Area-weighted unit vertex normals (n, 3); zero where undefined.

    ``incidence`` is the (n, m) vertex-face incidence matrix (see :func:`incidence`), reused when
    the normals of the same mesh are needed many times.
    """
    # np.take of whole rows: faster than fancy indexing (maintainers/design.md, `_vertex_normals`).
    A, B, C = (np.take(V, F[:, j], axis=0) for j in range(3))
    c = geo.cross_rows(B - A, C - A)
    N = (vertex_face_incidence(F, V.shape[0]) if incidence is None else incidence) @ c
    norm = np.linalg.norm(N, axis=1, keepdims=True)
    np.divide(N, norm, out=N, where=norm > 0)
    return N


def vertex_face_incidence(F: np.ndarray, n: int) -> sp.csr_matrix:
    """Vertex-face incidence (n, m): 1 where vertex i is a corner of face j."""
    m = F.shape[0]
    return sp.csr_matrix((np.ones(3 * m), (F.ravel(), np.repeat(np.arange(m), 3))), shape=(n, m))


def _closest_points_on_triangles(P, A, B, C):
    """Closest points of points P (k, 3) on triangles (A, B, C) (k, 3 each), vectorised.

    Region tests of Ericson, *Real-Time Collision Detection* §5.1.5, written for arrays.
    """
    ab, ac, ap = B - A, C - A, P - A
    d1, d2 = np.einsum("ij,ij->i", ab, ap), np.einsum("ij,ij->i", ac, ap)
    bp = P - B
    d3, d4 = np.einsum("ij,ij->i", ab, bp), np.einsum("ij,ij->i", ac, bp)
    cp = P - C
    d5, d6 = np.einsum("ij,ij->i", ab, cp), np.einsum("ij,ij->i", ac, cp)
    va = d3 * d6 - d5 * d4
    vb = d5 * d2 - d1 * d6
    vc = d1 * d4 - d3 * d2
    denom = va + vb + vc
    with np.errstate(divide="ignore", invalid="ignore"):
        v = np.where(denom != 0, vb / denom, 0.0)
        w = np.where(denom != 0, vc / denom, 0.0)
        out = A + ab * v[:, None] + ac * w[:, None]  # interior
        # Edges.
        t_ab = np.where(d1 - d3 != 0, d1 / (d1 - d3), 0.0)
        m = (vc <= 0) & (d1 >= 0) & (d3 <= 0)
        out[m] = (A + ab * t_ab[:, None])[m]
        t_ac = np.where(d2 - d6 != 0, d2 / (d2 - d6), 0.0)
        m = (vb <= 0) & (d2 >= 0) & (d6 <= 0)
        out[m] = (A + ac * t_ac[:, None])[m]
        t_bc = np.where((d4 - d3) + (d5 - d6) != 0, (d4 - d3) / ((d4 - d3) + (d5 - d6)), 0.0)
        m = (va <= 0) & ((d4 - d3) >= 0) & ((d5 - d6) >= 0)
        out[m] = (B + (C - B) * t_bc[:, None])[m]
    # Vertices last: they take precedence.
    m = (d1 <= 0) & (d2 <= 0)
    out[m] = A[m]
    m = (d3 >= 0) & (d4 <= d3)
    out[m] = B[m]
    m = (d6 >= 0) & (d5 <= d6)
    out[m] = C[m]
    return out


#: libigl's AABB answers a batch of queries on several threads only above this many points.
_AABB_PARALLEL_MIN = 10001

#: Centroid-tree queries asking for fewer neighbours than this (points × k) run on the calling
#: thread: for the few hundred points whose closest face is not valid on the horse, starting scipy's
#: worker threads costs more than the query; for the thousands at 700k faces, both cores pay
#: (docs/performance-solver.md, docs/performance.md).
_KD_PARALLEL_WORK = 32768


def _aabb_threads() -> int:
    """How many threads libigl's ``parallel_for`` starts: ``IGL_NUM_THREADS`` if set, else the CPUs."""
    try:
        n = int(os.environ.get("IGL_NUM_THREADS", "0"))
    except ValueError:
        n = 0
    return n if n > 0 else os.cpu_count() or 1


def _padded_positions(k: int, n: int, threads: int) -> np.ndarray:
    """Where to put k queries in a batch of n ≥ k rows so that each of libigl's thread slices gets
    an equal share of them, (k,) int64 ascending.

    ``igl::parallel_for`` hands thread t the rows ``[t·s, (t+1)·s)`` with ``s = round((n + 1) / threads)``;
    the rows left over are padding.
    """
    s = max(int(math.floor((n + 1) / threads + 0.5)), 1)
    starts = np.arange(0, n, s)
    room = np.diff(np.r_[starts, n])
    share = np.zeros_like(room)
    left = k
    while left > 0:  # fill the slices evenly, each up to its length (a short last slice fills first)
        open_ = np.flatnonzero(share < room)
        per = max(left // open_.size, 1)
        for i in open_:
            add = min(per, int(room[i] - share[i]), left)
            share[i] += add
            left -= add
    return np.concatenate([st + np.arange(c) for st, c in zip(starts, share)]).astype(np.int64)


def morton_order(P: np.ndarray, bits: int = 10) -> np.ndarray:
    """The points P (k, 3) sorted along a Morton (Z-order) curve over their bounding box, (k,) int64.

    Each coordinate is quantised to ``bits`` bits (at most 16); the key interleaves their bits, bit b
    of coordinate a at bit ``3 b + a``. Ties keep their order.
    """
    lo = P.min(axis=0)
    span = max(float((P.max(axis=0) - lo).max()), np.finfo(float).tiny)
    X = np.minimum((P - lo) / span * (2**bits), 2**bits - 1).astype(np.intp)
    spread = _spread_bits(bits)  # each quantised value looked up, not its bits shifted one by one
    key = spread[X[:, 0]]
    key |= spread[X[:, 1]] << np.uint64(1)
    key |= spread[X[:, 2]] << np.uint64(2)
    return np.argsort(key, kind="stable").astype(np.int64)


def _spread_bits(bits: int) -> np.ndarray:
    """For every value v < 2**bits, v with bit b moved to bit 3 b, (2**bits,) uint64."""
    v = np.arange(2**bits, dtype=np.uint64)
    out = np.zeros_like(v)
    for b in range(bits):
        out |= ((v >> np.uint64(b)) & np.uint64(1)) << np.uint64(3 * b)
    return out


class _SortedAABB:
    """libigl's AABB on a copy of a mesh whose vertices and faces are sorted along a Morton curve,
    answering in the mesh's own face numbers.

    The tree's leaves then reach the vertices and faces they need in nearby memory (what that buys:
    maintainers/design.md, `_SortedAABB`). :meth:`squared_distance` has the signature
    of ``igl.AABB.squared_distance``; its V and F must be the mesh given here (they are not read).
    """

    def __init__(self, V: np.ndarray, F: np.ndarray):
        vo = morton_order(V)
        rank = np.empty_like(vo)
        rank[vo] = np.arange(vo.size)
        Fs = rank[F]
        fo = morton_order(np.take(V, F, axis=0).mean(axis=1))
        self._V = np.ascontiguousarray(V[vo])
        self._F = np.ascontiguousarray(Fs[fo])
        self._face = fo
        self._tree = igl.AABB()
        self._tree.init(self._V, self._F)

    def squared_distance(self, V, F, P):
        """Squared distances (k,), closest faces of (V, F) (k,) int64 and closest points (k, 3)."""
        d2, I, C = self._tree.squared_distance(self._V, self._F, P)
        return d2, self._face[I], C


#: Target faces from which the closest-point queries use the Morton-sorted copy (:class:`_SortedAABB`):
#: below, sorting costs more than it saves (maintainers/design.md).
_SORTED_AABB_MIN_FACES = 100_000


#: Rows of a query batch dealt to one thread at a time by :class:`HintedTree` (the threads take
#: the blocks in turn, so that a part of the mesh further from the target is shared out).
_HINTED_BLOCK = 256

#: Fewest queries per thread for :class:`HintedTree` to use more than one.
_HINTED_MIN_PER_THREAD = 512


class HintedTree:
    """The compiled closest-point hierarchy of a mesh (:class:`_native.ClosestPointTree`), with the
    signature of ``igl.AABB.squared_distance`` and a starting face per query.

    The answer is the closest point of the whole mesh whatever the starting face; a near one (the
    vertex's closest face of the last solve) bounds the search from the start, and most of the tree
    is never visited (maintainers/design.md, `_HintedTree`). The distances are libigl's to round-off (the same
    Voronoi-region construction); of equally near faces (a closest point on an edge or a corner they
    share, computed to the same bits from either) the lowest-numbered is reported, where libigl
    reports one or the other.
    """

    def __init__(self, kernels, V: np.ndarray, F: np.ndarray):
        self._k = kernels
        self._tree = kernels.bvh_build(V, F)

    @staticmethod
    def _shared(k: int, call) -> None:
        """``call(first, step, block)`` for the k queries: on the usable CPUs, which take blocks of
        ``_HINTED_BLOCK`` rows in turn, or on this thread for a small batch."""
        threads = max(1, min(_kernels.usable_cpus(), k // _HINTED_MIN_PER_THREAD))
        if threads == 1:
            call(0, 1, _HINTED_BLOCK)
        else:
            list(_kernels.pool().map(lambda t: call(t, threads, _HINTED_BLOCK), range(threads)))

    def squared_distance(self, V, F, P, hint=None):
        """Squared distances (k,), closest faces (k,) int64 and closest points (k, 3) of points P;
        ``hint`` (k,) int64, optional: a face per query to start from (−1: none). V and F must be
        the tree's mesh (they are not read)."""
        P = np.ascontiguousarray(P, dtype=np.float64)
        k = P.shape[0]
        d2, I, C = np.empty(k), np.empty(k, np.int64), np.empty((k, 3))
        hint = None if hint is None else np.ascontiguousarray(hint, dtype=np.int64)
        self._shared(k, lambda *blocks: self._k.bvh_closest(self._tree, P, hint, d2, I, C, *blocks))
        return d2, I, C

    def closest_valid(self, P, N, face_normals, incidence, candidates=16, hint=None):
        """:func:`closest_valid_points` in one compiled pass (the same candidates in the same order;
        the nearest centroids found by this tree): (C, face, valid) and the closest faces I (k,)."""
        P = np.ascontiguousarray(P, dtype=np.float64)
        N = np.ascontiguousarray(N, dtype=np.float64)
        k = P.shape[0]
        I, C, face, valid = np.empty(k, np.int64), np.empty((k, 3)), np.empty(k, np.int64), np.empty(k, bool)
        hint = None if hint is None else np.ascontiguousarray(hint, dtype=np.int64)
        fn = np.ascontiguousarray(face_normals, dtype=np.float64)
        ptr = np.asarray(incidence.indptr, dtype=np.int64)
        ind = np.asarray(incidence.indices, dtype=np.int64)
        c = int(candidates)
        k0, k1 = min(8, c), (c if c > 8 else 0)  # the stages of closest_valid_points
        self._shared(
            k,
            lambda *blocks: self._k.closest_valid(
                self._tree, (fn, ptr, ind), (P, N, hint), (k0, k1, _RING_CAP), (I, C, face, valid), *blocks
            ),
        )
        return C, face, valid, I


def _float_int(V: np.ndarray, F: np.ndarray):
    """V as C-contiguous float64 and F as C-contiguous int64 (copies only where needed)."""
    return np.ascontiguousarray(V, np.float64), np.ascontiguousarray(F, np.int64)


def target_aabb(V: np.ndarray, F: np.ndarray):
    """The target's closest-point tree: :class:`HintedTree` where the compiled kernels are
    (:mod:`deftransfer._native`), else :class:`_SortedAABB` from ``_SORTED_AABB_MIN_FACES`` faces,
    else libigl's AABB on (V, F) itself (all answer ``squared_distance(V, F, P)`` in F's numbers)."""
    lib = _native.kernels() if F.shape[0] else None
    if lib is not None:
        return HintedTree(lib, *_float_int(V, F))
    if F.shape[0] >= _SORTED_AABB_MIN_FACES:
        return _SortedAABB(V, F)
    tree = igl.AABB()
    tree.init(V, F)
    return tree


#: Unknowns from which the setup factors on a second thread (:class:`CorrespondenceSolver`).
_OVERLAP_MIN_UNKNOWNS = 100_000


def overlaps(unknowns: int) -> bool:
    """Whether the setup runs the first factorization on a second thread: from
    ``_OVERLAP_MIN_UNKNOWNS`` unknowns (maintainers/design.md, `_closest.overlaps`)."""
    return unknowns >= _OVERLAP_MIN_UNKNOWNS


#: Consecutive queries dealt to one thread slice together (:func:`_dealt_order`).
_AABB_BLOCK = 4096


def _dealt_order(k: int, threads: int, block: int = _AABB_BLOCK) -> np.ndarray:
    """A permutation of ``range(k)`` that deals blocks of ``block`` consecutive queries round-robin
    to ``threads`` groups, the groups one after the other, (k,) int64.

    libigl hands each thread one contiguous slice of the batch; a mesh's vertex order is spatially
    coherent, so contiguous halves can differ in cost (one part of the source further from the
    target than the other). Dealt blocks give each slice a sample of the whole mesh and keep the
    coherence within a block, on which the tree's traversal relies (maintainers/design.md, `_dealt_order`).
    """
    b = np.arange(k) // block
    return np.argsort(b % max(threads, 1), kind="stable")


def _aabb_query(tree, V, F, P):
    """``tree.squared_distance`` for points P, laid out for libigl's threads.

    The queries are dealt to the thread slices in blocks (:func:`_dealt_order`). A batch smaller
    than libigl's parallel threshold is spread evenly over the slices (:func:`_padded_positions`),
    the rows between filled with copies of its first point (dropped again): libigl then shares it
    between the cores, which is faster than the serial query (maintainers/design.md, `_aabb_query`). The answers are
    those of the plain query, in the order of P.
    """
    if isinstance(tree, HintedTree):  # shares its queries out itself
        return tree.squared_distance(V, F, P)
    k, threads = P.shape[0], _aabb_threads()
    if k == 0:
        return tree.squared_distance(V, F, np.zeros((0, 3)))
    order = _dealt_order(k, threads)
    n = max(k, _AABB_PARALLEL_MIN)
    pos = _padded_positions(k, n, threads) if k < n else np.arange(k)
    Q = np.empty((n, 3))
    Q[:] = P[order[0]]
    Q[pos] = P[order]
    d2, I, C = tree.squared_distance(V, F, Q)
    out = np.empty(k), np.empty(k, dtype=I.dtype), np.empty((k, 3))
    out[0][order], out[1][order], out[2][order] = d2[pos], I[pos], C[pos]
    return out


#: At most this many faces around each corner of a closest face are examined when it is not valid
#: (:func:`closest_valid_points`).
_RING_CAP = 12


def _face_rings(
    incidence: sp.csr_matrix, F: np.ndarray, faces: np.ndarray, cap: int = _RING_CAP
) -> np.ndarray:
    """For each of ``faces``, the faces sharing a vertex with it, (k, 3·cap) int64, padded with the
    face itself (at most ``cap`` faces per corner: a vertex of higher valence is truncated).

    ``incidence`` is the mesh's vertex-face incidence (:func:`incidence`): row i lists the faces
    around vertex i, ascending.
    """
    indptr, around = incidence.indptr, incidence.indices
    corners = F[faces]  # (k, 3)
    start = indptr[corners]
    count = np.minimum(indptr[corners + 1] - start, cap)
    j = np.arange(cap)
    idx = np.minimum(start[:, :, None] + j, around.size - 1)
    ring = np.where(j < count[:, :, None], around[idx], faces[:, None, None])
    return ring.reshape(faces.shape[0], 3 * cap)


def _closest_valid_among(P, N, V, F, face_normals, cand):
    """Closest point of each query P[i] on the faces ``cand[i]`` whose normal passes the 90° test.

    Returns (C (k, 3), face (k,), found (k,) bool); the closest points are computed only for the
    candidates that pass the normal test.
    """
    b, k = cand.shape
    ok = np.einsum("ikj,ij->ik", np.take(face_normals, cand, axis=0), N) > 0
    r, c = np.nonzero(ok)
    cf = cand[r, c]
    Pr = np.take(P, r, axis=0)
    CP = _closest_points_on_triangles(Pr, *(np.take(V, np.take(F[:, j], cf), axis=0) for j in range(3)))
    D = CP - Pr
    d2 = np.full((b, k), np.inf)
    d2[r, c] = np.einsum("ij,ij->i", D, D)
    j = np.argmin(d2, axis=1)
    found = np.isfinite(d2[np.arange(b), j])
    slot = np.full((b, k), -1, np.int64)
    slot[r, c] = np.arange(r.size)
    C = np.zeros((b, 3))
    C[found] = CP[slot[found, j[found]]]
    return C, cand[np.arange(b), j], found


def closest_valid_points(
    P, N, V, F, tree, face_normals, centroid_tree, candidates=16, incidence=None, hint=None
):
    """Closest point on the surface (V, F) whose face normal is within 90° of the normal at P.

    Parameters
    ----------
    P : (k, 3) float64
        Query points.
    N : (k, 3) float64
        Unit normals at the query points.
    V, F : the surface.
    tree : igl.AABB
        Initialised on (V, F) (or anything with its ``squared_distance``, such as the Morton-sorted
        copy the solver uses).
    face_normals : (m, 3) float64
        Unit normals of (V, F).
    centroid_tree : scipy.spatial.cKDTree
        On the centroids of (V, F), to look for valid faces when the closest one is not.
    candidates : int
        How many nearest faces (by centroid) to examine for a query whose closest face is not valid.
    incidence : (n, m) scipy.sparse.csr_matrix, optional
        Vertex-face incidence of (V, F) (:func:`incidence`): with it, the faces around the closest
        one are examined first.
    hint : (k,) int64, optional
        A face per query near its answer (−1: none), for a tree that starts its search from one
        (:class:`HintedTree`); the answer does not depend on it.

    Returns
    -------
    C : (k, 3) float64
        Closest valid points (undefined where not valid).
    face : (k,) int64
        Their faces, -1 where no valid point was found.
    valid : (k,) bool

    Notes
    -----
    The closest point of the whole surface (libigl's AABB) is taken when its face normal ``n_f``
    satisfies ``n_f · n_P > 0``; otherwise the closest point among the faces that pass the test out
    of: the faces around the closest one and the 8 nearest by centroid, then, for queries still
    without one, the ``candidates`` nearest by centroid; a query with none is marked invalid and is
    left out of E_C. Looking around the closest face first matters when the closest point lies on an
    edge or a vertex shared with a valid face: which of the faces there the AABB reports depends on
    round-off, and the answer must not.
    """
    if isinstance(tree, HintedTree) and incidence is not None:
        return tree.closest_valid(P, N, face_normals, incidence, candidates, hint)[:3]
    _, I, C = _aabb_query(tree, V, F, P)
    valid = np.einsum("ij,ij->i", np.take(face_normals, I, axis=0), N) > 0
    face = np.where(valid, I, -1)
    bad = np.flatnonzero(~valid)
    # Most invalid queries find a valid face around the closest one or among the 8 nearest; the
    # rest look at all candidates.
    for stage, k in enumerate(sorted({min(8, int(candidates)), int(candidates)})):
        if not bad.size:
            break
        k = min(k, F.shape[0])
        _, cand = centroid_tree.query(P[bad], k=k, workers=-1 if bad.size * k >= _KD_PARALLEL_WORK else 1)
        cand = cand.reshape(bad.size, k)
        if stage == 0 and incidence is not None:
            cand = np.concatenate([_face_rings(incidence, F, I[bad]), cand], axis=1)
        Cb, fb, found = _closest_valid_among(P[bad], N[bad], V, F, face_normals, cand)
        sel = bad[found]
        C[sel] = Cb[found]
        face[sel] = fb[found]
        valid[sel] = True
        bad = bad[~found]
    return C, face, valid
