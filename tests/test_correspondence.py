"""Correspondence: alignment, closest valid points, the deformation solve and triangle matching."""

from __future__ import annotations

import igl
import numpy as np
import pytest
from scipy.spatial import cKDTree

from _meshes import bend, icosphere, random_rotation
from deftransfer import geometry as geo
from deftransfer._checks import InputError
from deftransfer._closest import _closest_points_on_triangles, closest_valid_points
from deftransfer.correspondence import (
    CorrespondenceParams,
    CorrespondenceSolver,
    compute_correspondence,
    fit_similarity,
    match_triangles,
)

# A short schedule keeps the tests fast; the defaults run in the slow real-data tests.
FAST = CorrespondenceParams(w_C=(1.0, 100.0, 5000.0), resolves=(1, 2, 2))


def blob():
    V, F = icosphere(3, (1.0, 0.7, 0.5))
    return bend(V, 0.3), F


def marker_subset(n, k, rng):
    idx = rng.choice(n, size=k, replace=False)
    return np.c_[idx, idx]


def test_fit_similarity_recovers_known_transform(rng):
    P = rng.normal(size=(20, 3))
    R, s, t = random_rotation(rng), 3.7, rng.normal(size=3)
    S = fit_similarity(P, s * P @ R.T + t)
    assert np.allclose(S.R, R) and np.isclose(S.s, s) and np.allclose(S.t, t)
    assert np.allclose(S.apply(P), s * P @ R.T + t)


def test_fit_similarity_refuses_degenerate_markers():
    P = np.zeros((4, 3))
    with pytest.raises(InputError, match="at least 3 distinct markers"):
        fit_similarity(P, P)


def test_closest_points_on_triangles_match_libigl(rng):
    V, F = icosphere(1)
    P = rng.normal(scale=1.5, size=(400, 3))
    # Brute force: closest over all triangles with our routine, against libigl's exact distance.
    m = F.shape[0]
    Q = np.repeat(P, m, axis=0)
    T = np.tile(F, (P.shape[0], 1))
    C = _closest_points_on_triangles(Q, V[T[:, 0]], V[T[:, 1]], V[T[:, 2]])
    d2 = np.sum((C - Q) ** 2, axis=1).reshape(P.shape[0], m).min(axis=1)
    ref, _, _ = igl.point_mesh_squared_distance(P, V, F)
    assert np.allclose(d2, ref, rtol=1e-10, atol=1e-14)


def test_closest_valid_point_normals_within_90_degrees(rng):
    Vt, Ft = icosphere(3)
    tree = igl.AABB()
    tree.init(Vt, Ft)
    fn = geo.face_normals(Vt, Ft)
    ct = cKDTree(Vt[Ft].mean(axis=1))
    P = rng.normal(size=(500, 3))
    P = 0.95 * P / np.linalg.norm(P, axis=1, keepdims=True)
    N = rng.normal(size=(500, 3))  # random query normals: many closest points are invalid
    N /= np.linalg.norm(N, axis=1, keepdims=True)
    C, face, valid = closest_valid_points(P, N, Vt, Ft, tree, fn, ct, candidates=64)
    assert valid.any() and not valid.all()
    assert np.all(np.einsum("ij,ij->i", fn[face[valid]], N[valid]) > 0)
    assert np.all(face[~valid] == -1)
    # Where the unconditional closest point is valid it is taken as it is.
    d2, I, C0 = tree.squared_distance(Vt, Ft, P)
    ok = np.einsum("ij,ij->i", fn[I], N) > 0
    assert np.allclose(C[ok], C0[ok])


def test_self_correspondence_gives_identity_pairs(rng):
    V, F = blob()
    M = marker_subset(V.shape[0], 12, rng)
    res = compute_correspondence(V, F, V, F, M, FAST)
    ident = np.c_[np.arange(F.shape[0]), np.arange(F.shape[0])]
    assert np.array_equal(res.pairs, ident)
    assert res.coverage_source == 1.0 and res.coverage_target == 1.0


def test_rigid_scaled_copy_gives_identity_pairs(rng):
    V, F = blob()
    R, s, t = random_rotation(rng), 250.0, rng.normal(size=3) * 100
    W = s * V @ R.T + t
    M = marker_subset(V.shape[0], 12, rng)
    res = compute_correspondence(V, F, W, F, M, FAST)
    ident = np.c_[np.arange(F.shape[0]), np.arange(F.shape[0])]
    assert np.array_equal(res.pairs, ident)
    assert res.marker_rms_after < 1e-12
    assert np.isclose(res.similarity.s, s)


def deformed_pair(rng):
    Vs, Fs = icosphere(3, (1.0, 0.75, 0.55))
    Vt, Ft = icosphere(2, (1.1, 0.7, 0.6))
    Vt = bend(Vt, 0.25)
    # Markers: nearest target vertex to each of a few source vertices.
    idx = rng.choice(Vs.shape[0], 15, replace=False)
    tgt = cKDTree(Vt).query(bend(Vs, 0.25)[idx])[1]
    return Vs, Fs, Vt, Ft, np.c_[idx, tgt]


def test_hard_markers_met_exactly(rng):
    Vs, Fs, Vt, Ft, M = deformed_pair(rng)
    res = compute_correspondence(
        Vs, Fs, Vt, Ft, M, CorrespondenceParams(markers="hard", w_C=(1, 100), resolves=1)
    )
    assert np.abs(res.V_src_deformed[M[:, 0]] - Vt[M[:, 1]]).max() < 1e-12
    assert res.marker_rms_deformed < 1e-12


def test_soft_markers_within_tolerance(rng):
    """A soft marker's residual is set by its weight against the closest-point weight: it shrinks as
    w_M grows, and a heavy soft marker is met almost like a hard one."""
    Vs, Fs, Vt, Ft, M = deformed_pair(rng)
    diag = geo.bounding_box_diagonal(Vt)
    res = []
    for w_M in (10.0, 1e3, 1e7):
        r = compute_correspondence(
            Vs, Fs, Vt, Ft, M, CorrespondenceParams(w_C=(1.0, 100.0, 5000.0), resolves=(1, 2, 2), w_M=w_M)
        )
        d = np.linalg.norm(r.V_src_deformed[M[:, 0]] - Vt[M[:, 1]], axis=1) / diag
        res.append(d)
    assert np.sqrt(np.mean(res[0] ** 2)) > np.sqrt(np.mean(res[1] ** 2)) > np.sqrt(np.mean(res[2] ** 2))
    assert res[2].max() < 1e-3


def test_result_does_not_depend_on_units(rng):
    Vs, Fs, Vt, Ft, M = deformed_pair(rng)
    a = compute_correspondence(Vs, Fs, Vt, Ft, M, FAST)
    b = compute_correspondence(1000.0 * Vs, Fs, 1000.0 * Vt + 7.0, Ft, M, FAST)
    assert np.array_equal(a.pairs, b.pairs)
    assert np.allclose(1000.0 * a.V_src_deformed + 7.0, b.V_src_deformed, rtol=0, atol=1e-7 * 1000)


def test_deformed_source_lies_on_target(rng):
    Vs, Fs, Vt, Ft, M = deformed_pair(rng)
    res = compute_correspondence(Vs, Fs, Vt, Ft, M)
    d2, _, _ = igl.point_mesh_squared_distance(res.V_src_deformed, Vt, Ft)
    assert np.sqrt(d2).mean() / geo.bounding_box_diagonal(Vt) < 5e-3
    assert res.coverage_target > 0.99 and res.coverage_source > 0.99
    assert res.iterations[-1].valid_fraction > 0.95


def test_energy_terms_are_consistent(rng):
    Vs, Fs, Vt, Ft, M = deformed_pair(rng)
    s = CorrespondenceSolver(Vs, Fs, Vt, Ft, M, FAST)
    m = Fs.shape[0]
    # The undeformed source with its own fourth vertices: identity transforms, no smoothness energy.
    x = np.r_[Vs, geo.fourth_vertices(Vs, Fs)]
    e_s, e_i, _ = s.energies(x)
    assert e_s < 1e-20 and e_i < 1e-20
    # A uniform scale by 2: every transform is 2 I, still smooth; E_I = m * ||I||^2 = 3 m.
    x2 = np.r_[2 * Vs, geo.fourth_vertices(2 * Vs, Fs)]
    e_s, e_i, _ = s.energies(x2)
    assert e_s < 1e-18 and np.isclose(e_i, 3.0 * m)


def test_energies_only_for_a_progress_callback(rng):
    """Without a callback the iterations carry NaN energies; with one, the energies of the iterate
    that the callback sees, and the same deformed source and pairs either way."""
    Vs, Fs, Vt, Ft, M = deformed_pair(rng)
    seen = []
    quiet = compute_correspondence(Vs, Fs, Vt, Ft, M, FAST)
    told = compute_correspondence(Vs, Fs, Vt, Ft, M, FAST, progress=seen.append)
    assert all(np.isnan([it.E_S, it.E_I, it.E_C]).all() for it in quiet.iterations)
    assert seen == told.iterations and len(seen) == len(quiet.iterations)
    assert all(np.isfinite([it.E_S, it.E_I, it.E_C]).all() and it.E_I > 0 for it in seen)
    assert np.array_equal(quiet.V_src_deformed, told.V_src_deformed)
    assert np.array_equal(quiet.pairs, told.pairs)


@pytest.mark.parametrize("backend", ["cholespy", "scipy"])
def test_factor_backend_does_not_change_the_result(backend, rng, monkeypatch):
    """The correspondence's pairs and deformed source agree whichever Cholesky backend solves them."""
    import deftransfer.correspondence as corr
    from deftransfer.linalg import available_backends

    if backend not in available_backends():
        pytest.skip(f"{backend} not installed")
    Vs, Fs, Vt, Ft, M = deformed_pair(rng)
    ref = compute_correspondence(Vs, Fs, Vt, Ft, M, FAST)
    monkeypatch.setattr(corr, "_FACTOR_PREFERENCE", (backend,))
    other = compute_correspondence(Vs, Fs, Vt, Ft, M, FAST)
    scale = geo.bounding_box_diagonal(Vt)
    assert np.abs(other.V_src_deformed - ref.V_src_deformed).max() < 1e-8 * scale
    assert np.array_equal(other.pairs, ref.pairs)


def test_match_triangles_respects_threshold_and_normals(rng):
    V, F = icosphere(2)
    flipped = F[:, ::-1]
    pairs, ca, cb = match_triangles(V, F, V, flipped, threshold=0.5)
    assert pairs.shape[0] == 0 and ca == 0.0 and cb == 0.0
    pairs, ca, cb = match_triangles(V, F, V + [10.0, 0, 0], F, threshold=0.5)
    assert pairs.shape[0] == 0


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(markers="medium"), "markers should be 'soft' or 'hard'"),
        (dict(w_S=-1.0), "w_S should be a positive number"),
        (dict(w_C=(1.0, -2.0)), "w_C should be positive numbers"),
        (dict(resolves=(1, 2)), "resolves should be a whole number"),
        (dict(candidates=0), "candidates should be at least 1"),
    ],
)
def test_bad_params(kwargs, match):
    with pytest.raises(InputError, match=match):
        CorrespondenceParams(**kwargs)


def test_too_few_markers(rng):
    V, F = icosphere(1)
    with pytest.raises(InputError, match="at least 3 marker pairs are needed"):
        compute_correspondence(V, F, V, F, np.array([[0, 0], [1, 1]]))
    with pytest.raises(InputError, match="target vertex 999 is out of range"):
        compute_correspondence(V, F, V, F, np.array([[0, 0], [1, 1], [2, 999]]))


def test_face_order_does_not_matter(rng):
    """Reordering the source's faces gives the same correspondence (pairs renumbered) and the same
    deformed source up to round-off: no choice in the solve depends on which of several equally
    close faces a query reports."""
    Vs, Fs, Vt, Ft, M = deformed_pair(rng)
    perm = rng.permutation(Fs.shape[0])
    a = compute_correspondence(Vs, Fs, Vt, Ft, M, FAST)
    b = compute_correspondence(Vs, Fs[perm], Vt, Ft, M, FAST)
    pb = b.pairs.copy()
    pb[:, 0] = perm[pb[:, 0]]
    assert np.array_equal(np.unique(pb, axis=0), a.pairs)
    assert np.abs(a.V_src_deformed - b.V_src_deformed).max() < 1e-9


# ----------------------------------------------------------------------------------------------------
# a partial source: target triangles beyond the source's edge stay unmatched
# ----------------------------------------------------------------------------------------------------


def _hemisphere(level=3):
    """The upper half (centroid z > 0) of a unit icosphere, its unused vertices dropped."""
    V, F = icosphere(level, (1.0, 1.0, 1.0))
    F = F[V[F].mean(axis=1)[:, 2] > 0]
    used = np.unique(F)
    remap = -np.ones(len(V), np.int64)
    remap[used] = np.arange(used.size)
    return V[used], remap[F]


def test_projects_on_boundary_with_and_without_the_distance_bound():
    """The distance bound only skips points that cannot be nearest to the rim: same answer."""
    from deftransfer.correspondence import projects_on_boundary

    V, F = _hemisphere()
    rng = np.random.default_rng(3)
    P = rng.normal(size=(2000, 3)) * 0.8
    full = projects_on_boundary(P, V, F)
    c = V[F].mean(axis=1)
    d, _ = cKDTree(c).query(P)
    assert np.array_equal(projects_on_boundary(P, V, F, d_max=d), full)
    assert full.any() and not full.all()
    # Points well below the rim (z < -0.3) are nearest to the rim; points outside the sphere whose
    # radial projection lies well above the (jagged) rim are nearest to the open surface.
    assert full[P[:, 2] < -0.3].all()
    r = np.linalg.norm(P, axis=1)
    up = (r > 1.0) & (P[:, 2] / r > 0.3)
    assert up.sum() > 50 and not full[up].any()
    # A closed surface has no boundary.
    Vc, Fc = icosphere(2, (1.0, 1.0, 1.0))
    assert not projects_on_boundary(P, Vc, Fc).any()


def test_reject_boundary_leaves_the_far_side_of_a_partial_source_unmatched():
    from deftransfer.correspondence import match_triangles

    Vs, Fs = _hemisphere()
    Vt, Ft = icosphere(3, (1.0, 1.0, 1.0))
    ct = Vt[Ft].mean(axis=1)
    loose, _, _ = match_triangles(Vs, Fs, Vt, Ft, threshold=0.6, candidates=64)
    strict, _, _ = match_triangles(Vs, Fs, Vt, Ft, threshold=0.6, candidates=64, reject_boundary=True)
    below = ct[:, 2] < -0.15  # beyond the rim by more than an edge
    assert below[loose[:, 1]].any()  # the rim hands its deformation to triangles below it ...
    assert not below[strict[:, 1]].any()  # ... unless they are rejected
    # Every source triangle keeps its match; triangles above the rim are matched either way.
    assert np.array_equal(np.unique(strict[:, 0]), np.arange(len(Fs)))
    assert set(np.flatnonzero(ct[:, 2] > 0.15)) <= set(strict[:, 1])
    # On a closed source nothing changes.
    Vc, Fc = icosphere(2, (1.0, 0.9, 0.8))
    a, _, _ = match_triangles(Vc, Fc, Vt, Ft, threshold=0.2, candidates=64)
    b, _, _ = match_triangles(Vc, Fc, Vt, Ft, threshold=0.2, candidates=64, reject_boundary=True)
    assert np.array_equal(a, b)
