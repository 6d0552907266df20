"""Wavefront OBJ: ``v`` and ``f`` lines (read), vertices and triangles with 17 significant digits (write)."""

from __future__ import annotations

import numpy as np

from .._checks import InputError
from ._atomic import atomic_write
from ._faces import _assemble_faces, _check_finite
from ._text import (
    _SLASH_TO_SPACE,
    _format_rows,
    _is_float,
    _is_int,
    _lf_line_ends,
    _numbers,
    _snippet,
    _Text,
    _tokens_per_line,
)


def _line_kinds(T: _Text) -> tuple[np.ndarray, np.ndarray]:
    """The 0-based numbers of the ``v`` lines and of the ``f`` lines; refuses a line without a keyword."""
    a, has = T.a, T.ntok > 0
    f0 = np.maximum(T.first, 0)
    c0 = np.where(has, a[np.minimum(f0, max(a.size - 1, 0))] if a.size else 0, 0)
    nxt = f0 + 1
    c1 = np.where(has & (nxt < T.ends), a[np.minimum(nxt, max(a.size - 1, 0))] if a.size else 32, 32)
    is_v = has & (c0 == ord("v")) & (c1 == 32)
    is_f = has & (c0 == ord("f")) & (c1 == 32)
    low = c0 | 32
    bad = has & ~(((low >= ord("a")) & (low <= ord("z"))) | (c0 == ord("_")))
    # "v1 2 3", "f1 2 3", "v-1 ...": a v or f keyword run into its first number is garbage, not an
    # unknown keyword to skip
    glued = (c1 >= ord("0")) & (c1 <= ord("9")) | (c1 == ord("-")) | (c1 == ord("+")) | (c1 == ord("."))
    bad |= has & ((c0 == ord("v")) | (c0 == ord("f"))) & glued
    if bad.any():
        i = int(np.argmax(bad))
        raise T.fail(i, f"unexpected {_snippet(T.line(i))!r} (OBJ lines start with a keyword such as v or f)")
    return np.flatnonzero(is_v), np.flatnonzero(is_f)


def _vertices(T: _Text, vl: np.ndarray) -> np.ndarray:
    """The (n, 3) positions on lines ``vl``: "v x y z [w]" (also tolerates the common "v x y z r g b")."""
    blk = T.block(vl, 1)
    _, counts = _tokens_per_line(blk, vl.size)
    vals = _numbers(blk, np.float64, int(counts.sum()))
    if vals is None or (counts < 3).any():
        for line, chunk in zip(vl.tolist(), T.chunks(vl, 1), strict=True):
            toks = chunk.split()
            if len(toks) < 3:
                raise T.fail(
                    line, f"a vertex needs 3 coordinates, found {len(toks)}: {_snippet(T.line(line))!r}"
                )
            for t in toks:
                if not _is_float(t):
                    raise T.fail(line, f"{_snippet(t)!r} is not a number")
        raise InputError(f"{T.prefix}: could not parse the vertex coordinates")  # pragma: no cover
    if (counts == 3).all():
        V = vals.reshape(-1, 3)
    else:
        V = vals[(np.cumsum(counts) - counts)[:, None] + np.arange(3)]
    V = np.ascontiguousarray(V)
    _check_finite(V, lambda i, m: T.fail(vl[i], f"vertex {i + 1} {m}"))
    return V


def _is_corner(t: bytes) -> bool:
    """Whether ``t`` is v, v/vt, v//vn or v/vt/vn: only the middle of three fields may be empty."""
    parts = t.split(b"/")
    return len(parts) <= 3 and all(
        _is_int(p) or (p == b"" and k == 1 and len(parts) == 3) for k, p in enumerate(parts)
    )


def _corner_vertices(T: _Text, fl: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The vertex field of every corner on lines ``fl`` (as written, 1-based or negative), and the
    corner count of each line; each corner is "v", "v/vt", "v//vn" or "v/vt/vn"."""
    blk = T.block(fl, 1)
    if b"/" in blk:
        blk = blk.replace(b"//", b"/0/")
        ts, counts = _tokens_per_line(blk, fl.size)
        slashes = np.flatnonzero(np.frombuffer(blk, np.uint8) == 47)
        fields = 1 + np.bincount(np.searchsorted(ts, slashes, side="right") - 1, minlength=ts.size)
        vals = None
        if fields.max(initial=0) <= 3:  # a corner has at most v/vt/vn: the slow path names the rest
            vals = _numbers(blk.translate(_SLASH_TO_SPACE), np.int64, int(fields.sum()))
        if vals is not None:
            vals = vals[np.cumsum(fields) - fields]
    else:
        ts, counts = _tokens_per_line(blk, fl.size)
        vals = _numbers(blk, np.int64, ts.size)
    if vals is None:
        for line, chunk in zip(fl.tolist(), T.chunks(fl, 1), strict=True):
            for t in chunk.split():
                if not _is_corner(t):
                    raise T.fail(line, f"{_snippet(t)!r} is not a face corner (v, v/vt, v//vn or v/vt/vn)")
        raise InputError(f"{T.prefix}: could not parse the faces")  # pragma: no cover
    return vals, counts


def _face_indices(
    T: _Text, vl: np.ndarray, fl: np.ndarray, vals: np.ndarray, counts: np.ndarray
) -> np.ndarray:
    """0-based vertex indices of the corners ``vals`` (1-based, or negative = relative to the ``v``
    lines before the face's line), each checked against the ``nv = vl.size`` vertices."""
    nv = vl.size
    line_of = np.repeat(np.arange(fl.size), counts)
    zero = vals == 0
    if zero.any():
        raise T.fail(fl[line_of[int(np.argmax(zero))]], "face index 0 (OBJ indices start at 1)")
    before = np.searchsorted(vl, fl)[line_of]  # vertices defined before the face's line
    idx = np.where(vals < 0, before + vals, vals - 1)
    bad = (idx < 0) | (idx >= nv)
    if bad.any():
        j = int(np.argmax(bad))
        line = fl[line_of[j]]
        if vals[j] < 0:
            raise T.fail(
                line, f"relative face index {int(vals[j])} but only {int(before[j])} vertices precede it"
            )
        raise T.fail(line, f"face refers to vertex {int(vals[j])} but the file has {nv} vertices (1..{nv})")
    return idx


def _logical_lines(data: bytes) -> bytes:
    """The file with old-Mac line ends (CR only) as LF, and ``\\``-continued lines joined.

    A joined line stays on the line where it starts and is followed by as many empty lines as it
    absorbed, so every other line keeps its number in messages.
    """
    data = _lf_line_ends(data)
    if b"\\" not in data:
        return data
    out: list[bytes] = []
    pending: list[bytes] = []
    for line in data.split(b"\n"):
        body = line[:-1] if line.endswith(b"\r") else line
        if body.endswith(b"\\"):
            pending.append(body[:-1])
            continue
        out.append(b" ".join([*pending, line]))
        out.extend([b""] * len(pending))
        pending = []
    if pending:
        out.append(b" ".join(pending))
        out.extend([b""] * (len(pending) - 1))
    return b"\n".join(out)


def read_obj(data: bytes, shown: str, polygons: str) -> tuple[np.ndarray, np.ndarray]:
    """The mesh in an OBJ file's bytes (see :func:`deftransfer.io.read_mesh`); messages name ``shown``."""
    prefix = f"cannot read mesh {shown}"
    T = _Text(_logical_lines(data), prefix, "OBJ")
    vl, fl = _line_kinds(T)
    if vl.size == 0:
        raise InputError(f"{prefix}: it has no vertices (no 'v' lines)")
    V = _vertices(T, vl)
    nv = V.shape[0]
    if fl.size == 0:
        raise InputError(f"{prefix}: it has no faces (no 'f' lines), only {nv} vertices")
    vals, counts = _corner_vertices(T, fl)
    idx = _face_indices(T, vl, fl, vals, counts)
    F = _assemble_faces(counts, idx, nv, polygons, lambda i, m: T.fail(fl[i], m), shown)
    return V, F


def write_obj(shown: str, V: np.ndarray, F: np.ndarray, N: np.ndarray | None = None) -> None:
    """Write a validated mesh as OBJ with 17 significant digits (``%.17g``: exact float64), 1-based
    faces; with unit vertex normals ``N`` (n, 3), one ``vn`` line per vertex (9 significant digits,
    float32 precision) and faces ``f a//a b//b c//c`` (vertex and normal share their index)."""
    n, m = V.shape[0], F.shape[0]
    head = f"# written by deftransfer: {n} vertices, {m} triangles\n"
    if N is None:
        text = head + _format_rows("v %.17g %.17g %.17g\n", V) + _format_rows("f %d %d %d\n", F + 1)
    else:
        corner = np.array([f"{i}//{i}" for i in range(1, n + 1)], dtype=object)  # each vertex's corner
        text = (
            head
            + _format_rows("v %.17g %.17g %.17g\n", V)
            + _format_rows("vn %.9g %.9g %.9g\n", N)
            + _format_rows("f %s %s %s\n", corner[F])
        )
    with atomic_write(shown, "wb") as f:
        f.write(text.encode("ascii"))
