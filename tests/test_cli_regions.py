"""The transfer's region options on the command line: rest masks, pins, weights, unmatched, robust."""

from __future__ import annotations

import json
import re

import numpy as np
import pytest

from _meshes import bend, icosphere
from deftransfer.cli import main
from deftransfer.io import read_mesh, write_mesh


@pytest.fixture
def setup(tmp_path, capsys):
    V, F = icosphere(2)
    write_mesh(tmp_path / "m.obj", V, F)
    write_mesh(tmp_path / "pose-1.obj", bend(V, 0.4), F)
    np.savetxt(tmp_path / "pairs.txt", np.c_[np.arange(len(F)), np.arange(len(F))], fmt="%d")
    argv = ["correspond", tmp_path / "m.obj", tmp_path / "m.obj", "--triangle-pairs", tmp_path / "pairs.txt"]
    assert main([str(a) for a in [*argv, "-o", tmp_path / "c.npz"]]) == 0
    capsys.readouterr()
    return tmp_path, V


def run(capsys, *argv):
    code = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


def transfer(d, capsys, *extra):
    return run(capsys, "transfer", d / "c.npz", d / "pose-1.obj", "-o", d / "out", "--overwrite", *extra)


def test_rest_mask_and_pin_hold_vertices_at_rest(setup, capsys):
    d, V = setup
    mask = np.flatnonzero(V[:, 0] > 0.5)
    (d / "mask.txt").write_text(
        "# vertices of the back\n" + "\n".join(map(str, mask[:5])) + "\n" + " ".join(map(str, mask[5:]))
    )
    code, _, err = transfer(d, capsys, "--rest-mask", d / "mask.txt", "--stats", d / "s.json")
    assert code == 0, err
    Y = read_mesh(d / "out" / "pose-1.obj")[0]
    assert np.abs(Y[mask] - V[mask]).max() < 1e-12  # exact up to the file's printed digits
    stats = json.loads((d / "s.json").read_text())
    assert stats["replaced"] == {"pose-1.obj": 0} and "no source gradient replaced" in err
    pin = np.array([0, 7, 30])
    np.save(d / "pin.npy", pin)
    assert transfer(d, capsys, "--pin", d / "pin.npy")[0] == 0
    Y = read_mesh(d / "out" / "pose-1.obj")[0]
    assert np.abs(Y[pin] - V[pin]).max() < 1e-12


def test_all_ones_weights_file_equals_no_weights(setup, capsys):
    d, V = setup
    assert transfer(d, capsys)[0] == 0
    plain = read_mesh(d / "out" / "pose-1.obj")[0]
    np.savetxt(d / "w.txt", np.ones(V.shape[0]))
    assert transfer(d, capsys, "--weights", d / "w.txt", "--unmatched", "fill", "--no-robust")[0] == 0
    assert np.abs(read_mesh(d / "out" / "pose-1.obj")[0] - plain).max() < 1e-12


def test_a_weights_file_weighs_on_two_different_meshes(tmp_path, capsys):
    """Between two different shapes a weights file changes the result, to what the weighted API
    gives (on a mesh onto itself every term is met and weights change nothing, so that is no test)."""
    from deftransfer.transfer import DeformationTransfer

    Vs, Fs = icosphere(2)
    Vt, Ft = icosphere(2, (1.3, 0.7, 0.6))
    Vt = Vt + 0.02 * np.random.default_rng(4).normal(size=Vt.shape)
    write_mesh(tmp_path / "s.obj", Vs, Fs)
    write_mesh(tmp_path / "t.obj", Vt, Ft)
    write_mesh(tmp_path / "pose-1.obj", bend(Vs, 0.4), Fs)
    np.savetxt(tmp_path / "pairs.txt", np.c_[np.arange(len(Fs)), np.arange(len(Fs))], fmt="%d")
    args = ("--triangle-pairs", tmp_path / "pairs.txt", "-o", tmp_path / "c.npz")
    assert run(capsys, "correspond", tmp_path / "s.obj", tmp_path / "t.obj", *args)[0] == 0
    w = np.where(Vt[:, 0] > 0, 30.0, 1.0)
    np.savetxt(tmp_path / "w.txt", w)
    assert transfer(tmp_path, capsys)[0] == 0
    plain = read_mesh(tmp_path / "out" / "pose-1.obj")[0]
    assert transfer(tmp_path, capsys, "--weights", tmp_path / "w.txt")[0] == 0
    weighted = read_mesh(tmp_path / "out" / "pose-1.obj")[0]
    P = np.c_[np.arange(len(Fs)), np.arange(len(Fs))]
    api = DeformationTransfer(Vs, Fs, Vt, Ft, P, weights=w).transfer(bend(Vs, 0.4))
    assert np.abs(weighted - api).max() < 1e-9  # the file's weights, as given
    assert np.abs(weighted - plain).max() > 1e-3  # and they weigh


@pytest.mark.parametrize(
    "flag, content, match",
    [
        ("--rest-mask", "1 2 x 4", r"mask.txt, line 1: 'x' is not a vertex index"),
        ("--rest-mask", "1\n99999", "vertex index 99999 out of range: the target has 162 vertices"),
        ("--rest-mask", "# nothing\n", "holds no numbers"),
        ("--pin", "-1", "vertex index -1 out of range"),
        ("--weights", "1 2 3", "3 weights, but the target has 162 vertices"),
        ("--weights", "\n".join(["1"] * 161 + ["0"]), "weights should be finite and > 0"),
        ("--weights", "\n".join(["1"] * 161 + ["nan?"]), "'nan\\?' is not a number"),
    ],
)
def test_bad_region_files_one_line_exit_2_no_output(setup, capsys, flag, content, match):
    d, _ = setup
    (d / "mask.txt").write_text(content)
    code, out, err = run(
        capsys, "transfer", d / "c.npz", d / "pose-1.obj", "-o", d / "fresh", flag, d / "mask.txt"
    )
    assert code == 2 and "Traceback" not in err
    assert len(err.strip().splitlines()) == 1 and str(d / "mask.txt") in err, err
    assert re.search(match, err), err
    assert not (d / "fresh").exists()


def test_bad_npy_region_files(setup, capsys):
    d, _ = setup
    np.save(d / "f.npy", np.array([0.5, 1.5]))
    code, _, err = run(
        capsys, "transfer", d / "c.npz", d / "pose-1.obj", "-o", d / "fresh", "--pin", d / "f.npy"
    )
    assert code == 2 and "should hold integers" in err and not (d / "fresh").exists()
    np.save(d / "o.npy", np.array([{"a": 1}], dtype=object))
    code, _, err = run(
        capsys, "transfer", d / "c.npz", d / "pose-1.obj", "-o", d / "fresh", "--weights", d / "o.npy"
    )
    assert code == 2 and "cannot read weight file as .npy" in err and not (d / "fresh").exists()


def test_unmatched_choice_is_checked(setup, capsys):
    d, _ = setup
    with pytest.raises(SystemExit):
        main(
            [
                "transfer",
                str(d / "c.npz"),
                str(d / "pose-1.obj"),
                "-o",
                str(d / "x"),
                "--unmatched",
                "nearest",
            ]
        )
    assert not (d / "x").exists()


def test_rigid_masks_may_repeat(setup, capsys):
    d, V = setup
    a, b = np.flatnonzero(V[:, 0] > 0.6), np.flatnonzero(V[:, 0] < -0.6)
    np.savetxt(d / "a.txt", a, fmt="%d")
    np.save(d / "b.npy", b)
    code, _, err = transfer(d, capsys, "--rigid-mask", d / "a.txt", "--rigid-mask", d / "b.npy")
    assert code == 0, err
    Y = read_mesh(d / "out" / "pose-1.obj")[0]
    for part in (a, b):  # each part: a rigid motion of its rest shape (to the file's digits)
        P, Q = V[part] - V[part].mean(0), Y[part] - Y[part].mean(0)
        U, _, Wt = np.linalg.svd(P.T @ Q)
        assert np.abs(P @ (U @ Wt) - Q).max() < 1e-4
    (d / "bad.txt").write_text("0\n")
    code, _, err = run(
        capsys, "transfer", d / "c.npz", d / "pose-1.obj", "-o", d / "fresh", "--rigid-mask", d / "bad.txt"
    )
    assert code == 2 and "bad.txt (--rigid-mask): no target triangle" in err and not (d / "fresh").exists()
