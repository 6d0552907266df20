"""Object File Format, text only: OFF/COFF/NOFF headers, ``n i1 ... in`` faces."""

from __future__ import annotations

import numpy as np

from .._checks import InputError, whole_numbers
from ._atomic import atomic_write
from ._faces import _assemble_faces, _check_finite, _integral
from ._text import (
    _format_rows,
    _is_float,
    _lf_line_ends,
    _numbers,
    _ragged_take,
    _snippet,
    _Text,
    _tokens_per_line,
)


def read_off(data: bytes, shown: str, polygons: str) -> tuple[np.ndarray, np.ndarray]:
    """The mesh in a text OFF file's bytes (see :func:`deftransfer.io.read_mesh`); messages name ``shown``."""
    prefix = f"cannot read mesh {shown}"
    head_toks = data.lstrip()[:100].split(b"\n", 1)[0].split()
    if len(head_toks) >= 2 and head_toks[0].upper().endswith(b"OFF") and head_toks[1] == b"BINARY":
        raise InputError(f"{prefix}: binary OFF is not supported (only text OFF)")
    T = _Text(_lf_line_ends(data), prefix, "OFF")
    ne = np.flatnonzero(T.ntok > 0)
    if ne.size == 0:
        raise InputError(f"{prefix}: the file is empty: it has no vertices")
    k, nv, nf = _off_counts(T, ne, prefix)
    vl, fl = ne[k : k + nv], ne[k + nv : k + nv + nf]
    if vl.size < nv:
        raise InputError(f"{prefix}: the file is truncated: it ends after {vl.size} of {nv} vertices")
    if fl.size < nf:
        raise InputError(f"{prefix}: the file is truncated: it ends after {fl.size} of {nf} faces")
    if ne.size > k + nv + nf:
        raise T.fail(
            ne[k + nv + nf], f"unexpected content after the {nf} faces the header announces (wrong counts?)"
        )
    V = _off_vertices(T, vl, prefix)
    counts, idx = _off_faces(T, fl, prefix)
    return V, _assemble_faces(counts, idx, nv, polygons, lambda i, m: T.fail(fl[i], m), shown)


def _off_counts(T: _Text, ne: np.ndarray, prefix: str) -> tuple[int, int, int]:
    """The header: how many of the non-empty lines ``ne`` it takes (the keyword line, the counts
    line), and the vertex and face counts."""
    toks = T.line(ne[0]).split()
    k = 1
    if toks[0].upper().endswith(b"OFF"):
        kw = toks[0]
        if kw.startswith(b"n") or b"4" in kw:
            raise T.fail(ne[0], f"{kw.decode(errors='replace')} (not 3D) OFF is not supported")
        if toks[1:2] == [b"BINARY"]:
            raise InputError(f"{prefix}: binary OFF is not supported (only text OFF)")
        toks = toks[1:]
        if not toks:
            if ne.size < 2:
                raise T.fail(ne[0], "the file ends after the OFF header: no vertex and face counts")
            toks, k = T.line(ne[1]).split(), 2
    head = ne[k - 1]
    if len(toks) < 2 or len(toks) > 3 or not all(t.isdigit() and len(t) <= 18 for t in toks):
        raise T.fail(
            head,
            f"expected the counts 'vertices faces [edges]', found {_snippet(T.line(head))!r} "
            "(an OFF file starts with 'OFF' and the counts)",
        )
    nv, nf = int(toks[0]), int(toks[1])
    if nv == 0:
        raise InputError(f"{prefix}: it has no vertices (the header says 0)")
    if nf == 0:
        raise InputError(f"{prefix}: it has no faces (the header says 0), only {nv} vertices")
    return k, nv, nf


def _off_vertices(T: _Text, vl: np.ndarray, prefix: str) -> np.ndarray:
    """The (n, 3) positions on lines ``vl`` (per-vertex extras after the three coordinates ignored)."""
    blk = T.block(vl, 0)
    _, counts = _tokens_per_line(blk, vl.size)
    vals = _numbers(blk, np.float64, int(counts.sum()))
    if vals is None or (counts < 3).any():
        for line, chunk in zip(vl.tolist(), T.chunks(vl, 0), strict=True):
            ts = chunk.split()
            if len(ts) < 3:
                raise T.fail(line, f"a vertex needs 3 coordinates, found {len(ts)}")
            for t in ts:
                if not _is_float(t):
                    raise T.fail(line, f"{_snippet(t)!r} is not a number")
        raise InputError(f"{prefix}: could not parse the vertex coordinates")  # pragma: no cover
    V = np.ascontiguousarray(vals[(np.cumsum(counts) - counts)[:, None] + np.arange(3)])
    _check_finite(V, lambda i, m: T.fail(vl[i], f"vertex {i} {m}"))
    return V


def _off_faces(T: _Text, fl: np.ndarray, prefix: str) -> tuple[np.ndarray, np.ndarray]:
    """The faces on lines ``fl``, "n i1 ... in" (optional face colours after them ignored): each
    face's corner count and all corners' vertex indices, concatenated."""
    blk = T.block(fl, 0)
    _, counts = _tokens_per_line(blk, fl.size)
    vals = _numbers(blk, np.int64, int(counts.sum()))
    if vals is None:  # optional face colours may be floats
        vals = _numbers(blk, np.float64, int(counts.sum()))
    if vals is None:
        raise T.bad_token(fl, _is_float, "a number") or InputError(f"{prefix}: could not parse the faces")
    off = np.cumsum(counts) - counts
    kk = vals[off]
    ok = whole_numbers(kk) & (kk >= 0)
    short = ~ok | (counts < 1 + np.where(ok, kk, 0))
    if short.any():
        i = int(np.argmax(short))
        raise T.fail(
            fl[i], f"expected 'n i1 ... in' (a vertex count and n indices), found {_snippet(T.line(fl[i]))!r}"
        )
    kk = kk.astype(np.int64)
    idx = _ragged_take(vals, off + 1, kk)
    return kk, _integral(idx, kk, lambda i, m: T.fail(fl[i], m))


def write_off(shown: str, V: np.ndarray, F: np.ndarray) -> None:
    """Write a validated mesh as text OFF with 17 significant digits (``%.17g``: exact float64).

    No normals: plain OFF has no place for them, and its NOFF variant is not read by every OFF
    reader, so an OFF output stays plain (viewers compute normals for it)."""
    n, m = V.shape[0], F.shape[0]
    text = f"OFF\n{n} {m} 0\n" + _format_rows("%.17g %.17g %.17g\n", V) + _format_rows("3 %d %d %d\n", F)
    with atomic_write(shown, "wb") as f:
        f.write(text.encode("ascii"))
