"""Tests of deftransfer.markers: every marker format parses, every bad input is refused clearly."""

from __future__ import annotations

import json
import os
import re
import tempfile
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from _data import SHARED_DATA as DATA  # noqa: E402
from _fuzz import assert_reached
from deftransfer import markers as markers_mod
from deftransfer._checks import InputError
from deftransfer.markers import (
    CANONICAL_HEADER,
    parse_markers,
    read_marker_confidences,
    read_markers,
    validate_markers,
    write_markers,
)

ASSETS = Path(__file__).resolve().parents[1] / "assets" / "markers"
MARKER_ROOTS = [DATA / "markers", ASSETS]

N_HORSE, N_CAMEL = 8431, 21887  # vertex counts of the Sumner horse and camel reference meshes

SETTINGS = settings(
    derandomize=True, deadline=None, max_examples=60, suppress_health_check=[HealthCheck.too_slow]
)


def real_file(rel: str) -> Path:
    """The real marker file ``rel`` (``owner/name``) from the shared data or the bundled assets."""
    for root in MARKER_ROOTS:
        for cand in (root / rel, root / Path(rel).name):
            if cand.is_file():
                return cand
    pytest.skip(f"real marker file {rel} not available (looked in {', '.join(map(str, MARKER_ROOTS))})")


def check_array(A: np.ndarray) -> None:
    assert isinstance(A, np.ndarray)
    assert A.dtype == np.int64
    assert A.ndim == 2 and A.shape[1] == 2 and A.shape[0] >= 1
    assert A.flags.c_contiguous


# --------------------------------------------------------------------------------------------------
# every format parses
# --------------------------------------------------------------------------------------------------

EXPECTED = [[750, 3386], [524, 3737], [1409, 3060]]

FORMATS = {
    "cons": "3\n750, 3386\n524, 3737\n1409, 3060\n",
    "corr": "3\n750,3386\n524,3737\n1409,3060",
    "whitespace": "750 3386\n524 3737\n1409 3060\n",
    "tabs-leading-space": "  750\t3386\n\t524\t3737  \n  1409\t3060  \n",
    "colon": "750:3386\n524:3737\n1409:3060",
    "semicolon": "750; 3386\n524;3737\n1409 ;3060\n",
    "mixed-separators-per-line": "750 3386\n524,3737\n1409:3060\n",
    "comments-blank-lines": "# horse -> camel\n\n750 3386  # nose\n\n# more\n524 3737\n1409 3060\n\n",
    "count-after-comment": "# a .cons file\n3\n750, 3386\n524, 3737\n1409, 3060\n",
    "crlf-bom": "\ufeff3\r\n750, 3386\r\n524, 3737\r\n1409, 3060\r\n",
    "canonical": CANONICAL_HEADER + "\n# a comment\n750 3386\n524 3737\n1409 3060\n",
    "yaml": (
        'source:\n  reference: h.obj\nmarkers:\n  - "750:3386"  # nose\n  - "524:3737"\n  - "1409:3060"\n'
    ),
    "yaml-lists": "markers:\n  - [750, 3386]\n  - [524, 3737]\n  - [1409, 3060]\n",
    "yaml-mixed-items": 'markers:\n  - "750:3386"\n  - [524, 3737]\n  - 1409 3060\n',
    "yaml-doc-start": '---\nmarkers:\n- "750:3386"\n- "524:3737"\n- "1409:3060"\n',
    "yaml-plain-list": '- "750:3386"\n- "524:3737"\n- "1409:3060"\n',
    "json-dict": '{"markers": [[750, 3386], [524, 3737], [1409, 3060]], "other": 1}',
    "json-list": "[[750, 3386], [524, 3737], [1409, 3060]]",
    "json-strings": '["750:3386", "524:3737", "1409:3060"]',
    "json-dict-strings": '{"markers": ["750:3386", "524 3737", "1409,3060"]}',
}


@pytest.mark.parametrize("kind", sorted(FORMATS))
def test_every_format_parses_with_sniffing(kind):
    A = parse_markers(FORMATS[kind])
    check_array(A)
    assert A.tolist() == EXPECTED


@pytest.mark.parametrize(
    ("kind", "fmt"),
    [("yaml", "yaml"), ("yaml-lists", "yml"), ("json-dict", "json"), ("json-list", "json"), ("cons", "cons")],
)
def test_explicit_format(kind, fmt):
    assert parse_markers(FORMATS[kind], fmt=fmt).tolist() == EXPECTED


@pytest.mark.parametrize(
    ("kind", "filename"),
    [
        ("cons", "m.cons"),
        ("corr", "m.corr"),
        ("whitespace", "m.txt"),
        ("colon", "m"),
        ("yaml", "m.yml"),
        ("yaml-lists", "m.YAML"),
        ("json-dict", "m.json"),
        ("json-list", "m.txt"),  # sniffed: the content is JSON
        ("yaml", "m.txt"),  # sniffed: the content is YAML
        ("canonical", "m.markers"),
    ],
)
def test_read_markers_by_extension_and_sniffing(tmp_path, kind, filename):
    p = tmp_path / filename
    p.write_text(FORMATS[kind], encoding="utf-8", newline="")
    A = read_markers(p)
    check_array(A)
    assert A.tolist() == EXPECTED
    assert read_markers(str(p)).tolist() == EXPECTED


def test_count_line_only_first_content_line():
    assert parse_markers("# c\n\n2\n1 2\n3 4\n").tolist() == [[1, 2], [3, 4]]
    with pytest.raises(InputError, match=r"line 2: expected two fields \(source, target\), got 1: '5'"):
        parse_markers("1 2\n5\n3 4\n")


def test_one_based_subtracts_one():
    assert parse_markers("1 1\n2 5\n", one_based=True).tolist() == [[0, 0], [1, 4]]
    assert parse_markers('markers: ["1:1", [2, 5]]', one_based=True).tolist() == [[0, 0], [1, 4]]
    # the range check is on the 0-based index: 1-based 3 is the last of 3 vertices
    assert parse_markers("3 1\n", one_based=True, n_source=3, n_target=1).tolist() == [[2, 0]]
    with pytest.raises(InputError, match=r"source vertex 4 is out of range: .* 3 vertices \(valid 1\.\.3"):
        parse_markers("4 1\n", one_based=True, n_source=3)


def test_range_checks_pass_at_the_limit():
    assert parse_markers("8430 21886\n", n_source=N_HORSE, n_target=N_CAMEL).tolist() == [[8430, 21886]]


def test_yaml_is_loaded_safely():
    text = 'markers: !!python/object/apply:os.system ["echo pwned"]\n'
    with pytest.raises(InputError, match=r"<string>: (line \d+: )?not valid YAML"):
        parse_markers(text, fmt="yaml")


# --------------------------------------------------------------------------------------------------
# the real files
# --------------------------------------------------------------------------------------------------

SAME_124 = ["mickare/markers-horse-camel.yml", "yeduk3/marker-horse-camel.txt", "hx-w/markers.txt"]


@pytest.mark.parametrize("rel", SAME_124)
def test_real_124_pair_files_extend_golevka(rel):
    golevka = read_markers(real_file("Golevka/horse_camel.cons"), n_source=N_HORSE, n_target=N_CAMEL)
    A = read_markers(real_file(rel), n_source=N_HORSE, n_target=N_CAMEL)
    check_array(A)
    check_array(golevka)
    assert golevka.shape == (107, 2)
    assert A.shape == (124, 2)
    np.testing.assert_array_equal(A[:107], golevka)


def test_real_124_pair_files_agree():
    arrays = [read_markers(real_file(rel)) for rel in SAME_124]
    for A in arrays[1:]:
        np.testing.assert_array_equal(A, arrays[0])


def test_real_jiongchen_file_is_refused():
    p = real_file("jiongchen-riemann/dt_horse_camel.cons")
    with pytest.raises(InputError) as info:
        read_markers(p)
    msg = str(info.value)
    assert msg.startswith(str(p) + ": ")
    assert "header on line 1 says 107 pairs but 109 follow" in msg


def test_real_kyle_gh_files_are_reverses():
    hc = read_markers(real_file("kyle-gh/horse_camel_vert.corr"), n_source=N_HORSE, n_target=N_CAMEL)
    ch = read_markers(real_file("kyle-gh/camel_horse_vert.corr"), n_source=N_CAMEL, n_target=N_HORSE)
    assert hc.shape == (17, 2)
    np.testing.assert_array_equal(hc, ch[:, ::-1])


def test_real_triangle_correspondence_is_not_a_marker_file():
    p = real_file("yeduk3/correspondence-horse-camel.txt")
    with pytest.raises(InputError, match=r"line 2: source vertex 0 is paired with 11285 on line 1"):
        read_markers(p)


def test_real_files_round_trip(tmp_path):
    A = read_markers(real_file("mickare/markers-horse-camel.yml"))
    out = tmp_path / "horse_camel.markers"
    write_markers(out, A, comment="from mickare/markers-horse-camel.yml")
    B = read_markers(out, n_source=N_HORSE, n_target=N_CAMEL)
    np.testing.assert_array_equal(A, B)


# --------------------------------------------------------------------------------------------------
# refusals
# --------------------------------------------------------------------------------------------------

REFUSALS = [
    # (text, keyword arguments, regex the message must match)
    ("", {}, r"^<string>: no marker pairs found \(the input is empty\)"),
    ("   \n\n", {}, r"no marker pairs found \(the input is empty\)"),
    ("# only\n# comments\n", {}, r"no marker pairs found \(only comments and blank lines\)"),
    ("0\n", {}, r"no marker pairs found \(the count line says 0\)"),
    ("107\n1 2\n3 4\n", {}, r"^<string>: header on line 1 says 107 pairs but 2 follow"),
    ("1\n1 2\n3 4\n", {}, r"header on line 1 says 1 pairs but 2 follow"),
    ("# c\n2\n1 2\n", {}, r"header on line 2 says 2 pairs but 1 follow"),
    ("-3\n1 2\n", {}, r"^<string>: line 1: the pair count -3 is negative"),
    ("1 2\n3 4 5\n", {}, r"^<string>: line 2: expected two fields \(source, target\), got 3: '3 4 5'"),
    ("1 2\nabc\n", {}, r"line 2: expected two fields \(source, target\), got 1"),
    ("1,2,\n", {}, r"line 1: expected two fields \(source, target\), got 3"),
    ("1 2, 3\n", {}, r"line 1: expected two fields \(source, target\), got 3"),
    ("1,2:3\n", {}, r"line 1: '1,2:3' mixes the separators ',' and ':'"),
    (",5\n", {}, r"line 1: the source field is empty"),
    ("1 2\n2.5 3\n", {}, r"^<string>: line 2: source vertex '2\.5' is not an integer vertex index"),
    ("1 abc\n", {}, r"line 1: target vertex 'abc' is not an integer vertex index"),
    ("1e3 2\n", {}, r"line 1: source vertex '1e3' is not an integer vertex index"),
    ("2.0 3\n", {}, r"source vertex '2\.0' is not an integer"),
    ("1 2\n-1 3\n", {}, r"^<string>: line 2: source vertex -1 is negative"),
    ("1 -7\n", {}, r"line 1: target vertex -7 is negative"),
    ("1 2\n0 3\n", {"one_based": True}, r"^<string>: line 2: index 0 on line 2 but --one-based was given"),
    ("1 0\n", {"one_based": True}, r"line 1: index 0 on line 1 but --one-based was given"),
    (
        "1 1\n2 2\n3 3\n4 4\n9000 5\n",
        {"n_source": 8431},
        r"^<string>: line 5: source vertex 9000 is out of range: the source has 8431 vertices",
    ),
    (
        "1 30001\n",
        {"n_target": 21887},
        r"line 1: target vertex 30001 is out of range: the target has 21887 vertices \(valid 0\.\.21886\)",
    ),
    ("99999999999999999999 1\n", {}, r"line 1: source vertex 99999999999999999999 is too large"),
    (
        "3 9\n3 10\n1 1\n2 2\n5 5\n6 6\n3 11\n",
        {},
        r"^<string>: line 2: source vertex 3 is paired with 9 on line 1 and with 10 on line 2",
    ),
    ("1 10\n2 2\n4 10\n", {}, r"line 3: target vertex 10 is paired with 1 on line 1 and with 4 on line 3"),
    ("3 10\n4 4\n3 10\n", {}, r"line 3: the pair \(3, 10\) is repeated: it is already on line 1"),
    # YAML
    ("markers: [\n", {"fmt": "yaml"}, r"^<string>: line \d+: not valid YAML"),
    ("source: x\ntarget: y\n", {"fmt": "yaml"}, r"expected YAML holding a mapping with a 'markers' key"),
    ("markers:\n  a: 1\n", {}, r"'markers' should be a list of \"source:target\" strings"),
    ("markers:\n", {}, r"no marker pairs found \('markers' is empty\)"),
    ("markers: []\n", {}, r"no marker pairs found \('markers' is an empty list\)"),
    ("just a string", {"fmt": "yaml"}, r"expected YAML holding .*; got the string 'just a string'"),
    ("markers:\n  - 10:20\n", {}, r"markers\[0\]: expected a \"source:target\" string .* base-60 number"),
    ('markers:\n  - "1:2"\n  - [1, 2, 3]\n', {}, r"markers\[1\]: expected .* got a list of 3 items"),
    ('markers:\n  - "1:2"\n  - "1:x"\n', {}, r"^<string>: markers\[1\]: target vertex 'x' is not an integer"),
    (
        "markers:\n  - [1, 2]\n  - [1, 3]\n",
        {},
        r"markers\[1\]: source vertex 1 is paired with 2 at markers\[0\]",
    ),
    ("markers:\n  - [true, 2]\n", {}, r"markers\[0\]: source vertex True is not an integer"),
    ('markers:\n  - "0:1"\n', {"one_based": True}, r"markers\[0\]: index 0 at markers\[0\] but --one-based"),
    # JSON
    ('{"markers": [[1, 2],', {}, r"^<string>: line 1: not valid JSON"),
    ('{"pairs": [[1, 2]]}', {}, r"expected JSON holding a mapping with a 'markers' key .* got a mapping"),
    ("[]", {}, r"no marker pairs found \(the list is empty\)"),
    ("[[1, 2], [3.5, 4]]", {}, r"item \[1\]: source vertex 3\.5 is not an integer"),
    ("[[1, 2], [3, -4]]", {}, r"item \[1\]: target vertex -4 is negative"),
    ('[[1, 2], {"s": 3}]', {}, r"item \[1\]: expected a \"source:target\" string .* got a mapping"),
    ('"1:2"', {"fmt": "json"}, r"expected JSON holding .*; got the string '1:2'"),
    ("[[1, 2], [1, 2]]", {}, r"item \[1\]: the pair \(1, 2\) is repeated"),
    ("[" * 100000, {"fmt": "json"}, r"not valid JSON"),
    # canonical header
    (CANONICAL_HEADER + "\n1 2\n", {"one_based": True}, r"line 1: the header says the indices are 0-based"),
    ("# deftransfer markers v2: whatever\n1 2\n", {}, r"line 1: .* format v2; this version reads v1 only"),
    # bad arguments
    ("1 2\n", {"fmt": "xml"}, r"unknown marker format 'xml'"),
    ("1 2\n", {"n_source": 0}, r"n_source should be a positive vertex count"),
]


@pytest.mark.parametrize(("text", "kwargs", "pattern"), REFUSALS, ids=range(len(REFUSALS)))
def test_refusals(text, kwargs, pattern):
    with pytest.raises(InputError, match=pattern):
        parse_markers(text, **kwargs)


def test_refusals_are_value_errors():
    with pytest.raises(ValueError):
        parse_markers("1 2\n1 3\n")


def test_messages_start_with_the_file_name(tmp_path):
    p = tmp_path / "bad.cons"
    p.write_text("2\n1, 2\n3, x\n")
    with pytest.raises(InputError) as info:
        read_markers(p)
    assert str(info.value).startswith(f"{p}: line 3: target vertex 'x' is not an integer")
    assert parse_markers("1 2", source_name="mine.txt").tolist() == [[1, 2]]
    with pytest.raises(InputError, match=r"^mine\.txt: line 1: "):
        parse_markers("1 x", source_name="mine.txt")


def test_missing_file(tmp_path):
    p = tmp_path / "missing.cons"
    with pytest.raises(InputError, match=rf"^cannot read marker file {re.escape(str(p))}: No such file"):
        read_markers(p)


def test_unreadable_files(tmp_path):
    with pytest.raises(InputError, match=r"^cannot read marker file .*: "):
        read_markers(tmp_path)  # a directory
    p = tmp_path / "latin1.txt"
    p.write_bytes(b"1 2\n\xe9 3\n")
    with pytest.raises(InputError, match=r"cannot read marker file .*latin1\.txt: not UTF-8 text"):
        read_markers(p)
    p = tmp_path / "markers.npy"
    np.save(p, np.array([[1, 2]]))
    with pytest.raises(InputError, match=r"cannot read marker file .*markers\.npy: it is a binary file"):
        read_markers(p)


def test_empty_file(tmp_path):
    for name in ("empty.cons", "empty.yml", "empty.json"):
        p = tmp_path / name
        p.write_text("")
        with pytest.raises(InputError, match=rf"^{re.escape(str(p))}: no marker pairs found"):
            read_markers(p)


def test_yaml_extension_with_bad_structure(tmp_path):
    p = tmp_path / "m.yaml"
    p.write_text("1 2\n3 4\n")  # plain text in a .yaml file: a single YAML string
    with pytest.raises(InputError, match=rf"^{re.escape(str(p))}: expected YAML holding .* got the string"):
        read_markers(p)


# --------------------------------------------------------------------------------------------------
# validate_markers
# --------------------------------------------------------------------------------------------------


def test_validate_markers_accepts_and_converts():
    for M in ([[1, 2], [3, 4]], np.array([[1, 2], [3, 4]], dtype=np.int32), np.array([[1.0, 2.0], [3, 4]])):
        A = validate_markers(M, 10, 10)
        check_array(A)
        assert A.tolist() == [[1, 2], [3, 4]]
    M = np.array([[1, 2]], dtype=np.int64)
    assert validate_markers(M, None, None) is not M  # a new array, the caller's is left alone
    assert validate_markers(np.asfortranarray(np.array([[1, 2], [3, 4]])), 5, 5).flags.c_contiguous


@pytest.mark.parametrize(
    ("M", "pattern"),
    [
        ([1, 2], r"^markers should have shape \(l, 2\) \(source vertex, target vertex\), got \(2,\)"),
        ([[1, 2, 3]], r"should have shape \(l, 2\)"),
        (np.zeros((0, 2), dtype=int), r"^markers is empty: no markers"),
        ([[1, 2], [3]], r"should be an \(l, 2\) array"),
        ([[1.5, 2]], r"^markers: marker 0 is \[1\.5, 2\.0\]: vertex indices should be integers"),
        ([[1, 2], [np.nan, 2]], r"marker 1 is \[nan, 2\.0\]"),
        (np.array([[True, False]]), r"should hold integer vertex indices, got dtype bool"),
        ([["1", "2"]], r"should hold integer vertex indices, got dtype <U1"),
        (
            [[1, 2], [-1, 3]],
            r"^markers: marker 1: source vertex -1 is negative: vertex indices cannot be negative",
        ),
        (
            [[1, 2], [3, 4], [9000, 5]],
            r"^markers: marker 2: source vertex 9000 is out of range: the source has 8431 vertices \(valid 0\.\.8430\)",
        ),
        (
            [[i, i] for i in range(12)] + [[12, 30001]],
            r"^markers: marker 12: target vertex 30001 is out of range: the target has 21887 vertices",
        ),
        ([[3, 10], [4, 4], [3, 11]], r"^markers: marker 2: source vertex 3 is paired with 10 in marker 0"),
        (
            [[3, 10], [4, 10]],
            r"marker 1: target vertex 10 is paired with 3 in marker 0 and with 4 in marker 1",
        ),
        ([[3, 10], [3, 10]], r"marker 1: the pair \(3, 10\) is repeated"),
        (np.array([[2**64 - 1, 1]], dtype=np.uint64), r"marker 0 holds an index too large"),
    ],
)
def test_validate_markers_refusals(M, pattern):
    with pytest.raises(InputError, match=pattern):
        validate_markers(M, N_HORSE, N_CAMEL)


def test_validate_markers_uses_name():
    with pytest.raises(
        InputError, match=r"^my_markers: marker 0: target vertex 5 is out of range: the target has 5"
    ):
        validate_markers([[0, 5]], 10, 5, name="my_markers")


# --------------------------------------------------------------------------------------------------
# write_markers
# --------------------------------------------------------------------------------------------------


def test_write_read_round_trip(tmp_path):
    A = np.array([[750, 3386], [524, 3737], [0, 0], [8430, 21886]], dtype=np.int64)
    p = tmp_path / "out.txt"
    write_markers(p, A, comment="horse -> camel\nsecond line\r\nthird")
    text = p.read_text(encoding="utf-8")
    lines = text.split("\n")
    assert lines[0] == CANONICAL_HEADER
    assert lines[1:4] == ["# horse -> camel", "# second line", "# third"]
    assert lines[4:8] == ["750 3386", "524 3737", "0 0", "8430 21886"]
    assert text.endswith("\n")
    B = read_markers(p)
    check_array(B)
    np.testing.assert_array_equal(A, B)
    # overwriting replaces the content; a list works as input
    write_markers(p, [[1, 2]])
    assert read_markers(p).tolist() == [[1, 2]]
    assert sorted(os.listdir(tmp_path)) == ["out.txt"]


def test_write_keeps_mode_of_existing_file(tmp_path):
    p = tmp_path / "m.txt"
    p.write_text("1 2\n")
    os.chmod(p, 0o640)
    write_markers(p, [[3, 4]])
    assert p.stat().st_mode & 0o777 == 0o640


def test_failed_write_leaves_no_file(tmp_path, monkeypatch):
    target = tmp_path / "m.txt"
    # invalid markers are refused before anything is written
    with pytest.raises(InputError, match=r"marker 1: source vertex 1 is paired with 2"):
        write_markers(target, [[1, 2], [1, 3]])
    with pytest.raises(InputError, match=r"shape"):
        write_markers(target, [1, 2, 3])
    assert os.listdir(tmp_path) == []
    # the target is an existing directory: os.replace fails, the temp file is removed
    (tmp_path / "adir").mkdir()
    with pytest.raises(InputError, match=r"^cannot write marker file .*adir: "):
        write_markers(tmp_path / "adir", [[1, 2]])
    assert os.listdir(tmp_path) == ["adir"] and os.listdir(tmp_path / "adir") == []
    # the folder does not exist
    with pytest.raises(InputError, match=r"^cannot write marker file "):
        write_markers(tmp_path / "nope" / "m.txt", [[1, 2]])
    assert os.listdir(tmp_path) == ["adir"]

    # a failure at the rename: no target, no temp file; an existing target keeps its old content
    def failing_replace(src, dst):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(markers_mod.os, "replace", failing_replace)
    with pytest.raises(InputError, match=r"cannot write marker file .*m\.txt: No space left on device"):
        write_markers(target, [[1, 2]])
    assert os.listdir(tmp_path) == ["adir"]
    target.write_text("5 6\n")
    with pytest.raises(InputError):
        write_markers(target, [[1, 2]])
    assert target.read_text() == "5 6\n"
    assert sorted(os.listdir(tmp_path)) == ["adir", "m.txt"]


def test_write_refuses_unencodable_comment(tmp_path):
    with pytest.raises(InputError, match=r"comment is not valid text"):
        write_markers(tmp_path / "m.txt", [[1, 2]], comment="\ud800")
    assert os.listdir(tmp_path) == []


# --------------------------------------------------------------------------------------------------
# confidences: "s t  # confidence c"
# --------------------------------------------------------------------------------------------------

_CONF_LINE = re.compile(r"^(\d+) (\d+)  # confidence (\S+)$")


def test_confidences_round_trip_exactly(tmp_path, rng):
    A = np.c_[rng.permutation(500)[:40], rng.permutation(900)[:40]]
    C = rng.uniform(0.0, 1.0, size=40)
    C[[0, 7]] = [0.0, 1.0]
    C[[3, 11, 39]] = np.nan  # picked by hand: no confidence
    C_in = C.copy()
    p = tmp_path / "proposed.txt"
    write_markers(p, A, C, "proposed")
    assert np.array_equal(C, C_in, equal_nan=True), "input modified"
    np.testing.assert_array_equal(read_markers(p), A)  # the comments do not change the pairs
    B = read_marker_confidences(p)
    assert B.dtype == np.float64 and B.shape == (40,)
    assert np.array_equal(B, C, equal_nan=True)  # bit for bit, NaN where there is none
    # an independent reading of the lines: one "# confidence" comment per pair that has one
    lines = p.read_text().splitlines()[2:]
    assert len(lines) == 40
    for (s, t), c, line in zip(A.tolist(), C.tolist(), lines):
        m = _CONF_LINE.match(line)
        if np.isnan(c):
            assert m is None and line == f"{s} {t}"
        else:
            assert m is not None and (int(m[1]), int(m[2])) == (s, t) and float(m[3]) == c


def test_confidences_none_without_any(tmp_path):
    p = tmp_path / "m.txt"
    write_markers(p, [[1, 2], [3, 4]])
    assert read_marker_confidences(p) is None
    write_markers(p, [[1, 2], [3, 4]], confidences=[np.nan, np.nan])
    assert "confidence" not in p.read_text() and read_marker_confidences(p) is None
    y = tmp_path / "m.yml"
    y.write_text('markers: ["1:2", "3:4"]  # confidence 0.5\n')
    assert read_marker_confidences(y) is None


def test_confidences_in_hand_written_files(tmp_path):
    p = tmp_path / "m.cons"
    p.write_text(
        "4\n1, 2 # confidence: 0.25\n3:4\n5 6 #Confidence=1\n7;8 # checked by hand\n# confidence 0.9\n"
    )
    assert read_markers(p).tolist() == [[1, 2], [3, 4], [5, 6], [7, 8]]
    c = read_marker_confidences(p)
    assert np.array_equal(c, [0.25, np.nan, 1.0, np.nan], equal_nan=True)


@pytest.mark.parametrize(
    ("line", "pattern"),
    [
        ("1 2  # confidence high", r"^P: line 2: the confidence 'high' is not a number"),
        ("1 2  # confidence 1.7", r"^P: line 2: the confidence 1.7 is outside \[0, 1\]"),
        ("1 2  # confidence -0.1", r"line 2: the confidence -0.1 is outside"),
        ("1 2  # confidence nan", r"line 2: the confidence nan is outside"),
    ],
)
def test_confidences_refused_on_read(tmp_path, line, pattern):
    p = tmp_path / "P"
    p.write_text(f"0 0\n{line}\n")
    assert read_markers(p).tolist() == [[0, 0], [1, 2]]  # read_markers ignores comments
    with pytest.raises(InputError, match=pattern.replace("P", re.escape(str(p)), 1)):
        read_marker_confidences(p)


@pytest.mark.parametrize(
    ("conf", "pattern"),
    [
        ([0.5], r"^confidences should have shape \(2,\), one per marker, got \(1,\)"),
        ([0.5, 1.5], r"^confidences: marker 1 has confidence 1\.5, outside \[0, 1\]"),
        ([-np.inf, 0.5], r"marker 0 has confidence -inf"),
        (["a", "b"], r"^confidences should be 2 numbers in \[0, 1\]"),
    ],
)
def test_confidences_refused_on_write(tmp_path, conf, pattern):
    with pytest.raises(InputError, match=pattern):
        write_markers(tmp_path / "m.txt", [[1, 2], [3, 4]], confidences=conf)
    assert os.listdir(tmp_path) == []


# --------------------------------------------------------------------------------------------------
# properties
# --------------------------------------------------------------------------------------------------


@st.composite
def pair_sets(draw, max_index=10**9):
    n = draw(st.integers(1, 20))
    ints = st.integers(0, max_index)
    s = draw(st.lists(ints, min_size=n, max_size=n, unique=True))
    t = draw(st.lists(ints, min_size=n, max_size=n, unique=True))
    return np.array([s, t], dtype=np.int64).T.copy()


def _lines(A, fmt):
    return "\n".join(fmt.format(s, t) for s, t in A.tolist())


RENDERERS = {
    "space": lambda A: _lines(A, "{} {}") + "\n",
    "tabs": lambda A: _lines(A, " \t{}\t {} \t"),
    "comma": lambda A: _lines(A, "{},{}"),
    "comma-space": lambda A: _lines(A, "{}, {}") + "\n",
    "colon": lambda A: _lines(A, "{}:{}"),
    "semicolon": lambda A: _lines(A, "{} ; {}"),
    "commented": lambda A: "# header\n\n" + _lines(A, "{} {}  # marker\n"),
    "cons": lambda A: f"{len(A)}\n" + _lines(A, "{}, {}") + "\n",
    "corr-crlf": lambda A: f"{len(A)}\r\n" + _lines(A, "{},{}").replace("\n", "\r\n"),
    "yaml": lambda A: "other: [1, 2]\nmarkers:\n" + _lines(A, '  - "{}:{}"') + "\n",
    "yaml-lists": lambda A: "markers:\n" + _lines(A, "- [{}, {}]"),
    "json": lambda A: json.dumps({"markers": A.tolist()}),
    "json-list": lambda A: json.dumps(A.tolist(), indent=1),
    "json-strings": lambda A: json.dumps([f"{s}:{t}" for s, t in A.tolist()]),
}


@SETTINGS
@given(A=pair_sets(), kind=st.sampled_from(sorted(RENDERERS)))
def test_property_formats_parse_back(A, kind):
    text = RENDERERS[kind](A)
    B = parse_markers(text)
    check_array(B)
    np.testing.assert_array_equal(A, B)
    C = parse_markers(RENDERERS[kind](A + 1), one_based=True)
    np.testing.assert_array_equal(A, C)


@settings(derandomize=True, deadline=None, max_examples=25)
@given(A=pair_sets(), comment=st.none() | st.text(max_size=40))
def test_property_canonical_round_trip(A, comment):
    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / "m.markers"
        try:
            write_markers(p, A, comment=comment)
        except InputError:
            assert comment is not None  # only an unencodable comment (lone surrogate) is refused
            return
        B = read_markers(p)
    check_array(B)
    np.testing.assert_array_equal(A, B)


GARBAGE_ALPHABET = "0123456789 \t\n\r,:;#-+.eE[]{}\"'markers!&*|>?%@`\ufeff\x00\x0b\x85\u2028"


def _family(kind: str) -> str:
    """The format a renderer of :data:`RENDERERS` writes: text, YAML or JSON."""
    return kind.split("-")[0] if kind.startswith(("yaml", "json")) else "text"


@st.composite
def garbage_or_marker_text(draw, offset: int = 0):
    """``(text, A, family)``: half the time the pair set ``A`` (+ ``offset``) rendered by one of
    :data:`RENDERERS`; else garbage, with ``A`` and ``family`` None. Both choices are residues of one
    large integer, which hypothesis spreads evenly (its choices among a few values are not)."""
    choice = draw(st.integers(0, 2**32 - 1))
    if choice % 2:
        return draw(st.text() | st.text(alphabet=GARBAGE_ALPHABET)), None, None
    A = draw(pair_sets(max_index=60))
    kind = sorted(RENDERERS)[choice // 2 % len(RENDERERS)]
    return RENDERERS[kind](A + offset), A, _family(kind)


def test_property_garbage_parses_or_raises_input_error():
    """Garbage or a valid marker text: a valid one in its own format (or sniffed) with its indices in
    range parses to its pairs, anything refused says where; what parses is a valid marker array."""
    seen = Counter()

    @settings(derandomize=True, deadline=None, max_examples=300)
    @given(data=st.data(), choice=st.integers(0, 2**32 - 1), n=st.none() | st.integers(1, 100))
    def examples(data, choice, n):
        one_based, fmt = bool(choice % 2), [None, "text", "yaml", "json"][choice // 2 % 4]  # evenly
        text, A, family = data.draw(garbage_or_marker_text(offset=int(one_based)))
        valid = A is not None and fmt in (None, family) and (n is None or A.max() < n)
        try:
            B = parse_markers(text, fmt=fmt, one_based=one_based, n_source=n, n_target=n)
        except InputError as exc:
            seen["refused"] += 1
            assert str(exc).startswith("<string>: ")
            assert not valid, f"a valid {family} marker text refused: {exc}"
        else:
            seen["parsed"] += 1
            check_array(B)
            assert (B >= 0).all()
            if n is not None:
                assert (B < n).all()
            assert len(np.unique(B[:, 0])) == len(B) == len(np.unique(B[:, 1]))
            if valid:
                seen["valid, parsed back"] += 1
                np.testing.assert_array_equal(B, A)

    examples()
    assert_reached(seen, {"parsed": 50, "valid, parsed back": 50, "refused": 150})  # of 300


def test_property_garbage_files_parse_or_raise_input_error():
    """Random bytes or a valid marker file (UTF-8, with or without a byte-order mark): a valid one
    whose suffix does not name another format reads as its pairs."""
    seen = Counter()

    @settings(derandomize=True, deadline=None, max_examples=80)
    @given(
        case=st.one_of(st.binary(max_size=200).map(lambda b: (b, None, None)), garbage_or_marker_text()),
        bom=st.booleans(),
        suffix=st.sampled_from([".txt", ".cons", ".yml", ".json"]),
    )
    def examples(case, bom, suffix):
        data, A, family = case
        if isinstance(data, str):
            data = ("\ufeff" if bom else "").encode() + data.encode("utf-8", "surrogatepass")
        named = {".yml": "yaml", ".json": "json"}.get(suffix)
        valid = A is not None and named in (None, family)
        with tempfile.TemporaryDirectory() as d:
            p = Path(d) / f"m{suffix}"
            p.write_bytes(data)
            try:
                B = read_markers(p)
            except InputError as exc:
                seen["refused"] += 1
                assert not valid, f"a valid {family} marker file {suffix} refused: {exc}"
            else:
                seen["parsed"] += 1
                check_array(B)
                if valid:
                    seen["valid, parsed back"] += 1
                    np.testing.assert_array_equal(B, A)

    examples()
    assert_reached(seen, {"parsed": 20, "valid, parsed back": 20, "refused": 30})  # of 80
