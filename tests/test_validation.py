"""Bad input that needs a folder, a permission or an option rather than a file in tests/data/bad:
missing and unreadable files, polygons, output paths that cannot or must not be written, mismatched
meshes, backends, coordinates out of range. API through ``pytest.raises(match=...)``, CLI through
``main([...])``: exit code 2 and one line ``error: …``."""

from __future__ import annotations

import json
import re
import shutil
import signal
import warnings
from pathlib import Path

import numpy as np
import pytest

from _meshes import icosphere
from deftransfer._checks import (
    MAX_COORDINATE,
    InputError,
    check_coordinate_range,
)
from deftransfer.cli import main
from deftransfer.correspondence import check_correspondence_inputs, compute_correspondence
from deftransfer.io import (
    check_mesh_matches,
    check_output_path,
    load_correspondence,
    read_mesh,
    read_poses,
    read_triangle_pairs,
    write_mesh,
)
from deftransfer.markers import read_markers
from deftransfer.transfer import DeformationTransfer

VALID = Path(__file__).resolve().parent / "data" / "valid"


def run(capsys, *argv):
    code = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, err


def one_error(err: str) -> str:
    """The single error line, which must come last; no traceback."""
    lines = err.strip().splitlines()
    errors = [line for line in lines if line.startswith("error:")]
    assert len(errors) == 1 and lines[-1] == errors[0] and "Traceback" not in err, err
    return errors[0]


@pytest.fixture
def d(tmp_path):
    for name in ("src.obj", "tgt.obj", "pose.obj", "markers.txt", "pairs.txt", "corr.npz"):
        shutil.copy(VALID / name, tmp_path / name)
    return tmp_path


def correspond_argv(d, **over):
    a = {"src": d / "src.obj", "tgt": d / "tgt.obj", "markers": d / "markers.txt", "o": d / "c.npz"}
    a.update(over)
    return ["correspond", a["src"], a["tgt"], "--markers", a["markers"], "-o", a["o"]]


# ----------------------------------------------------------------------------------------------------
# missing and unreadable files
# ----------------------------------------------------------------------------------------------------


def test_missing_files_api(d):
    with pytest.raises(InputError, match=r"cannot read mesh .*gone\.obj: no such file"):
        read_mesh(d / "gone.obj")
    with pytest.raises(InputError, match=r"cannot read marker file .*gone\.txt: No such file"):
        read_markers(d / "gone.txt")
    with pytest.raises(InputError, match=r"cannot read triangle pairs .*gone\.txt: no such file"):
        read_triangle_pairs(d / "gone.txt")
    with pytest.raises(InputError, match=r"cannot load correspondence .*gone\.npz: no such file"):
        load_correspondence(d / "gone.npz")
    V, F = read_mesh(d / "src.obj")
    with pytest.raises(InputError, match=r"cannot read mesh .*gone\.obj: no such file"):
        read_poses([d / "gone.obj"], V, F)


@pytest.mark.parametrize(
    "which, match",
    [
        ("src", r"cannot read mesh .*gone\.obj: no such file"),
        ("tgt", r"cannot read mesh .*gone\.obj: no such file"),
        ("markers", r"cannot read marker file .*gone\.obj: No such file"),
    ],
)
def test_missing_files_cli(d, capsys, which, match):
    code, err = run(capsys, *correspond_argv(d, **{which: d / "gone.obj"}))
    assert code == 2 and re.search(match, one_error(err))
    assert not (d / "c.npz").exists()


def test_missing_pose_and_correspondence_cli(d, capsys):
    code, err = run(capsys, "transfer", d / "corr.npz", d / "gone.obj", "-o", d / "out")
    assert code == 2 and "cannot read pose" in one_error(err) and "gone.obj: no such file" in err
    code, err = run(capsys, "transfer", d / "gone.npz", d / "pose.obj", "-o", d / "out")
    assert code == 2 and re.search(r"cannot load correspondence .*gone\.npz: no such file", one_error(err))
    assert not (d / "out").exists()


def test_unreadable_files(d, capsys, monkeypatch):
    (d / "folder.obj").mkdir()
    with pytest.raises(InputError, match=r"folder\.obj: it is a folder, not a file"):
        read_mesh(d / "folder.obj")
    code, err = run(capsys, *correspond_argv(d, src=d / "folder.obj"))
    assert code == 2 and "folder.obj: it is a folder" in one_error(err)
    # Permission bits do not stop root: simulate the refusal where the files are opened.
    import deftransfer.io._input as input_policy

    real = input_policy._open_fd

    def denied(path, prefix, max_bytes):
        if Path(path).name in ("src.obj", "markers.txt"):
            raise PermissionError(13, "Permission denied", str(path))
        return real(path, prefix, max_bytes)

    monkeypatch.setattr(input_policy, "_open_fd", denied)
    with pytest.raises(InputError, match=r"cannot read mesh .*src\.obj: permission denied"):
        read_mesh(d / "src.obj")
    with pytest.raises(InputError, match=r"cannot read marker file .*markers\.txt: Permission denied"):
        read_markers(d / "markers.txt")
    code, err = run(capsys, *correspond_argv(d))
    assert code == 2 and re.search(r"src\.obj: permission denied", one_error(err))


# ----------------------------------------------------------------------------------------------------
# polygons: triangulated with a warning
# ----------------------------------------------------------------------------------------------------

QUADS = "v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nv 0 0 1\nf 1 4 3 2\nf 1 2 5\nf 2 3 5\nf 3 4 5\nf 4 1 5\n"


def test_polygons_are_triangulated_with_a_warning_api(d):
    (d / "pyramid.obj").write_text(QUADS)
    with pytest.warns(UserWarning, match=r"pyramid\.obj: 1 faces with more than 3 vertices were split into"):
        V, F = read_mesh(d / "pyramid.obj")
    assert F.tolist()[:2] == [[0, 3, 2], [0, 2, 1]]
    with pytest.raises(InputError, match=r"line 6: face has 4 vertices; only triangles are accepted"):
        read_mesh(d / "pyramid.obj", polygons="refuse")


def test_polygons_warning_is_one_line_on_the_cli(d, capsys):
    (d / "pyramid.obj").write_text(QUADS)
    np.savetxt(d / "p.txt", np.c_[np.arange(6), np.arange(6)], fmt="%d")
    with warnings.catch_warnings():
        warnings.simplefilter("always")
        code, err = run(
            capsys,
            "correspond",
            d / "pyramid.obj",
            d / "pyramid.obj",
            "--triangle-pairs",
            d / "p.txt",
            "-o",
            d / "c.npz",
        )
    assert code == 0, err
    warns = [line for line in err.splitlines() if "split into triangles" in line]
    assert len(warns) == 2 and all(w.startswith("warning: ") and "pyramid.obj: 1 faces" in w for w in warns)
    assert "UserWarning" not in err and "read_mesh(" not in err  # no Python warning format, no source line
    assert load_correspondence(d / "c.npz").F_src.shape == (6, 3)


# ----------------------------------------------------------------------------------------------------
# outputs that cannot or must not be written
# ----------------------------------------------------------------------------------------------------


def test_output_folder_that_cannot_be_written(d, capsys):
    (d / "afile").write_text("a regular file\n")
    with pytest.raises(InputError, match=r"cannot write .*afile/c\.npz: .*afile is not a folder"):
        check_output_path(d / "afile" / "c.npz")
    code, err = run(capsys, *correspond_argv(d, o=d / "afile" / "c.npz"))
    assert code == 2 and re.search(r"cannot write .*afile/c\.npz: .*afile is not a folder", one_error(err))
    assert "level" not in err and "source " not in err  # refused before reading or computing anything
    code, err = run(capsys, *correspond_argv(d), "--stats", d / "afile" / "s.json")
    assert code == 2 and "afile/s.json" in one_error(err) and not (d / "c.npz").exists()
    code, err = run(capsys, "transfer", d / "corr.npz", d / "pose.obj", "-o", d / "afile" / "out")
    assert code == 2 and re.search(
        r"cannot create output folder .*afile/out: Not a directory", one_error(err)
    )
    code, err = run(capsys, "transfer", d / "corr.npz", d / "pose.obj", "-o", d / "afile")
    assert code == 2 and re.search(r"output folder .*afile exists and is not a folder", one_error(err))
    code, err = run(
        capsys, "transfer", d / "corr.npz", d / "pose.obj", "-o", d / "o", "--stats", d / "afile" / "t.json"
    )
    assert code == 2 and "afile/t.json" in one_error(err) and not (d / "o").exists()
    code, err = run(capsys, *correspond_argv(d, o=d / "nowhere" / "c.npz"))
    assert code == 2 and re.search(r"folder .*nowhere does not exist", one_error(err))
    assert (d / "afile").read_text() == "a regular file\n"


def test_output_never_replaces_an_input_or_another_kind_of_file(d, capsys):
    src_bytes = (d / "src.obj").read_bytes()
    code, err = run(capsys, *correspond_argv(d, o=d / "src.obj"))
    assert code == 2 and re.search(r"cannot write .*src\.obj: it is also an input", one_error(err))
    (d / "notes.txt").write_text("my notes\n")
    code, err = run(capsys, *correspond_argv(d, o=d / "notes.txt"))
    assert code == 2 and "notes.txt: it exists and is not a correspondence (.npz) file" in one_error(err)
    code, err = run(capsys, *correspond_argv(d), "--stats", d / "c.npz")
    assert code == 2 and "it is also the output" in one_error(err)
    code, err = run(capsys, *correspond_argv(d), "--stats", d / "notes.txt")
    assert code == 2 and "notes.txt: it exists and is not a JSON file" in one_error(err)
    assert (d / "src.obj").read_bytes() == src_bytes and (d / "notes.txt").read_text() == "my notes\n"
    # An existing correspondence file or stats file is replaced, as asked.
    shutil.copy(d / "corr.npz", d / "c.npz")
    (d / "s.json").write_text("{}\n")
    code, err = run(capsys, *correspond_argv(d), "--stats", d / "s.json", "-q")
    assert code == 0, err
    assert load_correspondence(d / "c.npz").params["method"] == "markers"
    assert "coverage_source" in json.loads((d / "s.json").read_text())


def test_transfer_never_writes_over_its_inputs(d, capsys):
    pose = (d / "pose.obj").read_bytes()
    for extra in ([], ["--overwrite"]):
        code, err = run(capsys, "transfer", d / "corr.npz", d / "pose.obj", "-o", d, *extra)
        assert code == 2 and re.search(r"pose\.obj would overwrite the input .*pose\.obj", one_error(err))
    assert (d / "pose.obj").read_bytes() == pose
    # a correspondence file that happens to be named like the output of a pose
    shutil.copy(d / "corr.npz", d / "c.obj")
    (d / "poses").mkdir()
    shutil.copy(d / "pose.obj", d / "poses" / "c.obj")
    code, err = run(capsys, "transfer", d / "c.obj", d / "poses" / "c.obj", "-o", d, "--overwrite")
    assert code == 2 and re.search(r"c\.obj would overwrite the input .*c\.obj", one_error(err))
    assert load_correspondence(d / "c.obj").pairs.shape == (32, 2)


def test_existing_output_of_another_kind_is_refused(d, capsys):
    (d / "out" / "pose.obj").mkdir(parents=True)
    code, err = run(capsys, "transfer", d / "corr.npz", d / "pose.obj", "-o", d / "out", "--overwrite")
    assert code == 2 and re.search(
        r"out/pose\.obj exists and is not a file; refusing to replace it", one_error(err)
    )
    assert (d / "out" / "pose.obj").is_dir()
    (d / "c.npz").mkdir()
    code, err = run(capsys, *correspond_argv(d))
    assert code == 2 and re.search(r"cannot write .*c\.npz: it is a folder", one_error(err))


# ----------------------------------------------------------------------------------------------------
# a correspondence used with other meshes
# ----------------------------------------------------------------------------------------------------


def test_source_and_target_checks(d, capsys):
    corr = load_correspondence(d / "corr.npz")
    V, F = read_mesh(d / "src.obj")
    G = F.copy()
    G[5] = G[5, [0, 2, 1]]
    write_mesh(d / "flipped.obj", V, G)
    msg = r"flipped\.obj is not the source mesh this correspondence \(.*corr\.npz\) was computed for \(hash mismatch: faces differ: face 5"
    with pytest.raises(InputError, match=msg):
        check_mesh_matches(corr, *read_mesh(d / "flipped.obj"), "source", d / "flipped.obj")
    code, err = run(
        capsys, "transfer", d / "corr.npz", d / "pose.obj", "--source", d / "flipped.obj", "-o", d / "o"
    )
    assert code == 2 and re.search(msg, one_error(err)) and not (d / "o").exists()
    # the target given as the source, and the other way round
    code, err = run(
        capsys, "transfer", d / "corr.npz", d / "pose.obj", "--source", d / "tgt.obj", "-o", d / "o"
    )
    assert code == 2 and "tgt.obj is not the source mesh" in one_error(err)
    code, err = run(
        capsys, "transfer", d / "corr.npz", d / "pose.obj", "--target", d / "src.obj", "-o", d / "o"
    )
    assert code == 2 and "src.obj is not the target mesh" in one_error(err)
    code, err = run(
        capsys,
        "transfer",
        d / "corr.npz",
        d / "pose.obj",
        "--source",
        d / "src.obj",
        "--target",
        d / "tgt.obj",
        "-o",
        d / "o",
    )
    assert code == 0, err


# ----------------------------------------------------------------------------------------------------
# library-level refusals
# ----------------------------------------------------------------------------------------------------


def test_backend_refusals(monkeypatch):
    V, F = icosphere(0)
    P = np.c_[np.arange(len(F)), np.arange(len(F))]
    with pytest.raises(
        InputError, match=r"backend should be one of None, 'cholmod', 'cholespy', 'igl', 'scipy', got 'mkl'"
    ):
        DeformationTransfer(V, F, V, F, P, backend="mkl")
    import deftransfer.linalg as la

    monkeypatch.setitem(la._AVAILABLE, "cholmod", False)
    monkeypatch.setitem(la._AVAILABLE, "cholespy", False)
    from deftransfer.errors import MissingDependencyError

    with pytest.raises(
        MissingDependencyError, match=r"pip install 'deftransfer\[cholmod\]'; available here: igl, scipy"
    ):
        DeformationTransfer(V, F, V, F, P, backend="cholmod")
    with pytest.raises(InputError, match=r"backend 'cholespy' is not installed here; available: igl, scipy"):
        DeformationTransfer(V, F, V, F, P, backend="cholespy")


def test_coordinates_out_of_range():
    V, F = icosphere(1)
    P = np.c_[np.arange(len(F)), np.arange(len(F))]
    with pytest.raises(InputError, match=r"^target has coordinates as large as 2e\+151 \(first: vertex 0\)"):
        DeformationTransfer(V, F, V * 2e151 / np.abs(V).max(), F, P)
    dt = DeformationTransfer(V, F, V, F, P)
    X = np.stack([V, V])
    X[1, 7, 2] = 1e160
    with pytest.raises(
        InputError, match=r"^V_src_def has coordinates as large as 1e\+160 \(first: pose 1, vertex 7\)"
    ):
        dt.transfer(X)
    check_coordinate_range(V * MAX_COORDINATE / np.abs(V).max(), "at the limit")  # the limit itself is fine
    with pytest.raises(InputError, match=r"^source has coordinates"):
        compute_correspondence(V * 1e200, F, V, F, np.c_[[0, 5, 9], [0, 5, 9]])


def test_correspondence_refusals():
    V, F = icosphere(1)
    mk = np.c_[[0, 5, 9, 20], [0, 5, 9, 20]]
    with pytest.raises(InputError, match=r"^markers: at least 3 marker pairs are needed .* got 2"):
        check_correspondence_inputs(V, F, V, F, mk[:2])
    with pytest.raises(
        InputError, match=r"^source: 1 vertices lie on no triangle \(first: vertex 42\).*deftransfer clean"
    ):
        compute_correspondence(np.r_[V, [[3.0, 0, 0]]], F, V, F, mk)
    V2, F2 = np.r_[V, V + 3.0], np.r_[F, F + len(V)]
    with pytest.raises(
        InputError,
        match=r"^source: 1 of its 2 connected components hold no marker \(first: the part with vertex 42, 42 vertices\)",
    ):
        compute_correspondence(V2, F2, V, F, mk)
    # a marker on each part is enough
    check_correspondence_inputs(V2, F2, V, F, np.r_[mk, [[50, 1]]])
    # three markers on one line (the x axis) and at one point
    L = V.copy()
    L[[1, 2, 3]] = [[0.1, 0, 0], [0.2, 0, 0], [0.3, 0, 0]]
    with pytest.raises(InputError, match=r"^m\.txt: the source marker vertices all lie on one line"):
        check_correspondence_inputs(L, F, V, F, np.c_[[1, 2, 3], [1, 2, 3]], ("s", "t", "m.txt"))
    with pytest.raises(InputError, match=r"^markers: the target marker vertices all lie on one line"):
        compute_correspondence(V, F, L, F, np.c_[[0, 5, 9], [1, 2, 3]])
    Z = V.copy()
    Z[[1, 2, 3]] = 0.5
    with pytest.raises(InputError, match=r"the target marker vertices all sit at one point"):
        check_correspondence_inputs(V, F, Z, F, np.c_[[0, 5, 9], [1, 2, 3]])


def test_cli_restores_the_sigterm_handler(d, capsys):
    before = signal.getsignal(signal.SIGTERM)
    run(capsys, "transfer", d / "gone.npz", d / "pose.obj", "-o", d / "o")
    run(capsys, "transfer", d / "corr.npz", d / "pose.obj", "-o", d / "o", "-q")
    assert signal.getsignal(signal.SIGTERM) == before
