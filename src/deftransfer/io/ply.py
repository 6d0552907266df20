"""Stanford PLY: ASCII and binary (little- and big-endian) read, binary little-endian written."""

from __future__ import annotations

import dataclasses
import re
import struct
from typing import Any

import numpy as np

from .._checks import InputError, whole_numbers
from ._atomic import atomic_write
from ._faces import _assemble_faces, _check_finite, _integral
from ._text import _is_float, _numbers, _ragged_take, _snippet, _Text, _tokens_per_line

_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}  # fmt: skip


@dataclasses.dataclass
class _PlyElement:
    name: str
    count: int
    line: int
    props: list[tuple[str, str, str | None]] = dataclasses.field(
        default_factory=list
    )  # name, type, list item

    @property
    def has_list(self) -> bool:
        return any(p[2] is not None for p in self.props)


def _ply_header(data: bytes, prefix: str) -> tuple[str, list[_PlyElement], int, int]:
    """Parse the header: (format, elements, offset of the body, number of header lines)."""
    if not re.match(rb"ply\r?\n", data):
        raise InputError(f"{prefix}: not a PLY file (it does not start with a 'ply' line)")
    m = re.search(rb"(?m)^end_header[ \t]*\r?\n", data)
    if m is None:
        m = re.search(rb"(?m)^end_header[ \t]*\r?$", data)
        if m is None:
            raise InputError(f"{prefix}: the PLY header has no 'end_header' line (truncated or corrupt file)")
    lines = data[: m.start()].decode("latin-1").splitlines()
    fmt = None
    elements: list[_PlyElement] = []
    for no, raw in enumerate(lines[1:], start=2):
        t = raw.split()
        if not t or t[0] in ("comment", "obj_info"):
            continue
        if t[0] == "format":
            if len(t) != 3 or t[1] not in ("ascii", "binary_little_endian", "binary_big_endian"):
                raise InputError(f"{prefix}: line {no}: unknown PLY format {raw.strip()!r}")
            fmt = t[1]
        elif t[0] == "element":
            if len(t) != 3 or not re.fullmatch(r"[0-9]{1,18}", t[2]):
                raise InputError(f"{prefix}: line {no}: malformed element line {raw.strip()[:50]!r}")
            again = next((e for e in elements if e.name == t[1]), None)
            if again is not None:
                raise InputError(
                    f"{prefix}: line {no}: a second 'element {t[1]}' (the first is on line {again.line})"
                )
            elements.append(_PlyElement(t[1], int(t[2]), no))
        elif t[0] == "property":
            if not elements:
                raise InputError(f"{prefix}: line {no}: property before any element")
            if len(t) == 5 and t[1] == "list" and _PLY_TYPES.get(t[2], "f")[0] in "iu" and t[3] in _PLY_TYPES:
                elements[-1].props.append((t[4], _PLY_TYPES[t[2]], _PLY_TYPES[t[3]]))
            elif len(t) == 3 and t[1] in _PLY_TYPES:
                elements[-1].props.append((t[2], _PLY_TYPES[t[1]], None))
            else:
                raise InputError(f"{prefix}: line {no}: malformed property line {raw.strip()[:50]!r}")
        else:
            raise InputError(f"{prefix}: line {no}: unexpected {raw.strip()[:50]!r} in the PLY header")
    if fmt is None:
        raise InputError(f"{prefix}: the PLY header has no 'format' line")
    return fmt, elements, m.end(), len(lines) + 1


def _ply_need(data: bytes, pos: int, nbytes: int, el: _PlyElement, prefix: str) -> None:
    """Refuse a binary PLY that ends before ``nbytes`` more bytes at ``pos``."""
    if pos + nbytes > len(data):
        raise InputError(
            f"{prefix}: the file is truncated: it ends inside the {el.count} '{el.name}' elements "
            "the header announces"
        )


def _ply_binary_element(
    data: bytes, pos: int, el: _PlyElement, end: str, prefix: str
) -> tuple[dict[str, Any], int]:
    """Read one element of a binary PLY; scalars as arrays, lists as (counts, flat values)."""
    if el.count == 0:
        return {p[0]: (np.zeros(0, np.int64), np.zeros(0)) if p[2] else np.zeros(0) for p in el.props}, pos
    _ply_need(data, pos, el.count * sum(np.dtype(p[1]).itemsize for p in el.props), el, prefix)  # smallest
    if not el.has_list:
        dt = np.dtype([(f"p{i}", end + p[1]) for i, p in enumerate(el.props)])
        _ply_need(data, pos, el.count * dt.itemsize, el, prefix)
        arr = np.frombuffer(data, dt, el.count, pos)
        return {p[0]: arr[f"p{i}"] for i, p in enumerate(el.props)}, pos + el.count * dt.itemsize
    lists = [i for i, p in enumerate(el.props) if p[2] is not None]
    if len(lists) == 1:
        got = _ply_binary_uniform(data, pos, el, end, lists[0], prefix)
        if got is not None:
            return got
    return _ply_binary_records(data, pos, el, end, prefix)


def _ply_binary_uniform(
    data: bytes, pos: int, el: _PlyElement, end: str, li: int, prefix: str
) -> tuple[dict[str, Any], int] | None:
    """The fast path of one list property (``li``) whose records all have the first record's list
    length, read as one structured array; None when they do not (or would not fit)."""
    pre = sum(np.dtype(p[1]).itemsize for p in el.props[:li])
    _ply_need(data, pos, pre + np.dtype(el.props[li][1]).itemsize, el, prefix)
    k0 = max(int(np.frombuffer(data, end + el.props[li][1], 1, pos + pre)[0]), 0)
    record = sum(np.dtype(p[1]).itemsize for p in el.props) + k0 * np.dtype(el.props[li][2]).itemsize
    if pos + el.count * record > len(data):
        k0 = 0  # no room for every record to be this long: the general case reports where it ends
    fields = []
    for i, p in enumerate(el.props):
        fields.append((f"p{i}", end + p[1]))
        if i == li:
            fields.append(("items", end + p[2], (k0,)))
    dt = np.dtype(fields)
    if pos + el.count * dt.itemsize > len(data):
        return None
    arr = np.frombuffer(data, dt, el.count, pos)
    if not (arr[f"p{li}"] == k0).all():
        return None
    out: dict[str, Any] = {}
    for i, p in enumerate(el.props):
        out[p[0]] = (np.full(el.count, k0, np.int64), arr["items"].reshape(-1)) if i == li else arr[f"p{i}"]
    return out, pos + el.count * dt.itemsize


def _ply_binary_records(
    data: bytes, pos: int, el: _PlyElement, end: str, prefix: str
) -> tuple[dict[str, Any], int]:
    """The general case of a binary element with lists (mixed list lengths): one record at a time."""
    cols: list[list] = [[] for _ in el.props]
    for _ in range(el.count):
        for i, (_, typ, item) in enumerate(el.props):
            size = np.dtype(typ).itemsize
            _ply_need(data, pos, size, el, prefix)
            (v,) = struct.unpack_from(end + np.dtype(typ).char, data, pos)
            pos += size
            if item is None:
                cols[i].append(v)
                continue
            if v < 0:
                raise InputError(
                    f"{prefix}: '{el.name}' element {len(cols[i])} has a list of {v} items "
                    "(a count cannot be negative)"
                )
            isize = np.dtype(item).itemsize
            _ply_need(data, pos, v * isize, el, prefix)
            cols[i].append(np.frombuffer(data, end + item, v, pos))
            pos += v * isize
    out: dict[str, Any] = {}
    for i, p in enumerate(el.props):
        if p[2] is None:
            out[p[0]] = np.asarray(cols[i])
        else:
            cnt = np.array([len(c) for c in cols[i]], np.int64)
            out[p[0]] = (cnt, np.concatenate(cols[i]) if cols[i] else np.zeros(0))
    return out, pos


def _ply_ascii_element(
    T: _Text, body: np.ndarray, at: int, el: _PlyElement, prefix: str
) -> tuple[dict[str, Any], np.ndarray, int]:
    """Read one element of an ASCII PLY from the non-empty body lines ``body[at:]``."""
    lines = body[at : at + el.count]
    if lines.size < el.count:
        raise InputError(
            f"{prefix}: the file is truncated: it ends after {lines.size} of the {el.count} "
            f"'{el.name}' elements the header announces"
        )
    blk = T.block(lines, 0)
    _, counts = _tokens_per_line(blk, lines.size)
    vals = _numbers(blk, np.float64, int(counts.sum()))
    if vals is None:
        raise T.bad_token(lines, _is_float, "a number") or InputError(
            f"{prefix}: could not parse the '{el.name}' elements"
        )
    n_props = len(el.props)
    lists = [i for i, p in enumerate(el.props) if p[2] is not None]
    if not lists:
        bad = counts != n_props
        if bad.any():
            i = int(np.argmax(bad))
            raise T.fail(lines[i], f"a '{el.name}' element has {n_props} values, found {int(counts[i])}")
        arr = vals.reshape(-1, n_props)
        return {p[0]: arr[:, i] for i, p in enumerate(el.props)}, lines, at + el.count
    if len(lists) == 1:
        return _ply_ascii_one_list(T, lines, el, vals, counts, lists[0]), lines, at + el.count
    return _ply_ascii_records(T, lines, el), lines, at + el.count


def _ply_ascii_one_list(
    T: _Text, lines: np.ndarray, el: _PlyElement, vals: np.ndarray, counts: np.ndarray, li: int
) -> dict[str, Any]:
    """An ASCII element with one list property (``li``), all records at once."""
    n_props = len(el.props)
    off = np.cumsum(counts) - counts
    k = vals[np.minimum(off + li, max(vals.size - 1, 0))]
    whole = whole_numbers(k)
    expected = n_props + np.where((k >= 0) & whole, k, 0)
    bad = (counts <= li) | (k < 0) | ~whole | (counts != expected)
    if bad.any():
        i = int(np.argmax(bad))
        raise T.fail(lines[i], f"malformed '{el.name}' element {_snippet(T.line(lines[i]))!r}")
    k = k.astype(np.int64)
    out: dict[str, Any] = {}
    for i, p in enumerate(el.props):
        if i < li:
            out[p[0]] = vals[off + i]
        elif i == li:
            out[p[0]] = (k, _ragged_take(vals, off + li + 1, k))
        else:
            out[p[0]] = vals[off + k + i]
    return out


def _ply_ascii_records(T: _Text, lines: np.ndarray, el: _PlyElement) -> dict[str, Any]:
    """An ASCII element with several lists per record: one line at a time."""
    cols: list[list] = [[] for _ in el.props]
    for line, chunk in zip(lines.tolist(), T.chunks(lines, 0), strict=True):
        v = [float(t) for t in chunk.split()]
        j = 0
        for i, p in enumerate(el.props):
            if j >= len(v):
                raise T.fail(line, f"malformed '{el.name}' element")
            if p[2] is None:
                cols[i].append(v[j])
                j += 1
            else:
                if not (0 <= v[j] <= len(v) and v[j] == int(v[j])):
                    raise T.fail(line, f"malformed '{el.name}' element (list count {v[j]:g})")
                n = int(v[j])
                cols[i].append(v[j + 1 : j + 1 + n])
                j += 1 + n
        if j != len(v):
            raise T.fail(line, f"malformed '{el.name}' element")
    out: dict[str, Any] = {}
    for i, p in enumerate(el.props):
        if p[2] is None:
            out[p[0]] = np.asarray(cols[i])
        else:
            out[p[0]] = (
                np.array([len(c) for c in cols[i]], np.int64),
                np.array([x for c in cols[i] for x in c]),
            )
    return out


def read_ply(data: bytes, shown: str, polygons: str) -> tuple[np.ndarray, np.ndarray]:
    """The mesh in a PLY file's bytes (see :func:`deftransfer.io.read_mesh`); messages name ``shown``."""
    prefix = f"cannot read mesh {shown}"
    fmt, elements, body_at, n_header = _ply_header(data, prefix)
    names = [e.name for e in elements]
    if "vertex" not in names:
        raise InputError(f"{prefix}: it has no vertices (no 'element vertex' in the header)")
    if "face" not in names:
        raise InputError(f"{prefix}: it has no faces (no 'element face' in the header)")
    ev, ef = elements[names.index("vertex")], elements[names.index("face")]
    vprops = {p[0]: p for p in ev.props}
    for c in "xyz":
        if c not in vprops or vprops[c][2] is not None:
            raise InputError(f"{prefix}: line {ev.line}: the vertex element has no scalar property '{c}'")
    fname = next((p[0] for p in ef.props if p[0] in ("vertex_indices", "vertex_index")), None)
    if fname is None or dict((p[0], p) for p in ef.props)[fname][2] is None:
        raise InputError(f"{prefix}: line {ef.line}: the face element has no list property 'vertex_indices'")
    if ev.count == 0:
        raise InputError(f"{prefix}: it has no vertices (the header says 0)")
    if ef.count == 0:
        raise InputError(f"{prefix}: it has no faces (the header says 0), only {ev.count} vertices")

    read: dict[str, dict[str, Any]] = {}
    if fmt == "ascii":
        T = _Text(data, prefix, "PLY", comments=False, skip=body_at)
        body = np.flatnonzero(T.ntok > 0)
        body = body[body >= n_header]
        at = 0
        where: dict[str, np.ndarray] = {}
        for el in elements:
            read[el.name], where[el.name], at = _ply_ascii_element(T, body, at, el, prefix)
            if "vertex" in read and "face" in read:
                break
        if body.size > at and len(read) == len(elements):
            raise T.fail(body[at], "unexpected content after the last element the header announces")

        def vfail(i: int, m: str) -> InputError:
            return T.fail(where["vertex"][i], f"vertex {i} {m}")

        def ffail(i: int, m: str) -> InputError:
            return T.fail(where["face"][i], m)
    else:
        end = "<" if fmt == "binary_little_endian" else ">"
        pos = body_at
        for el in elements:
            read[el.name], pos = _ply_binary_element(data, pos, el, end, prefix)
            if "vertex" in read and "face" in read:
                break

        def vfail(i: int, m: str) -> InputError:
            return InputError(f"{prefix}: vertex {i} {m}")

        def ffail(i: int, m: str) -> InputError:
            return InputError(f"{prefix}: face {i}: {m}")

    vd = read["vertex"]
    V = np.ascontiguousarray(np.stack([vd["x"], vd["y"], vd["z"]], axis=1), dtype=np.float64)
    _check_finite(V, vfail)
    counts, idx = read["face"][fname]
    counts = counts.astype(np.int64)
    F = _assemble_faces(counts, _integral(idx, counts, ffail), V.shape[0], polygons, ffail, shown)
    return V, F


def write_ply(shown: str, V: np.ndarray, F: np.ndarray, N: np.ndarray | None = None) -> None:
    """Write a validated mesh as binary little-endian PLY: double coordinates, int32 indices (exact);
    with unit vertex normals ``N`` (n, 3), the vertex element also holds ``nx``, ``ny``, ``nz``
    (float), the names other tools read normals from."""
    n, m = V.shape[0], F.shape[0]
    if n > np.iinfo(np.int32).max:
        raise InputError(f"cannot write mesh {shown}: {n} vertices is too many for int32 PLY indices")
    normals = "" if N is None else "property float nx\nproperty float ny\nproperty float nz\n"
    header = (
        "ply\nformat binary_little_endian 1.0\ncomment written by deftransfer\n"
        f"element vertex {n}\nproperty double x\nproperty double y\nproperty double z\n{normals}"
        f"element face {m}\nproperty list uchar int vertex_indices\nend_header\n"
    ).encode("ascii")
    faces = np.empty(m, np.dtype([("n", "u1"), ("i", "<i4", (3,))]))
    faces["n"] = 3
    faces["i"] = F
    if N is None:
        vertices = V.astype("<f8", copy=False)
    else:
        vertices = np.empty(n, np.dtype([("x", "<f8", (3,)), ("n", "<f4", (3,))]))
        vertices["x"], vertices["n"] = V, N
    with atomic_write(shown, "wb") as f:
        f.write(header)
        f.write(vertices.tobytes())
        f.write(faces.tobytes())
