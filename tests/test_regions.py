"""Unmatched regions, robust source gradients, weights and rest masks of the transfer."""

from __future__ import annotations

import numpy as np
import pytest

from _meshes import bend, icosphere
from deftransfer import datasets
from deftransfer import geometry as geo
from deftransfer._checks import InputError
from deftransfer.transfer import DeformationTransfer


def identity_pairs(F):
    return np.c_[np.arange(F.shape[0]), np.arange(F.shape[0])]


def capped_pairs(F, V, z0=0.2):
    """Identity pairs, without the faces of the cap above z = z0 (a large unmatched region)."""
    keep = V[F].mean(axis=1)[:, 2] <= z0
    return identity_pairs(F)[keep], ~keep


def vertex_normals(V, F):
    N = np.zeros_like(V)
    n = geo.cross_rows(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])
    for k in range(3):
        np.add.at(N, F[:, k], n)
    return N / np.linalg.norm(N, axis=1, keepdims=True)


# -- moving-part error -------------------------------------------------------------------------------
def test_moving_part_error_is_0_for_truth_1_for_rest_and_ignores_translation(rng):
    rest = rng.normal(size=(200, 3))
    truth = rest.copy()
    d = rng.normal(size=(50, 3))
    truth[:50] += 0.3 * d / np.linalg.norm(d, axis=1, keepdims=True)  # all well above 1 % of the diagonal
    assert geo.moving_part_error(truth, truth, rest) == 0.0
    assert abs(geo.moving_part_error(rest, truth, rest) - 1.0) < 1e-12
    half = rest + 0.5 * (truth - rest)
    assert abs(geo.moving_part_error(half + [3.0, -1.0, 2.0], truth, rest) - 0.5) < 1e-12
    both = geo.moving_part_error(np.stack([truth, rest]), np.stack([truth, truth]), rest)
    assert both.shape == (2,) and both[0] == 0.0 and abs(both[1] - 1.0) < 1e-12


# -- unmatched policy --------------------------------------------------------------------------------
def test_auto_holds_a_deep_region_at_rest_and_fills_small_gaps():
    V, F = icosphere(3)
    P, cap = capped_pairs(F, V)
    low = V[F[P[:, 1]]].mean(axis=1)[:, 2] < -0.2
    gaps = (np.arange(P.shape[0]) % 7 == 3) & low  # lone missing faces, away from the cap
    P = P[~gaps]
    X = bend(V, 0.5)
    auto = DeformationTransfer(V, F, V, F, P)
    fill = DeformationTransfer(V, F, V, F, P, unmatched="fill")
    assert auto.report.n_identity_faces == int(cap.sum())  # the cap is a region ...
    assert auto.report.n_filled_faces == int(gaps.sum())  # ... the lone faces are gaps
    assert fill.report.n_identity_faces == 0
    held = auto._held
    assert held.size > 0
    assert np.all(cap[np.isin(F, held).any(axis=1)])  # held vertices lie inside the cap
    Y = auto.transfer(X)
    assert np.abs(Y[held] - V[held]).max() == 0.0  # exactly at rest
    assert np.abs(fill.transfer(X)[held] - V[held]).max() > 1e-2
    # The rest pose still returns the rest pose under every policy.
    for dt in (auto, fill, DeformationTransfer(V, F, V, F, P, unmatched="identity")):
        assert np.abs(dt.transfer(V) - V).max() < 1e-10


def test_unmatched_identity_holds_every_unmatched_face():
    V, F = icosphere(2)
    P = identity_pairs(F)[np.arange(F.shape[0]) % 3 != 0]
    dt = DeformationTransfer(V, F, V, F, P, unmatched="identity")
    assert dt.report.n_identity_faces == F.shape[0] - P.shape[0] and dt.report.n_filled_faces == 0


def test_camel_has_no_region_with_the_bundled_pairs():
    h, c = datasets.load_horse(), datasets.load_camel()
    dt = DeformationTransfer(h.V, h.F, c.V, c.F, datasets.triangle_pairs_horse_camel())
    assert dt.report.n_identity_faces == 0 and dt.report.n_held_vertices == 0


# -- robust source gradients -------------------------------------------------------------------------
@pytest.mark.slow
def test_robust_replaces_nothing_on_the_clean_horse_poses_and_gallop():
    h, c = datasets.load_horse(), datasets.load_camel()
    P = datasets.triangle_pairs_horse_camel()
    dt = DeformationTransfer(h.V, h.F, c.V, c.F, P)
    plain = DeformationTransfer(h.V, h.F, c.V, c.F, P, robust=False)
    for X in (np.array(h.poses), np.array(h.gallop)):
        Y = dt.transfer(X)
        assert dt.last_replaced.shape == (X.shape[0],) and not dt.last_replaced.any()
        assert np.array_equal(Y, plain.transfer(X))  # nothing replaced: the same right-hand side


@pytest.mark.slow
def test_a_spiky_horse_pose_gives_the_clean_camel():
    h, c = datasets.load_horse(), datasets.load_camel()
    P = datasets.triangle_pairs_horse_camel()
    X = np.array(h.poses[0])
    diag = geo.bounding_box_diagonal(c.V)
    spiky = X.copy()
    idx = np.array([100, 2000, 6000])  # three vertices pushed far out along the normal
    spiky[idx] += 0.5 * geo.bounding_box_diagonal(X) * vertex_normals(X, h.F)[idx]
    dt = DeformationTransfer(h.V, h.F, c.V, c.F, P)
    clean = dt.transfer(X)
    assert dt.last_replaced[0] == 0
    fixed = dt.transfer(spiky)
    assert dt.last_replaced[0] > 0
    off = np.linalg.norm(fixed - clean, axis=1) / diag
    raw = np.linalg.norm(
        DeformationTransfer(h.V, h.F, c.V, c.F, P, robust=False).transfer(spiky) - clean, axis=1
    )
    assert raw.max() / diag > 0.1  # without the check the spikes come through
    assert off.max() < 5e-3  # with it: the clean camel, at the spike as well as away from it
    assert np.sqrt(np.mean(off**2)) < 5e-4


def _spiked(X, F, rng, k=8, amount=0.10, along_normal=True):
    """X with k random vertices pushed out by ``amount`` of the diagonal (along ± the normal, or in a
    random direction): a captured pose's spikes."""
    idx = rng.choice(len(X), k, replace=False)
    d = (
        vertex_normals(X, F)[idx] * rng.choice([-1.0, 1.0], size=(k, 1))
        if along_normal
        else rng.normal(size=(k, 3))
    )
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    out = X.copy()
    out[idx] += amount * geo.bounding_box_diagonal(X) * d
    return out, idx


@pytest.mark.slow
@pytest.mark.parametrize("along_normal", [True, False])
def test_spiked_horse_poses_give_the_clean_poses_camels(along_normal):
    """Eight vertices of each of horse-01..10 pushed out by a tenth of the diagonal: the camels are
    the clean poses' (to 1 % of the diagonal everywhere; 0.1 % apart from a spike in a region the
    clean pose stretches sixfold) and as close to the paper's camels."""
    h, c = datasets.load_horse(), datasets.load_camel()
    dt = DeformationTransfer(h.V, h.F, c.V, c.F, datasets.triangle_pairs_horse_camel())
    rng = np.random.default_rng(11 + along_normal)
    X = np.stack([_spiked(x, h.F, rng, along_normal=along_normal)[0] for x in h.poses])
    clean = dt.transfer(np.array(h.poses))
    assert not dt.last_replaced.any()
    Y = dt.transfer(X)
    assert dt.last_replaced.min() >= 8
    off = np.linalg.norm(Y - clean, axis=2) / geo.bounding_box_diagonal(c.V)
    assert off.max() < 1e-2 and np.median(off.max(axis=1)) < 1e-3
    _, mx_clean = geo.pose_errors(clean, c.poses)
    _, mx = geo.pose_errors(Y, c.poses)
    assert mx.mean() <= mx_clean.mean() + 1e-3


def test_spike_test_row_sums_are_those_of_add_at_bit_for_bit():
    """The Laplacian's neighbour sums by ``np.bincount`` add the same entries in the same order as
    ``np.add.at``, so the spike test's growth does not move by a bit (any grouping of the rows,
    magnitudes over ten decades)."""
    from deftransfer import _robust as rb

    rng = np.random.default_rng(11)
    for trial in range(40):
        k, n = int(rng.integers(1, 200)), int(rng.integers(0, 2000))
        rows = rng.integers(0, k, n)
        if trial % 2:
            rows.sort()  # grouped, as _gather gives them
        vals = rng.normal(size=(n, 3)) * 10.0 ** rng.integers(-5, 5, (n, 1))
        ref = np.zeros((k, 3))
        np.add.at(ref, rows, vals)
        assert np.array_equal(rb._row_sums(rows, vals, k), ref)


def test_spike_test_sees_a_lone_vertex_whatever_the_pose_s_rigid_motion_and_scale():
    from deftransfer import _robust as rb
    from deftransfer.transfer import _stacked

    V, F = icosphere(3)
    X = bend(V, 0.4)
    X[17] += 1.0 * (X[17] - X.mean(axis=0))  # one vertex thrown out of the surface
    tables = rb.spike_tables(V, F)
    p = rb.RobustParams()
    ring = np.flatnonzero((F == 17).any(axis=1))
    rng = np.random.default_rng(3)
    Q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    for Y, s in ((X, 1.0), (2.5 * X @ Q.T + 4.0, 2.5), (bend(V, 0.4), 1.0)):
        XE = _stacked(Y[None], F, np.array(F, np.int64), None)
        tt = np.zeros(F.shape[0], np.int64)
        t, v = rb.spike_vertices(XE, tt, np.arange(F.shape[0]), F, tables, p, np.array([s]))
        if Y is X or s != 1.0:
            assert 17 in v  # the lone vertex (and perhaps neighbours it drags along) is suspect
            G = rb._Grad(XE, 0, len(V), F, geo.inverse_frames(V, F), s)
            faces, S, keep = rb.spike_repairs(G, rb.ring_neighbours(F, len(V)), v, p, tables)
            assert np.array_equal(faces, ring) and keep.all()  # only the spike is repaired, and kept
            if s == 1.0:  # repaired: the gradients the bend gives there, to 5 % (the sphere is coarse)
                clean = geo.deformation_gradients(V, bend(V, 0.4), F)[faces]
                assert np.abs(S - clean).max() < 0.05 * np.abs(clean).max()
        else:
            assert v.size == 0  # the clean bent sphere has no spike


# -- weights and masks -------------------------------------------------------------------------------
def test_all_ones_weights_equal_the_unweighted_transfer():
    Vs, Fs = icosphere(2)
    X = bend(Vs, 0.4)
    P = identity_pairs(Fs)
    base = DeformationTransfer(Vs, Fs, Vs, Fs, P).transfer(X)
    for w in (np.ones(Fs.shape[0]), np.ones(Vs.shape[0])):
        Y = DeformationTransfer(Vs, Fs, Vs, Fs, P, weights=w).transfer(X)
        assert np.abs(Y - base).max() < 1e-12


def test_weights_change_the_balance_and_per_vertex_weights_average_onto_faces():
    """On two different shapes (where not every term can be met) weights change the result, and a
    per-vertex map is the per-face map of its triangles' means."""
    V, F = icosphere(2)
    Vt, _ = icosphere(2, (1.3, 0.7, 0.6))
    X = bend(V, 0.4)
    P = identity_pairs(F)
    w = np.where(Vt[:, 0] > 0, 10.0, 1.0)
    a = DeformationTransfer(V, F, Vt, F, P, weights=w).transfer(X)
    b = DeformationTransfer(V, F, Vt, F, P, weights=w[F].mean(axis=1)).transfer(X)
    assert np.abs(a - b).max() < 1e-12
    assert np.abs(a - DeformationTransfer(V, F, Vt, F, P).transfer(X)).max() > 1e-3


def test_rest_mask_displacement_is_exactly_zero():
    V, F = icosphere(3)
    P = identity_pairs(F)
    mask = np.flatnonzero(V[:, 0] > 0.5)
    dt = DeformationTransfer(V, F, V, F, P, rest_mask=mask)
    Y = dt.transfer(np.stack([bend(V, 0.4), bend(V, -0.3)]))
    assert np.abs(Y[:, mask] - V[mask]).max() == 0.0
    assert (
        np.abs(Y[:, ~np.isin(np.arange(V.shape[0]), mask)] - V[~np.isin(np.arange(V.shape[0]), mask)]).max()
        > 1e-2
    )


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"unmatched": "nearest"}, "unmatched should be one of"),
        ({"region_depth": -1.0}, "region_depth should be"),
        ({"weights": np.ones(7)}, "regions.weights should have shape"),
        ({"weights": np.array(["zeros"])}, "weights should be a 1-D array or a file name"),
        ({"rest_mask": [0, 10**6]}, "regions.rest_mask: index 1000000 out of range"),
        ({"rest_mask": [[0, 1]]}, "rest_mask should be a 1-D array or a file name"),
        ({"rest_mask": [0.5, 1.0]}, "rest_mask should hold vertex indices"),
        ({"shape_weights": [1.0]}, "unknown option.*shape_weights.*Regions has"),
    ],
)
def test_bad_region_options_are_refused(kwargs, match):
    V, F = icosphere(1)
    with pytest.raises(InputError, match=match):
        DeformationTransfer(V, F, V, F, identity_pairs(F), **kwargs)


def test_zero_or_negative_weights_are_refused():
    V, F = icosphere(1)
    for w in (np.zeros(F.shape[0]), -np.ones(F.shape[0]), np.full(F.shape[0], np.nan)):
        with pytest.raises(InputError, match="finite and > 0"):
            DeformationTransfer(V, F, V, F, identity_pairs(F), weights=w)


def test_border_band_is_empty_on_the_horse_and_rings_a_cut_sphere():
    from deftransfer import _robust as rb

    h = datasets.load_horse()
    p = rb.RobustParams()
    assert rb.border_band(h.V, h.F, p).size == 0  # two small holes: no long loop
    V, F = icosphere(3)
    open_ = V[F].mean(axis=1)[:, 2] < 0.3  # a cap cut off: one long loop
    Fo = F[open_]
    band = rb.border_band(V, Fo, p)
    cut = _boundary_vertices(Fo)
    assert np.array_equal(band, _faces_near(Fo, cut, p.rings - 1))
    assert 0.2 < band.size / Fo.shape[0] < 0.35  # three rows of faces of 960, not the whole mesh
    c = V[Fo].mean(axis=1)
    Fh = np.delete(Fo, np.argmin(np.linalg.norm(c - [0, 0, -1], axis=1)), axis=0)  # and a small hole
    assert np.array_equal(rb.border_band(V, Fh, p), _faces_near(Fh, cut, p.rings - 1))  # not around it


def _boundary_vertices(F) -> set[int]:
    """Vertices of the edges on one face only, counted in plain Python."""
    from collections import Counter

    edges = Counter(tuple(sorted((int(f[k]), int(f[(k + 1) % 3])))) for f in F for k in range(3))
    return {v for e, c in edges.items() if c == 1 for v in e}


def _faces_near(F, start: set[int], hops: int) -> np.ndarray:
    """Faces (sorted) with a vertex at most ``hops`` edges from a vertex of ``start``, by a
    breadth-first search in plain Python: the band's definition, computed apart from the vectorized
    one."""
    from collections import defaultdict, deque

    nbrs = defaultdict(set)
    for f in F:
        for k in range(3):
            a, b = int(f[k]), int(f[(k + 1) % 3])
            nbrs[a].add(b)
            nbrs[b].add(a)
    dist = dict.fromkeys(start, 0)
    todo = deque(dist)
    while todo:
        v = todo.popleft()
        for w in nbrs[v]:
            if w not in dist:
                dist[w] = dist[v] + 1
                todo.append(w)
    return np.array([i for i, f in enumerate(F) if min(dist.get(int(v), hops + 1) for v in f) <= hops])


def test_border_patch_takes_the_identity_and_inner_patches_do_not():
    from deftransfer import _robust as rb

    V, F = icosphere(3)
    Fo = F[V[F].mean(axis=1)[:, 2] < 0.3]
    p = rb.RobustParams()
    band = rb.border_band(V, Fo, p)
    adj = geo.face_adjacency(Fo, V.shape[0])
    S = np.tile(np.eye(3), (Fo.shape[0], 1, 1))
    c = V[Fo].mean(axis=1)
    strip = np.flatnonzero(
        (np.abs(c[:, 1]) < 0.15) & (c[:, 0] > 0) & (c[:, 2] > -0.2)
    )  # from the cut inwards
    deep = np.flatnonzero(np.linalg.norm(c - [0, 0, -1], axis=1) < 0.2)  # far from the cut
    S[strip] = np.diag([5.0, 1.0, 1.0])
    S[deep] = np.diag([5.0, 1.0, 1.0])
    got = rb.border_patches(S, adj, band, p)
    assert np.intersect1d(strip, band).size > 0
    assert set(strip) <= set(got) and not set(deep) & set(got)


def test_hold_regions_off_keeps_the_region_terms_only():
    V, F = icosphere(3)
    P, cap = capped_pairs(F, V)
    on = DeformationTransfer(V, F, V, F, P)
    off = DeformationTransfer(V, F, V, F, P, hold_regions=False)
    assert off.report.n_held_vertices == 0 and off.report.n_identity_faces == on.report.n_identity_faces
    Y = off.transfer(bend(V, 0.5))
    assert np.abs(Y[on._held] - V[on._held]).max() > 0.0  # the region follows its border a little


@pytest.mark.slow
def test_robust_check_ignores_the_overall_scale_of_a_pose():
    h, c = datasets.load_horse(), datasets.load_camel()
    dt = DeformationTransfer(h.V, h.F, c.V, c.F, datasets.triangle_pairs_horse_camel())
    X = np.array(h.poses[:2])
    Y = dt.transfer(X)
    for s in (1e3, 1e-3):
        Ys = dt.transfer(s * X)
        assert not dt.last_replaced.any()
        err = geo.translation_free_errors(Ys, s * Y)  # the placement follows the target's rest pose
        assert err.max() <= 1e-9 * s * geo.bounding_box_diagonal(c.V)


def test_stabilize_removes_the_source_rigid_motion(rng):
    from _meshes import random_rotation

    V, F = icosphere(2)
    P = identity_pairs(F)
    moved = bend(V, 0.3) @ random_rotation(rng).T + [1.0, -2.0, 0.5]
    plain = DeformationTransfer(V, F, V, F, P).transfer(bend(V, 0.3))
    for how in ("all", np.arange(0, V.shape[0], 3)):
        dt = DeformationTransfer(V, F, V, F, P, stabilize=how)
        assert np.abs(dt.transfer(V @ random_rotation(rng).T + 3.0) - V).max() < 1e-10  # rigid: undone
        got = geo.translation_free_errors(dt.transfer(moved), dt.transfer(bend(V, 0.3)))
        assert got.max() < 1e-10  # the same pose, moved rigidly, gives the same result
    assert geo.translation_free_errors(plain, bend(V, 0.3)).max() < 1e-10
    for bad, match in (("some", "stabilize is a file .*read_regions"), ([0, 1], "at least 3 vertices")):
        with pytest.raises(InputError, match=match):
            DeformationTransfer(V, F, V, F, P, stabilize=bad)


def _procrustes_residual(Y, V):
    """RMS distance of Y (n, 3) from the best rigid motion of V (Kabsch), ÷ the size of V."""
    cy, cv = Y.mean(axis=0), V.mean(axis=0)
    U, _, Wt = np.linalg.svd((V - cv).T @ (Y - cy))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Wt))])
    fit = (V - cv) @ (U @ D @ Wt) + cy
    return np.sqrt(np.mean(np.sum((fit - Y) ** 2, axis=1))) / geo.bounding_box_diagonal(V)


def test_rigid_part_moves_rigidly():
    V, F = icosphere(3)
    P = identity_pairs(F)
    part = np.flatnonzero(V[:, 0] > 0.4)
    X = bend(V, 0.6)
    free = DeformationTransfer(V, F, V, F, P).transfer(X)
    dt = DeformationTransfer(V, F, V, F, P, rigid_masks=[part])
    Y = dt.transfer(np.stack([X, bend(V, -0.4)]))
    assert _procrustes_residual(free[part], V[part]) > 1e-2  # the bend deforms it without the mask
    for y in Y:
        assert _procrustes_residual(y[part], V[part]) < 2e-5  # with it: rigid (3e-6 measured, weight 1e4)
    assert np.abs(dt.transfer(V) - V).max() < 1e-10  # the rest pose stays the rest pose
    with pytest.raises(InputError, match=r"rigid_masks\[0\]: no target triangle"):
        DeformationTransfer(V, F, V, F, P, rigid_masks=[[0]])
