"""The compiled closest-point hierarchy (deftransfer._native: dt_bvh_build, dt_bvh_closest,
dt_closest_valid) against libigl's AABB and against the numpy closest-valid-point search it replaces:
the same distances to round-off, the same faces where no two faces are equally near, whatever face a
query starts from; the same closest valid points, with the nearest-centroid candidates found by the
hierarchy instead of scipy's k-d tree."""

from __future__ import annotations

import igl
import numpy as np
import pytest
from scipy.spatial import cKDTree

import deftransfer._closest as cl
import deftransfer._native as nat
import deftransfer.correspondence as corr
from _meshes import bend, icosphere

K = nat.kernels()
pytestmark = pytest.mark.skipif(
    K is None, reason=f"compiled kernels unavailable: {nat.load_error or nat.ENV + '=0'}"
)


def _mesh(rng, level=3):
    """A bent, jittered ellipsoid: no two faces equally near a random query."""
    V, F = icosphere(level, (1.0, 0.8, 0.6))
    V = bend(V, 0.4) + 1e-3 * rng.normal(size=V.shape)
    return np.ascontiguousarray(V), np.ascontiguousarray(F, dtype=np.int64)


def _libigl(V, F, P):
    tree = igl.AABB()
    tree.init(V, F)
    return tree.squared_distance(V, F, P)


def _distance2(V, F, P):
    """Squared distance of each point P[i] to the triangle F[i] (the numpy routine)."""
    C = cl._closest_points_on_triangles(P, V[F[:, 0]], V[F[:, 1]], V[F[:, 2]])
    return np.sum((P - C) ** 2, axis=1)


def _near_faces(rng, V, F, k, scale=0.01):
    """k points over the interiors of random faces, moved along the face normals by up to ``scale``:
    each point's closest face is one alone (no shared edge or corner is nearest)."""
    f = rng.integers(0, F.shape[0], k)
    w = rng.dirichlet([2.0, 2.0, 2.0], size=k)
    P = np.einsum("ij,ijk->ik", w, V[F[f]])
    return P + scale * rng.uniform(-1, 1, (k, 1)) * corr.geo.face_normals(V, F)[f]


def _query(tree, P, hint=None, step=1, block=256):
    k = P.shape[0]
    d2, I, C = np.empty(k), np.empty(k, np.int64), np.empty((k, 3))
    for first in range(step):
        K.bvh_closest(tree, P, hint, d2, I, C, first, step, block)
    return d2, I, C


@pytest.mark.parametrize("leaf", [1, 4, 9])
def test_closest_points_agree_with_libigl(leaf, rng):
    """Points near the surface, far from it and inside: squared distances within 1e-12 (relative),
    the same faces, the closest points within 1e-12 of the extent."""
    V, F = _mesh(rng)
    P = np.concatenate([V[rng.integers(0, len(V), 800)] + 0.02 * rng.normal(size=(800, 3)),
                        3.0 * rng.normal(size=(300, 3)), 0.3 * rng.normal(size=(300, 3))])  # fmt: skip
    tree = K.bvh_build(V, F, leaf)
    assert 1 <= tree.nodes <= F.shape[0]
    assert np.array_equal(np.sort(tree.idx), np.arange(F.shape[0]))  # every face in one leaf
    d2, I, C = _query(tree, P)
    r2, rI, rC = _libigl(V, F, P)
    assert np.allclose(d2, r2, rtol=1e-12, atol=1e-300)
    assert np.abs(C - rC).max() <= 1e-12
    assert np.allclose(np.sum((P - C) ** 2, axis=1), d2, rtol=1e-12, atol=1e-300)
    # The faces differ only where the closest point is on an edge or a corner that both share.
    other = I != rI
    assert other.mean() < 0.3
    assert np.allclose(_distance2(V, F[rI[other]], P[other]), d2[other], rtol=1e-12, atol=1e-300)


def test_the_starting_face_does_not_change_the_answer(rng):
    """Any face to start from (its own, a random one, none), and any split of the queries into
    blocks dealt to several calls: the same bits."""
    V, F = _mesh(rng)
    P = np.r_[_near_faces(rng, V, F, 1500), rng.normal(size=(500, 3))]
    tree = K.bvh_build(V, F)
    d2, I, C = _query(tree, P)
    for hint in (I.copy(), rng.integers(-1, F.shape[0], P.shape[0]).astype(np.int64)):
        for step, block in ((1, 256), (3, 7)):
            e2, J, D = _query(tree, P, hint, step, block)
            assert np.array_equal(e2, d2) and np.array_equal(J, I) and np.array_equal(D, C)


def test_small_and_degenerate_meshes_and_non_finite_queries(rng):
    """One face (a single leaf), a mesh with a zero-area face (its edges answer), and NaN/inf queries
    (NaN, face −1, as documented); against libigl."""
    V1 = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0]])
    F1 = np.array([[0, 1, 2]])
    P = rng.normal(size=(200, 3))
    for V, F in ((V1, F1), (np.r_[V1, [[2.0, 0, 0]]], np.array([[0, 1, 2], [0, 1, 3]]))):
        d2, I, C = _query(K.bvh_build(V, F), P)
        r2, rI, rC = _libigl(V, F, P)
        assert np.allclose(d2, r2, rtol=1e-12, atol=1e-300) and np.abs(C - rC).max() <= 1e-12
    V, F = _mesh(rng, 2)
    Q = P.copy()
    Q[3, 1], Q[7, 2] = np.nan, np.inf
    d2, I, C = _query(K.bvh_build(V, F), Q)
    assert np.isnan(d2[[3, 7]]).all() and (I[[3, 7]] == -1).all() and np.isnan(C[[3, 7]]).all()
    ok = np.isfinite(Q).all(axis=1)
    assert np.allclose(d2[ok], _libigl(V, F, Q[ok])[0], rtol=1e-12, atol=1e-300)


def test_argument_checks(rng):
    V, F = _mesh(rng, 1)
    tree = K.bvh_build(V, F)
    P = rng.normal(size=(5, 3))
    out = np.empty(5), np.empty(5, np.int64), np.empty((5, 3))
    with pytest.raises(ValueError, match="face index is out of range"):
        K.bvh_build(V, F + V.shape[0])
    with pytest.raises(ValueError, match="needs 1 to"):
        K.bvh_build(V, F[:0])
    with pytest.raises(ValueError, match="a hint is not a face"):
        K.bvh_closest(tree, P, np.full(5, F.shape[0], np.int64), *out)
    with pytest.raises(ValueError, match="shapes do not agree"):
        K.bvh_closest(tree, P[:, :2], None, *out)
    with pytest.raises(TypeError, match="C-contiguous"):
        K.bvh_closest(tree, np.asfortranarray(P), None, *out)
    inc = cl.vertex_face_incidence(F, V.shape[0])
    ptr, ind = inc.indptr.astype(np.int64), inc.indices.astype(np.int64)
    fn = corr.geo.face_normals(V, F)
    valid_out = (np.empty(5, np.int64), np.empty((5, 3)), np.empty(5, np.int64), np.empty(5, bool))
    with pytest.raises(ValueError, match="incidence does not fit"):
        K.closest_valid(tree, (fn, ptr, ind + F.shape[0]), (P, P, None), (8, 16, 12), valid_out)
    with pytest.raises(ValueError, match="a hint is not a face"):
        K.closest_valid(tree, (fn, ptr, ind), (P, P, np.full(5, -2, np.int64)), (8, 16, 12), valid_out)


def _numpy_closest_valid(V, F, P, N, candidates):
    """closest_valid_points on libigl's AABB and scipy's k-d tree of the centroids."""
    tree = igl.AABB()
    tree.init(V, F)
    fn = corr.geo.face_normals(V, F)
    ct = cKDTree(V[F].mean(axis=1))
    return cl.closest_valid_points(
        P, N, V, F, tree, fn, ct, candidates, cl.vertex_face_incidence(F, V.shape[0])
    )


@pytest.mark.parametrize("candidates", [4, 16, 40])
def test_closest_valid_points_compiled_equal_the_numpy_search(candidates, rng):
    """Normals at random, so that about half the closest faces fail the 90° test and the rings and
    the nearest centroids are searched (one stage when candidates ≤ 8, two otherwise): the same valid
    faces and points as the numpy search."""
    V, F = _mesh(rng)
    P = _near_faces(rng, V, F, 3000)
    N = rng.normal(size=P.shape)
    N /= np.linalg.norm(N, axis=1, keepdims=True)
    C0, f0, v0 = _numpy_closest_valid(V, F, P, N, candidates)
    tree = cl.HintedTree(K, V, F)
    fn = corr.geo.face_normals(V, F)
    C1, f1, v1, I1 = tree.closest_valid(P, N, fn, cl.vertex_face_incidence(F, V.shape[0]), candidates)
    assert 0.2 < v0.mean() < 1.0 and (~v0).any()  # the fallback searches ran, some found nothing
    assert np.array_equal(I1, _libigl(V, F, P)[1])  # one closest face each: the same rings
    # The same valid points; the faces too but where two candidates share the closest edge or corner.
    assert np.array_equal(v1, v0) and np.abs(C1[v1] - C0[v0]).max() <= 1e-12
    assert np.mean(f1 == f0) > 0.95
    # Through the public function (a tree that takes a starting face) and from the last answer.
    C2, f2, v2 = cl.closest_valid_points(
        P, N, V, F, tree, fn, None, candidates, cl.vertex_face_incidence(F, V.shape[0]), hint=I1
    )
    assert np.array_equal(f2, f1) and np.array_equal(C2[v2], C1[v1])


@pytest.mark.parametrize("candidates", [4, 8, 16])
def test_nearest_centroids_found_by_the_hierarchy_equal_scipys(candidates, rng):
    """Through the closest-valid search with every normal failing but one face's: the single valid
    candidate is found exactly when it is the closest face, around it, or among the ``candidates``
    nearest centroids (scipy's)."""
    V, F = _mesh(rng, 2)
    fn = corr.geo.face_normals(V, F)
    target = 17
    N = np.tile(fn[target], (600, 1))
    fn_one = np.tile(-fn[target], (F.shape[0], 1))  # every other face's normal against N
    fn_one[target] = fn[target]
    P = V[F[target]].mean(axis=0) + 0.3 * rng.normal(size=(600, 3))
    inc = cl.vertex_face_incidence(F, V.shape[0])
    C, face, valid, I = cl.HintedTree(K, V, F).closest_valid(P, N, fn_one, inc, candidates)
    _, knn = cKDTree(V[F].mean(axis=1)).query(P, k=candidates)
    rings = cl._face_rings(inc, F, I)
    expect = (knn == target).any(axis=1) | (rings == target).any(axis=1) | (I == target)
    assert expect.any() and (~expect).any()
    assert np.array_equal(valid, expect) and np.all(face[valid] == target)


def test_a_shared_edge_gives_the_same_point_from_either_face(rng):
    """Points whose closest point is on the edge two faces share (a ridge: the points lie outside
    both faces' interiors): the same bits whichever face is searched first and however each face's
    corners are numbered, so that which face wins the tie cannot depend on round-off."""
    V = np.array([[0.0, 0, 0], [1, 0, 0], [0.5, 1, -0.4], [0.5, -1, -0.4]])
    t = rng.uniform(0.1, 0.9, 300)
    P = np.c_[t, rng.uniform(-0.01, 0.01, 300), rng.uniform(0.2, 1.0, 300)]  # above the ridge y = 0, z = 0
    answers = []
    for F in ([[0, 1, 2], [1, 0, 3]], [[3, 1, 0], [2, 0, 1]], [[1, 2, 0], [0, 3, 1]]):
        F = np.array(F, np.int64)
        tree = K.bvh_build(V, F, 1)
        for hint in (None, np.zeros(300, np.int64), np.ones(300, np.int64)):
            d2, I, C = _query(tree, P, hint)
            answers.append((d2, C))
    assert np.allclose(answers[0][1][:, 1:], 0) and np.allclose(answers[0][1][:, 0], t)
    for d2, C in answers[1:]:
        assert np.array_equal(d2, answers[0][0]) and np.array_equal(C, answers[0][1])


def test_of_equally_near_faces_the_lowest_numbered(rng):
    """Points whose closest point is a corner shared by several faces (above the apex of a cone):
    the lowest-numbered face around it, whatever face the search starts from."""
    n = 9
    ring = np.c_[np.cos(2 * np.pi * np.arange(n) / n), np.sin(2 * np.pi * np.arange(n) / n), np.zeros(n)]
    V = np.r_[[[0.0, 0.0, 1.0]], ring]
    F = np.array([[0, 1 + i, 1 + (i + 1) % n] for i in range(n)], np.int64)
    perm = rng.permutation(n)
    F = np.ascontiguousarray(F[perm])
    P = np.c_[0.01 * rng.normal(size=(200, 2)), rng.uniform(1.5, 3.0, 200)]  # the apex is nearest
    tree = K.bvh_build(V, F, 1)
    for hint in (None, rng.integers(0, n, 200).astype(np.int64)):
        d2, I, C = _query(tree, P, hint)
        assert np.array_equal(C, np.tile(V[0], (200, 1))) and np.all(I == 0)
