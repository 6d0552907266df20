"""``deftransfer batch``: the jobs file checked up front, the same outputs serially, on 2 Dask workers
and through ``deftransfer transfer``, one factorization per (worker, correspondence), failures
isolated, resuming after SIGINT and SIGKILL."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from _batchjobs import clear_worker_cache, signal_after_progress, wait_for_group_exit, write_jobs
from _meshes import bend, icosphere
from deftransfer import batch as db
from deftransfer.batch import cluster as dbc
from deftransfer.batch import jobs as dbj
from deftransfer.batch import plan as dbp
from deftransfer.batch import work as dbw
from deftransfer.cli import main
from deftransfer.geometry import bounding_box_diagonal
from deftransfer.io import read_mesh, save_correspondence, write_mesh

TARGETS = {"wide": (1.2, 0.7, 0.5), "tall": (0.5, 1.0, 2.0)}


def make_library(root: Path, n_clips: int = 3, n_frames: int = 5, level: int = 2) -> Path:
    """Two correspondences (one source, two targets), clips of bent poses, and a jobs file for all."""
    Vs, Fs = icosphere(level)
    pairs = np.c_[np.arange(len(Fs)), np.arange(len(Fs))]
    for name, radii in TARGETS.items():
        save_correspondence(root / f"{name}.npz", Vs, Fs, *icosphere(level, radii), pairs, {})
    jobs = []
    for c in range(n_clips):
        clip = root / "clips" / f"clip-{c}"
        clip.mkdir(parents=True)
        for i in range(n_frames):
            write_mesh(clip / f"f-{i:03d}.obj", bend(Vs, 0.4 * np.sin(1 + i + 3 * c)), Fs)
        for name in TARGETS:
            jobs.append(
                {"correspondence": f"{name}.npz", "poses": f"clips/clip-{c}/*.obj", "output": f"{name}/{c}"}
            )
    write_jobs(root / "jobs.json", jobs)
    return root / "jobs.json"


@pytest.fixture(autouse=True)
def fresh_worker_cache():
    clear_worker_cache()


def outputs(out: Path) -> dict[str, np.ndarray]:
    """Every pose file below ``out`` → its vertices; no temporary files anywhere."""
    found = {}
    for dirpath, _, names in os.walk(out):
        for n in names:
            assert not n.startswith(".") and not n.endswith(".tmp"), f"temporary file left: {dirpath}/{n}"
            if n != db.SUMMARY_NAME:
                p = Path(dirpath) / n
                found[str(p.relative_to(out))] = read_mesh(p)[0]
    return found


def summary(out: Path) -> dict:
    return json.loads((out / db.SUMMARY_NAME).read_text())


# ----------------------------------------------------------------------------------------------------
# the jobs file
# ----------------------------------------------------------------------------------------------------

GOOD = {"correspondence": "wide.npz", "poses": "clips/clip-0/*.obj", "output": "w"}


@pytest.mark.parametrize(
    ("jobs", "match"),
    [
        ([], r"'jobs' should be a non-empty list"),
        ([{**GOOD, "extra": 1}], r"job 1 \(output 'w'\): unknown key\(s\) extra"),
        ([{"correspondence": "wide.npz", "output": "w"}], r"job 1 \(output 'w'\): missing poses"),
        (
            [{**GOOD, "correspondence": "none.npz"}],
            r"job 1 \(output 'w'\): correspondence .*none.npz: no such file",
        ),
        (
            [{**GOOD, "poses": "clips/nothing-*.obj"}],
            r"job 1 \(output 'w'\): the pattern .*nothing-\*.obj matches no",
        ),
        ([{**GOOD, "poses": []}], r"'poses' should be a file, a glob or a non-empty list"),
        (
            [GOOD, {**GOOD, "poses": "clips/clip-1/*.obj"}],
            r"job 2 \(output 'w'\) has the same output as job 1",
        ),
        ([GOOD, {**GOOD, "output": "w/x"}], r"job 2 \(output 'w/x'\) is inside the output of job 1"),
        ([{**GOOD, "output": "../w"}], r"'output' '../w' is not a sub-folder of the output folder"),
        ([{**GOOD, "output": "a/../.."}], r"is not a sub-folder of the output folder"),
        ([{**GOOD, "output": "/tmp/w"}], r"'output' should be relative to the output folder"),
        ([{**GOOD, "output": db.SUMMARY_NAME}], r"is the name of the batch summary"),
        (
            [{**GOOD, "formulation": "magic"}],
            r"formulation should be one of 'gradient', 'paper', got 'magic'",
        ),
        ([{**GOOD, "format": "stl"}], r"format should be one of 'obj', 'ply', 'off'"),
        ([7], r"job 1 should be a mapping"),
    ],
)
def test_bad_jobs_are_refused_up_front(tmp_path, capsys, jobs, match):
    make_library(tmp_path, n_clips=2, n_frames=2)
    bad = write_jobs(tmp_path / "bad.json", jobs)
    with pytest.raises(dbj.InputError, match=match):
        db.read_jobs(bad, tmp_path / "out")
    assert main(["batch", str(bad), "-o", str(tmp_path / "out"), "--workers", "0"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"error: {bad}: ")
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize(
    ("name", "text", "match"),
    [
        ("j.yaml", "jobs: [\n  {a: 1\n", r"line \d+: invalid YAML"),
        ("j.yaml", "jobs: !!python/object/apply:os.system ['true']\n", r"invalid YAML"),
        ("j.yaml", "jobs: []\nmore: 1\n", r"one key, 'jobs', got \['jobs', 'more'\]"),
        ("j.json", '{"jobs": [', r"line 1: invalid JSON"),
        ("j.txt", "jobs: []", r"should end in .yaml, .yml or .json"),
        ("j.yaml", "- a\n- b\n", r"one key, 'jobs', got list"),
    ],
)
def test_bad_jobs_files(tmp_path, name, text, match):
    (tmp_path / name).write_text(text)
    with pytest.raises(dbj.InputError, match=match):
        db.read_jobs(tmp_path / name, tmp_path / "out")


def test_jobs_file_size_is_bounded_and_paths_are_relative_to_it(tmp_path, monkeypatch):
    (tmp_path / "lib").mkdir()
    make_library(tmp_path / "lib", n_clips=1, n_frames=2)
    yaml_jobs = tmp_path / "lib" / "jobs.yaml"
    yaml_jobs.write_text(
        "jobs:\n  - correspondence: wide.npz\n    poses: [clips/clip-0/f-001.obj, clips/clip-0/f-000.obj]\n    output: w\n    format: ply\n"
    )
    (job,) = db.read_jobs(yaml_jobs, tmp_path / "out")
    assert job.correspondence == str(tmp_path / "lib" / "wide.npz")
    assert [Path(p).name for p in job.poses] == ["f-001.obj", "f-000.obj"]
    assert job.outputs == (
        str(tmp_path / "out" / "w" / "f-001.ply"),
        str(tmp_path / "out" / "w" / "f-000.ply"),
    )
    monkeypatch.setattr(dbj, "MAX_JOBS_BYTES", 20)
    with pytest.raises(dbj.InputError, match=r"jobs.yaml: the file is \d+ bytes, more than the 20 bytes"):
        db.read_jobs(yaml_jobs, tmp_path / "out")


def test_output_through_a_symlink_out_of_the_folder_is_refused(tmp_path):
    jobs = make_library(tmp_path, n_clips=1, n_frames=1)
    (tmp_path / "out").mkdir()
    (tmp_path / "elsewhere").mkdir()
    (tmp_path / "out" / "link").symlink_to(tmp_path / "elsewhere")
    bad = write_jobs(jobs, [{**GOOD, "output": "link/w"}])
    with pytest.raises(dbj.InputError, match=r"leads out of the output folder \(through a symlink\)"):
        db.read_jobs(bad, tmp_path / "out")


# ----------------------------------------------------------------------------------------------------
# running: serial, resumed, failures
# ----------------------------------------------------------------------------------------------------


def test_serial_batch_equals_transfer_and_resumes(tmp_path, capsys):
    jobs = make_library(tmp_path)
    out = tmp_path / "out"
    assert main(["batch", str(jobs), "-o", str(out), "--workers", "0", "--chunk", "2"]) == 0
    got = outputs(out)
    assert len(got) == 2 * 3 * 5
    # one factorization per correspondence although every job has 3 chunks
    assert sorted(dbw._FACTORIZATIONS.values()) == [1, 1]
    s = summary(out)
    assert s["ok"] and s["totals"] == {"n_poses": 30, "written": 30, "skipped": 0, "failed": 0}
    for name in TARGETS:
        ref = tmp_path / f"ref-{name}"
        for c in range(3):
            argv = ["transfer", str(tmp_path / f"{name}.npz"), str(tmp_path / f"clips/clip-{c}/*.obj")]
            assert main([*argv, "-o", str(ref / str(c)), "-q"]) == 0
        diag = bounding_box_diagonal(read_mesh(next(ref.rglob("*.obj")))[0])
        for p, Y in outputs(ref).items():
            assert np.abs(got[f"{name}/{p}"] - Y).max() <= 1e-12 * diag
    stamps = {p: (out / p).stat().st_mtime_ns for p in got}
    capsys.readouterr()
    assert main(["batch", str(jobs), "-o", str(out), "--workers", "0"]) == 0
    assert "30 done already, 0 to do" in capsys.readouterr().err
    assert all((out / p).stat().st_mtime_ns == t for p, t in stamps.items())
    s = summary(out)
    assert s["totals"] == {"n_poses": 30, "written": 0, "skipped": 30, "failed": 0}
    assert all(j["status"] == "ok" for j in s["jobs"])


def test_a_bad_input_fails_its_job_alone(tmp_path, capsys):
    jobs = make_library(tmp_path, n_clips=2, n_frames=4)
    (tmp_path / "clips/clip-1/f-002.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")  # wrong size
    (tmp_path / "broken.npz").write_bytes(b"PK not really a zip")
    doc = json.loads(jobs.read_text())
    doc["jobs"].append({"correspondence": "broken.npz", "poses": "clips/clip-0/*.obj", "output": "broken"})
    write_jobs(jobs, doc["jobs"])
    out = tmp_path / "out"
    assert main(["batch", str(jobs), "-o", str(out), "--workers", "0", "--chunk", "3"]) == 1
    err = capsys.readouterr().err
    assert "error: 3 of 5 jobs failed; see" in err
    s = summary(out)
    by_output = {j["output"]: j for j in s["jobs"]}
    for name in TARGETS:
        assert by_output[f"{name}/0"]["status"] == "ok" and by_output[f"{name}/0"]["written"] == 4
        bad = by_output[f"{name}/1"]
        assert (bad["status"], bad["written"], bad["failed"]) == ("failed", 3, 1)
        assert "f-002.obj has 3 vertices" in bad["errors"][0]
    assert by_output["broken"]["failed"] == 4 and "broken.npz" in by_output["broken"]["errors"][0]
    assert s["totals"] == {"n_poses": 20, "written": 14, "skipped": 0, "failed": 6}
    assert not s["ok"] and s["n_failed_jobs"] == 3
    assert len(outputs(out)) == 14


def test_a_correspondence_changed_after_planning_is_refused(tmp_path):
    jobs = make_library(tmp_path, n_clips=1, n_frames=2)
    planned = db.read_jobs(jobs, tmp_path / "out")
    chunks, skipped = db.plan_chunks(planned)
    assert skipped == [0, 0] and [len(c.poses) for c in chunks] == [2, 2]
    (tmp_path / "wide.npz").write_bytes((tmp_path / "tall.npz").read_bytes())
    res = dbw.run_chunk(next(c for c in chunks if c.correspondence.endswith("wide.npz")))
    assert res["failed"] == 2 and "changed after the batch was planned" in res["errors"][0]


def test_stale_temporaries_of_dead_writers_are_removed(tmp_path):
    jobs = make_library(tmp_path, n_clips=1, n_frames=2)
    planned = db.read_jobs(jobs, tmp_path / "out")
    folder = Path(planned[0].outputs[0]).parent
    folder.mkdir(parents=True)
    dead = subprocess.run(
        [sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True
    )
    stale = folder / f".f-000.obj.{dead.stdout.strip()}-3-abc123.tmp"
    live = folder / f".f-001.obj.{os.getpid()}-0-xyz.tmp"
    other = folder / f".notes.txt.{dead.stdout.strip()}-0-q.tmp"
    for p in (stale, live, other):
        p.write_text("half")
    assert dbp._remove_stale_temporaries(planned) == 1
    assert not stale.exists() and live.exists() and other.exists()


# ----------------------------------------------------------------------------------------------------
# on Dask
# ----------------------------------------------------------------------------------------------------


@pytest.mark.slow
def test_two_dask_workers_give_the_serial_bits_and_factor_once_each(tmp_path):
    pytest.importorskip("dask.distributed")
    jobs = make_library(tmp_path, n_clips=3, n_frames=6)
    serial = db.run_batch(jobs, tmp_path / "serial", workers=0, chunk_size=2)
    dask = db.run_batch(jobs, tmp_path / "dask", workers=2, chunk_size=2)
    assert serial.ok and dask.ok and dask.totals()["written"] == 36
    a, b = outputs(tmp_path / "serial"), outputs(tmp_path / "dask")
    assert a.keys() == b.keys() and len(a) == 36
    for p in a:
        assert np.array_equal(a[p], b[p]), p
    assert (tmp_path / "serial" / "wide" / "0" / "f-000.obj").read_bytes() == (
        tmp_path / "dask" / "wide" / "0" / "f-000.obj"
    ).read_bytes()
    workers = dask.factorizations
    assert 1 <= len(workers) <= 2 and all(len(w) <= 2 for w in workers.values())
    assert all(n == 1 for w in workers.values() for n in w.values())
    assert {k for w in workers.values() for k in w} == {j.solver_key for j in db.read_jobs(jobs, tmp_path)}


def _n_outputs(out: Path) -> int:
    return sum(len([f for f in fs if f.endswith(".obj")]) for _, _, fs in os.walk(out)) if out.is_dir() else 0


@pytest.mark.slow
@pytest.mark.parametrize(("sig", "code"), [(signal.SIGINT, 130), (signal.SIGKILL, -signal.SIGKILL)])
def test_killed_batch_resumes_with_nothing_lost_or_redone(tmp_path, sig, code):
    pytest.importorskip("dask.distributed")
    jobs = make_library(tmp_path, n_clips=4, n_frames=60, level=3)
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "deftransfer.cli", "batch", str(jobs), "-o", str(out)]
    proc = subprocess.Popen(
        [*cmd, "--workers", "2", "--chunk", "3"],
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
        # a shell's background job ignores SIGINT, and so would the child: give it the default back
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )
    try:
        signal_after_progress(proc, lambda: _n_outputs(out), 20, sig, group=True)
        _, err = proc.communicate(timeout=300)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    assert proc.returncode == code, err[-3000:]
    if sig == signal.SIGINT:
        assert "error: interrupted; the poses written so far are complete" in err and "Traceback" not in err
        s = summary(out)
        assert s["interrupted"] and not s["ok"]
        assert s["totals"]["written"] == sum(1 for p in out.rglob("*.obj"))
    wait_for_group_exit(proc.pid)
    done = {p: (p.stat().st_ino, p.stat().st_mtime_ns) for p in out.rglob("*.obj")}
    assert 0 < len(done) < 480, len(done)
    r = subprocess.run([*cmd, "--workers", "0", "-q"], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    got = outputs(out)
    assert len(got) == 480 and all(V.shape == (642, 3) for V in got.values())
    assert all((p.stat().st_ino, p.stat().st_mtime_ns) == st for p, st in done.items())
    s = summary(out)
    assert s["ok"] and s["totals"] == {
        "n_poses": 480,
        "written": 480 - len(done),
        "skipped": len(done),
        "failed": 0,
    }


@pytest.mark.parametrize(
    ("extra", "match"),
    [
        (["--chunk", "0"], "chunk size should be at least 1, got 0"),
        (["--workers", "-1"], "workers should be 0"),
    ],
)
def test_bad_options_exit_2(tmp_path, capsys, extra, match):
    jobs = make_library(tmp_path, n_clips=1, n_frames=1)
    assert main(["batch", str(jobs), "-o", str(tmp_path / "out"), *extra]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and match in err[0]
    assert not (tmp_path / "out").exists()


@pytest.mark.slow
def test_an_existing_cluster_runs_the_same_jobs_and_stays_up(tmp_path):
    distributed = pytest.importorskip("dask.distributed")
    jobs = make_library(tmp_path, n_clips=2, n_frames=3)
    serial = db.run_batch(jobs, tmp_path / "serial", workers=0)
    with distributed.LocalCluster(n_workers=1, threads_per_worker=1, dashboard_address=None) as cluster:
        res = db.run_batch(jobs, tmp_path / "remote", scheduler=cluster.scheduler_address)
        assert res.ok and res.scheduler == cluster.scheduler_address and res.workers == 0
        assert len(cluster.scheduler.workers) == 1  # not closed by the batch
    a, b = outputs(tmp_path / "serial"), outputs(tmp_path / "remote")
    assert serial.ok and a.keys() == b.keys() and all(np.array_equal(a[p], b[p]) for p in a)
    assert [sorted(w.values()) for w in res.factorizations.values()] == [[1, 1]]


def test_bench_subdivided_pairs_point_at_the_children_of_each_target_face():
    import importlib.util

    from deftransfer.devtools import subdivide

    script = Path(__file__).resolve().parents[1] / "scripts" / "benchmarks" / "bench_batch.py"
    spec = importlib.util.spec_from_file_location("bench_batch", script)
    bb = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bb)
    V, F = icosphere(1)
    V2, F2, _ = subdivide(V, F, 1)
    pairs = np.c_[np.arange(len(F)), np.arange(len(F))[::-1]]
    sub = bb._subdivided_pairs(pairs, len(F))
    assert sub.shape == (4 * len(pairs), 2) and np.array_equal(np.sort(sub[:, 1]), np.arange(len(F2)))
    # the four children of a face are equal in area, so their centroids average to the parent's
    child_centroids = V2[F2[sub[:, 1]]].mean(axis=1).reshape(4, len(pairs), 3).mean(axis=0)
    assert np.abs(child_centroids - V[F[pairs[:, 1]]].mean(axis=1)).max() < 1e-12
    assert np.array_equal(sub[:, 0], np.tile(pairs[:, 0], 4))


def test_the_cost_model_runs_a_small_library_serially_and_a_large_one_on_a_cluster(tmp_path, monkeypatch):
    jobs = make_library(tmp_path, n_clips=2, n_frames=3)
    bad = write_jobs(jobs, [GOOD])
    planned = db.read_jobs(bad, tmp_path / "out")
    chunks, _ = db.plan_chunks(planned, 64)
    n, why = dbc.choose_workers(chunks, cpus=2)
    assert n == 0 and "serially" in why
    assert dbc.choose_workers(chunks, cpus=1)[0] == 0
    monkeypatch.setattr(dbc, "POSE_BYTE_S", 1.0)  # as if every byte took a second: the cluster pays off
    n, why = dbc.choose_workers(chunks, cpus=2)
    assert n == 2 and "cluster of 2" in why


def test_the_summary_line_says_none_failed(tmp_path, capsys):
    jobs = make_library(tmp_path, n_clips=1, n_frames=2)
    assert main(["batch", str(write_jobs(jobs, [GOOD])), "-o", str(tmp_path / "out")]) == 0
    err = capsys.readouterr().err
    assert "running serially" in err and "none failed (1 jobs)" in err


def _peer(behaviour: str):
    """A TCP server on loopback that accepts one connection and stays silent or sends junk."""
    import socket
    import threading

    srv = socket.socket()
    srv.bind(("127.0.0.1", 0))
    srv.listen(4)
    stop = threading.Event()

    def serve():
        srv.settimeout(0.2)
        conns = []
        while not stop.is_set():
            try:
                c, _ = srv.accept()
            except OSError:
                continue
            conns.append(c)
            if behaviour == "junk":
                c.sendall(b"\xff\x00not dask at all\r\n" * 64)
        for c in conns:
            c.close()
        srv.close()

    threading.Thread(target=serve, daemon=True).start()
    return f"tcp://127.0.0.1:{srv.getsockname()[1]}", stop


@pytest.mark.parametrize(
    "address, match",
    [
        ("bogus://127.0.0.1:1", "unknown scheme 'bogus'"),
        ("tcp://127.0.0.1:notaport", "a port 1..65535"),
        ("tcp://127.0.0.1:0", "a port 1..65535"),
        ("", "expected an address"),
    ],
)
def test_bad_scheduler_addresses_are_refused_before_any_work(tmp_path, capsys, address, match):
    jobs = make_library(tmp_path, n_clips=1, n_frames=1)
    code = main(["batch", str(write_jobs(jobs, [GOOD])), "-o", str(tmp_path / "out"), "--scheduler", address])
    err = capsys.readouterr().err
    assert code == 2 and re.search(match, err) and err.count("\n") == 1 and not (tmp_path / "out").exists()


@pytest.mark.parametrize(
    "behaviour, match", [("silent", "did not answer within"), ("junk", "cannot connect")]
)
def test_a_peer_that_is_no_scheduler_is_refused_within_the_timeout(
    tmp_path, capsys, monkeypatch, behaviour, match
):
    pytest.importorskip("distributed")
    monkeypatch.setattr(dbc, "CONNECT_TIMEOUT_S", 2.0)
    address, stop = _peer(behaviour)
    jobs = make_library(tmp_path, n_clips=1, n_frames=1)
    t = time.monotonic()
    try:
        code = main(
            ["batch", str(write_jobs(jobs, [GOOD])), "-o", str(tmp_path / "out"), "--scheduler", address]
        )
    finally:
        stop.set()
    err = capsys.readouterr().err
    assert code == 2 and match in err.strip().splitlines()[-1], err
    assert time.monotonic() - t < 60
