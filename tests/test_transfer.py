"""Deformation transfer: invariances, the two formulations, placement, constraints."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from _meshes import bend, icosphere, random_rotation, tetrahedron
from deftransfer import geometry as geo
from deftransfer._checks import InputError
from deftransfer.linalg import CholeskyFactor, NotPositiveDefiniteError, available_backends
from deftransfer.transfer import DeformationTransfer, deformation_transfer


def identity_pairs(F):
    return np.c_[np.arange(F.shape[0]), np.arange(F.shape[0])]


def sphere_to_blob(rng):
    """Source: an ellipsoid; target: a different tessellation level and shape, pairs by nearest centroid."""
    Vs, Fs = icosphere(2, (1.0, 0.8, 0.6))
    Vt, Ft = icosphere(3, (1.1, 0.7, 0.65))
    cs, ct = Vs[Fs].mean(1), Vt[Ft].mean(1)
    near_t = np.argmin(((ct[:, None] - cs[None]) ** 2).sum(-1), axis=1)
    near_s = np.argmin(((cs[:, None] - ct[None]) ** 2).sum(-1), axis=1)
    pairs = np.unique(np.r_[np.c_[near_t, np.arange(len(Ft))], np.c_[np.arange(len(Fs)), near_s]], axis=0)
    return Vs, Fs, Vt, Ft, pairs


@pytest.mark.parametrize("formulation", ["gradient", "paper"])
def test_rest_pose_returns_target_rest_pose(formulation, rng):
    Vs, Fs, Vt, Ft, P = sphere_to_blob(rng)
    dt = DeformationTransfer(Vs, Fs, Vt, Ft, P, formulation=formulation)
    assert np.abs(dt.transfer(Vs) - Vt).max() < 1e-10 * geo.bounding_box_diagonal(Vt)


@pytest.mark.parametrize("formulation", ["gradient", "paper"])
def test_self_transfer_reproduces_source_pose(formulation, rng):
    V, F = icosphere(2)
    W = bend(V)
    out = deformation_transfer(V, F, V, F, identity_pairs(F), W, formulation=formulation)
    # The placement rule makes it exact, not only up to translation.
    assert np.abs(out - W).max() < 1e-9 * geo.bounding_box_diagonal(V)


def test_rigid_motion_and_scale_carried_over(rng):
    Vs, Fs, Vt, Ft, P = sphere_to_blob(rng)
    dt = DeformationTransfer(Vs, Fs, Vt, Ft, P)
    diag = geo.bounding_box_diagonal(Vt)
    for _ in range(3):
        R, t, s = random_rotation(rng), rng.normal(size=3), rng.uniform(0.5, 2.0)
        out = dt.transfer(s * Vs @ R.T + t)
        err = geo.translation_free_errors(out, s * Vt @ R.T)
        assert err.max() < 1e-9 * diag


def test_batch_equals_per_pose_and_inputs_untouched(rng):
    Vs, Fs, Vt, Ft, P = sphere_to_blob(rng)
    poses = np.stack([bend(Vs, a) for a in (0.1, 0.4, -0.3)])
    copies = [a.copy() for a in (Vs, Fs, Vt, Ft, P, poses)]
    dt = DeformationTransfer(Vs, Fs, Vt, Ft, P)
    batch = dt.transfer(poses)
    for t in range(3):
        assert np.abs(batch[t] - dt.transfer(poses[t])).max() < 1e-12
    for a, b in zip((Vs, Fs, Vt, Ft, P, poses), copies):
        assert np.array_equal(a, b)


def test_formulations_agree(rng):
    Vs, Fs, Vt, Ft, P = sphere_to_blob(rng)
    poses = np.stack([bend(Vs, a) for a in (0.3, -0.5)])
    a = DeformationTransfer(Vs, Fs, Vt, Ft, P, formulation="gradient").transfer(poses)
    b = DeformationTransfer(Vs, Fs, Vt, Ft, P, formulation="paper").transfer(poses)
    # Measured ~1e-14 of the diagonal here and ~1.5e-12 on horse -> camel; the bound leaves room.
    assert np.abs(a - b).max() < 1e-10 * geo.bounding_box_diagonal(Vt)


def test_area_weighting_is_a_different_energy(rng):
    Vs, Fs, Vt, Ft, P = sphere_to_blob(rng)
    W = bend(Vs, 0.7)
    a = DeformationTransfer(Vs, Fs, Vt, Ft, P, weighting="uniform").transfer(W)
    b = DeformationTransfer(Vs, Fs, Vt, Ft, P, weighting="area").transfer(W)
    assert np.abs(a - b).max() > 1e-6  # not the same solution ...
    # ... but both paper and gradient forms agree with the same weights.
    c = DeformationTransfer(Vs, Fs, Vt, Ft, P, weighting="area", formulation="paper").transfer(W)
    assert np.abs(b - c).max() < 1e-10


def _reference_solve(Vs, Fs, Vt, Ft, P, W, face_weights=None):
    """An independent solve of eq. 9: per-pair dense blocks assembled in a Python loop, unknowns
    (vertices, fourth vertices), one translation fixed by least-norm (lsqr), then aligned; with
    ``face_weights`` each pair's rows scaled by the square root of its target face's weight."""
    n, m = Vt.shape[0], Ft.shape[0]
    rows, cols, vals = [], [], []
    rhs = []
    S = geo.deformation_gradients(Vs, W, Fs)
    for i, (s, t) in enumerate(P):
        a, b, c = Ft[t]
        Vj = np.c_[Vt[b] - Vt[a], Vt[c] - Vt[a], geo.fourth_vertices(Vt, Ft[t : t + 1])[0] - Vt[a]]
        Vinv = np.linalg.inv(Vj)
        # T = [x_b - x_a, x_c - x_a, x_4 - x_a] Vinv; T[:, l] = sum_k e_k Vinv[k, l]
        for l in range(3):
            r = 3 * i + l
            coef = {a: -Vinv[:, l].sum(), b: Vinv[0, l], c: Vinv[1, l], n + t: Vinv[2, l]}
            sw = 1.0 if face_weights is None else np.sqrt(face_weights[t])
            for col, v in coef.items():
                rows.append(r)
                cols.append(col)
                vals.append(sw * v)
            rhs.append(sw * S[s][:, l])
    A = sp.csr_matrix((vals, (rows, cols)), shape=(3 * len(P), n + m))
    C = np.array(rhs)
    X = np.stack(
        [spla.lsqr(A, C[:, k], atol=1e-15, btol=1e-15, iter_lim=100000)[0] for k in range(3)], axis=1
    )
    return X[:n]


def test_agrees_with_independent_reference_solve(rng):
    Vs, Fs = icosphere(1, (1.0, 0.8, 0.6))
    Vt, Ft = icosphere(1, (1.2, 0.7, 0.5))
    P = identity_pairs(Fs)
    W = bend(Vs, 0.5)
    ours = DeformationTransfer(Vs, Fs, Vt, Ft, P).transfer(W)
    ref = _reference_solve(Vs, Fs, Vt, Ft, P, W)
    assert geo.translation_free_errors(ours, ref).max() < 1e-8 * geo.bounding_box_diagonal(Vt)


def test_weights_agree_with_the_weighted_reference_solve_on_two_different_meshes(rng):
    """Weights matter only where the terms cannot all be met: on two different shapes the weighted
    transfer is the weighted least squares of eq. 9 (an independent solve), and differs from the
    unweighted one."""
    Vs, Fs = icosphere(1, (1.0, 0.8, 0.6))
    Vt, Ft = icosphere(1, (1.2, 0.7, 0.5))
    Vt = Vt + 0.03 * rng.normal(size=Vt.shape)
    P = identity_pairs(Fs)
    W = bend(Vs, 0.5)
    w_face = np.where(Vt[Ft].mean(axis=1)[:, 0] > 0, 25.0, 1.0)
    diag = geo.bounding_box_diagonal(Vt)
    ours = DeformationTransfer(Vs, Fs, Vt, Ft, P, weights=w_face).transfer(W)
    ref = _reference_solve(Vs, Fs, Vt, Ft, P, W, face_weights=w_face)
    assert geo.translation_free_errors(ours, ref).max() < 1e-8 * diag
    plain = DeformationTransfer(Vs, Fs, Vt, Ft, P).transfer(W)
    assert geo.translation_free_errors(ours, plain).max() > 1e-3 * diag  # the weights did something


def test_anchored_normal_matrix_is_spd(rng):
    Vs, Fs, Vt, Ft, P = sphere_to_blob(rng)
    for form in ("gradient", "paper"):
        dt = DeformationTransfer(Vs, Fs, Vt, Ft, P, formulation=form)
        K = dt.system.anchored().toarray()
        assert np.abs(K - K.T).max() < 1e-12 * np.abs(K).max()
        assert np.linalg.eigvalsh(K).min() > 0
        # Without the anchor it is singular: the translation is free.
        assert abs(np.linalg.eigvalsh(dt.system.K.toarray()).min()) < 1e-9 * np.abs(K).max()


def test_two_component_target_is_finite_and_placed(rng):
    """A head with a separate eye: each component follows its own matched source region."""
    Vh, Fh = icosphere(2)
    Ve, Fe = icosphere(1, (0.2, 0.2, 0.2))
    Ve = Ve + [0.0, 0.0, 1.5]
    Vt = np.r_[Vh, Ve]
    Ft = np.r_[Fh, Fe + Vh.shape[0]]
    Vs, Fs = Vt.copy(), Ft.copy()
    P = identity_pairs(Ft)
    dt = DeformationTransfer(Vs, Fs, Vt, Ft, P)
    assert dt.report.n_components == 2
    W = Vs.copy()
    W[Vh.shape[0] :] += [0.3, -0.2, 0.1]  # the source eye moves
    W[: Vh.shape[0]] = bend(Vh, 0.3)
    out = dt.transfer(W)
    assert np.isfinite(out).all()
    assert np.abs(out - W).max() < 1e-9


def test_unmatched_target_faces_are_filled(rng):
    V, F = icosphere(2)
    keep = np.arange(F.shape[0]) % 3 != 0  # a third of the target faces lose their pair
    P = identity_pairs(F)[keep]
    dt = DeformationTransfer(V, F, V, F, P)
    assert dt.report.n_filled_faces == int((~keep).sum())
    assert np.abs(dt.transfer(V) - V).max() < 1e-10
    with pytest.raises(InputError, match="lie on no matched triangle"):
        DeformationTransfer(V, F, V, F, identity_pairs(F)[:10], unmatched="none")


def test_degenerate_target_faces_left_out_and_output_finite():
    V, F = icosphere(2)
    V2 = V.copy()
    V2 = np.r_[V2, V2[F[0]].mean(0, keepdims=True)]  # a sliver: a new vertex on an existing triangle
    F2 = np.r_[F, [[F[0, 0], F[0, 1], V.shape[0]]]]
    V2[-1] = 0.5 * (V2[F[0, 0]] + V2[F[0, 1]])  # exactly on the edge: zero area
    P = identity_pairs(F)
    dt = DeformationTransfer(V, F, V2, F2, P)
    assert dt.report.n_degenerate_target == 1
    out = dt.transfer(bend(V, 0.4))
    assert np.isfinite(out).all()


def test_positional_constraints_met_and_factor_reused(rng):
    Vs, Fs, Vt, Ft, P = sphere_to_blob(rng)
    dt = DeformationTransfer(Vs, Fs, Vt, Ft, P)
    idx = np.array([0, 5, 17])
    poses = np.stack([bend(Vs, 0.2), bend(Vs, -0.2)])
    pos = Vt[idx] + rng.normal(scale=0.05, size=(2, 3, 3))
    out = dt.transfer(poses, constraints=(idx, pos))
    assert np.abs(out[:, idx] - pos).max() < 1e-14
    n_factors = len(dt._factors)
    dt.transfer(poses, constraints=(idx[::-1], pos[:, ::-1]))  # same set, other order
    assert len(dt._factors) == n_factors
    # The rest pose with the rest positions as constraints still gives the rest pose.
    assert np.abs(dt.transfer(Vs, constraints=(idx, Vt[idx])) - Vt).max() < 1e-10


@pytest.mark.parametrize("backend", available_backends())
def test_backends_agree(backend, rng):
    Vs, Fs, Vt, Ft, P = sphere_to_blob(rng)
    W = bend(Vs, 0.5)
    ref = DeformationTransfer(Vs, Fs, Vt, Ft, P, backend="scipy").transfer(W)
    dt = DeformationTransfer(Vs, Fs, Vt, Ft, P, backend=backend)
    assert dt.report.backend == backend
    assert np.abs(dt.transfer(W) - ref).max() < 1e-10


@pytest.mark.parametrize("backend", available_backends())
def test_every_backend_solves_spd_and_refuses_indefinite(backend, rng):
    n = 80
    A = sp.random(n, n, density=0.05, random_state=1)
    K = (A @ A.T + sp.identity(n)).tocsc()
    B = rng.normal(size=(n, 5))
    f = CholeskyFactor(K, backend)
    assert f.backend == backend
    for rhs in (B, B[:, 0], np.asfortranarray(B)):
        X = f.solve(rhs)
        assert X.shape == rhs.shape
        assert np.abs(K @ X - rhs).max() < 1e-12 * np.abs(rhs).max() * n
    f.refactor(2.0 * K)  # same pattern, new values
    assert np.abs(2.0 * (K @ f.solve(B)) - B).max() < 1e-12 * np.abs(B).max() * n
    K2 = (K + sp.eye(n, k=3) + sp.eye(n, k=-3) + 2.0 * sp.identity(n)).tocsc()  # another pattern
    f.refactor(K2)
    assert np.abs(K2 @ f.solve(B) - B).max() < 1e-12 * np.abs(B).max() * n
    with pytest.raises(NotPositiveDefiniteError):
        CholeskyFactor(sp.diags([1.0, -1.0, 2.0]).tocsc(), backend)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(formulation="nope"), "formulation should be one of"),
        (dict(weighting="nope"), "weighting should be one of"),
    ],
)
def test_bad_options(kwargs, match):
    V, F = tetrahedron()
    with pytest.raises(InputError, match=match):
        DeformationTransfer(V, F, V, F, identity_pairs(F), **kwargs)


def test_bad_inputs():
    V, F = tetrahedron()
    P = identity_pairs(F)
    with pytest.raises(InputError, match=r"pairs row 0 refers to target face 9"):
        DeformationTransfer(V, F, V, F, np.array([[0, 9]]))
    dt = DeformationTransfer(V, F, V, F, P)
    with pytest.raises(InputError, match=r"V_src_def should have shape \(4, 3\)"):
        dt.transfer(np.zeros((5, 3)))
    with pytest.raises(InputError, match="NaN or Inf"):
        dt.transfer(np.full((4, 3), np.nan))
    with pytest.raises(InputError, match="constraint index out of range"):
        dt.transfer(V, constraints=([7], [[0, 0, 0]]))
    with pytest.raises(InputError, match="duplicates"):
        dt.transfer(V, constraints=([1, 1], [[0, 0, 0], [0, 0, 0]]))
    with pytest.raises(InputError, match="constraint positions should have shape"):
        dt.transfer(V, constraints=([1], [[0, 0]]))


def test_chunked_batches_equal_one_batch(rng, monkeypatch):
    import deftransfer.transfer as tr

    Vs, Fs, Vt, Ft, P = sphere_to_blob(rng)
    poses = np.stack([bend(Vs, a) for a in np.linspace(-0.5, 0.5, 7)])
    dt = DeformationTransfer(Vs, Fs, Vt, Ft, P)
    whole = dt.transfer(poses)
    idx = np.array([3, 9])
    pos = Vt[idx] + rng.normal(scale=0.01, size=(7, 2, 3))
    whole_c = dt.transfer(poses, constraints=(idx, pos))
    monkeypatch.setattr(tr, "_CHUNK_BYTES", 24 * Vt.shape[0] * 2)  # two poses per chunk
    assert np.abs(dt.transfer(poses) - whole).max() < 1e-12  # chunks overlapped (a small system)
    assert np.abs(dt.transfer(poses, constraints=(idx, pos)) - whole_c).max() < 1e-12
    monkeypatch.setattr(tr, "_PIPELINE_MAX_UNKNOWNS", 0)  # chunks one after the other
    assert np.abs(dt.transfer(poses) - whole).max() < 1e-12
    assert np.abs(dt.transfer(poses, constraints=(idx, pos)) - whole_c).max() < 1e-12


def test_scatter_by_runs_equals_fancy_indexing(rng, monkeypatch):
    """The solution is scattered to the target's vertices by slice copies of contiguous runs, or, with
    many runs (many constrained vertices), by one indexed copy: the same result either way."""
    import deftransfer._kernels as kn

    Vs, Fs, Vt, Ft, P = sphere_to_blob(rng)
    poses = np.stack([bend(Vs, a) for a in (0.2, -0.3)])
    idx = np.arange(0, Vt.shape[0], 7)  # many constrained vertices: many runs
    pos = Vt[idx] + rng.normal(scale=0.01, size=(len(idx), 3))
    by_runs = DeformationTransfer(Vs, Fs, Vt, Ft, P)
    assert by_runs._factor_for(np.sort(idx)).runs is None  # more than _MAX_RUNS runs here
    assert by_runs._factor_for(np.zeros(0, np.int64)).runs.shape[0] == 1  # all but the anchor, vertex 0
    a = by_runs.transfer(poses, constraints=(idx, pos))
    b = by_runs.transfer(poses)
    monkeypatch.setattr(kn, "MAX_RUNS", 0)
    other = DeformationTransfer(Vs, Fs, Vt, Ft, P)
    assert other._factor_for(np.zeros(0, np.int64)).runs is None
    assert np.array_equal(other.transfer(poses, constraints=(idx, pos)), a)
    assert np.array_equal(other.transfer(poses), b)


def test_unmatched_set_depths_equal_the_whole_graph_search():
    """The depths of the unmatched sets, searched on the unmatched faces and their border only, equal
    a shortest-path search from every matched face over the whole face graph, bit for bit: on the
    camel with a deep region (a ball of faces) and scattered single faces left unmatched."""
    from scipy.sparse.csgraph import connected_components, dijkstra

    from deftransfer import datasets
    from deftransfer._assembly import _set_depths

    c = datasets.load_camel()
    V, F = c.V, c.F
    P = datasets.triangle_pairs_horse_camel()
    cen = V[F].mean(axis=1)
    drop = (np.linalg.norm(cen - cen[1000], axis=1) < 0.15 * geo.bounding_box_diagonal(V)) | (
        np.arange(F.shape[0]) % 997 == 0
    )
    P = P[~drop[P[:, 1]]]
    usable = np.ones(F.shape[0], bool)
    faces = np.flatnonzero(~np.isin(np.arange(F.shape[0]), P[:, 1]))
    got = _set_depths(V, F, faces, usable)
    adj = geo.face_adjacency(F, V.shape[0])
    w = np.linalg.norm(cen[adj[:, 0]] - cen[adj[:, 1]], axis=1) + 1e-300
    G = sp.csr_matrix((w, (adj[:, 0], adj[:, 1])), shape=(F.shape[0],) * 2)
    d = dijkstra(G, directed=False, indices=np.unique(P[:, 1]), min_only=True)[faces]
    _, lab = connected_components(G[faces][:, faces], directed=False)
    want = np.array([d[lab == lab[i]].max() - d[lab == lab[i]].min() for i in range(faces.size)])
    assert faces.size > 100 and want.max() > 0.1 * geo.bounding_box_diagonal(V)  # a region and gaps
    assert np.array_equal(got, want)


def test_free_rows_of_atw_built_only_when_a_gradient_is_replaced(rng):
    """AᵀW on the free rows (what a replaced source gradient changes the right-hand side by) is built
    on the first pose with a flagged face, equals ``AtW[free].tocsc()`` exactly, and the transfer
    is the same whether it was built before or during the batch."""
    Vs, Fs, Vt, Ft, P = sphere_to_blob(rng)
    clean = np.stack([bend(Vs, a) for a in (0.2, -0.3)])
    spiky = clean.copy()
    spiky[1, 5] += 5.0  # one vertex far out: its faces are flagged and replaced
    lazy = DeformationTransfer(Vs, Fs, Vt, Ft, P)
    f = lazy._factor_for(lazy._held)
    # With the compiled kernels the right-hand sides are on the factor's rows, and so is AᵀW.
    ordered = f.native is not None and f.native.perm is not None
    holder = f.native.AtW if ordered else f.AtW
    lazy.transfer(clean)
    assert lazy.last_replaced.sum() == 0 and holder._csc is None
    out = lazy.transfer(spiky)
    assert lazy.last_replaced[1] > 0 and holder._csc is not None
    rows = lazy.system.free[f.native.perm] if ordered else lazy.system.free
    want = lazy.system.AtW[rows].tocsc()
    got = holder()
    assert got.shape == want.shape
    for name in ("indptr", "indices", "data"):
        assert np.array_equal(getattr(got, name), getattr(want, name))
    eager = DeformationTransfer(Vs, Fs, Vt, Ft, P)
    ef = eager._factor_for(eager._held)
    (ef.native.AtW if ordered else ef.AtW)()
    assert np.array_equal(eager.transfer(spiky), out)


@pytest.mark.parametrize("two_parts", [False, True])
def test_placement_operators_are_the_plain_centroid_means(rng, two_parts):
    """``Mglob`` is the mean of the source centroids of all real pairs and ``Msrc`` that of each
    component's real pairs, built here by a plain loop over the pairs (one component: the two are
    the same operator)."""
    Vs, Fs, Vt, Ft, P = sphere_to_blob(rng)
    if two_parts:  # a second, disjoint copy of the target, paired like the first
        Vt, Ft = np.r_[Vt, Vt + 3.0], np.r_[Ft, Ft + Vt.shape[0]]
        P = np.r_[P, P + [0, Ft.shape[0] // 2]]
    dt = DeformationTransfer(Vs, Fs, Vt, Ft, P)
    pl, pairs, label = dt._layout.placement, dt.pairs, dt._label
    real = pairs[pairs[:, 0] < Fs.shape[0]]
    glob = np.zeros(Vs.shape[0])
    for s, _ in real:
        glob[Fs[s]] += 1.0 / (3 * len(real))
    assert np.allclose(pl.Mglob.toarray()[0], glob, rtol=0, atol=1e-15)
    assert np.allclose(pl.Mglob_rest[0], glob @ Vs, rtol=0, atol=1e-14)
    assert pl.Msrc.shape[0] == dt._n_comp == (2 if two_parts else 1)
    for c in range(dt._n_comp):
        mine = real[label[Ft[real[:, 1], 0]] == c]
        want = np.zeros(Vs.shape[0])
        for s, _ in mine:
            want[Fs[s]] += 1.0 / (3 * len(mine))
        assert np.allclose(pl.Msrc.toarray()[c], want, rtol=0, atol=1e-15)


@pytest.mark.parametrize("formulation", ["gradient", "paper"])
def test_fused_finish_equals_scatter_then_place(rng, monkeypatch, formulation):
    """On one component with no constraint, the scatter, placement shift and transposition in one
    pass give exactly what the separate steps give (the paper formulation's solution has rows
    that are no vertex)."""
    import deftransfer.transfer as tr

    Vs, Fs, Vt, Ft, P = sphere_to_blob(rng)
    poses = np.stack([bend(Vs, a) for a in np.linspace(-0.5, 0.5, 5)]) + [0.3, -0.2, 0.1]
    dt = DeformationTransfer(Vs, Fs, Vt, Ft, P, formulation=formulation)
    f = dt._factor_for(dt._held)
    assert dt._n_comp == 1 and f.runs is not None and dt._verts.size == Vt.shape[0]
    fused = dt.transfer(poses)
    monkeypatch.setattr(tr, "_FUSED_FINISH", False)
    assert np.array_equal(fused, dt.transfer(poses))
    assert np.isfinite(fused).all()
