"""Every file in tests/data/bad/ gets its own one-line answer, the same from the API and the CLI.

Each bad file is run with valid companions from tests/data/valid/ (a subdivided octahedron as source,
a stretched copy as target, a pose, markers, triangle pairs, a correspondence file), so that it is the
only thing wrong. The CLI must exit with 2, print a single ``error:`` line (the last one) that names the
file, no traceback, and write nothing; the API must raise :class:`InputError` with the same message.

``python tests/test_bad_inputs.py`` rewrites tests/data/bad/README.md from these cases (a test checks
that the committed copy is up to date).
"""

from __future__ import annotations

import contextlib
import importlib.util
import io
import re
import sys
import tempfile
from pathlib import Path

import pytest

from deftransfer._checks import (
    InputError,
    as_index_pairs,
    check_coordinate_range,
)
from deftransfer.cli import main
from deftransfer.correspondence import check_correspondence_inputs
from deftransfer.io import (
    check_mesh_matches,
    load_correspondence,
    read_mesh,
    read_poses,
    read_triangle_pairs,
)
from deftransfer.markers import read_markers

DATA = Path(__file__).resolve().parent / "data"
BAD, VALID = DATA / "bad", DATA / "valid"
NOT_CASES = {"make_bad.py", "README.md"}

#: How a bad file is used: the command line around it ({f}: the file, {out}: a fresh output folder).
ROLES = {
    "source": (
        "source mesh of `correspond`",
        ["correspond", "{f}", "{v}/tgt.obj", "--markers", "{v}/markers.txt", "-o", "{out}/c.npz"],
    ),
    "target": (
        "target mesh of `correspond`",
        ["correspond", "{v}/src.obj", "{f}", "--markers", "{v}/markers.txt", "-o", "{out}/c.npz"],
    ),
    "markers": (
        "`correspond --markers`",
        ["correspond", "{v}/src.obj", "{v}/tgt.obj", "--markers", "{f}", "-o", "{out}/c.npz"],
    ),
    "pairs": (
        "`correspond --triangle-pairs`",
        ["correspond", "{v}/src.obj", "{v}/tgt.obj", "--triangle-pairs", "{f}", "-o", "{out}/c.npz"],
    ),
    "pose": ("pose of `transfer`", ["transfer", "{v}/corr.npz", "{f}", "-o", "{out}/poses"]),
    "correspondence": (
        "correspondence of `transfer`",
        ["transfer", "{f}", "{v}/pose.obj", "-o", "{out}/poses"],
    ),
    "--source": (
        "`transfer --source`",
        ["transfer", "{v}/corr.npz", "{v}/pose.obj", "--source", "{f}", "-o", "{out}/poses"],
    ),
    "--target": (
        "`transfer --target`",
        ["transfer", "{v}/corr.npz", "{v}/pose.obj", "--target", "{f}", "-o", "{out}/poses"],
    ),
}

#: (file, role, what is wrong with it, regular expression its message must match)
CASES = [
    # --- meshes: syntax ---------------------------------------------------------------------------
    ("empty.obj", "source", "empty file", r"the file is empty: it has no vertices"),
    ("comments_only.obj", "source", "only a comment and `vt` lines", r"it has no vertices \(no 'v' lines\)"),
    ("no_faces.obj", "source", "vertices but no face", r"it has no faces \(no 'f' lines\), only 4 vertices"),
    ("truncated_vertex.obj", "source", "cut inside the last vertex", r"line 4: a vertex needs 3 coordinates"),
    ("truncated_face.obj", "source", "cut inside the last face", r"line 7: face has 2 vertices"),
    ("garbled.obj", "source", "binary bytes in the middle", r"line 3: binary data \(byte 0x7f\)"),
    ("not_a_number.obj", "source", "letter O for a zero", r"line 2: 'O' is not a number"),
    ("face_out_of_range.obj", "source", "face index 99 of 4 vertices", r"line 7: face refers to vertex 99"),
    (
        "face_index_zero.obj",
        "source",
        "0-based indices in an OBJ",
        r"line 5: face index 0 \(OBJ indices start at 1\)",
    ),
    (
        "relative_out_of_range.obj",
        "source",
        "relative index -9 after 3 vertices",
        r"line 4: relative face index -9 but only 3 vertices precede it",
    ),
    ("nan.obj", "source", "a NaN coordinate", r"line 3: vertex 3 has a NaN or infinite coordinate"),
    ("inf.off", "source", "an infinite coordinate", r"line 5: vertex 2 has a NaN or infinite coordinate"),
    ("truncated.off", "source", "ends after 3 of 4 vertices", r"the file is truncated: it ends after 3 of 4"),
    ("bad_header.off", "source", "counts written as words", r"line 2: expected the counts"),
    ("extra_content.off", "source", "more faces than the header says", r"line 7: unexpected content after"),
    ("binary.off", "source", "binary OFF", r"binary OFF is not supported"),
    (
        "truncated_binary.ply",
        "source",
        "binary PLY cut in the faces",
        r"truncated: it ends inside the 32 'face'",
    ),
    (
        "no_end_header.ply",
        "source",
        "header without `end_header`",
        r"the PLY header has no 'end_header' line",
    ),
    (
        "wrong_value_count.ply",
        "source",
        "a vertex with 2 values",
        r"line 11: a 'vertex' element has 3 values, found 2",
    ),
    ("face_out_of_range.ply", "source", "face index 7 of 3 vertices", r"line 13: face refers to vertex 7"),
    ("not_ply.ply", "source", "an STL file named .ply", r"not a PLY file"),
    (
        "negative_list_count.ply",
        "source",
        "binary PLY whose signed list count is -1",
        r"'face' element 4 has a list of -1 items \(a count cannot be negative\)",
    ),
    (
        "second_vertex_element.ply",
        "source",
        "two `element vertex` lines",
        r"line 7: a second 'element vertex' \(the first is on line 3\)",
    ),
    ("count_superscript.ply", "source", "the vertex count written `³`", r"line 3: malformed element line"),
    ("glued_keyword.obj", "source", "`f1 2 4`: no space after the keyword", r"line 6: unexpected 'f1 2 4'"),
    (
        "corner_four_fields.obj",
        "source",
        "a corner `1/1/1/1` of four fields",
        r"line 4: '1/1/1/1' is not a face corner",
    ),
    (
        "mesh.stl",
        "source",
        "unsupported format",
        r"unknown extension '\.stl' \(accepted: \.obj, \.off, \.ply; the mesh of a set or sequence: \.glb",
    ),
    # --- meshes: readable, but the solvers cannot use them ----------------------------------------
    (
        "isolated_vertex.obj",
        "source",
        "a vertex on no triangle",
        r"1 vertices lie on no triangle \(first: vertex 18\).*deftransfer clean",
    ),
    (
        "two_parts.obj",
        "source",
        "a second part without a marker",
        r"1 of its 2 connected components hold no marker.*deftransfer clean",
    ),
    ("huge_coordinates.obj", "target", "coordinates of 1e200", r"has coordinates as large as 1\.25e\+200"),
    # --- poses -------------------------------------------------------------------------------------
    ("pose_fewer_vertices.obj", "pose", "17 of the 18 vertices", r"has 17 vertices but the rest pose has 18"),
    ("pose_fewer_faces.obj", "pose", "31 of the 32 faces", r"has 31 faces but the rest pose has 32"),
    (
        "pose_other_faces.obj",
        "pose",
        "face 3 with two corners swapped",
        r"face 3 is \(7, 6, 8\) but the rest pose has \(6, 7, 8\)",
    ),
    ("pose_huge.obj", "pose", "coordinates of 1e200", r"has coordinates as large as 1e\+200"),
    # --- marker files ------------------------------------------------------------------------------
    ("markers_empty.txt", "markers", "empty file", r"no marker pairs found \(the input is empty\)"),
    ("markers_comments_only.txt", "markers", "only comments", r"no marker pairs found \(only comments"),
    (
        "markers_count_mismatch.cons",
        "markers",
        "count line says 6, 4 pairs follow",
        r"says 6 pairs but 4 follow",
    ),
    (
        "markers_out_of_range.txt",
        "markers",
        "target vertex 99 of 18",
        r"line 4: target vertex 99 is out of range",
    ),
    ("markers_negative.txt", "markers", "a negative index", r"line 3: source vertex -2 is negative"),
    (
        "markers_not_integer.txt",
        "markers",
        "a fractional index",
        r"line 3: source vertex '2\.5' is not an integer",
    ),
    (
        "markers_three_fields.txt",
        "markers",
        "three numbers on a line",
        r"line 2: expected two fields .* got 3",
    ),
    ("markers_mixed_separators.txt", "markers", "`1,1:2`", r"line 2: '1,1:2' mixes the separators"),
    (
        "markers_two_partners.txt",
        "markers",
        "source vertex 1 paired twice",
        r"line 4: source vertex 1 is paired with 1 on line 2 and with 3 on line 4",
    ),
    ("markers_repeated.txt", "markers", "a pair given twice", r"line 4: the pair \(1, 1\) is repeated"),
    ("markers_too_few.txt", "markers", "2 pairs", r"at least 3 marker pairs are needed .* got 2"),
    (
        "markers_collinear.txt",
        "markers",
        "3 markers on one line",
        r"the source marker vertices all lie on one line",
    ),
    ("markers_bad.yml", "markers", "unterminated YAML string", r"line 4: not valid YAML"),
    (
        "markers_aliases.yml",
        "markers",
        "YAML aliases nested to expand 500 bytes into 3·9^6 pairs (a billion laughs)",
        r"line 3: not valid YAML: aliases \(\*name\) are not accepted",
    ),
    (
        "markers_no_key.yml",
        "markers",
        "YAML without a `markers` key",
        r"expected YAML holding a mapping with a 'markers' key",
    ),
    ("markers_bad.json", "markers", "unterminated JSON", r"line 2: not valid JSON"),
    ("markers_binary.txt", "markers", "a NUL byte", r"it is a binary file, not text"),
    ("markers_latin1.txt", "markers", "Latin-1, not UTF-8", r"not UTF-8 text \(byte 0xe9 at offset 17\)"),
    (
        "markers_v2.txt",
        "markers",
        "a future format version",
        r"line 1: .*format v2; this version reads v1 only",
    ),
    # --- triangle pairs ----------------------------------------------------------------------------
    ("pairs_three_fields.txt", "pairs", "three numbers on a line", r"line 2: expected 2 fields .* found 3"),
    (
        "pairs_out_of_range.txt",
        "pairs",
        "source triangle 99 of 32",
        r"row 2 refers to source triangle 99 but there are 32",
    ),
    ("pairs_negative.txt", "pairs", "a negative index", r"line 2: negative triangle index -1"),
    # --- correspondence files ----------------------------------------------------------------------
    ("corr_empty.npz", "correspondence", "empty file", r"not an \.npz correspondence file \(empty\)"),
    (
        "corr_text.npz",
        "correspondence",
        "a text file",
        r"not an \.npz correspondence file \(not a zip archive\)",
    ),
    (
        "corr_npy.npz",
        "correspondence",
        "a single .npy array",
        r"not an \.npz correspondence file \(an \.npy array\)",
    ),
    (
        "corr_truncated.npz",
        "correspondence",
        "first half of a valid file",
        r"the file is corrupt \(BadZipFile",
    ),
    (
        "corr_bad_crc.npz",
        "correspondence",
        "one bit flipped in V_tgt",
        r"the file is corrupt .*Bad CRC-32 for file 'V_tgt\.npy'",
    ),
    (
        "corr_pickle.npz",
        "correspondence",
        "a Python pickle",
        r"contains pickled objects, which are never loaded \(the file is a Python pickle",
    ),
    (
        "corr_object_arrays.npz",
        "correspondence",
        "object arrays (pickles) inside the .npz",
        r"contains pickled objects, which are never loaded \(the entry 'V_src'\)",
    ),
    (
        "corr_version_99.npz",
        "correspondence",
        "version 99",
        r"version 99 is not supported \(this deftransfer reads version 1\)",
    ),
    (
        "corr_wrong_format.npz",
        "correspondence",
        "another program's .npz",
        r"its format is 'mesh-morph-pairs'",
    ),
    (
        "corr_missing_entries.npz",
        "correspondence",
        "no `pairs`, no `hash_tgt`",
        r"it lacks the entries pairs, hash_tgt",
    ),
    (
        "corr_tampered_target.npz",
        "correspondence",
        "a target vertex moved by 1e-9 after saving",
        r"the stored target mesh does not match its hash",
    ),
    (
        "corr_tampered_source.npz",
        "correspondence",
        "source faces reoriented after saving",
        r"the stored source mesh does not match its hash",
    ),
    (
        "corr_pairs_out_of_range.npz",
        "correspondence",
        "a pair with target face 32 of 32",
        r"pairs row 32 refers to target face 32",
    ),
    ("corr_bad_params.npz", "correspondence", "params_json is not JSON", r"params_json is not valid JSON"),
    # --- a correspondence computed for other meshes ------------------------------------------------
    (
        "other_source.obj",
        "--source",
        "the source with vertex 0 moved by 0.05",
        r"is not the source mesh this correspondence .* \(hash mismatch: positions differ: 1 vertices differ, "
        r"the most by 0\.05 \(vertex 0\)\)",
    ),
    (
        "other_target.obj",
        "--target",
        "the target with one vertex more",
        r"is not the target mesh this correspondence .* \(hash mismatch: vertex count differs: 19 here, 18",
    ),
]

IDS = [c[0] for c in CASES]


def argv_for(name: str, role: str, out: Path) -> list[str]:
    return [a.format(f=BAD / name, v=VALID, out=out) for a in ROLES[role][1]]


def api_call(name: str, role: str) -> None:
    """What an API user calls for the same input (the CLI calls the very same functions)."""
    path = BAD / name
    if role in ("source", "target", "markers"):
        src = path if role == "source" else VALID / "src.obj"
        tgt = path if role == "target" else VALID / "tgt.obj"
        mk = path if role == "markers" else VALID / "markers.txt"
        Vs, Fs = read_mesh(src)
        Vt, Ft = read_mesh(tgt)
        M = read_markers(mk, n_source=len(Vs), n_target=len(Vt))
        check_correspondence_inputs(Vs, Fs, Vt, Ft, M, (str(src), str(tgt), str(mk)))
    elif role == "pairs":
        _, Fs = read_mesh(VALID / "src.obj")
        _, Ft = read_mesh(VALID / "tgt.obj")
        P = read_triangle_pairs(path)
        as_index_pairs(P, len(Fs), len(Ft), str(path), ("source triangle", "target triangle"))
    elif role == "pose":
        corr = load_correspondence(VALID / "corr.npz")
        X = read_poses([path], corr.V_src, corr.F_src)
        check_coordinate_range(X[0], str(path))
    elif role == "correspondence":
        load_correspondence(path)
    else:
        corr = load_correspondence(VALID / "corr.npz")
        check_mesh_matches(corr, *read_mesh(path), role[2:], path)


def one_line(msg: str) -> str:
    return "error: " + " ".join(msg.split())


# ----------------------------------------------------------------------------------------------------
# the tests
# ----------------------------------------------------------------------------------------------------


def test_every_bad_file_has_a_case_and_there_are_enough():
    files = {p.name for p in BAD.iterdir() if p.is_file()} - NOT_CASES
    assert files == set(IDS), (files - set(IDS), set(IDS) - files)
    assert len(IDS) == len(set(IDS)) >= 25
    assert all(p.stat().st_size < 8000 for p in BAD.iterdir() if p.name not in NOT_CASES)


@pytest.mark.parametrize(("name", "role", "what", "match"), CASES, ids=IDS)
def test_cli_one_error_line_naming_the_file_exit_2_nothing_written(tmp_path, capsys, name, role, what, match):
    out = tmp_path / "out"
    out.mkdir()
    code = main(argv_for(name, role, out))
    stdout, err = capsys.readouterr()
    lines = err.strip().splitlines()
    errors = [line for line in lines if line.startswith("error:")]
    assert code == 2, err
    assert len(errors) == 1 and lines[-1] == errors[0], err
    assert str(BAD / name) in errors[0]
    assert re.search(match, errors[0]), errors[0]
    assert "Traceback" not in err and stdout == ""
    assert [p for p in out.rglob("*") if not p.is_dir()] == []


@pytest.mark.parametrize(("name", "role", "what", "match"), CASES, ids=IDS)
def test_api_raises_input_error_with_the_cli_message(tmp_path, capsys, name, role, what, match):
    with pytest.raises(InputError, match=match) as info:
        api_call(name, role)
    main(argv_for(name, role, tmp_path))
    assert capsys.readouterr().err.strip().splitlines()[-1] == one_line(str(info.value))


def test_each_file_gets_its_own_message():
    msgs = []
    for name, role, _, _ in CASES:
        with pytest.raises(InputError) as info:
            api_call(name, role)
        msgs.append(str(info.value).replace(str(BAD / name), "FILE"))
    assert len(set(msgs)) == len(msgs)


def test_valid_companions_are_valid(tmp_path, capsys):
    """So that in each case above the bad file is the only thing wrong."""
    v = VALID
    assert (
        main(
            [
                "correspond",
                f"{v}/src.obj",
                f"{v}/tgt.obj",
                "--markers",
                f"{v}/markers.txt",
                "-o",
                f"{tmp_path}/a.npz",
                "-q",
            ]
        )
        == 0
    )
    assert (
        main(
            [
                "correspond",
                f"{v}/src.obj",
                f"{v}/tgt.obj",
                "--triangle-pairs",
                f"{v}/pairs.txt",
                "-o",
                f"{tmp_path}/b.npz",
                "-q",
            ]
        )
        == 0
    )
    argv = [
        "transfer",
        f"{v}/corr.npz",
        f"{v}/pose.obj",
        "--source",
        f"{v}/src.obj",
        "--target",
        f"{v}/tgt.obj",
    ]
    assert main([*argv, "-o", f"{tmp_path}/poses", "-q"]) == 0
    assert (tmp_path / "poses" / "pose.obj").is_file()
    c = load_correspondence(v / "corr.npz")
    b = load_correspondence(tmp_path / "b.npz")
    assert c.hash_src == b.hash_src and c.hash_tgt == b.hash_tgt and (c.pairs == b.pairs).all()
    capsys.readouterr()


def _make_bad_module():
    spec = importlib.util.spec_from_file_location("make_bad", BAD / "make_bad.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_generated_fixtures_are_reproducible(tmp_path):
    for p in _make_bad_module().make(tmp_path):
        committed = DATA / p.relative_to(tmp_path)
        assert committed.read_bytes() == p.read_bytes(), f"{committed} is stale: run make_bad.py"


# ----------------------------------------------------------------------------------------------------
# tests/data/bad/README.md
# ----------------------------------------------------------------------------------------------------

README_HEAD = """# Malformed inputs

Each file here is wrong in one way; `tests/test_bad_inputs.py` runs the command line on every one
(with the valid companions from `../valid/`, so the file is the only thing wrong) and checks that it
exits with status 2 and prints one line `error: …` that names the file, without a traceback and
without writing anything, and that the Python API raises `InputError` with the same message.

The binary and derived files are written by `make_bad.py` (reproducibly; a test checks the committed
bytes); the plain-text ones are hand-written. This table is generated by
`python tests/test_bad_inputs.py` from the same cases the tests run; `OUT` is the output folder.

| file | used as | what is wrong | message |
|---|---|---|---|
"""


def _readme_message(name: str, role: str) -> str:
    with tempfile.TemporaryDirectory() as d:
        err = io.StringIO()
        with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
            main(argv_for(name, role, Path(d)))
        line = err.getvalue().strip().splitlines()[-1]
        line = line.replace(str(Path(d).resolve()), "OUT").replace(d, "OUT")
    return line.replace(str(DATA), "tests/data").replace("|", "\\|")


def readme_text() -> str:
    rows = [
        f"| `{name}` | {ROLES[role][0]} | {what} | {_readme_message(name, role)} |"
        for name, role, what, _ in CASES
    ]
    return README_HEAD + "\n".join(rows) + "\n"


def test_readme_lists_every_file_with_its_message():
    assert (BAD / "README.md").read_text() == readme_text(), "stale: run python tests/test_bad_inputs.py"


if __name__ == "__main__":
    (BAD / "README.md").write_text(readme_text())
    print(f"wrote {BAD / 'README.md'}", file=sys.stderr)
