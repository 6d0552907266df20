"""The command line: end-to-end runs on small meshes, one-line errors with exit code 2, resuming."""

from __future__ import annotations

import json

import numpy as np
import pytest

from _meshes import bend, icosphere
from deftransfer.cli import main
from deftransfer.io import load_correspondence, read_mesh, write_mesh
from deftransfer.markers import write_markers


@pytest.fixture
def meshes(tmp_path):
    Vs, Fs = icosphere(2, (1.0, 0.8, 0.6))
    Vt, Ft = icosphere(2, (1.1, 0.75, 0.6))
    write_mesh(tmp_path / "src.obj", Vs, Fs)
    write_mesh(tmp_path / "tgt.ply", Vt, Ft)
    for i, a in enumerate((0.2, -0.3, 0.5), start=1):
        write_mesh(tmp_path / f"pose-{i}.obj", bend(Vs, a), Fs)
    np.savetxt(tmp_path / "pairs.txt", np.c_[np.arange(len(Fs)), np.arange(len(Fs))], fmt="%d")
    idx = np.arange(0, Vs.shape[0], 17)
    write_markers(tmp_path / "markers.txt", np.c_[idx, idx])
    return tmp_path, (Vs, Fs, Vt, Ft)


def run(capsys, *argv):
    code = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


def correspond_pairs(capsys, d):
    """``correspond`` of the fixture's meshes from its triangle pairs into ``d / "c.npz"``: (code, out, err)."""
    return run(
        capsys,
        "correspond",
        d / "src.obj",
        d / "tgt.ply",
        "--triangle-pairs",
        d / "pairs.txt",
        "-o",
        d / "c.npz",
    )


def test_correspond_and_transfer_end_to_end(meshes, capsys):
    d, (Vs, Fs, Vt, Ft) = meshes
    code, _, err = run(
        capsys,
        "correspond",
        d / "src.obj",
        d / "tgt.ply",
        "--markers",
        d / "markers.txt",
        "-o",
        d / "c.npz",
        "--stats",
        d / "cstats.json",
    )
    assert code == 0, err
    assert "level 5" in err and "coverage" in err
    stats = json.loads((d / "cstats.json").read_text())
    assert {"time_s", "iterations", "coverage_source", "coverage_target"} <= set(stats)
    corr = load_correspondence(d / "c.npz")
    assert np.array_equal(corr.F_tgt, Ft)
    code, _, err = run(
        capsys, "transfer", d / "c.npz", d / "pose-*.obj", "-o", d / "out", "--stats", d / "t.json"
    )
    assert code == 0, err
    for i in (1, 2, 3):
        V, F = read_mesh(d / "out" / f"pose-{i}.obj")
        assert V.shape == Vt.shape and np.array_equal(F, Ft) and np.isfinite(V).all()
    t = json.loads((d / "t.json").read_text())
    assert {"factor_s", "per_pose_s", "backend", "formulation"} <= set(t)
    assert t["formulation"] == "gradient" and t["n_poses"] == 3


def test_triangle_pairs_correspondence_and_full_precision(meshes, capsys):
    d, (Vs, Fs, Vt, Ft) = meshes
    assert (
        run(
            capsys,
            "correspond",
            d / "src.obj",
            d / "src.obj",
            "--triangle-pairs",
            d / "pairs.txt",
            "-o",
            d / "self.npz",
        )[0]
        == 0
    )
    assert (
        run(capsys, "transfer", d / "self.npz", d / "pose-1.obj", "-o", d / "o", "--formulation", "paper")[0]
        == 0
    )
    V, _ = read_mesh(d / "o" / "pose-1.obj")
    # Self-transfer through files: the pose comes back to ~1e-12, so nothing was rounded on the way.
    assert np.abs(V - bend(Vs, 0.2)).max() < 1e-10


def test_resume_skips_existing_and_overwrite_replaces(meshes, capsys):
    d, _ = meshes
    correspond_pairs(capsys, d)
    assert run(capsys, "transfer", d / "c.npz", d / "pose-1.obj", "-o", d / "out")[0] == 0
    before = (d / "out" / "pose-1.obj").stat().st_mtime_ns
    code, _, err = run(capsys, "transfer", d / "c.npz", d / "pose-1.obj", d / "pose-2.obj", "-o", d / "out")
    assert code == 0 and "skipping 1 poses already in" in err
    assert (d / "out" / "pose-1.obj").stat().st_mtime_ns == before
    assert (d / "out" / "pose-2.obj").exists()
    code, _, err = run(capsys, "transfer", d / "c.npz", d / "pose-1.obj", "-o", d / "out", "--overwrite")
    assert code == 0 and "skipping" not in err


@pytest.mark.parametrize(
    "argv, match",
    [
        (
            [
                "correspond",
                "{d}/missing.obj",
                "{d}/tgt.ply",
                "--markers",
                "{d}/markers.txt",
                "-o",
                "{d}/c.npz",
            ],
            "missing.obj",
        ),
        (["correspond", "{d}/src.obj", "{d}/tgt.ply", "-o", "{d}/c.npz"], "exactly one of --markers"),
        (
            ["correspond", "{d}/src.obj", "{d}/tgt.ply", "--markers", "{d}/pairs.txt", "-o", "{d}/c.npz"],
            "pairs.txt",
        ),
        (["transfer", "{d}/nothing.npz", "{d}/pose-1.obj", "-o", "{d}/out"], "nothing.npz"),
        (["transfer", "{d}/markers.txt", "{d}/pose-1.obj", "-o", "{d}/out"], "markers.txt"),
    ],
)
def test_bad_input_one_line_exit_2_no_output(meshes, capsys, argv, match):
    d, _ = meshes
    code, out, err = run(capsys, *[a.format(d=d) for a in argv])
    assert code == 2
    errors = [line for line in err.strip().splitlines() if line.startswith("error")]
    # Progress lines may come first; the error is one line, the last, naming the culprit.
    assert len(errors) == 1 and err.strip().splitlines()[-1] == errors[0] and match in errors[0]
    assert "Traceback" not in err
    assert not (d / "c.npz").exists() and not (d / "out").exists()


def test_pose_with_other_faces_refused(meshes, capsys):
    d, (Vs, Fs, Vt, Ft) = meshes
    correspond_pairs(capsys, d)
    write_mesh(d / "bad.obj", Vs[:-1], Fs[Fs.max(axis=1) < Vs.shape[0] - 1])
    code, _, err = run(capsys, "transfer", d / "c.npz", d / "bad.obj", "-o", d / "out")
    assert code == 2 and "bad.obj" in err and "vertices" in err
    assert not (d / "out" / "bad.obj").exists()


def test_debug_shows_traceback(meshes):
    d, _ = meshes
    with pytest.raises(Exception, match="missing.obj"):
        main(
            [
                "--debug",
                "correspond",
                str(d / "missing.obj"),
                str(d / "tgt.ply"),
                "--markers",
                str(d / "markers.txt"),
                "-o",
                str(d / "c.npz"),
            ]
        )


@pytest.mark.slow
def test_demo(tmp_path, capsys):
    code, _, err = run(capsys, "demo", "-o", tmp_path / "demo")
    assert code == 0, err
    summary = json.loads((tmp_path / "demo" / "summary.json").read_text())
    assert summary["mean_rms"] <= 0.010 and summary["mean_max"] <= 0.030
    assert len(list((tmp_path / "demo" / "camel-gallop").glob("*.obj"))) == 48


def _tree(root) -> dict:
    """Every file below ``root`` with its bytes (links as their target's name)."""
    import os

    out = {}
    for dirpath, _, files in os.walk(root):
        for n in files:
            p = os.path.join(dirpath, n)
            out[os.path.relpath(p, root)] = (
                ("link", os.readlink(p)) if os.path.islink(p) else open(p, "rb").read()
            )
    return out


@pytest.mark.parametrize(
    "stats",
    [
        "{d}/out",  # the output folder itself
        "{d}/out/pose-1.obj",  # where a transferred pose goes: the resume would then skip it
    ],
)
def test_transfer_stats_may_not_be_an_output(meshes, capsys, stats):
    d, _ = meshes
    correspond_pairs(capsys, d)
    before = _tree(d)
    code, _, err = run(
        capsys, "transfer", d / "c.npz", d / "pose-1.obj", "-o", d / "out", "--stats", stats.format(d=d)
    )
    assert code == 2 and "cannot write" in err and len(err.strip().splitlines()) == 1
    assert _tree(d) == before  # nothing written, nothing created


def test_transfer_never_writes_onto_a_checked_mesh_through_a_link(meshes, capsys):
    """An output pose that is a link to the --target mesh is refused, even with --overwrite."""
    d, _ = meshes
    correspond_pairs(capsys, d)
    (d / "out").mkdir()
    (d / "out" / "pose-1.ply").symlink_to(d / "tgt.ply")
    before = _tree(d)
    argv = ["transfer", d / "c.npz", d / "pose-1.obj", "-o", d / "out", "--format", "ply"]
    code, _, err = run(capsys, *argv, "--target", d / "tgt.ply", "--overwrite")
    assert code == 2 and "would overwrite the input" in err and "tgt.ply" in err
    assert _tree(d) == before


@pytest.mark.parametrize("flag", ["--close-holes", "--min-component-faces"])
def test_clean_refuses_counts_beyond_pymeshlab(meshes, capsys, flag):
    d, _ = meshes
    code, _, err = run(capsys, "clean", d / "src.obj", "-o", d / "clean.obj", flag, "99999999999999999999")
    assert code == 2 and "pymeshlab's limit" in err and "Traceback" not in err
    assert not (d / "clean.obj").exists()


def test_propose_markers_refuses_an_ambiguous_pair_in_one_line(meshes, capsys):
    """Two ellipsoids: every sign flip of the principal axes fits as well, so the proposal is
    unreliable: one line, exit 2, no marker file."""
    d, _ = meshes
    code, _, err = run(capsys, "propose-markers", d / "src.obj", d / "tgt.ply", "-o", d / "m.txt")
    assert code == 2 and err.strip().splitlines()[-1].startswith("error: automatic markers")
    assert "Traceback" not in err and not (d / "m.txt").exists()
    code, _, err = run(capsys, "correspond", d / "src.obj", d / "tgt.ply", "--auto", "-o", d / "c.npz")
    assert code == 2 and "automatic markers" in err and not (d / "c.npz").exists()
    with pytest.raises(SystemExit) as exc:  # argparse: --auto and --markers exclude each other
        run(
            capsys,
            "correspond",
            d / "src.obj",
            d / "tgt.ply",
            "--auto",
            "--markers",
            d / "markers.txt",
            "-o",
            d / "c.npz",
        )
    assert exc.value.code == 2 and not (d / "c.npz").exists()


@pytest.mark.slow
def test_propose_markers_and_correspond_auto_on_the_horse_and_camel(tmp_path, capsys):
    """The proposal file is a marker file every reader takes, with one confidence per pair in [0, 1];
    ``correspond --auto`` uses the same proposal and names it in its statistics."""
    from deftransfer import datasets
    from deftransfer.markers import read_marker_confidences, read_markers

    horse, camel = datasets.load_horse(), datasets.load_camel()
    write_mesh(tmp_path / "h.obj", horse.V, horse.F)
    write_mesh(tmp_path / "c.obj", camel.V, camel.F)
    code, _, err = run(
        capsys, "propose-markers", tmp_path / "h.obj", tmp_path / "c.obj", "-o", tmp_path / "m.txt"
    )
    assert code == 0, err
    M = read_markers(tmp_path / "m.txt", n_source=len(horse.V), n_target=len(camel.V))
    conf = read_marker_confidences(tmp_path / "m.txt")
    assert M.shape[0] >= 5 and conf.shape == (M.shape[0],) and np.all((conf >= 0) & (conf <= 1))
    args = ["correspond", tmp_path / "h.obj", tmp_path / "c.obj", "--auto", "-o", tmp_path / "c.npz"]
    code, _, err = run(capsys, *args, "--stats", tmp_path / "s.json", "-q")
    assert code == 0, err
    stats = json.loads((tmp_path / "s.json").read_text())
    assert np.array_equal(np.array(stats["proposal"]["markers"]), M)
    assert load_correspondence(tmp_path / "c.npz").params["method"] == "auto"


def test_a_mesh_given_before_the_correspondence_is_named(meshes, capsys):
    d, _ = meshes
    assert correspond_pairs(capsys, d)[0] == 0
    code, _, err = run(capsys, "transfer", d / "pose-1.obj", d / "c.npz", "-o", d / "out")
    assert code == 2 and "the correspondence comes first" in err and f"transfer {d / 'c.npz'} POSE" in err
    assert not (d / "out").exists()


def test_interactive_views_without_a_display_say_what_works(meshes, capsys, monkeypatch):
    d, _ = meshes
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    correspond_pairs(capsys, d)
    code, _, err = run(capsys, "view", "play", d / "c.npz", d / "pose-1.obj")
    assert code == 2 and "view transforms CORR POSE --screenshot" in err
    code, _, err = run(capsys, "pick", d / "src.obj", d / "tgt.ply", "-o", d / "m.txt")
    assert code == 2 and "propose-markers" in err and not (d / "m.txt").exists()
