"""Files and file systems chosen by an attacker: outputs that are devices, FIFOs, links or inputs; small
inputs that would take all memory or never end (zip bombs, YAML aliases, negative PLY counts, FIFOs,
/dev/zero); silent wrong answers; tracebacks; long names. Every case ends with exit 2 and one line
(or exit 0 where the input is valid), and nothing outside the named outputs changes."""

from __future__ import annotations

import os
import re
import shutil
import stat
import struct
import tempfile
import zipfile
import zlib
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

from _hostile import _bomb_member, _stored, _zip, one_error, run_limited, tree
from deftransfer._checks import InputError
from deftransfer.cli import main
from deftransfer.io import (
    atomic_write,
    check_outputs,
    load_correspondence,
    read_mesh,
    read_triangle_pairs,
    write_mesh,
)
from deftransfer.io._atomic import name_max
from deftransfer.io._input import MAX_JSON_DEPTH, MAX_NPZ_ENTRY_BYTES, json_depth
from deftransfer.markers import read_markers

VALID = Path(__file__).resolve().parent / "data" / "valid"
GiB = 2**30


def run(capsys, *argv):
    code = main([str(a) for a in argv])
    _, err = capsys.readouterr()
    return code, err


@pytest.fixture
def d(tmp_path):
    for name in ("src.obj", "tgt.obj", "pose.obj", "markers.txt", "pairs.txt", "corr.npz"):
        shutil.copy(VALID / name, tmp_path / name)
    return tmp_path


def correspond(d: Path, *extra):
    return ("correspond", d / "src.obj", d / "tgt.obj", "--triangle-pairs", d / "pairs.txt", *extra)


# ----------------------------------------------------------------------------------------------------
# 1. outputs that are not regular files
# ----------------------------------------------------------------------------------------------------


def test_dev_null_is_never_replaced(d, capsys):
    assert stat.S_ISCHR(os.stat("/dev/null").st_mode)
    for argv in (
        correspond(d, "-o", "/dev/null"),
        correspond(d, "-o", d / "c.npz", "--stats", "/dev/null"),
        ("clean", d / "src.obj", "-o", "/dev/null"),
        ("transfer", d / "corr.npz", d / "pose.obj", "-o", d / "out", "--stats", "/dev/null", "--overwrite"),
    ):
        code, err = run(capsys, *argv)
        assert code == 2 and "/dev/null: it is a character device, not a regular file" in one_error(err)
        assert stat.S_ISCHR(os.stat("/dev/null").st_mode)
    assert not (d / "c.npz").exists() and not (d / "out").exists()
    with pytest.raises(InputError, match="character device"), atomic_write("/dev/null") as f:
        f.write("x")
    assert stat.S_ISCHR(os.stat("/dev/null").st_mode)


def test_fifo_outputs_are_refused_without_blocking(d, capsys):
    os.mkfifo(d / "fifo.npz")
    os.mkfifo(d / "fifo.json")
    (d / "out").mkdir()
    os.mkfifo(d / "out" / "pose.obj")
    for argv in (
        correspond(d, "-o", d / "fifo.npz"),
        correspond(d, "-o", d / "c.npz", "--stats", d / "fifo.json"),
        ("transfer", d / "corr.npz", d / "pose.obj", "-o", d / "out", "--overwrite"),
    ):
        code, err = run(capsys, *argv)
        assert code == 2 and re.search(r"FIFO|not a file", one_error(err)), err
    for p in (d / "fifo.npz", d / "fifo.json", d / "out" / "pose.obj"):
        assert stat.S_ISFIFO(os.lstat(p).st_mode)


def test_a_zip_that_is_not_a_correspondence_is_not_replaced(d, capsys):
    with zipfile.ZipFile(d / "report.docx", "w") as z:
        z.writestr("word/document.xml", "<w:document/>")
    before = (d / "report.docx").read_bytes()
    code, err = run(capsys, *correspond(d, "-o", d / "report.docx"))
    assert code == 2 and "report.docx: it exists and is not a correspondence (.npz) file" in one_error(err)
    assert (d / "report.docx").read_bytes() == before
    shutil.copy(d / "corr.npz", d / "old.npz")  # a correspondence is replaced, as asked
    code, err = run(capsys, *correspond(d, "-o", d / "old.npz", "-q"))
    assert code == 0, err and load_correspondence(d / "old.npz")


# ----------------------------------------------------------------------------------------------------
# 2. links
# ----------------------------------------------------------------------------------------------------


def test_no_write_through_a_link(d, capsys):
    (d / "elsewhere").mkdir()
    (d / "elsewhere" / "keep.obj").write_text("precious\n")
    (d / "out").mkdir()
    (d / "out" / "pose.obj").symlink_to(d / "elsewhere" / "keep.obj")
    before = tree(d)
    code, err = run(capsys, "transfer", d / "corr.npz", d / "pose.obj", "-o", d / "out", "--overwrite")
    assert code == 2 and "out/pose.obj: it is a symbolic link" in one_error(err)
    assert tree(d) == before
    # a dangling link: its destination is never created, with or without --overwrite
    (d / "out" / "pose.obj").unlink()
    (d / "out" / "pose.obj").symlink_to(d / "elsewhere" / "new.obj")
    for extra in ([], ["--overwrite"]):
        code, err = run(capsys, "transfer", d / "corr.npz", d / "pose.obj", "-o", d / "out", *extra)
        assert code == 2 and "symbolic link" in one_error(err)
    assert not (d / "elsewhere" / "new.obj").exists()


def test_demo_checks_its_outputs_before_any_work(tmp_path, capsys):
    code, err = run(capsys, "demo", "-o", "/dev/null")
    assert code == 2 and "output folder /dev/null exists and is not a folder" in one_error(err)
    (tmp_path / "keep.txt").write_text("keep\n")
    (tmp_path / "demo" / "camel-gallop").mkdir(parents=True)
    (tmp_path / "demo" / "camel-gallop" / "camel-gallop-07.obj").symlink_to(tmp_path / "keep.txt")
    before = tree(tmp_path)
    code, err = run(capsys, "demo", "-o", tmp_path / "demo")
    assert code == 2 and "camel-gallop-07.obj: it is a symbolic link" in one_error(err)
    assert "correspondence" not in err and tree(tmp_path) == before


def test_atomic_write_refuses_a_link_and_keeps_its_target(tmp_path):
    (tmp_path / "real.txt").write_text("keep\n")
    (tmp_path / "link.txt").symlink_to(tmp_path / "real.txt")
    with pytest.raises(InputError, match=r"link\.txt: it is a symbolic link"):
        with atomic_write(tmp_path / "link.txt") as f:
            f.write("lost\n")
    assert (tmp_path / "real.txt").read_text() == "keep\n" and (tmp_path / "link.txt").is_symlink()
    assert sorted(os.listdir(tmp_path)) == ["link.txt", "real.txt"]


# ----------------------------------------------------------------------------------------------------
# 3. outputs naming each other or an input
# ----------------------------------------------------------------------------------------------------


def test_every_output_is_checked_against_the_others(d, capsys):
    (d / "out").mkdir()
    cases = [
        (correspond(d, "-o", d / "c.npz", "--stats", d / "c.npz"), "it is also the output"),
        (("clean", d / "src.obj", "-o", d / "c.obj", "--report", d / "c.obj"), "it is also the output"),
        (("clean", d / "src.obj", "-o", d / "c.obj", "--report", d / "src.obj"), "it is also an input"),
        (
            ("transfer", d / "corr.npz", d / "pose.obj", "-o", d / "out", "--stats", d / "out"),
            "it is a folder",
        ),
        (
            ("transfer", d / "corr.npz", d / "pose.obj", "-o", d / "out", "--stats", d / "out" / "pose.obj"),
            "a transferred pose is written there",
        ),
        (("transfer", d / "corr.npz", d / "pose.obj", "-o", d / "out", "--stats", d / "pose.obj"), "input"),
    ]
    before = tree(d)
    for argv, words in cases:
        code, err = run(capsys, *argv)
        assert code == 2 and words in one_error(err), (argv, err)
    assert tree(d) == before
    with pytest.raises(InputError, match="it is also the output"):
        check_outputs([(d / "a.json", "json"), (d / "out" / ".." / "a.json", "json")])


# ----------------------------------------------------------------------------------------------------
# 4. small files that would take all memory or never end
# ----------------------------------------------------------------------------------------------------


def _corr_members(d: Path, **replace) -> list:
    with zipfile.ZipFile(d / "corr.npz") as z:
        members = {i.filename: z.read(i) for i in z.infolist()}
    return [replace.get(k) or _stored(k, v) for k, v in members.items()]


@pytest.mark.slow
def test_npz_bomb_is_refused_before_inflating(d):
    bomb = _bomb_member("V_src.npy", 100_000_000)  # 2.4 GB of zeros in ~2.3 MB
    _zip(d / "bomb.npz", _corr_members(d, **{"V_src.npy": bomb}))
    assert (d / "bomb.npz").stat().st_size < 4e6 and bomb[4] > 2 * MAX_NPZ_ENTRY_BYTES
    assert zlib.decompressobj(-15).decompress(bomb[1], 16)[:6] == b"\x93NUMPY"  # a real archive
    code, err = run_limited(["transfer", d / "bomb.npz", d / "pose.obj", "-o", d / "out"])
    assert code == 2 and "Traceback" not in err, err
    assert f"the entry 'V_src' inflates to {bomb[4]} bytes" in one_error(err)
    assert not (d / "out").exists()
    # below the ceiling, a bomb is known by its ratio: no real array deflates a thousandfold
    _zip(d / "bomb2.npz", _corr_members(d, **{"F_tgt.npy": _bomb_member("F_tgt.npy", 20_000_000)}))
    code, err = run_limited(["transfer", d / "bomb2.npz", d / "pose.obj", "-o", d / "out"])
    assert code == 2 and re.search(
        r"the entry 'F_tgt' inflates \d+ times .*refusing a zip bomb", one_error(err)
    )


def test_npz_member_larger_than_its_header_promises(d):
    head = _bomb_member("V_src.npy", 10)
    lying = ("V_src.npy", head[1], 8, head[3], head[4] + 1000)
    _zip(d / "lie.npz", _corr_members(d, **{"V_src.npy": lying}))
    with pytest.raises(
        InputError, match=r"'V_src' is \d+ bytes in the zip directory but its header promises"
    ):
        load_correspondence(d / "lie.npz")


def test_yaml_aliases_are_refused_small(d):
    lol = ['a0: &a0 ["1:2"]']
    for i in range(1, 9):
        lol.append(f"a{i}: &a{i} [{', '.join([f'*a{i - 1}'] * 9)}]")
    lol.append("markers: *a8")
    (d / "lol.yml").write_text("\n".join(lol) + "\n")
    assert (d / "lol.yml").stat().st_size < 500
    with pytest.raises(InputError, match=r"lol\.yml: line 2: not valid YAML: aliases \(\*name\) are not"):
        read_markers(d / "lol.yml")
    code, err = run_limited(
        ["correspond", d / "src.obj", d / "tgt.obj", "--markers", d / "lol.yml", "-o", d / "c.npz"]
    )
    assert code == 2 and "aliases" in one_error(err) and len(one_error(err)) < 300
    (d / "deep.yml").write_text("markers: " + "[" * 100_000 + "]" * 100_000 + "\n")
    with pytest.raises(InputError, match=r"deep\.yml: line 1: not valid YAML: nested more than 64 levels"):
        read_markers(d / "deep.yml")


def _ply_negative_list(d: Path) -> Path:
    head = (
        b"ply\nformat binary_little_endian 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
        b"property float z\nelement face 2\nproperty list char int vertex_indices\nend_header\n"
    )
    V = np.eye(3, dtype="<f4").tobytes()
    f0 = struct.pack("<b3i", 3, 0, 1, 2)
    f1 = struct.pack("<b", -1) + bytes(64)
    (d / "neg.ply").write_bytes(head + V + f0 + f1)
    return d / "neg.ply"


def test_ply_negative_list_count(d):
    p = _ply_negative_list(d)
    with pytest.raises(InputError, match=r"neg\.ply: 'face' element 1 has a list of -1 items"):
        read_mesh(p)
    code, err = run_limited(["clean", p, "-o", d / "c.obj"])
    assert code == 2 and "-1 items" in one_error(err)


def test_ply_counts_beyond_the_file_are_refused_before_allocating(d):
    head = "ply\nformat binary_little_endian 1.0\nelement vertex 999999999999\nproperty double x\n"
    head += "property double y\nproperty double z\nelement face 1\nproperty list uchar int vertex_indices\n"
    (d / "big.ply").write_bytes((head + "end_header\n").encode() + bytes(100))
    with pytest.raises(InputError, match=r"big\.ply: the file is truncated"):
        read_mesh(d / "big.ply")


def test_fifos_and_devices_as_inputs_never_hang(d, capsys):
    for name in ("m.obj", "m.txt", "p.txt", "c.npz"):
        os.mkfifo(d / name)
    readers = [
        (read_mesh, d / "m.obj", "mesh"),
        (read_markers, d / "m.txt", "marker file"),
        (read_triangle_pairs, d / "p.txt", "triangle pairs"),
        (load_correspondence, d / "c.npz", "correspondence"),
    ]
    for read, path, what in readers:
        with pytest.raises(
            InputError, match=rf"{what} {path}: it is a FIFO \(named pipe\), not a regular file"
        ):
            read(path)
    with pytest.raises(InputError, match=r"/dev/zero: it is a character device, not a regular file"):
        read_markers("/dev/zero")
    os.symlink("/dev/zero", d / "z.obj")  # an input link is followed: it is the opened file that counts
    code, err = run_limited(["clean", d / "z.obj", "-o", d / "c.obj"])
    assert code == 2 and "z.obj: it is a character device" in one_error(err)


# ----------------------------------------------------------------------------------------------------
# 5. silent wrong answers
# ----------------------------------------------------------------------------------------------------


def test_a_pose_far_below_the_rest_scale_is_warned_about(d, capsys):
    V, F = read_mesh(d / "pose.obj")
    write_mesh(d / "tiny.obj", V * 1e-20, F)
    code, err = run(capsys, "transfer", d / "corr.npz", d / "tiny.obj", d / "pose.obj", "-o", d / "out", "-q")
    warnings = [line for line in err.splitlines() if line.startswith("warning:")]
    assert code == 0 and len(warnings) == 1 and "tiny.obj is 1e-20 times the size of the rest pose" in err
    code, err = run(capsys, "transfer", d / "corr.npz", d / "pose.obj", "-o", d / "out2", "-q")
    assert code == 0 and "warning" not in err


@pytest.mark.parametrize(
    "name, text, match",
    [
        ("glued.obj", "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\nf1 2 3\n", r"line 5: unexpected 'f1 2 3'"),
        ("four.obj", "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1/1/1/1 2 3\n", r"line 4: '1/1/1/1' is not a face corner"),
        (
            "twice.ply",
            "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\n"
            "element vertex 1\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n"
            "0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n",
            r"line 7: a second 'element vertex' \(the first is on line 3\)",
        ),
    ],
)
def test_garbage_is_not_dropped_silently(tmp_path, name, text, match):
    (tmp_path / name).write_text(text)
    with pytest.raises(InputError, match=rf"cannot read mesh .*{re.escape(name)}: {match}"):
        read_mesh(tmp_path / name)


# ----------------------------------------------------------------------------------------------------
# 6. tracebacks
# ----------------------------------------------------------------------------------------------------


def test_deep_params_json(d):
    deep = "[" * 100_000 + "]" * 100_000
    with zipfile.ZipFile(d / "corr.npz") as z:
        members = {i.filename: z.read(i) for i in z.infolist()}
    buf = __import__("io").BytesIO()
    np.save(buf, np.array(deep))
    members["params_json.npy"] = buf.getvalue()
    _zip(d / "deep.npz", [_stored(k, v) for k, v in members.items()])
    assert json_depth(deep) == 100_000 > MAX_JSON_DEPTH
    with pytest.raises(
        InputError, match=r"deep\.npz: params_json: not valid JSON: nested 100000 deep, more than the 64"
    ):
        load_correspondence(d / "deep.npz")


def test_screenshot_must_be_a_png(d, capsys):
    code, err = run(capsys, "view", "meshes", d / "src.obj", d / "tgt.obj", "--screenshot", d / "x.obj")
    assert code == 2 and "x.obj: a screenshot is a PNG image" in one_error(err)
    assert not (d / "x.obj").exists()


@pytest.mark.parametrize("count", ["³", "9" * 5000, "-1", "1e3"])
def test_ply_header_counts_that_are_not_plain_numbers(tmp_path, count):
    text = f"ply\nformat ascii 1.0\nelement vertex {count}\nproperty float x\nend_header\n"
    (tmp_path / "c.ply").write_text(text, encoding="utf-8")
    with pytest.raises(InputError, match=r"cannot read mesh .*c\.ply: line 3: malformed element line") as e:
        read_mesh(tmp_path / "c.ply")
    assert len(str(e.value)) < 200


def test_off_counts_too_long(tmp_path):
    (tmp_path / "c.off").write_text(f"OFF\n{'9' * 5000} 1 0\n")
    with pytest.raises(InputError, match=r"c\.off: line 2: expected the counts"):
        read_mesh(tmp_path / "c.off")


# ----------------------------------------------------------------------------------------------------
# 7. legal files and names
# ----------------------------------------------------------------------------------------------------


def test_long_pose_names_fit_with_their_temporary_names(d, capsys):
    name = "p" * 240 + ".obj"
    shutil.copy(d / "pose.obj", d / name)
    code, err = run(capsys, "transfer", d / "corr.npz", d / name, "-o", d / "out", "-q")
    assert code == 0, err
    assert os.listdir(d / "out") == [name]
    limit = name_max(d)
    too_long = "q" * (limit - 1) + ".obj"  # no input can have this name; an output can be asked for
    with pytest.raises(InputError, match=rf"its name is {limit + 3} bytes, more than the {limit} the file"):
        write_mesh(d / too_long, *read_mesh(d / "pose.obj"))
    assert os.listdir(d / "out") == [name]


def test_cr_only_and_continued_lines(tmp_path):
    lf = "v 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 1\nf 1 2 3\nf 1 2 4\n"
    (tmp_path / "lf.obj").write_text(lf)
    (tmp_path / "cr.obj").write_bytes(lf.replace("\n", "\r").encode())
    (tmp_path / "cont.obj").write_bytes(b"v 0 0 0\nv 1 \\\n0 0\nv 0 1 0\nv 0 0 1\nf 1 2 \\\r\n3\nf 1 2 4\n")
    V, F = read_mesh(tmp_path / "lf.obj")
    for name in ("cr.obj", "cont.obj"):
        V2, F2 = read_mesh(tmp_path / name)
        assert np.array_equal(V, V2) and np.array_equal(F, F2)
    (tmp_path / "pairs.txt").write_bytes(b"0 1\r2 3\r")
    assert read_triangle_pairs(tmp_path / "pairs.txt").tolist() == [[0, 1], [2, 3]]
    # line numbers after a continued line are those of the file
    (tmp_path / "bad.obj").write_bytes(b"v 0 0 0\nv 1 \\\n0 0\nv 0 1 0\nv 0 0 x\nf 1 2 3\n")
    with pytest.raises(InputError, match=r"bad\.obj: line 5: 'x' is not a number"):
        read_mesh(tmp_path / "bad.obj")


# ----------------------------------------------------------------------------------------------------
# the property: nothing outside the named outputs ever changes
# ----------------------------------------------------------------------------------------------------

_ENTRY = st.sampled_from(["absent", "file", "link-out", "dangling", "link-input", "fifo", "device"])


def _make_entry(p: Path, kind: str, outside: Path, d: Path) -> None:
    if kind == "file":
        p.write_text("old\n")
    elif kind == "link-out":
        p.symlink_to(outside / "keep.txt")
    elif kind == "dangling":
        p.symlink_to(outside / f"new-{p.name}")
    elif kind == "link-input":
        p.symlink_to(d / "tgt.obj")
    elif kind == "fifo":
        os.mkfifo(p)
    elif kind == "device":
        try:
            os.mknod(p, stat.S_IFCHR | 0o666, os.makedev(1, 3))
        except (PermissionError, OSError):
            os.mkfifo(p)


@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(
    pose_entry=_ENTRY,
    stats_entry=_ENTRY,
    stats_where=st.sampled_from(["out", "outside", "outdir", "pose-output"]),
    overwrite=st.booleans(),
    command=st.sampled_from(["transfer", "correspond", "clean"]),
)
def test_nothing_outside_the_outputs_changes(
    tmp_path, capsys, pose_entry, stats_entry, stats_where, overwrite, command
):
    with tempfile.TemporaryDirectory(dir=tmp_path) as root:
        root = Path(root)
        d, out, outside = root / "in", root / "out", root / "outside"
        for f in (d, out, outside):
            f.mkdir()
        for name in ("src.obj", "tgt.obj", "pose.obj", "pairs.txt", "corr.npz"):
            shutil.copy(VALID / name, d / name)
        (outside / "keep.txt").write_text("keep\n")
        _make_entry(out / "pose.obj", pose_entry, outside, d)
        stats = {
            "out": out / "s.json",
            "outside": outside / "s.json",
            "outdir": out,
            "pose-output": out / "pose.obj",
        }[stats_where]
        if stats_where in ("out", "outside"):
            _make_entry(stats, stats_entry, outside, d)
        if command == "transfer":
            argv = ["transfer", d / "corr.npz", d / "pose.obj", "-o", out, "--stats", stats]
            argv += ["--overwrite"] if overwrite else []
            named = {out / "pose.obj", stats}
        elif command == "correspond":
            argv = [*correspond(d, "-o", out / "pose.obj", "--stats", stats)]
            named = {out / "pose.obj", stats}
        else:
            argv = ["clean", d / "src.obj", "-o", out / "pose.obj", "--report", stats]
            named = {out / "pose.obj", stats}
        before = tree(root)
        code, err = run(capsys, *argv)
        after = tree(root)
        assert code in (0, 2), err
        event(f"exit {code}")
        if code == 2:
            one_error(err)
            assert after == before
        for p, what in before.items():
            if Path(p) not in named:
                assert after.get(p) == what, (p, err)
            elif what[0] != "file":  # a link, FIFO or device at an output's name is never replaced
                assert after.get(p) == what, (p, err)
        new = set(after) - set(before)
        assert all(Path(p) in named for p in new), (new, err)
