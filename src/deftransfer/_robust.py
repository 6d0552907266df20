"""Robust source gradients: find implausible per-triangle deformation gradients of a source pose and
give each a neutral replacement (used by :class:`deftransfer.transfer.DeformationTransfer`).

Captured poses (a scanned face) carry broken triangles: near-degenerate, turned inside out, or
stretched by thousands. Transferred faithfully, each becomes a spike on the target. The test is
in two stages so that a clean pose costs almost nothing:

1. *Cheap pre-test* on every face, from the fourth-vertex offsets the right-hand side needs anyway
   (``|e|² = |e1 × e2|``, the deformed double area): a face is a *candidate* if its double area
   grew by more than a factor ``grow`` (8) or shrank by more than a factor ``shrink`` (16; a
   collapsed triangle always does). Candidates are tested together, all poses of a chunk at once;
   only a pose with a suspect goes on to the passes below.
2. *Neighbour test* on the candidates only (and, once a face is flagged, on the faces around it):
   flagged if the deformed triangle is degenerate, or ``σ_max(S_f) > stretch``, or
   ``e_f = ‖S_f − M_f‖_F / ‖M_f‖_F > tau`` with ``M_f`` the element-wise median of the gradients of
   the not-yet-flagged faces sharing a vertex with f. Repeated (at most ``iters`` times) so that a
   spike a few faces wide is peeled from outside in.

*Spike test* on the vertices of the candidates (a captured pose's lone vertex thrown out of the
surface: its triangles are each only moderately stretched, and half the faces around them are
stretched too, so neither test above sees all of them), and of the faces whose double area grew by
more than ``spike_grow`` (3): a vertex is a spike if its Laplacian grew,
``(|L x|_v − |L X|_v) / (s ℓ_v) > spike`` (3.5), with ``L x_v = x_v − mean of its neighbours``, ``X``
the rest pose, ``ℓ_v`` the vertex's mean rest edge length and ``s`` the pose's overall scale — or
by more than ``spike_size`` (0.06) times √(source area), whichever is less (on a coarse part of the
mesh a spike is few edges long but as large); boundary vertices, whose Laplacian is one-sided,
are left to the other tests. Every
face around a spike is flagged and takes the gradient it has with the spike put back at the mean of
its neighbours (so a spike in a stretched region keeps the region's stretch). On the paper's horse poses and gallop the largest value is 2.4; a
vertex pushed out by a tenth of the diagonal gives 4.3 to 70.

A flagged face's gradient is replaced by the polar rotation of the median of its clean neighbours,
grown inwards ring by ring over a flagged patch (the identity where no clean face is reached).

*Border patches* (only on a source with a long boundary loop, e.g. a scanned face mask): the
capture breaks down in coherent strips that start at the mask's border and reach several rings in,
each triangle only moderately distorted. A face is *odd* if ``σ_max(S) > odd`` or
``σ_min(S) < 1/odd``; every edge-connected patch of odd faces that reaches the *band* (the faces
within ``rings`` vertex rings of a boundary loop at least ``loop`` times √(source area) long) is
flagged and its faces take the identity. A closed source has no loop; the small holes of a
repaired mesh are far shorter than ``loop`` (the horse's two: 0.15 and 0.014 √A, the face mask's
border 4.2 √A), so the rule never fires there.
"""

from __future__ import annotations

import threading
from typing import NamedTuple

import numpy as np
import scipy.sparse as sp

from . import geometry as geo
from .options import RobustParams


def border_band(V: np.ndarray, F: np.ndarray, p: RobustParams) -> np.ndarray:
    """The faces (sorted indices) within ``p.rings`` vertex rings of a long boundary loop: a loop of
    boundary edges (edges on one face) whose length is at least ``p.loop · √(area)``."""
    from scipy.sparse.csgraph import connected_components

    n = V.shape[0]
    E = np.sort(np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]]), axis=1)
    key, cnt = np.unique(E[:, 0] * np.int64(n) + E[:, 1], return_counts=True)
    b = key[cnt == 1]
    if b.size == 0:
        return np.zeros(0, np.int64)
    i, j = b // n, b % n
    G = sp.csr_matrix((np.ones(b.size), (i, j)), shape=(n, n))
    _, lab = connected_components(G, directed=False)
    length = np.bincount(lab[i], weights=np.linalg.norm(V[i] - V[j], axis=1), minlength=lab.max() + 1)
    long = length >= p.loop * np.sqrt(0.5 * geo.double_areas(V, F).sum())
    ring = np.zeros(n, bool)
    ring[np.r_[i, j][long[lab[np.r_[i, j]]]]] = True
    if not ring.any():
        return np.zeros(0, np.int64)
    for _ in range(p.rings - 1):
        ring[F[ring[F].any(axis=1)].ravel()] = True
    return np.flatnonzero(ring[F].any(axis=1))


def border_patches(S: np.ndarray, adj: np.ndarray, band: np.ndarray, p: RobustParams, scale: float = 1.0):
    """The faces (sorted) of the edge-connected patches of odd gradients S (m, 3, 3) that reach the
    band (see the module notes); adj (e, 2) the pairs of faces sharing an edge; ``scale`` the
    pose's overall scale (singular values are measured relative to it)."""
    from scipy.sparse.csgraph import connected_components

    m = S.shape[0]
    ok = np.isfinite(S).all(axis=(1, 2))
    sig = np.zeros((m, 3))
    sig[ok] = np.linalg.svd(S[ok], compute_uv=False) / scale
    odd = ~ok | (sig[:, 0] > p.odd) | (sig[:, 2] < 1.0 / p.odd)
    if not odd[band].any():
        return np.zeros(0, np.int64)
    a = adj[odd[adj[:, 0]] & odd[adj[:, 1]]]
    _, lab = connected_components(
        sp.csr_matrix((np.ones(len(a)), (a[:, 0], a[:, 1])), shape=(m, m)), directed=False
    )
    hit = np.zeros(lab.max() + 1, bool)
    hit[lab[band[odd[band]]]] = True
    return np.flatnonzero(odd & hit[lab])


#: Faces sampled (at a fixed stride) for a pose's overall scale.
_SCALE_SAMPLE = 512


class LazyRings:
    """:func:`ring_neighbours` of (F, n), computed on the first call and kept (under a lock: the
    transfer's set-up asks for it on a background thread, and the first pose with a candidate face
    waits for it if it is not done)."""

    def __init__(self, F: np.ndarray, n: int):
        self._F, self._n, self._nb = F, n, None
        self._lock = threading.Lock()

    def __call__(self) -> np.ndarray:
        with self._lock:
            if self._nb is None:
                self._nb = ring_neighbours(self._F, self._n)
            return self._nb


def ring_neighbours(F: np.ndarray, n: int) -> np.ndarray:
    """Faces sharing a vertex with each face, itself excluded: (m, K) int64, padded with -1."""
    m = F.shape[0]
    inc = sp.csr_matrix((np.ones(3 * m), (np.repeat(np.arange(m), 3), F.ravel())), shape=(m, n))
    A = (inc @ inc.T).tocsr()
    A.setdiag(0)
    A.eliminate_zeros()
    A.sort_indices()
    cnt = np.diff(A.indptr)
    out = np.full((m, max(int(cnt.max(initial=0)), 1)), -1, np.int64)
    rows = np.repeat(np.arange(m), cnt)
    out[rows, np.arange(A.indices.size) - A.indptr[rows]] = A.indices
    return out


class LazySpikes:
    """:func:`spike_tables` of the rest mesh (V, F), computed on the first call and kept (under a
    lock, as :class:`LazyRings`)."""

    def __init__(self, V: np.ndarray, F: np.ndarray):
        self._V, self._F, self._data = V, F, None
        self._lock = threading.Lock()

    def __call__(self) -> SpikeTables:
        with self._lock:
            if self._data is None:
                self._data = spike_tables(self._V, self._F)
            return self._data


class SpikeTables(NamedTuple):
    """The rest mesh's tables of the spike test (:func:`spike_tables`)."""

    indptr: np.ndarray  # the vertex adjacency (CSR)
    indices: np.ndarray
    deg: np.ndarray  # neighbours per vertex
    LX: np.ndarray  # |L X|_v, the rest Laplacian's length
    LXv: np.ndarray  # L X_v (n, 3)
    ell: np.ndarray  # the mean rest edge length at each vertex
    vf_ptr: np.ndarray  # the faces around each vertex (CSR)
    vf_idx: np.ndarray
    size: float  # √(rest area)
    boundary: np.ndarray  # (n,) bool: on a boundary edge (a one-sided Laplacian: never a spike)

    def reach(self, v: np.ndarray, p) -> np.ndarray:
        """How far the Laplacian of vertices v may grow: ``min(spike ℓ_v, spike_size √A)``."""
        return np.minimum(p.spike * self.ell[v], p.spike_size * self.size)


def spike_tables(V: np.ndarray, F: np.ndarray) -> SpikeTables:
    """The vertex adjacency, rest Laplacian, mean edge lengths and vertex → faces of (V, F)."""
    n, m = V.shape[0], F.shape[0]
    E = np.unique(np.sort(np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]]), axis=1), axis=0)
    i, j = np.r_[E[:, 0], E[:, 1]], np.r_[E[:, 1], E[:, 0]]
    length = np.linalg.norm(V[E[:, 0]] - V[E[:, 1]], axis=1)
    A = sp.csr_matrix((np.r_[length, length], (i, j)), shape=(n, n))
    A.sort_indices()
    deg = np.maximum(np.diff(A.indptr), 1)
    ell = np.asarray(A.sum(axis=1)).ravel() / deg
    ones = sp.csr_matrix((np.ones(A.nnz), A.indices, A.indptr), shape=(n, n))
    LXv = V - (ones @ V) / deg[:, None]
    inc = sp.csr_matrix((np.ones(3 * m), (F.ravel(), np.repeat(np.arange(m), 3))), shape=(n, m))
    inc.sort_indices()
    size = float(np.sqrt(0.5 * geo.double_areas(V, F).sum()))
    key, cnt = np.unique(
        np.sort(np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]]), axis=1),
        axis=0,
        return_counts=True,
    )
    boundary = np.zeros(n, bool)
    boundary[key[cnt == 1].ravel()] = True
    return SpikeTables(
        A.indptr,
        A.indices,
        deg,
        np.linalg.norm(LXv, axis=1),
        LXv,
        ell,
        inc.indptr,
        inc.indices,
        size,
        boundary,
    )


def _gather(ptr: np.ndarray, idx: np.ndarray, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The CSR rows ``rows`` concatenated: ``(owner, entries)``, owner the position in ``rows``."""
    cnt = ptr[rows + 1] - ptr[rows]
    start = np.repeat(ptr[rows] - np.r_[0, np.cumsum(cnt)[:-1]], cnt)
    return np.repeat(np.arange(rows.size), cnt), idx[start + np.arange(cnt.sum())]


def _row_sums(rows: np.ndarray, vals: np.ndarray, k: int) -> np.ndarray:
    """``out[r] = Σ vals[i]`` over the i with ``rows[i] = r``, (k, 3) for vals (len(rows), 3): the
    sums of ``np.add.at`` in the same order (``np.bincount`` adds the entries in turn, from 0), a
    column at a time, several times faster."""
    out = np.empty((k, 3))
    for c in range(3):
        out[:, c] = np.bincount(rows, weights=vals[:, c], minlength=k)
    return out


def _growth(X, v: np.ndarray, tb: SpikeTables, p, scale) -> np.ndarray:
    """``(|L x|_v − |L X|_v) / (s reach_v)`` of vertices v (k,); ``X(idx, rows)`` gives the positions
    of vertices ``idx`` (in the poses of the vertices ``v[rows]``), ``scale`` the pose scale s."""
    rows, nbr = _gather(tb.indptr, tb.indices, v)
    mean = _row_sums(rows, X(nbr, rows), v.size)
    Lx = np.linalg.norm(X(v, np.arange(v.size)) - mean / tb.deg[v][:, None], axis=1)
    return (Lx - tb.LX[v]) / (scale * tb.reach(v, p))


def spike_vertices(XE: np.ndarray, tt, ff, F: np.ndarray, tb: SpikeTables, p, scale) -> tuple:
    """The spike test on the vertices of candidate faces ``ff`` of poses ``tt`` (k,) of the stacked
    poses XE (n_s + m_s, 3, T): the ``(t, v)`` pairs of the suspect vertices."""
    n = len(tb.deg)
    key = np.unique(tt[:, None] * np.int64(n) + F[ff])  # (pose, vertex) pairs, unique
    t, v = key // n, key % n
    t, v = t[~tb.boundary[v]], v[~tb.boundary[v]]
    hit = _growth(lambda idx, rows: XE[idx, :, t[rows]], v, tb, p, np.asarray(scale)[t]) > 1.0
    return t[hit], v[hit]


def _repaired(
    G, nb: np.ndarray, v: np.ndarray, X: np.ndarray, bad: np.ndarray, tb: SpikeTables
) -> np.ndarray:
    """Where spikes v go: the mean of their neighbours plus the rest Laplacian carried by the median
    gradient of the clean faces around their faces (the identity where there is none)."""
    owner, ring = _gather(tb.vf_ptr, tb.vf_idx, v)
    M = _median_of_clean(G, nb, ring, bad)
    Mv = np.tile(np.eye(3).ravel(), (v.size, 1))
    for i in range(v.size):
        m = M[owner == i]
        m = m[np.isfinite(m).all(axis=1)]
        if m.size:
            Mv[i] = np.median(m, axis=0)
    r, nbr = _gather(tb.indptr, tb.indices, v)
    mean = np.zeros((v.size, 3))
    np.add.at(mean, r, X[nbr])
    return mean / tb.deg[v][:, None] + np.einsum("kij,kj->ki", Mv.reshape(-1, 3, 3), tb.LXv[v])


#: A repaired spike face is kept if ``‖S − M‖_F / ‖M‖_F`` to the median of its clean neighbours is at
#: most this (on the paper's clean horse poses and gallop 99.9 % of the faces are within 1.2 of the
#: median of their neighbours, all within 4.6: where a pose stretches a region sixfold).
_REPAIR_AGREEMENT = 3.0


def spike_repairs(G, nb: np.ndarray, suspects: np.ndarray, p, tb: SpikeTables):
    """The spikes among ``suspects`` (vertices of one pose that passed :func:`spike_vertices`), each
    put back where its neighbourhood says: ``(faces, S, keep)``, the spikes' faces (sorted), their
    gradients (len(faces), 3, 3) with the spikes repaired, and which of them agree with the clean
    faces around (the others take the usual replacement).

    A spike drags its neighbours' Laplacians along (by about 1/degree of its own), so only the
    suspects whose growth is the largest among their suspect neighbours are repaired, and the test
    is made again, a few rounds, so that neighbouring spikes are repaired one after the other. A
    repaired spike goes to ``mean of its neighbours + M_v L X_v`` (:func:`_repaired`): the rest
    pose's Laplacian carried by ``M_v``, the element-wise median of the gradients of the clean faces
    around the suspects' faces."""
    X = G.XE[: G.n_s, :, G.t].copy()
    bad = np.zeros(G.F.shape[0], bool)
    bad[_gather(tb.vf_ptr, tb.vf_idx, suspects)[1]] = True
    fixed = np.zeros(0, np.int64)
    for _ in range(4):
        g = _growth(lambda idx, rows: X[idx], suspects, tb, p, G.scale)
        hit = g > 1.0
        if not hit.any():
            break
        rows, nbr = _gather(tb.indptr, tb.indices, suspects)
        best = np.full(G.n_s, -np.inf)
        best[suspects[hit]] = g[hit]
        most = np.full(suspects.size, -np.inf)
        np.maximum.at(most, rows, best[nbr])
        v = suspects[hit & (g >= most)]  # the largest growth among its suspect neighbours
        X[v] = _repaired(G, nb, v, X, bad, tb)
        fixed = np.union1d(fixed, v)
    faces = geo.unique_ints(_gather(tb.vf_ptr, tb.vf_idx, fixed)[1])
    x = X[G.F[faces]]
    e1, e2 = x[:, 1] - x[:, 0], x[:, 2] - x[:, 0]
    S = np.stack([e1, e2, geo.rescaled_offsets(e1, e2)], axis=-1) @ G.Vinv[faces]
    # A repair is kept where it agrees with the clean faces around (an isolated spike); in a cluster
    # of broken triangles the neighbours' mean is no better, and the face takes the usual replacement.
    M = _median_of_clean(G, nb, faces, bad)
    keep = np.isfinite(M).all(axis=1) & (_ratio(S.reshape(-1, 9), M) <= _REPAIR_AGREEMENT)
    return faces, S, keep


def _frames(XE, n_s, F, faces, t):
    """Deformed frames (k, 3, 3) of ``faces`` in poses ``t`` (a pose, or one per face) of the
    stacked poses XE (n_s + m_s, 3, T): columns ``x2 − x1, x3 − x1, e``."""
    t = np.asarray(t)
    x = XE[F[faces], :, t[..., None] if t.ndim else t]  # (k, 3 vertices, 3 coordinates)
    e = XE[n_s + faces, :, t]
    return np.stack([x[:, 1] - x[:, 0], x[:, 2] - x[:, 0], e], axis=-1)


def _collapsed(Fr: np.ndarray) -> np.ndarray:
    """Which deformed frames (k, 3, 3) are degenerate triangles (:func:`geometry.degenerate_faces`)."""
    e1, e2 = Fr[..., 0], Fr[..., 1]
    longest = np.max([np.einsum("ij,ij->i", v, v) for v in (e1, e2, e2 - e1)], axis=0)
    return ~(np.linalg.norm(geo.cross_rows(e1, e2), axis=-1) > geo.DEGENERATE_TOL * longest)


def _masked_median(vals: np.ndarray, ok: np.ndarray) -> np.ndarray:
    """Element-wise median over axis 1 of vals (k, K, 9) where ok (k, K); NaN where none is ok
    (a sort with the excluded entries last, then the middle one or two)."""
    vals = np.where(ok[..., None], vals, np.inf)
    vals.sort(axis=1)
    n = ok.sum(axis=1)
    lo, hi = np.maximum((n - 1) // 2, 0), np.maximum(n // 2, 0)
    r = np.arange(vals.shape[0])
    with np.errstate(invalid="ignore"):
        med = 0.5 * (vals[r, lo] + vals[r, hi])
    med[n == 0] = np.nan
    return med


def _ratio(S: np.ndarray, M: np.ndarray) -> np.ndarray:
    """``e = ‖S − M‖_F / ‖M‖_F`` per row of S, M (k, 9); 0 where M is undefined."""
    with np.errstate(invalid="ignore", divide="ignore"):
        e = np.linalg.norm(S - M, axis=1) / np.linalg.norm(M, axis=1)
    return np.nan_to_num(e, nan=0.0)


def _too_stretched(S: np.ndarray, stretch) -> np.ndarray:
    """``σ_max(S) > stretch`` for S (k, 3, 3) (finite; ``stretch`` a number or one per matrix); the
    SVD only where ``‖S‖_F`` (≥ σ_max) allows it."""
    out = np.zeros(S.shape[0], bool)
    thr = np.broadcast_to(np.asarray(stretch, dtype=np.float64), (S.shape[0],))
    maybe = np.flatnonzero(np.einsum("kij,kij->k", S, S) > thr * thr)
    if maybe.size:
        out[maybe] = np.linalg.svd(S[maybe], compute_uv=False)[:, 0] > thr[maybe]
    return out


def _suspects(XE, n_s, F, Vinv, nb, tt, ff, p: RobustParams, scale: np.ndarray) -> np.ndarray:
    """The first pass of the neighbour test on candidate faces ``ff`` of poses ``tt`` (k,) at once,
    with nothing flagged yet: which are collapsed, over-stretched or outliers. A pose with no
    suspect has nothing flagged at all (the later passes only repeat this one)."""
    N = nb[ff]
    Nc = np.maximum(N, 0)
    with np.errstate(all="ignore"):  # collapsed triangles give NaN, excluded below
        Fr = _frames(XE, n_s, F, ff, tt)
        S = (Fr @ Vinv[ff]).reshape(-1, 9)
        Sn = _frames(XE, n_s, F, Nc.ravel(), np.repeat(tt, N.shape[1])) @ Vinv[Nc.ravel()]
    Sn = Sn.reshape(*N.shape, 9)
    ok = (N >= 0) & np.isfinite(Sn).all(axis=2)
    bad = _collapsed(Fr) | ~np.isfinite(S).all(axis=1)
    bad |= _too_stretched(np.where(bad[:, None], 0.0, S).reshape(-1, 3, 3), p.stretch * scale[tt])
    return bad | (_ratio(S, _masked_median(Sn, ok)) > p.tau)


class _Grad:
    """Deformation gradients of pose t of the stacked poses XE (n_s + m_s, 3, T), computed on
    demand face by face (cached): ``S = [x2 − x1, x3 − x1, e] V⁻¹`` with the fourth-vertex offset
    ``e`` the right-hand side has computed already."""

    def __init__(self, XE, t, n_s, F, Vinv, scale=1.0):
        self.XE, self.t, self.n_s, self.F, self.Vinv, self.scale = XE, t, n_s, F, Vinv, scale
        self.S = np.zeros((F.shape[0], 3, 3))
        self.have = np.zeros(F.shape[0], bool)

    def frames(self, faces: np.ndarray) -> np.ndarray:
        return _frames(self.XE, self.n_s, self.F, faces, self.t)

    def of(self, faces: np.ndarray) -> np.ndarray:
        new = faces[~self.have[faces]]
        if new.size:
            with np.errstate(all="ignore"):  # a collapsed triangle gives NaN: never a clean neighbour
                self.S[new] = self.frames(new) @ self.Vinv[new]
            self.have[new] = True
        return self.S[faces]


def _median_of_clean(G: _Grad, nb: np.ndarray, faces: np.ndarray, bad: np.ndarray) -> np.ndarray:
    """Element-wise median (len(faces), 9) of the gradients of each face's neighbours that are not
    ``bad``; NaN where a face has none."""
    N = nb[faces]
    ok = N >= 0
    G.of(np.unique(N[ok]))
    Nc = np.maximum(N, 0)
    raw = G.S[Nc].reshape(N.shape[0], N.shape[1], 9)
    ok &= ~bad[Nc] & np.isfinite(raw).all(axis=2)  # a collapsed neighbour (NaN) is no clean one
    return _masked_median(raw, ok)


def _outliers(G: _Grad, nb, faces, bad, tau) -> np.ndarray:
    """Which of ``faces`` differ from the median of their clean neighbours by more than ``tau``."""
    if faces.size == 0:
        return np.zeros(0, bool)
    return _ratio(G.of(faces).reshape(-1, 9), _median_of_clean(G, nb, faces, bad)) > tau


def flag_faces(G: _Grad, nb: np.ndarray, candidates: np.ndarray, p: RobustParams, spikes=None) -> np.ndarray:
    """The flagged faces of one pose (sorted indices), testing only ``candidates`` and, once a face
    is flagged, its neighbours (see the module notes); ``spikes``: faces flagged already (around
    spike vertices)."""
    bad = np.zeros(G.F.shape[0], bool)
    if spikes is not None:
        bad[spikes] = True
    bad[candidates[_collapsed(G.frames(candidates))]] = True
    live = candidates[~bad[candidates]]
    S = G.of(live)
    finite = np.isfinite(S).all(axis=(1, 2))
    bad[live[~finite]] = True
    live = live[finite]
    bad[live[_too_stretched(S[finite], p.stretch * G.scale)]] = True
    for _ in range(p.iters):
        around = nb[bad]
        test = geo.unique_ints(np.r_[candidates, around[around >= 0]])
        test = test[~bad[test]]
        new = test[_outliers(G, nb, test, bad, p.tau)]
        if new.size == 0:
            break
        bad[new] = True
    return np.flatnonzero(bad)


def replacements(G: _Grad, nb: np.ndarray, flagged: np.ndarray) -> np.ndarray:
    """Replacement gradients (len(flagged), 3, 3): the polar rotation of the median of the clean
    neighbours, grown inwards over flagged patches; the identity where nothing clean is reached.
    Overwrites the flagged faces' entries of ``G.S`` with the grown medians."""
    unknown = np.zeros(G.F.shape[0], bool)
    unknown[flagged] = True
    val = np.tile(np.eye(3), (flagged.size, 1, 1))
    where = np.full(G.F.shape[0], -1, np.int64)
    where[flagged] = np.arange(flagged.size)
    todo = flagged
    while todo.size:
        M = _median_of_clean(G, nb, todo, unknown)
        ok = np.isfinite(M).all(axis=1)
        if not ok.any():
            break
        done = todo[ok]
        val[where[done]] = M[ok].reshape(-1, 3, 3)
        G.S[done] = val[where[done]]  # known from now on: inner rings take their median
        unknown[done] = False
        todo = todo[~ok]
    R, _ = geo.polar_decomposition(val)
    return R


def _candidates(cand: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The (pose, face) pairs of a (T, m) candidate mask, found through the faces that are candidates
    in some pose (few)."""
    some = np.flatnonzero(cand.any(axis=0))
    tt, k = np.nonzero(cand[:, some])
    return tt, some[k]


def robust_poses(
    XE: np.ndarray, n_s: int, F: np.ndarray, Vinv: np.ndarray, da0: np.ndarray, nb, p, border=None, ratio=None,
    spikes=None,
):  # fmt: skip
    """For stacked poses XE (n_s + m_s, 3, T): per pose, the flagged faces, their gradients and
    their replacements, as a list of ``(faces, S, R)`` (None where nothing is flagged).

    ``nb``: the table of :func:`ring_neighbours`, or a callable returning it (:class:`LazyRings`),
    called only if a pose has a candidate face. ``border``: ``(band, adj)`` of :func:`border_band`
    and the face adjacency, for the border-patch rule; None (or an empty band) leaves it out.
    ``ratio``: the area ratios ``|e|² / da0`` (T, m_s) if the caller has them already (the compiled
    stacking computes them), else computed here. ``spikes``: the tables of the spike test (a
    :class:`LazySpikes`), or None to leave it out."""
    T = XE.shape[2]
    if ratio is None:
        E = XE[n_s:]
        ratio = np.einsum("fct,fct->tf", E, E) / da0  # (T, m_s): deformed over rest double area
    # The pose's overall scale: the median area change over a fixed sample of the faces (a pose
    # scaled as a whole is as plausible as the rest pose).
    sample = ratio[:, :: max(1, ratio.shape[1] // _SCALE_SAMPLE)]
    area = np.median(np.where(np.isfinite(sample), sample, 1.0), axis=1)
    area = np.where(area > 0, area, 1.0)
    scale = np.sqrt(area)
    cand = (ratio > (p.grow * area)[:, None]) | (ratio < (area / p.shrink)[:, None])
    out: list = [None] * T
    tt, ff = _candidates(cand)
    todo = np.zeros(T, bool)
    if tt.size:
        nb = nb() if callable(nb) else nb
        todo[tt[_suspects(XE, n_s, F, Vinv, nb, tt, ff, p, scale)]] = True
    st = sv = np.zeros(0, np.int64)
    if spikes is not None:  # vertices of faces grown by a smaller factor are spike-tested
        s_tt, s_ff = _candidates(cand | (ratio > (p.spike_grow * area)[:, None]))
        if s_tt.size:
            spikes = spikes() if callable(spikes) else spikes
            st, sv = spike_vertices(XE, s_tt, s_ff, F, spikes, p, scale)
            todo[st] = True
            nb = nb() if callable(nb) else nb
    with_border = border is not None and border[0].size > 0
    for t in np.flatnonzero(todo | with_border):
        G = _Grad(XE, t, n_s, F, Vinv, scale[t])
        flagged, fixed = np.zeros(0, np.int64), None
        if np.any(st == t):
            fixed = spike_repairs(G, nb, sv[st == t], p, spikes)
        if todo[t]:
            flagged = flag_faces(G, nb, np.flatnonzero(cand[t]), p, None if fixed is None else fixed[0])
        patch = np.zeros(0, np.int64)
        if with_border:
            patch = border_patches(G.of(np.arange(F.shape[0])), border[1], border[0], p, scale[t])
        faces = geo.unique_ints(np.r_[flagged, patch])
        if faces.size == 0:
            continue
        S = G.of(faces).copy()  # every flagged face's gradient (a spike's faces were not all tested)
        R = np.tile(np.eye(3), (faces.size, 1, 1))
        own = np.isin(faces, flagged) & ~np.isin(faces, patch)
        if own.any():  # the patch faces take the identity, the others the grown polar rotation
            R[np.flatnonzero(np.isin(faces, flagged))] = replacements(G, nb, flagged)
            R[~own] = np.eye(3)
        if fixed is not None:  # a spike's faces: their gradients with the spike repaired
            good = fixed[0][fixed[2]]
            at = np.isin(faces, good) & ~np.isin(faces, patch)
            R[at] = fixed[1][np.searchsorted(fixed[0], faces[at])]
        out[t] = (faces, S, R)
    return out
