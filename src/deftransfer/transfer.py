"""Deformation transfer: make the target perform the source's deformations (paper §4).

The system matrix depends only on the target rest mesh and the triangle correspondence, so
:class:`DeformationTransfer` assembles and factors it once; each batch of poses then costs one
sparse product for the right-hand side and one back-substitution. :func:`deformation_transfer`
wraps it for the one-call case.

The path, step by step (each a function below, in this order): :func:`_usable_pairs` (drop pairs
with a degenerate triangle), :func:`_fill_unmatched` (give unmatched target triangles a partner),
:func:`_components` (which target vertices are unknowns, and their connected parts),
:func:`_assemble` (the normal matrix ``K = AᵀWA`` and the right-hand-side operator, from per-pair
blocks), :func:`_placement` (the operators that fix each part's translation), :func:`_factor` (the
anchored Cholesky factor); then per batch :meth:`DeformationTransfer.rhs`,
:meth:`DeformationTransfer.solve` and the placement. The loops that make a batch fast (vertex-major
layout, threaded fourth vertices, overlapped chunks, run-length scatter, blocked transposition) live
in :mod:`deftransfer._kernels`.

References
----------
.. [1] R. W. Sumner and J. Popović, "Deformation Transfer for Triangle Meshes", ACM Transactions on
   Graphics 23(3) (SIGGRAPH 2004), §4, eq. 5-10.
.. [2] M. Botsch, R. Sumner, M. Pauly and M. Gross, "Deformation Transfer for Detail-Preserving
   Surface Editing", VMV 2006.
"""

from __future__ import annotations

import time
from collections import OrderedDict
from dataclasses import dataclass, replace
from functools import partial
from typing import NamedTuple

import numpy as np
import scipy.sparse as sp

from . import _kernels as kn
from . import _native
from . import _robust as rb
from . import geometry as geo
from ._checks import InputError, as_index_pairs, as_mesh, as_poses, check_coordinate_range
from .linalg import CholeskyFactor, NotPositiveDefiniteError, check_backend

__all__ = [
    "FORMULATIONS",
    "WEIGHTINGS",
    "UNMATCHED",
    "RobustParams",
    "TransferReport",
    "TransferSystem",
    "DeformationTransfer",
    "deformation_transfer",
]

#: ``"gradient"``: vertices only (Botsch et al. 2006), the default (it is the faster one);
#: ``"paper"``: vertices and the target's fourth vertices as unknowns (Sumner & Popović 2004, eq. 8).
FORMULATIONS = ("gradient", "paper")
#: ``"uniform"``: every matched pair weighs the same (the paper's energy, eq. 9);
#: ``"area"``: each pair weighted by its target triangle's area (the usual Poisson form).
WEIGHTINGS = ("uniform", "area")
#: What unmatched target triangles do: ``"auto"`` (small gaps take their neighbours' deformation,
#: large regions stay at rest), ``"fill"`` (all take their neighbours'), ``"identity"`` (all at rest).
UNMATCHED = ("auto", "fill", "identity")
#: ``unmatched="auto"``: an unmatched set deeper than this times √(target area) is a region.
REGION_DEPTH = 0.05
RobustParams = rb.RobustParams

_FACTOR_CACHE_SIZE = 4
#: Bytes of right-hand sides per chunk of poses in :meth:`DeformationTransfer.transfer`.
_CHUNK_BYTES = 64 * 2**20
#: Poses per chunk when a batch is split to overlap back-substitution and right-hand side.
_PIPELINE_POSES = 16
#: Overlap chunks only on systems up to this many unknowns (docs/performance.md has the measurements).
_PIPELINE_MAX_UNKNOWNS = 50_000
#: One pass for the scatter, placement shift and transposition of a batch where that applies.
_FUSED_FINISH = True
#: With the compiled kernels (:mod:`deftransfer._native`), on systems up to ``_PIPELINE_MAX_UNKNOWNS``
#: unknowns, a batch is cut into chunks of at most this many poses, as many chunks as a multiple of
#: the threads of :func:`_kernels.span_pool`, and each chunk runs its whole pipeline (right-hand
#: side, back-substitution, finish) on one of them (the solve's rate per column grows with the chunk:
#: docs/performance.md).
_NATIVE_POSES = 16
#: The set-up faults in the pages of an output array of this many poses (the CLI's batch).
_WARM_OUTPUT_POSES = 64


@dataclass(frozen=True)
class TransferReport:
    """What :class:`DeformationTransfer` found and did while setting up.

    Attributes
    ----------
    formulation, weighting, backend : str
        The choices in force (``backend``: the sparse Cholesky that holds the factor).
    n_pairs : int
        Triangle pairs given.
    n_energy_terms : int
        Pairs in the energy, after dropping degenerate faces and adding filled ones.
    n_degenerate_source, n_degenerate_target : int
        Zero-area or near-degenerate triangles (see :func:`geometry.degenerate_faces`), left out.
    n_dropped_pairs : int
        Given pairs left out because one of their triangles is degenerate.
    n_filled_faces : int
        Target triangles without a partner that take the partner of the nearest matched triangle
        (breadth-first over shared edges).
    n_identity_faces : int
        Target triangles held to the identity: in a part of the mesh with no matched triangle at
        all, in a region without a counterpart (``unmatched``), or touching a rest mask.
    n_held_vertices : int
        Target vertices held at their rest position (inside regions, on rest masks).
    n_components : int
        Connected components of the target (through shared vertices) in the energy; each has its
        own translation, fixed as described in :class:`DeformationTransfer`.
    n_isolated_vertices : int
        Target vertices on no non-degenerate face: moved by the mean source displacement.
    n_unknowns : int
        Size of the assembled system (before anchoring).
    factor_s : float
        Setup time in seconds: assembly plus factorization.
    assembly_s : float
        The part of ``factor_s`` before the factorization (checks, fill, assembly, placement).
    kernels : str
        ``"native"`` when the per-pose work runs in the compiled kernels (:mod:`deftransfer._native`),
        ``"numpy"`` when it runs in numpy and the backend's own solve.
    """

    formulation: str
    weighting: str
    backend: str
    n_pairs: int
    n_energy_terms: int
    n_degenerate_source: int
    n_degenerate_target: int
    n_dropped_pairs: int
    n_filled_faces: int
    n_identity_faces: int
    n_components: int
    n_held_vertices: int
    n_isolated_vertices: int
    n_unknowns: int
    factor_s: float
    assembly_s: float = 0.0
    kernels: str = "numpy"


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


class _Placement(NamedTuple):
    """Averaging operators of pair centroids that fix each component's translation."""

    Msrc: sp.csr_matrix  # (C, n_s): per component, the mean source centroid of its real pairs
    Mtgt: sp.csr_matrix  # (C, n_t): per component, the mean target centroid of its pairs
    Mglob: sp.csr_matrix  # (1, n_s): the mean source centroid of all real pairs
    Msrc_rest: np.ndarray  # (C, 3) the same, on the rest poses
    Mtgt_rest: np.ndarray
    Mglob_rest: np.ndarray


class _Factor(NamedTuple):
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
    AtW: _FreeRows | None  # AᵀW of all pairs on the free rows, built on first use (changed targets)
    Mtgt_y: sp.csr_matrix | None = None  # the placement's Mtgt on the rows of the solution (y_rows)
    native: _NativeArrays | None = None  # what the compiled kernels read, where they are used


class _NativeArrays(NamedTuple):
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
    AtW: _FreeRows | None


def _native_arrays(f: _Factor, system: TransferSystem, n_t: int, perm: np.ndarray | None) -> _NativeArrays:
    """The :class:`_NativeArrays` of factor entry f, on the factor's ordering ``perm`` if given."""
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
        AtW = None if system.AtW is None else _FreeRows(system.AtW, f.free_rows[perm])
    return _NativeArrays(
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


def _live_native(f: _Factor) -> _NativeArrays | None:
    """The arrays of factor entry f for the compiled kernels when they are loaded, else None (then
    the numpy path runs: every step of a batch asks this, so all of them take the same path)."""
    return f.native if f.native is not None and _native.kernels() is not None else None


class _FreeRows:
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
def _warm_first_batch(V_src, F_src, V_tgt, F_tgt, formulation: str) -> None:
    """Let the first batch of the process cost what later ones do (docs/performance-solver.md,
    "What the first batch pays for"): the allocator's mmap threshold raised and the thread pool
    started (:func:`_kernels.warm_up`), and, where the compiled kernels run whole chunks on threads,
    each chunk thread's arena grown by about a chunk's work arrays (16 poses of the stacked source
    and of the right-hand side, a quarter more for the rest; with one usable CPU the chunks run on
    the calling thread, and this is skipped) and the pages of an output array of
    :data:`_WARM_OUTPUT_POSES` poses faulted in, in the background while the set-up goes on."""
    kn.warm_up()
    n = V_tgt.shape[0] + (F_tgt.shape[0] if formulation == "paper" else 0)  # about the unknowns
    if n <= _PIPELINE_MAX_UNKNOWNS and _native.enabled():
        if kn.span_pool()._max_workers > 1:  # else the chunks run on the calling thread
            rows = V_src.shape[0] + F_src.shape[0] + n
            kn.warm_chunk_threads(10 * 3 * _NATIVE_POSES * rows)  # 8 bytes a double, a quarter more
        kn.warm_output(8 * 3 * _WARM_OUTPUT_POSES * V_tgt.shape[0])


def _usable_pairs(V_src, F_src, V_tgt, F_tgt, pairs):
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


def _energy_pairs(V_tgt, F_tgt, P, deg_t, m_s, fill_unmatched, unmatched, region_depth):
    """The energy's pairs: the usable pairs P, then one pair per unmatched usable target face (its
    nearest matched face's partner, or ``m_s`` for the identity, by the ``unmatched`` policy).
    Returns ``(pairs, extra)`` with the added pairs apart."""
    extra = np.zeros((0, 2), np.int64)
    if fill_unmatched:
        matched = np.zeros(F_tgt.shape[0], bool)
        matched[P[:, 1]] = True
        adj = geo.face_adjacency(F_tgt, V_tgt.shape[0]) if np.any(~deg_t & ~matched) else None
        extra, _ = _fill_unmatched(F_tgt, V_tgt.shape[0], P, ~deg_t, identity_index=m_s, adj=adj)
        if unmatched == "identity":
            extra[:, 0] = m_s
        elif unmatched == "auto" and np.any(extra[:, 0] < m_s):
            extra[_regions(V_tgt, F_tgt, P, extra, ~deg_t, region_depth, adj), 0] = m_s
    return np.concatenate([P, extra]), extra


def _rest_faces(pairs, F_tgt, rest_vertices, deg_t, identity_index):
    """The energy's pairs with every usable target face that touches a rest-mask vertex held to the
    identity instead (one identity pair per such face, its other pairs dropped)."""
    mask = np.zeros(int(F_tgt.max()) + 1, bool)
    mask[rest_vertices] = True
    touch = mask[F_tgt].any(axis=1) & ~deg_t
    keep = pairs[~touch[pairs[:, 1]]]
    faces = np.flatnonzero(touch)
    return np.concatenate([keep, np.stack([np.full(faces.size, identity_index), faces], axis=1)])


def _held_vertices(F_tgt, P, identity_index, label, rest_vertices, hold_regions=True):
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


def _components(F_tgt, n_t, P, deg_t, fill_unmatched):
    """Connected components (through shared vertices) of the target faces in the energy:
    ``(n_comp, label)``, label (n_t,) the component of each vertex, -1 for vertices on no such face.

    Without filling, a target vertex on a usable face but on no matched one is an error."""
    n_comp, label = geo.face_components(F_tgt, n_t, geo.unique_ints(P[:, 1]))
    if not fill_unmatched:
        used = np.zeros(n_t, bool)
        used[F_tgt[~deg_t].ravel()] = True
        uncovered = used & (label < 0)
        if uncovered.any():
            raise InputError(
                f"{int(uncovered.sum())} target vertices lie on no matched triangle (first: vertex "
                f"{int(np.argmax(uncovered))}); the transfer would be singular. Use fill_unmatched=True "
                "or a correspondence that covers every target triangle"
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


def _assemble(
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
    :class:`TransferSystem` with ``free`` left empty (the anchors are fixed by :func:`_factor`).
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


def _placement(V_src, F_src, V_tgt, F_tgt, P, label, n_comp) -> _Placement:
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
    if C == 1 and sr.size:  # one component with real pairs: its mean is the global one, entry for entry
        return _Placement(Ms, Mt, Ms, Ms @ V_src, Mt @ V_tgt, Ms @ V_src)
    Mg = _summed(np.zeros(3 * sr.size, np.int64), F_src[sr].ravel(), glob_vals, (1, n_s))
    return _Placement(Ms, Mt, Mg, Ms @ V_src, Mt @ V_tgt, Mg @ V_src)


def _refuse_non_finite():
    raise FloatingPointError("the transfer produced non-finite coordinates; refusing to return them")


def _placement_shift(pl: _Placement, Xsm: np.ndarray, Mtgt: sp.csr_matrix, Z: np.ndarray) -> np.ndarray:
    """Per component, the translation that places it (C, 3T): the mean displacement of its source
    centroids (poses Xsm (n_s, 3T)) minus that of its target centroids in the solution Z, with
    ``Mtgt`` the placement's target operator on Z's rows."""
    T = Xsm.shape[1] // 3
    d_src = pl.Msrc @ Xsm - np.repeat(pl.Msrc_rest, T, axis=1)
    return d_src - (Mtgt @ Z - np.repeat(pl.Mtgt_rest, T, axis=1))


def _anchors(label, unknowns):
    """The lowest-index vertex of each component (components are numbered in that order)."""
    verts = unknowns[unknowns < label.size]
    _, first = np.unique(label[verts], return_index=True)
    return verts[first]


def _factor(system, label, n_comp, anchors, fixed_verts, backend) -> _Factor:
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
    return _Factor(
        fac,
        free_rows,
        Kfc,
        constrained_comp,
        system.B[free_rows],
        system.b0[free_rows],
        y_rows,
        y_verts,
        kn.runs(y_rows, y_verts),
        None if system.AtW is None else _FreeRows(system.AtW, free_rows),
    )


def _on_rows(M: sp.csr_matrix, verts: np.ndarray, rows: np.ndarray, B: sp.csr_matrix) -> sp.csr_matrix:
    """M (C, n_t) on the solution's rows: column ``rows[j]`` of the result (C, rows of B) is column
    ``verts[j]`` of M (``verts`` and ``rows`` both increasing, so each row keeps its entry order);
    ``M_y @ Y`` is ``M @ Xt`` for Xt the solution Y scattered to the vertices, zero elsewhere."""
    Mv = M[:, verts].tocsr()
    Mv.sort_indices()
    return sp.csr_matrix((Mv.data, rows[Mv.indices], Mv.indptr), shape=(M.shape[0], B.shape[0]))


def _chunk_poses(n_t: int, n_unknowns: int) -> int:
    """Poses per chunk that keep a chunk's right-hand sides within ``_CHUNK_BYTES`` (at least one)."""
    return max(1, _CHUNK_BYTES // (24 * max(n_t, n_unknowns)))


def _rhs(XE: np.ndarray, B: sp.csr_matrix, b0: np.ndarray, ja: _NativeArrays | None = None) -> np.ndarray:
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


class DeformationTransfer:
    """Factor-once deformation transfer from a source mesh to a target mesh.

    Parameters
    ----------
    V_src : (n_s, 3) float64
        Source rest pose.
    F_src : (m_s, 3) int64
        Source triangles (every source pose shares them).
    V_tgt : (n_t, 3) float64
        Target rest pose.
    F_tgt : (m_t, 3) int64
        Target triangles.
    pairs : (k, 2) int64
        Triangle correspondence: rows (source face, target face). A face may appear in many pairs.
    formulation : {"gradient", "paper"}
        Unknowns: target vertices only (default, faster), or vertices and fourth vertices.
    weighting : {"uniform", "area"}
        Weight of each pair's term: equal (the paper) or the target triangle's area / mean area.
    backend : {"cholespy", "cholmod", "igl", "scipy"}, optional
        Sparse Cholesky backend (:mod:`deftransfer.linalg`); by default ``"cholmod"`` when cvxopt's
        CHOLMOD loads, else cholespy (:func:`linalg.default_backend`).
    fill_unmatched : bool
        Give target triangles without a partner a term (default): see ``unmatched``. If False, an
        uncovered target vertex is an error.
    unmatched : {"auto", "fill", "identity"}
        What the unmatched target triangles do. ``"fill"``: each takes the partner of its nearest
        matched triangle (breadth-first over shared edges). ``"identity"``: each is held to the
        identity (stays at rest). ``"auto"`` (default): the unmatched triangles fall into connected
        sets; a set whose deepest triangle is at most ``region_depth · √(target area)`` from the
        matched ones (geodesic on the face graph) is a *gap* and is filled, a deeper set is a
        *region* and stays at rest.
    stabilize : "all" or (s,) int64, optional
        Remove each source pose's global rigid motion relative to the source rest pose before the
        transfer: the best rotation and translation (Kabsch) fitted on all vertices or on the given
        ones. Off by default: it does not help the face and destroys the horse's gallop, whose
        global motion is part of the pose.
    rigid_parts : list of (r,) int64, optional
        Rigid masks: each a set of target vertices that moves as one rigid body (teeth, eyes). Every
        triangle with its three vertices in a part targets the part's common rotation per pose
        (the polar rotation of the mean of the targets its pairs would otherwise have), with its
        weight multiplied by ``RIGID_WEIGHT`` (1e4); the right-hand side changes, the factor is
        built once.
    hold_regions : bool
        Hold the vertices inside a region (those whose triangles are all held to the identity, in a
        part of the target that has real pairs) at their rest position (default): the region's
        border then cannot bend it. If False, only the region's terms hold it.
    region_depth : float
        The depth that separates a gap from a region, relative to √(target area) (default 0.05).
    robust : bool
        Detect implausible source gradients per pose and replace them (default; see
        :mod:`deftransfer._robust`); :attr:`last_replaced` counts them per pose.
    robust_params : RobustParams, optional
        The detector's thresholds (tau 10, stretch 20, grow 8, shrink 16, 4 passes by default).
    face_weights : (m_t,) or (n_t,) float64, optional
        Per-region weights on the target: each target face's terms are multiplied by its weight
        (a per-vertex map gives each face the mean of its three vertices). Positive and finite.
    rest_vertices : (r,) int64, optional
        A rest mask: these target vertices are held at their rest position and every target face
        touching one of them is held to the identity.

    Attributes
    ----------
    report : TransferReport
        What was found and done during setup (degenerate faces, filled faces, components, timings).
    system : TransferSystem
        The assembled normal matrix, right-hand-side operator and unknowns.
    pairs : (k, 2) int64
        The energy's terms: (source face, or m_s for the identity, target face).

    Notes
    -----
    For each pair (s, t) the source deformation gradient is ``S_s = Ṽ_s V_s⁻¹`` with the frame
    ``V = [v2 − v1, v3 − v1, v4 − v1]`` and ``v4 = v1 + (v2−v1)×(v3−v1)/sqrt(|(v2−v1)×(v3−v1)|)``.
    The target's deformed vertices minimise (Sumner & Popović 2004, eq. 9)

    .. math:: E(x) = \\sum_{(s,t)} w_{st} \\lVert S_s - T_t(x) \\rVert_F^2,

    with ``T_t = T̃_t V_t⁻¹`` linear in the unknowns. The normal equations ``AᵀA x = Aᵀ c`` share one
    matrix for x, y and z, so it is factored once (sparse Cholesky) and every pose, or a batch of
    poses, costs one back-substitution with 3·T right-hand sides.

    *Paper* formulation: the unknowns are the target vertices and one fourth vertex per matched target
    triangle; ``T_t`` is then the full 3×3 frame map. *Gradient* formulation (Botsch et al. 2006): the
    free fourth vertex of each target triangle takes ``T_t n = S_s n`` at the optimum, which leaves,
    per pair, the in-plane gradient ``∇x`` of the piecewise-linear target against ``S_s``; with equal
    weights the two give the same vertices to round-off, with ``n_t`` instead of ``n_t + m_t`` unknowns.
    Since ``∇`` maps into the triangle's plane, ``∇ᵀ S = ∇ᵀ (S P)`` with ``P`` the projection onto the
    plane, so no projection is needed on the right-hand side.

    The right-hand side is linear in the source pose's vertices and fourth-vertex offsets:
    ``Aᵀ c = B_x X + B_e E + b_0``. ``K``, ``B = [B_x | B_e]`` and ``b_0`` come from per-pair
    blocks: with ``T_t[c, :]ᵀ = C_t x_c`` over the target triangle's local unknowns and
    ``S_s[c, :]ᵀ = S_s [x_1, x_2, x_3, e]_c`` over the source triangle's vertices and fourth-vertex
    offset, ``K = Σ w C_tᵀ C_t`` and ``B = Σ w C_tᵀ S_s`` (see :func:`_assemble`).

    **Global position.** The energy fixes each connected component of the target only up to a
    translation. Each component is solved with its lowest-index vertex anchored, then translated so
    that the mean displacement of the centroids of its matched target triangles equals the mean
    displacement of the centroids of the source triangles they are matched to (each pair counted
    once). The rest pose therefore returns the target rest pose exactly, and self-transfer returns the
    source pose. A component that contains a positional constraint is placed by it instead.

    Examples
    --------
    >>> import numpy as np
    >>> V = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]])
    >>> F = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])
    >>> pairs = np.stack([np.arange(4), np.arange(4)], axis=1)
    >>> dt = DeformationTransfer(V, F, V, F, pairs)
    >>> np.allclose(dt.transfer(2.0 * V + 1.0), 2.0 * V + 1.0)
    True
    """

    def __init__(
        self,
        V_src,
        F_src,
        V_tgt,
        F_tgt,
        pairs,
        *,
        formulation: str = "gradient",
        weighting: str = "uniform",
        backend: str | None = None,
        fill_unmatched: bool = True,
        unmatched: str = "auto",
        region_depth: float = REGION_DEPTH,
        robust: bool = True,
        robust_params: RobustParams | None = None,
        face_weights=None,
        rest_vertices=None,
        hold_regions: bool = True,
        stabilize=None,
        rigid_parts=None,
    ):
        t0 = time.perf_counter()
        if formulation not in FORMULATIONS:
            raise InputError(f"formulation should be one of {FORMULATIONS}, got {formulation!r}")
        if weighting not in WEIGHTINGS:
            raise InputError(f"weighting should be one of {WEIGHTINGS}, got {weighting!r}")
        V_src, F_src = as_mesh(V_src, F_src, "source")
        V_tgt, F_tgt = as_mesh(V_tgt, F_tgt, "target")
        check_coordinate_range(V_src, "source")
        check_coordinate_range(V_tgt, "target")
        check_backend(backend)  # before the assembly: a bad name fails at once
        face_weights, rest_vertices = _check_options(
            unmatched, region_depth, face_weights, rest_vertices, F_tgt, V_tgt.shape[0]
        )
        rigid_faces, face_weights = _rigid_faces(rigid_parts, F_tgt, V_tgt.shape[0], face_weights)
        given = as_index_pairs(pairs, F_src.shape[0], F_tgt.shape[0], "pairs", ("source face", "target face"))
        self.V_src, self.F_src, self.V_tgt, self.F_tgt = V_src, F_src, V_tgt, F_tgt
        self._F64 = np.array(F_src, dtype=np.int64)  # writable: the compiled kernels' one type
        _warm_first_batch(V_src, F_src, V_tgt, F_tgt, formulation)
        self.formulation, self.weighting = formulation, weighting
        n_t = V_tgt.shape[0]
        P, deg_s, deg_t, n_dropped = _usable_pairs(V_src, F_src, V_tgt, F_tgt, given)
        m_s = F_src.shape[0]
        pairs, extra = _energy_pairs(V_tgt, F_tgt, P, deg_t, m_s, fill_unmatched, unmatched, region_depth)
        if rest_vertices is not None:
            pairs = _rest_faces(pairs, F_tgt, rest_vertices, deg_t, m_s)
        self.pairs = pairs
        self._n_comp, label = _components(F_tgt, n_t, self.pairs, deg_t, fill_unmatched)
        self._label = np.ascontiguousarray(label, dtype=np.int64)
        _check_in_energy(rest_vertices, self._label)
        self._held = _held_vertices(F_tgt, self.pairs, m_s, self._label, rest_vertices, hold_regions)
        Vinv_src = geo.inverse_frames(V_src, F_src, deg_s)  # shared by the assembly and the robust check
        args = (V_src, F_src, V_tgt, F_tgt, self.pairs, self._label, Vinv_src, deg_t)
        system = _assemble(*args, formulation, weighting, face_weights)
        self._placement = _placement(V_src, F_src, V_tgt, F_tgt, self.pairs, self._label, self._n_comp)
        self._verts = np.flatnonzero(self._label >= 0)  # target vertices that are unknowns
        self._isolated = np.flatnonzero(self._label < 0)  # target vertices on no usable triangle
        self._anchors = _anchors(self._label, system.unknowns)
        self._backend_request, self._factors, self._system = backend, OrderedDict(), system
        self._robust = _robust_setup(V_src, F_src, deg_s, Vinv_src, robust_params) if robust else None
        if self._robust is not None:
            kn.pool().submit(self._robust.nb)  # the ring table, built beside the rest of the set-up
        self._stabilize = _check_stabilize(stabilize, V_src.shape[0])
        self._rigid = _rigid_setup(V_src, F_src, Vinv_src, self.pairs, rigid_faces)
        #: Per pose of the last :meth:`transfer` call: source gradients replaced as implausible.
        self.last_replaced = np.zeros(0, np.int64)
        t1 = time.perf_counter()
        base = self._factor_for(self._held)  # the factor of a plain transfer, now
        _native.load()  # built once per machine, then loaded from the cache (docs/performance.md)
        self._system = replace(system, free=base.free_rows)
        self.report = self._make_report(given, extra, deg_s, deg_t, n_dropped, base, t0, t1)

    def _make_report(self, given, extra, deg_s, deg_t, n_dropped, base, t0, t1) -> TransferReport:
        m_s = self.F_src.shape[0]
        return TransferReport(
            formulation=self.formulation,
            weighting=self.weighting,
            backend=base.fac.backend,
            n_pairs=int(given.shape[0]),
            n_energy_terms=int(self.pairs.shape[0]),
            n_degenerate_source=int(deg_s.sum()),
            n_degenerate_target=int(deg_t.sum()),
            n_dropped_pairs=n_dropped,
            n_filled_faces=int(np.sum(extra[:, 0] < m_s)),
            n_identity_faces=int(np.sum(self.pairs[:, 0] == m_s)),
            n_components=int(self._n_comp),
            n_held_vertices=int(self._held.size),
            n_isolated_vertices=int(self.V_tgt.shape[0] - self._verts.size),
            n_unknowns=self._system.n_unknowns,
            factor_s=time.perf_counter() - t0,
            assembly_s=t1 - t0,
            kernels="native" if base.native is not None and _native.kernels() is not None else "numpy",
        )

    @property
    def system(self) -> TransferSystem:
        """The assembled system (see :class:`TransferSystem`)."""
        return self._system

    def _factor_for(self, fixed_verts: np.ndarray) -> _Factor:
        """The factor with the anchors and the given constrained vertices eliminated (cached)."""
        key = fixed_verts.tobytes()
        if key in self._factors:
            self._factors.move_to_end(key)
            return self._factors[key]
        entry = _factor(
            self._system,
            self._label,
            self._n_comp,
            self._anchors,
            fixed_verts,
            self._backend_request,
        )
        entry = entry._replace(Mtgt_y=_on_rows(self._placement.Mtgt, entry.y_verts, entry.y_rows, entry.B))
        if _native.enabled():
            perm = entry.fac.ordering()  # the compiled solve works in place on the factor's rows
            entry = entry._replace(native=_native_arrays(entry, self._system, self.V_tgt.shape[0], perm))
        self._factors[key] = entry
        if len(self._factors) > _FACTOR_CACHE_SIZE:
            self._factors.popitem(last=False)
        return entry

    @property
    def backend(self) -> str:
        """The sparse Cholesky backend in use."""
        return self.report.backend

    # -- per batch -------------------------------------------------------------------------------
    def rhs(self, X: np.ndarray) -> np.ndarray:
        """Right-hand sides of the anchored system for source poses X (T, n_s, 3).

        Returns
        -------
        (N_f, 3T) float64
            ``B [X; E] + b_0`` on the :attr:`TransferSystem.free` unknowns; column ``c·T + t`` is
            coordinate c of pose t. :meth:`solve` solves it.
        """
        X, _ = as_poses(X, self.V_src.shape[0], "X")
        f = self._factor_for(self._held)
        nat = _live_native(f)
        R = _rhs(self._stacked(X), f.B, f.b0, nat)
        if nat is not None and nat.perm is not None:
            R[nat.perm] = R.copy()  # computed on the factor's rows: back to the free rows' order
        if self._held.size:  # held vertices are known: their coupling moves to the right-hand side
            R -= f.Kfc @ np.tile(self.V_tgt[self._held], (1, X.shape[0]))
        return R

    def solve(self, R: np.ndarray) -> np.ndarray:
        """The anchored system's solution for right-hand sides R (N_f, k) from :meth:`rhs`."""
        return self._factor_for(self._held).fac.solve(R)

    def _stacked(self, X: np.ndarray, ratio: bool = False):
        """``[X; E]`` for poses X (T, n_s, 3): the vertices and the fourth-vertex offsets of the
        source triangles, vertex-major, in one (n_s + m_s, 3, T) array (columns c·T + t). With
        ``ratio``, ``(XE, A)`` where A (T, m_s) is the robust check's area ratio ``|e|² / da0``
        when the compiled kernel computed it on the way, else None."""
        n_s, m_s, T = X.shape[1], self.F_src.shape[0], X.shape[0]
        XE = np.empty((n_s + m_s, 3, T))
        kern = _native.kernels()
        if kern is not None:
            A = np.empty((T, m_s)) if ratio and self._robust is not None else None
            da0 = None if A is None else self._robust.da0
            # Bit-identical to the numpy path, which redoes the offsets if any (face, pose) needs
            # edges rescaled (|c|² out of range, or not finite).
            if not kern.stack(np.ascontiguousarray(X), self._F64, XE, da0, A):
                return (XE, A) if ratio else XE
        else:
            XE[:n_s] = X.transpose(1, 2, 0)
        kn.fourth_vertex_offsets_cm(X, self.F_src, out=XE[n_s:])
        return (XE, None) if ratio else XE

    def transfer(self, V_src_def, constraints=None) -> np.ndarray:
        """Transfer one source pose (n_s, 3) or a batch (T, n_s, 3) onto the target.

        Parameters
        ----------
        V_src_def : (n_s, 3) or (T, n_s, 3) float64
            Deformed source pose(s), with the source rest pose's faces.
        constraints : tuple (idx, pos), optional
            Hard positional constraints: target vertex indices idx (c,) and their positions pos,
            (c, 3) for every pose or (T, c, 3) per pose. The factor is cached per set of indices.

        Returns
        -------
        (n_t, 3) or (T, n_t, 3) float64
            The deformed target, with the target's faces.

        Raises
        ------
        InputError
            Bad shapes, NaN input, bad constraints.

        Notes
        -----
        Per chunk of poses: the stacked source ``[X; E]``, one sparse product ``R = B [X; E] + b_0``
        (minus the constrained vertices' coupling ``K_fc P``), one back-substitution ``K_ff Y = R``,
        then the scatter to the target's vertices and the placement of each component. Chunks keep
        the right-hand sides within ~64 MB. On small systems, with the compiled kernels
        (:mod:`deftransfer._native`), the batch is cut into chunks of at most 16 poses, as many as
        a multiple of the usable CPUs, and each chunk's whole pipeline runs on one thread; without
        them, chunks of 16 poses, one chunk's back-substitution beside the next one's right-hand side
        (:func:`_kernels.pipelined`). With a simplicial factor a pose's result does not depend on its
        chunk, bit for bit.
        """
        X, single = as_poses(V_src_def, self.V_src.shape[0], "V_src_def")
        check_coordinate_range(X, "V_src_def")
        if self._stabilize is not None:
            X = _stabilized(X, self.V_src, self._stabilize)
        T = X.shape[0]
        idx, pos = np.zeros(0, np.int64), None
        if constraints is not None:
            idx, pos = self._check_constraints(constraints, T)
        idx, pos = self._with_held(idx, pos, T)
        f = self._factor_for(idx)
        self.last_replaced = np.zeros(T, np.int64)
        chunk = _chunk_poses(self.V_tgt.shape[0], self._system.n_unknowns)
        if T > _PIPELINE_POSES:
            chunk = min(chunk, _PIPELINE_POSES)
        spans = [(s, min(s + chunk, T)) for s in range(0, T, chunk)]
        out = np.empty((T, self.V_tgt.shape[0], 3))
        prepare = partial(self._prepare, X, f, idx, pos)
        finish = partial(self._finish, f, idx, out)
        workers = kn.span_pool()._max_workers
        small = self._system.n_unknowns <= _PIPELINE_MAX_UNKNOWNS
        nat = _live_native(f)
        if nat is not None and nat.perm is not None:
            solve1 = solve = f.fac.solve_ordered  # the right-hand sides are on the factor's rows
        else:
            solve, solve1 = f.fac.solve, partial(f.fac.solve, split=False)
        if nat is not None and T > 1 and small:
            # Each chunk's whole pipeline on one thread, as many chunks at once as there are threads
            # (one after the other where the process may use one CPU only).
            n_spans = workers * -(-T // (workers * _NATIVE_POSES))
            step = -(-T // n_spans)
            spans = [(s, min(s + step, T)) for s in range(0, T, step)]

            def run(span):
                state, R = prepare(span)
                finish(span, state, solve1(R))

            if workers > 1:
                list(kn.span_pool().map(run, spans))
            else:
                for span in spans:
                    run(span)
        elif len(spans) > 1 and small:
            # Both cores are busy already (a chunk's solve beside the next one's right-hand side).
            kn.pipelined(spans, prepare, solve1, finish)
        else:
            for span in spans:
                state, R = prepare(span)
                finish(span, state, solve(R))
        return out[0] if single else out

    def _prepare(self, X, f, idx, pos, span):
        """The right-hand sides of the poses ``X[a:b]``: ``((XE, P), R)`` with the stacked source XE
        and the constrained positions P (vertex-major, (c, 3T)), both needed by :meth:`_finish`."""
        a, b = span
        XE, A = self._stacked(X[a:b], ratio=True)
        nat = _live_native(f)
        R = _rhs(XE, f.B, f.b0, nat)  # on the rows of the solution order (see _NativeArrays)
        AtW, Kfc = (nat.AtW, nat.Kfc) if nat is not None else (f.AtW, f.Kfc)
        if self._robust is not None:
            skip = None if self._rigid is None else self._rigid.in_part
            self.last_replaced[a:b] = _robust_correction(self._robust, XE, self.pairs, AtW, R, skip, A)
        if self._rigid is not None:
            _rigid_correction(self._rigid, XE, AtW(), R)
        P = None
        if idx.size:
            P = kn.vertex_major(pos[a:b]).reshape(idx.size, 3 * (b - a))
            R -= Kfc @ P
        return (XE, P), R

    def _finish(self, f, idx, out, span, state, Y) -> None:
        """Write the target poses of ``span`` into ``out`` from the solution Y: the solved vertices,
        the constrained ones, each component placed (see the class notes), isolated vertices."""
        XE, P = state
        n_t, n_s = self.V_tgt.shape[0], self.V_src.shape[0]
        T = XE.shape[2]
        pl = self._placement
        if _live_native(f) is not None:
            self._finish_native(f, idx, out, span, XE, P, Y)
            return
        if (
            _FUSED_FINISH
            and not idx.size
            and f.runs is not None
            and self._n_comp == 1
            and self._verts.size == n_t
        ):
            # One component, every vertex solved or an anchor: scatter, shift and transposition in one pass.
            Xsm = XE[:n_s].reshape(n_s, 3 * T)
            shift = _placement_shift(pl, Xsm, f.Mtgt_y, Y)
            a, b = span
            if not kn.pose_major_runs(Y, f.runs, shift[0], out[a:b]):
                _refuse_non_finite()
            return
        Xt = np.zeros((n_t, 3 * T))  # anchors stay at 0 until placed
        kn.scatter_rows(Xt, f.y_verts, Y, f.y_rows, f.runs)
        if idx.size:
            Xt[idx] = P
        Xsm = XE[:n_s].reshape(n_s, 3 * T)
        shift = _placement_shift(pl, Xsm, pl.Mtgt, Xt)
        shift[f.constrained_comp] = 0.0
        if self._n_comp == 1 and self._verts.size == n_t:
            Xt += shift[0]
        else:
            Xt[self._verts] += shift[self._label[self._verts]]
        iso = self._isolated
        if iso.size:
            Xt[iso] = self._isolated_positions(Xsm)
        a, b = span
        if not kn.pose_major(Xt, out[a:b]):
            _refuse_non_finite()

    def _finish_native(self, f, idx, out, span, XE, P, Y) -> None:
        """:meth:`_finish` by the compiled kernel, Y on the rows of the solution order (see
        :class:`_NativeArrays`): the same values (the same operations in the same order) written in
        one pass; the isolated vertices by numpy after it."""
        n_t, n_s = self.V_tgt.shape[0], self.V_src.shape[0]
        T = XE.shape[2]
        pl = self._placement
        Xsm = XE[:n_s].reshape(n_s, 3 * T)
        shift = _placement_shift(pl, Xsm, f.native.Mtgt_y, Y)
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
            self._label,
            np.ascontiguousarray(shift),
            out[a:b],
        )
        iso = self._isolated
        if ok and iso.size:
            Xi = self._isolated_positions(Xsm)
            ok = bool(np.isfinite(Xi).all())
            out[a:b, iso, :] = Xi.reshape(iso.size, 3, T).transpose(2, 0, 1)
        if not ok:
            _refuse_non_finite()

    def _isolated_positions(self, Xsm: np.ndarray) -> np.ndarray:
        """The isolated target vertices (on no usable triangle), moved by the mean displacement of
        all real pairs' source centroids: (iso, 3T) for poses Xsm (n_s, 3T)."""
        T, pl = Xsm.shape[1] // 3, self._placement
        return (
            np.repeat(self.V_tgt[self._isolated], T, axis=1)
            + pl.Mglob @ Xsm
            - np.repeat(pl.Mglob_rest, T, axis=1)
        )

    def _with_held(self, idx, pos, T):
        """The constraints with the held vertices (at rest) added where not constrained already."""
        held = self._held[~np.isin(self._held, idx)]
        if held.size == 0:
            return idx, pos
        hp = np.broadcast_to(self.V_tgt[held], (T, held.size, 3))
        all_idx = np.r_[idx, held]
        all_pos = hp if pos is None else np.concatenate([pos, hp], axis=1)
        order = np.argsort(all_idx)
        return all_idx[order], np.ascontiguousarray(all_pos[:, order])

    def _check_constraints(self, constraints, T):
        try:
            idx, pos = constraints
        except (TypeError, ValueError):
            raise InputError(
                "constraints should be a pair (vertex indices (c,), positions (c, 3) or (T, c, 3))"
            ) from None
        idx = np.asarray(idx)
        if idx.ndim != 1 or not np.issubdtype(idx.dtype, np.integer):
            raise InputError(
                f"constraint indices should be a 1-D integer array, got shape {idx.shape}, dtype {idx.dtype}"
            )
        idx = idx.astype(np.int64)
        n_t = self.V_tgt.shape[0]
        if idx.size and (idx.min() < 0 or idx.max() >= n_t):
            raise InputError(f"constraint index out of range: the target has {n_t} vertices")
        if np.unique(idx).size != idx.size:
            raise InputError("constraint indices contain duplicates")
        if idx.size and np.any(self._label[idx] < 0):
            raise InputError(
                f"constrained vertex {int(idx[self._label[idx] < 0][0])} is not part of the energy"
            )
        pos = np.asarray(pos, dtype=np.float64)
        if pos.shape == (idx.size, 3):
            pos = np.broadcast_to(pos, (T, idx.size, 3))
        if pos.shape != (T, idx.size, 3):
            raise InputError(
                f"constraint positions should have shape ({idx.size}, 3) or ({T}, {idx.size}, 3), got {pos.shape}"
            )
        if not np.all(np.isfinite(pos)):
            raise InputError("constraint positions contain NaN or Inf")
        order = np.argsort(idx)
        return idx[order], np.ascontiguousarray(pos[:, order])


def _check_options(unmatched, region_depth, face_weights, rest_vertices, F_tgt, n_t):
    """Check the unmatched policy and the region options; ``(face_weights, rest_vertices)`` as arrays."""
    if unmatched not in UNMATCHED:
        raise InputError(f"unmatched should be one of {UNMATCHED}, got {unmatched!r}")
    if not (np.isfinite(region_depth) and region_depth >= 0):
        raise InputError(f"region_depth should be a finite number >= 0, got {region_depth!r}")
    return _check_weights(face_weights, n_t, F_tgt), _check_indices(rest_vertices, n_t, "rest_vertices")


#: Weight of the terms of a rigid part's triangles, relative to the others.
RIGID_WEIGHT = 1e4


def _rigid_faces(rigid_parts, F_tgt, n_t, face_weights):
    """Per rigid part (a list of target vertex index arrays), its faces: those with all three
    vertices in the part; and the face weights with those faces' multiplied by ``RIGID_WEIGHT``."""
    if rigid_parts is None or len(rigid_parts) == 0:
        return [], face_weights
    w = np.ones(F_tgt.shape[0]) if face_weights is None else face_weights.copy()
    out = []
    for k, part in enumerate(rigid_parts):
        idx = _check_indices(part, n_t, f"rigid part {k}")
        inside = np.zeros(n_t, bool)
        inside[idx] = True
        faces = np.flatnonzero(inside[F_tgt].all(axis=1))
        if faces.size == 0:
            raise InputError(f"rigid part {k}: no target triangle has all three vertices in it")
        w[faces] *= RIGID_WEIGHT
        out.append(faces)
    return out, w


class _RigidSetup(NamedTuple):
    """Per rigid part: the rows of its pairs in the energy and their source faces (m_s for the
    identity); the source's rest frames; and which pairs belong to some part."""

    parts: list
    n_s: int
    F: np.ndarray
    Vinv: np.ndarray
    in_part: np.ndarray


def _rigid_setup(V_src, F_src, Vinv_src, pairs, rigid_faces):
    if not rigid_faces:
        return None
    in_part = np.zeros(pairs.shape[0], bool)
    parts = []
    for faces in rigid_faces:
        rows = np.flatnonzero(np.isin(pairs[:, 1], faces))
        in_part[rows] = True
        parts.append((rows, pairs[rows, 0]))
    return _RigidSetup(parts, V_src.shape[0], F_src, Vinv_src, in_part)


def _rigid_correction(rs: _RigidSetup, XE, AtW, R) -> None:
    """Add to R the change of the right-hand side when every pair of a rigid part targets the part's
    common rotation: per pose, the polar rotation of the mean of the targets its pairs would
    otherwise have (source gradients, the identity for identity pairs)."""
    T = XE.shape[2]
    m_s = rs.F.shape[0]
    for rows, ps in rs.parts:
        real = ps < m_s
        S = np.tile(np.eye(3), (T, rows.size, 1, 1))
        f = ps[real]
        if f.size:
            tt = np.repeat(np.arange(T), f.size)
            Fr = rb._frames(XE, rs.n_s, rs.F, np.tile(f, T), tt)
            S[:, real] = (Fr @ rs.Vinv[np.tile(f, T)]).reshape(T, f.size, 3, 3)
        Rot, _ = geo.polar_decomposition(S.mean(axis=1))  # (T, 3, 3)
        cols = (3 * rows[:, None] + np.arange(3)).ravel()
        A = AtW[:, cols]
        for t in range(T):
            D = (Rot[t][None] - S[t]).transpose(0, 2, 1).reshape(-1, 3)
            R[:, t::T] += A @ D


def _check_stabilize(stabilize, n_s):
    """``stabilize`` as the source vertex indices to fit on, or None."""
    if stabilize is None or stabilize is False:
        return None
    if isinstance(stabilize, str):
        if stabilize != "all":
            raise InputError(f"stabilize should be 'all' or vertex indices, got {stabilize!r}")
        return np.arange(n_s)
    idx = _check_indices(stabilize, n_s, "stabilize")
    if idx.size < 3:
        raise InputError(f"stabilize needs at least 3 vertices to fit a rotation, got {idx.size}")
    return idx


def _stabilized(X, V, idx):
    """Poses X (T, n, 3) with each one's best rigid motion onto V over the vertices idx removed:
    ``x ↦ (x − c_x) R + c_V`` with R from the SVD of the cross-covariance (Kabsch, no reflection)."""
    cV = V[idx].mean(axis=0)
    out = np.empty_like(X)
    for t, x in enumerate(X):
        cx = x[idx].mean(axis=0)
        U, _, Wt = np.linalg.svd((x[idx] - cx).T @ (V[idx] - cV))
        D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Wt))])
        out[t] = (x - cx) @ (U @ D @ Wt) + cV
    return out


def _check_in_energy(rest_vertices, label) -> None:
    """A rest mask may only name vertices that are in the energy (on a usable target triangle)."""
    if rest_vertices is not None and np.any(label[rest_vertices] < 0):
        bad = int(rest_vertices[label[rest_vertices] < 0][0])
        raise InputError(f"rest_vertices: vertex {bad} lies on no usable target triangle")


def _check_weights(w, n_t, F_tgt):
    """``face_weights`` as (m_t,) float64 (a per-vertex map averaged onto the faces), or None."""
    if w is None:
        return None
    try:
        w = np.asarray(w, dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError(f"face_weights should be numbers, got {type(w).__name__}") from None
    m_t = F_tgt.shape[0]
    if w.ndim != 1 or w.size not in (n_t, m_t):
        raise InputError(
            f"face_weights should have shape ({m_t},) per face or ({n_t},) per vertex, got {w.shape}"
        )
    if not np.all(np.isfinite(w)) or np.any(w <= 0):
        raise InputError("face_weights should be finite and > 0 (hold a region at rest with a rest mask)")
    if w.size == n_t and n_t != m_t:
        w = w[F_tgt].mean(axis=1)
    return w


def _check_indices(idx, n, name):
    """A set of vertex indices as a sorted unique (r,) int64 array, or None."""
    if idx is None:
        return None
    idx = np.asarray(idx)
    if idx.ndim != 1 or not (idx.size == 0 or np.issubdtype(idx.dtype, np.integer)):
        raise InputError(f"{name} should be a 1-D integer array, got shape {idx.shape}, dtype {idx.dtype}")
    idx = idx.astype(np.int64)
    if idx.size and (idx.min() < 0 or idx.max() >= n):
        raise InputError(f"{name}: index {int(idx[(idx < 0) | (idx >= n)][0])} out of range [0, {n})")
    return np.unique(idx)


class _RobustSetup(NamedTuple):
    """What the robust gradients need, set up once: source faces, rest frames and areas, the
    neighbour table (built on first use), the thresholds."""

    n_s: int
    F: np.ndarray
    Vinv: np.ndarray
    da0: np.ndarray
    nb: rb.LazyRings
    params: rb.RobustParams
    border: tuple  # (band faces, face adjacency) of the border-patch rule; the band may be empty


def _robust_setup(V_src, F_src, deg_s, Vinv_src, params) -> _RobustSetup:
    da0 = geo.double_areas(V_src, F_src)
    da0 = np.where(deg_s, np.nan, da0)  # a degenerate rest face is never a candidate (it is left out)
    nb = rb.LazyRings(F_src, V_src.shape[0])  # built when a pose first has a candidate face
    params = params or rb.RobustParams()
    band = rb.border_band(V_src, F_src, params)
    adj = geo.face_adjacency(F_src, V_src.shape[0]) if band.size else np.zeros((0, 2), np.int64)
    return _RobustSetup(V_src.shape[0], F_src, Vinv_src, da0, nb, params, (band, adj))


def _robust_correction(setup: _RobustSetup, XE, pairs, AtW, R, skip=None, ratio=None) -> np.ndarray:
    """Add to R (free rows, columns c·T + t) the change of the right-hand side when each pose's
    flagged source gradients S are replaced by R' (:func:`_robust.robust_poses`): ``AᵀW Δc`` with
    ``Δc`` the rows of the pairs of the flagged faces, their blocks ``(R' − S)ᵀ``; pairs marked in
    ``skip`` (those of rigid parts, which get their own target) are left alone; ``ratio``: the
    area ratios of :meth:`DeformationTransfer._stacked`, if it has them; ``AtW()`` returns
    AᵀW on the free rows (CSC), called only for a pose with a flagged face. Returns the count per
    pose."""
    T = XE.shape[2]
    counts = np.zeros(T, np.int64)
    m_s = setup.F.shape[0]
    found = rb.robust_poses(
        XE, setup.n_s, setup.F, setup.Vinv, setup.da0, setup.nb, setup.params, setup.border, ratio
    )
    for t, hit in enumerate(found):
        if hit is None:
            continue
        faces, S, Rep = hit
        counts[t] = faces.size
        where = np.full(m_s + 1, -1, np.int64)
        where[faces] = np.arange(faces.size)
        sel = np.flatnonzero((where[pairs[:, 0]] >= 0) & (True if skip is None else ~skip))
        if sel.size == 0:
            continue
        rows = (3 * sel[:, None] + np.arange(3)).ravel()
        D = (Rep - S)[where[pairs[sel, 0]]]
        R[:, t::T] += AtW()[:, rows] @ D.transpose(0, 2, 1).reshape(-1, 3)
    return counts


def deformation_transfer(V_src, F_src, V_tgt, F_tgt, pairs, V_src_def, **kwargs) -> np.ndarray:
    """One call: set up a :class:`DeformationTransfer` and transfer ``V_src_def`` (one pose or a batch).

    Examples
    --------
    >>> import numpy as np
    >>> V = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]])
    >>> F = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])
    >>> P = np.c_[np.arange(4), np.arange(4)]
    >>> np.allclose(deformation_transfer(V, F, V, F, P, V + 5.0), V + 5.0)
    True
    """
    constraints = kwargs.pop("constraints", None)
    return DeformationTransfer(V_src, F_src, V_tgt, F_tgt, pairs, **kwargs).transfer(V_src_def, constraints)
