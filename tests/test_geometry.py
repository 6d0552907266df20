"""Per-triangle geometry: identities of the deformation gradient and its sparse operators."""

from __future__ import annotations

import igl
import numpy as np
import pytest

from _meshes import icosphere, random_rotation, tetrahedron
from deftransfer import geometry as geo


def test_fourth_vertex_is_normal_offset_scaled_by_sqrt_area(rng):
    V, F = icosphere(1)
    off = geo.fourth_vertex_offsets(V, F)
    e1, e2 = V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]]
    n = np.cross(e1, e2)
    # Orthogonal to both edges and |v4 - v1|^2 = |e1 x e2|.
    assert np.allclose(np.einsum("ij,ij->i", off, e1), 0, atol=1e-15)
    assert np.allclose(np.einsum("ij,ij->i", off, e2), 0, atol=1e-15)
    assert np.allclose(np.sum(off**2, axis=1), np.linalg.norm(n, axis=1))
    assert np.all(np.einsum("ij,ij->i", off, n) > 0)


def test_fourth_vertex_of_zero_area_face_is_finite():
    V = np.array([[0.0, 0, 0], [1, 0, 0], [2, 0, 0]])
    F = np.array([[0, 1, 2]])
    assert np.all(geo.fourth_vertex_offsets(V, F) == 0)
    assert geo.degenerate_faces(V, F).all()
    assert np.all(np.isfinite(geo.inverse_frames(V, F)))


def test_gradients_identity_at_rest(sphere):
    V, F = sphere
    S = geo.deformation_gradients(V, V, F)
    assert np.abs(S - np.eye(3)).max() < 1e-12


def test_gradients_equal_rotation_under_rigid_motion(sphere, rng):
    V, F = sphere
    for _ in range(5):
        R, t = random_rotation(rng), rng.normal(size=3)
        S = geo.deformation_gradients(V, V @ R.T + t, F)
        assert np.abs(S - R).max() < 1e-12


def test_gradients_uniform_scale(sphere):
    V, F = sphere
    S = geo.deformation_gradients(V, 2.5 * V, F)
    assert np.abs(S - 2.5 * np.eye(3)).max() < 1e-12


def test_gradients_reproduce_deformed_frames(sphere, rng):
    V, F = sphere
    W = V + 0.1 * rng.normal(size=V.shape)
    S = geo.deformation_gradients(V, W, F)
    assert np.allclose(S @ geo.frames(V, F), geo.frames(W, F), atol=1e-12)


def test_batch_equals_per_pose(sphere, rng):
    V, F = sphere
    W = V + 0.05 * rng.normal(size=(4,) + V.shape)
    S = geo.deformation_gradients(V, W, F)
    for t in range(4):
        assert np.array_equal(S[t], geo.deformation_gradients(V, W[t], F))


def test_inputs_not_modified(sphere, rng):
    V, F = sphere
    W = V + 0.05 * rng.normal(size=V.shape)
    V0, F0, W0 = V.copy(), F.copy(), W.copy()
    geo.deformation_gradients(V, W, F)
    geo.frame_operator(V, F)
    geo.gradient_operator(V, F)
    assert np.array_equal(V, V0) and np.array_equal(F, F0) and np.array_equal(W, W0)


def _naive_frame_gradients(V, F, X, X4):
    """Per-face loop: T_j = [x2-x1, x3-x1, x4-x1] V_j^-1 for arbitrary positions (X, X4)."""
    out = np.empty((F.shape[0], 3, 3))
    for j, (a, b, c) in enumerate(F):
        Vj = np.c_[V[b] - V[a], V[c] - V[a], geo.fourth_vertices(V, F[j : j + 1])[0] - V[a]]
        Wj = np.c_[X[b] - X[a], X[c] - X[a], X4[j] - X[a]]
        out[j] = Wj @ np.linalg.inv(Vj)
    return out


def test_frame_operator_equals_naive_loop(rng):
    V, F = icosphere(1)
    m = F.shape[0]
    X = V + 0.2 * rng.normal(size=V.shape)
    X4 = geo.fourth_vertices(V, F) + 0.2 * rng.normal(size=(m, 3))
    A = geo.frame_operator(V, F)
    U = np.r_[X, X4]  # (n + m, 3)
    T = (A @ U).reshape(m, 3, 3)  # row 3j+l, column c: T_j[c, l]
    assert np.allclose(T.transpose(0, 2, 1), _naive_frame_gradients(V, F, X, X4), atol=1e-12)


def test_gradient_operator_is_in_plane_part(rng):
    """G x = T P with the fourth vertex eliminated, and agrees with libigl's gradient."""
    V, F = icosphere(1)
    m = F.shape[0]
    X = V + 0.2 * rng.normal(size=V.shape)
    G = geo.gradient_operator(V, F)
    Gx = (G @ X).reshape(m, 3, 3).transpose(0, 2, 1)  # Gx[j, c, l] = d x_c / d l
    N = geo.face_normals(V, F)
    P = np.eye(3) - N[:, :, None] * N[:, None, :]
    T = _naive_frame_gradients(V, F, X, geo.fourth_vertices(V, F))
    assert np.allclose(Gx, T @ P, atol=1e-12)
    # libigl's grad stacks x, y, z derivative blocks: rows (k*m + j).
    Gi = igl.grad(V, F)
    ours = G.toarray().reshape(m, 3, -1).transpose(1, 0, 2).reshape(3 * m, -1)
    assert np.allclose(ours, Gi.toarray(), atol=1e-10)


def test_face_adjacency_matches_libigl_on_manifold(sphere):
    V, F = sphere
    adj = geo.face_adjacency(F, V.shape[0])
    TT, _ = igl.triangle_triangle_adjacency(F)
    i = np.repeat(np.arange(F.shape[0]), 3)
    ref = np.unique(np.sort(np.c_[i, TT.ravel()][TT.ravel() >= 0], axis=1), axis=0)
    assert np.array_equal(adj, ref)


def test_face_adjacency_non_manifold_edge():
    # Three triangles on edge (0, 1): every pair is adjacent.
    F = np.array([[0, 1, 2], [1, 0, 3], [0, 1, 4]])
    assert geo.face_adjacency(F, 5).tolist() == [[0, 1], [0, 2], [1, 2]]


def test_face_components_two_pieces():
    V, F = tetrahedron()
    F2 = np.r_[F, F + 4]
    n, lab = geo.face_components(F2, 9)
    assert n == 2
    assert lab.tolist() == [0, 0, 0, 0, 1, 1, 1, 1, -1]


def test_translation_free_errors_ignore_translation(sphere, rng):
    V, _ = sphere
    W = V + 0.01 * rng.normal(size=V.shape)
    assert np.allclose(geo.translation_free_errors(W + [1, 2, 3], V), geo.translation_free_errors(W, V))
    assert geo.translation_free_errors(V + 5.0, V).max() < 1e-12


@pytest.mark.parametrize("k", [1, 3])
def test_degenerate_detection_is_scale_invariant(k):
    V = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1e-12, 0], [0, 1, 0]]) * 10.0**k
    F = np.array([[0, 1, 2], [0, 1, 3]])
    assert geo.degenerate_faces(V, F).tolist() == [True, False]


@pytest.mark.parametrize("shape", [(1, 3), (57, 3), (4, 33, 3)])
def test_cross_rows_is_np_cross_bit_for_bit(rng, shape):
    a, b = rng.normal(size=shape), rng.normal(size=shape)
    c = geo.cross_rows(a, b)
    assert np.array_equal(c, np.cross(a, b))
    # Anticommutative, orthogonal to both factors.
    assert np.array_equal(geo.cross_rows(b, a), -c)
    assert np.allclose(np.einsum("...i,...i->...", c, a), 0, atol=1e-12)


@pytest.mark.parametrize("size, high", [(0, 5), (1, 5), (1000, 7), (5000, 10**12)])
def test_unique_ints_is_np_unique(rng, size, high):
    a = rng.integers(-high, high, size)
    assert np.array_equal(geo.unique_ints(a), np.unique(a))
