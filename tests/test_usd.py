"""USD sequences and blendshape sets: round trips through our reader, USD's own validators, the
expected time samples read with pxr directly, malformed files refused with one-line errors.

USD stores float32: positions read back within half a float32 ulp, |Δ| ≤ 2⁻²⁴ · max|coordinate|
(checked with a factor 2 of slack)."""

from __future__ import annotations

import os

import numpy as np
import pytest

pytest.importorskip("pxr")

from pxr import Sdf, Usd, UsdGeom, UsdSkel, Vt  # noqa: E402

from _meshes import bend, icosphere  # noqa: E402
from _validators import usd_errors  # noqa: E402
from deftransfer import geometry as geo  # noqa: E402
from deftransfer.errors import InputError  # noqa: E402
from deftransfer.io.usd import (  # noqa: E402
    read_usd_blendshapes,
    read_usd_sequence,
    write_usd_blendshapes,
    write_usd_sequence,
)

F32 = 2.0**-24


def _frames(rng, T=4):
    V, F = icosphere(2)
    X = np.stack([bend(V, a) for a in np.linspace(-0.5, 0.5, T)]) + 0.01 * rng.normal(size=(T, *V.shape))
    return V, F, X


def _f32_tol(X):
    return 2 * F32 * np.abs(X).max()


@pytest.mark.parametrize("ext", ["usda", "usdc", "usd"])
def test_sequence_round_trip_time_samples_and_validator(tmp_path, rng, ext):
    V, F, X = _frames(rng)
    p = tmp_path / f"seq.{ext}"
    names = ["a", "b-2", "c 3", "d"]
    write_usd_sequence(p, X, F, names, fps=30, start_frame=101, V_rest=V, meta={"source": ["x.obj"]})
    assert usd_errors(p) == []
    Y, F2, got_names, info = read_usd_sequence(p)
    assert np.abs(Y - X).max() <= _f32_tol(X)
    assert np.array_equal(F2, F) and got_names == names
    assert info["fps"] == 30 and info["start_frame"] == 101 and info["meta"]["source"] == ["x.obj"]
    # Independently, with pxr: the samples sit at 101..104, the default points are the rest pose.
    stage = Usd.Stage.Open(str(p))
    assert stage.GetTimeCodesPerSecond() == 30 and stage.GetFramesPerSecond() == 30
    assert (stage.GetStartTimeCode(), stage.GetEndTimeCode()) == (101, 104)
    mesh = UsdGeom.Mesh(stage.GetDefaultPrim().GetChildren()[0])
    pts = mesh.GetPointsAttr()
    assert list(pts.GetTimeSamples()) == [101.0, 102.0, 103.0, 104.0]
    assert np.abs(np.asarray(pts.Get(103), dtype=np.float64) - X[2]).max() <= _f32_tol(X)
    assert np.abs(np.asarray(pts.Get(Usd.TimeCode.Default()), dtype=np.float64) - V).max() <= _f32_tol(V)
    ext_ = np.asarray(mesh.GetExtentAttr().Get(102), dtype=np.float64)
    assert np.allclose(ext_, [X[1].min(axis=0), X[1].max(axis=0)], atol=_f32_tol(X))
    assert np.array_equal(np.asarray(mesh.GetFaceVertexIndicesAttr().Get()).reshape(-1, 3), F)


def test_sequence_inputs_untouched_and_default_names(tmp_path, rng):
    V, F, X = _frames(rng, 2)
    copies = X.copy(), F.copy()
    write_usd_sequence(tmp_path / "s.usdc", X, F)
    assert np.array_equal(X, copies[0]) and np.array_equal(F, copies[1])
    assert read_usd_sequence(tmp_path / "s.usdc")[2] == ["frame-0001", "frame-0002"]


@pytest.mark.parametrize("tol", [0.0, 1e-6, 1e-2])
def test_blendshapes_sparse_round_trip_and_validator(tmp_path, rng, tol):
    V, F = icosphere(2)
    D = np.zeros((3, *V.shape))
    D[0, :10] = rng.normal(size=(10, 3)) * 0.1
    D[1] = bend(V, 0.3) - V
    D[2, 5] = [0, 0, 1e-9]  # below every tolerance but 0
    names = ["jawOpen", "mouth smile-left", "tiny"]
    p = tmp_path / "set.usda"
    out = write_usd_blendshapes(p, V, F, D, names, sparse_tol=tol)
    assert usd_errors(p) == []
    diag = geo.bounding_box_diagonal(V)
    expected = [int((np.linalg.norm(d, axis=1) > tol * diag).sum()) for d in D]
    assert out["n_offsets"] == expected
    N, F2, D2, got, _ = read_usd_blendshapes(p)
    assert got == names and np.array_equal(F2, F)
    assert np.abs(N - V).max() <= _f32_tol(V)
    # Left-out offsets are at most tol · diagonal long; stored ones are float32-rounded.
    assert np.linalg.norm(D2 - D, axis=2).max() <= tol * diag + np.sqrt(3) * _f32_tol(D)
    # Independently: each shape prim's pointIndices are exactly the vertices above the threshold.
    stage = Usd.Stage.Open(str(p))
    mesh = stage.GetDefaultPrim().GetChildren()[0]
    targets = UsdSkel.BindingAPI(mesh).GetBlendShapeTargetsRel().GetTargets()
    for k, t in enumerate(targets):
        idx = np.asarray(UsdSkel.BlendShape(stage.GetPrimAtPath(t)).GetPointIndicesAttr().Get())
        assert np.array_equal(idx, np.flatnonzero(np.linalg.norm(D[k], axis=1) > tol * diag))


def test_validator_finds_errors_in_a_broken_layer(tmp_path):
    """The validator is able to fail: skel:blendShapes on a mesh without the binding API is an error."""
    stage = Usd.Stage.CreateNew(str(tmp_path / "bad.usda"))
    mesh = UsdGeom.Mesh.Define(stage, "/Mesh")
    mesh.GetPrim().CreateAttribute("skel:blendShapes", Sdf.ValueTypeNames.TokenArray).Set(["a"])
    stage.GetRootLayer().Save()
    assert usd_errors(tmp_path / "bad.usda") != []


def _tet_stage(path, **kw):
    """A tetrahedron mesh layer with deliberate faults chosen by ``kw``."""
    stage = Usd.Stage.CreateNew(str(path))
    if kw.get("no_mesh"):
        UsdGeom.Xform.Define(stage, "/Root")
        stage.GetRootLayer().Save()
        return
    m = UsdGeom.Mesh.Define(stage, "/Root")
    F = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])
    counts = [4, 3, 3, 3] if kw.get("quad") else [3, 3, 3, 3]
    idx = np.r_[F.ravel(), 2] if kw.get("quad") else F.ravel()
    m.CreateFaceVertexCountsAttr(Vt.IntArray(counts))
    m.CreateFaceVertexIndicesAttr(Vt.IntArray([int(i) for i in idx]))
    P = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], np.float32)
    pts = m.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(P))
    pts.Set(Vt.Vec3fArray.FromNumpy(P), 1)
    pts.Set(Vt.Vec3fArray.FromNumpy(P[:3] if kw.get("shrink") else P * 2), 2)
    if kw.get("retopo"):
        m.GetFaceVertexIndicesAttr().Set(Vt.IntArray([int(i) for i in F[::-1].ravel()]), 2)
    if kw.get("shapes"):
        UsdSkel.BindingAPI.Apply(m.GetPrim())
        b = UsdSkel.BlendShape.Define(stage, "/Root/s")
        b.CreateOffsetsAttr(Vt.Vec3fArray.FromNumpy(np.ones((1, 3), np.float32)))
        b.CreatePointIndicesAttr(Vt.IntArray([kw.get("index", 0)]))
        UsdSkel.BindingAPI(m.GetPrim()).CreateBlendShapesAttr(Vt.TokenArray(kw["shapes"]))
        UsdSkel.BindingAPI(m.GetPrim()).CreateBlendShapeTargetsRel().SetTargets([b.GetPath()])
    stage.GetRootLayer().Save()


@pytest.mark.parametrize(
    "kw, reader, match",
    [
        ({"no_mesh": True}, read_usd_sequence, "has no mesh"),
        ({"retopo": True}, read_usd_sequence, "changes its topology over time"),
        ({"shrink": True}, read_usd_sequence, "changes its topology over time"),
        ({"quad": True}, read_usd_sequence, "face 0 has 4 corners"),
        ({}, read_usd_blendshapes, "no mesh has blend shapes"),
        ({"shapes": ["a"], "index": 9}, read_usd_blendshapes, "refers to point 9 of 4"),
        ({"shapes": ["a", "b"]}, read_usd_blendshapes, "names 2 blend shapes but has 1"),
    ],
)
def test_malformed_usd_refused(tmp_path, kw, reader, match):
    p = tmp_path / "bad.usda"
    _tet_stage(p, **kw)
    with pytest.raises(InputError, match=match) as exc:
        reader(p)
    assert str(p) in str(exc.value) and "\n" not in str(exc.value)


def test_not_usd_and_missing_file(tmp_path):
    p = tmp_path / "junk.usda"
    p.write_text("this is not a layer\n")
    with pytest.raises(InputError, match="junk.usda: not a USD layer"):
        read_usd_sequence(p)
    with pytest.raises(InputError, match="no such file"):
        read_usd_sequence(tmp_path / "none.usdc")


def test_failed_write_leaves_the_old_file_and_no_temporary(tmp_path, rng, monkeypatch):
    V, F, X = _frames(rng, 2)
    p = tmp_path / "s.usdc"
    write_usd_sequence(p, X, F)
    before = p.read_bytes()

    def boom(*a, **k):
        raise OSError("disk full")

    monkeypatch.setattr(os, "replace", boom)
    with pytest.raises(InputError, match=rf"^cannot write {p}: disk full$"):
        write_usd_sequence(p, 2 * X, F)
    assert p.read_bytes() == before
    assert sorted(os.listdir(tmp_path)) == ["s.usdc"]


def test_mistyped_points_are_a_one_line_error(tmp_path):
    p = tmp_path / "mistyped.usda"
    p.write_text(
        '#usda 1.0\ndef Mesh "Root"\n{\n    int[] faceVertexCounts = [3]\n'
        "    int[] faceVertexIndices = [0, 1, 2]\n    float[] points = [0, 1, 2, 3]\n}\n"
    )
    with pytest.raises(InputError, match="mistyped.usda: ") as exc:
        read_usd_sequence(p)
    assert "\n" not in str(exc.value)


def test_crate_export_is_atomic_keeps_permissions_and_fits_name_max(tmp_path, rng, monkeypatch):
    """The crate is exported beside the destination and renamed onto it: an existing file's mode is
    kept, a new one gets 0o666 minus the umask, a name of NAME_MAX bytes works (USD's own temporary
    name beside ours fits), and a failed export leaves the old file and no temporary."""
    from deftransfer.io import _atomic

    V, F, X = _frames(rng, 2)
    p = tmp_path / "s.usdc"
    p.write_bytes(b"PXR-USDC")
    os.chmod(p, 0o640)
    write_usd_sequence(p, X, F)
    assert os.stat(p).st_mode & 0o777 == 0o640 and np.abs(read_usd_sequence(p)[0] - X).max() <= _f32_tol(X)
    fresh = tmp_path / "new.usd"
    write_usd_sequence(fresh, X, F)
    assert os.stat(fresh).st_mode & 0o777 == 0o666 & ~_atomic._umask()
    longest = tmp_path / ("x" * (_atomic.name_max(tmp_path) - len(".usdc")) + ".usdc")
    write_usd_sequence(longest, X, F)
    assert read_usd_sequence(longest)[0].shape == X.shape
    before = p.read_bytes()
    monkeypatch.setattr(Sdf.Layer, "Export", lambda self, path, *a, **k: False)
    with pytest.raises(InputError, match=r"s\.usdc: USD could not export the layer"):
        write_usd_sequence(p, 2 * X, F)
    assert p.read_bytes() == before
    assert sorted(os.listdir(tmp_path)) == sorted(["s.usdc", "new.usd", longest.name])


def _both_readers(p):
    """(layer reading, stage reading) of a sequence file, each as (X, F, samples, fps, meta)."""
    from deftransfer.io import usd

    layers = usd._open_layers(str(p))
    fast, slow = usd._layer_sequence(layers[0]), usd._stage_sequence(str(p), layers)
    return fast, slow


@pytest.mark.parametrize("ext", ["usdc", "usda"])
@pytest.mark.parametrize("T", [1, 3])
def test_plain_layer_reading_equals_the_stage(tmp_path, rng, ext, T):
    """A layer deftransfer wrote is read from its specs, and exactly as the composed stage reads it:
    frames, faces, time samples, frame rate and custom data."""
    V, F, X = _frames(rng, T)
    p = tmp_path / f"s.{ext}"
    write_usd_sequence(p, X, F, [f"f{i}" for i in range(T)], fps=12, start_frame=5, V_rest=V)
    fast, slow = _both_readers(p)
    assert fast is not None
    assert np.array_equal(fast[0], slow[0]) and np.array_equal(fast[1], slow[1])
    assert list(fast[2]) == list(slow[2]) == [5.0 + t for t in range(T)] and fast[3] == slow[3] == 12.0
    assert dict(fast[4]) == dict(slow[4])


def test_composed_or_unusual_layers_are_read_through_the_stage(tmp_path, rng):
    """Sublayers, references, inactive prims and points without time samples are left to the stage:
    the layer reader declines and read_usd_sequence gives what the stage composes."""
    V, F, X = _frames(rng, 2)
    write_usd_sequence(tmp_path / "inner.usda", X, F)
    outer = Sdf.Layer.CreateNew(str(tmp_path / "outer.usda"))
    outer.subLayerPaths.append("inner.usda")
    outer.Save()
    ref = Usd.Stage.CreateNew(str(tmp_path / "ref.usda"))
    ref.DefinePrim("/Asset").GetReferences().AddReference("inner.usda", "/Root")
    ref.GetRootLayer().Save()
    fast_in, _ = _both_readers(tmp_path / "inner.usda")
    for name in ("outer.usda", "ref.usda"):
        fast, slow = _both_readers(tmp_path / name)
        assert fast is None and np.array_equal(slow[0], fast_in[0])
        assert np.abs(read_usd_sequence(tmp_path / name)[0] - X).max() <= _f32_tol(X)
    stage = Usd.Stage.Open(str(tmp_path / "inner.usda"))
    extra = UsdGeom.Mesh.Define(stage, "/Root/Extra")
    extra.GetPrim().SetActive(False)
    stage.GetRootLayer().Export(str(tmp_path / "inactive.usda"))
    assert _both_readers(tmp_path / "inactive.usda")[0] is None
    assert np.abs(read_usd_sequence(tmp_path / "inactive.usda")[0] - X).max() <= _f32_tol(X)


def test_reading_a_plain_layer_does_not_import_usd(tmp_path, rng):
    """The transfer's USD input is read without pxr.Usd (its import and schema registry)."""
    import subprocess
    import sys

    V, F, X = _frames(rng, 2)
    write_usd_sequence(tmp_path / "s.usdc", X, F)
    code = (
        "import sys; from deftransfer.io.usd import read_usd_sequence; "
        f"X = read_usd_sequence({str(tmp_path / 's.usdc')!r})[0]; "
        "assert X.shape[0] == 2 and 'pxr.Usd' not in sys.modules and 'pxr.Sdf' in sys.modules"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


def test_every_extent_sample_is_its_frames_bounding_box(tmp_path, rng):
    """Each frame's extent, read back with pxr, is exactly the min and max of that frame's stored
    (float32) points, and equals UsdGeom's own extent computation."""
    V, F, X = _frames(rng, 5)
    write_usd_sequence(tmp_path / "s.usdc", X, F)
    stage = Usd.Stage.Open(str(tmp_path / "s.usdc"))
    mesh = UsdGeom.Mesh(stage.GetDefaultPrim().GetChildren()[0])
    for t in mesh.GetPointsAttr().GetTimeSamples():
        P = np.asarray(mesh.GetPointsAttr().Get(t))
        box = np.asarray(mesh.GetExtentAttr().Get(t))
        assert np.array_equal(box, np.stack([P.min(axis=0), P.max(axis=0)]))
        assert np.array_equal(box, np.asarray(UsdGeom.PointBased.ComputeExtent(mesh.GetPointsAttr().Get(t))))
