"""``deftransfer batch`` with one-file sequences: as poses (a task reads only its frames) and as outputs
(parts solved in chunks, joined by one writer), on the bundled horse and camel."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest

from _batchjobs import clear_worker_cache, signal_after_progress, wait_for_group_exit, write_jobs
from deftransfer import batch as db
from deftransfer import datasets
from deftransfer.batch import jobs as dbj
from deftransfer.batch import run as dbr
from deftransfer.batch import work as dbw
from deftransfer.cli import main
from deftransfer.errors import InputError
from deftransfer.geometry import bounding_box_diagonal
from deftransfer.io import read_mesh, save_correspondence, write_mesh
from deftransfer.io.sequences import load_sequence, read_sequence_header, write_sequence

N_FRAMES = 6
#: USD stores float32: a coordinate read back differs from the float64 one by at most half an ulp.
F32_REL = 2.0**-24


@pytest.fixture(scope="module")
def lib(tmp_path_factory) -> Path:
    """The horse → camel correspondence, 6 gallop frames as .npz (30 fps) and .usdc sequences with
    their own frame names, 3 more frames as PLY files, a camel sequence (the wrong mesh)."""
    root = tmp_path_factory.mktemp("seqlib")
    h, c = datasets.load_horse(), datasets.load_camel()
    save_correspondence(root / "hc.npz", h.V, h.F, c.V, c.F, datasets.triangle_pairs_horse_camel(), {})
    names = [f"gallop-{i:02d}" for i in range(N_FRAMES)]
    for ext in (".npz", ".usdc"):
        write_sequence(root / f"gallop{ext}", h.gallop[:N_FRAMES], h.F, names, fps=30)
    (root / "meshes").mkdir()
    for i in range(N_FRAMES, N_FRAMES + 3):
        write_mesh(root / "meshes" / f"pose-{i}.ply", h.gallop[i], h.F)
    for ext in (".npz", ".usda"):
        write_sequence(root / f"camel{ext}", np.stack([c.V, c.V]), c.F)
    return root


@pytest.fixture(autouse=True)
def fresh_worker_cache():
    clear_worker_cache()


def no_temporaries(out: Path) -> None:
    for dirpath, dirs, files in os.walk(out):
        for n in [*dirs, *files]:
            assert not n.startswith(".") and not n.endswith(".tmp"), f"left behind: {dirpath}/{n}"


def test_a_task_reads_exactly_its_frames(lib, tmp_path):
    h = datasets.load_horse()
    corr = type("C", (), {"V_src": h.V})
    X = h.gallop[:N_FRAMES]
    np.savez_compressed(tmp_path / "z.npz", points=X, faces=h.F)  # compressed: read up to the range
    for name in ("gallop.npz", "gallop.usdc", tmp_path / "z.npz"):
        path = str(lib / name)
        full = load_sequence(path)[0]
        for start, stop in ((0, 1), (2, 5), (5, 6)):
            assert np.array_equal(dbw._read_frames(path, start, stop, corr, None), full[start:stop])
    assert np.array_equal(dbw._read_frames(str(tmp_path / "z.npz"), 1, 4, corr, None), X[1:4])
    head = read_sequence_header(lib / "gallop.usdc")
    assert (head.n_frames, head.n_vertices, head.fps) == (N_FRAMES, len(h.V), 30.0)
    assert head.names[0] == "gallop-00" and np.array_equal(head.F, h.F)
    st = os.stat(lib / "gallop.npz")
    with pytest.raises(dbj.InputError, match="changed after the batch was planned"):
        dbw._read_frames(str(lib / "gallop.npz"), 0, 1, corr, (st.st_size + 1, st.st_mtime_ns))


@pytest.mark.parametrize("ext", [".npz", ".usdc"])
def test_sequence_in_folder_out_equals_transfer(lib, tmp_path, ext):
    jobs = write_jobs(
        tmp_path / "jobs.json",
        [
            {
                "correspondence": str(lib / "hc.npz"),
                "poses": str(lib / f"gallop{ext}"),
                "output": "camel",
                "format": "ply",
            }
        ],
    )
    res = db.run_batch(jobs, tmp_path / "out", workers=0, chunk_size=4)  # chunks: frames 0-3, 4-5
    assert res.ok and res.totals() == {"n_poses": N_FRAMES, "written": N_FRAMES, "skipped": 0, "failed": 0}
    ref = tmp_path / "ref"
    argv = [
        "transfer",
        str(lib / "hc.npz"),
        str(lib / f"gallop{ext}"),
        "-o",
        str(ref),
        "--format",
        "ply",
        "-q",
    ]
    assert main(argv) == 0
    want = sorted(p.name for p in ref.iterdir())
    assert want == [f"gallop-{i:02d}.ply" for i in range(N_FRAMES)]
    assert sorted(p.name for p in (tmp_path / "out" / "camel").iterdir()) == want
    diag = bounding_box_diagonal(datasets.load_camel().V)
    for name in want:
        Y, F = read_mesh(tmp_path / "out" / "camel" / name)
        Y_ref, F_ref = read_mesh(ref / name)
        assert np.array_equal(F, F_ref) and np.abs(Y - Y_ref).max() <= 1e-12 * diag


def test_folder_and_sequence_in_one_file_out(lib, tmp_path):
    corr = str(lib / "hc.npz")
    poses = [str(lib / "meshes" / "*.ply"), str(lib / "gallop.npz")]
    jobs = write_jobs(
        tmp_path / "jobs.json",
        [
            {"correspondence": corr, "poses": poses, "output": "camel/poses", "format": "ply"},
            {"correspondence": corr, "poses": poses, "output": "camel/all.npz"},
            {"correspondence": corr, "poses": poses, "output": "camel/all.usda"},
        ],
    )
    out = tmp_path / "out"
    res = db.run_batch(jobs, out, workers=0, chunk_size=4)
    n = N_FRAMES + 3
    assert res.ok and res.totals()["written"] == 3 * n and sorted(dbw._FACTORIZATIONS.values()) == [1]
    names = [f"pose-{i}" for i in range(N_FRAMES, n)] + [f"gallop-{i:02d}" for i in range(N_FRAMES)]
    meshes = np.stack([read_mesh(out / "camel" / "poses" / f"{k}.ply")[0] for k in names])
    c = datasets.load_camel()
    X, F, got_names, info = load_sequence(out / "camel" / "all.npz")
    assert got_names == names and np.array_equal(F, c.F) and np.array_equal(X, meshes)  # exactly
    assert info["fps"] == 30.0 and os.path.samefile(info["meta"]["correspondence"], corr)
    assert info["meta"]["correspondence_target_hash"] == read_mesh_hash(lib)
    U, F_u, u_names, u_info = load_sequence(out / "camel" / "all.usda")
    assert u_names == names and np.array_equal(F_u, c.F) and u_info["fps"] == 30.0
    assert np.all(np.abs(U - meshes) <= F32_REL * np.abs(meshes))  # float32 rounding, nothing more
    assert u_info["meta"]["formulation"] == "gradient"
    no_temporaries(out)


def read_mesh_hash(lib: Path) -> str:
    from deftransfer.io import load_correspondence

    return load_correspondence(lib / "hc.npz").hash_tgt


def test_two_workers_give_the_serial_bits_for_sequence_jobs(lib, tmp_path):
    pytest.importorskip("dask.distributed")
    corr = str(lib / "hc.npz")
    jobs = write_jobs(
        tmp_path / "jobs.json",
        [
            {"correspondence": corr, "poses": str(lib / "gallop.usdc"), "output": "frames", "format": "ply"},
            {"correspondence": corr, "poses": str(lib / "gallop.npz"), "output": "gallop.npz"},
            {"correspondence": corr, "poses": str(lib / "gallop.npz"), "output": "gallop.usda"},
        ],
    )
    serial = db.run_batch(jobs, tmp_path / "serial", workers=0, chunk_size=2)
    dask = db.run_batch(jobs, tmp_path / "dask", workers=2, chunk_size=2)
    assert serial.ok and dask.ok and dask.totals()["written"] == 3 * N_FRAMES
    for k in range(N_FRAMES):
        a, b = (tmp_path / d / "frames" / f"gallop-{k:02d}.ply" for d in ("serial", "dask"))
        assert a.read_bytes() == b.read_bytes()
    a, b = (load_sequence(tmp_path / d / "gallop.npz") for d in ("serial", "dask"))
    assert np.array_equal(a[0], b[0]) and a[2] == b[2] and a[3] == b[3]
    assert (tmp_path / "serial" / "gallop.usda").read_bytes() == (
        tmp_path / "dask" / "gallop.usda"
    ).read_bytes()
    no_temporaries(tmp_path / "dask")


def test_an_interrupted_file_output_resumes_from_its_parts(lib, tmp_path, monkeypatch):
    jobs = write_jobs(
        tmp_path / "jobs.json",
        [{"correspondence": str(lib / "hc.npz"), "poses": str(lib / "gallop.npz"), "output": "g/gallop.npz"}],
    )
    whole = db.run_batch(jobs, tmp_path / "whole", workers=0, chunk_size=2)
    assert whole.ok and whole.jobs[0].written == N_FRAMES
    out = tmp_path / "out"

    def stop(job):
        raise KeyboardInterrupt

    monkeypatch.setattr(dbr, "_assemble", stop)
    with pytest.raises(KeyboardInterrupt):
        db.run_batch(jobs, out, workers=0, chunk_size=2)
    monkeypatch.undo()
    s = json.loads((out / db.SUMMARY_NAME).read_text())
    assert (
        s["interrupted"] and s["jobs"][0]["status"] == "incomplete" and s["jobs"][0]["in_parts"] == N_FRAMES
    )
    parts = out / "g" / ".gallop.npz.parts"
    assert not (out / "g" / "gallop.npz").exists()
    assert sorted(p.name for p in parts.iterdir()) == [f"frames-{s:06d}-{s + 2:06d}.npz" for s in (0, 2, 4)]
    (parts / "frames-000002-000004.npz").unlink()  # as if the run had stopped before this chunk
    (parts / ".frames-000002-000004.npz.99999999-0-x.tmp").write_bytes(b"half")  # a dead writer's
    dbw._FACTORIZATIONS.clear()
    res = db.run_batch(jobs, out, workers=0, chunk_size=4)  # another chunk size: the parts still fit
    j = res.jobs[0]
    assert res.ok and res.stale_removed == 1 and (j.written, j.reused, j.skipped) == (N_FRAMES, 4, 0)
    a, b = load_sequence(out / "g" / "gallop.npz"), load_sequence(tmp_path / "whole" / "g" / "gallop.npz")
    assert np.array_equal(a[0], b[0]) and a[2] == b[2] and a[3] == b[3]
    no_temporaries(out)
    again = db.run_batch(jobs, out, workers=0)
    assert again.ok and (again.jobs[0].written, again.jobs[0].skipped) == (0, N_FRAMES)


def test_parts_of_other_inputs_are_not_reused(lib, tmp_path, monkeypatch):
    h = datasets.load_horse()
    seq = tmp_path / "clip.npz"
    write_sequence(seq, h.gallop[:4], h.F)
    jobs = write_jobs(
        tmp_path / "jobs.json",
        [{"correspondence": str(lib / "hc.npz"), "poses": str(seq), "output": "c.npz"}],
    )
    monkeypatch.setattr(dbr, "_assemble", lambda job: (_ for _ in ()).throw(KeyboardInterrupt))
    with pytest.raises(KeyboardInterrupt):
        db.run_batch(jobs, tmp_path / "out", workers=0, chunk_size=2)
    monkeypatch.undo()
    assert len(list((tmp_path / "out" / ".c.npz.parts").iterdir())) == 2
    write_sequence(seq, h.gallop[4:8], h.F)  # the clip changed: its old parts are of no use
    res = db.run_batch(jobs, tmp_path / "out", workers=0, chunk_size=2)
    assert res.ok and (res.jobs[0].written, res.jobs[0].reused) == (4, 0)
    assert db.run_batch(jobs, tmp_path / "fresh", workers=0, chunk_size=2).ok
    assert np.array_equal(
        load_sequence(tmp_path / "out" / "c.npz")[0], load_sequence(tmp_path / "fresh" / "c.npz")[0]
    )
    no_temporaries(tmp_path / "out")


def test_a_bad_frame_fails_its_file_output_and_leaves_no_file(lib, tmp_path):
    h = datasets.load_horse()
    X = h.gallop[:4].copy()
    X[3, 7, 1] = np.nan
    np.savez(tmp_path / "bad.npz", points=X, faces=h.F)
    corr = str(lib / "hc.npz")
    jobs = write_jobs(
        tmp_path / "jobs.json",
        [
            {"correspondence": corr, "poses": str(tmp_path / "bad.npz"), "output": "bad.npz"},
            {"correspondence": corr, "poses": str(tmp_path / "bad.npz"), "output": "bad", "format": "ply"},
        ],
    )
    res = db.run_batch(jobs, tmp_path / "out", workers=0, chunk_size=2)
    file_job, folder_job = res.jobs
    assert file_job.status == "failed" and file_job.failed == 2 and file_job.in_parts == 2
    assert "frame 3 vertex 7 is not finite" in file_job.errors[0]
    assert not (tmp_path / "out" / "bad.npz").exists()
    assert (folder_job.written, folder_job.failed) == (3, 1)  # a folder output loses only the bad frame
    assert sorted(p.name for p in (tmp_path / "out" / "bad").iterdir()) == [
        f"frame-000{i}.ply" for i in (1, 2, 3)
    ]  # frame-0004 bad


def _bad_jobs(lib: Path, tmp: Path) -> dict:
    corr = str(lib / "hc.npz")
    good = {"correspondence": corr, "poses": str(lib / "gallop.npz"), "output": "g.npz"}
    write_mesh(tmp / "gallop-00.ply", datasets.load_horse().V, datasets.load_horse().F)
    (tmp / "junk.usda").write_text("not a layer\n")
    return {
        "missing": ([{**good, "poses": str(tmp / "none.npz")}], r"none.npz: no such file"),
        "not a sequence": ([{**good, "poses": corr}], r"hc.npz: no 'points' array"),
        "wrong mesh": (
            [{**good, "poses": str(lib / "camel.npz")}],
            r"vertices per frame but the correspondence's",
        ),
        "usd wrong mesh": (
            [{**good, "poses": str(lib / "camel.usda")}],
            r"camel.usda has \d+ vertices per frame but the correspondence's source mesh has \d+",
        ),
        "extension": (
            [{**good, "output": "g.obj"}],
            r"'output' 'g.obj' ends in '.obj', a file format that batch does not write",
        ),
        "same file": (
            [good, {**good, "poses": str(lib / "gallop.usdc")}],
            r"job 2 \(output 'g.npz'\) has the same",
        ),
        "format": ([{**good, "format": "ply"}], r"'format' is for a folder output"),
        "names": (
            [{**good, "poses": [str(tmp / "gallop-00.ply"), str(lib / "gallop.npz")]}],
            r"pose name 'gallop-00' appears twice",
        ),
        "folder names": (
            [{**good, "output": "g", "poses": [str(tmp / "gallop-00.ply"), str(lib / "gallop.npz")]}],
            r"would both be written to",
        ),
        "input": (
            [{**good, "poses": str(lib / "gallop.npz"), "output": "gallop.npz"}],
            r"it is also an input",
        ),
        "not usd": ([{**good, "poses": str(tmp / "junk.usda")}], r"junk.usda: not a USD layer"),
        "folder is a file": ([{**good, "output": "f/g.npz"}], r"out/f is a file, not a folder"),
    }


@pytest.mark.parametrize(
    "case",
    ["missing", "not a sequence", "wrong mesh", "usd wrong mesh", "extension", "same file", "format", "names"]
    + ["folder names", "input", "not usd", "folder is a file"],
)
def test_bad_sequence_jobs_exit_2_with_nothing_run(lib, tmp_path, capsys, case):
    jobs, match = _bad_jobs(lib, tmp_path)[case]
    out = lib if case == "input" else tmp_path / "out"  # "input": the output would be the input sequence
    if case == "folder is a file":
        out.mkdir()
        (out / "f").write_text("a file where the job's folder would be\n")
    bad = write_jobs(tmp_path / "bad.json", jobs)
    before = sorted(os.listdir(out)) if out.exists() else None
    with pytest.raises(dbj.InputError, match=match):
        db.read_jobs(bad, out)
    assert main(["batch", str(bad), "-o", str(out), "--workers", "0"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"error: {bad}: job ")
    assert (sorted(os.listdir(out)) if out.exists() else None) == before


@pytest.mark.slow
def test_a_killed_batch_of_sequence_outputs_resumes_from_its_parts(tmp_path):
    pytest.importorskip("dask.distributed")
    import signal
    import subprocess
    import sys

    from _meshes import bend, icosphere

    Vs, Fs = icosphere(3)
    save_correspondence(
        tmp_path / "c.npz",
        Vs,
        Fs,
        *icosphere(3, (1.2, 0.7, 0.5)),
        np.c_[np.arange(len(Fs)), np.arange(len(Fs))],
        {},
    )
    jobs = []
    for k in range(4):
        X = np.stack([bend(Vs, 0.4 * np.sin(1 + i + 3 * k)) for i in range(60)])
        write_sequence(tmp_path / f"clip-{k}.npz", X, Fs)
        jobs.append({"correspondence": "c.npz", "poses": f"clip-{k}.npz", "output": f"wide/clip-{k}.npz"})
    jobs_file = write_jobs(tmp_path / "jobs.json", jobs)
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "deftransfer.cli", "batch", str(jobs_file), "-o", str(out), "--chunk", "3"]
    proc = subprocess.Popen([*cmd, "--workers", "2"], stderr=subprocess.DEVNULL, start_new_session=True)
    try:
        signal_after_progress(
            proc, lambda: len(list(out.rglob("frames-*.npz"))), 6, signal.SIGKILL, group=True
        )
        proc.wait(timeout=120)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    wait_for_group_exit(proc.pid)
    files = [out / "wide" / f"clip-{k}.npz" for k in range(4)]
    assert not all(f.exists() for f in files)
    in_parts = 0
    for f in files:
        if not f.exists():
            for p in (f.parent / f".{f.name}.parts").glob("frames-*.npz"):
                a, b = (int(x) for x in p.stem.split("-")[1:])
                in_parts += b - a
    assert in_parts > 0
    r = subprocess.run([*cmd, "--workers", "0", "-q"], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    s = json.loads((out / db.SUMMARY_NAME).read_text())
    assert s["ok"] and sum(j["reused"] for j in s["jobs"]) == in_parts
    fresh = db.run_batch(jobs_file, tmp_path / "fresh", workers=0, chunk_size=3)
    assert fresh.ok
    for f in files:
        a, b = load_sequence(f), load_sequence(tmp_path / "fresh" / "wide" / f.name)
        assert np.array_equal(a[0], b[0]) and a[2] == b[2]
    no_temporaries(out)


@pytest.mark.parametrize("name", ["take.v2", "clips/run.001", "g.npz", "g.usdc"])
def test_dotted_folder_names_and_sequence_files_are_outputs(tmp_path, name):
    """A name with a dot that is not a file format's extension is a folder; a sequence extension a file."""
    assert dbj._output_name(name, tmp_path, "job 1") == os.path.normpath(name)


@pytest.mark.parametrize("name", ["g.obj", "g.PLY", "clips/g.glb", "g.abc"])
def test_outputs_named_like_other_files_are_refused(tmp_path, name):
    with pytest.raises(InputError, match="a file format that batch does not write"):
        dbj._output_name(name, tmp_path, "job 1")
