"""The io package's format registry: every mesh format goes through it, and a new one is one entry."""

import numpy as np
import pytest

import deftransfer.io
from _meshes import tetrahedron
from deftransfer._checks import InputError
from deftransfer.io import MESH_EXTENSIONS, _dispatch, read_mesh, write_mesh


def test_public_surface_is_importable_and_complete():
    for name in deftransfer.io.__all__:
        assert getattr(deftransfer.io, name) is not None
    assert MESH_EXTENSIONS == tuple(_dispatch._FORMATS)


@pytest.mark.parametrize("ext", MESH_EXTENSIONS)
def test_each_registered_format_round_trips_exactly(ext, tmp_path):
    V, F = tetrahedron()
    rng = np.random.default_rng(3)
    V = V + rng.normal(0, 1e-3, V.shape)
    write_mesh(tmp_path / f"m{ext.upper()}", V, F)
    V2, F2 = read_mesh(tmp_path / f"m{ext.upper()}")
    assert np.array_equal(V2, V) and np.array_equal(F2, F)


def _read_xyz(data, shown, polygons):
    n, *rest = data.split(b"\n", 1)
    vals = np.array(rest[0].split(), float)
    k = int(n)
    return vals[: 3 * k].reshape(k, 3), vals[3 * k :].astype(np.int64).reshape(-1, 3)


def _write_xyz(shown, V, F):
    with deftransfer.io.atomic_write(shown) as f:
        f.write(f"{V.shape[0]}\n" + " ".join(map(repr, V.ravel().tolist() + F.ravel().tolist())) + "\n")


def test_a_new_format_is_one_registry_entry(monkeypatch, tmp_path):
    V, F = tetrahedron()
    with pytest.raises(InputError, match=r"unknown extension '\.xyz' \(accepted: \.obj, \.off, \.ply\)$"):
        write_mesh(tmp_path / "m.xyz", V, F)
    formats = dict(_dispatch._FORMATS, **{".xyz": _dispatch._MeshFormat(_read_xyz, _write_xyz)})
    monkeypatch.setattr(_dispatch, "_FORMATS", formats)
    write_mesh(tmp_path / "m.xyz", V, F)
    V2, F2 = read_mesh(tmp_path / "m.xyz")
    assert np.array_equal(V2, V) and np.array_equal(F2, F)
    with pytest.raises(
        InputError, match=r"\(accepted: \.obj, \.off, \.ply, \.xyz; the mesh of a set or sequence: "
    ):
        read_mesh(tmp_path / "m.stl")
