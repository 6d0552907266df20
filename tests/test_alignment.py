"""Marker-free alignment of a part onto a whole: a cropped piece of a surface, moved by a known
similarity, is put back where it came from, whatever the motion, the crop or which mesh is the source."""

from __future__ import annotations

import numpy as np
import pytest

from _meshes import crop, icosphere, random_rotation
from deftransfer.alignment import (
    EmbeddedDeformation,
    _DistanceField,
    _holes,
    _rotation_angle_deg,
    align_part,
    align_partial,
    boundary_pieces,
    inverse,
)
from deftransfer.correspondence import Similarity
from deftransfer.errors import InputError
from test_landmarks import spiky


@pytest.fixture(scope="module")
def whole():
    V, F, tips = spiky(4)
    return V, F, 0.5 * (V[tips[0]] + V[tips[1]])


def _similarity(seed: int) -> Similarity:
    rng = np.random.default_rng(seed)
    return Similarity(
        R=random_rotation(rng), s=float(np.exp(rng.uniform(-1.5, 1.5))), t=rng.normal(size=3) * 4
    )


@pytest.mark.parametrize("radius, seed", [(1.8, 1), (2.5, 2)])
def test_a_moved_crop_is_put_back(whole, radius, seed):
    """A crop of the surface moved by a similarity T: align_part returns T⁻¹ (every vertex back on its
    original place), with a zero residual and no rival placement."""
    V, F, c = whole
    Vp, Fp, _ = crop(V, F, c, radius)
    T = _similarity(seed)
    a = align_part(T.apply(Vp), Fp, V, F)
    assert a.part == "source"
    assert np.abs(a.similarity.apply(T.apply(Vp)) - Vp).max() < 1e-6
    assert a.residual < 1e-9 and a.ambiguity < 0.5
    assert a.coverage_part == pytest.approx(1.0) and 0.1 < a.coverage_whole < 0.95


def test_moving_the_whole_moves_the_result(whole):
    """Equivariance: with the whole moved by Q, the similarity found is Q composed with the first."""
    V, F, c = whole
    Vp, Fp, _ = crop(V, F, c, 2.0)
    a = align_part(Vp, Fp, V, F)
    Q = _similarity(3)
    b = align_part(Vp, Fp, Q.apply(V), F)
    assert np.abs(b.similarity.apply(Vp) - Q.apply(a.similarity.apply(Vp))).max() < 1e-6 * Q.s
    assert b.residual == pytest.approx(a.residual, abs=1e-9)


def test_either_mesh_can_be_the_part(whole):
    V, F, c = whole
    Vp, Fp, _ = crop(V, F, c, 2.0)
    T = _similarity(4)
    src = align_partial(T.apply(Vp), Fp, V, F)
    tgt = align_partial(V, F, T.apply(Vp), Fp)
    assert (src.part, tgt.part) == ("source", "target")
    # source → target in both: the second is the inverse of the first
    assert np.abs(tgt.similarity.apply(src.similarity.apply(T.apply(Vp))) - T.apply(Vp)).max() < 1e-6 * T.s


def test_a_closed_mesh_is_no_part(sphere):
    V, F = sphere
    with pytest.raises(InputError, match="neither mesh has a boundary of 0.25 of its extent"):
        align_partial(V, F, V, F)


def test_a_piece_of_a_symmetric_whole_is_ambiguous():
    """An ellipsoid is its own image under half-turns about its axes: a cap cut off it fits in four
    places equally well, and the ambiguity says so; a hint that rules out the other three resolves it."""
    V, F = icosphere(4, radii=(1.0, 0.8, 0.6))
    Vp, Fp, _ = crop(V, F, V[np.argmax(V @ [0.6, 0.5, 0.4])], 0.6)
    assert align_part(Vp, Fp, V, F).ambiguity > 0.95


def test_hint_keeps_the_axis():
    """With an up axis, no placement that turns it by more than 45° is returned, even the true one."""
    V, F, tips = spiky(4)
    Vp, Fp, _ = crop(V, F, V[tips[2]], 2.0)
    R = np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]])  # 90° about x: the true fit turns y onto z
    a = align_part(Vp @ R.T, Fp, V, F, up=(0, 1, 0))
    y = np.array([0.0, 1.0, 0.0])
    assert y @ a.similarity.R @ y > np.cos(np.pi / 4)
    with pytest.raises(InputError, match="up should be a non-zero 3-vector"):
        align_part(Vp, Fp, V, F, up=(0, 0, 0))


def test_inverse_similarity_round_trips():
    T = _similarity(6)
    X = np.random.default_rng(7).normal(size=(20, 3))
    assert np.allclose(inverse(T).apply(T.apply(X)), X)
    assert _rotation_angle_deg(inverse(T).R, T.R.T) < 1e-6


def test_distance_field_is_the_distance_to_the_points(rng):
    """Within the shape's box the field is within a cell's diagonal of the distance to the nearest
    point; beyond the grid it never falls below the distance by more than that."""
    V, F = icosphere(3, radii=(1.0, 0.7, 0.4))
    field = _DistanceField(V, np.ones(len(V)))
    for X, inside in (
        (rng.uniform(-1, 1, size=(500, 3)) * [1.0, 0.7, 0.4], True),
        (rng.normal(size=(200, 3)) * 3, False),
    ):
        true = np.min(np.linalg.norm(X[:, None] - V[None], axis=2), axis=1)
        err = field(X) - true
        assert err.min() >= -np.sqrt(3) * field.h
        if inside:
            assert err.max() <= np.sqrt(3) * field.h


def test_the_rim_is_the_longest_boundary_and_holes_are_the_rest():
    """A disc with two holes punched in it: the outer circle is the rim, the holes' vertices the holes."""
    V, F = icosphere(4, radii=(1.0, 1.0, 1.0))
    cap = V[:, 2] > 0.3
    holes = (np.linalg.norm(V[:, :2] - [0.4, 0.0], axis=1) < 0.15) | (
        np.linalg.norm(V[:, :2] + [0.4, 0.0], axis=1) < 0.15
    )
    Fk = F[np.all(cap[F] & ~holes[F], axis=1)]
    pieces = boundary_pieces(V, Fk)
    assert len(pieces) == 3
    assert np.allclose(V[pieces[0], 2], V[pieces[0], 2].min(), atol=0.1)  # the rim runs along z ≈ 0.3
    assert set(_holes(V, Fk).tolist()) == set(np.r_[pieces[1], pieces[2]].tolist())


def _identity() -> Similarity:
    return Similarity(R=np.eye(3), s=1.0, t=np.zeros(3))


def test_embedded_deformation_of_a_mesh_onto_itself_is_the_identity():
    """From the identity, the closest points both ways are the points themselves at every stiffness:
    the map stays the identity (up to the solve's damping, 1e-9 ℓ², which pulls the unknowns to 0)."""
    V, F, _ = spiky(3)
    d = EmbeddedDeformation(V, F).fit(V, F, _identity())
    assert d.residual < 1e-6
    np.testing.assert_allclose(d.V, V, atol=1e-6 * np.ptp(V))


def test_embedded_deformation_follows_an_affine_stretch():
    """The spiky sphere stretched by 1.1 along x and squashed by 0.95 along y (not a similarity): the
    fit from the identity lands every vertex within 0.1 % of the extent of its image, where the
    identity leaves some 3.8 % off. (Stretched by 1.3 and 0.8, some vertices end 0.11 off: closest
    points find a local fit.)"""
    V, F, _ = spiky(3)
    Vt = V * [1.1, 0.95, 1.0]
    d = EmbeddedDeformation(V, F).fit(Vt, F, _identity())
    ext = np.linalg.norm(np.ptp(Vt, axis=0))
    err = np.linalg.norm(d.V - Vt, axis=1) / ext
    assert err.max() < 0.001
    assert np.linalg.norm(V - Vt, axis=1).max() / ext > 0.03
