"""The correspondence's shortcuts give the answers of the plain computations they replace.

Each shortcut (query layout for libigl's threads, the nearest-centroid stage of the matching, the
restricted boundary test, the factorization overlapped with the setup) is checked against the
computation without it, on small analytic meshes.
"""

from __future__ import annotations

import igl
import numpy as np
import pytest
from scipy.spatial import cKDTree

import deftransfer._closest as cl
import deftransfer.correspondence as corr
from _meshes import bend, icosphere
from deftransfer import geometry as geo
from deftransfer.correspondence import (
    CorrespondenceParams,
    CorrespondenceSolver,
    match_triangles,
    projects_on_boundary,
)

FAST = CorrespondenceParams(w_C=(1.0, 100.0, 5000.0), resolves=(1, 2, 2))


@pytest.mark.parametrize("n, threads", [(10001, 2), (10001, 3), (10001, 1), (10001, 16), (10, 4), (7, 8)])
def test_padded_positions_share_the_batch_evenly_between_thread_slices(n, threads):
    s = max(int(np.floor((n + 1) / threads + 0.5)), 1)  # igl::parallel_for's slice length
    slices = np.arange(0, n, s)
    for k in sorted({1, 2, 3, n // 3, n // 2, n - 1, n}):
        pos = cl._padded_positions(k, n, threads)
        assert pos.shape == (k,) and pos.dtype == np.int64
        assert np.all(np.diff(pos) > 0) and pos[0] >= 0 and pos[-1] < n
        share = np.bincount(np.searchsorted(slices, pos, side="right") - 1, minlength=slices.size)
        room = np.diff(np.r_[slices, n])
        assert np.all(share <= room)
        # As even as the slices allow: no slice with room to spare holds fewer than another's share − 1.
        spare = share < room
        if spare.any():
            assert share[spare].min() >= share.max() - 1


@pytest.mark.parametrize("k", [1, 57, 10000, 12345])
@pytest.mark.parametrize("threads", ["1", "2", "3"])
def test_aabb_query_equals_the_plain_query(k, threads, rng, monkeypatch):
    monkeypatch.setenv("IGL_NUM_THREADS", threads)
    V, F = icosphere(3, (1.0, 0.8, 0.6))
    tree = igl.AABB()
    tree.init(V, F)
    P = rng.normal(size=(k, 3))
    P0 = P.copy()
    d2, I, C = cl._aabb_query(tree, V, F, P)
    r2, rI, rC = tree.squared_distance(V, F, P)
    assert np.array_equal(d2, r2) and np.array_equal(I, rI) and np.array_equal(C, rC)
    assert np.array_equal(P, P0)


def test_aabb_threads_reads_the_environment(monkeypatch):
    monkeypatch.setenv("IGL_NUM_THREADS", "5")
    assert cl._aabb_threads() == 5
    for bad in ("0", "-2", "many"):
        monkeypatch.setenv("IGL_NUM_THREADS", bad)
        assert cl._aabb_threads() >= 1
    monkeypatch.delenv("IGL_NUM_THREADS")
    assert cl._aabb_threads() >= 1


def _nearest_compatible_brute(cq, nq, cr, nr, radius, candidates):
    """The first reference triangle, by centroid distance, among the ``candidates`` nearest, that is
    within ``radius`` and has a normal within 90°."""
    found = np.zeros(cq.shape[0], bool)
    idx = np.zeros(cq.shape[0], np.int64)
    for i in range(cq.shape[0]):
        d = np.linalg.norm(cr - cq[i], axis=1)
        order = np.argsort(d, kind="stable")[:candidates]
        ok = (d[order] <= radius) & (nr[order] @ nq[i] > 0)
        if ok.any():
            found[i], idx[i] = True, order[np.argmax(ok)]
    return found, idx


@pytest.mark.parametrize("candidates", [1, 5, 64])
def test_nearest_compatible_faces_equals_brute_force(candidates, rng):
    Va, Fa = icosphere(2, (1.0, 0.9, 0.8))
    Vb, Fb = icosphere(3, (1.0, 1.0, 1.0))
    # Jittered, so that no two centroids are at exactly the same distance from a query (the order of
    # ties is the tree's own).
    Va = bend(Va, 0.4) + 1e-3 * rng.normal(size=Va.shape)
    Vb = Vb + 1e-3 * rng.normal(size=Vb.shape)
    ca, cb = Va[Fa].mean(axis=1), Vb[Fb].mean(axis=1)
    na = geo.face_normals(Va, Fa)
    nb = geo.face_normals(Vb, Fb)
    nb[rng.random(nb.shape[0]) < 0.3] *= -1  # many nearest centroids are then incompatible
    found, j = geo.nearest_compatible_faces(ca, na, cKDTree(cb), nb, 0.3, candidates)
    rf, rj = _nearest_compatible_brute(ca, na, cb, nb, 0.3, candidates)
    assert np.array_equal(found, rf) and np.array_equal(j[found], rj[rf])
    # The later stages are exercised: some queries find their partner beyond the nearest centroid.
    _, nearest = cKDTree(cb).query(ca)
    first_ok = np.einsum("ij,ij->i", nb[nearest], na) > 0
    assert found[first_ok].all() and (candidates == 1 or found[~first_ok].any())


def _open_cap(level=3):
    V, F = icosphere(level, (1.0, 1.0, 1.0))
    F = F[V[F].mean(axis=1)[:, 2] > -0.2]
    used = np.unique(F)
    remap = -np.ones(len(V), np.int64)
    remap[used] = np.arange(used.size)
    return V[used], remap[F]


def test_faces_within_holds_every_face_within_the_radius(rng):
    V, F = _open_cap()
    tree = cKDTree(V[F].mean(axis=1))
    P = rng.normal(size=(200, 3)) * 0.9
    radius = rng.uniform(0.0, 0.3, size=200)
    faces = corr._faces_within(P, radius, V, F, tree)
    assert np.all(np.diff(faces) > 0) and 0 < faces.size < F.shape[0]
    A, B, C = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
    near = np.zeros(F.shape[0], bool)
    for i in range(P.shape[0]):  # every face with a point within radius[i] of P[i], by brute force
        Q = cl._closest_points_on_triangles(np.broadcast_to(P[i], A.shape), A, B, C)
        near |= np.linalg.norm(Q - P[i], axis=1) <= radius[i]
    assert near.any() and set(np.flatnonzero(near)) <= set(faces.tolist())


@pytest.mark.parametrize("budget", [1, 97, 5000])
def test_faces_within_in_bounded_groups_gives_the_same_faces(rng, monkeypatch, budget):
    """Gathered in groups of at most ``budget`` entries (far points reaching most faces) the faces are
    those of one query; with every face reached the gathering stops early and still returns them all."""
    V, F = _open_cap()
    tree = cKDTree(V[F].mean(axis=1))
    P = rng.normal(size=(300, 3)) * 0.9
    for radius in (rng.uniform(0.0, 0.3, size=300), np.full(300, 5.0)):
        one = corr._faces_within(P, radius, V, F, tree)
        monkeypatch.setattr(corr, "_NEAR_BUDGET", budget)
        assert np.array_equal(corr._faces_within(P, radius, V, F, tree), one)
        monkeypatch.undo()
    assert np.array_equal(one, np.arange(F.shape[0]))  # radius 5: every face


def test_projects_on_boundary_restricted_to_near_faces_gives_the_same_answer(rng):
    V, F = _open_cap()
    c = V[F].mean(axis=1)
    tree = cKDTree(c)
    P = rng.normal(size=(3000, 3)) * 0.8
    d, _ = tree.query(P)
    full = projects_on_boundary(P, V, F)
    assert full.any() and not full.all()
    assert np.array_equal(projects_on_boundary(P, V, F, d_max=d), full)
    assert np.array_equal(projects_on_boundary(P, V, F, d_max=d, centroid_tree=tree), full)
    # A bound that is not the distance to the closest centroid but to some centroid is still a bound.
    d_far = np.linalg.norm(P - c[rng.integers(0, len(c), len(P))], axis=1)
    assert np.array_equal(projects_on_boundary(P, V, F, d_max=d_far, centroid_tree=tree), full)


def test_match_triangles_with_the_targets_structures_at_hand(rng):
    Va, Fa = _open_cap()
    Va = bend(Va, 0.2)
    Vb, Fb = icosphere(3, (1.0, 0.9, 0.9))
    plain = match_triangles(Va, Fa, Vb, Fb, 0.2, 64, reject_boundary=True)
    tree = cKDTree(Vb[Fb].mean(axis=1), balanced_tree=False, compact_nodes=False)
    given = match_triangles(
        Va, Fa, Vb, Fb, 0.2, 64, tree_b=tree, reject_boundary=True, normals_b=geo.face_normals(Vb, Fb)
    )
    assert np.array_equal(plain[0], given[0]) and plain[1:] == given[1:]


def test_solver_run_twice_gives_the_same_result(rng):
    """The first factorization comes from the setup; a second run factors again and agrees."""
    V, F = icosphere(3, (1.0, 0.7, 0.5))
    Vt = bend(V, 0.3)
    M = np.c_[(idx := rng.choice(V.shape[0], 12, replace=False)), idx]
    s = CorrespondenceSolver(V, F, Vt, F, M, FAST)
    x1, st1 = s.solve()
    x2, st2 = s.solve()
    assert np.allclose(x1, x2, rtol=0, atol=1e-12)
    assert len(st1) == len(st2) == 1 + sum(FAST.resolves)
    assert st1[0].factor_s > 0 and st2[0].factor_s > 0


@pytest.mark.parametrize("k, threads, block", [(10, 2, 3), (12345, 2, 4096), (9000, 3, 1000), (5, 1, 4096)])
def test_dealt_order_is_a_permutation_of_whole_blocks(k, threads, block):
    order = cl._dealt_order(k, threads, block)
    assert np.array_equal(np.sort(order), np.arange(k))
    b = order // block
    # Consecutive within a block, and the groups hold every threads-th block.
    assert np.all((np.diff(order) == 1) | (np.diff(b) != 0))
    assert np.all(np.diff(b % threads) >= 0)


def _anderson_reference(Vq, G, hist_f, hist_g, m, rel=1e-2):
    """Anderson type II from the whole history: differences and their product rebuilt each step."""
    f = (G - Vq).ravel()
    if hist_f and f @ f > hist_f[-1] @ hist_f[-1]:
        hist_f.clear()
        hist_g.clear()
    hist_f.append(f)
    hist_g.append(G.ravel())
    if len(hist_f) > m + 1:
        hist_f.pop(0)
        hist_g.pop(0)
    if len(hist_f) < 2:
        return G
    dF, dG = np.diff(np.array(hist_f), axis=0), np.diff(np.array(hist_g), axis=0)
    Gm = dF @ dF.T
    lam = rel * max(float(np.trace(Gm)), np.finfo(float).tiny)
    gamma = np.linalg.solve(Gm + lam * np.eye(len(Gm)), dF @ f)
    return (G.ravel() - dG.T @ gamma).reshape(G.shape)


@pytest.mark.parametrize("m", [0, 1, 2, 5])
def test_incremental_anderson_equals_the_history_rebuilt_every_step(m, rng):
    s = CorrespondenceSolver.__new__(CorrespondenceSolver)
    s.params = CorrespondenceParams(anderson=m)
    hist = corr._AndersonHistory(m)
    hf, hg = [], []
    Vq_a = Vq_b = rng.normal(size=(40, 3))
    restarts = 0
    for it in range(25):
        # A contracting map with a jump now and then (the history restarts on a growing residual).
        G = 0.5 * Vq_a + 0.1 * rng.normal(size=(40, 3)) * (5.0 if it % 7 == 6 else 0.3**it)
        before = len(hf)
        a = s._accelerate(Vq_a, G, hist)
        b = G if m <= 0 else _anderson_reference(Vq_b, G, hf, hg, m)
        restarts += len(hf) < before
        assert np.allclose(a, b, rtol=1e-10, atol=1e-13)
        if m > 0:
            assert len(hist.dF) == len(hf) - 1 and len(hist.dF) <= m
            dF = np.diff(np.array(hf), axis=0)
            assert np.allclose(hist.gram, dF @ dF.T, rtol=1e-12, atol=1e-300)
        Vq_a = Vq_b = a
    assert m <= 0 or restarts > 0


def test_morton_order_is_a_permutation_along_the_curve(rng):
    P = rng.random((500, 3))
    o = cl.morton_order(P, bits=4)
    assert np.array_equal(np.sort(o), np.arange(500))
    # Points of one octant of the bounding box come together, the octants in the order of the key's
    # top bits (z, y, x: the last coordinate's bit is the most significant).
    top = np.floor((P[o] - P.min(0)) / (P.max(0) - P.min(0)).max() * 2).astype(int).clip(0, 1)
    oct_ = top[:, 2] << 2 | top[:, 1] << 1 | top[:, 0]
    assert np.all(np.diff(oct_) >= 0)
    assert np.array_equal(cl.morton_order(np.zeros((3, 3))), [0, 1, 2])


def test_sorted_aabb_answers_like_libigls_in_the_meshs_numbering(rng):
    V, F = icosphere(3, (1.0, 0.8, 0.6))
    V = V + 1e-3 * rng.normal(size=V.shape)  # no two faces equally near a query
    V0, F0 = V.copy(), F.copy()
    tree = igl.AABB()
    tree.init(V, F)
    sorted_tree = cl._SortedAABB(V, F)
    P = rng.normal(size=(3000, 3))
    d2, I, C = sorted_tree.squared_distance(V, F, P)
    r2, rI, rC = tree.squared_distance(V, F, P)
    assert np.allclose(d2, r2, rtol=1e-12, atol=1e-15) and np.allclose(C, rC, rtol=0, atol=1e-12)
    assert np.array_equal(I, rI) and I.dtype == np.int64
    assert np.array_equal(V, V0) and np.array_equal(F, F0)


def test_first_factorization_on_a_second_thread_gives_the_same_result(rng, monkeypatch):
    V, F = icosphere(3, (1.0, 0.7, 0.5))
    Vt = bend(V, 0.3)
    M = np.c_[(idx := rng.choice(V.shape[0], 12, replace=False)), idx]
    monkeypatch.setattr(corr, "overlaps", lambda unknowns: False)
    inline = CorrespondenceSolver(V, F, Vt, F, M, FAST)
    monkeypatch.setattr(corr, "overlaps", lambda unknowns: True)
    threaded = CorrespondenceSolver(V, F, Vt, F, M, FAST)
    assert np.array_equal(inline._first[1], threaded._first[1])
    xa, _ = inline.solve()
    xb, _ = threaded.solve()
    assert np.array_equal(xa, xb)


def test_morton_keys_interleave_the_bits_of_each_point(rng):
    # The order against keys built point by point from the binary digits of the quantised coordinates.
    P = rng.random((300, 3)) * [2.0, 1.0, 0.5] - 0.3
    bits = 10
    X = np.minimum((P - P.min(0)) / (P.max(0) - P.min(0)).max() * 2**bits, 2**bits - 1).astype(int)
    keys = [
        int("".join(format(int(x), f"0{bits}b")[i] for i in range(bits) for x in row[::-1]), 2) for row in X
    ]
    assert np.array_equal(cl.morton_order(P, bits), np.argsort(keys, kind="stable"))


def test_target_tree_sorted_plain_or_hinted_gives_the_same_correspondence(rng, monkeypatch):
    from deftransfer import _native

    V, F = icosphere(3)
    V = V + 1e-3 * rng.normal(size=V.shape)
    Vt = bend(V, 0.3)
    M = np.c_[(idx := rng.choice(V.shape[0], 12, replace=False)), idx]
    trees = {}
    with monkeypatch.context() as mp:
        mp.setenv(_native.ENV, "0")
        plain = CorrespondenceSolver(V, F, Vt, F, M, FAST)
        assert isinstance(plain._tree, igl.AABB)
        trees["plain"] = plain.solve()[0]
        mp.setattr(cl, "_SORTED_AABB_MIN_FACES", 0)
        sorted_ = CorrespondenceSolver(V, F, Vt, F, M, FAST)
        assert isinstance(sorted_._tree, cl._SortedAABB)
        trees["sorted"] = sorted_.solve()[0]
    if _native.load():
        hinted = CorrespondenceSolver(V, F, Vt, F, M, FAST)
        assert isinstance(hinted._tree, cl.HintedTree)
        trees["hinted"] = hinted.solve()[0]
    # The same closest faces up to which of two faces sharing a closest edge is reported, and the
    # closest points to round-off.
    for name, x in trees.items():
        assert np.max(np.abs(x - trees["plain"])) <= 1e-9, name
