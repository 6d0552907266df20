"""Per-triangle geometry: fourth vertices, frames, deformation gradients and their sparse operators.

Everything here is vectorised over all triangles and, where it makes sense, over a leading batch axis
of poses (T, n, 3). Conventions follow libigl: ``V`` (n, 3) float64, ``F`` (m, 3) int64.

References
----------
.. [1] R. W. Sumner and J. Popović, "Deformation Transfer for Triangle Meshes",
   ACM Transactions on Graphics 23(3) (SIGGRAPH 2004), §3, eq. 1-4.
.. [2] M. Botsch, R. Sumner, M. Pauly and M. Gross, "Deformation Transfer for Detail-Preserving
   Surface Editing", Vision, Modeling & Visualization 2006.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components

from . import _native
from ._checks import as_index_pairs, as_mesh, as_vertices
from .errors import InputError

__all__ = [
    "DEGENERATE_TOL",
    "moving_part_error",
    "cross_rows",
    "unique_ints",
    "unique_pairs",
    "fourth_vertex_offsets",
    "fourth_vertices",
    "frames",
    "deformation_gradients",
    "face_normals",
    "vertex_normals",
    "FALLBACK_NORMAL",
    "double_areas",
    "degenerate_faces",
    "inverse_frames",
    "frame_operator",
    "gradient_operator",
    "face_adjacency",
    "face_components",
    "bounding_box_diagonal",
    "translation_free_errors",
    "pose_vertex_errors",
    "pose_errors",
    "polar_decomposition",
    "rotation_vectors",
    "FaceTransforms",
    "face_transforms",
    "transfer_residuals",
    "AxisMatch",
    "match_axes",
    "up_axis_rotation",
]

#: A triangle counts as degenerate when twice its area is below this fraction of its longest edge
#: squared (roughly: its smallest angle is below 1e-8 rad). Its frame V is then (nearly) singular.
DEGENERATE_TOL = 1e-8

# D maps the four frame vertices (v1, v2, v3, v4) to the frame's edge vectors (v2-v1, v3-v1, v4-v1).
_D = np.array([[-1.0, 1.0, 0.0, 0.0], [-1.0, 0.0, 1.0, 0.0], [-1.0, 0.0, 0.0, 1.0]])


def _edges(V: np.ndarray, F: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Edge vectors e1 = v2 - v1 and e2 = v3 - v1 of every face; V may carry a leading batch axis."""
    v1 = V[..., F[:, 0], :]
    return V[..., F[:, 1], :] - v1, V[..., F[:, 2], :] - v1


def unique_ints(a: np.ndarray) -> np.ndarray:
    """Sorted unique values of a 1-D integer array: ``np.unique(a)`` by a sort and a mask (15 times
    faster than ``np.unique`` on a million int64 keys with the numpy this project is tested with).

    Examples
    --------
    >>> unique_ints(np.array([3, 1, 3, 2, 1]))
    array([1, 2, 3])
    """
    s = np.sort(np.asarray(a).ravel())
    if s.size == 0:
        return s
    keep = np.empty(s.size, bool)
    keep[0] = True
    np.not_equal(s[1:], s[:-1], out=keep[1:])
    return s[keep]


def unique_pairs(P: np.ndarray, n_second: int) -> np.ndarray:
    """Unique rows of a (k, 2) array of non-negative indices, second column below ``n_second``,
    in lexicographic order: ``np.unique(P, axis=0)`` through one int64 key per row (fast).

    Examples
    --------
    >>> unique_pairs(np.array([[2, 0], [0, 1], [2, 0]]), 3)
    array([[0, 1],
           [2, 0]])
    """
    key = unique_ints(P[:, 0].astype(np.int64) * np.int64(n_second) + P[:, 1])
    return np.stack([key // n_second, key % n_second], axis=1)


def cross_rows(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise cross products ``a × b`` of (..., 3) arrays, bit-identical to ``np.cross`` and about
    three times faster on (m, 3) arrays (written out per component, no axis juggling)."""
    out = np.empty(np.broadcast_shapes(a.shape, b.shape))
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    np.subtract(a1 * b2, a2 * b1, out=out[..., 0])
    np.subtract(a2 * b0, a0 * b2, out=out[..., 1])
    np.subtract(a0 * b1, a1 * b0, out=out[..., 2])
    return out


#: Where ``|c|²`` of :func:`fourth_vertex_offsets` is below this or above its inverse (or not finite),
#: the offset is recomputed on rescaled edges: ``|c|²`` is then near the end of the float64 range.
_TINY_SQUARED_AREA = 2.0**-900


def rescaled_offsets(e1: np.ndarray, e2: np.ndarray) -> np.ndarray:
    """``c / sqrt(|c|)``, ``c = e1 × e2``, for edge rows (k, 3), computed on edges scaled by an exact
    power of two so that ``|c|²`` neither overflows nor underflows.

    The offset is homogeneous of degree 1 in the edges, so with ``s = 2^-p`` (p the binary exponent
    of the row's largest edge component) it is ``2^p · off(s e1, s e2)``; multiplying by a power of
    two is exact, so the result differs from the exact-arithmetic one only by the rounding of the
    scaled computation.
    """
    big = np.maximum(np.abs(e1).max(axis=-1), np.abs(e2).max(axis=-1))
    p = np.frexp(big)[1]
    s1 = np.ldexp(e1, -p[:, None])
    s2 = np.ldexp(e2, -p[:, None])
    c = cross_rows(s1, s2)
    norm = np.sqrt(np.einsum("...i,...i->...", c, c))
    scale = np.zeros_like(norm)
    np.divide(1.0, np.sqrt(norm), out=scale, where=norm > 0)
    return np.ldexp(c * scale[:, None], p[:, None])


def fourth_vertex_offsets(V: np.ndarray, F: np.ndarray) -> np.ndarray:
    """Offsets v4 - v1 of the paper's fourth vertex, for every face (and every pose of a batch).

    Parameters
    ----------
    V : (n, 3) or (T, n, 3) float64
        Vertex positions; a leading axis holds a batch of poses.
    F : (m, 3) int64
        Triangles.

    Returns
    -------
    (m, 3) or (T, m, 3) float64
        ``(v2 - v1) × (v3 - v1) / sqrt(|(v2 - v1) × (v3 - v1)|)``; zero for a face of zero area
        (instead of 0/0), so that the result is always finite, for coordinates up to
        ``_checks.MAX_COORDINATE`` (where ``|c|²`` would overflow or underflow, the offset is computed
        on edges scaled by an exact power of two and scaled back: it is homogeneous of degree 1).

    Notes
    -----
    The fourth vertex (eq. 1 of [1]_) is ``v4 = v1 + (v2−v1)×(v3−v1) / sqrt(|(v2−v1)×(v3−v1)|)``: it
    sits over the triangle at a distance proportional to the square root of its area, so that the
    frame scales uniformly with the triangle.

    References
    ----------
    .. [1] Sumner & Popović 2004, eq. 1.
    """
    e1, e2 = _edges(V, F)
    c = cross_rows(e1, e2)
    with np.errstate(over="ignore", under="ignore"):
        n2 = np.einsum("...i,...i->...", c, c)
    norm = np.sqrt(n2)
    scale = np.zeros_like(norm)
    np.divide(1.0, np.sqrt(norm), out=scale, where=norm > 0)
    out = c * scale[..., None]
    if n2.size and not (n2.min() >= _TINY_SQUARED_AREA and n2.max() <= 1.0 / _TINY_SQUARED_AREA):
        bad = ~((n2 >= _TINY_SQUARED_AREA) & (n2 <= 1.0 / _TINY_SQUARED_AREA))  # zero, tiny, huge or NaN
        out[bad] = rescaled_offsets(e1[bad], e2[bad])
    return out


def fourth_vertices(V: np.ndarray, F: np.ndarray) -> np.ndarray:
    """Positions v4 of the fourth vertex of each face; see :func:`fourth_vertex_offsets`.

    Examples
    --------
    >>> import numpy as np
    >>> V = np.array([[0.0, 0, 0], [2, 0, 0], [0, 2, 0]]); F = np.array([[0, 1, 2]])
    >>> fourth_vertices(V, F)   # |e1 x e2| = 4, so v4 = v1 + (0, 0, 4) / 2
    array([[0., 0., 2.]])
    """
    return V[..., F[:, 0], :] + fourth_vertex_offsets(V, F)


def frames(V: np.ndarray, F: np.ndarray) -> np.ndarray:
    """Frame matrices ``V_j = [v2 − v1, v3 − v1, v4 − v1]`` (edge vectors as columns).

    Parameters
    ----------
    V : (n, 3) or (T, n, 3) float64
    F : (m, 3) int64

    Returns
    -------
    (m, 3, 3) or (T, m, 3, 3) float64
        ``out[..., j, :, k]`` is the k-th edge vector of face j.
    """
    e1, e2 = _edges(V, F)
    return np.stack([e1, e2, fourth_vertex_offsets(V, F)], axis=-1)


def double_areas(V: np.ndarray, F: np.ndarray) -> np.ndarray:
    """Twice the area of each face, ``|(v2 − v1) × (v3 − v1)|``, shape (m,) (or (T, m))."""
    e1, e2 = _edges(V, F)
    return np.linalg.norm(cross_rows(e1, e2), axis=-1)


def face_normals(V: np.ndarray, F: np.ndarray) -> np.ndarray:
    """Unit face normals (m, 3) (or (T, m, 3)); zero for faces of zero area."""
    e1, e2 = _edges(V, F)
    c = cross_rows(e1, e2)
    norm = np.linalg.norm(c, axis=-1, keepdims=True)
    out = np.zeros_like(c)
    np.divide(c, norm, out=out, where=norm > 0)
    return out


#: The normal a vertex gets when no face of nonzero area around it says otherwise (an isolated
#: vertex, one on degenerate faces only, or one whose faces' normals cancel).
FALLBACK_NORMAL = np.array([0.0, 0.0, 1.0])


def vertex_normals(V: np.ndarray, F: np.ndarray) -> np.ndarray:
    """Smooth unit normals per vertex, each the angle-weighted mean of its faces' normals.

    Parameters
    ----------
    V : (n, 3) or (T, n, 3) float
        One mesh, or a stack of poses of it.
    F : (m, 3) int
        Triangles.

    Returns
    -------
    (n, 3) or (T, n, 3) float64
        Unit vectors; never NaN: a vertex without a non-degenerate face around it (isolated, on
        degenerate faces only) or whose weighted face normals cancel gets :data:`FALLBACK_NORMAL`.

    Notes
    -----
    With the unit face normal n̂_f = (v2 − v1) × (v3 − v1) / |(v2 − v1) × (v3 − v1)| and the corner
    angle θ_fi of face f at vertex i,

        n_i = Σ_{f ∋ i} θ_fi n̂_f / |Σ_{f ∋ i} θ_fi n̂_f|

    (Thürmer and Wüthrich 1998; Blender weights by corner angle too). Angle weights make the normal
    independent of how the surface around the vertex is cut into triangles, unlike area weights. The
    angle at a corner between edges a and b is atan2(|a × b|, a · b), where |a × b| is the face's double
    area, the same at its three corners. A degenerate face (:func:`degenerate_faces`: zero area, or
    collinear corners, whose "normal" would be rounding noise weighted by an angle near π)
    contributes nothing. The result is
    invariant under uniform scaling of ``V`` and turns with it under a rotation; a stack is done pose
    by pose.

    References
    ----------
    .. [1] G. Thürmer and C. A. Wüthrich, "Computing Vertex Normals from Polygonal Facets",
       Journal of Graphics Tools 3(1), 1998.

    Examples
    --------
    >>> V = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]])
    >>> vertex_normals(V, np.array([[0, 1, 2], [0, 2, 3], [0, 3, 1]]))[0].round(4).tolist()
    [0.5774, 0.5774, 0.5774]
    """
    V = np.asarray(V, dtype=np.float64)
    F = np.asarray(F, dtype=np.int64)
    if V.ndim == 3:
        return np.stack([vertex_normals(Vt, F) for Vt in V]) if V.shape[0] else np.zeros(V.shape)
    n = V.shape[0]
    big = float(np.abs(V).max()) if V.size else 0.0
    if big > 0:  # scaled by a power of two (exactly): no product overflows or underflows
        V = V * 2.0 ** -np.ceil(np.log2(big))
    P = V[F]
    ab, bc, ca = P[:, 1] - P[:, 0], P[:, 2] - P[:, 1], P[:, 0] - P[:, 2]
    cr = cross_rows(ab, -ca)
    dbl = np.sqrt(np.einsum("ij,ij->i", cr, cr))
    sq = np.stack([np.einsum("ij,ij->i", e, e) for e in (ab, bc, ca)], axis=1)
    # corner k: the edge leaving it against the edge arriving, reversed; |a × b| is dbl at each
    dots = -np.stack(
        [np.einsum("ij,ij->i", ab, ca), np.einsum("ij,ij->i", bc, ab), np.einsum("ij,ij->i", ca, bc)], axis=1
    )
    theta = np.arctan2(np.broadcast_to(dbl[:, None], dots.shape), dots)
    good = dbl > DEGENERATE_TOL * sq.max(axis=1)  # as degenerate_faces: no normal to speak of
    theta[~good] = 0.0
    theta /= np.where(good, dbl, 1.0)[:, None]  # θ n̂ = (θ / |c|) c
    idx = F.ravel()
    N = np.stack(
        [np.bincount(idx, (theta * cr[:, k : k + 1]).ravel(), minlength=n) for k in range(3)], axis=1
    )
    length = np.linalg.norm(N, axis=1)
    ok = length > 1e-12  # the weights are angles (scale-free): a sum below this has cancelled
    N[ok] /= length[ok, None]
    N[~ok] = FALLBACK_NORMAL
    return N


def degenerate_faces(V: np.ndarray, F: np.ndarray, tol: float = DEGENERATE_TOL) -> np.ndarray:
    """Boolean mask (m,) of faces whose frame is (nearly) singular.

    A face is degenerate when ``|e1 × e2| <= tol * max_edge²``: zero area, collinear or coincident
    vertices. Such a face has no well-defined deformation gradient; the solvers leave it out of the
    energy and report how many there were.
    """
    kern = _native.kernels() if V.ndim == 2 else None
    if kern is not None:  # the same operations, compiled (bit for bit)
        return kern.degenerate_faces(
            np.ascontiguousarray(V, dtype=np.float64), np.ascontiguousarray(F, dtype=np.int64), tol
        )
    e1, e2 = _edges(V, F)
    e3 = e2 - e1
    longest = np.max(np.stack([np.einsum("ij,ij->i", e, e) for e in (e1, e2, e3)]), axis=0)
    da = np.linalg.norm(cross_rows(e1, e2), axis=-1)
    return ~(da > tol * longest)


def inverse_frames(V: np.ndarray, F: np.ndarray, degenerate: np.ndarray | None = None) -> np.ndarray:
    """Inverses ``V_j⁻¹`` of the rest frames, (m, 3, 3); identity for degenerate faces.

    The caller decides what a degenerate face means (see :func:`degenerate_faces`); returning the
    identity there keeps every later product finite. ``degenerate`` is that mask, if the caller has
    it already.
    """
    bad = degenerate_faces(V, F) if degenerate is None else degenerate
    kern = _native.kernels() if V.ndim == 2 else None
    if kern is not None:  # the same operations, compiled (bit for bit); numpy where edges need rescaling
        out = np.empty((F.shape[0], 3, 3))
        V64 = np.ascontiguousarray(V, dtype=np.float64)
        F64 = np.ascontiguousarray(F, dtype=np.int64)
        if not kern.inverse_frames(V64, F64, np.ascontiguousarray(bad, dtype=bool), out):
            return out
    Fr = frames(V, F)
    Fr[bad] = np.eye(3)
    return _inv3(Fr)


def _inv3(M: np.ndarray) -> np.ndarray:
    """Inverses of a stack of 3×3 matrices by the adjugate: rows ``(c1×c2, c2×c0, c0×c1) / det`` for
    columns c0, c1, c2 (several times faster than ``np.linalg.inv`` on many small matrices)."""
    c0, c1, c2 = M[..., :, 0], M[..., :, 1], M[..., :, 2]
    r0, r1, r2 = cross_rows(c1, c2), cross_rows(c2, c0), cross_rows(c0, c1)
    det = np.einsum("...i,...i->...", c0, r0)
    return np.stack([r0, r1, r2], axis=-2) / det[..., None, None]


def deformation_gradients(V: np.ndarray, V_def: np.ndarray, F: np.ndarray, V_inv: np.ndarray | None = None):
    """Per-triangle deformation gradients ``S_j = Ṽ_j V_j⁻¹`` of a pose (or a batch of poses).

    Parameters
    ----------
    V : (n, 3) float64
        Rest pose.
    V_def : (n, 3) or (T, n, 3) float64
        Deformed pose(s) with the same faces.
    F : (m, 3) int64
        Triangles.
    V_inv : (m, 3, 3) float64, optional
        Precomputed :func:`inverse_frames` of the rest pose.

    Returns
    -------
    (m, 3, 3) or (T, m, 3, 3) float64
        ``S[..., j]`` maps rest edge vectors of face j to deformed ones: ``S_j V_j = Ṽ_j``.

    Notes
    -----
    With the frame ``V = [v2 − v1, v3 − v1, v4 − v1]`` of the rest triangle and ``Ṽ`` of the deformed
    one, the affine map that takes the rest frame to the deformed frame has linear part
    ``S = Ṽ V⁻¹`` (eq. 3 of Sumner & Popović 2004). It is the identity on an undeformed mesh and equals
    ``R`` under a rigid motion ``V Rᵀ + t``; under a uniform scale s it is ``s I`` (the fourth vertex
    scales with the square root of the area, i.e. like the edges).

    Examples
    --------
    >>> import numpy as np
    >>> V = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0]]); F = np.array([[0, 1, 2]])
    >>> np.allclose(deformation_gradients(V, 2.0 * V, F), 2.0 * np.eye(3))
    True
    """
    if V_inv is None:
        V_inv = inverse_frames(V, F)
    return frames(V_def, F) @ V_inv


def _local_frame_coefficients(V_inv: np.ndarray) -> np.ndarray:
    """Per-face 3×4 blocks ``C_j = V_j⁻ᵀ D``: row k of ``S_j`` (for coordinate c) is ``C_j x_c``.

    For unknown positions (x1, x2, x3, x4) of one coordinate c, the c-th row of ``T_j = Ṽ V⁻¹`` is
    ``(D x)ᵀ V⁻¹``, i.e. ``T_j[c, :]ᵀ = V⁻ᵀ D x``.
    """
    return np.einsum("mlk,la->mka", V_inv, _D)  # (m, 3 (k: column of S), 4 (local vertex))


def frame_operator(
    V: np.ndarray, F: np.ndarray, faces: np.ndarray | None = None, V_inv=None
) -> sp.csr_matrix:
    """Sparse operator mapping vertex and fourth-vertex positions to deformation gradients.

    Parameters
    ----------
    V : (n, 3) float64
        Rest pose of the mesh whose deformation is unknown.
    F : (m, 3) int64
        Triangles.
    faces : (k,) int64, optional
        Which faces to take rows for (with repetition); all faces by default.
    V_inv : (m, 3, 3), optional
        Precomputed :func:`inverse_frames`.

    Returns
    -------
    (3k, n + m) scipy.sparse.csr_matrix
        Row ``3 i + l`` gives entry ``T[c, l]`` of the gradient of face ``faces[i]`` when applied to
        the column vector of coordinate c of all unknowns: the n vertices followed by the m fourth
        vertices (unknown j of the second block is face j's fourth vertex).

    Notes
    -----
    ``T_j = Ṽ_j V_j⁻¹`` is linear in the deformed positions ``ṽ1..ṽ4`` when the fourth vertex is an
    unknown in its own right (Sumner & Popović 2004, eq. 5-8).
    """
    n, m = V.shape[0], F.shape[0]
    if V_inv is None:
        V_inv = inverse_frames(V, F)
    if faces is None:
        faces = np.arange(m)
    C = _local_frame_coefficients(V_inv)[faces]  # (k, 3, 4)
    k = faces.shape[0]
    cols = np.concatenate([F[faces], (n + faces)[:, None]], axis=1)  # (k, 4)
    rows = np.arange(3 * k).reshape(k, 3)
    R = np.broadcast_to(rows[:, :, None], (k, 3, 4))
    Cc = np.broadcast_to(cols[:, None, :], (k, 3, 4))
    return sp.csr_matrix((C.ravel(), (R.ravel(), Cc.ravel())), shape=(3 * k, n + m))


def gradient_operator(
    V: np.ndarray, F: np.ndarray, faces: np.ndarray | None = None, V_inv=None
) -> sp.csr_matrix:
    """Sparse in-plane gradient operator of a piecewise-linear function on the mesh.

    Parameters
    ----------
    V : (n, 3) float64
    F : (m, 3) int64
    faces : (k,) int64, optional
        Faces to take rows for (with repetition); all by default.
    V_inv : (m, 3, 3), optional
        Precomputed :func:`inverse_frames`.

    Returns
    -------
    (3k, n) scipy.sparse.csr_matrix
        Row ``3 i + l`` is the l-th spatial component of the gradient on face ``faces[i]``.

    Notes
    -----
    The first two rows ``a1, a2`` of ``V⁻¹`` are the in-plane dual basis of the edges ``e1, e2``
    (``a_i · e_j = δ_ij``, ``a_i ⟂ n``), so ``∇x = a1 (x2 − x1) + a2 (x3 − x1)``: the same in-plane part
    of ``T = Ṽ V⁻¹`` that remains once the free fourth vertex is eliminated (Botsch et al. 2006).
    """
    n, m = V.shape[0], F.shape[0]
    if V_inv is None:
        V_inv = inverse_frames(V, F)
    if faces is None:
        faces = np.arange(m)
    # Local coefficients (k, 3 spatial components, 3 local vertices): -(a1 + a2), a1, a2.
    a1, a2 = V_inv[faces, 0, :], V_inv[faces, 1, :]
    C = np.stack([-(a1 + a2), a1, a2], axis=-1)
    k = faces.shape[0]
    rows = np.arange(3 * k).reshape(k, 3)
    R = np.broadcast_to(rows[:, :, None], (k, 3, 3))
    Cc = np.broadcast_to(F[faces][:, None, :], (k, 3, 3))
    return sp.csr_matrix((C.ravel(), (R.ravel(), Cc.ravel())), shape=(3 * k, n))


def face_adjacency(F: np.ndarray, n_vertices: int | None = None) -> np.ndarray:
    """Pairs (i, j), i < j, of faces that share an edge (any number of faces per edge), (e, 2) int64.

    Unlike a manifold half-edge structure this accepts non-manifold edges: every pair of faces on the
    same undirected edge is listed once.
    """
    m = F.shape[0]
    E = np.sort(np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]]), axis=1)
    fid = np.tile(np.arange(m), 3)
    if n_vertices is None:
        n_vertices = int(F.max()) + 1
    key = E[:, 0] * np.int64(n_vertices) + E[:, 1]
    order = np.argsort(key, kind="stable")
    key, fid = key[order], fid[order]
    starts = np.flatnonzero(np.r_[True, key[1:] != key[:-1]])
    counts = np.diff(np.r_[starts, key.size])
    pairs = []
    # Manifold edges (two faces) are the common case: vectorised.
    two = starts[counts == 2]
    pairs.append(np.stack([fid[two], fid[two + 1]], axis=1))
    # Non-manifold edges (three or more faces): every pair on the edge. Rare; loop over edge valence.
    for c in np.unique(counts[counts > 2]):
        s = starts[counts == c]
        for a in range(c):
            for b in range(a + 1, c):
                pairs.append(np.stack([fid[s + a], fid[s + b]], axis=1))
    P = np.concatenate(pairs) if pairs else np.zeros((0, 2), np.int64)
    P = np.sort(P, axis=1)
    P = P[P[:, 0] != P[:, 1]]
    return unique_pairs(P, m)


def face_components(F: np.ndarray, n_vertices: int, faces: np.ndarray | None = None):
    """Connected components of a set of faces, connected through shared vertices.

    Parameters
    ----------
    F : (m, 3) int64
    n_vertices : int
    faces : (k,) int64, optional
        Subset of faces to consider (default: all).

    Returns
    -------
    n_comp : int
        Number of components that contain at least one of the faces.
    vertex_label : (n_vertices,) int64
        Component of each vertex, -1 for vertices touched by none of the faces.
    """
    if faces is None:
        faces = np.arange(F.shape[0])
    Fs = F[faces]
    r = np.concatenate([Fs[:, 0], Fs[:, 1], Fs[:, 2]])
    c = np.concatenate([Fs[:, 1], Fs[:, 2], Fs[:, 0]])
    A = sp.coo_matrix((np.ones(r.size), (r, c)), shape=(n_vertices, n_vertices))
    _, lab = connected_components(A, directed=False)
    used = np.zeros(n_vertices, bool)
    used[Fs.ravel()] = True
    # Renumber the components that hold faces 0..n_comp-1, in order of their lowest vertex.
    uniq, first = np.unique(lab[used], return_index=True)
    order = np.argsort(np.flatnonzero(used)[first])
    remap = -np.ones(lab.max() + 1, np.int64)
    remap[uniq[order]] = np.arange(uniq.size)
    out = np.where(used, remap[lab], -1)
    return int(uniq.size), out.astype(np.int64)


def pair_coverage(pairs: np.ndarray, m_a: int, m_b: int) -> tuple[float, float]:
    """Shares of the m_a first-side and m_b second-side triangles that are in at least one pair.

    Examples
    --------
    >>> pair_coverage(np.array([[0, 1], [0, 2]]), 2, 4)
    (0.5, 0.5)
    """
    a = np.zeros(m_a, bool)
    a[pairs[:, 0]] = True
    b = np.zeros(m_b, bool)
    b[pairs[:, 1]] = True
    return float(a.mean()) if m_a else 0.0, float(b.mean()) if m_b else 0.0


def nearest_compatible_faces(cq, nq, tree, nr, radius: float, candidates: int):
    """The nearest compatible reference triangle of each query triangle.

    Parameters
    ----------
    cq, nq : (q, 3) float64
        Query centroids and unit normals.
    tree : scipy.spatial.cKDTree
        On the reference centroids.
    nr : (r, 3) float64
        Reference unit normals.
    radius : float
        Largest centroid distance.
    candidates : int
        Nearest centroids examined per query (the nearest first, then, for the queries still
        without a partner, the 8 nearest, then the ``candidates`` nearest: most queries are done
        after the first, the cheapest query of the tree).

    Returns
    -------
    found : (q,) bool
    index : (q,) int64
        The reference triangle of each query where ``found``.

    Notes
    -----
    Compatible: centroid distance ≤ ``radius`` and normals within 90° (``nq · nr > 0``), the test of
    Sumner & Popović 2004, §5.
    """
    q = cq.shape[0]
    found = np.zeros(q, bool)
    idx = np.zeros(q, np.int64)
    todo = np.arange(q)
    for k in sorted({1, min(8, candidates), candidates}):
        if not todo.size:
            break
        k = min(k, nr.shape[0])
        d, j = tree.query(cq[todo], k=k, distance_upper_bound=radius, workers=-1)
        d, j = d.reshape(todo.size, k), j.reshape(todo.size, k)
        hit = np.isfinite(d)
        jj = np.where(hit, j, 0)
        ok = hit & (np.einsum("ikd,id->ik", nr[jj], nq[todo]) > 0)
        first = np.argmax(ok, axis=1)
        got = ok[np.arange(todo.size), first]
        found[todo[got]] = True
        idx[todo[got]] = jj[np.arange(todo.size), first][got]
        todo = todo[~got]
    return found, idx


def bounding_box_diagonal(V: np.ndarray) -> float:
    """Length of the diagonal of the axis-aligned bounding box of ``V``."""
    return float(np.linalg.norm(V.max(axis=0) - V.min(axis=0)))


def translation_free_errors(V: np.ndarray, V_ref: np.ndarray) -> np.ndarray:
    """Per-vertex distances between ``V`` and ``V_ref`` after removing the best translation.

    Parameters
    ----------
    V, V_ref : (n, 3) or (T, n, 3) float64

    Returns
    -------
    (n,) or (T, n) float64
        ``|v_i − r_i − t|`` with ``t = mean(V − V_ref)``, the translation that minimises the sum of
        squared distances.
    """
    D = V - V_ref
    D = D - D.mean(axis=-2, keepdims=True)
    return np.linalg.norm(D, axis=-1)


def pose_vertex_errors(V: np.ndarray, V_ref: np.ndarray) -> np.ndarray:
    """Per-vertex distances after removing the best translation (:func:`translation_free_errors`),
    ÷ the bounding-box diagonal of each reference pose; (T, n) for (T, n, 3) inputs."""
    diag = np.linalg.norm(V_ref.max(axis=-2) - V_ref.min(axis=-2), axis=-1)
    return translation_free_errors(V, V_ref) / diag[..., None]


def pose_errors(V: np.ndarray, V_ref: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """RMS and max vertex distance of poses to reference poses, after removing the best translation,
    each ÷ the bounding-box diagonal of its reference pose.

    Parameters
    ----------
    V, V_ref : (T, n, 3) float64

    Returns
    -------
    rms, max : (T,) float64

    Examples
    --------
    >>> import numpy as np
    >>> R = np.random.default_rng(0).normal(size=(1, 50, 3))
    >>> rms, mx = pose_errors(R + 3.0, R)   # a pure translation costs nothing
    >>> bool(rms[0] < 1e-15 and mx[0] < 1e-15)
    True
    """
    e = pose_vertex_errors(V, V_ref)
    return np.sqrt(np.mean(e**2, axis=-1)), e.max(axis=-1)


def moving_part_error(
    V: np.ndarray, V_ref: np.ndarray, V_rest: np.ndarray, moving: float = 0.01
) -> np.ndarray:
    """The error on the part of the mesh that moves, relative to its motion: 0 is perfect, 1 is no
    better than leaving the mesh at rest.

    Parameters
    ----------
    V, V_ref : (n, 3) or (T, n, 3) float64
        Results and the reference (ground-truth) poses.
    V_rest : (n, 3) float64
        The rest pose both start from.
    moving : float
        A vertex *moves* if the reference displaces it by more than ``moving`` times the reference's
        bounding-box diagonal (default 1 %).

    Returns
    -------
    float or (T,) float64
        Per pose (NaN where nothing moves).

    Notes
    -----
    With ``M`` the moving vertices and ``t`` the mean of ``V_ref − V`` over the others (the best
    translation fitted on the static part),

    .. math:: e = \\sqrt{\\textstyle\\sum_{i \\in M} |v_i + t - r_i|^2}
              \\big/ \\sqrt{\\textstyle\\sum_{i \\in M} |r_i - v^0_i|^2}.

    The whole-mesh RMS of :func:`pose_errors` is dominated by what stays still when only a small
    part moves (a face's expression on a full head); this one is not.

    Examples
    --------
    >>> import numpy as np
    >>> rest = np.random.default_rng(1).normal(size=(40, 3))
    >>> truth = rest.copy(); truth[:10] += 0.5
    >>> float(moving_part_error(truth, truth, rest)), float(moving_part_error(rest, truth, rest))
    (0.0, 1.0)
    """
    V, V_ref = np.asarray(V, dtype=np.float64), np.asarray(V_ref, dtype=np.float64)
    single = V_ref.ndim == 2
    if single:
        V, V_ref = V[None], V_ref[None]
    out = np.full(V_ref.shape[0], np.nan)
    for k, (v, r) in enumerate(zip(V, V_ref)):
        mov = np.linalg.norm(r - V_rest, axis=1) > moving * bounding_box_diagonal(r)
        if not mov.any():
            continue
        t = (r[~mov] - v[~mov]).mean(axis=0) if (~mov).any() else (r - v).mean(axis=0)
        num = np.sum((v[mov] + t - r[mov]) ** 2)
        out[k] = np.sqrt(num / np.sum((r[mov] - V_rest[mov]) ** 2))
    return out[0] if single else out


# ==================================================================================================
# Per-triangle transforms of a pose: rotation and stretch (S = R U), transfer residuals
# ==================================================================================================


def polar_decomposition(S: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Polar decomposition ``S = R U`` of 3×3 matrices into a rotation and a symmetric stretch.

    Parameters
    ----------
    S : (..., 3, 3) float64
        Matrices, e.g. the per-triangle deformation gradients of
        :func:`deformation_gradients`.

    Returns
    -------
    R : (..., 3, 3) float64
        Rotations: ``Rᵀ R = I``, ``det R = +1``.
    U : (..., 3, 3) float64
        Symmetric stretches with ``R U = S``; positive definite where ``det S > 0``.

    Notes
    -----
    With the singular value decomposition ``S = W Σ Vᵀ``: ``R = W D Vᵀ`` and ``U = V D Σ Vᵀ`` with
    ``D = diag(1, 1, det(W Vᵀ))``. For ``det S > 0`` this is the usual polar decomposition, ``U`` the
    unique symmetric positive definite square root of ``Sᵀ S`` and ``R`` the rotation closest to ``S``
    in the Frobenius norm [3]_. A triangle turned inside out (``det S < 0``) has no such rotation; then
    ``D`` flips the direction of the smallest singular value, so that ``R`` stays a rotation and ``U``
    stays symmetric, with one negative eigenvalue.

    References
    ----------
    .. [3] K. Shoemake and T. Duff, "Matrix Animation and Polar Decomposition", Graphics Interface 1992.

    Examples
    --------
    >>> import numpy as np
    >>> c, s = np.cos(0.3), np.sin(0.3)
    >>> Rz = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    >>> R, U = polar_decomposition(Rz @ np.diag([2.0, 1.0, 0.5]))
    >>> np.allclose(R, Rz), np.allclose(U, np.diag([2.0, 1.0, 0.5]))
    (True, True)
    """
    S = np.asarray(S, dtype=np.float64)
    if S.shape[-2:] != (3, 3):
        raise InputError(f"S should have shape (..., 3, 3), got {S.shape}")
    W, sig, Vt = np.linalg.svd(S)
    d = np.where(np.linalg.det(W @ Vt) < 0, -1.0, 1.0)
    D = np.ones(S.shape[:-2] + (3,))
    D[..., 2] = d
    R = (W * D[..., None, :]) @ Vt
    V = np.swapaxes(Vt, -1, -2)
    U = (V * (D * sig)[..., None, :]) @ Vt
    return R, 0.5 * (U + np.swapaxes(U, -1, -2))


def rotation_vectors(R: np.ndarray) -> np.ndarray:
    """Axis × angle (the rotation vector, log map) of rotation matrices.

    Parameters
    ----------
    R : (..., 3, 3) float64
        Rotation matrices.

    Returns
    -------
    (..., 3) float64
        ``θ a`` with the unit axis ``a`` and the angle ``θ ∈ [0, π]``: ``R = exp([θ a]×)``.

    Examples
    --------
    >>> import numpy as np
    >>> c, s = np.cos(0.5), np.sin(0.5)
    >>> rotation_vectors(np.array([[1.0, 0, 0], [0, c, -s], [0, s, c]])).round(12)
    array([0.5, 0. , 0. ])
    """
    from scipy.spatial.transform import Rotation

    R = np.asarray(R, dtype=np.float64)
    if R.shape[-2:] != (3, 3):
        raise InputError(f"R should have shape (..., 3, 3), got {R.shape}")
    flat = R.reshape(-1, 3, 3)
    if flat.shape[0] == 0:
        return np.zeros(R.shape[:-2] + (3,))
    return Rotation.from_matrix(flat).as_rotvec().reshape(R.shape[:-2] + (3,))


@dataclass(frozen=True)
class FaceTransforms:
    """Per-triangle deformation gradients of one pose and their polar decomposition.

    Attributes
    ----------
    S : (m, 3, 3) float64
        Deformation gradients ``S = Ṽ V⁻¹``.
    R, U : (m, 3, 3) float64
        ``S = R U`` (:func:`polar_decomposition`).
    rotation : (m, 3) float64
        Axis × angle of ``R`` (:func:`rotation_vectors`), in radians.
    angle : (m,) float64
        ``|rotation|``, the rotation angle in radians.
    stretch : (m, 3) float64
        Singular values of ``S`` (the principal stretches), descending.
    """

    S: np.ndarray
    R: np.ndarray
    U: np.ndarray
    rotation: np.ndarray
    angle: np.ndarray
    stretch: np.ndarray


def face_transforms(V: np.ndarray, V_def: np.ndarray, F: np.ndarray) -> FaceTransforms:
    """Deformation gradients of a pose and their rotation and stretch, per triangle.

    Parameters
    ----------
    V : (n, 3) float64
        Rest pose.
    V_def : (n, 3) float64
        Deformed pose with the same faces.
    F : (m, 3) int64
        Triangles.

    Returns
    -------
    FaceTransforms

    Notes
    -----
    ``S = Ṽ V⁻¹`` (Sumner & Popović 2004, eq. 3) is split as ``S = R U`` (:func:`polar_decomposition`):
    ``R`` is how the triangle turned, ``U`` how it was stretched; the singular values of ``S`` are the
    eigenvalues of ``U`` (up to the sign of the smallest, for an inverted triangle). Degenerate rest
    triangles get ``S = Ṽ`` (their inverse frame is the identity, see
    :func:`inverse_frames`).

    Examples
    --------
    >>> import numpy as np
    >>> V = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0]]); F = np.array([[0, 1, 2]])
    >>> ft = face_transforms(V, 3.0 * V, F)
    >>> ft.stretch.round(12).tolist(), ft.angle.round(12).tolist()
    ([[3.0, 3.0, 3.0]], [0.0])
    """
    V, F = as_mesh(V, F, "rest mesh")
    V_def = as_vertices(V_def, "V_def", n=V.shape[0])
    S = deformation_gradients(V, V_def, F)
    R, U = polar_decomposition(S)
    rot = rotation_vectors(R)
    return FaceTransforms(
        S=S,
        R=R,
        U=U,
        rotation=rot,
        angle=np.linalg.norm(rot, axis=-1),
        stretch=np.linalg.svd(S, compute_uv=False),
    )


def transfer_residuals(
    V_src: np.ndarray,
    F_src: np.ndarray,
    V_src_def: np.ndarray,
    V_tgt: np.ndarray,
    F_tgt: np.ndarray,
    V_tgt_def: np.ndarray,
    pairs: np.ndarray,
) -> np.ndarray:
    """Per matched pair, how far the target's transform is from the source's: ``‖S_s − T_t‖_F``.

    Parameters
    ----------
    V_src, F_src : (n_s, 3) float64, (m_s, 3) int64
        Source rest mesh.
    V_src_def : (n_s, 3) float64
        Source pose.
    V_tgt, F_tgt : (n_t, 3) float64, (m_t, 3) int64
        Target rest mesh.
    V_tgt_def : (n_t, 3) float64
        Target pose (the result of the transfer).
    pairs : (k, 2) int64
        (source face, target face) pairs of the correspondence.

    Returns
    -------
    (k,) float64
        ``‖S_s − T_t‖_F`` for every pair ``(s, t)``, the square root of that pair's term of the
        transfer energy.

    Notes
    -----
    Deformation transfer minimises ``Σ_(s,t) ‖S_s − T_t‖²_F`` over the target vertices
    (Sumner & Popović 2004, eq. 9), with ``S = Ṽ V⁻¹`` of the source pose and ``T`` the same of the
    target result (eq. 3; the target's fourth vertex is computed from its deformed triangle, as
    everywhere in this module). The residual is zero where the target follows the
    source exactly, e.g. for a self-transfer (source = target, pairs = identity).
    """
    V_src, F_src = as_mesh(V_src, F_src, "source")
    V_tgt, F_tgt = as_mesh(V_tgt, F_tgt, "target")
    V_src_def = as_vertices(V_src_def, "V_src_def", n=V_src.shape[0])
    V_tgt_def = as_vertices(V_tgt_def, "V_tgt_def", n=V_tgt.shape[0])
    pairs = as_index_pairs(pairs, F_src.shape[0], F_tgt.shape[0], "pairs", ("source face", "target face"))
    S = deformation_gradients(V_src, V_src_def, F_src)
    T = deformation_gradients(V_tgt, V_tgt_def, F_tgt)
    return np.linalg.norm(S[pairs[:, 0]] - T[pairs[:, 1]], axis=(-2, -1))


# ----------------------------------------------------------------------------------------------------
# axis conventions: the same mesh with other axes (Y-up / Z-up exports, swapped axes)
# ----------------------------------------------------------------------------------------------------

_AXES = "xyz"


def _signed_permutations() -> list[np.ndarray]:
    """The 48 matrices with one ±1 in each row and column: the 24 rotations by multiples of 90°
    that map the coordinate axes onto each other, and the 24 of them composed with a mirror."""
    import itertools

    out = []
    for perm in itertools.permutations(range(3)):
        for signs in itertools.product((1.0, -1.0), repeat=3):
            R = np.zeros((3, 3))
            R[range(3), perm] = signs
            out.append(R)
    return out


#: What a quarter turn about X means for the up axis (Y-up and Z-up are the two conventions of
#: interchange formats and DCC tools; Blender's glTF exporter turns its Z-up scene Y-up).
_UP_WORDS = {90: " (Y-up to Z-up)", -90: " (Z-up to Y-up, as Blender's glTF export writes)"}


def _axis_words(R: np.ndarray) -> str:
    """What a signed permutation ``R`` does, in words: "rotated +90° about X (Y-up to Z-up)",
    "rotated -120° about (1, 1, 1)", "Y and Z swapped", "mirrored ((x, y, z) → (-x, y, z))"."""
    if np.array_equal(R, np.eye(3)):
        return "the same axes"
    if np.linalg.det(R) > 0:
        angle = round(float(np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1)))))
        w, U = np.linalg.eig(R)
        axis = np.real(U[:, np.argmin(np.abs(w - 1))])
        axis = np.round(axis / np.abs(axis[np.abs(axis) > 1e-9]).min()).astype(int)
        s = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])  # 2 sin(angle) axis
        if angle != 180 and s @ axis < 0:
            angle = -angle  # right-handed about the axis as written
        if axis[np.flatnonzero(axis)[0]] < 0:
            axis, angle = -axis, (angle if angle == 180 else -angle)
        if (axis != 0).sum() == 1:
            k = int(np.flatnonzero(axis)[0])
            turn = "180°" if angle == 180 else f"{angle:+d}°"
            return f"rotated {turn} about {_AXES[k].upper()}" + (_UP_WORDS.get(angle, "") if k == 0 else "")
        turn = "180°" if angle == 180 else f"{angle:+d}°"
        return f"rotated {turn} about ({', '.join(str(int(a)) for a in axis)})"
    if np.array_equal(R, np.abs(R)) and np.trace(R) == 1:  # two axes exchanged, no sign changed
        a, b = (i for i in range(3) if R[i, i] == 0)
        return f"{_AXES[a].upper()} and {_AXES[b].upper()} swapped"
    return f"mirrored ({_axis_mapping(R)})"


def _axis_mapping(R: np.ndarray) -> str:
    """``"(x, y, z) → (x, -z, y)"``: each new coordinate as an old one."""
    parts = []
    for row in R:
        j = int(np.flatnonzero(row)[0])
        parts.append(("-" if row[j] < 0 else "") + _AXES[j])
    return f"(x, y, z) → ({', '.join(parts)})"


@dataclass(frozen=True)
class AxisMatch:
    """Two vertex arrays of one mesh that differ by an exchange of axes (:func:`match_axes`).

    Attributes
    ----------
    R : (3, 3) float64
        The signed permutation with ``V_other ≈ V_ref @ R.T`` (so ``V_other @ R ≈ V_ref``).
    rotation : bool
        Whether ``R`` is a rotation (det +1); otherwise it mirrors (an axis swap).
    words : str
        ``"rotated -90° about X (Z-up to Y-up, as Blender's glTF export writes)"``, ``"rotated +120°
        about (1, 1, 1)"``, ``"Y and Z swapped"``, ``"mirrored ((x, y, z) → (-x, y, z))"``, ``"the
        same axes"`` (right-handed angles about the axis as written).
    mapping : str
        ``"(x, y, z) → (x, -z, y)"``: the other array's coordinates in terms of the reference's.
    error : float
        ``max_i |V_other_i − R V_ref_i|`` ÷ the reference's bounding-box diagonal.
    """

    R: np.ndarray
    rotation: bool
    words: str
    mapping: str
    error: float


def match_axes(V_ref, V_other, *, tol: float = 1e-5) -> AxisMatch | None:
    """Whether ``V_other`` is ``V_ref`` with its axes exchanged: rotated by a multiple of 90° about
    an axis (the Y-up / Z-up conventions of exporters: Blender's glTF export turns Z-up into Y-up by
    −90° about X) or with two axes swapped; and which exchange.

    Parameters
    ----------
    V_ref, V_other : (n, 3) float
        The same mesh's vertices, in the same order (a neutral, and what a file gave for it).
    tol : float
        Largest distance of a vertex from its place, relative to ``V_ref``'s bounding-box diagonal
        (default 1e-5: well above float32 rounding, 6e-8, far below any real difference).

    Returns
    -------
    AxisMatch or None
        The best of the 48 signed permutations if it brings every vertex within ``tol``, the
        identity included (then ``words`` is "the same axes"); None if none does.

    Notes
    -----
    For each signed permutation matrix R (one ±1 per row and column: 24 rotations, 24 mirrored),
    the error is ``max_i |V_other_i − R V_ref_i| / diag(V_ref)``. Rotations about the origin only:
    a mesh also moved is not matched.

    Examples
    --------
    >>> V = np.array([[0.0, 0, 0], [1, 0, 0], [0, 2, 0], [0, 0, 3]])
    >>> m = match_axes(V, V @ np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]]).T)
    >>> m.words, m.mapping
    ('rotated +90° about X (Y-up to Z-up)', '(x, y, z) → (x, -z, y)')
    >>> match_axes(V, 1.1 * V) is None
    True
    """
    A = as_vertices(V_ref, "V_ref")
    B = as_vertices(V_other, "V_other", n=A.shape[0])
    diag = bounding_box_diagonal(A)
    if diag == 0:
        return None
    best = None
    for R in _signed_permutations():
        err = float(np.abs(B - A @ R.T).max()) / diag
        if best is None or err < best[0]:
            best = (err, R)
    err, R = best
    if not err <= tol:
        return None
    return AxisMatch(R, bool(np.linalg.det(R) > 0), _axis_words(R), _axis_mapping(R), err)


def up_axis_rotation(src: str, dst: str) -> np.ndarray:
    """The rotation (3, 3) taking a mesh whose up axis is ``src`` to one whose up axis is ``dst``
    (``V_dst = V_src @ R.T``), by 90° about the third axis, as exporters convert.

    >>> up_axis_rotation("Y", "Z").astype(int).tolist()  # (x, y, z) → (x, -z, y)
    [[1, 0, 0], [0, 0, -1], [0, 1, 0]]
    """
    s, d = (_AXES.index(a.lower()) if isinstance(a, str) and a.lower() in _AXES else None for a in (src, dst))
    if s is None or d is None:
        raise InputError(f"up axes should be X, Y or Z, got {src!r} and {dst!r}")
    if s == d:
        return np.eye(3)
    k = 3 - s - d  # turn in the (src, dst) plane about the third axis: src → dst, dst → −src
    R = np.zeros((3, 3))
    R[k, k] = 1.0
    R[d, s] = 1.0
    R[s, d] = -1.0
    return R
