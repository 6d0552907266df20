"""Marker files: pairs (source vertex, target vertex) that anchor the correspondence.

Deformation transfer needs a few user-picked marker pairs that tie a vertex of the source mesh to
the vertex of the target mesh it corresponds to. Such files are found in the wild in several
formats; :func:`read_markers` reads all of these and returns the same ``(l, 2)`` int64 array,
0-based:

* text, one pair per line, the two fields separated by whitespace, ``,``, ``:`` or ``;`` (detected
  per line), for example ``750 3386``, ``750, 3386`` or ``750:3386``. ``#`` starts a comment that
  runs to the end of the line; blank lines are ignored. The first non-comment line may hold a
  single integer, the number of pairs that follow (the ``.cons`` and ``.corr`` files); it must then
  be right.
* YAML (``.yml`` / ``.yaml``): a mapping whose key ``markers`` holds a list of ``"source:target"``
  strings or ``[source, target]`` lists; the other keys are ignored.
* JSON (``.json``): ``{"markers": [...]}`` or a plain list, with the same kinds of items.

:func:`write_markers` writes one canonical format only, a text file::

    # deftransfer markers v1: source_vertex target_vertex (0-based)
    # (optional comment lines)
    750 3386
    524 3737  # confidence 0.873

A pair may carry a **confidence** in ``[0, 1]`` in its trailing comment, ``# confidence c`` (an
automatic proposer's belief that the pair is right; pairs picked by hand have none).
:func:`read_markers` ignores it like any comment; :func:`read_marker_confidences` reads it.

Every refusal is an :class:`~deftransfer._checks.InputError` whose message starts with the file's
name, then ``line N:`` when the problem sits on one line, then the reason.

A vertex may appear in at most one pair: a source vertex paired with two different target
vertices (or the reverse) is refused, and so is **a pair that is repeated exactly**. A repeated
marker is harmless-looking but silently doubles that marker's weight in the fit, which is almost
always a copy-and-paste accident, so it is refused rather than dropped.
"""

from __future__ import annotations

import json
import operator
import os
import re
from pathlib import Path

import numpy as np
import yaml

from ._checks import InputError, whole_numbers
from .io._atomic import atomic_write
from .io._input import MAX_MARKER_BYTES, json_loads_bounded, read_regular, yaml_load_no_aliases

__all__ = [
    "CANONICAL_HEADER",
    "parse_markers",
    "read_markers",
    "read_marker_confidences",
    "validate_markers",
    "write_markers",
]

#: First line of a file written by :func:`write_markers`.
CANONICAL_HEADER = "# deftransfer markers v1: source_vertex target_vertex (0-based)"

_FORMAT_ALIASES = {
    "text": "text",
    "txt": "text",
    "cons": "text",
    "corr": "text",
    "csv": "text",
    "yaml": "yaml",
    "yml": "yaml",
    "json": "json",
}
_INT = re.compile(r"[+-]?[0-9]+")
_HEADER = re.compile(r"#\s*deftransfer\s+markers\s+v(\d+)\b", re.IGNORECASE)
_YAML_KEY = re.compile(r"""["']?markers["']?\s*:(\s|$)""")
_SEPARATORS = ",:;"
_CONFIDENCE = re.compile(r"#\s*confidence\b\s*[:=]?\s*(.*)$", re.IGNORECASE)
_INT64_MAX = int(np.iinfo(np.int64).max)
_EXPECTED_DOC = (
    "a mapping with a 'markers' key (or a plain list) holding \"source:target\" strings "
    "or [source, target] pairs"
)


class _Loc:
    """Where a pair came from: ``label`` starts a message, ``phrase`` names it inside a sentence."""

    __slots__ = ("label", "phrase")

    def __init__(self, label: str, phrase: str):
        self.label = label
        self.phrase = phrase


def _line_loc(n: int) -> _Loc:
    return _Loc(f"line {n}", f"on line {n}")


def _short(obj, limit: int = 60) -> str:
    r = repr(obj)
    return r if len(r) <= limit else r[: limit - 3] + "..."


def _describe(obj) -> str:
    """Name what a YAML/JSON value is, for 'expected X, got Y' messages."""
    if obj is None:
        return "nothing (null)"
    if isinstance(obj, bool):
        return f"the boolean {obj}"
    if isinstance(obj, (int, float)):
        return f"the number {_short(obj)}"
    if isinstance(obj, str):
        return f"the string {_short(obj)}"
    if isinstance(obj, (list, tuple)):
        return f"a list of {len(obj)} items"
    if isinstance(obj, dict):
        keys = ", ".join(_short(k, 30) for k in list(obj)[:8])
        return f"a mapping with keys {keys}" if obj else "an empty mapping"
    return f"a {type(obj).__name__}"


class _Pairs:
    """Collects pairs one at a time and refuses the first bad one, with its location."""

    def __init__(self, name, *, one_based=False, n_source=None, n_target=None):
        self.name = name
        self.one_based = one_based
        self.n = {"source": _count_arg(n_source, "n_source"), "target": _count_arg(n_target, "n_target")}
        self.rows: list[tuple[int, int]] = []
        self.seen = {"source": {}, "target": {}}

    def error(self, loc: _Loc | None, reason: str) -> InputError:
        return InputError(f"{self.name}: {loc.label}: {reason}" if loc else f"{self.name}: {reason}")

    def add(self, s_raw: int, t_raw: int, loc: _Loc) -> None:
        off = 1 if self.one_based else 0
        for role, v in (("source", s_raw), ("target", t_raw)):
            if v < 0:
                raise self.error(loc, f"{role} vertex {v} is negative: vertex indices cannot be negative")
            if off and v == 0:
                raise self.error(
                    loc, f"index 0 {loc.phrase} but --one-based was given (1-based indices start at 1)"
                )
            n = self.n[role]
            if n is not None and v - off >= n:
                valid = f"valid 1..{n} with --one-based" if off else f"valid 0..{n - 1}"
                raise self.error(
                    loc, f"{role} vertex {v} is out of range: the {role} has {n} vertices ({valid})"
                )
            if v - off > _INT64_MAX:
                raise self.error(loc, f"{role} vertex {v} is too large to be a vertex index")
        s, t = s_raw - off, t_raw - off
        prev = self.seen["source"].get(s)
        if prev is not None:
            p_t, p_t_raw, p_loc = prev
            if p_t == t:
                raise self.error(
                    loc,
                    f"the pair ({s_raw}, {t_raw}) is repeated: it is already {p_loc.phrase}; "
                    "a repeated marker would silently count twice, remove one",
                )
            raise self.error(
                loc,
                f"source vertex {s_raw} is paired with {p_t_raw} {p_loc.phrase} and with {t_raw} "
                f"{loc.phrase}; a vertex can have only one partner",
            )
        prev = self.seen["target"].get(t)
        if prev is not None:
            _, p_s_raw, p_loc = prev
            raise self.error(
                loc,
                f"target vertex {t_raw} is paired with {p_s_raw} {p_loc.phrase} and with {s_raw} "
                f"{loc.phrase}; a vertex can have only one partner",
            )
        self.seen["source"][s] = (t, t_raw, loc)
        self.seen["target"][t] = (s, s_raw, loc)
        self.rows.append((s, t))

    def array(self) -> np.ndarray:
        return np.ascontiguousarray(np.array(self.rows, dtype=np.int64).reshape(-1, 2))


def _count_arg(n, what: str) -> int | None:
    if n is None:
        return None
    try:
        n = operator.index(n)
    except TypeError:
        raise InputError(f"{what} should be an integer vertex count, got {_short(n)}") from None
    if n < 1:
        raise InputError(f"{what} should be a positive vertex count, got {n}")
    return n


def _split_fields(s: str) -> list[str]:
    """Split one pair ``s`` (stripped, non-empty) into fields; raise ValueError with the reason."""
    seps = [c for c in _SEPARATORS if c in s]
    if len(seps) > 1:
        raise ValueError(
            f"{_short(s)} mixes the separators {' and '.join(repr(c) for c in seps)}; "
            "use one of whitespace, ',', ':' or ';'"
        )
    if seps:
        fields = [f.strip() for f in s.split(seps[0])]
        if any(len(f.split()) > 1 for f in fields):
            n = sum(max(1, len(f.split())) for f in fields)
            raise ValueError(f"expected two fields (source, target), got {n}: {_short(s)}")
    else:
        fields = s.split()
    return fields


def _pair_fields(s: str) -> tuple[int, int]:
    """Parse ``"s t"`` / ``"s,t"`` / ``"s:t"`` / ``"s;t"`` into two ints; raise ValueError."""
    fields = _split_fields(s)
    if len(fields) != 2:
        raise ValueError(f"expected two fields (source, target), got {len(fields)}: {_short(s)}")
    return _int_field(fields[0], "source"), _int_field(fields[1], "target")


def _int_field(f: str, role: str) -> int:
    if not f:
        raise ValueError(f"the {role} field is empty")
    if not _INT.fullmatch(f):
        raise ValueError(f"{role} vertex {_short(f)} is not an integer vertex index")
    return int(f)


def _strip_comment(line: str) -> str:
    i = line.find("#")
    return (line if i < 0 else line[:i]).strip()


def _split_lines(text: str) -> list[str]:
    if text.startswith("\ufeff"):
        text = text[1:]
    return text.replace("\r\n", "\n").replace("\r", "\n").split("\n")


def _sniff(text: str) -> str:
    """Guess the format of ``text``: 'json', 'yaml' or (the default) 'text'."""
    lines = _split_lines(text)
    if "".join(lines).lstrip()[:1] in ("[", "{"):
        return "json"
    first = True
    for line in lines:
        if _YAML_KEY.match(line):
            return "yaml"
        content = _strip_comment(line)
        if first and content:
            first = False
            if content == "---" or content == "-" or content.startswith(("- ", "-\t")):
                return "yaml"
    return "text"


def _line_confidence(line: str, error) -> float:
    """The confidence of a pair line's trailing ``# confidence c`` comment, NaN without one."""
    i = line.find("#")
    m = _CONFIDENCE.match(line[i:].strip()) if i >= 0 else None
    if m is None:
        return float("nan")
    raw = m.group(1).strip()
    try:
        c = float(raw)
    except ValueError:
        raise error(f"the confidence {_short(raw)} is not a number") from None
    if not 0.0 <= c <= 1.0:  # also refuses nan
        raise error(f"the confidence {raw} is outside [0, 1]")
    return c


def _parse_text(text: str, pairs: _Pairs, confidences: list[float] | None = None) -> np.ndarray:
    """Pairs of a text marker file; with a list ``confidences``, append each pair's confidence to it."""
    name = pairs.name
    count = count_line = None
    seen_content = False
    lines = _split_lines(text)
    m = _HEADER.match(lines[0].strip()) if lines else None
    if m:
        if int(m.group(1)) != 1:
            raise pairs.error(
                _line_loc(1),
                f"the file is in deftransfer markers format v{m.group(1)}; this version reads v1 only",
            )
        if pairs.one_based:
            raise pairs.error(
                _line_loc(1), "the header says the indices are 0-based but --one-based was given"
            )
    for i, line in enumerate(lines, start=1):
        content = _strip_comment(line)
        if not content:
            continue
        loc = _line_loc(i)
        if not seen_content:
            seen_content = True
            if _INT.fullmatch(content):
                count, count_line = int(content), i
                if count < 0:
                    raise pairs.error(loc, f"the pair count {count} is negative")
                continue
        try:
            s, t = _pair_fields(content)
        except ValueError as exc:
            raise pairs.error(loc, str(exc)) from None
        pairs.add(s, t, loc)
        if confidences is not None:
            confidences.append(_line_confidence(line, lambda reason, loc=loc: pairs.error(loc, reason)))
    n = len(pairs.rows)
    if count is not None and count != n:
        hint = (
            "were pairs added without updating the count?"
            if n > count
            else "is the file truncated, or the count wrong?"
        )
        raise InputError(f"{name}: header on line {count_line} says {count} pairs but {n} follow ({hint})")
    if n == 0:
        if not seen_content:
            why = "the input is empty" if not text.strip() else "only comments and blank lines"
        else:
            why = "the count line says 0"
        raise InputError(f"{name}: no marker pairs found ({why})")
    return pairs.array()


def _structured_int(v, role: str) -> int:
    if isinstance(v, bool) or not isinstance(v, (int, str)):
        raise ValueError(f"{role} vertex {_short(v)} is not an integer vertex index")
    if isinstance(v, str):
        return _int_field(v.strip(), role)
    return v


def _parse_structured(doc, pairs: _Pairs, fmt: str) -> np.ndarray:
    name = pairs.name
    what = "YAML" if fmt == "yaml" else "JSON"
    if isinstance(doc, dict):
        if "markers" not in doc:
            raise InputError(f"{name}: expected {what} holding {_EXPECTED_DOC}; got {_describe(doc)}")
        items, key = doc["markers"], "markers"
        if items is None:
            raise InputError(f"{name}: no marker pairs found ('markers' is empty)")
        if not isinstance(items, list):
            raise InputError(
                f"{name}: 'markers' should be a list of \"source:target\" strings or [source, target] "
                f"pairs; got {_describe(items)}"
            )
    elif isinstance(doc, list):
        items, key = doc, None
    else:
        raise InputError(f"{name}: expected {what} holding {_EXPECTED_DOC}; got {_describe(doc)}")
    if not items:
        what_list = "'markers' is an empty list" if key else "the list is empty"
        raise InputError(f"{name}: no marker pairs found ({what_list})")
    for k, item in enumerate(items):
        label = f"{key}[{k}]" if key else f"item [{k}]"
        loc = _Loc(label, f"at {label}")
        try:
            if isinstance(item, str):
                if not item.strip():
                    raise ValueError("the item is an empty string")
                s, t = _pair_fields(item.strip())
            elif isinstance(item, (list, tuple)) and len(item) == 2:
                s, t = _structured_int(item[0], "source"), _structured_int(item[1], "target")
            else:
                hint = ""
                if fmt == "yaml" and isinstance(item, int) and not isinstance(item, bool):
                    hint = (
                        ' (YAML 1.1 reads an unquoted a:b with b < 60 as a base-60 number: quote it, "a:b")'
                    )
                raise ValueError(
                    f'expected a "source:target" string or a [source, target] pair, got {_describe(item)}'
                    + hint
                )
        except ValueError as exc:
            raise pairs.error(loc, str(exc)) from None
        pairs.add(s, t, loc)
    return pairs.array()


def _load_yaml(text: str, name: str):
    try:
        return yaml_load_no_aliases(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None) or getattr(exc, "context_mark", None)
        where = f"line {mark.line + 1}: " if mark is not None else ""
        problem = getattr(exc, "problem", None) or str(exc).splitlines()[0]
        raise InputError(f"{name}: {where}not valid YAML: {problem}") from None
    except Exception as exc:  # the YAML constructors can raise ValueError, RecursionError, ...
        raise InputError(f"{name}: not valid YAML: {type(exc).__name__}: {exc}") from None


def _load_json(text: str, name: str):
    try:
        return json_loads_bounded(text, name)
    except InputError:
        raise
    except json.JSONDecodeError as exc:
        raise InputError(f"{name}: line {exc.lineno}: not valid JSON: {exc.msg}") from None
    except (ValueError, RecursionError) as exc:
        raise InputError(f"{name}: not valid JSON: {exc}") from None


def parse_markers(
    text: str,
    *,
    source_name: str = "<string>",
    fmt: str | None = None,
    one_based: bool = False,
    n_source: int | None = None,
    n_target: int | None = None,
) -> np.ndarray:
    """Parse marker pairs from a string.

    Parameters
    ----------
    text : str
        The content of a marker file, in any of the formats of :func:`read_markers`.
    source_name : str
        Name of the input, used at the start of every error message.
    fmt : {"text", "yaml", "json"}, optional
        The format (aliases: ``"txt"``, ``"cons"``, ``"corr"``, ``"csv"``, ``"yml"``). By default it is
        guessed from the content: JSON if it starts with ``[`` or ``{``, YAML if a line starts with
        ``markers:`` or the first line is a YAML list item or ``---``, else text.
    one_based : bool
        The file's indices start at 1; subtract 1 (and refuse index 0).
    n_source, n_target : int, optional
        Vertex counts of the source and target meshes; indices must be below them.

    Returns
    -------
    numpy.ndarray
        (l, 2) int64 C-contiguous array of (source vertex, target vertex), 0-based, in file order.

    Raises
    ------
    InputError
        If the content does not parse, holds no pair, a count line disagrees with the pairs, an index
        is not a non-negative integer or is out of range, or a vertex appears in two pairs.

    Examples
    --------
    >>> parse_markers("2\\n750, 3386\\n524, 3737\\n").tolist()
    [[750, 3386], [524, 3737]]
    >>> parse_markers('markers:\\n  - "1:2"\\n', one_based=True).tolist()
    [[0, 1]]
    """
    if not isinstance(text, str):
        raise InputError(f"{source_name}: expected the marker text as a str, got {type(text).__name__}")
    if fmt is None:
        kind = _sniff(text)
    else:
        kind = _FORMAT_ALIASES.get(str(fmt).lower().lstrip("."))
        if kind is None:
            raise InputError(
                f"{source_name}: unknown marker format {fmt!r}; expected one of {sorted(_FORMAT_ALIASES)}"
            )
    pairs = _Pairs(source_name, one_based=one_based, n_source=n_source, n_target=n_target)
    if kind == "text":
        return _parse_text(text, pairs)
    if text.startswith("\ufeff"):
        text = text[1:]
    if not text.strip():
        raise InputError(f"{source_name}: no marker pairs found (the input is empty)")
    load = _load_yaml if kind == "yaml" else _load_json
    return _parse_structured(load(text, source_name), pairs, kind)


def read_markers(
    path: str | os.PathLike,
    *,
    one_based: bool = False,
    n_source: int | None = None,
    n_target: int | None = None,
    fmt: str | None = None,
) -> np.ndarray:
    """Read a marker file: pairs (source vertex, target vertex).

    Parameters
    ----------
    path : str or os.PathLike
        The file. ``.yml`` / ``.yaml`` is read as YAML, ``.json`` as JSON; anything else (``.cons``,
        ``.corr``, ``.txt``, ...) is sniffed: JSON or YAML if the content looks like it, else text with
        the separator (whitespace, ``,``, ``:`` or ``;``) detected on each line.
    one_based : bool
        The file's indices start at 1; subtract 1 (and refuse index 0).
    n_source, n_target : int, optional
        Vertex counts of the source and target meshes; indices must be below them.
    fmt : {"text", "yaml", "json"}, optional
        Force the format instead of choosing it from the extension.

    Returns
    -------
    numpy.ndarray
        (l, 2) int64 C-contiguous array of (source vertex, target vertex), 0-based, in file order.

    Raises
    ------
    InputError
        If the file cannot be read (``"cannot read marker file PATH: reason"``), or for any reason
        listed in :func:`parse_markers`. The message starts with the path, then ``line N:`` when the
        problem is on one line.
    """
    text = _read_text(path)
    if fmt is None:
        fmt = _suffix_format(path)
    return parse_markers(
        text, source_name=str(path), fmt=fmt, one_based=one_based, n_source=n_source, n_target=n_target
    )


def _read_text(path: str | os.PathLike) -> str:
    """The text of a marker file; InputError if it cannot be read or is not UTF-8 text."""
    try:
        data = read_regular(path, f"cannot read marker file {path}", max_bytes=MAX_MARKER_BYTES)
    except OSError as exc:
        raise InputError(f"cannot read marker file {path}: {exc.strerror or exc}") from exc
    if b"\x00" in data:
        raise InputError(f"cannot read marker file {path}: it is a binary file, not text")
    try:
        return data.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise InputError(
            f"cannot read marker file {path}: not UTF-8 text (byte {data[exc.start]:#04x} at offset "
            f"{exc.start})"
        ) from None


def _suffix_format(path: str | os.PathLike) -> str | None:
    return {".yml": "yaml", ".yaml": "yaml", ".json": "json"}.get(Path(path).suffix.lower())


def read_marker_confidences(path: str | os.PathLike) -> np.ndarray | None:
    """The confidences of a marker file's pairs, from their trailing ``# confidence c`` comments.

    Parameters
    ----------
    path : str or os.PathLike
        A marker file (see :func:`read_markers`).

    Returns
    -------
    (l,) float64 or None
        One entry per pair of :func:`read_markers`, in the same order: the pair's confidence in
        ``[0, 1]``, NaN for a pair without one. None if no pair has a confidence (and for YAML and
        JSON files, which carry none).

    Raises
    ------
    InputError
        For any reason :func:`read_markers` refuses the file, or if a ``# confidence`` comment does not
        hold a number in ``[0, 1]`` (``"PATH: line N: the confidence 1.7 is outside [0, 1]"``).

    Examples
    --------
    >>> import tempfile, pathlib
    >>> p = pathlib.Path(tempfile.mkdtemp()) / "proposed.txt"
    >>> write_markers(p, [[12, 345], [7, 8]], confidences=[0.873, float("nan")])
    >>> print(p.read_text().splitlines()[1])
    12 345  # confidence 0.873
    >>> read_marker_confidences(p).tolist()
    [0.873, nan]
    """
    text = _read_text(path)
    kind = _FORMAT_ALIASES.get(_suffix_format(path) or "") or _sniff(text)
    if kind != "text":
        return None
    c: list[float] = []
    _parse_text(text, _Pairs(str(path)), c)
    C = np.array(c, dtype=np.float64)
    return None if np.isnan(C).all() else C


def validate_markers(
    markers, n_source: int | None, n_target: int | None, name: str = "markers"
) -> np.ndarray:
    """Check a marker array given from Python; return it as (l, 2) int64 C-contiguous.

    Parameters
    ----------
    markers : array_like (l, 2)
        Pairs (source vertex, target vertex), 0-based. Floats are accepted when they are whole numbers.
    n_source, n_target : int or None
        Vertex counts of the source and target meshes (``None``: skip that range check).
    name : str
        The argument's name, used at the start of the message.

    Returns
    -------
    numpy.ndarray
        The markers as a new (l, 2) int64 C-contiguous array.

    Raises
    ------
    InputError
        If the shape is not (l, 2), there are no markers, an entry is not an integer, an index is
        negative or out of range (``"markers: marker 12: target vertex 30001 is out of range: the
        target has 21887 vertices (valid 0..21886)"``, worded as for a line of a marker file), or a
        vertex appears in two markers (or a marker is repeated).
    """
    try:
        A = np.asarray(markers)
    except (TypeError, ValueError) as exc:
        raise InputError(f"{name} should be an (l, 2) array of vertex indices: {exc}") from None
    if A.ndim != 2 or A.shape[1] != 2:
        raise InputError(f"{name} should have shape (l, 2) (source vertex, target vertex), got {A.shape}")
    if A.shape[0] == 0:
        raise InputError(f"{name} is empty: no markers")
    if np.issubdtype(A.dtype, np.integer):
        if A.dtype == np.uint64 and int(A.max()) > _INT64_MAX:
            r = int(np.argmax((A > _INT64_MAX).any(axis=1)))
            raise InputError(f"{name}: marker {r} holds an index too large to be a vertex index")
    elif np.issubdtype(A.dtype, np.floating):
        ok = whole_numbers(A) & (np.abs(A) < 2.0**63)
        if not ok.all():
            r = int(np.argmax(~ok.all(axis=1)))
            raise InputError(f"{name}: marker {r} is {A[r].tolist()}: vertex indices should be integers")
    else:
        raise InputError(f"{name} should hold integer vertex indices, got dtype {A.dtype}")
    A = np.array(A, dtype=np.int64, order="C")  # always a copy
    pairs = _Pairs(name, n_source=n_source, n_target=n_target)
    for r, (s, t) in enumerate(A.tolist()):
        pairs.add(s, t, _Loc(f"marker {r}", f"in marker {r}"))
    return A


def _canonical_text(markers: np.ndarray, confidences: np.ndarray | None, comment: str | None) -> str:
    lines = [CANONICAL_HEADER]
    if comment is not None:
        for c in str(comment).replace("\r\n", "\n").replace("\r", "\n").split("\n"):
            lines.append(f"# {c}".rstrip())
    if confidences is None:
        confidences = np.full(len(markers), np.nan)
    for (s, t), c in zip(markers.tolist(), confidences.tolist()):
        # repr of a float is the shortest text that reads back to the same float
        lines.append(f"{s} {t}" if np.isnan(c) else f"{s} {t}  # confidence {c!r}")
    return "\n".join(lines) + "\n"


def check_confidences(confidences, n: int) -> np.ndarray | None:
    if confidences is None:
        return None
    try:
        C = np.array(confidences, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InputError(f"confidences should be {n} numbers in [0, 1]: {exc}") from None
    if C.shape != (n,):
        raise InputError(f"confidences should have shape ({n},), one per marker, got {C.shape}")
    bad = ~np.isnan(C) & ~((C >= 0.0) & (C <= 1.0))
    if bad.any():
        r = int(np.argmax(bad))
        raise InputError(f"confidences: marker {r} has confidence {C[r]}, outside [0, 1]")
    return C


def write_markers(path: str | os.PathLike, markers, confidences=None, comment: str | None = None) -> None:
    """Write markers in the canonical format, atomically.

    The file is text: the header line ``# deftransfer markers v1: source_vertex target_vertex
    (0-based)``, then ``comment`` as ``#`` lines (one per line of ``comment``), then ``s t`` per
    pair, followed by ``  # confidence c`` where the pair has a confidence. :func:`read_markers`
    reads it back to the identical array, :func:`read_marker_confidences` to the identical
    confidences.

    Written through :func:`deftransfer.io.atomic_write`: ``path`` holds either the old or the new
    content, never a partial file.

    Parameters
    ----------
    path : str or os.PathLike
        Where to write.
    markers : array_like (l, 2)
        Pairs (source vertex, target vertex), 0-based; checked with :func:`validate_markers`
        (without range checks).
    confidences : (l,) float, optional
        A confidence in ``[0, 1]`` per pair; NaN for a pair without one.
    comment : str, optional
        Free text written as comment lines after the header.

    Raises
    ------
    InputError
        If ``markers`` is not a valid marker set, a confidence is not a number in ``[0, 1]`` (or NaN),
        ``comment`` cannot be encoded as UTF-8, or the file cannot be written (``"cannot write marker
        file PATH: reason"``).
    """
    A = validate_markers(markers, None, None)
    text = _canonical_text(A, check_confidences(confidences, A.shape[0]), comment)
    try:
        data = text.encode("utf-8")
    except UnicodeEncodeError as exc:
        raise InputError(f"the marker file comment is not valid text: {exc}") from None
    try:
        with atomic_write(path, "wb") as f:
            f.write(data)
    except OSError as exc:
        raise InputError(f"cannot write marker file {path}: {exc.strerror or exc}") from exc
    except InputError as exc:  # the folder checks of atomic_write: "cannot write PATH: reason"
        reason = str(exc).removeprefix(f"cannot write {os.fspath(path)}: ")
        raise InputError(f"cannot write marker file {path}: {reason}") from None
