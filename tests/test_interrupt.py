"""Nothing is lost: an interrupted batch transfer leaves only complete output files (no temporary
files), and running it again skips what is done (and says so) unless ``--overwrite``."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from _batchjobs import signal_after_progress
from _meshes import bend, icosphere
from deftransfer import io as dio
from deftransfer.cli import main
from deftransfer.io import load_correspondence, read_mesh, save_correspondence, write_mesh
from deftransfer.transfer import DeformationTransfer


def make_run(tmp_path: Path, n_poses: int, level: int = 1) -> tuple[Path, Path]:
    Vs, Fs = icosphere(level)
    Vt, Ft = icosphere(level, (1.2, 0.7, 0.5))
    corr = tmp_path / "c.npz"
    save_correspondence(corr, Vs, Fs, Vt, Ft, np.c_[np.arange(len(Fs)), np.arange(len(Fs))], {})
    poses = tmp_path / "poses"
    poses.mkdir()
    for i in range(n_poses):
        write_mesh(poses / f"p-{i:04d}.obj", bend(Vs, 0.5 * np.sin(i)), Fs)
    return corr, poses


def check_outputs(out: Path, n_vertices: int) -> list[Path]:
    """Every file in ``out`` is a complete mesh with the target's vertex count; no temporary files."""
    names = sorted(os.listdir(out))
    stray = [n for n in names if n.startswith(".") or n.endswith(".tmp")]
    assert stray == [], f"temporary files left behind: {stray}"
    files = [out / n for n in names]
    for f in files:
        V, F = read_mesh(f)
        assert V.shape == (n_vertices, 3) and np.isfinite(V).all()
    return files


def test_keyboard_interrupt_inside_a_write(tmp_path, capsys, monkeypatch):
    corr, poses = make_run(tmp_path, 10)
    out = tmp_path / "out"
    c = load_correspondence(corr)
    real_write = dio.write_mesh
    calls = []

    def write_then_interrupt(path, V, F, **kw):
        calls.append(path)
        if len(calls) <= 4:
            return real_write(path, V, F, **kw)
        with dio.atomic_write(path, "wb") as f:  # Ctrl-C half-way through the fifth file
            f.write(b"# written by deftransfer: half a file\nv 0 0")
            raise KeyboardInterrupt

    monkeypatch.setattr(dio, "write_mesh", write_then_interrupt)
    argv = ["transfer", str(corr), str(poses / "p-*.obj"), "-o", str(out)]
    assert main(argv) == 130
    err = capsys.readouterr().err
    assert err.strip().splitlines()[-1] == (
        "error: interrupted; the poses written so far are complete: run the same command again to resume"
    )
    done = check_outputs(out, len(c.V_tgt))
    assert [f.name for f in done] == [f"p-{i:04d}.obj" for i in range(4)]
    stamps = {f.name: f.stat().st_mtime_ns for f in done}

    monkeypatch.undo()
    assert main(argv) == 0
    err = capsys.readouterr().err
    assert f"skipping 4 poses already in {out} (use --overwrite to replace them)" in err
    assert "transferred 6/6 poses" in err
    files = check_outputs(out, len(c.V_tgt))
    assert len(files) == 10 and all(f.stat().st_mtime_ns == stamps[f.name] for f in files[:4])
    # what was written before and after the interruption is what one uninterrupted run gives
    dt = DeformationTransfer(c.V_src, c.F_src, c.V_tgt, c.F_tgt, c.pairs)
    X = np.stack([read_mesh(p)[0] for p in sorted(poses.iterdir())])
    Y = np.stack([read_mesh(f)[0] for f in files])
    assert np.abs(Y - dt.transfer(X)).max() < 1e-12

    assert main(argv) == 0
    err = capsys.readouterr().err
    assert "skipping 10 poses" in err and "nothing to do" in err
    assert main([*argv, "--overwrite"]) == 0
    err = capsys.readouterr().err
    assert "skipping" not in err and "transferred 10/10 poses" in err
    assert any(f.stat().st_mtime_ns != stamps[f.name] for f in files[:4])


@pytest.mark.parametrize(
    ("sig", "code", "word"), [(signal.SIGINT, 130, "interrupted"), (signal.SIGTERM, 143, "terminated")]
)
def test_real_signal_to_a_running_batch(tmp_path, capsys, sig, code, word):
    n = 300  # batches of 64: the signal lands while the first batch is being written
    corr, poses = make_run(tmp_path, n)
    out = tmp_path / "out"
    cmd = [
        sys.executable,
        "-m",
        "deftransfer.cli",
        "transfer",
        str(corr),
        str(poses / "*.obj"),
        "-o",
        str(out),
    ]
    proc = subprocess.Popen(  # SIGINT's default restored: a background job's children would ignore it
        cmd,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )
    try:
        signal_after_progress(proc, lambda: len(list(out.glob("p-*.obj"))), 3, sig)  # complete outputs
        _, err = proc.communicate(timeout=300)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == code, (proc.returncode, err[-2000:])
    assert err.strip().splitlines()[-1].startswith(f"error: {word}; the poses written so far are complete")
    assert "Traceback" not in err
    done = check_outputs(out, 42)
    assert 0 < len(done) < n, len(done)
    # run it again: what is there is kept, the rest is done
    argv = ["transfer", str(corr), str(poses / "*.obj"), "-o", str(out)]
    assert main(argv) == 0
    err = capsys.readouterr().err
    assert (
        f"skipping {len(done)} poses already in" in err
        and f"transferred {n - len(done)}/{n - len(done)}" in err
    )
    assert len(check_outputs(out, 42)) == n


def test_module_runs_as_python_dash_m(tmp_path):
    for mod in ("deftransfer.cli", "deftransfer"):
        r = subprocess.run(
            [
                sys.executable,
                "-m",
                mod,
                "transfer",
                str(tmp_path / "none.npz"),
                "x.obj",
                "-o",
                str(tmp_path / "o"),
            ],
            capture_output=True,
            text=True,
            timeout=60,
        )
        assert (
            r.returncode == 2
            and r.stderr.strip() == f"error: cannot load correspondence {tmp_path / 'none.npz'}: no such file"
        )
