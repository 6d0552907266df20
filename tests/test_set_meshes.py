"""Sets and sequences read as meshes (io.read_mesh), and neutrals that differ only by an exchange of
axes (geometry.match_axes): a set written reads back as its neutral, a sequence as its rest pose or
first frame, and a neutral turned 90° about X is named as that turn, a different one as no match."""

from __future__ import annotations

import re

import numpy as np
import pytest

from _hostile import one_error
from _meshes import bend, icosphere, random_rotation
from deftransfer import geometry as geo
from deftransfer.cli import main
from deftransfer.errors import InputError
from deftransfer.io import load_correspondence, read_mesh, write_mesh
from deftransfer.io.sequences import BlendshapeSet, write_blendshapes, write_sequence

F32 = 2.0**-24


def _set():
    V, F = icosphere(2, (1.0, 0.7, 0.5))
    V = bend(V, 0.3)
    shapes = np.stack([bend(V, 0.2), bend(V, -0.4)])
    return V, F, BlendshapeSet.from_shapes(V, F, shapes, ["up", "down"])


@pytest.mark.parametrize("ext", ["glb", "gltf", "usda", "usdc", "usd"])
def test_a_set_file_reads_as_its_neutral(tmp_path, ext):
    V, F, bset = _set()
    write_blendshapes(tmp_path / f"s.{ext}", bset)
    V2, F2 = read_mesh(tmp_path / f"s.{ext}")
    assert np.array_equal(F2, F) and np.abs(V2 - V).max() <= 2 * F32 * np.abs(V).max()
    assert np.array_equal(V2, V.astype(np.float32))  # the stored float32 neutral, not a shape


@pytest.mark.parametrize("ext", ["usda", "usdc"])
def test_a_usd_sequence_reads_as_its_rest_pose(tmp_path, ext):
    V, F, bset = _set()
    write_sequence(tmp_path / f"q.{ext}", bset.shapes, F, V_rest=V)
    V2, F2 = read_mesh(tmp_path / f"q.{ext}")
    assert np.array_equal(F2, F) and np.array_equal(V2, V.astype(np.float32))


def test_a_usd_sequence_without_a_rest_reads_as_its_first_sample(tmp_path):
    from pxr import Sdf

    V, F, bset = _set()
    write_sequence(tmp_path / "q.usda", bset.shapes, F, V_rest=V, start_frame=7)
    layer = Sdf.Layer.FindOrOpen(str(tmp_path / "q.usda"))
    layer.GetAttributeAtPath("/Root/Target.points").ClearDefaultValue()
    layer.Export(str(tmp_path / "norest.usda"))
    V2, _ = read_mesh(tmp_path / "norest.usda")
    assert np.array_equal(V2, bset.shapes[0].astype(np.float32))


def test_an_npz_sequence_reads_as_its_first_frame(tmp_path):
    V, F, bset = _set()
    write_sequence(tmp_path / "q.npz", bset.shapes, F)
    V2, F2 = read_mesh(tmp_path / "q.npz")
    assert np.array_equal(V2, bset.shapes[0]) and np.array_equal(F2, F)  # float64: exact


def test_npz_files_that_hold_no_single_mesh_are_refused(tmp_path):
    V, F = icosphere(1)
    from deftransfer.io import save_correspondence

    P = np.c_[np.arange(len(F)), np.arange(len(F))]
    save_correspondence(tmp_path / "c.npz", V, F, V, F, P, {})
    with pytest.raises(InputError, match=r"c\.npz: it is a correspondence file, which holds two meshes"):
        read_mesh(tmp_path / "c.npz")
    np.savez(tmp_path / "x.npz", V=V)
    with pytest.raises(InputError, match=r"x\.npz: an \.npz mesh is a sequence .*; it has \['V'\]"):
        read_mesh(tmp_path / "x.npz")


def test_a_glb_set_is_accepted_where_a_mesh_is_taken(tmp_path, capsys):
    V, F, bset = _set()
    write_blendshapes(tmp_path / "face.glb", bset)
    write_mesh(tmp_path / "tgt.obj", V * [1.1, 0.9, 1.0], F)
    (tmp_path / "pairs.txt").write_text("".join(f"{i} {i}\n" for i in range(len(F))))
    argv = [
        "correspond",
        tmp_path / "face.glb",
        tmp_path / "tgt.obj",
        "--triangle-pairs",
        tmp_path / "pairs.txt",
    ]
    code = main([str(a) for a in [*argv, "-o", tmp_path / "c.npz", "-q"]])
    assert code == 0, capsys.readouterr().err
    corr = load_correspondence(tmp_path / "c.npz")
    assert np.array_equal(corr.V_src, read_mesh(tmp_path / "face.glb")[0])
    wrong = ["correspond", tmp_path / "c.npz", *argv[2:], "-o", tmp_path / "d.npz"]
    code = main([str(a) for a in wrong])
    assert code == 2 and re.search(r"c\.npz: it is a correspondence file", one_error(capsys.readouterr().err))


# ----------------------------------------------------------------------------------------------------
# neutrals with their axes exchanged
# ----------------------------------------------------------------------------------------------------


def _rodrigues(axis, degrees):
    k = np.asarray(axis, float) / np.linalg.norm(axis)
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    a = np.radians(degrees)
    return np.eye(3) + np.sin(a) * K + (1 - np.cos(a)) * K @ K


def _from_words(words: str) -> np.ndarray:
    """The matrix the words of an AxisMatch describe, rebuilt from them alone."""
    if words == "the same axes":
        return np.eye(3)
    m = re.fullmatch(r"rotated ([+-]?\d+)° about (X|Y|Z|\((-?\d), (-?\d), (-?\d)\))( \(.*\))?", words)
    if m:
        axis = {"X": (1, 0, 0), "Y": (0, 1, 0), "Z": (0, 0, 1)}.get(m[2]) or tuple(
            int(m[i]) for i in (3, 4, 5)
        )
        return _rodrigues(axis, int(m[1]))
    m = re.fullmatch(r"([XYZ]) and ([XYZ]) swapped", words)
    if m:
        P = np.eye(3)
        a, b = "XYZ".index(m[1]), "XYZ".index(m[2])
        P[[a, b]] = P[[b, a]]
        return P
    m = re.fullmatch(r"mirrored \(\(x, y, z\) → \((.*)\)\)", words)
    R = np.zeros((3, 3))
    for i, part in enumerate(m[1].split(", ")):
        R[i, "xyz".index(part[-1])] = -1.0 if part.startswith("-") else 1.0
    return R


def _asymmetric_mesh(rng):
    V, F = icosphere(2, (1.0, 0.7, 0.5))
    return bend(V, 0.5) + 0.02 * rng.normal(size=V.shape) + [0.3, -0.2, 0.1], F


def test_a_neutral_turned_90_degrees_about_x_is_named_so(rng):
    V, _ = _asymmetric_mesh(rng)
    Rx = _rodrigues((1, 0, 0), 90)
    m = geo.match_axes(V, V @ Rx.T)
    assert m is not None and m.rotation and np.allclose(m.R, Rx)
    assert m.words == "rotated +90° about X (Y-up to Z-up)" and m.mapping == "(x, y, z) → (x, -z, y)"
    assert np.allclose((V @ Rx.T) @ m.R, V)  # the way back
    blender = geo.match_axes(V, V @ geo.up_axis_rotation("Z", "Y").T)
    assert blender.words.startswith("rotated -90° about X (Z-up to Y-up")


def test_every_exchange_of_axes_is_found_and_its_words_rebuild_it(rng):
    V, _ = _asymmetric_mesh(rng)
    seen = set()
    for R in geo._signed_permutations():
        m = geo.match_axes(V, V @ R.T)
        assert m is not None and np.array_equal(m.R, R) and m.error < 1e-15
        assert np.allclose(_from_words(m.words), R, atol=1e-12), m.words
        assert m.rotation == (np.linalg.det(R) > 0)
        seen.add(m.words)
    assert len(seen) == 48


def test_a_different_neutral_is_no_match_and_float32_rounding_is_one(rng, tmp_path):
    V, F = _asymmetric_mesh(rng)
    assert geo.match_axes(V, bend(V, 0.05)) is None
    assert geo.match_axes(V, 1.01 * V) is None
    assert geo.match_axes(V, V + [1e-3, 0, 0]) is None  # moved, not turned
    assert geo.match_axes(V, (V @ random_rotation(rng).T)) is None  # a rotation of no axis exchange
    turned = V @ geo.up_axis_rotation("Z", "Y").T
    write_blendshapes(tmp_path / "s.glb", BlendshapeSet(turned, F, np.zeros((1, *V.shape)), ["x"]))
    m = geo.match_axes(V, read_mesh(tmp_path / "s.glb")[0])
    assert m is not None and 0 < m.error < 1e-6 and m.words.startswith("rotated -90° about X")
    assert geo.match_axes(V, V).words == "the same axes"


def test_up_axis_rotations(rng):
    for src in "XYZ":
        for dst in "XYZ":
            R = geo.up_axis_rotation(src, dst)
            assert np.allclose(R @ np.eye(3)["XYZ".index(src)], np.eye(3)["XYZ".index(dst)])
            assert np.allclose(R @ R.T, np.eye(3)) and np.isclose(np.linalg.det(R), 1)
            assert np.allclose(geo.up_axis_rotation(dst, src) @ R, np.eye(3))
    with pytest.raises(InputError, match="up axes should be X, Y or Z"):
        geo.up_axis_rotation("W", "Y")


def test_a_set_in_other_axes_is_named_and_converted_by_axes(rng, tmp_path, capsys):
    """A set exported Y-up from a Z-up correspondence (Blender's glTF convention) is refused naming
    the turn and ``--axes auto``; with ``--axes auto`` or ``--axes Y:Z`` the result is the plain set's result
    turned into the set's axes (equivariance), within float32 rounding."""
    V, F = _asymmetric_mesh(rng)
    shapes = np.stack([bend(V, 0.2), bend(V, -0.3)])
    write_mesh(tmp_path / "src.obj", V, F)
    write_mesh(tmp_path / "tgt.obj", V * [1.2, 0.9, 1.0], F)
    (tmp_path / "pairs.txt").write_text("".join(f"{i} {i}\n" for i in range(len(F))))
    argv = [
        "correspond",
        tmp_path / "src.obj",
        tmp_path / "tgt.obj",
        "--triangle-pairs",
        tmp_path / "pairs.txt",
    ]
    assert main([str(a) for a in [*argv, "-o", tmp_path / "c.npz", "-q"]]) == 0
    R = geo.up_axis_rotation("Z", "Y")  # Z-up → Y-up
    write_blendshapes(tmp_path / "plain.glb", BlendshapeSet.from_shapes(V, F, shapes, ["a", "b"]))
    write_blendshapes(tmp_path / "yup.glb", BlendshapeSet.from_shapes(V @ R.T, F, shapes @ R.T, ["a", "b"]))
    run = ["blendshapes", tmp_path / "c.npz"]
    assert main([str(a) for a in [*run, tmp_path / "yup.glb", "-o", tmp_path / "refused.glb"]]) == 2
    err = one_error(capsys.readouterr().err)
    assert "rotated -90° about X (Z-up to Y-up" in err and "--axes auto" in err, err
    assert not (tmp_path / "refused.glb").exists()
    assert main([str(a) for a in [*run, tmp_path / "plain.glb", "-o", tmp_path / "plain-out.glb", "-q"]]) == 0
    from deftransfer.io.sequences import read_blendshapes

    ref = read_blendshapes(tmp_path / "plain-out.glb")
    for up in ("auto", "Y:Z"):
        out = tmp_path / f"out-{up[0]}.glb"
        assert main([str(a) for a in [*run, tmp_path / "yup.glb", "-o", out, "--axes", up, "-q"]]) == 0
        got = read_blendshapes(out)
        scale = np.abs(ref.shapes).max()
        assert got.names == ref.names
        assert np.abs(got.neutral - ref.neutral @ R.T).max() <= 4 * F32 * scale
        assert np.abs(got.shapes - ref.shapes @ R.T).max() <= 1e-5 * scale  # float32 inputs, one solve
    assert (
        main([str(a) for a in [*run, tmp_path / "yup.glb", "-o", tmp_path / "x.glb", "--axes", "X:Z"]]) == 2
    )
    assert "the neutral is" in one_error(capsys.readouterr().err)
