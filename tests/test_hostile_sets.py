"""Hostile sets, sequences and region files: the readers and writers of glTF, USD, ``.npz`` sequences and
per-vertex region files under attack. Every case ends with one ``error:`` line naming the file (exit 2
from the command line), quickly and within a 4 GB address space where memory is the target, and nothing
outside the named output is created or changed. The builders live in ``_hostile.py``."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from _batchjobs import write_jobs
from _hostile import (
    GLTF_ATTACKS,
    _bomb_member,
    _doc,
    _stored,
    _zip,
    correspondence_dir,
    glb_set,
    gltf_attack,
    npy_bytes,
    npz_members,
    npz_sequence,
    one_error,
    run_limited,
    short_stored_member,
    tree,
    usd_naming,
)
from _meshes import bend, icosphere
from deftransfer.cli import main
from deftransfer.errors import InputError
from deftransfer.io import atomic_write, write_json, write_mesh
from deftransfer.io._input import json_depth
from deftransfer.io.gltf import read_gltf_blendshapes, write_gltf_blendshapes
from deftransfer.io.regions import read_index_file, read_scalar_file
from deftransfer.io.sequences import (
    BlendshapeSet,
    load_sequence,
    read_blendshapes,
    read_sequence_frames,
    read_sequence_header,
    write_blendshapes,
    write_sequence,
)
from deftransfer.io.usd import read_usd_blendshapes, read_usd_sequence, write_usd_blendshapes

VALID = Path(__file__).resolve().parent / "data" / "valid"


def run(capsys, *argv):
    code = main([str(a) for a in argv])
    _, err = capsys.readouterr()
    return code, err


def _set(S=3):
    V, F = icosphere(1)
    D = np.stack([bend(V, 0.1 * (k + 1)) - V for k in range(S)])
    return V, F, D


# ----------------------------------------------------------------------------------------------------
# 16. a full disk: every writer names the file
# ----------------------------------------------------------------------------------------------------

#: Writes one file of each output format under an RLIMIT_FSIZE limit (the kernel then fails the write
#: that crosses it with EFBIG, as a full disk fails it with ENOSPC) and prints what each writer raised.
_FSIZE_SCRIPT = """
import resource, signal, sys
import numpy as np
sys.path.insert(0, {tests!r})
from _meshes import bend, icosphere
from deftransfer.io import write_json, write_mesh
from deftransfer.io.sequences import (
    BlendshapeSet,
    load_sequence,
    read_blendshapes,
    read_sequence_frames,
    read_sequence_header,
    write_blendshapes,
    write_sequence,
)
import deftransfer.io.usd, deftransfer.io.gltf, pxr.Usd, pygltflib  # imported before the limit
out = sys.argv[1]
V, F = icosphere(2)
X = np.stack([bend(V, a) for a in np.linspace(0, 1, 8)])
bset = BlendshapeSet(V, F, X[1:4] - V, ["a", "b", "c"])
signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
resource.setrlimit(resource.RLIMIT_FSIZE, (4096, 4096))
for name, write in [
    ("m.obj", lambda p: write_mesh(p, V, F)),
    ("m.ply", lambda p: write_mesh(p, V, F)),
    ("m.off", lambda p: write_mesh(p, V, F)),
    ("s.npz", lambda p: write_sequence(p, X, F)),
    ("s.usda", lambda p: write_sequence(p, X, F)),
    ("s.usdc", lambda p: write_sequence(p, X, F)),
    ("b.usd", lambda p: write_blendshapes(p, bset)),
    ("b.glb", lambda p: write_blendshapes(p, bset)),
    ("b.gltf", lambda p: write_blendshapes(p, bset)),
    ("j.json", lambda p: write_json(p, {{"x": list(range(5000))}})),
]:
    try:
        write(f"{{out}}/{{name}}")
        print(name, "written")
    except Exception as exc:
        print(name, type(exc).__name__, str(exc).replace(chr(10), " "))
"""


def test_every_writer_names_the_file_when_the_disk_refuses_a_write(tmp_path):
    code = _FSIZE_SCRIPT.format(tests=str(Path(__file__).parent))
    r = subprocess.run(
        [sys.executable, "-c", code, str(tmp_path)], capture_output=True, text=True, timeout=120
    )
    lines = r.stdout.strip().splitlines()
    assert r.returncode == 0 and len(lines) == 10, r.stdout + r.stderr
    for line in lines:
        name = line.split()[0]
        assert line == f"{name} InputError cannot write {tmp_path}/{name}: File too large", line
    assert os.listdir(tmp_path) == []  # no temporary left, nothing under the final names


def _fail_fsync(monkeypatch, errno_=28):
    def fsync(fd):
        raise OSError(errno_, os.strerror(errno_))

    monkeypatch.setattr(os, "fsync", fsync)


def test_a_failing_flush_or_rename_names_the_file_and_leaves_the_old_one(tmp_path, monkeypatch):
    (tmp_path / "keep.json").write_text('{"old": 1}\n')
    _fail_fsync(monkeypatch)
    with pytest.raises(InputError, match=r"cannot write .*keep\.json: No space left on device$"):
        write_json(tmp_path / "keep.json", {"new": 2})
    monkeypatch.undo()
    assert (tmp_path / "keep.json").read_text() == '{"old": 1}\n' and os.listdir(tmp_path) == ["keep.json"]

    def replace(a, b):
        raise OSError(5, "Input/output error")

    monkeypatch.setattr(os, "replace", replace)
    with pytest.raises(InputError, match=r"cannot write .*m\.obj: Input/output error$"):
        write_mesh(tmp_path / "m.obj", *icosphere(0))
    assert os.listdir(tmp_path) == ["keep.json"]


def _tiny_tmpfs(path: Path) -> bool:
    path.mkdir()
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=64k", "tmpfs", str(path)], capture_output=True)
    return r.returncode == 0


def test_usdc_output_on_a_full_file_system(tmp_path, capsys):
    """The real thing where a tiny tmpfs can be mounted (as root); the RLIMIT_FSIZE test above covers
    every writer everywhere."""
    full = tmp_path / "full"
    if not _tiny_tmpfs(full):
        pytest.skip("cannot mount a tmpfs here (not root): the RLIMIT_FSIZE test covers the writers")
    try:
        V, F = icosphere(3)
        X = np.random.default_rng(0).normal(size=(20, *V.shape))
        np.savez(tmp_path / "poses.npz", points=X, faces=F)
        for ext in ("usdc", "usda", "npz"):
            with pytest.raises(InputError, match=rf"^cannot write {full}/s\.{ext}: No space left on device$"):
                write_sequence(full / f"s.{ext}", X, F)
            assert os.listdir(full) == []
    finally:
        subprocess.run(["umount", str(full)], check=True)


# ----------------------------------------------------------------------------------------------------
# 4. control characters in output names
# ----------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", ["a\x00b.obj", "a\nb.obj", "a\x1b[2Jb.obj", "tab\there.obj", "del\x7f.obj"])
def test_output_names_with_control_characters_are_refused(tmp_path, name):
    V, F = icosphere(0)
    with pytest.raises(
        InputError, match=r"cannot write '.*': (a path cannot hold a NUL|its name holds the control)"
    ):
        write_mesh(tmp_path / name, V, F)
    with pytest.raises(InputError, match="cannot write"), atomic_write(tmp_path / name) as f:
        f.write("x")
    assert os.listdir(tmp_path) == []


_CLI_FSIZE_SCRIPT = """
import resource, signal, sys
from deftransfer.cli import main
valid, out = sys.argv[1:3]
assert main(["transfer", f"{valid}/corr.npz", f"{valid}/pose.obj", "-o", f"{out}/warm.usdc", "-q"]) == 0
signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
resource.setrlimit(resource.RLIMIT_FSIZE, (256, 256))
sys.exit(main(["transfer", f"{valid}/corr.npz", f"{valid}/pose.obj", "-o", f"{out}/s.usdc", "-q"]))
"""


def test_usdc_output_of_transfer_on_a_refusing_disk_is_one_line(tmp_path):
    r = subprocess.run(
        [sys.executable, "-c", _CLI_FSIZE_SCRIPT, str(VALID), str(tmp_path)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert (
        r.returncode == 2 and one_error(r.stderr) == f"error: cannot write {tmp_path}/s.usdc: File too large"
    )
    assert sorted(os.listdir(tmp_path)) == ["warm.usdc"]


# ----------------------------------------------------------------------------------------------------
# 4, 5. control characters in shape and frame names; folder sets checked whole before writing
# ----------------------------------------------------------------------------------------------------


@pytest.fixture
def cd(tmp_path):
    """A folder with a correspondence ``c.npz`` and three poses of its source (see ``_hostile``)."""
    return tmp_path, correspondence_dir(tmp_path)


@pytest.mark.parametrize("bad", ["a\x00b", "jaw\x00", "x\x1by", "line\u2028sep", "c1\x85"])
def test_names_with_control_characters_are_refused_by_every_writer(tmp_path, bad):
    V, F, D = _set()
    names = [bad, "a\x00c" if "\x00" in bad else "other", "third"]
    for ext in ("usda", "usdc", "glb", "gltf", "npz"):
        p = tmp_path / f"s.{ext}"
        with pytest.raises(InputError, match=r"(shape|frame) name .* holds the control character U\+"):
            if ext == "npz":
                write_sequence(p, V + D, F, names)
            else:
                w = write_usd_blendshapes if ext.startswith("usd") else write_gltf_blendshapes
                w(p, V, F, D, names)
    with pytest.raises(InputError, match="holds the control character"):
        BlendshapeSet(V, F, D, names)
    assert os.listdir(tmp_path) == []


def test_a_set_whose_names_hold_control_characters_is_refused_on_reading(cd, capsys):
    d, (Vs, Fs, *_) = cd
    D = np.stack([bend(Vs, 0.2) - Vs, bend(Vs, -0.2) - Vs])
    glb_set(d / "src.glb", Vs, Fs, D, ["jaw\x00open", "jaw\x00close"])
    npz_sequence(d / "seq.npz", Vs + D, Fs, names=np.array(["f\x001", "f\x002"]))
    before = tree(d)
    for argv, shown in (
        (("blendshapes", d / "c.npz", d / "src.glb", "-o", d / "out.usda"), "src.glb"),
        (("blendshapes", d / "c.npz", d / "src.glb", "-o", d / "outdir"), "src.glb"),
        (("transfer", d / "c.npz", d / "seq.npz", "-o", d / "poses"), "seq.npz"),
        (("transfer", d / "c.npz", d / "seq.npz", "-o", d / "out.usdc"), "seq.npz"),
    ):
        code, err = run(capsys, *argv)
        line = one_error(err)
        assert code == 2 and shown in line and "holds the control character U+0000" in line, err
    assert tree(d) == before


def test_a_folder_set_is_checked_whole_before_the_first_file(tmp_path):
    V, F, D = _set()
    limit = 255
    for names, match in (
        (["ok", "x" * 300, "z"], rf"its name is 304 bytes, more than the {limit}"),
        (["ok", "y" * 252, "z"], rf"its name is 256 bytes, more than the {limit}"),  # fits only without .obj
        (["ok", "é" * 130, "z"], r"its name is 264 bytes"),  # 130 characters, 260 bytes
    ):
        bset = BlendshapeSet(V, F, D, names)
        for out in (tmp_path / "new", tmp_path / "deeper" / "new"):
            with pytest.raises(InputError, match=match):
                write_blendshapes(out, bset)
        assert os.listdir(tmp_path) == []
    (tmp_path / "old").mkdir()
    (tmp_path / "old" / "b.obj").symlink_to(tmp_path / "elsewhere.obj")
    with pytest.raises(InputError, match=r"old/b\.obj: it is a symbolic link"):
        write_blendshapes(tmp_path / "old", BlendshapeSet(V, F, D, ["a", "b", "c"]))
    assert sorted(os.listdir(tmp_path / "old")) == ["b.obj"]


def test_a_folder_set_from_the_command_line_is_all_or_nothing(cd, capsys):
    d, (Vs, Fs, *_) = cd
    D = np.stack([bend(Vs, a) - Vs for a in (0.2, -0.2, 0.4)])
    glb_set(d / "src.glb", Vs, Fs, D, ["first", "s" * 300, "last"])
    before = tree(d)
    code, err = run(capsys, "blendshapes", d / "c.npz", d / "src.glb", "-o", d / "out")
    assert code == 2 and "its name is 304 bytes" in one_error(err)
    assert tree(d) == before and not (d / "out").exists()


# ----------------------------------------------------------------------------------------------------
# 2. timing: frame rates and frame numbers
# ----------------------------------------------------------------------------------------------------

_BAD_TIMING = [
    ({"start_frame": 1e17}, r"start frame 1e\+17 is too large: frames 0 and 1 would share the time code"),
    ({"start_frame": -3e16}, r"start frame -3e\+16 is too large: frames 0 and 1"),
    ({"start_frame": float("nan")}, "start frame should be a finite number, got nan"),
    ({"start_frame": float("inf")}, "start frame should be a finite number, got inf"),
    ({"fps": float("nan")}, "fps should be a positive number of frames per second, got nan"),
    ({"fps": -3}, "fps should be a positive number .* got -3"),
    ({"fps": 0.0}, "fps should be a positive number .* got 0"),
    ({"fps": -0.0}, "fps should be a positive number .* got -0"),
    ({"fps": float("inf")}, "fps should be a positive number .* got inf"),
]


@pytest.mark.parametrize("ext", ["npz", "usda", "usdc"])
@pytest.mark.parametrize("timing, match", _BAD_TIMING)
def test_every_sequence_writer_checks_the_timing_first(tmp_path, ext, timing, match):
    V, F, D = _set(2)
    p = tmp_path / f"s.{ext}"
    with pytest.raises(InputError, match=rf"^cannot write {p}: {match}"):
        write_sequence(p, V + D, F, **timing)
    assert os.listdir(tmp_path) == []


def test_timing_at_the_edge_of_exact_frame_numbers_is_kept(tmp_path):
    V, F, D = _set(3)
    start = 2.0**53 - 3  # the last frames whose numbers are still exact and distinct
    for ext in ("npz", "usdc"):
        write_sequence(tmp_path / f"s.{ext}", V + D, F, fps=1e-3, start_frame=start)
        X, _, _, info = load_sequence(tmp_path / f"s.{ext}")
        assert info["start_frame"] == start and info["fps"] == 1e-3
    assert load_sequence(tmp_path / "s.usdc")[3]["times"] == [start, start + 1, start + 2]


@pytest.mark.parametrize(
    "flag, match",
    [
        (("--start-frame", "1e17"), r"start.frame .*1e\+17"),
        (("--start-frame=-3e16",), r"start.frame .*-3e\+16"),
        (("--fps", "nan"), r"fps should be a .*, got nan"),
        (("--fps", "-3"), r"fps .* got -3"),
        (("--fps", "0"), r"fps .* got 0"),
        (("--fps", "inf"), r"fps .* got inf"),
    ],
)
@pytest.mark.parametrize("ext", ["usdc", "npz"])
def test_transfer_refuses_bad_timing_and_writes_nothing(cd, capsys, flag, match, ext):
    """Checked where the options are made (the command line's output options) or, at the latest,
    by the writer before its first byte: one line, nothing written."""
    d, _ = cd
    before = tree(d)
    code, err = run(
        capsys, "transfer", d / "c.npz", d / "pose-1.obj", d / "pose-2.obj", "-o", d / f"o.{ext}", *flag
    )
    assert code == 2 and re.search(match, one_error(err)), err
    assert tree(d) == before


def _usda_with_rate(path: Path, rate: str) -> Path:
    V, F, D = _set(2)
    write_sequence(path, V + D, F, fps=24)
    text = path.read_text()
    assert text.count("timeCodesPerSecond = 24") == 1
    path.write_text(text.replace("timeCodesPerSecond = 24", f"timeCodesPerSecond = {rate}"))
    return path


@pytest.mark.parametrize("rate", ["-5", "0", "nan", "-inf"])
def test_sequence_files_with_bad_timing_are_refused_on_reading(cd, capsys, rate):
    d, (Vs, Fs, *_) = cd
    X = np.stack([bend(Vs, a) for a in (0.1, 0.2)])
    seqs = [
        npz_sequence(d / "fps.npz", X, Fs, fps=np.array(float(rate))),
        npz_sequence(d / "start.npz", X, Fs, start=np.array(1e17)),
    ]
    if rate != "nan":  # USD's text format has no NaN literal
        V, F, D = _set(2)
        write_sequence(d / "u.usda", Vs[None] + 0 * X, Fs, fps=24)
        text = (d / "u.usda").read_text().replace("timeCodesPerSecond = 24", f"timeCodesPerSecond = {rate}")
        (d / "u.usda").write_text(text)
        seqs.append(d / "u.usda")
    before = tree(d)
    for p in seqs:
        for read in (load_sequence, read_sequence_header):
            with pytest.raises(
                InputError, match=rf"cannot read (sequence )?{p}: .*(should be a positive|too large)"
            ):
                read(p)
        code, err = run(capsys, "transfer", d / "c.npz", p, "-o", d / "out.usdc")
        assert code == 2 and str(p) in one_error(err), err
    assert tree(d) == before


# ----------------------------------------------------------------------------------------------------
# 3. coordinates beyond float32 in the float32 formats
# ----------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("big", [1e50, -4e38, 3.5e38])
def test_float32_writers_refuse_what_float32_cannot_hold(tmp_path, big):
    V, F, D = _set(3)
    X = V + D
    X[1, 3, 2] = big
    for ext in ("usda", "usdc"):
        p = tmp_path / f"s.{ext}"
        msg = f"cannot write {p}: frame 1, vertex 3 has a coordinate of {big:.3g}, beyond the float32"
        with pytest.raises(InputError, match=f"^{re.escape(msg)}"):
            write_sequence(p, X, F)
    for ext in ("usdc", "glb", "gltf"):
        p = tmp_path / f"b.{ext}"
        Db = D.copy()
        Db[2, 5, 0] = big
        with pytest.raises(
            InputError, match=rf"^cannot write {p}: the offsets: shape 2, vertex 5 has a coordinate"
        ):
            write_blendshapes(p, BlendshapeSet(V, F, Db, ["a", "b", "c"]))
        Vb = V.copy()
        Vb[7, 1] = big
        with pytest.raises(InputError, match=rf"^cannot write {p}: the neutral: vertex 7 has a coordinate"):
            write_blendshapes(p, BlendshapeSet(Vb, F, D, ["a", "b", "c"]))
    assert os.listdir(tmp_path) == []


def test_shapes_whose_sum_overflows_float32_are_refused(tmp_path):
    V, F, D = _set(2)
    V, D = V * 3e38, D.copy()
    D[1, 0] = 2e38 * np.sign(V[0])  # each within float32, their sum beyond
    with pytest.raises(InputError, match=r"the shapes: shape 1, vertex 0 has a coordinate of -?[\d.]+e\+38"):
        write_blendshapes(tmp_path / "b.glb", BlendshapeSet(V, F, D, ["a", "b"]))


def test_coordinates_at_the_float32_limit_are_written_and_read_back(tmp_path):
    V, F, D = _set(2)
    s = 3.0e38 / np.abs(V + D).max()
    for ext in ("usdc", "glb"):
        write_blendshapes(tmp_path / f"b.{ext}", BlendshapeSet(V * s, F, D * s, ["a", "b"]))
        got = read_blendshapes(tmp_path / f"b.{ext}")
        assert np.isfinite(got.shapes).all() and np.abs(got.shapes - (V + D) * s).max() <= 2**-23 * 3e38


@pytest.mark.parametrize("out", ["o.usdc", "o.usda", "o.glb", "o.gltf"])
def test_commands_refuse_poses_beyond_float32_for_float32_outputs(cd, capsys, out):
    d, (Vs, Fs, Vt, Ft, X) = cd
    write_mesh(d / "huge.obj", X[0] * 1e45, Fs)  # OBJ holds any float64
    write_blendshapes(
        d / "huge-set", BlendshapeSet(Vs, Fs, np.stack([X[0] * 1e45 - Vs, X[1] - Vs]), ["a", "b"])
    )
    before = tree(d)
    if out.startswith("o.usd"):
        code, err = run(capsys, "transfer", d / "c.npz", d / "huge.obj", "-o", d / out)
    else:
        code, err = run(capsys, "blendshapes", d / "c.npz", d / "huge-set", "-o", d / out)
    assert code == 2 and re.search(rf"cannot write .*{out}: .*beyond the float32 range", one_error(err)), err
    assert tree(d) == before


# ----------------------------------------------------------------------------------------------------
# 6, 10, 11, 15. .npz sequences through the input policy
# ----------------------------------------------------------------------------------------------------


def _seq_members(d: Path, Vs, Fs, T=4):
    X = np.stack([bend(Vs, 0.1 * t) for t in range(T)])
    npz_sequence(d / "honest.npz", X, Fs)
    return X, npz_members(d / "honest.npz")


def _read_every_way(p: Path):
    """The whole reader, and the header and frame-range readers batch uses."""
    yield lambda: load_sequence(p)
    yield lambda: read_sequence_header(p)
    yield lambda: read_sequence_frames(p, 0, 2)


@pytest.mark.parametrize("claim", ["honest directory", "lying directory"])
def test_a_points_header_promising_more_frames_than_stored(cd, capsys, claim):
    d, (Vs, Fs, *_) = cd
    X, members = _seq_members(d, Vs, Fs)
    lying = npy_bytes(X[:2], shape=(40, len(Vs), 3))  # 2 frames stored, 40 promised
    promised = len(npy_bytes(np.zeros((40, len(Vs), 3))))
    points = (
        _stored("points.npy", lying)
        if claim == "honest directory"
        else short_stored_member("points.npy", lying, promised)
    )
    _zip(d / "lie.npz", [points] + [_stored(k, v) for k, v in members.items() if k != "points.npy"])
    match = (
        "header promises"
        if claim == "honest directory"
        else "runs .* bytes past its data, into the zip directory"
    )
    for read in _read_every_way(d / "lie.npz"):
        with pytest.raises(
            InputError, match=rf"cannot read sequence .*lie\.npz: the entry 'points' .*{match}"
        ):
            read()
    write_jobs(d / "jobs.json", [{"correspondence": "c.npz", "poses": "lie.npz", "output": "o.npz"}])
    before = tree(d)
    for argv in (
        ("batch", d / "jobs.json", "-o", d / "out", "--workers", "0"),
        ("transfer", d / "c.npz", d / "lie.npz", "-o", d / "o.usdc"),
    ):
        code, err = run(capsys, *argv)
        assert code == 2 and re.search(rf"lie\.npz: the entry 'points' .*{match}", one_error(err)), err
    assert tree(d) == before


def test_npz_sequences_that_are_fifos_or_devices(cd, capsys):
    d, _ = cd
    os.mkfifo(d / "fifo.npz")
    os.symlink("/dev/zero", d / "zero.npz")
    for name, kind in (("fifo.npz", r"a FIFO \(named pipe\)"), ("zero.npz", "a character device")):
        for read in _read_every_way(d / name):
            with pytest.raises(
                InputError, match=rf"cannot read sequence .*{name}: it is {kind}, not a regular file"
            ):
                read()
    code, err = run_limited(["transfer", d / "c.npz", d / "zero.npz", "-o", d / "o.usdc"], timeout=30)
    assert code == 2 and "zero.npz: it is a character device" in one_error(err)
    code, err = run_limited(["transfer", d / "c.npz", d / "fifo.npz", "-o", d / "o.usdc"], timeout=30)
    assert code == 2 and "fifo.npz: it is a FIFO" in one_error(err)


def test_a_deflate_bomb_sequence_is_refused_before_inflating(cd):
    d, (Vs, Fs, *_) = cd
    _, members = _seq_members(d, Vs, Fs)
    n = len(Vs)
    T = 20_000_000 // n  # 480 MB of zeros in about half a megabyte
    bomb = _bomb_member("points.npy", T * n, shape=(T, n, 3))
    _zip(d / "bomb.npz", [bomb] + [_stored(k, v) for k, v in members.items() if k != "points.npy"])
    assert (d / "bomb.npz").stat().st_size < 1e6 and bomb[4] > 4e8
    code, err = run_limited(["transfer", d / "c.npz", d / "bomb.npz", "-o", d / "o.usdc"], timeout=30)
    assert code == 2 and re.search(
        r"bomb\.npz: the entry 'points' inflates \d+ times .*refusing a zip bomb", one_error(err)
    )
    write_jobs(d / "jobs.json", [{"correspondence": "c.npz", "poses": "bomb.npz", "output": "o.npz"}])
    code, err = run_limited(["batch", d / "jobs.json", "-o", d / "out", "--workers", "0"], timeout=30)
    assert code == 2 and "refusing a zip bomb" in one_error(err)
    assert not (d / "o.usdc").exists() and not (d / "out").exists()


@pytest.mark.parametrize(
    "meta, match",
    [
        ("[" * 200_000 + "]" * 200_000, r"'meta': not valid JSON: nested 200000 deep, more than the 64"),
        ('{"a": ' * 65 + "1" + "}" * 65, r"'meta': not valid JSON: nested 65 deep"),
        ('["a list"]', "'meta' should be a JSON object, got list"),
        ("{not json", "'meta' is not a JSON string"),
    ],
)
def test_npz_sequence_meta_is_bounded_json_object(cd, capsys, meta, match):
    d, (Vs, Fs, *_) = cd
    X = np.stack([bend(Vs, 0.1), bend(Vs, 0.2)])
    npz_sequence(d / "m.npz", X, Fs, meta=np.array(meta))
    with pytest.raises(InputError, match=rf"cannot read sequence .*m\.npz: {match}"):
        load_sequence(d / "m.npz")
    code, err = run(capsys, "transfer", d / "c.npz", d / "m.npz", "-o", d / "o.usdc")
    assert code == 2 and re.search(match, one_error(err)) and len(one_error(err)) < 400


# ----------------------------------------------------------------------------------------------------
# 10, 11, 19. region files (--weights, --rest-mask, --pin)
# ----------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("ext", ["txt", "npy"])
def test_region_files_that_are_fifos_or_devices(tmp_path, ext):
    os.mkfifo(tmp_path / f"fifo.{ext}")
    os.symlink("/dev/zero", tmp_path / f"zero.{ext}")
    for name, kind in ((f"fifo.{ext}", r"a FIFO \(named pipe\)"), (f"zero.{ext}", "a character device")):
        for read, what in ((read_index_file, "rest mask"), (read_scalar_file, "weight")):
            with pytest.raises(
                InputError, match=rf"cannot read {what} file .*{name}: it is {kind}, not a regular"
            ):
                read(tmp_path / name, 10, what)


@pytest.mark.parametrize("flag", ["--weights", "--rest-mask", "--pin"])
def test_region_flags_on_dev_zero_and_fifos_answer_at_once(cd, flag):
    d, _ = cd
    os.symlink("/dev/zero", d / "zero.npy")
    os.mkfifo(d / "fifo.txt")
    for name, kind in (("zero.npy", "a character device"), ("fifo.txt", "a FIFO")):
        code, err = run_limited(
            ["transfer", d / "c.npz", d / "pose-1.obj", "-o", d / "out", flag, d / name], timeout=30
        )
        assert code == 2 and f"{name}: it is {kind}" in one_error(err), err
    assert not (d / "out").exists()


@pytest.mark.parametrize(
    "shape, dtype, stored",
    [((10**11,), "<i8", 3), ((10**11,), "<f8", 3), ((5,), "<i4", 4), ((2**40, 2**30), "<u1", 1)],
)
def test_npy_region_files_whose_header_promises_more_than_they_hold(cd, shape, dtype, stored):
    d, _ = cd
    (d / "big.npy").write_bytes(npy_bytes(np.zeros(stored, dtype), shape=shape))
    for read in (read_index_file, read_scalar_file):
        with pytest.raises(
            InputError, match=r"big\.npy: .*its header promises \d+ bytes of data .* the file holds \d+"
        ):
            read(d / "big.npy", 162)
    code, err = run_limited(
        ["transfer", d / "c.npz", d / "pose-1.obj", "-o", d / "out", "--rest-mask", d / "big.npy"]
    )
    assert code == 2 and "its header promises" in one_error(err)


@pytest.mark.parametrize(
    "content, shown",
    [
        ("1 2 99999999999999999999999", "99999999999999999999999"),
        ("-99999999999999999999999", "-99999999999999999999999"),
        ("3\n" + str(2**63 + 5), str(2**63 + 5)),
        ("0 162", "162"),
    ],
)
def test_text_indices_out_of_range_are_shown_as_written(tmp_path, content, shown):
    (tmp_path / "m.txt").write_text(content)
    line = content.count("\n") + 1
    with pytest.raises(
        InputError, match=rf"m\.txt, line {line}: vertex index {shown} out of range: the target has 162"
    ):
        read_index_file(tmp_path / "m.txt", 162)


@pytest.mark.parametrize(
    "values, dtype, shown",
    [
        ([1, 2**63 + 5], np.uint64, 2**63 + 5),
        ([2**64 - 1], np.uint64, 2**64 - 1),
        ([0, -1], np.int8, -1),
        ([200], np.uint8, 200),
    ],
)
def test_npy_indices_out_of_range_are_shown_unwrapped(cd, capsys, values, dtype, shown):
    d, _ = cd
    np.save(d / "m.npy", np.array(values, dtype=dtype))
    with pytest.raises(InputError, match=rf"m\.npy: vertex index {shown} out of range: the target has 162"):
        read_index_file(d / "m.npy", 162)
    code, err = run(capsys, "transfer", d / "c.npz", d / "pose-1.obj", "-o", d / "out", "--pin", d / "m.npy")
    assert code == 2 and f"vertex index {shown} out of range" in one_error(err)


# ----------------------------------------------------------------------------------------------------
# 7, 8, 10, 11, 15, 20. glTF sets
# ----------------------------------------------------------------------------------------------------

_GLTF_MATCH = {
    "negative accessor offset": r"POSITION has byteOffset -12; it should be an integer ≥ 0",
    "negative view offset": r"bufferView \d+ has byteOffset -24; it should be an integer ≥ 0",
    "negative stride": r"bufferView \d+ has byteStride -12; POSITION needs 12\.\.252 bytes",
    "stride below the element": r"has byteStride 4; POSITION needs 12\.\.252 bytes",
    "stride above 252": r"has byteStride 256",
    "stride not an integer": r"has byteStride 12\.5",
    "offset past the view": r"POSITION reads bytes \d+\.\.\d+ but its bufferView \d+ holds bytes \d+\.\.\d+",
    "view past the buffer": r"bufferView \d+ holds bytes 0\.\.\d+ of a buffer of \d+ bytes",
    "count past the view": r"POSITION reads bytes .* runs past the end of its buffer view",
    "boolean offset": r"POSITION has byteOffset True",
    "uri ../": r"buffer 0 has the URI '\.\./outside/blob\.bin', which resolves outside the glTF file's folder",
    "uri %2e%2e": r"buffer 0 has the URI '%2e%2e/outside/blob\.bin', which resolves outside",
    "uri absolute": r"buffer 0 has the URI '/etc/passwd': an absolute path",
    "uri file:": r"buffer 0 has the URI 'file:///etc/passwd': deftransfer reads only data: URIs and files",
    "uri http:": r"the URI 'http://127\.0\.0\.1:1/blob\.bin': deftransfer reads only data: URIs",
    "uri drive": r"the URI 'C:/blob\.bin': deftransfer reads only",
    "uri link out": r"the URI 'link\.bin', which resolves outside the glTF file's folder",
    "uri fifo": r"buffer 0 \(fifo\.bin\): it is a FIFO \(named pipe\), not a regular file",
    "uri dev zero": r"the URI 'zero\.bin', which resolves outside",
    "uri data not base64": r"buffer 0 has a data URI that is not base64",
    "phantom positions": r"POSITION would take 240000000000 bytes \(10000000000 × 3 × 8\), more than the",
    "a million targets": r"it has 1000000 morph targets, more than the 65536 deftransfer reads from one set",
    "70,000 targets": r"it has 70000 morph targets, more than the 65536",
    "deep JSON": r"not valid JSON: nested 200003 deep, more than the 64 levels",
    "meta a list": r"asset\.extras\.deftransfer should be a JSON object, got list",
    "meta a string": r"asset\.extras\.deftransfer should be a JSON object, got str",
}


@pytest.mark.parametrize("how", sorted(set(GLTF_ATTACKS) - {"a million targets"}))  # that one: below
def test_hostile_gltf_sets_are_refused_naming_file_and_field(cd, capsys, how):
    d, (Vs, Fs, *_) = cd
    D = np.stack([bend(Vs, 0.2) - Vs, bend(Vs, -0.2) - Vs])
    p = gltf_attack(d, how, Vs, Fs, D, ["a", "b"])
    with pytest.raises(InputError, match=rf"^cannot read {re.escape(str(p))}: .*{_GLTF_MATCH[how]}") as e:
        read_gltf_blendshapes(p)
    assert "\n" not in str(e.value) and len(str(e.value)) < 400
    before = tree(d)
    code, err = run(capsys, "blendshapes", d / "c.npz", p, "-o", d / "out.usda")
    assert code == 2 and re.search(_GLTF_MATCH[how], one_error(err)) and str(p) in one_error(err), err
    assert tree(d) == before


@pytest.mark.parametrize(
    "how", ["phantom positions", "a million targets", "uri dev zero", "uri fifo", "deep JSON"]
)
def test_hostile_gltf_sets_answer_quickly_in_little_memory(cd, how):
    d, (Vs, Fs, *_) = cd
    D = np.stack([bend(Vs, 0.2) - Vs])
    p = gltf_attack(d, how, Vs, Fs, D, ["a"])
    code, err = run_limited(["blendshapes", d / "c.npz", p, "-o", d / "out.glb"], timeout=30)
    assert code == 2 and re.search(_GLTF_MATCH[how], one_error(err)), err
    assert not (d / "out.glb").exists()


def test_gltf_buffer_files_inside_the_folder_are_read(tmp_path):
    V, F, D = _set(2)
    doc, blob = _doc(V, F, D, ["a", "b"])
    (tmp_path / "sub").mkdir()
    (tmp_path / "sub" / "set file.bin").write_bytes(blob)
    (tmp_path / "same.bin").symlink_to(tmp_path / "sub" / "set file.bin")  # a link that stays inside
    for uri in ("sub/set%20file.bin", "sub/../sub/set%20file.bin", "./same.bin"):
        doc["buffers"][0]["uri"] = uri
        (tmp_path / "s.gltf").write_text(json.dumps(doc))
        got = read_gltf_blendshapes(tmp_path / "s.gltf")
        assert np.abs(got[2] - D).max() <= 2 * 2.0**-24 * np.abs(D).max()


def test_a_gltf_file_that_is_a_fifo_or_a_device(tmp_path):
    os.mkfifo(tmp_path / "f.glb")
    os.symlink("/dev/zero", tmp_path / "z.gltf")
    for name, kind in (("f.glb", r"a FIFO \(named pipe\)"), ("z.gltf", "a character device")):
        with pytest.raises(InputError, match=rf"cannot read .*{name}: it is {kind}, not a regular file"):
            read_gltf_blendshapes(tmp_path / name)


def test_asset_extras_of_another_kind_is_no_provenance_and_is_read(tmp_path):
    V, F, D = _set(2)
    glb_set(tmp_path / "s.glb", V, F, D, ["a", "b"], edit=lambda doc, b: doc["asset"].update(extras="a note"))
    assert read_gltf_blendshapes(tmp_path / "s.glb")[4]["meta"] == {}


def test_morph_targets_within_the_ceilings_but_too_large_together(tmp_path):
    """Few targets of many phantom vertices: the stack is checked before it is allocated."""
    V, F, D = _set(1)

    def edit(doc, blob):
        _phantom = doc["accessors"][doc["meshes"][0]["primitives"][0]["targets"][0]["POSITION"]]
        del _phantom["bufferView"]
        pos = doc["accessors"][doc["meshes"][0]["primitives"][0]["attributes"]["POSITION"]]
        del pos["bufferView"]
        pos["count"] = _phantom["count"] = 60_000_000  # 1.4 GB per array, under the ceiling alone
        del doc["meshes"][0]["primitives"][0]["indices"]
        doc["meshes"][0]["primitives"][0]["targets"] *= 3
        doc["meshes"][0]["extras"]["targetNames"] = ["a", "b", "c"]

    p = glb_set(tmp_path / "s.glb", V, F, D, ["a"], edit=edit)
    code, err = run_limited(["blendshapes", VALID / "corr.npz", p, "-o", tmp_path / "o.glb"], timeout=60)
    assert code == 2 and "3 morph targets of 60000000 vertices would take 4320000000 bytes" in one_error(
        err
    ), err


# ----------------------------------------------------------------------------------------------------
# 10. USD layers naming FIFOs and devices
# ----------------------------------------------------------------------------------------------------

_ARCS = ["sublayer", "reference", "payload", "variant reference", "value clip"]


@pytest.mark.parametrize("arc", _ARCS)
@pytest.mark.parametrize("target", ["fifo", "dev zero", "missing"])
def test_usd_layers_naming_fifos_devices_or_nothing_are_refused_before_usd_opens_them(
    cd, capsys, arc, target
):
    d, (Vs, Fs, *_) = cd
    write_sequence(d / "inner.usda", np.stack([bend(Vs, 0.1), bend(Vs, 0.2)]), Fs)
    if target == "fifo":
        os.mkfifo(d / "named.usda")
        asset, match = "./named.usda", r"it is a FIFO \(named pipe\), not a regular file"
    elif target == "dev zero":
        asset, match = "/dev/zero", "it is a character device, not a regular file"
    else:
        asset, match = "./gone.usda", "no such file"
    p = usd_naming(d / "outer.usda", arc, asset, d / "inner.usda")
    kind = "value clip" if arc == "value clip" else arc.split()[-1]
    full = rf"cannot read {re.escape(str(p))}: its {kind} \S+: {match}"
    for read in (read_usd_sequence, read_sequence_header, lambda q: read_sequence_frames(q, 0, 1)):
        with pytest.raises(InputError, match=f"^{full}$"):
            read(p)
    before = tree(d)
    code, err = run(capsys, "transfer", d / "c.npz", p, "-o", d / "out.npz")
    assert code == 2 and re.fullmatch(f"error: {full}", one_error(err)), err
    assert tree(d) == before


def test_a_usd_file_that_is_a_fifo_or_a_device(tmp_path):
    os.mkfifo(tmp_path / "f.usda")
    os.symlink("/dev/zero", tmp_path / "z.usdc")
    for name, kind in (("f.usda", r"a FIFO \(named pipe\)"), ("z.usdc", "a character device")):
        for read in (read_usd_sequence, read_usd_blendshapes, read_sequence_header):
            with pytest.raises(InputError, match=rf"cannot read .*{name}: it is {kind}, not a regular file"):
                read(tmp_path / name)


def test_usd_blendshape_sets_naming_a_fifo_are_refused(cd, capsys):
    d, (Vs, Fs, *_) = cd
    write_blendshapes(d / "set.usda", BlendshapeSet(Vs, Fs, np.stack([bend(Vs, 0.2) - Vs]), ["a"]))
    os.mkfifo(d / "named.usda")
    text = (
        (d / "set.usda")
        .read_text()
        .replace("#usda 1.0\n(\n", "#usda 1.0\n(\n    subLayers = [@./named.usda@]\n", 1)
    )
    (d / "set.usda").write_text(text)
    code, err = run_limited(["blendshapes", d / "c.npz", d / "set.usda", "-o", d / "out.glb"], timeout=30)
    assert code == 2 and "its sublayer" in one_error(err) and "it is a FIFO" in one_error(err), err


def test_a_chain_of_too_many_layers_and_a_cycle(tmp_path):
    V, F, D = _set(2)
    write_sequence(tmp_path / "inner.usda", V + D, F)
    (tmp_path / "l0.usda").write_text(
        "#usda 1.0\n(\n    subLayers = [@inner.usda@, @l0.usda@]\n)\n"
    )  # names itself
    assert read_usd_sequence(tmp_path / "l0.usda")[0].shape == (2, len(V), 3)
    for k in range(300):
        (tmp_path / f"c{k}.usda").write_text(f"#usda 1.0\n(\n    subLayers = [@c{k + 1}.usda@]\n)\n")
    (tmp_path / "c300.usda").write_text("#usda 1.0\n")
    with pytest.raises(InputError, match=r"c0\.usda: it brings in more than 256 layers"):
        read_usd_sequence(tmp_path / "c0.usda")


def test_a_usd_set_listing_too_many_blend_shapes(tmp_path):
    V, F, D = _set(1)
    write_blendshapes(tmp_path / "s.usda", BlendshapeSet(V, F, D, ["a"]))
    S = 70_000
    text = (tmp_path / "s.usda").read_text()
    names = ", ".join(f'"s{k}"' for k in range(S))
    targets = ", ".join(f"</Root/Target/s{k}>" for k in range(S))
    text = re.sub(
        r"uniform token\[\] skel:blendShapes = \[[^\]]*\]",
        f"uniform token[] skel:blendShapes = [{names}]",
        text,
    )
    text = re.sub(r"rel skel:blendShapeTargets = [^\n]*", f"rel skel:blendShapeTargets = [{targets}]", text)
    (tmp_path / "s.usda").write_text(text)
    with pytest.raises(InputError, match=r"has 70000 blend shapes, more than the 65536 deftransfer reads"):
        read_usd_blendshapes(tmp_path / "s.usda")


# ----------------------------------------------------------------------------------------------------
# the bounded JSON reader: linear in the text, whatever it holds
# ----------------------------------------------------------------------------------------------------

_JSON_VALUES = st.recursive(
    st.none() | st.booleans() | st.integers() | st.text(alphabet='ab[]{}"\\\n\t é'),
    lambda inner: (
        st.lists(inner, max_size=4)
        | st.dictionaries(st.text(alphabet='k[]{}"\\', max_size=4), inner, max_size=4)
    ),
    max_leaves=30,
)


def _depth_by_parsing(v) -> int:
    if isinstance(v, list):
        return 1 + max((_depth_by_parsing(x) for x in v), default=0)
    if isinstance(v, dict):
        return 1 + max((_depth_by_parsing(x) for x in v.values()), default=0)
    return 0


@settings(max_examples=300, deadline=None)
@given(value=_JSON_VALUES, chunk=st.sampled_from([1, 2, 3, 5, 64, 1 << 20]), ascii_only=st.booleans())
def test_json_depth_is_the_depth_of_the_parsed_value(value, chunk, ascii_only):
    text = json.dumps(value, ensure_ascii=ascii_only)
    assert json_depth(text, chunk=chunk) == _depth_by_parsing(value)


def test_more_variants_of_names_uris_and_provenance(tmp_path):
    V, F, D = _set(2)
    with pytest.raises(InputError, match=r"its name holds the control character U\+001B"):
        write_blendshapes(tmp_path / "new\x1b[1m" / "set", BlendshapeSet(V, F, D, ["a", "b"]))
    assert os.listdir(tmp_path) == []
    doc, blob = _doc(V, F, D, ["a", "b"])
    import base64

    doc["buffers"][0]["uri"] = "DATA:application/octet-stream;base64," + base64.b64encode(blob).decode()
    (tmp_path / "upper.gltf").write_text(json.dumps(doc))
    assert read_gltf_blendshapes(tmp_path / "upper.gltf")[3] == ["a", "b"]  # schemes ignore case
    for uri in ("%2Fetc%2Fpasswd", "//server/share/blob.bin", "..\\outside\\blob.bin"):
        doc["buffers"][0]["uri"] = uri
        (tmp_path / "u.gltf").write_text(json.dumps(doc))
        with pytest.raises(InputError, match=r"buffer 0 has the URI .*: an absolute path"):
            read_gltf_blendshapes(tmp_path / "u.gltf")
    write_sequence(tmp_path / "s.usda", V + D, F)
    text = (tmp_path / "s.usda").read_text()
    text = re.sub(
        r"dictionary deftransfer = \{.*?\n        \}\n", 'string deftransfer = "by hand"\n', text, flags=re.S
    )
    (tmp_path / "s.usda").write_text(text)
    with pytest.raises(InputError, match=r"customLayerData\['deftransfer'\] should be a dictionary, got str"):
        read_usd_sequence(tmp_path / "s.usda")
