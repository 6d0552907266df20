"""The transfer's system, set up once per target and correspondence (paper §4).

Step by step, each a function below, in the order :class:`~deftransfer.transfer.DeformationTransfer`
calls them: :func:`usable_pairs` (drop pairs with a degenerate triangle), :func:`energy_pairs` (give
unmatched target triangles a partner or the identity, by the ``unmatched`` policy), :func:`components`
(which target vertices are unknowns, and their connected parts), :func:`assemble` (the normal matrix
``K = AᵀWA`` and the right-hand-side operator, from per-pair blocks), :func:`placement` (the operators
that fix each part's translation), :func:`factor` (the anchored Cholesky factor); per batch,
:func:`rhs`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import scipy.sparse as sp

from . import _kernels as kn
from . import _native
from . import geometry as geo
from ._checks import InputError
from .linalg import CholeskyFactor, NotPositiveDefiniteError


@dataclass(frozen=True)
class TransferSystem:
    """The assembled normal equations of the transfer (before anchoring).

    Attributes
    ----------
    K : (N, N) scipy.sparse.csc_matrix
        Normal matrix ``AᵀWA``, shared by the three coordinates; singular (each component's
        translation is free) until anchored.
    B : (N, n_s + m_s) scipy.sparse.csr_matrix
        Right-hand-side operator ``[B_x | B_e]`` on the stacked source vertices and fourth-vertex
        offsets.
    b0 : (N, 3) float64
        Constant part of the right-hand side (from pairs held to the identity).
    unknowns : (N,) int64
        What each unknown is: a target vertex index, or ``n_t + j`` for the fourth vertex of target
        face j (paper formulation).
    free : (N_f,) int64
        Unknowns left in the factored system once each component's anchor vertex is fixed.
    AtW : (N, 3k) scipy.sparse.csr_matrix, optional
        ``AᵀW`` on the rows of every pair: the right-hand side is ``AᵀW c`` with ``c`` the stacked
        transposed targets of the pairs (source gradients, or the identity), so a changed target
        changes it by ``AᵀW Δc``.
    """

    K: sp.csc_matrix
    B: sp.csr_matrix
    b0: np.ndarray
    unknowns: np.ndarray
    free: np.ndarray
    AtW: sp.csr_matrix | None = None

    @property
    def n_unknowns(self) -> int:
        """N, the number of unknowns before anchoring."""
        return int(self.unknowns.size)

    def anchored(self) -> sp.csc_matrix:
        """The factored matrix: ``K`` restricted to the :attr:`free` unknowns, (N_f, N_f)."""
        return self.K[self.free][:, self.free].tocsc()


class Placement(NamedTuple):
    """Averaging operators of pair centroids that fix each component's translation."""

    Msrc: sp.csr_matrix  # (C, n_s): per component, the mean source centroid of its real pairs
    Mtgt: sp.csr_matrix  # (C, n_t): per component, the mean target centroid of its pairs
    Mglob: sp.csr_matrix  # (1, n_s): the mean source centroid of all real pairs
    Msrc_rest: np.ndarray  # (C, 3) the same, on the rest poses
    Mtgt_rest: np.ndarray
    Mglob_rest: np.ndarray


class Factor(NamedTuple):
    """A factorization of the system with some vertices fixed, and what goes with it."""

    fac: CholeskyFactor
    free_rows: np.ndarray  # unknowns left in the system
    Kfc: sp.csr_matrix  # coupling of the free unknowns to the constrained vertices
    constrained_comp: np.ndarray  # components placed by constraints (not by the placement rule)
    B: sp.csr_matrix  # the right-hand side operator [B_x | B_e], restricted to the free rows
    b0: np.ndarray
    y_rows: np.ndarray  # rows of the solution that are target vertices ...
    y_verts: np.ndarray  # ... and which vertices they are
    runs: np.ndarray | None  # the same as (first row, first vertex, length) runs, if there are few
    AtW: FreeRows | None  # AᵀW of all pairs on the free rows, built on first use (changed targets)
    Mtgt_y: sp.csr_matrix | None = None  # the placement's Mtgt on the rows of the solution (y_rows)
    native: NativeArrays | None = None  # what the compiled kernels read, where they are used


class NativeArrays(NamedTuple):
    """What the compiled kernels of :mod:`deftransfer._native` read, per factor, with the rows of
    the right-hand side and the solution in the *solution order*: the factor's own ordering when the
    compiled back-substitution solves it in place (``perm``: row j is free row ``perm[j]``), else the
    free rows' order (``perm`` None). B as int64 CSR arrays and b0 on those rows; per target vertex
    its row of the solution (-1: not solved); Kfc, the placement's Mtgt and AᵀW on the same rows."""

    Bp: np.ndarray
    Bi: np.ndarray
    Bx: np.ndarray
    b0: np.ndarray
    vrow: np.ndarray
    perm: np.ndarray | None
    Kfc: sp.csr_matrix
    Mtgt_y: sp.csr_matrix
    AtW: FreeRows | None


def native_arrays(f: Factor, system: TransferSystem, n_t: int, perm: np.ndarray | None) -> NativeArrays:
    """The :class:`NativeArrays` of factor entry f, on the factor's ordering ``perm`` if given."""
    vrow = np.full(n_t, -1, np.int64)
    vrow[f.y_verts] = f.y_rows
    B, b0, Kfc, Mtgt_y = f.B, f.b0, f.Kfc, f.Mtgt_y
    AtW = f.AtW
    if perm is not None:
        where = np.empty(perm.size, np.int64)
        where[perm] = np.arange(perm.size)
        vrow[f.y_verts] = where[f.y_rows]
        B, b0, Kfc = B[perm], b0[perm], Kfc[perm]
        Mtgt_y = Mtgt_y[:, perm].tocsr()
        AtW = None if system.AtW is None else FreeRows(system.AtW, f.free_rows[perm])
    return NativeArrays(
        B.indptr.astype(np.int64),
        B.indices.astype(np.int64),
        np.ascontiguousarray(B.data, dtype=np.float64),
        np.ascontiguousarray(b0, dtype=np.float64),
        vrow,
        perm,
        Kfc.tocsr(),
        Mtgt_y,
        AtW,
    )


def live_native(f: Factor) -> NativeArrays | None:
    """The arrays of factor entry f for the compiled kernels when they are loaded, else None (then
    the numpy path runs: every step of a batch asks this, so all of them take the same path)."""
    return f.native if f.native is not None and _native.kernels() is not None else None


class FreeRows:
    """The rows ``free_rows`` of a CSR matrix as a CSC matrix, ``M[free_rows].tocsc()``, built on the
    first call and kept: only a batch whose source gradients are replaced (robust check, rigid
    parts) needs it, so a setup whose batches replace none never builds it."""

    def __init__(self, M: sp.csr_matrix, free_rows: np.ndarray):
        self._M, self._rows, self._csc = M, free_rows, None

    def __call__(self) -> sp.csc_matrix:
        if self._csc is None:
            self._csc = self._M[self._rows].tocsc()
            self._M = self._rows = None
        return self._csc


# -- setup, step by step ---------------------------------------------------------------------------
def usable_pairs(V_src, F_src, V_tgt, F_tgt, pairs):
    """The unique pairs whose triangles are both non-degenerate, sorted: ``(P, deg_s, deg_t,
    n_dropped)`` with the degenerate-face masks of both meshes."""
    deg_s = geo.degenerate_faces(V_src, F_src)
    deg_t = geo.degenerate_faces(V_tgt, F_tgt)
    ok = ~deg_s[pairs[:, 0]] & ~deg_t[pairs[:, 1]]
    P = geo.unique_pairs(pairs[ok], F_tgt.shape[0])
    if P.shape[0] == 0:
        raise InputError("no usable triangle pair: every pair involves a degenerate triangle")
    return P, deg_s, deg_t, int((~ok).sum())


def _fill_unmatched(F_tgt, n_tgt, pairs, usable_tgt, identity_index, adj=None):
    """Give every usable target face without a pair the source face of its nearest matched face.

    Breadth-first over faces that share an edge, level by level (a Python loop over levels, not over
    faces); ties go to the neighbour with the lowest face index, so the result is deterministic.
    Faces that no matched face reaches get ``identity_index`` (the identity transform). ``adj``: the
    face adjacency (:func:`geometry.face_adjacency`), if the caller has it.

    Returns the extra pairs (e, 2) and how many of them are identity pairs.
    """
    m = F_tgt.shape[0]
    partner = np.full(m, -1, np.int64)
    # One partner per matched face: the lowest source face index (deterministic).
    order = np.lexsort((pairs[:, 0], pairs[:, 1]))
    p = pairs[order]
    first = np.r_[True, p[1:, 1] != p[:-1, 1]]
    partner[p[first, 1]] = p[first, 0]
    todo = usable_tgt & (partner < 0)
    if not todo.any():
        return np.zeros((0, 2), np.int64), 0
    adj = geo.face_adjacency(F_tgt, n_tgt) if adj is None else adj
    adj = adj[usable_tgt[adj[:, 0]] & usable_tgt[adj[:, 1]]]
    unmatched = np.flatnonzero(todo)
    filled = np.full(m, -1, np.int64)
    known = partner >= 0
    value = partner.copy()
    while True:
        # Edges between two known faces never matter again: drop them (the set shrinks fast).
        adj = adj[~(known[adj[:, 0]] & known[adj[:, 1]])]
        # Edges from a known face to an unknown one, both directions.
        a, b = adj[:, 0], adj[:, 1]
        ab = known[a] & ~known[b]
        ba = known[b] & ~known[a]
        src_face = np.r_[a[ab], b[ba]]
        dst_face = np.r_[b[ab], a[ba]]
        if dst_face.size == 0:
            break
        o = np.lexsort((src_face, dst_face))
        src_face, dst_face = src_face[o], dst_face[o]
        keep = np.r_[True, dst_face[1:] != dst_face[:-1]]
        value[dst_face[keep]] = value[src_face[keep]]
        known[dst_face[keep]] = True
    filled[unmatched] = value[unmatched]
    n_identity = int(np.sum(filled[unmatched] < 0))
    filled[unmatched[filled[unmatched] < 0]] = identity_index
    extra = np.stack([filled[unmatched], unmatched], axis=1)
    return extra, n_identity


def _regions(V_tgt, F_tgt, P, extra, usable_tgt, region_depth, adj=None):
    """Which filled faces (rows of ``extra``) lie in a *region* rather than a *gap*: a boolean mask.

    The unmatched usable faces fall into connected sets over shared edges. Each face's depth ``d``
    is its shortest-path distance from the matched faces on the face graph (edges between faces
    sharing an edge, length the distance of their centroids). A set's depth is how far it reaches
    beyond its first ring, ``max d − min d`` over the set (a lone missing face has depth 0 however
    coarse the mesh); a set deeper than ``region_depth · √(target area)`` is a region, any other
    set a gap (the depths: :func:`_set_depths`; ``adj`` as there)."""
    depth = _set_depths(V_tgt, F_tgt, extra[:, 1], usable_tgt, adj)
    scale = np.sqrt(0.5 * geo.double_areas(V_tgt, F_tgt)[usable_tgt].sum())
    return depth > region_depth * scale


def _set_depths(V_tgt, F_tgt, faces, usable_tgt, adj=None):
    """The depth ``max d − min d`` of the connected set of unmatched faces that each of ``faces``
    (the unmatched usable faces) lies in, (len(faces),), with d the shortest-path distance from the
    matched faces (every other usable face) on the face graph (see :func:`_regions`); ``adj``: the
    face adjacency (:func:`geometry.face_adjacency`), if the caller has it.

    The shortest paths are searched on the unmatched faces and the matched faces that border them
    only: a path from a matched face leaves the matched faces for the last time at a border face, so
    the distances are those on the whole face graph, bit for bit."""
    from scipy.sparse.csgraph import connected_components, dijkstra

    m = F_tgt.shape[0]
    adj = geo.face_adjacency(F_tgt, V_tgt.shape[0]) if adj is None else adj
    adj = adj[usable_tgt[adj[:, 0]] & usable_tgt[adj[:, 1]]]
    local = np.full(m, -1, np.int64)
    local[faces] = np.arange(faces.size)
    adj = adj[(local[adj[:, 0]] >= 0) | (local[adj[:, 1]] >= 0)]  # the edges that touch an unmatched face
    border = geo.unique_ints(adj[local[adj] < 0])
    local[border] = faces.size + np.arange(border.size)
    nodes = np.r_[faces, border]
    cen = V_tgt[F_tgt[nodes]].mean(axis=1)
    a, b = local[adj[:, 0]], local[adj[:, 1]]
    w = np.linalg.norm(cen[a] - cen[b], axis=1) + 1e-300
    G = sp.csr_matrix((w, (a, b)), shape=(nodes.size, nodes.size))
    d = dijkstra(G, directed=False, indices=faces.size + np.arange(border.size), min_only=True)
    d = d if border.size else np.full(nodes.size, np.inf)
    sub = G[: faces.size][:, : faces.size]
    _, lab = connected_components(sub, directed=False)
    df = np.where(np.isfinite(d[: faces.size]), d[: faces.size], np.inf)
    hi = np.zeros(lab.max() + 1)
    lo = np.full(lab.max() + 1, np.inf)
    np.maximum.at(hi, lab, df)
    np.minimum.at(lo, lab, df)
    return (hi - lo)[lab]


def energy_pairs(V_tgt, F_tgt, P, deg_t, m_s, unmatched, region_depth):
    """The energy's pairs: the usable pairs P, then one pair per unmatched usable target face (its
    nearest matched face's partner, or ``m_s`` for the identity, by the ``unmatched`` policy).
    Returns ``(pairs, extra)`` with the added pairs apart (none for ``unmatched="none"``)."""
    extra = np.zeros((0, 2), np.int64)
    if unmatched != "none":
        matched = np.zeros(F_tgt.shape[0], bool)
        matched[P[:, 1]] = True
        adj = geo.face_adjacency(F_tgt, V_tgt.shape[0]) if np.any(~deg_t & ~matched) else None
        extra, _ = _fill_unmatched(F_tgt, V_tgt.shape[0], P, ~deg_t, identity_index=m_s, adj=adj)
        if unmatched == "identity":
            extra[:, 0] = m_s
        elif unmatched == "auto" and np.any(extra[:, 0] < m_s):
            extra[_regions(V_tgt, F_tgt, P, extra, ~deg_t, region_depth, adj), 0] = m_s
    return np.concatenate([P, extra]), extra


def rest_faces(pairs, F_tgt, rest_vertices, deg_t, identity_index):
    """The energy's pairs with every usable target face that touches a rest-mask vertex held to the
    identity instead (one identity pair per such face, its other pairs dropped)."""
    mask = np.zeros(int(F_tgt.max()) + 1, bool)
    mask[rest_vertices] = True
    touch = mask[F_tgt].any(axis=1) & ~deg_t
    keep = pairs[~touch[pairs[:, 1]]]
    faces = np.flatnonzero(touch)
    return np.concatenate([keep, np.stack([np.full(faces.size, identity_index), faces], axis=1)])


def held_vertices(F_tgt, P, identity_index, label, rest_vertices, hold_regions=True):
    """Target vertices held at rest, sorted (h,) int64: those whose faces in the energy are all held
    to the identity, in a component that has real pairs (the inside of a region or of a rest mask),
    and the rest mask's own vertices (only these if not ``hold_regions``)."""
    n_t = label.size
    on_ident = np.zeros(n_t, bool)
    on_real = np.zeros(n_t, bool)
    on_ident[F_tgt[P[P[:, 0] == identity_index, 1]].ravel()] = True
    on_real[F_tgt[P[P[:, 0] != identity_index, 1]].ravel()] = True
    comp_real = np.zeros(int(label.max()) + 2, bool)
    comp_real[label[on_real]] = True
    held = on_ident & ~on_real & comp_real[label] & hold_regions
    if rest_vertices is not None:
        held[rest_vertices] = True
    return np.flatnonzero(held)


def components(F_tgt, n_t, P, deg_t, unmatched):
    """Connected components (through shared vertices) of the target faces in the energy:
    ``(n_comp, label)``, label (n_t,) the component of each vertex, -1 for vertices on no such face.

    With ``unmatched="none"``, a target vertex on a usable face but on no matched one is an error."""
    n_comp, label = geo.face_components(F_tgt, n_t, geo.unique_ints(P[:, 1]))
    if unmatched == "none":
        used = np.zeros(n_t, bool)
        used[F_tgt[~deg_t].ravel()] = True
        uncovered = used & (label < 0)
        if uncovered.any():
            raise InputError(
                f"{int(uncovered.sum())} target vertices lie on no matched triangle (first: vertex "
                f"{int(np.argmax(uncovered))}); the transfer would be singular. Use another unmatched "
                "policy than 'none' or a correspondence that covers every target triangle"
            )
    return n_comp, label


def _target_blocks(V_tgt, F_tgt, pt, deg_t, formulation):
    """Per pair i, the block ``C_i`` (k, 3, L) with ``T_{t_i}[c, :]ᵀ = C_i x_c`` over its L local
    target unknowns (the triangle's 3 vertices, and its fourth vertex in the paper formulation),
    and their global ids (k, L): target vertex indices, ``n_t + t`` for a fourth vertex."""
    Vinv = geo.inverse_frames(V_tgt, F_tgt, deg_t)[pt]
    if formulation == "gradient":
        a1, a2 = Vinv[:, 0, :], Vinv[:, 1, :]
        return np.stack([-(a1 + a2), a1, a2], axis=-1), F_tgt[pt]
    ids = np.concatenate([F_tgt[pt], (V_tgt.shape[0] + pt)[:, None]], axis=1)
    return geo._local_frame_coefficients(Vinv), ids


def _source_blocks(V_src, F_src, ps, Vinv_src):
    """Per pair i, the block ``S_i`` (k, 3, 4) with ``S_{s_i}[c, :]ᵀ = S_i [x1, x2, x3, e]_c`` over
    the source triangle's vertices and its fourth-vertex offset ``e = v4 − v1``, and their columns
    in the stacked source ``[X; E]`` (k, 4); ``Vinv_src`` (m_s, 3, 3) the source's inverse rest frames."""
    Vinv = Vinv_src[ps]
    a1, a2, a3 = Vinv[:, 0, :], Vinv[:, 1, :], Vinv[:, 2, :]
    S = np.stack([-(a1 + a2), a1, a2, a3], axis=-1)
    cols = np.concatenate([F_src[ps], (V_src.shape[0] + ps)[:, None]], axis=1)
    return S, cols


def _block_rows(blocks: np.ndarray, cols: np.ndarray, n_cols: int) -> sp.csr_matrix:
    """The (3k, n_cols) CSR matrix whose row ``3 i + l`` holds ``blocks[i, l, :]`` at columns
    ``cols[i]``: per-pair blocks (k, 3, L) stacked, built from its arrays (no conversion, no sort)."""
    k, _, L = blocks.shape
    indices = np.broadcast_to(cols[:, None, :], blocks.shape).ravel()
    indptr = np.arange(0, 3 * k * L + 1, L)
    return sp.csr_matrix((blocks.ravel(), indices, indptr), shape=(3 * k, n_cols))


def _scale_columns(M: sp.csr_matrix, d: np.ndarray) -> sp.csr_matrix:
    """``M diag(d)`` without a sparse product (each entry times its column's factor)."""
    return sp.csr_matrix((M.data * d[M.indices], M.indices, M.indptr), shape=M.shape)


def assemble(
    V_src, F_src, V_tgt, F_tgt, P, label, Vinv_src, deg_t, formulation, weighting, face_weights=None
):
    """The normal equations (Sumner & Popović 2004, eq. 10) from per-pair blocks.

    With ``C_i`` the target block and ``S_i`` the source block of pair i (weight ``w_i``), the
    energy's operator ``A`` stacks the rows ``√w_i C_i``, so ``K = AᵀA = Σ_i w_i C_iᵀ C_i``,
    ``B = Σ_i w_i C_iᵀ S_i`` over the real pairs and ``b0 = Σ_i w_i C_iᵀ`` over the pairs held to
    the identity; ``face_weights`` (m_t,), if given, multiplies each pair's weight by its target
    face's. ``A`` and the stacked source blocks are written directly as CSR arrays and each
    sum is one sparse product, which adds the terms in pair order. ``Vinv_src`` (m_s, 3, 3): the
    source's inverse rest frames (:func:`geometry.inverse_frames`). Returns a
    :class:`TransferSystem` with ``free`` left empty (the anchors are fixed by :func:`factor`).
    """
    n_s, m_s, n_t = V_src.shape[0], F_src.shape[0], V_tgt.shape[0]
    ps, pt = P[:, 0], P[:, 1]
    k = P.shape[0]
    verts = np.flatnonzero(label >= 0)
    if weighting == "area":
        da = geo.double_areas(V_tgt, F_tgt)
        w = da[pt] / da[pt].mean()
    else:
        w = np.ones(k)
    if face_weights is not None:
        w = w * face_weights[pt]
    sw = np.repeat(np.sqrt(w), 3)
    C, ids = _target_blocks(V_tgt, F_tgt, pt, deg_t, formulation)
    unknowns = verts if formulation == "gradient" else np.r_[verts, n_t + geo.unique_ints(pt)]
    pos = np.full(n_t + F_tgt.shape[0], -1, np.int64)
    pos[unknowns] = np.arange(unknowns.size)
    N = unknowns.size
    A = _block_rows(C * sw.reshape(k, 3, 1), pos[ids], N)
    At = A.T.tocsr()
    K = (At @ A).tocsc()
    real = ps < m_s
    S, scols = _source_blocks(V_src, F_src, np.where(real, ps, 0), Vinv_src)
    B = (_scale_columns(At, sw * np.repeat(real, 3)) @ _block_rows(S, scols, n_s + m_s)).tocsr()
    AtW = _scale_columns(At, sw)
    b0 = np.zeros((N, 3))
    ident = np.flatnonzero(~real)
    if ident.size:  # the target of such a pair is the identity: c0 = I on its three rows
        c0 = np.zeros((3 * k, 3))
        c0[(3 * ident[:, None] + np.arange(3)).ravel(), np.tile(np.arange(3), ident.size)] = 1.0
        b0 = AtW @ c0
    return TransferSystem(K, B, b0, unknowns, np.zeros(0, np.int64), AtW)


def _summed(rows, cols, vals, shape) -> sp.csr_matrix:
    """The CSR matrix of the triplets (rows, cols, vals), duplicates summed in input order: by one
    ``np.bincount`` over ``row · n_cols + col`` (a sort of the keys where that range is large)."""
    n_rows, n_cols = shape
    key = rows.astype(np.int64) * n_cols + cols
    if n_rows * n_cols <= 2**22:
        w = np.bincount(key, weights=vals, minlength=n_rows * n_cols)
        nz = np.flatnonzero(np.bincount(key, minlength=n_rows * n_cols))
        data = w[nz]
    else:
        nz, inv = np.unique(key, return_inverse=True)
        data = np.bincount(inv, weights=vals, minlength=nz.size)
    indptr = np.r_[0, np.cumsum(np.bincount(nz // n_cols, minlength=n_rows))]
    return sp.csr_matrix((data, nz % n_cols, indptr), shape=shape)


def placement(V_src, F_src, V_tgt, F_tgt, P, label, n_comp) -> Placement:
    """Averaging operators of pair centroids, per component (see the class notes).

    ``Mtgt`` averages the target centroids of a component's real pairs (all its pairs if it has
    none), ``Msrc`` the source centroids of the same real pairs (a component with none follows ``Mglob``, the mean over all real pairs, which
    also moves the isolated target vertices)."""
    n_s, n_t, m_s, C = V_src.shape[0], V_tgt.shape[0], F_src.shape[0], n_comp
    ps, pt = P[:, 0], P[:, 1]
    comp = label[F_tgt[pt, 0]]
    real = ps < m_s
    cp, sr = comp[real], ps[real]
    cnt_s = np.bincount(cp, minlength=C).astype(float)
    sel = real | (cnt_s[comp] == 0)  # the same pairs on both sides: identity pairs only if nothing else
    ct, tt = comp[sel], pt[sel]
    cnt_t = np.bincount(ct, minlength=C).astype(float)
    Mt = _summed(np.repeat(ct, 3), F_tgt[tt].ravel(), np.repeat(1.0 / (3.0 * cnt_t[ct]), 3), (C, n_t))
    rows = np.repeat(cp, 3)
    vals = np.repeat(1.0 / (3.0 * np.maximum(cnt_s[cp], 1.0)), 3)
    colsv = F_src[sr].ravel()
    glob_vals = np.full(3 * sr.size, 1.0 / (3.0 * max(sr.size, 1)))
    for c in np.flatnonzero(cnt_s == 0):  # components with no real source partner: the global mean
        rows = np.r_[rows, np.full(3 * sr.size, c)]
        vals = np.r_[vals, glob_vals]
        colsv = np.r_[colsv, F_src[sr].ravel()]
    Ms = _summed(rows, colsv, vals, (C, n_s))
    Mg = _summed(np.zeros(3 * sr.size, np.int64), F_src[sr].ravel(), glob_vals, (1, n_s))
    return Placement(Ms, Mt, Mg, Ms @ V_src, Mt @ V_tgt, Mg @ V_src)


def refuse_non_finite():
    raise FloatingPointError("the transfer produced non-finite coordinates; refusing to return them")


def placement_shift(pl: Placement, Xsm: np.ndarray, Mtgt: sp.csr_matrix, Z: np.ndarray) -> np.ndarray:
    """Per component, the translation that places it (C, 3T): the mean displacement of its source
    centroids (poses Xsm (n_s, 3T)) minus that of its target centroids in the solution Z, with
    ``Mtgt`` the placement's target operator on Z's rows."""
    T = Xsm.shape[1] // 3
    d_src = pl.Msrc @ Xsm - np.repeat(pl.Msrc_rest, T, axis=1)
    return d_src - (Mtgt @ Z - np.repeat(pl.Mtgt_rest, T, axis=1))


def anchors(label, unknowns):
    """The lowest-index vertex of each component (components are numbered in that order)."""
    verts = unknowns[unknowns < label.size]
    _, first = np.unique(label[verts], return_index=True)
    return verts[first]


def factor(system, label, n_comp, anchors, fixed_verts, backend) -> Factor:
    """The factor of ``K`` with the given constrained vertices, and the anchors of the components
    they leave free, eliminated; with what a batch needs (restricted operators, scatter runs)."""
    n_t = label.size
    pos = np.full(int(system.unknowns.max()) + 1, -1, np.int64)
    pos[system.unknowns] = np.arange(system.n_unknowns)
    constrained_comp = np.zeros(n_comp, bool)
    constrained_comp[label[fixed_verts]] = True
    fixed_rows = pos[np.r_[fixed_verts, anchors[~constrained_comp]]]
    free = np.ones(system.n_unknowns, bool)
    free[fixed_rows] = False
    free_rows = np.flatnonzero(free)
    K = system.K[free_rows]
    try:
        fac = CholeskyFactor(K[:, free_rows], backend)
    except NotPositiveDefiniteError as exc:
        raise NotPositiveDefiniteError(
            f"the transfer system is not positive definite after anchoring ({exc}); "
            "the correspondence may leave part of the target unconstrained"
        ) from None
    Kfc = K[:, pos[fixed_verts]].tocsr()
    # Rows of the solution that are target vertices (the rest are fourth vertices), and which.
    y_rows = np.flatnonzero(system.unknowns[free_rows] < n_t)
    y_verts = system.unknowns[free_rows[y_rows]]
    return Factor(
        fac,
        free_rows,
        Kfc,
        constrained_comp,
        system.B[free_rows],
        system.b0[free_rows],
        y_rows,
        y_verts,
        kn.runs(y_rows, y_verts),
        None if system.AtW is None else FreeRows(system.AtW, free_rows),
    )


def on_rows(M: sp.csr_matrix, verts: np.ndarray, rows: np.ndarray, B: sp.csr_matrix) -> sp.csr_matrix:
    """M (C, n_t) on the solution's rows: column ``rows[j]`` of the result (C, rows of B) is column
    ``verts[j]`` of M (``verts`` and ``rows`` both increasing, so each row keeps its entry order);
    ``M_y @ Y`` is ``M @ Xt`` for Xt the solution Y scattered to the vertices, zero elsewhere."""
    Mv = M[:, verts].tocsr()
    Mv.sort_indices()
    return sp.csr_matrix((Mv.data, rows[Mv.indices], Mv.indptr), shape=(M.shape[0], B.shape[0]))


def rhs(XE: np.ndarray, B: sp.csr_matrix, b0: np.ndarray, ja: NativeArrays | None = None) -> np.ndarray:
    """``B [X; E] + b0`` (= ``B_x X + B_e E + b_0``) for stacked poses XE (n_s + m_s, 3, T):
    (rows of B, 3T), column c·T + t; by the compiled kernel when ``ja`` is given (the same sums in
    the same order)."""
    T = XE.shape[2]
    kern = _native.kernels() if ja is not None else None
    if kern is not None:
        R = np.empty((B.shape[0], 3 * T))
        kern.spmm(ja.Bp, ja.Bi, ja.Bx, XE.reshape(XE.shape[0], 3 * T), ja.b0, R)
        return R
    R = B @ XE.reshape(XE.shape[0], 3 * T)
    if b0.any():
        R += np.repeat(b0, T, axis=1)
    return R


class Layout(NamedTuple):
    """Where each target vertex of a result comes from: its component (``label``, -1 for a vertex on
    no usable triangle), the solved vertices and the isolated ones, and the placement operators."""

    V_tgt: np.ndarray
    n_s: int
    label: np.ndarray
    n_comp: int
    verts: np.ndarray
    isolated: np.ndarray
    placement: Placement


def finish(lay: Layout, f: Factor, idx, out, span, state, Y, fused: bool = True) -> None:
    """Write the target poses of ``span`` into ``out`` from the solution Y: the solved vertices,
    the constrained ones, each component placed (see the class notes), isolated vertices."""
    XE, P = state
    n_t, n_s = lay.V_tgt.shape[0], lay.n_s
    T = XE.shape[2]
    pl = lay.placement
    if live_native(f) is not None:
        _finish_native(lay, f, idx, out, span, XE, P, Y)
        return
    if fused and not idx.size and f.runs is not None and lay.n_comp == 1 and lay.verts.size == n_t:
        # One component, every vertex solved or an anchor: scatter, shift and transposition in one pass.
        Xsm = XE[:n_s].reshape(n_s, 3 * T)
        shift = placement_shift(pl, Xsm, f.Mtgt_y, Y)
        a, b = span
        if not kn.pose_major_runs(Y, f.runs, shift[0], out[a:b]):
            refuse_non_finite()
        return
    Xt = np.zeros((n_t, 3 * T))  # anchors stay at 0 until placed
    kn.scatter_rows(Xt, f.y_verts, Y, f.y_rows, f.runs)
    if idx.size:
        Xt[idx] = P
    Xsm = XE[:n_s].reshape(n_s, 3 * T)
    shift = placement_shift(pl, Xsm, pl.Mtgt, Xt)
    shift[f.constrained_comp] = 0.0
    if lay.n_comp == 1 and lay.verts.size == n_t:
        Xt += shift[0]
    else:
        Xt[lay.verts] += shift[lay.label[lay.verts]]
    iso = lay.isolated
    if iso.size:
        Xt[iso] = isolated_positions(lay, Xsm)
    a, b = span
    if not kn.pose_major(Xt, out[a:b]):
        refuse_non_finite()


def _finish_native(lay: Layout, f: Factor, idx, out, span, XE, P, Y) -> None:
    """:func:`finish` by the compiled kernel, Y on the rows of the solution order (see
    :class:`NativeArrays`): the same values (the same operations in the same order) written in
    one pass; the isolated vertices by numpy after it."""
    n_t, n_s = lay.V_tgt.shape[0], lay.n_s
    T = XE.shape[2]
    pl = lay.placement
    Xsm = XE[:n_s].reshape(n_s, 3 * T)
    shift = placement_shift(pl, Xsm, f.native.Mtgt_y, Y)
    shift[f.constrained_comp] = 0.0
    prow = np.full(n_t, -1, np.int64)
    if idx.size:
        prow[idx] = np.arange(idx.size)
    else:
        P = Y  # not read: no vertex has a constrained position
    a, b = span
    Y = np.ascontiguousarray(Y)  # the igl and cholespy backends may return another layout
    ok = _native.kernels().finish(
        Y,
        f.native.vrow,
        np.ascontiguousarray(P),
        prow,
        lay.label,
        np.ascontiguousarray(shift),
        out[a:b],
    )
    iso = lay.isolated
    if ok and iso.size:
        Xi = isolated_positions(lay, Xsm)
        ok = bool(np.isfinite(Xi).all())
        out[a:b, iso, :] = Xi.reshape(iso.size, 3, T).transpose(2, 0, 1)
    if not ok:
        refuse_non_finite()


def isolated_positions(lay: Layout, Xsm: np.ndarray) -> np.ndarray:
    """The isolated target vertices (on no usable triangle), moved by the mean displacement of
    all real pairs' source centroids: (iso, 3T) for poses Xsm (n_s, 3T)."""
    T, pl = Xsm.shape[1] // 3, lay.placement
    return (
        np.repeat(lay.V_tgt[lay.isolated], T, axis=1) + pl.Mglob @ Xsm - np.repeat(pl.Mglob_rest, T, axis=1)
    )
