"""Automatic markers: alignment, extremities and proposals are invariant to how the meshes are placed,
and a mesh proposed against itself (or a moved copy) pairs each vertex with itself or a neighbour."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest

from _meshes import crop, icosphere, random_rotation
from deftransfer import datasets
from deftransfer import geometry as geo
from deftransfer.alignment import edge_graph
from deftransfer.errors import InputError
from deftransfer.landmarks import (
    FeaturePoints,
    _branch_fractions,
    _branch_points,
    _geodesic_discrepancy,
    _knot_map,
    _nearest_tips,
    _path_point,
    _proportional_proposal,
    _spanning_tips,
    _tip_distances,
    _tree_discrepancy,
    _whole_proposal,
    align_meshes,
    correspond_auto,
    feature_points,
    match_features,
    propose_markers,
    surface_heights,
    surface_landmarks,
)

SCRIPTS = Path(__file__).resolve().parents[1] / "scripts"
from _data import SHARED_DATA as DATA  # noqa: E402

#: Spike directions and lengths of the test shape: different lengths, so that no symmetry remains.
_DIRS = np.array([[1.0, 0, 0], [-0.3, 1, 0.1], [0.2, -0.5, 1], [-0.6, -0.7, -0.4], [0.4, 0.3, -1]])
_LEN = np.array([2.0, 1.6, 1.3, 1.8, 1.1])


def spiky(level: int = 3):
    """An icosphere with five spikes of different lengths; returns V, F and the spike-tip vertices."""
    V, F = icosphere(level, radii=(1.0, 1.0, 1.0))
    D = _DIRS / np.linalg.norm(_DIRS, axis=1, keepdims=True)
    c = V @ D.T  # (n, 5) cosines
    r = 1.0 + np.sum(_LEN * np.clip(c, 0, None) ** 12, axis=1)
    tips = np.argmax(c, axis=0)
    return V * r[:, None], F, tips


def _moved(V, rng, scale=1.0):
    return scale * V @ random_rotation(rng).T + rng.normal(size=3)


def _neighbours(F, n):
    """Vertex adjacency as a set of frozensets of vertex pairs, plus the identity."""
    E = np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]])
    return {frozenset(e) for e in E.tolist()} | {frozenset((i,)) for i in range(n)}


def _match_share(A, B, V_src, V_tgt, tol):
    """Share of pairs of A with a pair in B whose source and target vertices are both within ``tol``
    (÷ each mesh's diagonal) of A's."""
    ds, dt = geo.bounding_box_diagonal(V_src), geo.bounding_box_diagonal(V_tgt)
    S = np.linalg.norm(V_src[A[:, 0]][:, None] - V_src[B[:, 0]][None], axis=2) / ds
    T = np.linalg.norm(V_tgt[A[:, 1]][:, None] - V_tgt[B[:, 1]][None], axis=2) / dt
    return float(np.mean(np.any((S <= tol) & (T <= tol), axis=1)))


def test_feature_points_are_the_spike_tips():
    V, F, tips = spiky()
    fp = feature_points(V, F)
    # Every spike tip has an extremity within two rings' distance (spikes are several rings wide).
    d = np.linalg.norm(V[fp.vertices][:, None] - V[tips][None], axis=2)
    assert fp.vertices.size == tips.size
    assert np.all(d.min(axis=0) < 0.15)
    assert np.all(np.diff(fp.agd) <= 0)
    assert np.allclose(fp.geodesic, fp.geodesic.T) and np.all(np.diag(fp.geodesic) == 0)


def test_feature_points_invariant_to_similarity_and_face_order(rng):
    V, F, _ = spiky()
    fp = feature_points(V, F)
    fp2 = feature_points(_moved(V, rng, 3.7), F[rng.permutation(len(F))][:, [1, 2, 0]])
    assert np.array_equal(fp.vertices, fp2.vertices)
    assert np.allclose(fp.agd, fp2.agd, rtol=1e-9) and np.allclose(fp.geodesic, fp2.geodesic, rtol=1e-9)


def test_align_recovers_a_similarity(rng):
    V, F, _ = spiky()
    R = random_rotation(rng)
    Vt = 2.5 * V @ R.T + np.array([1.0, -2.0, 0.5])
    al = align_meshes(V, F, Vt, F)
    assert np.allclose(al.similarity.R, R, atol=1e-6)
    assert al.similarity.s == pytest.approx(2.5, rel=1e-6)
    assert np.allclose(al.similarity.t, [1.0, -2.0, 0.5], atol=1e-6)
    assert al.residual < 1e-8 and al.ambiguity < 1e-3


def test_up_hint_restricts_the_alignment(rng):
    V, F, _ = spiky()
    R = random_rotation(rng)
    al = align_meshes(V, F, V @ R.T, F, up=[0, 1, 0])  # the shapes' true motion turns y away
    ang = np.degrees(np.arccos(np.clip(np.array([0, 1, 0]) @ al.similarity.R @ np.array([0, 1, 0]), -1, 1)))
    assert ang <= 45.0 + 1e-9


def test_bad_hint_names_the_argument():
    V, F, _ = spiky(2)
    with pytest.raises(InputError, match="up should be a non-zero 3-vector"):
        align_meshes(V, F, V, F, up=[0, 0, 0])
    with pytest.raises(InputError, match="forward should be a non-zero 3-vector"):
        propose_markers(V, F, V, F, forward=[1, 2])


def test_self_proposal_pairs_neighbours(rng):
    V, F, _ = spiky()
    for Vt in (V, _moved(V, rng)):
        p = propose_markers(V, F, Vt, F)
        nb = _neighbours(F, len(V))
        assert p.reliable, p.reason
        assert len(p.markers) >= 5
        assert all(frozenset(m) in nb for m in p.markers.tolist())
        assert np.all((p.confidence >= 0) & (p.confidence <= 1))


def test_ellipsoid_is_ambiguous_until_hinted(sphere):
    """An ellipsoid matches itself under four rotations: flagged, and resolved by two axis hints."""
    V, F = sphere
    p = propose_markers(V, F, V, F)
    assert not p.reliable and "ambiguous" in p.reason and p.alignment.ambiguity > 0.8
    with pytest.raises(InputError, match="automatic markers are unreliable: the alignment is ambiguous"):
        correspond_auto(V, F, V, F)
    q = propose_markers(V, F, V, F, up=(0, 1, 0), forward=(0, 0, 1))
    assert q.reliable, q.reason
    assert np.array_equal(q.markers[:, 0], q.markers[:, 1])


def test_inputs_not_modified(rng):
    V, F, _ = spiky(2)
    Vt = _moved(V, rng)
    copies = [a.copy() for a in (V, F, Vt)]
    propose_markers(V, F, Vt, F)
    assert all(np.array_equal(a, b) for a, b in zip((V, F, Vt), copies))


@pytest.fixture(scope="module")
def horse_camel():
    h, c = datasets.load_horse(), datasets.load_camel()
    return h.V, h.F, c.V, c.F, propose_markers(h.V, h.F, c.V, c.F)


@pytest.mark.slow
def test_horse_self_proposal_pairs_neighbours():
    h = datasets.load_horse()
    rng = np.random.default_rng(7)
    nb = _neighbours(h.F, len(h.V))
    for Vt in (h.V, _moved(h.V, rng)):
        p = propose_markers(h.V, h.F, Vt, h.F)
        assert p.reliable, p.reason
        assert np.mean([frozenset(m) in nb for m in p.markers.tolist()]) == 1.0


@pytest.mark.slow
@pytest.mark.parametrize("which", ["source", "target"])
def test_horse_camel_invariant_to_similarity(horse_camel, which):
    """Rotating, translating and scaling either mesh moves no proposed pair by more than 1% of a
    diagonal (the FPS and ICP are deterministic; only rounding differs)."""
    Vs, Fs, Vt, Ft, p = horse_camel
    rng = np.random.default_rng(3 if which == "source" else 4)
    if which == "source":
        q = propose_markers(_moved(Vs, rng, 0.37), Fs, Vt, Ft)
    else:
        q = propose_markers(Vs, Fs, _moved(Vt, rng, 5.2), Ft)
    assert q.reliable == p.reliable
    assert abs(len(q.markers) - len(p.markers)) <= 0.1 * len(p.markers)
    assert _match_share(p.markers, q.markers, Vs, Vt, 0.01) >= 0.9
    assert _match_share(q.markers, p.markers, Vs, Vt, 0.01) >= 0.9


@pytest.mark.slow
def test_horse_camel_invariant_to_face_order(horse_camel):
    Vs, Fs, Vt, Ft, p = horse_camel
    rng = np.random.default_rng(5)
    q = propose_markers(Vs, Fs[rng.permutation(len(Fs))], Vt, Ft[rng.permutation(len(Ft))][:, [2, 0, 1]])
    assert _match_share(p.markers, q.markers, Vs, Vt, 0.01) >= 0.9
    assert _match_share(q.markers, p.markers, Vs, Vt, 0.01) >= 0.9


def test_match_features_follows_a_permutation(rng):
    """Matching does not depend on the order of the target's extremities."""
    V, F, _ = spiky()
    fp = feature_points(V, F)
    perm = rng.permutation(len(fp.vertices))
    fq = FeaturePoints(fp.vertices[perm], fp.agd[perm], fp.geodesic[np.ix_(perm, perm)])
    X = V[fp.vertices]
    i, j, c = match_features(fp, fq, X, X[perm], 1.0)
    assert np.array_equal(fq.vertices[j], fp.vertices[i]) and len(i) == len(fp.vertices)
    assert np.allclose(c, 1.0)  # identical meshes: every check agrees exactly


def test_path_point_walks_the_shortest_path():
    """On a straight strip of unit edges the point at fraction f of the path 0 → 10 is vertex 10 f."""
    V, F = _strip()
    _, pred = _tip_distances(edge_graph(V, F), np.array([0]))
    assert [_path_point(V, pred[0], 0, 10, f) for f in (0.0, 0.3, 0.5, 1.0)] == [0, 3, 5, 10]


def test_geodesic_discrepancy_is_zero_for_the_same_distances(rng):
    D = rng.uniform(0.1, 2.0, size=(4, 30))
    u = rng.permutation(30)[:10]
    assert np.allclose(_geodesic_discrepancy(D, D, u, u), 0.0)
    assert np.all(_geodesic_discrepancy(D, 1.5 * D, u, u) > 0.3)


def test_stats_is_json_ready():
    V, F, _ = spiky(2)
    s = propose_markers(V, F, V, F).stats()
    assert json.loads(json.dumps(s)) == s and s["n_markers"] >= 5


def test_force_runs_the_correspondence_anyway(sphere):
    V, F = sphere
    auto = correspond_auto(V, F, V, F, force=True)
    assert not auto.proposal.reliable and auto.pairs.shape[1] == 2 and len(auto.pairs) > 0


def _strip():
    """A flat strip of 10 × 1 unit squares: two extremities, its two ends."""
    x = np.arange(11.0)
    V = np.r_[np.c_[x, np.zeros(11), np.zeros(11)], np.c_[x, np.ones(11), np.zeros(11)]]
    F = np.array([[i, i + 1, 11 + i] for i in range(10)] + [[i + 1, 12 + i, 11 + i] for i in range(10)])
    return V, F


def _tee(left: float = 1.0):
    """A flat T of unit squares: a bar x ∈ [0, 20], y ∈ [0, 1], and a stem x ∈ [8, 9] up to y = 6; the
    bar left of the stem (x < 8) scaled along x by ``left``. Returns V, F and the vertex of each
    integer (x, y) of the unscaled T (the same on every scaled copy)."""
    ids, V, F = {}, [], []

    def vid(x, y):
        if (x, y) not in ids:
            ids[(x, y)] = len(V)
            V.append((left * min(x, 8) + max(x - 8, 0), y, 0.0))
        return ids[(x, y)]

    for x, y in [(i, 0) for i in range(20)] + [(8, j) for j in range(1, 6)]:
        a, b, c, d = vid(x, y), vid(x + 1, y), vid(x + 1, y + 1), vid(x, y + 1)
        F += [(a, b, c), (a, c, d)]
    return np.array(V), np.array(F), ids


def test_branch_points_follow_a_part_scaled_on_its_own():
    """The bar's left arm halved (8 → 4 long): the stem branches off the path from end to end at
    8/20 of it on the source and 4/16 on the target, and path points placed piece by piece between
    the branch points land on the same places of the T (within one edge), while equal fractions of
    the whole path do not (up to 3 edges off)."""
    Vs, F, ids = _tee()
    Vt, _, _ = _tee(0.5)
    tips = np.array([ids[(0, 0)], ids[(20, 0)], ids[(8, 6)]])
    Ds, ps = _tip_distances(edge_graph(Vs, F), tips)
    Dt, pt = _tip_distances(edge_graph(Vt, F), tips)
    x, y = _knot_map(_branch_points(Ds[:, tips], 0, 1), _branch_points(Dt[:, tips], 0, 1))
    # within one edge of the path (the stem is one edge wide, the edge graph's diagonals cut corners)
    np.testing.assert_allclose(x, [0.0, 0.4, 1.0], atol=1 / 20)
    np.testing.assert_allclose(y, [0.0, 0.25, 1.0], atol=1 / 16)
    fs, ft = _branch_fractions(x, y, (0.25, 0.5, 0.75))
    assert len(fs) == 7
    here = [Vs[_path_point(Vs, ps[0], tips[0], tips[1], f), 0] for f in fs]
    there = [Vs[_path_point(Vt, pt[0], tips[0], tips[1], f), 0] for f in ft]
    naive = [Vs[_path_point(Vt, pt[0], tips[0], tips[1], f), 0] for f in fs]
    assert np.abs(np.subtract(here, there)).max() <= 1.0
    assert np.abs(np.subtract(here, naive)).max() >= 2.0


def _tree_metric(attach, limbs):
    """Distances between the tips of limbs of lengths ``limbs`` hung on a straight trunk at ``attach``."""
    return limbs[:, None] + limbs[None, :] + np.abs(attach[:, None] - attach[None, :]) - 2 * np.diag(limbs)


def test_tree_discrepancy_absorbs_limbs_scaled_on_their_own():
    """Tips on a tree (limbs on a trunk): the trunk scaled by 0.4 and each limb by its own factor
    (0.3-2) leaves the tree discrepancy at zero, where comparing the distances ÷ their mean (the
    rigid proposal's check) sees 20 % and more. Two tips hung at opposite ends of the trunk swapped
    (limbs unscaled) are still seen, though more weakly than by the common scale."""
    rng = np.random.default_rng(5)
    attach, limbs = np.array([0.0, 0.1, 0.5, 0.9, 1.0, 0.45, 0.2]), rng.uniform(0.3, 0.6, 7)
    gs = _tree_metric(attach, limbs)
    gt = _tree_metric(0.4 * attach, rng.uniform(0.3, 2.0, 7) * limbs)
    np.testing.assert_allclose(_tree_discrepancy(gs, gt), 0.0, atol=1e-9)
    off = ~np.eye(7, dtype=bool)
    a, b = gs / gs[off].mean(), gt / gt[off].mean()
    common = np.nanmedian(np.where(off, np.abs(a - b) / (0.5 * (a + b) + 1e-12), np.nan), axis=1)
    assert common.max() > 0.2
    swap = np.arange(7)
    swap[[0, 3]] = [3, 0]
    gt = _tree_metric(0.4 * attach, limbs)[np.ix_(swap, swap)]
    tree = _tree_discrepancy(gs, gt)[[0, 3]]
    a, b = gs / gs[off].mean(), gt / gt[off].mean()
    common = np.nanmedian(np.where(off, np.abs(a - b) / (0.5 * (a + b) + 1e-12), np.nan), axis=1)[[0, 3]]
    assert tree.min() > 0.03 and np.all(tree < common)


def test_spanning_tips_link_clusters_that_nearest_neighbours_leave_apart():
    """Two clusters of three tips on a line, 10 apart: each tip's 2 nearest lie in its own cluster,
    the spanning tree has K − 1 = 5 edges, links the clusters once, through their closest tips, and
    is the same with either mesh's distances scaled."""
    x = np.array([0.0, 1.0, 2.0, 12.0, 13.0, 14.0])
    D = np.abs(x[:, None] - x[None, :])
    near = _nearest_tips(D, 2)
    assert not near[:3, 3:].any()
    T = _spanning_tips(D, 3.0 * D)
    assert T.sum() == 2 * 5 and np.array_equal(T, T.T)
    assert np.argwhere(T[:3, 3:]).tolist() == [[2, 0]]
    assert np.array_equal(_spanning_tips(D, D), T)


def _short_legged(V: np.ndarray, k: float) -> np.ndarray:
    """The horse with everything below its belly (45 % of the height) squashed vertically by k: a
    smooth-enough map, so that vertex i of the copy is vertex i of the horse."""
    W = np.array(V)
    y_b = V[:, 1].min() + 0.45 * np.ptp(V[:, 1])
    low = W[:, 1] < y_b
    W[low, 1] = y_b - k * (y_b - W[low, 1])
    return W


@pytest.mark.slow
def test_proportional_proposal_pairs_the_same_places_on_short_legs():
    """The horse onto itself with legs half and a third as long (vertex i ↔ vertex i): the
    proportion-aware proposal is reliable, its pairs join places on average within 1 % of the extent
    of their true partners, and no further than the rigid proposal's (measured: 0.0030 and 0.0043
    against 0.0044 and 0.0067, with about twice as many pairs)."""
    h = datasets.load_horse()
    V, F = np.array(h.V), np.array(h.F)
    for k in (0.5, 0.35):
        Vt = _short_legged(V, k)
        diag = geo.bounding_box_diagonal(Vt)
        al = align_meshes(V, F, Vt, F)
        feats = feature_points(V, F), feature_points(Vt, F)
        err = []
        for propose in (_proportional_proposal, _whole_proposal):
            p = propose(V, F, Vt, F, al, feats, (0.25, 0.5, 0.75), 0.3, 2)
            assert p.reliable, p.reason
            err.append(np.mean(np.linalg.norm(Vt[p.markers[:, 1]] - Vt[p.markers[:, 0]], axis=1)) / diag)
        assert err[0] < 0.01 and err[0] <= err[1]


@pytest.mark.slow
def test_the_kept_proposal_fits_closer_and_its_correspondence_is_reused():
    """Horse onto the short-legged horse: both proposals are reliable; the kept one's correspondence
    deforms the source at least as close onto the target as the other's (the note says which), and
    correspond_auto's triangle pairs are those of the paper's correspondence from the kept markers."""
    from deftransfer.correspondence import compute_correspondence
    from deftransfer.landmarks import _fit_distance

    h = datasets.load_horse()
    V, F = np.array(h.V), np.array(h.F)
    Vt = _short_legged(V, 0.5)
    auto = correspond_auto(V, F, Vt, F)
    p = auto.proposal
    assert p.reliable and p.note.startswith("of two reliable proposals")
    al = align_meshes(V, F, Vt, F)
    feats = feature_points(V, F), feature_points(Vt, F)
    others = [
        f(V, F, Vt, F, al, feats, (0.25, 0.5, 0.75), 0.3, 2)
        for f in (_whole_proposal, _proportional_proposal)
    ]
    d = [_fit_distance(V, F, Vt, F, q.markers)[0] for q in others]
    assert _fit_distance(V, F, Vt, F, p.markers)[0] == pytest.approx(min(d))
    ref = compute_correspondence(V, F, Vt, F, p.markers)
    assert np.array_equal(auto.pairs, ref.pairs)


@pytest.mark.slow
def test_the_workflow_reuses_the_proposals_correspondence():
    """``correspond --auto`` (correspond_meshes) takes the correspondence the proposal computed for
    its choice instead of solving again; its pairs are the paper's correspondence of the proposed
    markers solved anew. With other parameters it solves again, from the same markers."""
    from deftransfer.correspondence import CorrespondenceParams, compute_correspondence
    from deftransfer.options import CorrespondOptions
    from deftransfer.workflows import correspond_meshes

    h = datasets.load_horse()
    V, F = np.array(h.V), np.array(h.F)
    meshes = (V, F, _short_legged(V, 0.5), F)
    lines = []
    c = correspond_meshes(meshes, CorrespondOptions(auto=True), log=lines.append)
    assert any(line.startswith("correspondence: the one the proposal computed") for line in lines)
    M = np.array(c.stats["proposal"]["markers"], dtype=np.int64)
    assert np.array_equal(c.pairs, compute_correspondence(*meshes, M).pairs)
    params, lines = CorrespondenceParams(resolves=1), []
    c1 = correspond_meshes(meshes, CorrespondOptions(auto=True), params=params, log=lines.append)
    assert not any(line.startswith("correspondence: the one the proposal") for line in lines)
    assert np.array_equal(c1.pairs, compute_correspondence(*meshes, M, params).pairs)


def test_too_few_extremities_is_unreliable_and_cannot_be_forced():
    V, F = _strip()
    p = propose_markers(V, F, V, F)
    assert not p.reliable and p.reason.startswith("only 2 extremities matched (at least 3 needed)")
    assert len(p.markers) == 2
    with pytest.raises(InputError, match="only 2 pairs, the correspondence needs 3"):
        correspond_auto(V, F, V, F, force=True)


def _script(name):
    """Import scripts/validation/NAME.py (its figure is run by tests/test_scripts.py)."""
    spec = importlib.util.spec_from_file_location(name, SCRIPTS / "validation" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_validate_auto_bad_data_dir(tmp_path, capsys):
    assert _script("validate_auto").main([str(tmp_path / "nothing"), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error:") and "horse-reference.obj" in err[0]
    assert not (tmp_path / "out").exists()


# ----------------------------------------------------------------------------------------------------
# A part onto a whole
# ----------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("r", [0.5, 1.0])
def test_surface_height_of_a_sphere(r):
    """On a sphere of radius ρ the surroundings within r are a cap whose area is spread evenly over its
    depth r²/(2ρ) (Archimedes), so h = r/(4ρ); with the triangles turned over, h = −r/(4ρ)."""
    V, F = icosphere(4, radii=(2.0, 2.0, 2.0))
    h = surface_heights(V, F, [r])[:, 0]
    assert np.allclose(h, r / 8.0, rtol=0.1)
    assert np.allclose(surface_heights(V, F[:, ::-1], [r])[:, 0], -h)


def test_surface_heights_ignore_motion_and_scale(rng):
    V, F, _ = spiky(3)
    h = surface_heights(V, F, [0.2, 0.4])
    assert np.allclose(surface_heights(_moved(V, rng, 2.5), F, [0.5, 1.0]), h, atol=1e-9)


def test_surface_landmarks_move_with_the_mesh(rng):
    """The landmarks are where the spikes are (bumps) and do not change under a rigid motion and a
    uniform scale with the radius scaled alike."""
    V, F, tips = spiky(4)
    lm = surface_landmarks(V, F, 0.3)
    lm2 = surface_landmarks(_moved(V, rng, 0.4), F, 0.12)
    assert np.array_equal(lm.vertices, lm2.vertices) and np.allclose(lm.heights, lm2.heights, atol=1e-9)
    bumps = lm.vertices[lm.heights[:, 1] > 0]
    assert np.all(np.min(np.linalg.norm(V[tips][:, None] - V[bumps][None], axis=2), axis=1) < 0.3)


@pytest.fixture(scope="module")
def horse_head():
    """The bundled horse's head cut off it (a part with a rim), and the vertices it came from."""
    h = datasets.load_horse()
    tip = feature_points(h.V, h.F).vertices[0]
    Vp, Fp, used = crop(h.V, h.F, h.V[tip], 0.25 * geo.bounding_box_diagonal(h.V))
    return h, Vp, Fp, used


@pytest.fixture(scope="module")
def head_proposal(horse_head):
    h, Vp, Fp, _ = horse_head
    return propose_markers(Vp, Fp, h.V, h.F)


@pytest.mark.slow
def test_a_cut_off_head_is_matched_to_itself(horse_head, rng):
    """The head onto the whole horse, moved by a similarity: taken as the part, and every proposed pair
    joins a vertex to the one it was cut from; either way round."""
    h, Vp, Fp, used = horse_head
    p = propose_markers(_moved(Vp, rng, 3.0), Fp, h.V, h.F)
    assert p.reliable and p.part == "source", p.reason
    assert len(p.markers) >= 10 and np.array_equal(used[p.markers[:, 0]], p.markers[:, 1])
    assert p.describe() and "source was taken as a part of the target" in p.describe()[0]
    q = propose_markers(h.V, h.F, Vp, Fp)
    assert q.reliable and q.part == "target" and np.array_equal(q.markers[:, 0], used[q.markers[:, 1]])


def test_a_part_of_nothing_alike_is_refused(horse_head, sphere):
    """The horse's head onto an ellipsoid, and onto the spiky shape: refused in one line."""
    _, Vp, Fp, _ = horse_head
    p = propose_markers(Vp, Fp, *sphere)
    assert not p.reliable and p.part is None and "\n" not in p.reason
    with pytest.raises(InputError, match="automatic markers are unreliable"):
        correspond_auto(Vp, Fp, *spiky(3)[:2])


def test_a_reversed_part_is_refused_with_a_reason(horse_head):
    h, Vp, Fp, _ = horse_head
    p = propose_markers(Vp, Fp[:, ::-1], h.V, h.F)
    assert not p.reliable and "face the other way" in p.reason


def test_part_stats_name_the_part(head_proposal):
    s = head_proposal.stats()
    assert json.loads(json.dumps(s)) == s and s["part"] == "source" and 0 < s["part_covers"] < 0.5


_FACE = DATA / "sumner-face-poses-rescaled"
_HEAD = DATA / "sumner-head-poses"


@pytest.mark.slow
@pytest.mark.skipif(not _HEAD.is_dir(), reason="needs the shared face and head data (../shared/data)")
def test_face_onto_head_without_markers_meets_the_paper():
    """The paper's face mask onto its head with no marker file: the face is taken as the part, and its
    four expressions transferred through the proposed correspondence meet the bounds set for the
    automatic case against the paper's own heads (mean RMS ≤ 0.0085, max ≤ 0.028, moving-part error
    ≤ 0.30; 0.0031 / 0.0163 / 0.214 measured, docs/landmarks.md). A face onto the camel is refused."""
    from deftransfer.io import read_mesh, read_poses
    from deftransfer.transfer import DeformationTransfer

    names = ("01-anger", "03-fury", "04-grin", "05-laugh")
    Vs, Fs = read_mesh(_FACE / "face-reference.obj")
    Vt, Ft = read_mesh(_HEAD / "head-reference.obj")
    auto = correspond_auto(Vs, Fs, Vt, Ft)
    assert auto.proposal.part == "source"
    X = read_poses([_FACE / f"face-{n}.obj" for n in names], Vs, Fs)
    G = read_poses([_HEAD / f"head-{n}.obj" for n in names], Vt, Ft)
    Y = DeformationTransfer(Vs, Fs, Vt, Ft, auto.pairs).transfer(X)
    rms, mx = geo.pose_errors(Y, G)
    assert rms.mean() <= 0.0085 and mx.mean() <= 0.028
    assert np.mean(geo.moving_part_error(Y, G, Vt)) <= 0.30
    c = datasets.load_camel()
    p = propose_markers(Vs, Fs, c.V, c.F)
    assert not p.reliable and p.part is None
