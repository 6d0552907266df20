"""The add-on's rules on arrays (no Blender needed): axes, the float32 check of a mesh against a
correspondence, marker pairs and regions from vertex groups, the panel's options, PC2 files."""

from __future__ import annotations

import struct

import numpy as np
import pytest

from _meshes import icosphere
from deftransfer.blender import convert
from deftransfer.blender.pointcache import read_pc2, write_pc2
from deftransfer.errors import InputError
from deftransfer.options import TransferOptions


@pytest.fixture
def mesh():
    return icosphere(2, (1.0, 0.8, 0.6))


def _blender_import_of_y_up(V):
    """What Blender's importers do to a Y-up file: +90° about X, (x, y, z) → (x, −z, y), in float32."""
    return np.c_[V[:, 0], -V[:, 2], V[:, 1]].astype(np.float32).astype(np.float64)


def test_axes_are_rotations_and_inverse():
    for name, (R, _) in convert.AXES.items():
        assert np.allclose(R @ R.T, np.eye(3)) and np.isclose(np.linalg.det(R), 1.0), name
    rng = np.random.default_rng(0)
    V = rng.normal(size=(20, 3))
    for name in convert.AXES:
        assert np.array_equal(convert.from_file(convert.to_file(V, name), name), V)
    # the Y-up file's up axis is Blender's Z
    assert np.allclose(convert.to_file(np.array([[0.0, 0, 1]]), "Y_UP"), [[0, 1, 0]])
    assert np.allclose(convert.to_file(_blender_import_of_y_up(V), "Y_UP"), V, atol=1e-6)


def test_match_mesh_accepts_float32_copies(mesh):
    V, F = mesh
    V32 = (V * 7.3 + 100.0).astype(np.float32).astype(np.float64)  # far from the origin, float32-rounded
    m = convert.match_mesh(V32, F, V * 7.3 + 100.0, F, axes="NONE", name="a", role="target", where="c.npz")
    assert 0 < m.max_deviation <= m.tolerance


def test_match_mesh_names_a_y_up_file_and_converts(mesh):
    V, F = mesh
    imported = _blender_import_of_y_up(V)
    with pytest.raises(InputError, match=r"turned from Y-up to Z-up.*'Y_UP'"):
        convert.match_mesh(imported, F, V, F, axes="NONE", name="face", role="source", where="c.npz")
    convert.match_mesh(imported, F, V, F, axes="Y_UP", name="face", role="source", where="c.npz")


def _moved(V, i, d):
    V[i, 1] += d
    return V


@pytest.mark.parametrize(
    "edit, message",
    [
        (lambda V, F: (V[:-1], F[:-1]), "it has 161 vertices, the correspondence's target 162"),
        (lambda V, F: (V, F[:-1]), "319 triangles"),
        (lambda V, F: (V, F[:, [1, 2, 0]]), r"triangle 0 is .* \(the faces were edited since\)"),
        (lambda V, F: (_moved(V, 5, 1e-3), F), r"1 vertices moved since, the most by 0.001 \(vertex 5\)"),
    ],
)
def test_match_mesh_refuses_an_edited_mesh(mesh, edit, message):
    V, F = mesh
    V2, F2 = edit(V.copy(), F.copy())
    with pytest.raises(InputError, match=message):
        convert.match_mesh(V2, F2, V, F, axes="NONE", name="b", role="target", where="c.npz")


def test_match_mesh_tolerance_is_a_few_float32_ulps(mesh):
    V, F = mesh
    V2 = V.copy()
    V2[3, 0] += 10 * 2.0**-24 * np.abs(V).max()  # ten ulps: an edit, not a rounding
    with pytest.raises(InputError, match="1 vertices moved"):
        convert.match_mesh(V2, F, V, F, axes="NONE", name="b", role="target", where="c.npz")


def test_marker_pairs_from_groups():
    src = {"m.a": np.array([1]), "m.b": np.array([2]), "m.c": np.array([3]), "region": np.arange(4)}
    tgt = {"m.a": np.array([10]), "m.b": np.array([20]), "m.c": np.array([30]), "region": np.arange(3)}
    M, used = convert.marker_pairs_from_groups(src, tgt, "m.")
    assert M.tolist() == [[1, 10], [2, 20], [3, 30]] and used == ["m.a", "m.b", "m.c"]
    assert convert.marker_pairs_from_groups(src, tgt, "")[0].tolist() == M.tolist()  # the region is skipped
    with pytest.raises(InputError, match="'m.b' should hold one vertex on each mesh, it holds 2"):
        convert.marker_pairs_from_groups({**src, "m.b": np.array([2, 5])}, tgt, "m.")
    with pytest.raises(InputError, match="'m.d' of 'S' has no group of that name on 'T'"):
        convert.marker_pairs_from_groups({**src, "m.d": np.array([4])}, tgt, "m.", ("S", "T"))
    with pytest.raises(InputError, match="2 groups starting with 'm.', the correspondence needs at least 3"):
        convert.marker_pairs_from_groups({"m.a": np.array([1]), "m.b": np.array([2])}, tgt, "m.")


def test_parse_markers_property():
    assert convert.parse_markers_property("") == ("auto", "")
    assert convert.parse_markers_property("groups:mk") == ("groups", "mk")
    assert convert.parse_markers_property("//m.txt") == ("file", "//m.txt")


def test_regions_from_groups():
    groups = {
        "w": (np.array([1, 3]), np.array([0.25, 4.0])),
        "rest": (np.array([0, 2, 4]), np.array([1.0, 0.0, 1.0])),
        "rigid.a": (np.array([5, 6]), np.ones(2)),
        "rigid.b": (np.array([7]), np.ones(1)),
    }
    r = convert.regions_from_groups(
        groups,
        8,
        {"weights": "w", "rest_mask": "rest", "pin": "", "rigid_prefix": "rigid.", "stabilize": True},
    )
    assert r.weights.tolist() == [1, 0.25, 1, 4.0, 1, 1, 1, 1]
    assert r.rest_mask.tolist() == [0, 4]  # a weight of 0 is not in the group
    assert [m.tolist() for m in r.rigid_masks] == [[5, 6], [7]] and r.pin is None and r.stabilize == "all"
    assert convert.regions_from_groups(groups, 8, {}).is_empty()
    with pytest.raises(InputError, match="no vertex group 'nope'"):
        convert.regions_from_groups(groups, 8, {"pin": "nope"}, "Camel")
    with pytest.raises(InputError, match="gives vertex 2 the weight 0"):
        convert.regions_from_groups({"w": (np.array([2]), np.zeros(1))}, 8, {"weights": "w"})


def test_transfer_options_from_the_panel():
    raw = {"formulation": "paper", "weighting": "area", "backend": "AUTO", "unmatched": "fill"}
    opts = convert.transfer_options({**raw, "region_depth": 0.1, "hold_regions": False, "robust": False})
    assert opts == TransferOptions(
        formulation="paper",
        weighting="area",
        unmatched="fill",
        region_depth=0.1,
        hold_regions=False,
        robust=False,
    )
    with pytest.raises(InputError, match="unknown option"):
        convert.transfer_options({"speed": 1})


def test_pc2_layout_and_round_trip(tmp_path):
    rng = np.random.default_rng(1)
    X = rng.normal(size=(4, 7, 3))
    write_pc2(tmp_path / "a.pc2", X, start=3, rate=1.0)
    data = (tmp_path / "a.pc2").read_bytes()
    magic, version, n, start, rate, T = struct.unpack("<12siiffi", data[:32])
    assert (magic, version, n, start, rate, T) == (b"POINTCACHE2\0", 1, 7, 3.0, 1.0, 4)
    assert np.array_equal(np.frombuffer(data[32:], "<f4").reshape(4, 7, 3), X.astype(np.float32))
    assert np.array_equal(read_pc2(tmp_path / "a.pc2").frames, X.astype(np.float32))
    (tmp_path / "b.pc2").write_bytes(data[:-4])
    with pytest.raises(InputError, match="announces 4 samples of 7 points"):
        read_pc2(tmp_path / "b.pc2")
    with pytest.raises(InputError, match=r"shape \(T, n, 3\)"):
        write_pc2(tmp_path / "c.pc2", X[0])
    assert not (tmp_path / "c.pc2").exists()
