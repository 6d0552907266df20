"""One-file sequences and blendshape sets: the .npz archive (read back with plain numpy too), the
sequence and set dispatch, ``deftransfer transfer`` into and out of one file, ``deftransfer
blendshapes`` for every kind of set, self-transfer of a set, bad input refused with nothing written,
and on the real face data: a set transfers exactly as the same shapes transferred as poses."""

from __future__ import annotations

import json
import os
import re
from pathlib import Path

import numpy as np
import pytest

from _data import SHARED_DATA  # noqa: E402
from _meshes import bend, icosphere
from deftransfer import geometry as geo
from deftransfer.cli import main
from deftransfer.errors import InputError
from deftransfer.io import check_output_path, load_correspondence, read_mesh, save_correspondence, write_mesh
from deftransfer.io.npzseq import read_npz_sequence, write_npz_sequence
from deftransfer.io.sequences import (
    BlendshapeSet,
    load_sequence,
    output_kind,
    read_blendshapes,
    read_sequence,
    write_blendshapes,
    write_sequence,
)
from deftransfer.transfer import DeformationTransfer

F32 = 2.0**-24


def run(capsys, *argv):
    code = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


@pytest.fixture
def corr(tmp_path):
    """A sphere → ellipsoid correspondence (identity pairs), its meshes and three source poses."""
    Vs, Fs = icosphere(2, (1.0, 0.8, 0.6))
    Vt, Ft = icosphere(2, (1.1, 0.75, 0.6))
    P = np.c_[np.arange(len(Fs)), np.arange(len(Fs))]
    save_correspondence(tmp_path / "c.npz", Vs, Fs, Vt, Ft, P, {"method": "test"})
    X = np.stack([bend(Vs, a) for a in (0.2, -0.3, 0.5)])
    for i, Xi in enumerate(X, start=1):
        write_mesh(tmp_path / f"pose-{i}.obj", Xi, Fs)
    return tmp_path, (Vs, Fs, Vt, Ft, P), X


# ----------------------------------------------------------------------------------------------------
# the .npz archive
# ----------------------------------------------------------------------------------------------------


def test_npz_round_trip_exact_and_plain_numpy_readable(tmp_path, rng):
    V, F = icosphere(1)
    X = V + rng.normal(size=(3, *V.shape))
    write_npz_sequence(tmp_path / "s.npz", X, F, ["a", "b", "c"], fps=30, meta={"k": 1})
    with np.load(tmp_path / "s.npz", allow_pickle=False) as z:
        assert z["points"].dtype == np.float64 and np.array_equal(z["points"], X)
        assert z["faces"].dtype == np.int64 and np.array_equal(z["faces"], F)
        assert z["names"].tolist() == ["a", "b", "c"] and str(z["format"]) == "deftransfer-sequence"
    Y, F2, names, info = read_npz_sequence(tmp_path / "s.npz")
    assert np.array_equal(Y, X) and info["fps"] == 30 and info["meta"] == {"k": 1}


@pytest.mark.parametrize(
    "arrays, match",
    [
        ({"faces": [[0, 1, 2]]}, "no 'points' array"),
        ({"points": np.zeros((3, 3)), "faces": [[0, 1, 2]]}, "should be \\(T, n, 3\\)"),
        ({"points": np.full((1, 3, 3), np.nan), "faces": [[0, 1, 2]]}, "frame 0 vertex 0 is not finite"),
        ({"points": np.zeros((1, 3, 3)), "faces": [[0, 1, 7]]}, "faces"),
        ({"points": np.zeros((2, 3, 3)), "faces": [[0, 1, 2]], "names": ["a", "a"]}, "'a' appears twice"),
        ({"points": np.array([None] * 9, dtype=object).reshape(1, 3, 3), "faces": [[0, 1, 2]]}, "pickled"),
    ],
)
def test_bad_npz_refused(tmp_path, arrays, match):
    p = tmp_path / "bad.npz"
    np.savez(p, **arrays)
    with pytest.raises(InputError, match=match) as exc:
        read_npz_sequence(p)
    assert str(p) in str(exc.value)


def test_read_sequence_checks_against_the_rest_pose(tmp_path, rng):
    V, F = icosphere(1)
    write_sequence(tmp_path / "s.npz", V[None] + 0 * rng.normal(size=(2, *V.shape)), F)
    with pytest.raises(InputError, match="face 0 is"):
        read_sequence(tmp_path / "s.npz", V, F[:, ::-1])
    with pytest.raises(InputError, match="vertices per frame but the rest pose has"):
        read_sequence(tmp_path / "s.npz", V[:-1], F[F.max(axis=1) < len(V) - 1])


# ----------------------------------------------------------------------------------------------------
# deftransfer transfer into and out of one file
# ----------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("ext", ["npz", "usdc"])
def test_transfer_to_one_file_equals_folder_output(corr, capsys, ext):
    d, (Vs, Fs, Vt, Ft, P), X = corr
    poses = [d / f"pose-{i}.obj" for i in (1, 2, 3)]
    assert run(capsys, "transfer", d / "c.npz", *poses, "-o", d / "objs")[0] == 0
    stats = ("--stats", d / "st.json")
    code, _, err = run(capsys, "transfer", d / "c.npz", *poses, "-o", d / f"out.{ext}", "--fps", 25, *stats)
    assert code == 0, err
    st = json.loads((d / "st.json").read_text())  # the writer's import is a part of the writing
    assert 0.0 <= st["writer_import_s"] <= st["write_s"] and st["n_poses"] == 3
    Y, F, names, info = load_sequence(d / f"out.{ext}")
    assert names == ["pose-1", "pose-2", "pose-3"] and np.array_equal(F, Ft) and info["fps"] == 25
    ref = np.stack([read_mesh(d / "objs" / f"{n}.obj")[0] for n in names])
    tol = 2 * F32 * np.abs(ref).max() if ext == "usdc" else 1e-12 * geo.bounding_box_diagonal(Vt)
    assert np.abs(Y - ref).max() <= tol
    assert info["meta"]["correspondence"] == str(d / "c.npz")


def test_sequence_in_sequence_out_and_resume(corr, capsys):
    d, (Vs, Fs, Vt, Ft, P), X = corr
    write_sequence(d / "src.npz", X, Fs, ["x", "y", "z"])
    write_sequence(d / "src.usda", X, Fs, ["x", "y", "z"], fps=12)
    assert run(capsys, "transfer", d / "c.npz", d / "src.npz", "-o", d / "a.npz")[0] == 0
    assert run(capsys, "transfer", d / "c.npz", d / "src.usda", "-o", d / "b.usda")[0] == 0
    Ya, _, na, _ = load_sequence(d / "a.npz")
    Yb, _, nb, info = load_sequence(d / "b.usda")
    direct = DeformationTransfer(Vs, Fs, Vt, Ft, P).transfer(X)
    assert na == nb == ["x", "y", "z"] and info["fps"] == 12  # the input's frame rate is kept
    assert np.abs(Ya - direct).max() < 1e-12 * geo.bounding_box_diagonal(Vt)
    assert np.abs(Yb - direct).max() <= 4 * F32 * np.abs(direct).max()  # float32 in, float32 out
    # A complete output is skipped; --overwrite replaces it.
    stamp = os.stat(d / "a.npz").st_mtime_ns
    code, _, err = run(capsys, "transfer", d / "c.npz", d / "src.npz", "-o", d / "a.npz")
    assert code == 0 and "exists already: skipping" in err and os.stat(d / "a.npz").st_mtime_ns == stamp
    assert run(capsys, "transfer", d / "c.npz", d / "src.npz", "-o", d / "a.npz", "--overwrite")[0] == 0
    # A sequence split into a folder of meshes, named by its frames.
    assert run(capsys, "transfer", d / "c.npz", d / "src.npz", "-o", d / "split")[0] == 0
    assert sorted(os.listdir(d / "split")) == ["x.obj", "y.obj", "z.obj"]


@pytest.mark.parametrize(
    "make, match",
    [
        (
            lambda d, Fs, X: write_sequence(d / "bad.npz", X[:, :-1], Fs[Fs.max(axis=1) < X.shape[1] - 1]),
            "vertices per frame",
        ),
        (lambda d, Fs, X: write_sequence(d / "bad.npz", X, Fs[::-1]), "face 0 is"),
        (lambda d, Fs, X: (d / "bad.npz").write_bytes(b"PK\x03\x04 not really"), "not a numpy .npz archive"),
    ],
)
def test_bad_sequence_input_exit_2_nothing_written(corr, capsys, make, match):
    d, (Vs, Fs, Vt, Ft, P), X = corr
    make(d, Fs, X)
    code, _, err = run(capsys, "transfer", d / "c.npz", d / "bad.npz", "-o", d / "out.usdc")
    assert code == 2 and err.startswith("error: ") and match in err and err.count("\n") == 1
    assert not (d / "out.usdc").exists() and not [f for f in os.listdir(d) if f.endswith(".tmp.usdc")]


def _kind_samples(d, Vs, Fs, X) -> dict:
    """One file of every kind an output may meet: the three one-file outputs and others."""
    write_sequence(d / "k.npz", X, Fs)
    write_sequence(d / "k.usdc", X, Fs)
    write_sequence(d / "k.usda", X, Fs)
    write_blendshapes(d / "k.glb", _source_set(Vs, Fs))
    write_blendshapes(d / "k.gltf", _source_set(Vs, Fs))
    (d / "k.json").write_text('{"asset": "a JSON file, not glTF"}\n')
    (d / "k.txt").write_text("my notes\n")
    return {
        "npz-sequence": [d / "k.npz"],
        "usd": [d / "k.usdc", d / "k.usda"],
        "gltf": [d / "k.glb", d / "k.gltf"],
        None: [d / "c.npz", d / "pose-1.obj", d / "k.json", d / "k.txt"],
    }


def test_each_output_kind_accepts_its_own_files_only(corr):
    """A file written by each writer passes its own kind's content check and fails every other's."""
    d, (Vs, Fs, Vt, Ft, P), X = corr
    samples = _kind_samples(d, Vs, Fs, X)
    words = {"npz-sequence": "a sequence (.npz) file", "usd": "a USD layer", "gltf": "a glTF file"}
    for kind, desc in words.items():
        assert output_kind(samples[kind][0]) == kind
        for other, files in samples.items():
            for f in files:
                if other == kind:
                    check_output_path(f, kind=kind)
                else:
                    with pytest.raises(InputError, match=f"it exists and is not {re.escape(desc)}"):
                        check_output_path(f, kind=kind)


@pytest.mark.parametrize(
    "command, out, existing",
    [
        ("transfer", "out.npz", "c.npz"),  # a correspondence archive is not a sequence archive
        ("transfer", "out.usdc", "k.txt"),
        ("transfer", "out.usda", "k.npz"),
        ("blendshapes", "out.glb", "k.usdc"),
        ("blendshapes", "out.gltf", "k.json"),
        ("blendshapes", "out.usda", "k.glb"),
    ],
)
def test_overwrite_never_replaces_a_file_of_another_kind(corr, capsys, command, out, existing):
    d, (Vs, Fs, Vt, Ft, P), X = corr
    _kind_samples(d, Vs, Fs, X)
    write_blendshapes(d / "set.glb", _source_set(Vs, Fs))
    data = (d / existing).read_bytes()
    (d / out).write_bytes(data)
    source = d / ("pose-1.obj" if command == "transfer" else "set.glb")
    corr_file = d / "c.npz" if existing != "c.npz" else d / "c2.npz"
    corr_file.write_bytes((d / "c.npz").read_bytes())
    code, _, err = run(capsys, command, corr_file, source, "-o", d / out, "--overwrite")
    assert code == 2 and err.startswith("error: ") and err.count("\n") == 1 and "Traceback" not in err
    assert f"{out}: it exists and is not a" in err
    assert (d / out).read_bytes() == data and not [f for f in os.listdir(d) if f.endswith(".tmp")]
    # A file of the output's own kind is replaced, as asked (a USD text layer by a crate, and so on).
    other = {"npz": "k.npz", "usdc": "k.usda", "usda": "k.usdc", "glb": "k.gltf", "gltf": "k.glb"}
    (d / out).write_bytes((d / other[out.rsplit(".", 1)[1]]).read_bytes())
    code, _, err = run(capsys, command, corr_file, source, "-o", d / out, "--overwrite")
    assert code == 0, err
    assert output_kind(d / out) is not None and (d / out).read_bytes() != data


# ----------------------------------------------------------------------------------------------------
# blendshape sets
# ----------------------------------------------------------------------------------------------------


def _source_set(Vs, Fs):
    shapes = np.stack([bend(Vs, 0.3), Vs * [1.0, 1.1, 1.0], bend(Vs, -0.2)])
    return BlendshapeSet.from_shapes(Vs, Fs, shapes, ["jawOpen", "stretch", "jaw-left 2"])


def test_folder_set_round_trip_and_options(tmp_path):
    V, F = icosphere(1)
    s = _source_set(V, F)
    write_blendshapes(tmp_path / "set", s)
    assert sorted(os.listdir(tmp_path / "set")) == sorted(
        ["neutral.obj", "jawOpen.obj", "stretch.obj", "jaw-left 2.obj"]
    )
    r = read_blendshapes(tmp_path / "set")
    assert sorted(r.names) == sorted(s.names)
    order = [s.names.index(n) for n in r.names]
    assert np.abs(r.shapes - s.shapes[order]).max() < 1e-15 * 10
    os.rename(tmp_path / "set" / "neutral.obj", tmp_path / "set" / "rest.obj")
    assert read_blendshapes(tmp_path / "set", neutral="rest.obj").names == r.names
    with pytest.raises(InputError, match="no neutral 'neutral' among its mesh files"):
        read_blendshapes(tmp_path / "set")


@pytest.mark.parametrize("ext", ["", ".glb", ".gltf", ".usda", ".usdc"])
def test_self_transfer_of_a_set_reproduces_every_shape(tmp_path, capsys, ext):
    """Source = target, pairs (i, i): every shape comes back (to 1e-9 of the diagonal through OBJ,
    to float32 rounding through glTF / USD, whose inputs are float32 already)."""
    V, F = icosphere(2)
    P = np.c_[np.arange(len(F)), np.arange(len(F))]
    save_correspondence(tmp_path / "self.npz", V, F, V, F, P, {"method": "identity"})
    s = _source_set(V, F)
    src = tmp_path / f"src{ext or '-set'}"
    write_blendshapes(src, s, sparse_tol=0.0)
    read_in = read_blendshapes(src)
    out = tmp_path / f"out{ext or '-set'}"
    code, _, err = run(capsys, "blendshapes", tmp_path / "self.npz", src, "-o", out, "--sparse-tol", 0)
    assert code == 0, err
    got = read_blendshapes(out)
    assert got.names == read_in.names
    diag = geo.bounding_box_diagonal(V)
    tol = 1e-9 * diag if not ext else 4 * F32 * np.abs(s.shapes).max()
    assert np.abs(got.shapes - read_in.shapes).max() <= tol
    assert np.abs(got.neutral - V).max() <= (1e-15 if not ext else 2 * F32 * np.abs(V).max())


def test_set_api_matches_transferring_shapes_as_poses(corr):
    d, (Vs, Fs, Vt, Ft, P), X = corr
    s = _source_set(Vs, Fs)
    write_blendshapes(d / "s.usdc", s)
    from deftransfer.workflows import blendshapes_files

    stats = blendshapes_files(d / "c.npz", d / "s.usdc", d / "t.glb")
    t = read_blendshapes(d / "t.glb")
    dt = DeformationTransfer(Vs, Fs, Vt, Ft, P)
    Y = dt.transfer(read_blendshapes(d / "s.usdc").shapes)
    assert stats["n_shapes"] == 3 and t.names == s.names
    assert np.abs(t.shapes - Y).max() <= 1e-5 * geo.bounding_box_diagonal(
        Vt
    )  # float32 neutral in, deltas out


@pytest.mark.parametrize(
    "how, match",
    [
        ("empty", "it has a neutral but no shapes"),
        ("moved", "the neutral is not the correspondence's source rest pose: vertex 0"),
        ("count", "the neutral has"),
        ("shape-faces", "face 0 is"),
    ],
)
def test_bad_sets_exit_2_nothing_written(corr, capsys, how, match):
    d, (Vs, Fs, Vt, Ft, P), X = corr
    src = d / "set"
    src.mkdir()
    V = Vs.copy()
    if how == "moved":
        V[0] += 0.01
    if how == "count":
        V, F = icosphere(1)
    else:
        F = Fs
    write_mesh(src / "neutral.obj", V, F)
    if how != "empty":
        write_mesh(src / "a.obj", bend(V, 0.2), F[:, ::-1] if how == "shape-faces" else F)
    for out in (d / "out.glb", d / "out.usda", d / "out-set"):
        code, _, err = run(capsys, "blendshapes", d / "c.npz", src, "-o", out)
        assert code == 2 and err.startswith("error: ") and match in err and err.count("\n") == 1, err
        assert not out.exists()
    assert sorted(os.listdir(d)) == sorted(["c.npz", "set", "pose-1.obj", "pose-2.obj", "pose-3.obj"])


def test_blendshapes_resume_and_stats(corr, capsys):
    d, (Vs, Fs, Vt, Ft, P), X = corr
    write_blendshapes(d / "s.glb", _source_set(Vs, Fs))
    args = ("blendshapes", d / "c.npz", d / "s.glb", "-o", d / "t.usda", "--stats", d / "st.json")
    assert run(capsys, *args)[0] == 0
    st = json.loads((d / "st.json").read_text())
    assert st["n_shapes"] == 3 and len(st["written"]["n_offsets"]) == 3
    stamp = os.stat(d / "t.usda").st_mtime_ns
    code, _, err = run(capsys, *args)
    assert code == 0 and "skipping" in err and os.stat(d / "t.usda").st_mtime_ns == stamp


# ----------------------------------------------------------------------------------------------------
# the real face data
# ----------------------------------------------------------------------------------------------------

FACE = SHARED_DATA / "sumner-face-poses-rescaled"
HEAD = SHARED_DATA / "sumner-head-poses"
MARKERS = SHARED_DATA / "markers" / "guyafeng" / "face_head_40.txt"
EXPRESSIONS = ["face-01-anger", "face-03-fury", "face-04-grin", "face-05-laugh"]


@pytest.mark.slow
@pytest.mark.skipif(not MARKERS.is_file(), reason=f"source data {SHARED_DATA} not present")
def test_face_set_onto_head_equals_the_poses(tmp_path, capsys):
    """The four expressions as a set (face-reference the neutral) land on the same head vertices as
    the same files transferred as poses, to round-off (1e-9 of the diagonal: both are OBJ text at
    full precision)."""
    corr_path = tmp_path / "face_head.npz"
    ref = FACE / "face-reference.obj"
    code, _, err = run(
        capsys, "correspond", ref, HEAD / "head-reference.obj", "--markers", MARKERS, "-o", corr_path, "-q"
    )
    assert code == 0, err
    src = tmp_path / "face-set"
    src.mkdir()
    os.symlink(ref, src / "face-reference.obj")
    for e in EXPRESSIONS:
        os.symlink(FACE / f"{e}.obj", src / f"{e}.obj")
    assert (
        run(
            capsys,
            "blendshapes",
            corr_path,
            src,
            "--neutral",
            "face-reference",
            "-o",
            tmp_path / "head-set",
            "-q",
        )[0]
        == 0
    )
    assert (
        run(
            capsys,
            "transfer",
            corr_path,
            *[FACE / f"{e}.obj" for e in EXPRESSIONS],
            "-o",
            tmp_path / "poses",
            "-q",
        )[0]
        == 0
    )
    c = load_correspondence(corr_path)
    diag = geo.bounding_box_diagonal(c.V_tgt)
    got = read_blendshapes(tmp_path / "head-set")
    assert got.names == EXPRESSIONS
    for e, shape in zip(got.names, got.shapes):
        pose = read_mesh(tmp_path / "poses" / f"{e}.obj")[0]
        assert np.abs(shape - pose).max() <= 1e-9 * diag


def test_pxr_and_pygltflib_are_imported_lazily_and_only_by_their_modules():
    import subprocess
    import sys

    code = "import sys, deftransfer.io, deftransfer.cli, deftransfer.workflows; print(sorted({'pxr', 'pygltflib'} & set(sys.modules)))"
    out = subprocess.run([sys.executable, "-c", code], check=True, capture_output=True, text=True)
    assert out.stdout.strip() == "[]"
    src = Path(__file__).resolve().parents[1] / "src" / "deftransfer"
    for f in src.rglob("*.py"):
        text = f.read_text()
        if "from pxr import" in text or "import pxr" in text:
            assert f.name == "usd.py", f
        if "import pygltflib" in text:
            assert f.name == "gltf.py", f


def _gltf_without_position(d, Vs, Fs):
    write_blendshapes(d / "ok.gltf", _source_set(Vs, Fs))
    doc = json.loads((d / "ok.gltf").read_text())
    del doc["meshes"][0]["primitives"][0]["attributes"]["POSITION"]
    (d / "bad.gltf").write_text(json.dumps(doc))
    return d / "bad.gltf"


def _gltf_short_target(d, Vs, Fs):
    write_blendshapes(d / "ok.gltf", _source_set(Vs, Fs))
    doc = json.loads((d / "ok.gltf").read_text())
    doc["accessors"][doc["meshes"][0]["primitives"][0]["targets"][0]["POSITION"]]["count"] = 5
    (d / "bad.gltf").write_text(json.dumps(doc))
    return d / "bad.gltf"


def _usd_without_mesh(d, Vs, Fs):
    from pxr import Usd, UsdGeom

    stage = Usd.Stage.CreateNew(str(d / "bad.usda"))
    UsdGeom.Xform.Define(stage, "/Root")
    stage.GetRootLayer().Save()
    return d / "bad.usda"


@pytest.mark.parametrize(
    "make, match",
    [
        (_gltf_without_position, "the primitive has no POSITION attribute"),
        (_gltf_short_target, "morph target 0 ('jawOpen') has 5 vertices but the mesh has"),
        (_usd_without_mesh, "it has no mesh"),
    ],
)
def test_bad_set_files_exit_2_nothing_written(corr, capsys, make, match):
    d, (Vs, Fs, Vt, Ft, P), X = corr
    bad = make(d, Vs, Fs)
    before = sorted(os.listdir(d))
    for out in (d / "out.glb", d / "out.usdc", d / "out-set"):
        code, _, err = run(capsys, "blendshapes", d / "c.npz", bad, "-o", out)
        assert code == 2 and err.startswith(f"error: cannot read {bad}") and match in err, err
        assert err.count("\n") == 1 and sorted(os.listdir(d)) == before


@pytest.mark.parametrize("ext", [".npz", ".usda", ".usdc"])
def test_header_and_frame_ranges_agree_with_the_whole_reader(tmp_path, ext):
    """read_sequence_header / read_sequence_frames (what a batch task reads) against read_sequence."""
    from deftransfer.io.sequences import read_sequence_frames, read_sequence_header

    V, F = icosphere(1)
    X = np.stack([bend(V, 0.2 * t) for t in range(5)])
    path = tmp_path / f"s{ext}"
    write_sequence(path, X, F, names=[f"f{t}" for t in range(5)], fps=30.0)
    full, F_read, names, _ = load_sequence(path)
    head = read_sequence_header(path)
    assert (head.n_frames, head.n_vertices, head.fps) == (5, len(V), 30.0)
    assert head.names == names and np.array_equal(head.F, F_read)
    for a, b in ((0, 1), (1, 4), (4, 5), (0, 5)):
        assert np.array_equal(read_sequence_frames(path, a, b), full[a:b])
    with pytest.raises(InputError, match="it has 5 frames"):
        read_sequence_frames(path, 3, 6)
