"""Tests of deftransfer.io: mesh files, pose sequences, correspondence files, atomic writes."""

from __future__ import annotations

import dataclasses
import os
import pickle
import re
import warnings
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from _data import SHARED_DATA as DATA  # noqa: E402
from deftransfer._checks import InputError
from deftransfer.io import (
    CorrespondenceFile,
    _atomic,
    atomic_write,
    check_mesh_matches,
    expand_pose_args,
    load_correspondence,
    mesh_hash,
    read_mesh,
    read_poses,
    read_triangle_pairs,
    save_correspondence,
    write_mesh,
)

CAMEL = DATA / "sumner-camel-poses" / "camel-reference.obj"
PAIRS = DATA / "markers" / "yeduk3" / "correspondence-horse-camel.txt"


# ----------------------------------------------------------------------------------------------------
# tiny analytic meshes
# ----------------------------------------------------------------------------------------------------


def tetrahedron() -> tuple[np.ndarray, np.ndarray]:
    V = np.array([[1, 1, 1], [1, -1, -1], [-1, 1, -1], [-1, -1, 1]], dtype=np.float64)
    F = np.array([[0, 1, 2], [0, 3, 1], [0, 2, 3], [1, 3, 2]], dtype=np.int64)
    return V, F


def icosahedron() -> tuple[np.ndarray, np.ndarray]:
    t = (1 + 5**0.5) / 2
    V = np.array(
        [[-1, t, 0], [1, t, 0], [-1, -t, 0], [1, -t, 0], [0, -1, t], [0, 1, t],
         [0, -1, -t], [0, 1, -t], [t, 0, -1], [t, 0, 1], [-t, 0, -1], [-t, 0, 1]],
        dtype=np.float64,
    )  # fmt: skip
    F = np.array(
        [[0, 11, 5], [0, 5, 1], [0, 1, 7], [0, 7, 10], [0, 10, 11], [1, 5, 9], [5, 11, 4],
         [11, 10, 2], [10, 7, 6], [7, 1, 8], [3, 9, 4], [3, 4, 2], [3, 2, 6], [3, 6, 8],
         [3, 8, 9], [4, 9, 5], [2, 4, 11], [6, 2, 10], [8, 6, 7], [9, 8, 1]],
        dtype=np.int64,
    )  # fmt: skip
    return V, F


def random_coordinates(n: int) -> np.ndarray:
    """Seeded float64 coordinates over many magnitudes, with awkward values mixed in."""
    rng = np.random.default_rng(0)
    V = rng.standard_normal((n, 3)) * 10.0 ** rng.integers(-30, 30, size=(n, 3))
    V[0] = [-0.0, 5e-324, 1.7976931348623157e308]  # negative zero, smallest subnormal, largest double
    V[1] = [0.1, 1 / 3, -2.0 / 3]
    return V


def same_bits(A: np.ndarray, B: np.ndarray) -> bool:
    return A.shape == B.shape and A.dtype == B.dtype and np.array_equal(A.view(np.int64), B.view(np.int64))


def write(path: Path, text: str) -> Path:
    path.write_bytes(text.encode())
    return path


TRI_OBJ = "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n"
PLY_HEAD = (
    "ply\nformat ascii 1.0\nelement vertex {n}\nproperty float x\nproperty float y\nproperty float z\n"
    "element face {m}\nproperty list uchar int vertex_indices\nend_header\n"
)


# ----------------------------------------------------------------------------------------------------
# round trips
# ----------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("ext", [".obj", ".off", ".ply", ".OBJ", ".Ply"])
@pytest.mark.parametrize("mesh", [tetrahedron, icosahedron])
def test_round_trip_is_bit_exact(tmp_path, ext, mesh):
    _, F = mesh()
    V = random_coordinates(F.max() + 1)
    path = tmp_path / f"m{ext}"
    write_mesh(path, V, F)
    V2, F2 = read_mesh(path)
    assert same_bits(V2, V)
    assert F2.dtype == np.int64 and np.array_equal(F2, F)
    assert V2.flags.c_contiguous and F2.flags.c_contiguous


@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.lists(st.floats(allow_nan=False, allow_infinity=False, width=64), min_size=12, max_size=12))
def test_round_trip_any_finite_double(tmp_path, xs):
    V = np.array(xs, dtype=np.float64).reshape(4, 3)
    _, F = tetrahedron()
    for ext in (".obj", ".off", ".ply"):
        write_mesh(tmp_path / f"h{ext}", V, F)
        assert same_bits(read_mesh(tmp_path / f"h{ext}")[0], V)


@pytest.mark.parametrize("ext", [".obj", ".off", ".ply"])
def test_libigl_reads_what_we_write(tmp_path, ext):
    igl = pytest.importorskip("igl")
    _, F = icosahedron()
    V = np.random.default_rng(0).standard_normal((12, 3))
    write_mesh(tmp_path / f"m{ext}", V, F)
    Vi, Fi = igl.read_triangle_mesh(str(tmp_path / f"m{ext}"))
    assert np.array_equal(Vi, V) and np.array_equal(Fi, F)


def test_write_does_not_modify_inputs_and_accepts_lists(tmp_path):
    V, F = icosahedron()
    V32 = np.asfortranarray(V.astype(np.float32))
    F32 = F.astype(np.int32)
    V0, F0 = V32.copy(), F32.copy()
    for ext in (".obj", ".off", ".ply"):
        write_mesh(tmp_path / f"a{ext}", V32, F32)
        write_mesh(tmp_path / f"b{ext}", V.tolist(), F.tolist())
    assert np.array_equal(V32, V0) and np.array_equal(F32, F0)
    assert np.array_equal(read_mesh(tmp_path / "b.obj")[0], V)


@pytest.mark.skipif(not CAMEL.exists(), reason="shared camel data not available")
def test_camel_reference_matches_libigl():
    igl = pytest.importorskip("igl")
    V, F = read_mesh(CAMEL)
    assert V.shape == (21887, 3) and F.shape == (43814, 3)
    assert V.dtype == np.float64 and F.dtype == np.int64
    Vi, Fi = igl.read_triangle_mesh(str(CAMEL))
    assert np.array_equal(V, Vi) and np.array_equal(F, Fi)


# ----------------------------------------------------------------------------------------------------
# reading: accepted variants
# ----------------------------------------------------------------------------------------------------


def test_obj_variants(tmp_path):
    text = (
        "\ufeff# comment line\n"
        "mtllib x.mtl\no thing\n\n"
        "v 0 0 0 1.0\r\n"  # w
        "  v\t1 0 0   # trailing comment\n"  # leading blanks, tab
        "v 0 1 0 0.5 0.5 0.5\n"  # vertex colour
        "vt 0 0\nvn 0 0 1\ng group\nusemtl m\ns off\n"
        "v 0 0 1\n"
        "f 1/1/1 2/1/1 3/1/1\n"
        "f 1//1 4//1 2//1\n"
        "f -4/1 -2/1 -1/1\n"  # relative: vertices 1, 3, 4
        "l 1 2\n"
    )
    V, F = read_mesh(write(tmp_path / "v.obj", text))
    assert np.array_equal(V, [[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]])
    assert F.tolist() == [[0, 1, 2], [0, 3, 1], [0, 2, 3]]


def test_off_and_ply_variants(tmp_path):
    off = "OFF # header\n\n4 2 0\n0 0 0\n1 0 0\n0 1 0 \n0 0 1\n3 0 1 2\n3 0 3 1 255 0 0\n"
    V, F = read_mesh(write(tmp_path / "a.off", off))
    assert V.shape == (4, 3) and F.tolist() == [[0, 1, 2], [0, 3, 1]]
    coff = "COFF\n3 1 3\n0 0 0 1 1 1 1\n1 0 0 1 1 1 1\n0 1 0 1 1 1 1\n3 0 1 2 0.5 0.5 0.5\n"
    assert read_mesh(write(tmp_path / "c.off", coff))[1].tolist() == [[0, 1, 2]]
    # ASCII PLY with extra properties and an extra element
    ply = (
        "ply\nformat ascii 1.0\ncomment hi\nelement vertex 3\nproperty double x\nproperty double y\n"
        "property double z\nproperty uchar red\nelement face 1\nproperty uchar flags\n"
        "property list uchar int vertex_indices\nproperty float quality\nelement edge 1\n"
        "property int vertex1\nproperty int vertex2\nend_header\n"
        "0 0 0 255\n1 0 0 255\n0 1 0 255\n7 3 0 1 2 0.5\n0 1\n"
    )
    V, F = read_mesh(write(tmp_path / "a.ply", ply))
    assert V.tolist() == [[0, 0, 0], [1, 0, 0], [0, 1, 0]] and F.tolist() == [[0, 1, 2]]


@pytest.mark.parametrize("endian", ["<", ">"])
def test_binary_ply_float32_and_mixed_polygons(tmp_path, endian):
    V = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], dtype=np.float32)
    name = "binary_little_endian" if endian == "<" else "binary_big_endian"
    head = (
        f"ply\nformat {name} 1.0\nelement vertex 4\nproperty float x\nproperty float y\nproperty float z\n"
        "element face 2\nproperty list uchar uint vertex_indices\nend_header\n"
    ).encode()
    faces = np.array([4, 0, 1, 2, 3], dtype=endian + "u4").tobytes()  # quad, then a triangle
    faces = bytes([4]) + faces[4:] + bytes([3]) + np.array([0, 1, 2], dtype=endian + "u4").tobytes()
    (tmp_path / "q.ply").write_bytes(head + V.astype(endian + "f4").tobytes() + faces)
    with pytest.warns(UserWarning, match=r"q\.ply: 1 faces"):
        V2, F2 = read_mesh(tmp_path / "q.ply")
    assert np.array_equal(V2, V.astype(np.float64))
    assert F2.tolist() == [[0, 1, 2], [0, 2, 3], [0, 1, 2]]


# ----------------------------------------------------------------------------------------------------
# polygons
# ----------------------------------------------------------------------------------------------------

QUAD_FILES = {
    "q.obj": "v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nv 0 2 0\nf 1 2 3\nf 1 2 3 4\nf 1 2 3 4 5\n",
    "q.off": "OFF\n5 3 0\n0 0 0\n1 0 0\n1 1 0\n0 1 0\n0 2 0\n3 0 1 2\n4 0 1 2 3\n5 0 1 2 3 4\n",
    "q.ply": PLY_HEAD.format(n=5, m=3)
    + "0 0 0\n1 0 0\n1 1 0\n0 1 0\n0 2 0\n3 0 1 2\n4 0 1 2 3\n5 0 1 2 3 4\n",
}


@pytest.mark.parametrize("name", sorted(QUAD_FILES))
def test_polygons_are_fan_triangulated_with_a_warning(tmp_path, name):
    path = write(tmp_path / name, QUAD_FILES[name])
    with pytest.warns(UserWarning, match=re.escape(name) + r": 2 faces .* split"):
        _, F = read_mesh(path)
    assert F.tolist() == [[0, 1, 2], [0, 1, 2], [0, 2, 3], [0, 1, 2], [0, 2, 3], [0, 3, 4]]


@pytest.mark.parametrize("name", sorted(QUAD_FILES))
def test_polygons_refused(tmp_path, name):
    path = write(tmp_path / name, QUAD_FILES[name])
    with pytest.raises(InputError, match=r"face has 4 vertices; only triangles .*2 of the 3 faces"):
        read_mesh(path, polygons="refuse")
    with pytest.raises(InputError, match="polygons should be"):
        read_mesh(path, polygons="keep")


def test_triangles_only_give_no_warning(tmp_path):
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        read_mesh(write(tmp_path / "t.obj", TRI_OBJ))


# ----------------------------------------------------------------------------------------------------
# reading: refusals
# ----------------------------------------------------------------------------------------------------

BAD_MESHES = [
    ("empty.obj", "", r"empty.obj: the file is empty"),
    ("blank.off", "\n  \n", r"blank.off: the file is empty"),
    ("nov.obj", "# only a comment\nvt 0 0\n", r"nov.obj: it has no vertices"),
    ("nof.obj", "v 0 0 0\nv 1 0 0\n", r"nof.obj: it has no faces"),
    ("nof.off", "OFF\n1 0 0\n0 0 0\n", r"nof.off: it has no faces"),
    ("nof.ply", PLY_HEAD.format(n=1, m=0) + "0 0 0\n", r"nof.ply: it has no faces"),
    ("nan.obj", "v 0 0 0\nv 1 nan 0\nv 0 1 0\nf 1 2 3\n", r"nan.obj: line 2: vertex 2 has a NaN"),
    ("inf.off", "OFF\n3 1 0\n0 0 0\n1 0 inf\n0 1 0\n3 0 1 2\n", r"inf.off: line 4: vertex 1 has a NaN"),
    (
        "nan.ply",
        PLY_HEAD.format(n=3, m=1) + "0 0 0\nnan 0 0\n0 1 0\n3 0 1 2\n",
        r"nan.ply: line 11: vertex 1 has a NaN",
    ),
    (
        "oor.obj",
        TRI_OBJ.replace("f 1 2 3", "f 1 2 4"),
        r"oor.obj: line 4: face refers to vertex 4 .* 3 vertices",
    ),
    ("rel.obj", TRI_OBJ.replace("f 1 2 3", "f 1 2 -4"), r"rel.obj: line 4: relative face index -4"),
    ("zero.obj", TRI_OBJ.replace("f 1 2 3", "f 0 1 2"), r"zero.obj: line 4: face index 0"),
    ("oor.off", "OFF\n3 1 0\n0 0 0\n1 0 0\n0 1 0\n3 0 1 3\n", r"oor.off: line 6: face refers to vertex 3"),
    ("neg.off", "OFF\n3 1 0\n0 0 0\n1 0 0\n0 1 0\n3 0 -1 2\n", r"neg.off: line 6: face refers to vertex -1"),
    (
        "idx.off",
        "OFF\n3 1 0\n0 0 0\n1 0 0\n0 1 0\n3 0 1 1e30\n",
        r"idx.off: line 6: face index 1e\+30 is not",
    ),
    ("slash.obj", TRI_OBJ.replace("f 1 2 3", "f 1/ 2/ 3/"), r"slash.obj: line 4: '1/' is not a face corner"),
    ("huge.obj", TRI_OBJ.replace("f 1 2 3", "f 1 2 99999999999999999999"), r"huge.obj: line 4: '9+' is not"),
    (
        "oor.ply",
        PLY_HEAD.format(n=3, m=1) + "0 0 0\n1 0 0\n0 1 0\n3 0 1 9\n",
        r"oor.ply: line 13: .*vertex 9",
    ),
    ("garbled.obj", "v 0 0 0\n\x7fELF\x02\x01\nf 1 1 1\n", r"garbled.obj: line 2: binary data"),
    ("garbled2.obj", "v 0 0 0\n3.0 1.0 2.0\n", r"garbled2.obj: line 2: unexpected '3.0 1.0 2.0'"),
    ("word.obj", "v 0 0 0\nv 1 x 0\nv 0 1 0\nf 1 2 3\n", r"word.obj: line 2: 'x' is not a number"),
    ("glued.obj", "v 0 0 0\nv 1 0 0v 1 1 1\nv 0 1 0\nf 1 2 3\n", r"glued.obj: line 2: '0v' is not a number"),
    ("minus.obj", "v 0 0 0\nv 1 0-1 0\nv 0 1 0\nf 1 2 3\n", r"minus.obj: line 2: '0-1' is not a number"),
    (
        "corner.obj",
        TRI_OBJ.replace("f 1 2 3", "f 1 2/x 3"),
        r"corner.obj: line 4: '2/x' is not a face corner",
    ),
    ("float.obj", TRI_OBJ.replace("f 1 2 3", "f 1 2 3.0"), r"float.obj: line 4: '3.0' is not a face corner"),
    ("trunc.obj", TRI_OBJ[:-3], r"trunc.obj: line 4: face has 2 vertices; a face needs at least 3"),
    ("trunc2.obj", "v 0 0 0\nv 1 0 0\nv 0 1", r"trunc2.obj: line 3: a vertex needs 3 coordinates, found 2"),
    ("trunc.off", "OFF\n3 1 0\n0 0 0\n1 0 0\n0 1 0\n", r"trunc.off: the file is truncated: .*0 of 1 faces"),
    ("trunc2.off", "OFF\n3 1 0\n0 0 0\n1 0 0\n0 1 0\n3 0 1", r"trunc2.off: line 6: expected 'n i1 ... in'"),
    ("hdr.off", "OFX\n3 1 0\n", r"hdr.off: line 1: expected the counts"),
    (
        "extra.off",
        "OFF\n3 1 0\n0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n3 0 1 2\n",
        r"extra.off: line 7: unexpected content",
    ),
    (
        "trunc.ply",
        PLY_HEAD.format(n=3, m=1) + "0 0 0\n1 0 0\n",
        r"trunc.ply: the file is truncated: .*2 of the 3",
    ),
    ("hdr.ply", "ply\nformat ascii 1.0\nelement vertex 3\n", r"hdr.ply: the PLY header has no 'end_header'"),
    ("notply.ply", "solid cube\n", r"notply.ply: not a PLY file"),
    ("fmt.ply", "ply\nformat utf9 1.0\nend_header\n", r"fmt.ply: line 2: unknown PLY format"),
    (
        "cols.ply",
        PLY_HEAD.format(n=3, m=1) + "0 0\n1 0 0\n0 1 0\n3 0 1 2\n",
        r"cols.ply: line 10: .*3 values, found 2",
    ),
    (
        "mesh.stl",
        "solid\n",
        r"mesh.stl: unknown extension '.stl' \(accepted: .obj, .off, .ply; the mesh of a",
    ),
    ("mesh", "", r"cannot read mesh .*mesh: no extension \(accepted"),
]


@pytest.mark.parametrize(("name", "text", "match"), BAD_MESHES, ids=[b[0] for b in BAD_MESHES])
def test_bad_mesh_files_are_refused(tmp_path, name, text, match):
    path = write(tmp_path / name, text)
    with pytest.raises(InputError, match=match) as info:
        read_mesh(path)
    assert str(path) in str(info.value)  # the path as given


def test_missing_file_and_folder(tmp_path):
    with pytest.raises(InputError, match=r"cannot read mesh .*nope\.obj: no such file"):
        read_mesh(tmp_path / "nope.obj")
    (tmp_path / "dir.obj").mkdir()
    with pytest.raises(InputError, match=r"dir\.obj: it is a folder"):
        read_mesh(tmp_path / "dir.obj")


def test_binary_ply_truncated(tmp_path):
    V, F = tetrahedron()
    write_mesh(tmp_path / "t.ply", V, F)
    data = (tmp_path / "t.ply").read_bytes()
    (tmp_path / "cut.ply").write_bytes(data[:-5])
    with pytest.raises(InputError, match=r"cut\.ply: the file is truncated: .*4 'face' elements"):
        read_mesh(tmp_path / "cut.ply")
    (tmp_path / "cut2.ply").write_bytes(data[: data.index(b"end_header\n") + 11 + 50])
    with pytest.raises(InputError, match=r"cut2\.ply: the file is truncated: .*'vertex'"):
        read_mesh(tmp_path / "cut2.ply")


def test_binary_ply_bad_index(tmp_path):
    V, F = tetrahedron()
    write_mesh(tmp_path / "t.ply", V, F)
    data = bytearray((tmp_path / "t.ply").read_bytes())
    data[-4:] = np.array([7], "<i4").tobytes()
    (tmp_path / "t.ply").write_bytes(bytes(data))
    with pytest.raises(InputError, match=r"t\.ply: face 3: face refers to vertex 7 but there are 4"):
        read_mesh(tmp_path / "t.ply")


# ----------------------------------------------------------------------------------------------------
# writing: refusals and atomicity
# ----------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("ext", [".obj", ".off", ".ply"])
def test_write_refuses_nan_and_writes_nothing(tmp_path, ext):
    V, F = tetrahedron()
    V[2, 1] = np.nan
    with pytest.raises(InputError, match=rf"cannot write mesh .*m\{ext}: .*NaN or Inf"):
        write_mesh(tmp_path / f"m{ext}", V, F)
    with pytest.raises(InputError, match="refers to vertex 9"):
        write_mesh(tmp_path / f"m{ext}", tetrahedron()[0], [[0, 1, 9]])
    assert list(tmp_path.iterdir()) == []


def test_write_refuses_unknown_extension_and_bad_folders(tmp_path):
    V, F = tetrahedron()
    with pytest.raises(InputError, match=r"cannot write mesh .*m\.stl: unknown extension '\.stl'"):
        write_mesh(tmp_path / "m.stl", V, F)
    with pytest.raises(InputError, match=r"folder .*no-such-dir does not exist"):
        write_mesh(tmp_path / "no-such-dir" / "m.obj", V, F)
    (tmp_path / "afile").write_text("x")
    with pytest.raises(InputError, match=r"afile is not a folder"):
        write_mesh(tmp_path / "afile" / "m.obj", V, F)
    (tmp_path / "m.obj").mkdir()
    with pytest.raises(InputError, match=r"m\.obj: it is a folder"):
        write_mesh(tmp_path / "m.obj", V, F)


@pytest.mark.skipif(not hasattr(os, "geteuid") or os.geteuid() == 0, reason="root can write anywhere")
def test_write_refuses_read_only_folder(tmp_path):
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o555)
    try:
        with pytest.raises(InputError, match=r"folder .*ro is not writable"):
            write_mesh(ro / "m.obj", *tetrahedron())
    finally:
        ro.chmod(0o755)


def test_write_refuses_unwritable_folder_even_as_root(tmp_path, monkeypatch):
    """Root ignores permission bits, so simulate the refusal at both places it can show up."""
    monkeypatch.setattr(_atomic.os, "access", lambda *a, **k: False)
    with pytest.raises(InputError, match=r"cannot write .*m\.obj: folder .* is not writable"):
        write_mesh(tmp_path / "m.obj", *tetrahedron())
    monkeypatch.undo()

    def denied(*a, **k):
        raise PermissionError(13, "Permission denied")

    monkeypatch.setattr(_atomic.tempfile, "mkstemp", denied)
    with pytest.raises(InputError, match=r"cannot write .*c\.npz: folder .* is not writable"):
        save_correspondence(tmp_path / "c.npz", *tetrahedron(), *tetrahedron(), [[0, 0]], {})
    assert list(tmp_path.iterdir()) == []


def test_atomic_write_failure_leaves_no_file_and_keeps_the_old_one(tmp_path, monkeypatch):
    target = tmp_path / "out.txt"
    with pytest.raises(RuntimeError, match="boom"):
        with atomic_write(target) as f:
            f.write("partial")
            raise RuntimeError("boom")
    assert list(tmp_path.iterdir()) == []

    target.write_text("old content")
    V, F = tetrahedron()

    def failing_fsync(fd):
        raise OSError("disk on fire")

    monkeypatch.setattr(_atomic.os, "fsync", failing_fsync)
    for ext in (".obj", ".ply"):
        old = tmp_path / f"old{ext}"
        old.write_text("old content")
        with pytest.raises(InputError, match=rf"^cannot write {old}: disk on fire$"):
            write_mesh(old, V, F)
        assert old.read_text() == "old content"
    with pytest.raises(InputError, match=rf"^cannot write {target}: disk on fire$"):
        with atomic_write(target) as f:
            f.write("new content")
    assert target.read_text() == "old content"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["old.obj", "old.ply", "out.txt"]


def test_atomic_write_success_text_and_binary_and_permissions(tmp_path):
    target = tmp_path / "a.json"
    with atomic_write(target) as f:
        f.write("héllo\n")
    assert target.read_bytes() == "héllo\n".encode()
    umask = os.umask(0o022)
    os.umask(umask)
    assert target.stat().st_mode & 0o777 == 0o666 & ~umask  # as open() would do, not mkstemp's 0o600
    target.chmod(0o640)
    with atomic_write(target, "wb") as f:
        f.write(b"\x00\x01")
    assert target.read_bytes() == b"\x00\x01"
    assert target.stat().st_mode & 0o777 == 0o640
    with pytest.raises(InputError, match="mode should be"):
        with atomic_write(target, "a"):
            pass
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.json"]


# ----------------------------------------------------------------------------------------------------
# pose sequences
# ----------------------------------------------------------------------------------------------------


def test_read_poses(tmp_path):
    V, F = icosahedron()
    paths = []
    for t in range(3):
        paths.append(tmp_path / f"pose-{t}.obj")
        write_mesh(paths[-1], V * (t + 1), F)
    P = read_poses(paths, V, F)
    assert P.shape == (3, 12, 3) and same_bits(P[2], V * 3)


def test_read_poses_refusals(tmp_path):
    V, F = icosahedron()
    write_mesh(tmp_path / "ok.obj", V, F)
    write_mesh(tmp_path / "horse-03.obj", V[:11], F[F.max(axis=1) < 11])
    with pytest.raises(InputError, match=r"horse-03\.obj has 11 vertices but the rest pose has 12"):
        read_poses([tmp_path / "ok.obj", tmp_path / "horse-03.obj"], V, F)
    G = F.copy()
    G[17] = G[17, [1, 0, 2]]
    write_mesh(tmp_path / "horse-04.obj", V, G)
    got, want = tuple(G[17].tolist()), tuple(F[17].tolist())
    msg = re.escape(f"horse-04.obj: face 17 is {got} but the rest pose has {want}")
    with pytest.raises(InputError, match=msg):
        read_poses([tmp_path / "horse-04.obj"], V, F)
    write_mesh(tmp_path / "horse-05.obj", V, F[:-1])
    with pytest.raises(InputError, match=r"horse-05\.obj has 19 faces but the target reference has 20"):
        read_poses([tmp_path / "horse-05.obj"], V, F, names=("target pose", "target reference"))
    with pytest.raises(InputError, match="no target pose files given"):
        read_poses([], V, F, names=("target pose", "target reference"))
    with pytest.raises(InputError, match=r"missing\.obj: no such file"):
        read_poses([tmp_path / "missing.obj"], V, F)


def test_expand_pose_args(tmp_path):
    for i in (1, 2, 10, 11):
        (tmp_path / f"frame-{i}.obj").write_text("")
    (tmp_path / "b[1].obj").write_text("")
    got = expand_pose_args([str(tmp_path / "frame-*.obj")])
    assert [p.name for p in got] == ["frame-1.obj", "frame-2.obj", "frame-10.obj", "frame-11.obj"]
    explicit = [str(tmp_path / "frame-10.obj"), str(tmp_path / "frame-2.obj"), str(tmp_path / "b[1].obj")]
    assert [str(p) for p in expand_pose_args(explicit)] == explicit  # given order, literal brackets
    with pytest.raises(InputError, match=r"the pattern .*nothing-\*\.obj matches no files"):
        expand_pose_args([str(tmp_path / "nothing-*.obj")])
    with pytest.raises(InputError, match=r"frame-2\.obj is given twice"):
        expand_pose_args([str(tmp_path / "frame-2.obj"), str(tmp_path / "frame-?.obj")])
    with pytest.raises(InputError, match=r"gone\.obj: no such file"):
        expand_pose_args([str(tmp_path / "gone.obj")])
    # a folder: its mesh files (not other files, not sub-folders), as its pattern would give them
    (tmp_path / "notes.txt").write_text("")
    (tmp_path / "sub.obj").mkdir()
    folder = expand_pose_args([tmp_path])
    assert set(folder) == set(expand_pose_args([str(tmp_path / "*.obj")]))
    assert [p.name for p in folder] == [
        "b[1].obj",
        "frame-1.obj",
        "frame-2.obj",
        "frame-10.obj",
        "frame-11.obj",
    ]
    (tmp_path / "empty").mkdir()
    with pytest.raises(InputError, match=r"pose folder .*empty holds no mesh files \(\.obj"):
        expand_pose_args([tmp_path / "empty"])
    with pytest.raises(InputError, match="no pose files given"):
        expand_pose_args([])


# ----------------------------------------------------------------------------------------------------
# correspondence files
# ----------------------------------------------------------------------------------------------------


@pytest.fixture
def corr_file(tmp_path):
    Vs, Fs = tetrahedron()
    Vt, Ft = icosahedron()
    pairs = np.array([[0, 0], [1, 5], [3, 19], [3, 2]])
    path = tmp_path / "c.corr"  # no .npz: the name is kept as given
    params = {"w_smooth": np.float64(1.0), "iters": np.int64(4), "markers": Path("m.txt"), "ws": np.arange(2)}
    save_correspondence(path, Vs, Fs, Vt, Ft, pairs, params)
    return path, (Vs, Fs, Vt, Ft, pairs)


def resave(src: Path, dst: Path, **changes) -> Path:
    with np.load(src) as z:
        d = {k: z[k] for k in z.files}
    d.update(changes)
    for k in [k for k, v in d.items() if v is None]:
        del d[k]
    with open(dst, "wb") as f:
        np.savez(f, **d)
    return dst


def test_correspondence_round_trip(corr_file):
    path, (Vs, Fs, Vt, Ft, pairs) = corr_file
    assert sorted(p.name for p in path.parent.iterdir()) == ["c.corr"]
    c = load_correspondence(path)
    assert isinstance(c, CorrespondenceFile)
    assert same_bits(c.V_src, Vs) and same_bits(c.V_tgt, Vt)
    assert np.array_equal(c.F_src, Fs) and np.array_equal(c.F_tgt, Ft) and c.F_src.dtype == np.int64
    assert np.array_equal(c.pairs, pairs) and c.pairs.dtype == np.int64 and c.pairs.shape == (4, 2)
    assert c.params == {"w_smooth": 1.0, "iters": 4, "markers": "m.txt", "ws": [0, 1]}
    assert c.version == 1 and c.hash_src == mesh_hash(Vs, Fs) and c.hash_tgt == mesh_hash(Vt, Ft)
    with np.load(path) as z:
        assert str(z["format"]) == "deftransfer-correspondence" and int(z["version"]) == 1
        assert set(z.files) == set(
            "format version V_src F_src V_tgt F_tgt pairs hash_src hash_tgt params_json".split()
        )
    with pytest.raises(dataclasses.FrozenInstanceError):
        c.version = 2
    check_mesh_matches(c, Vs, Fs, "source")
    check_mesh_matches(c, Vt.tolist(), Ft, "target", "ico.obj")


def test_mesh_hash():
    V, F = tetrahedron()
    h = mesh_hash(V, F)
    assert len(h) == 64 and h == mesh_hash(V.tolist(), F.astype(np.int32))
    assert h != mesh_hash(V, F[:, [1, 0, 2]])
    W = V.copy()
    W[0, 0] = np.nextafter(W[0, 0], 2)
    assert h != mesh_hash(W, F)
    assert mesh_hash(np.zeros((3, 3)), [[0, 1, 2]]) != mesh_hash(np.zeros((3, 3)), [[0, 1, 2], [0, 1, 2]])


def test_check_mesh_matches_says_what_differs(corr_file):
    path, (Vs, Fs, Vt, Ft, _) = corr_file
    c = load_correspondence(path)
    base = r"tgt\.obj is not the target mesh this correspondence \(.*c\.corr\) was computed for "
    base += r"\(hash mismatch: "
    with pytest.raises(InputError, match=base + "vertex count differs: 11 here, 12"):
        check_mesh_matches(c, Vt[:11], Ft[Ft.max(axis=1) < 11], "target", "tgt.obj")
    with pytest.raises(InputError, match=base + "face count differs: 19 here, 20"):
        check_mesh_matches(c, Vt, Ft[:-1], "target", "tgt.obj")
    G = Ft.copy()
    G[3] = G[3, [2, 0, 1]]
    with pytest.raises(InputError, match=base + r"faces differ: face 3 is"):
        check_mesh_matches(c, Vt, G, "target", "tgt.obj")
    W = Vt.copy()
    W[5] += 1e-9
    with pytest.raises(
        InputError, match=base + r"positions differ: 1 vertices differ, the most by 1e-09 \(vertex 5\)"
    ):
        check_mesh_matches(c, W, Ft, "target", "tgt.obj")
    with pytest.raises(InputError, match=r"the given source mesh is not the source mesh"):
        check_mesh_matches(c, Vt, Ft, "source")
    with pytest.raises(InputError, match="role should be"):
        check_mesh_matches(c, Vt, Ft, "reference")


def test_load_correspondence_refusals(tmp_path, corr_file):
    path, (Vs, Fs, Vt, Ft, pairs) = corr_file
    with pytest.raises(InputError, match=r"cannot load correspondence .*none\.npz: no such file"):
        load_correspondence(tmp_path / "none.npz")
    (tmp_path / "garbage.npz").write_bytes(b"this is not a zip file at all")
    with pytest.raises(
        InputError, match=r"garbage\.npz: not an \.npz correspondence file \(not a zip archive\)"
    ):
        load_correspondence(tmp_path / "garbage.npz")
    data = path.read_bytes()
    (tmp_path / "cut.npz").write_bytes(data[: len(data) // 2])
    with pytest.raises(InputError, match=r"cut\.npz: the file is corrupt"):
        load_correspondence(tmp_path / "cut.npz")
    (tmp_path / "pickle.npz").write_bytes(pickle.dumps({"V_src": 1}))
    with pytest.raises(InputError, match=r"pickle\.npz: it contains pickled objects, which are never loaded"):
        load_correspondence(tmp_path / "pickle.npz")
    obj = np.array([{"evil": True}, None], dtype=object)
    with open(tmp_path / "obj.npz", "wb") as f:
        keys = "V_src F_src V_tgt F_tgt pairs hash_src hash_tgt params_json".split()
        entries = {k: obj for k in keys}
        np.savez(
            f,
            format=np.array("deftransfer-correspondence"),
            version=np.array(1),
            allow_pickle=True,
            **entries,
        )
    with pytest.raises(InputError, match=r"obj\.npz: it contains pickled objects, which are never loaded"):
        load_correspondence(tmp_path / "obj.npz")
    with pytest.raises(
        InputError, match=r"v7\.npz: version 7 is not supported \(this deftransfer reads version 1\)"
    ):
        load_correspondence(resave(path, tmp_path / "v7.npz", version=np.array(7)))
    with pytest.raises(InputError, match=r"fmt\.npz: its format is 'something-else'"):
        load_correspondence(resave(path, tmp_path / "fmt.npz", format=np.array("something-else")))
    with pytest.raises(InputError, match=r"nofmt\.npz: not a deftransfer correspondence file \(no 'format'"):
        load_correspondence(resave(path, tmp_path / "nofmt.npz", format=None))
    with pytest.raises(InputError, match=r"nopairs\.npz: it lacks the entries pairs, params_json"):
        load_correspondence(resave(path, tmp_path / "nopairs.npz", pairs=None, params_json=None))
    W = Vt.copy()
    W[0, 0] += 1e-12
    with pytest.raises(InputError, match=r"tamper\.npz: the stored target mesh does not match its hash"):
        load_correspondence(resave(path, tmp_path / "tamper.npz", V_tgt=W))
    with pytest.raises(InputError, match=r"tamperF\.npz: the stored source mesh does not match its hash"):
        load_correspondence(resave(path, tmp_path / "tamperF.npz", F_src=Fs[:, [1, 0, 2]]))
    bad_pairs = pairs.copy()
    bad_pairs[2, 1] = 20
    with pytest.raises(
        InputError, match=r"range\.npz: pairs row 2 refers to target face 20 but there are 20"
    ):
        load_correspondence(resave(path, tmp_path / "range.npz", pairs=bad_pairs))
    with pytest.raises(InputError, match=r"json\.npz: params_json is not valid JSON"):
        load_correspondence(resave(path, tmp_path / "json.npz", params_json=np.array("{nope")))


def test_save_correspondence_refusals(tmp_path):
    Vs, Fs = tetrahedron()
    with pytest.raises(InputError, match="pairs row 0 refers to source face 4"):
        save_correspondence(tmp_path / "c.npz", Vs, Fs, Vs, Fs, [[4, 0]], {})
    with pytest.raises(InputError, match="params cannot be stored as JSON"):
        save_correspondence(tmp_path / "c.npz", Vs, Fs, Vs, Fs, [[0, 0]], {"f": object()})
    with pytest.raises(InputError, match=r"folder .*nowhere does not exist"):
        save_correspondence(tmp_path / "nowhere" / "c.npz", Vs, Fs, Vs, Fs, [[0, 0]], {})
    assert list(tmp_path.iterdir()) == []


# ----------------------------------------------------------------------------------------------------
# triangle pairs text files
# ----------------------------------------------------------------------------------------------------


def test_read_triangle_pairs(tmp_path):
    P = read_triangle_pairs(write(tmp_path / "p.txt", "# src tgt\n0 5\n\n1 6   # c\r\n2\t7\n"))
    assert P.dtype == np.int64 and P.tolist() == [[0, 5], [1, 6], [2, 7]]
    cases = [
        ("odd.txt", "0 1\n2 3 4\n", r"odd\.txt: line 2: expected 2 fields .* found 3"),
        ("one.txt", "0 1\n2\n", r"one\.txt: line 2: expected 2 fields .* found 1"),
        ("float.txt", "0 1\n2 3.5\n", r"float\.txt: line 2: '3\.5' is not an integer"),
        ("word.txt", "0 1\n\n2 x\n", r"word\.txt: line 3: 'x' is not an integer"),
        ("neg.txt", "0 1\n-2 3\n", r"neg\.txt: line 2: negative triangle index -2"),
        ("empty.txt", "# nothing\n", r"empty\.txt: the file holds no pairs"),
    ]
    for name, text, match in cases:
        with pytest.raises(InputError, match=match):
            read_triangle_pairs(write(tmp_path / name, text))
    with pytest.raises(InputError, match=r"gone\.txt: no such file"):
        read_triangle_pairs(tmp_path / "gone.txt")


@pytest.mark.skipif(not PAIRS.exists(), reason="shared marker data not available")
def test_read_real_triangle_pairs():
    P = read_triangle_pairs(PAIRS)
    assert P.shape == (49793, 2)
    assert np.array_equal(P, np.loadtxt(PAIRS, dtype=np.int64))
