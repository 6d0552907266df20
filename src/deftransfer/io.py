"""Files in and out: triangle meshes, pose sequences, triangle correspondences.

Everything that reads a file validates what it read and raises :class:`~deftransfer._checks.InputError`
with a message that names the file (as the caller spelled it) and, for text formats, the line. Nothing
is ever silently dropped, repaired or guessed, with one documented exception: polygons are split into
triangles (with a warning) unless ``polygons="refuse"`` is passed.

Everything that writes a file goes through :func:`atomic_write`: the data lands in a temporary file
in the target's folder, is flushed and fsync'ed, and only then replaces the target, so a reader never
sees a partial file and a failed write leaves any previous file untouched.

The mesh readers are our own (vectorised with numpy) rather than libigl's: ``igl.read_triangle_mesh``
silently triangulates polygons, accepts out-of-range face indices, returns empty arrays for an empty
file and reports errors without a line number; the readers here are also about twice as fast on OBJ.
"""

from __future__ import annotations

import codecs
import contextlib
import dataclasses
import glob
import hashlib
import itertools
import json
import os
import re
import stat
import struct
import tempfile
import warnings
from collections.abc import Callable, Iterable, Iterator, Sequence
from pathlib import Path
from typing import IO, Any, Literal

import numpy as np

from ._checks import InputError, as_index_pairs, as_mesh

__all__ = [
    "MESH_EXTENSIONS",
    "CORRESPONDENCE_FORMAT",
    "CORRESPONDENCE_VERSION",
    "CorrespondenceFile",
    "atomic_write",
    "check_output_path",
    "read_mesh",
    "write_mesh",
    "read_poses",
    "expand_pose_args",
    "mesh_hash",
    "save_correspondence",
    "load_correspondence",
    "check_mesh_matches",
    "read_triangle_pairs",
]

#: Mesh file extensions :func:`read_mesh` and :func:`write_mesh` accept (compared case-insensitively).
MESH_EXTENSIONS = (".obj", ".off", ".ply")
#: Value of the ``format`` entry of a correspondence file.
CORRESPONDENCE_FORMAT = "deftransfer-correspondence"
#: Version of the correspondence file layout written by :func:`save_correspondence`.
CORRESPONDENCE_VERSION = 1

PathLike = str | os.PathLike

# ----------------------------------------------------------------------------------------------------
# atomic writing
# ----------------------------------------------------------------------------------------------------

_umask_cache: list[int] = []
_TMP_COUNTER = itertools.count()


def _umask() -> int:
    """The process umask (read once; from /proc when possible, which does not change it)."""
    if not _umask_cache:
        mask = None
        with contextlib.suppress(OSError, ValueError):
            for line in Path("/proc/self/status").read_text().splitlines():
                if line.startswith("Umask:"):
                    mask = int(line.split()[1], 8)
        if mask is None:
            mask = os.umask(0o022)
            os.umask(mask)
        _umask_cache.append(mask)
    return _umask_cache[0]


def _check_output_folder(shown: str, target: Path) -> None:
    folder = target.parent
    name = os.fspath(folder) or "."
    if not folder.exists():
        raise InputError(f"cannot write {shown}: folder {name} does not exist")
    if not folder.is_dir():
        raise InputError(f"cannot write {shown}: {name} is not a folder")
    if not os.access(folder, os.W_OK | os.X_OK):
        raise InputError(f"cannot write {shown}: folder {name} is not writable")
    if target.is_dir():
        raise InputError(f"cannot write {shown}: it is a folder")


#: What an existing file must look like (its first bytes) before an output of that kind replaces it.
_OUTPUT_KINDS: dict[str, tuple[Callable[[bytes], bool], str]] = {
    "correspondence": (lambda head: head[:2] == b"PK", "a correspondence (.npz) file"),
    "json": (lambda head: head.lstrip()[:1] in (b"{", b"["), "a JSON file"),
}


def check_output_path(
    path: PathLike, *, inputs: Iterable[PathLike | None] = (), kind: str | None = None
) -> None:
    """Refuse, before any work is done, an output file that cannot or should not be written.

    :func:`atomic_write` makes the same folder checks when it writes; calling this first lets a long
    computation fail in its first second rather than after its last.

    Parameters
    ----------
    path : str or os.PathLike
        The output file.
    inputs : iterable of str or os.PathLike
        Files the run reads (``None`` entries are ignored); the output may not be one of them.
    kind : {"correspondence", "json"}, optional
        If the output exists already and is not empty, its first bytes must look like this kind of file:
        a slip of ``-o`` never replaces, say, a mesh with a correspondence file.

    Raises
    ------
    InputError
        If the output's folder does not exist, is not a folder or is not writable, the output is a
        folder, it is one of ``inputs``, or it exists and is not of ``kind``.
    """
    shown = os.fspath(path)
    target = Path(shown)
    if target.is_symlink():
        target = Path(os.path.realpath(target))
    _check_output_folder(shown, target)
    real = os.path.realpath(target)
    for p in inputs:
        if p is not None and os.path.realpath(os.fspath(p)) == real:
            raise InputError(
                f"cannot write {shown}: it is also an input ({os.fspath(p)}); choose another name"
            )
    if kind is not None and target.is_file():
        looks_like, desc = _OUTPUT_KINDS[kind]
        try:
            with open(target, "rb") as fh:
                head = fh.read(64)
        except OSError:
            return  # atomic_write replaces it without reading it
        if head.strip() and not looks_like(head):
            raise InputError(
                f"cannot write {shown}: it exists and is not {desc}; refusing to replace it "
                "(remove it first or choose another name)"
            )


@contextlib.contextmanager
def atomic_write(
    path: PathLike, mode: Literal["w", "wb"] = "w", *, encoding: str = "utf-8", newline: str | None = "\n"
) -> Iterator[IO[Any]]:
    """Write a file all-or-nothing: yield a temporary file that replaces ``path`` on success.

    The temporary file is created in the target's folder (so the final :func:`os.replace` is atomic),
    flushed and fsync'ed before the replace. If the ``with`` body raises (anything, including
    ``KeyboardInterrupt``), the temporary file is deleted, the target is left as it was and the
    exception propagates. A new file gets the permissions ``open`` would give it (0o666 minus the
    umask); replacing an existing file keeps that file's permissions. A symlink target is written
    through (the link stays a link).

    Parameters
    ----------
    path : str or os.PathLike
        The file to write.
    mode : {"w", "wb"}
        Text or binary.
    encoding : str
        Text encoding (text mode only).
    newline : str or None
        Newline translation (text mode only); the default writes ``"\\n"`` on every platform.

    Yields
    ------
    file object
        Open for writing, positioned at the start of the (empty) temporary file.

    Raises
    ------
    InputError
        If the target's folder does not exist, is not a folder or is not writable, or the target is a
        folder.
    """
    if mode not in ("w", "wb"):
        raise InputError(f"atomic_write: mode should be 'w' or 'wb', got {mode!r}")
    shown = os.fspath(path)
    target = Path(shown)
    if target.is_symlink():
        target = Path(os.path.realpath(target))
    _check_output_folder(shown, target)
    folder = target.parent
    # A prefix no other call uses: if Ctrl-C lands inside mkstemp, after it created the file but before
    # it returned the name, the clean-up below still finds the file by its prefix.
    prefix = f".{target.name}.{os.getpid()}-{next(_TMP_COUNTER)}-"
    fd, tmp = -1, None
    owned = False  # whether a file object has taken over fd (and closes it)
    try:
        try:
            fd, tmp = tempfile.mkstemp(prefix=prefix, suffix=".tmp", dir=folder)
        except PermissionError:
            raise InputError(
                f"cannot write {shown}: folder {os.fspath(folder) or '.'} is not writable"
            ) from None
        try:
            file_mode = stat.S_IMODE(os.stat(target).st_mode)
        except OSError:
            file_mode = 0o666 & ~_umask()
        with contextlib.suppress(OSError):
            os.chmod(tmp, file_mode)
        if mode == "wb":
            f = os.fdopen(fd, "wb")
        else:
            f = os.fdopen(fd, "w", encoding=encoding, newline=newline)
        owned = True
        with f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, target)
    except BaseException:
        if not owned and fd >= 0:
            with contextlib.suppress(OSError):
                os.close(fd)
        with contextlib.suppress(OSError):
            if tmp is not None:
                os.unlink(tmp)
            else:
                for name in os.listdir(folder):
                    if name.startswith(prefix) and name.endswith(".tmp"):
                        os.unlink(folder / name)
        raise
    # Make the rename itself durable (best effort: not every platform / file system allows it).
    with contextlib.suppress(OSError, AttributeError):
        dfd = os.open(folder, os.O_RDONLY)
        try:
            os.fsync(dfd)
        finally:
            os.close(dfd)


# ----------------------------------------------------------------------------------------------------
# reading text files fast: lines, tokens, numbers
# ----------------------------------------------------------------------------------------------------

_TO_SPACE = bytes.maketrans(b"\t\r\v\f", b"    ")
_CONTROL = bytes(range(0, 9)) + bytes(range(14, 32)) + b"\x7f"
_NOT_CONTROL = bytes(sorted(set(range(256)) - set(_CONTROL)))
_SLASH_TO_SPACE = bytes.maketrans(b"/", b" ")


def _read_bytes(path: PathLike, what: str) -> tuple[bytes, str]:
    shown = os.fspath(path)
    try:
        return Path(shown).read_bytes(), shown
    except FileNotFoundError:
        raise InputError(f"cannot read {what} {shown}: no such file") from None
    except IsADirectoryError:
        raise InputError(f"cannot read {what} {shown}: it is a folder, not a file") from None
    except PermissionError:
        raise InputError(f"cannot read {what} {shown}: permission denied") from None
    except OSError as exc:
        raise InputError(f"cannot read {what} {shown}: {exc.strerror or exc}") from None


def _token_starts(a: np.ndarray) -> np.ndarray:
    """Positions where a whitespace-separated token starts (bytes <= 32 count as whitespace)."""
    if a.size == 0:
        return np.zeros(0, np.int64)
    nonws = a > 32
    ts = np.flatnonzero(nonws[1:] & ~nonws[:-1]) + 1
    if nonws[0]:
        ts = np.concatenate(([0], ts))
    return ts


def _snippet(b: bytes, n: int = 50) -> str:
    s = b.strip().decode("utf-8", "replace")
    return s if len(s) <= n else s[: n - 3] + "..."


class _Text:
    """A text file cut into lines: per line its span (comment stripped), token count and first token."""

    def __init__(self, data: bytes, prefix: str, kind: str, *, comments: bool = True, skip: int = 0):
        self.prefix = prefix
        if data.startswith(codecs.BOM_UTF8):
            data = b"   " + data[3:]
        bad = data[skip:].translate(None, _NOT_CONTROL)
        if bad:
            pos = data.find(bad[:1], skip)
            line = data.count(b"\n", 0, pos) + 1
            raise InputError(
                f"{prefix}: line {line}: binary data (byte 0x{bad[0]:02x}): not a text {kind} file, "
                "or the file is corrupt"
            )
        self.data = data.translate(_TO_SPACE)
        a = self.a = np.frombuffer(self.data, np.uint8)
        nl = np.flatnonzero(a == 10)
        self.starts = np.concatenate(([0], nl + 1))
        self.ends = np.concatenate((nl, [a.size]))
        self.raw_ends = self.ends.copy()
        if comments and b"#" in self.data:
            h = np.flatnonzero(a == 35)
            hl = np.searchsorted(self.starts, h, side="right") - 1
            first = np.ones(h.size, bool)
            first[1:] = hl[1:] != hl[:-1]
            self.ends[hl[first]] = h[first]
        ts = _token_starts(a)
        lo = np.searchsorted(ts, self.starts)
        hi = np.searchsorted(ts, self.ends)
        self.ntok = hi - lo
        self.first = np.where(self.ntok > 0, ts[np.minimum(lo, max(ts.size - 1, 0))] if ts.size else -1, -1)

    def fail(self, line: int, msg: str) -> InputError:
        """An error for 0-based line ``line``."""
        return InputError(f"{self.prefix}: line {int(line) + 1}: {msg}")

    def line(self, i: int) -> bytes:
        return self.data[self.starts[i] : self.ends[i]]

    def bad_token(self, lines: np.ndarray, ok: Callable[[bytes], bool], what: str) -> InputError | None:
        """The error naming the first token of ``lines`` that ``ok`` refuses ("… is not WHAT"), or
        None: the slow path, taken after a block of ``lines`` failed to parse as a whole."""
        for line, chunk in zip(lines.tolist(), self.chunks(lines, 0), strict=True):
            for t in chunk.split():
                if not ok(t):
                    return self.fail(line, f"{_snippet(t)!r} is not {what}")
        return None

    def chunks(self, lines: np.ndarray, skip: int) -> list[bytes]:
        """The content of ``lines`` from ``skip`` bytes after their first token start to their end."""
        d = self.data
        return [
            d[s:e]
            for s, e in zip((self.first[lines] + skip).tolist(), self.ends[lines].tolist(), strict=True)
        ]

    def block(self, lines: np.ndarray, skip: int) -> bytes:
        """``b"\\n".join(self.chunks(lines, skip))``, without a Python loop over lines when it can.

        Runs of consecutive lines without comments are cut out of the file in one slice each, after
        blanking the ``skip`` bytes from each line's first token (the OBJ keyword).
        """
        if lines.size < 256 or (self.ends[lines] != self.raw_ends[lines]).any():
            return b"\n".join(self.chunks(lines, skip))
        buf = self.a.copy()
        for j in range(skip):
            buf[self.first[lines] + j] = 32
        cut = np.flatnonzero(np.diff(lines) != 1)
        run_first = lines[np.concatenate(([0], cut + 1))].tolist()
        run_last = lines[np.concatenate((cut, [lines.size - 1]))].tolist()
        return b"\n".join(
            buf[self.starts[a] : self.raw_ends[b]].tobytes() for a, b in zip(run_first, run_last, strict=True)
        )


def _tokens_per_line(blk: bytes, n_lines: int) -> tuple[np.ndarray, np.ndarray]:
    """Token starts of a ``\\n``-joined block and the token count of each of its lines."""
    a = np.frombuffer(blk, np.uint8)
    ts = _token_starts(a)
    line_starts = np.concatenate(([0], np.flatnonzero(a == 10) + 1))
    if line_starts.size != n_lines:  # pragma: no cover - chunks never contain newlines
        raise AssertionError("internal error: a chunk contains a newline")
    bounds = np.searchsorted(ts, line_starts)
    return ts, np.diff(np.append(bounds, ts.size))


def _numbers(blk: bytes, dtype: type, n_expected: int) -> np.ndarray | None:
    """Parse whitespace-separated numbers with C speed; None unless exactly ``n_expected`` came out.

    ``np.fromstring`` accepts "1-2" as two numbers (its separator matches zero or more spaces), so the
    count check against the number of tokens is what makes this strict.
    """
    if n_expected == 0:
        return np.zeros(0, dtype)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            vals = np.fromstring(blk, dtype=dtype, sep=" ")
    except (ValueError, DeprecationWarning):
        return None
    if vals.size != n_expected:
        return None
    if vals.dtype.kind == "i" and vals.size and (np.abs(vals) >= 10**18).any():
        return None  # fromstring saturates on overflow: let the caller's slow path name the token
    return vals


def _is_float(tok: bytes) -> bool:
    if b"_" in tok:
        return False
    try:
        float(tok)
    except ValueError:
        return False
    return True


def _is_int(tok: bytes) -> bool:
    return re.fullmatch(rb"[+-]?[0-9]{1,18}", tok) is not None  # at most 18 digits: no int64 overflow


def _ragged_take(vals: np.ndarray, offsets: np.ndarray, counts: np.ndarray) -> np.ndarray:
    """Concatenate ``vals[o:o+c]`` for each (offset, count)."""
    total = int(counts.sum())
    within = np.arange(total) - np.repeat(np.cumsum(counts) - counts, counts)
    return vals[np.repeat(offsets, counts) + within]


# ----------------------------------------------------------------------------------------------------
# faces: polygons, range checks
# ----------------------------------------------------------------------------------------------------


def _assemble_faces(
    counts: np.ndarray,
    idx: np.ndarray,
    n_vertices: int,
    polygons: str,
    fail: Callable[[int, str], InputError],
    shown: str,
) -> np.ndarray:
    """Triangles from a ragged list of 0-based faces (``counts[i]`` indices each, concatenated).

    ``fail(i, msg)`` builds the error for face ``i`` (so it can name a line or a face number).
    """
    idx = np.asarray(idx, dtype=np.int64)
    few = counts < 3
    if few.any():
        i = int(np.argmax(few))
        raise fail(i, f"face has {int(counts[i])} vertices; a face needs at least 3")
    bad = (idx < 0) | (idx >= n_vertices)
    if bad.any():
        j = int(np.argmax(bad))
        i = int(np.searchsorted(np.cumsum(counts), j, side="right"))
        raise fail(
            i,
            f"face refers to vertex {int(idx[j])} but there are {n_vertices} vertices (0..{n_vertices - 1})",
        )
    if (counts == 3).all():
        return np.ascontiguousarray(idx.reshape(-1, 3))
    poly = counts > 3
    n_poly = int(poly.sum())
    if polygons == "refuse":
        i = int(np.argmax(poly))
        raise fail(
            i,
            f"face has {int(counts[i])} vertices; only triangles are accepted (polygons='refuse'); "
            f"{n_poly} of the {counts.size} faces are not triangles",
        )
    ntri = counts - 2
    first = np.cumsum(counts) - counts
    base = np.repeat(first, ntri)
    j = np.arange(int(ntri.sum())) - np.repeat(np.cumsum(ntri) - ntri, ntri)
    F = np.stack([idx[base], idx[base + j + 1], idx[base + j + 2]], axis=1)
    warnings.warn(
        f"{shown}: {n_poly} faces with more than 3 vertices were split into triangles "
        f"(fan triangulation: {counts.size} faces became {F.shape[0]} triangles)",
        UserWarning,
        stacklevel=4,  # _assemble_faces <- _read_xxx <- read_mesh <- the caller
    )
    return np.ascontiguousarray(F)


def _integral(idx: np.ndarray, counts: np.ndarray, fail: Callable[[int, str], InputError]) -> np.ndarray:
    """Face indices parsed as floats (or read as any integer type) as int64, refusing non-integers."""
    if idx.dtype.kind == "f":
        bad = ~np.isfinite(idx) | (idx != np.round(idx)) | (np.abs(idx) > 2.0**53)
        if bad.any():
            j = int(np.argmax(bad))
            i = int(np.searchsorted(np.cumsum(counts), j, side="right"))
            raise fail(i, f"face index {float(idx[j]):g} is not a valid vertex index")
    return idx.astype(np.int64)


def _check_finite(V: np.ndarray, fail: Callable[[int, str], InputError]) -> None:
    bad = ~np.isfinite(V).all(axis=1)
    if bad.any():
        i = int(np.argmax(bad))
        n = int(bad.sum())
        raise fail(i, "has a NaN or infinite coordinate" + (f" ({n} vertices have one)" if n > 1 else ""))


# ----------------------------------------------------------------------------------------------------
# OBJ
# ----------------------------------------------------------------------------------------------------


def _read_obj(data: bytes, shown: str, polygons: str) -> tuple[np.ndarray, np.ndarray]:
    prefix = f"cannot read mesh {shown}"
    T = _Text(data, prefix, "OBJ")
    a, has = T.a, T.ntok > 0
    f0 = np.maximum(T.first, 0)
    c0 = np.where(has, a[np.minimum(f0, max(a.size - 1, 0))] if a.size else 0, 0)
    nxt = f0 + 1
    c1 = np.where(has & (nxt < T.ends), a[np.minimum(nxt, max(a.size - 1, 0))] if a.size else 32, 32)
    is_v = has & (c0 == ord("v")) & (c1 == 32)
    is_f = has & (c0 == ord("f")) & (c1 == 32)
    low = c0 | 32
    bad = has & ~(((low >= ord("a")) & (low <= ord("z"))) | (c0 == ord("_")))
    if bad.any():
        i = int(np.argmax(bad))
        raise T.fail(i, f"unexpected {_snippet(T.line(i))!r} (OBJ lines start with a keyword such as v or f)")
    vl, fl = np.flatnonzero(is_v), np.flatnonzero(is_f)
    if vl.size == 0:
        raise InputError(f"{prefix}: it has no vertices (no 'v' lines)")

    # vertices: "v x y z [w]" (also tolerates the common "v x y z r g b")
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
        raise InputError(f"{prefix}: could not parse the vertex coordinates")  # pragma: no cover
    if (counts == 3).all():
        V = vals.reshape(-1, 3)
    else:
        V = vals[(np.cumsum(counts) - counts)[:, None] + np.arange(3)]
    V = np.ascontiguousarray(V)
    _check_finite(V, lambda i, m: T.fail(vl[i], f"vertex {i + 1} {m}"))
    nv = V.shape[0]
    if fl.size == 0:
        raise InputError(f"{prefix}: it has no faces (no 'f' lines), only {nv} vertices")

    # faces: "f a b c ...", each corner "v", "v/vt", "v//vn" or "v/vt/vn"; negative = relative
    blk = T.block(fl, 1)
    if b"/" in blk:
        blk = blk.replace(b"//", b"/0/")
        ts, counts = _tokens_per_line(blk, fl.size)
        slashes = np.flatnonzero(np.frombuffer(blk, np.uint8) == 47)
        fields = 1 + np.bincount(np.searchsorted(ts, slashes, side="right") - 1, minlength=ts.size)
        vals = _numbers(blk.translate(_SLASH_TO_SPACE), np.int64, int(fields.sum()))
        if vals is not None:
            vals = vals[np.cumsum(fields) - fields]
    else:
        ts, counts = _tokens_per_line(blk, fl.size)
        vals = _numbers(blk, np.int64, ts.size)
    if vals is None:
        for line, chunk in zip(fl.tolist(), T.chunks(fl, 1), strict=True):
            for t in chunk.split():
                parts = t.split(b"/")
                # v, v/vt, v//vn, v/vt/vn: only the middle of three fields may be empty
                ok = len(parts) <= 3 and all(
                    _is_int(p) or (p == b"" and k == 1 and len(parts) == 3) for k, p in enumerate(parts)
                )
                if not ok:
                    raise T.fail(line, f"{_snippet(t)!r} is not a face corner (v, v/vt, v//vn or v/vt/vn)")
        raise InputError(f"{prefix}: could not parse the faces")  # pragma: no cover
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
    F = _assemble_faces(counts, idx, nv, polygons, lambda i, m: T.fail(fl[i], m), shown)
    return V, F


# ----------------------------------------------------------------------------------------------------
# OFF
# ----------------------------------------------------------------------------------------------------


def _read_off(data: bytes, shown: str, polygons: str) -> tuple[np.ndarray, np.ndarray]:
    prefix = f"cannot read mesh {shown}"
    head_toks = data.lstrip()[:100].split(b"\n", 1)[0].split()
    if len(head_toks) >= 2 and head_toks[0].upper().endswith(b"OFF") and head_toks[1] == b"BINARY":
        raise InputError(f"{prefix}: binary OFF is not supported (only text OFF)")
    T = _Text(data, prefix, "OFF")
    ne = np.flatnonzero(T.ntok > 0)
    if ne.size == 0:
        raise InputError(f"{prefix}: the file is empty: it has no vertices")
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
    if len(toks) < 2 or len(toks) > 3 or not all(t.isdigit() for t in toks):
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
    vl, fl = ne[k : k + nv], ne[k + nv : k + nv + nf]
    if vl.size < nv:
        raise InputError(f"{prefix}: the file is truncated: it ends after {vl.size} of {nv} vertices")
    if fl.size < nf:
        raise InputError(f"{prefix}: the file is truncated: it ends after {fl.size} of {nf} faces")
    if ne.size > k + nv + nf:
        raise T.fail(
            ne[k + nv + nf], f"unexpected content after the {nf} faces the header announces (wrong counts?)"
        )

    blk = T.block(vl, 0)
    _, counts = _tokens_per_line(blk, nv)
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

    blk = T.block(fl, 0)
    _, counts = _tokens_per_line(blk, nf)
    vals = _numbers(blk, np.int64, int(counts.sum()))
    if vals is None:  # optional face colours may be floats
        vals = _numbers(blk, np.float64, int(counts.sum()))
    if vals is None:
        raise T.bad_token(fl, _is_float, "a number") or InputError(f"{prefix}: could not parse the faces")
    off = np.cumsum(counts) - counts
    kk = vals[off]
    ok = np.isfinite(kk) & (kk == np.round(kk)) & (kk >= 0)
    short = ~ok | (counts < 1 + np.where(ok, kk, 0))
    if short.any():
        i = int(np.argmax(short))
        raise T.fail(
            fl[i], f"expected 'n i1 ... in' (a vertex count and n indices), found {_snippet(T.line(fl[i]))!r}"
        )
    kk = kk.astype(np.int64)
    idx = _ragged_take(vals, off + 1, kk)
    idx = _integral(idx, kk, lambda i, m: T.fail(fl[i], m))
    F = _assemble_faces(kk, idx, nv, polygons, lambda i, m: T.fail(fl[i], m), shown)
    return V, F


# ----------------------------------------------------------------------------------------------------
# PLY
# ----------------------------------------------------------------------------------------------------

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
            if len(t) != 3 or not t[2].isdigit():
                raise InputError(f"{prefix}: line {no}: malformed element line {raw.strip()!r}")
            elements.append(_PlyElement(t[1], int(t[2]), no))
        elif t[0] == "property":
            if not elements:
                raise InputError(f"{prefix}: line {no}: property before any element")
            if len(t) == 5 and t[1] == "list" and t[2] in _PLY_TYPES and t[3] in _PLY_TYPES:
                elements[-1].props.append((t[4], _PLY_TYPES[t[2]], _PLY_TYPES[t[3]]))
            elif len(t) == 3 and t[1] in _PLY_TYPES:
                elements[-1].props.append((t[2], _PLY_TYPES[t[1]], None))
            else:
                raise InputError(f"{prefix}: line {no}: malformed property line {raw.strip()!r}")
        else:
            raise InputError(f"{prefix}: line {no}: unexpected {raw.strip()[:50]!r} in the PLY header")
    if fmt is None:
        raise InputError(f"{prefix}: the PLY header has no 'format' line")
    return fmt, elements, m.end(), len(lines) + 1


def _ply_binary_element(
    data: bytes, pos: int, el: _PlyElement, end: str, prefix: str
) -> tuple[dict[str, Any], int]:
    """Read one element of a binary PLY; scalars as arrays, lists as (counts, flat values)."""
    out: dict[str, Any] = {}
    if el.count == 0:
        return {p[0]: (np.zeros(0, np.int64), np.zeros(0)) if p[2] else np.zeros(0) for p in el.props}, pos

    def need(nbytes: int) -> None:
        if pos + nbytes > len(data):
            raise InputError(
                f"{prefix}: the file is truncated: it ends inside the {el.count} '{el.name}' elements "
                "the header announces"
            )

    if not el.has_list:
        dt = np.dtype([(f"p{i}", end + p[1]) for i, p in enumerate(el.props)])
        need(el.count * dt.itemsize)
        arr = np.frombuffer(data, dt, el.count, pos)
        for i, p in enumerate(el.props):
            out[p[0]] = arr[f"p{i}"]
        return out, pos + el.count * dt.itemsize
    lists = [i for i, p in enumerate(el.props) if p[2] is not None]
    if len(lists) == 1:  # fast path: every record has the same list length
        li = lists[0]
        pre = sum(np.dtype(p[1]).itemsize for p in el.props[:li])
        need(pre + np.dtype(el.props[li][1]).itemsize)
        k0 = int(np.frombuffer(data, end + el.props[li][1], 1, pos + pre)[0])
        fields = []
        for i, p in enumerate(el.props):
            fields.append((f"p{i}", end + p[1]))
            if i == li:
                fields.append(("items", end + p[2], (k0,)))
        dt = np.dtype(fields)
        if pos + el.count * dt.itemsize <= len(data):
            arr = np.frombuffer(data, dt, el.count, pos)
            if (arr[f"p{li}"] == k0).all():
                for i, p in enumerate(el.props):
                    if i == li:
                        out[p[0]] = (np.full(el.count, k0, np.int64), arr["items"].reshape(-1))
                    else:
                        out[p[0]] = arr[f"p{i}"]
                return out, pos + el.count * dt.itemsize
    # general case (mixed list lengths): one record at a time
    cols: list[list] = [[] for _ in el.props]
    for _ in range(el.count):
        for i, (_, typ, item) in enumerate(el.props):
            size = np.dtype(typ).itemsize
            need(size)
            (v,) = struct.unpack_from(end + np.dtype(typ).char, data, pos)
            pos += size
            if item is None:
                cols[i].append(v)
            else:
                isize = np.dtype(item).itemsize
                need(v * isize)
                cols[i].append(np.frombuffer(data, end + item, v, pos))
                pos += v * isize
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
    out: dict[str, Any] = {}
    n_props = len(el.props)
    lists = [i for i, p in enumerate(el.props) if p[2] is not None]
    if not lists:
        bad = counts != n_props
        if bad.any():
            i = int(np.argmax(bad))
            raise T.fail(lines[i], f"a '{el.name}' element has {n_props} values, found {int(counts[i])}")
        arr = vals.reshape(-1, n_props)
        for i, p in enumerate(el.props):
            out[p[0]] = arr[:, i]
        return out, lines, at + el.count
    if len(lists) == 1:
        li = lists[0]
        off = np.cumsum(counts) - counts
        k = vals[np.minimum(off + li, max(vals.size - 1, 0))]
        expected = n_props + np.where((k >= 0) & (k == np.round(k)), k, 0)
        bad = (counts <= li) | (k < 0) | (k != np.round(k)) | (counts != expected)
        if bad.any():
            i = int(np.argmax(bad))
            raise T.fail(lines[i], f"malformed '{el.name}' element {_snippet(T.line(lines[i]))!r}")
        k = k.astype(np.int64)
        for i, p in enumerate(el.props):
            if i < li:
                out[p[0]] = vals[off + i]
            elif i == li:
                out[p[0]] = (k, _ragged_take(vals, off + li + 1, k))
            else:
                out[p[0]] = vals[off + k + i]
        return out, lines, at + el.count
    cols: list[list] = [[] for _ in el.props]  # several lists per record: one line at a time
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
                n = int(v[j])
                cols[i].append(v[j + 1 : j + 1 + n])
                j += 1 + n
        if j != len(v):
            raise T.fail(line, f"malformed '{el.name}' element")
    for i, p in enumerate(el.props):
        if p[2] is None:
            out[p[0]] = np.asarray(cols[i])
        else:
            out[p[0]] = (
                np.array([len(c) for c in cols[i]], np.int64),
                np.array([x for c in cols[i] for x in c]),
            )
    return out, lines, at + el.count


def _read_ply(data: bytes, shown: str, polygons: str) -> tuple[np.ndarray, np.ndarray]:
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


# ----------------------------------------------------------------------------------------------------
# meshes: public API
# ----------------------------------------------------------------------------------------------------


def _extension(shown: str, verb: str) -> str:
    ext = Path(shown).suffix.lower()
    if ext not in MESH_EXTENSIONS:
        what = f"unknown extension '{Path(shown).suffix}'" if ext else "no extension"
        raise InputError(f"cannot {verb} mesh {shown}: {what} (accepted: {', '.join(MESH_EXTENSIONS)})")
    return ext


def read_mesh(
    path: PathLike, *, polygons: Literal["triangulate", "refuse"] = "triangulate"
) -> tuple[np.ndarray, np.ndarray]:
    """Read a triangle mesh from an OBJ, OFF or PLY file, validating everything.

    OBJ: ``v x y z [w]`` lines (extra values such as vertex colours are ignored), ``f`` lines with
    corners ``v``, ``v/vt``, ``v//vn`` or ``v/vt/vn`` and negative (relative) indices; comments and all
    other lines (``vt``, ``vn``, ``g``, ``usemtl``, ...) are ignored. OFF: text OFF/COFF/NOFF with
    optional per-vertex and per-face extras. PLY: ASCII, binary little- and big-endian, with any
    further elements and properties.

    Parameters
    ----------
    path : str or os.PathLike
        The file; the format is chosen by the extension (.obj, .off, .ply, any case).
    polygons : {"triangulate", "refuse"}
        What to do with faces of more than 3 vertices: split them with a fan around their first
        vertex and emit a :class:`UserWarning` saying how many were split, or raise.

    Returns
    -------
    V : ndarray (n, 3) float64, C-contiguous
        Vertex positions.
    F : ndarray (m, 3) int64, C-contiguous
        Triangles, 0-based vertex indices.

    Raises
    ------
    InputError
        If the file does not exist, has an unknown extension, is empty, has no vertices or no faces, is
        truncated or garbled (with the line number for the text formats), has a NaN or infinite
        coordinate, a face index out of range, a face of fewer than 3 vertices, or (with
        ``polygons="refuse"``) a face that is not a triangle. Every message names the file.
    """
    if polygons not in ("triangulate", "refuse"):
        raise InputError(f"polygons should be 'triangulate' or 'refuse', got {polygons!r}")
    shown = os.fspath(path)
    ext = _extension(shown, "read")
    data, shown = _read_bytes(shown, "mesh")
    if not data.strip():
        raise InputError(f"cannot read mesh {shown}: the file is empty: it has no vertices")
    reader = {".obj": _read_obj, ".off": _read_off, ".ply": _read_ply}[ext]
    return reader(data, shown, polygons)


def _format_rows(fmt: str, A: np.ndarray) -> str:
    """``fmt`` applied to every row of ``A`` in one C-level formatting call."""
    return (fmt * A.shape[0]) % tuple(A.ravel().tolist())


def write_mesh(path: PathLike, V: Any, F: Any) -> None:
    """Write a triangle mesh as OBJ, OFF or PLY (by extension), atomically and losslessly.

    Coordinates are written with 17 significant digits (``%.17g``), so reading the file back gives
    bit-identical float64 values; PLY is written as binary little-endian with double coordinates and
    int32 indices (also exact). The file is written via :func:`atomic_write`: either the complete file
    appears or nothing changes. ``V`` and ``F`` are not modified.

    Parameters
    ----------
    path : str or os.PathLike
        Output file; .obj, .off or .ply (any case).
    V : array_like (n, 3)
        Vertex positions.
    F : array_like (m, 3)
        Triangles, 0-based vertex indices.

    Raises
    ------
    InputError
        If the extension is unknown, the mesh is invalid (shape, NaN/Inf coordinate, index out of
        range), or the output folder does not exist or is not writable. Nothing is written then.
    """
    shown = os.fspath(path)
    ext = _extension(shown, "write")
    try:
        V, F = as_mesh(V, F)
    except InputError as exc:
        raise InputError(f"cannot write mesh {shown}: {exc}") from None
    n, m = V.shape[0], F.shape[0]
    if ext == ".ply":
        if n > np.iinfo(np.int32).max:
            raise InputError(f"cannot write mesh {shown}: {n} vertices is too many for int32 PLY indices")
        header = (
            "ply\nformat binary_little_endian 1.0\ncomment written by deftransfer\n"
            f"element vertex {n}\nproperty double x\nproperty double y\nproperty double z\n"
            f"element face {m}\nproperty list uchar int vertex_indices\nend_header\n"
        ).encode("ascii")
        faces = np.empty(m, np.dtype([("n", "u1"), ("i", "<i4", (3,))]))
        faces["n"] = 3
        faces["i"] = F
        with atomic_write(shown, "wb") as f:
            f.write(header)
            f.write(V.astype("<f8", copy=False).tobytes())
            f.write(faces.tobytes())
        return
    if ext == ".obj":
        text = (
            f"# written by deftransfer: {n} vertices, {m} triangles\n"
            + _format_rows("v %.17g %.17g %.17g\n", V)
            + _format_rows("f %d %d %d\n", F + 1)
        )
    else:
        text = f"OFF\n{n} {m} 0\n" + _format_rows("%.17g %.17g %.17g\n", V) + _format_rows("3 %d %d %d\n", F)
    with atomic_write(shown, "wb") as f:
        f.write(text.encode("ascii"))


# ----------------------------------------------------------------------------------------------------
# pose sequences
# ----------------------------------------------------------------------------------------------------


def read_poses(
    paths: Iterable[PathLike],
    V_rest: Any,
    F_rest: Any,
    *,
    names: tuple[str, str] = ("pose", "rest pose"),
    polygons: Literal["triangulate", "refuse"] = "triangulate",
) -> np.ndarray:
    """Read deformed poses of a mesh: same vertex count and the very same faces as the rest pose.

    Parameters
    ----------
    paths : iterable of str or os.PathLike
        Mesh files (see :func:`read_mesh`), one pose each, in order.
    V_rest : array_like (n, 3)
        The rest pose's vertices (only its vertex count is used).
    F_rest : array_like (m, 3)
        The rest pose's triangles; every file must have exactly these (same order, same corners).
    names : (str, str)
        How messages call the files and the reference, e.g. ``("target pose", "target reference")``.
    polygons : {"triangulate", "refuse"}
        Passed to :func:`read_mesh`.

    Returns
    -------
    ndarray (T, n, 3) float64
        The poses' vertex positions.

    Raises
    ------
    InputError
        If no path is given, a file cannot be read (see :func:`read_mesh`), or a file's vertex count,
        face count or faces differ from the rest pose's; the message names the file and the first
        difference, e.g. ``"horse-03.obj: face 17 is (1, 2, 5) but the rest pose has (1, 2, 4)"``
        (0-based indices, as in the arrays).
    """
    what, ref = names
    V_rest, F_rest = as_mesh(V_rest, F_rest, ref)
    paths = list(paths)
    if not paths:
        raise InputError(f"no {what} files given")
    n = V_rest.shape[0]
    out = np.empty((len(paths), n, 3))
    for t, p in enumerate(paths):
        shown = os.fspath(p)
        V, F = read_mesh(p, polygons=polygons)
        if V.shape[0] != n:
            raise InputError(f"{shown} has {V.shape[0]} vertices but the {ref} has {n}")
        if F.shape[0] != F_rest.shape[0]:
            raise InputError(f"{shown} has {F.shape[0]} faces but the {ref} has {F_rest.shape[0]}")
        diff = (F != F_rest).any(axis=1)
        if diff.any():
            i = int(np.argmax(diff))
            raise InputError(
                f"{shown}: face {i} is {tuple(F[i].tolist())} but the {ref} has {tuple(F_rest[i].tolist())}"
            )
        out[t] = V
    return out


def _natural_key(s: str) -> tuple:
    parts = re.split(r"(\d+)", s)
    return tuple((0, int(p), p) if p.isdigit() else (1, 0, p) for p in parts), s


def expand_pose_args(args: Sequence[PathLike]) -> list[Path]:
    """Expand shell-style patterns in a list of pose arguments (for shells that don't expand them).

    An argument that names an existing file is taken as it is, even if it contains ``*``, ``?`` or
    ``[``; any other argument with such characters is a pattern, expanded with :func:`glob.glob` and
    sorted naturally (``frame-2`` before ``frame-10``). The order of the arguments is kept.

    Parameters
    ----------
    args : sequence of str or os.PathLike
        Paths and patterns.

    Returns
    -------
    list of Path
        The files, in order.

    Raises
    ------
    InputError
        If no argument is given, a pattern matches nothing, an explicit path does not exist, or the same
        file comes twice (directly or through patterns).
    """
    if not args:
        raise InputError("no pose files given")
    out: list[Path] = []
    seen: dict[str, str] = {}
    for arg in args:
        s = os.fspath(arg)
        if os.path.exists(s) or not glob.has_magic(s):
            if not os.path.exists(s):
                raise InputError(f"cannot read pose {s}: no such file")
            found = [s]
        else:
            found = sorted((f for f in glob.glob(s, recursive=True) if os.path.isfile(f)), key=_natural_key)
            if not found:
                raise InputError(f"the pattern {s} matches no files")
        for f in found:
            key = os.path.normcase(os.path.realpath(f))
            if key in seen:
                raise InputError(f"{f} is given twice (as {seen[key]} and as {s})")
            seen[key] = s
            out.append(Path(f))
    return out


# ----------------------------------------------------------------------------------------------------
# correspondence files
# ----------------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True, eq=False)
class CorrespondenceFile:
    """The content of a correspondence file (see :func:`save_correspondence`).

    Attributes
    ----------
    V_src, F_src, V_tgt, F_tgt : ndarray
        Source and target meshes (float64 (n, 3), int64 (m, 3)).
    pairs : ndarray (k, 2) int64
        (source face, target face) pairs.
    params : dict
        The parameters the correspondence was computed with.
    version : int
        File layout version.
    hash_src, hash_tgt : str
        :func:`mesh_hash` of the source and target mesh.
    path : str or None
        The file it was loaded from (for messages).
    """

    V_src: np.ndarray
    F_src: np.ndarray
    V_tgt: np.ndarray
    F_tgt: np.ndarray
    pairs: np.ndarray
    params: dict
    version: int
    hash_src: str
    hash_tgt: str
    path: str | None = None


def mesh_hash(V: Any, F: Any) -> str:
    """SHA-256 (hex) identifying a mesh bit-exactly.

    The hash covers the shapes, the little-endian float64 bytes of ``V`` (C order) and the
    little-endian int64 bytes of ``F``; equal arrays give equal hashes on every platform.

    Parameters
    ----------
    V : array_like (n, 3)
        Vertex positions.
    F : array_like (m, 3)
        Triangles.

    Returns
    -------
    str
        64 hex digits.

    Raises
    ------
    InputError
        If ``V``, ``F`` is not a valid mesh.
    """
    V, F = as_mesh(V, F)
    h = hashlib.sha256()
    h.update(f"deftransfer-mesh V {V.shape[0]}x{V.shape[1]}\n".encode())
    h.update(np.ascontiguousarray(V, dtype="<f8").tobytes())
    h.update(f"F {F.shape[0]}x{F.shape[1]}\n".encode())
    h.update(np.ascontiguousarray(F, dtype="<i8").tobytes())
    return h.hexdigest()


def _json_default(o: Any) -> Any:
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, os.PathLike):
        return os.fspath(o)
    if isinstance(o, (set, frozenset)):
        return sorted(o)
    raise TypeError(f"{type(o).__name__} is not JSON serialisable")


def write_json(path: PathLike, obj: Any) -> None:
    """Write ``obj`` as indented JSON, atomically (numpy scalars and arrays, paths and sets converted).

    Parameters
    ----------
    path : str or os.PathLike
    obj : JSON-serialisable object
    """
    with atomic_write(path) as f:
        json.dump(obj, f, indent=2, default=_json_default)
        f.write("\n")


def save_correspondence(
    path: PathLike, V_src: Any, F_src: Any, V_tgt: Any, F_tgt: Any, pairs: Any, params: dict
) -> None:
    """Save a triangle correspondence with both meshes and its parameters to an .npz file, atomically.

    Entries: ``format`` ("deftransfer-correspondence"), ``version`` (1), ``V_src``, ``F_src``,
    ``V_tgt``, ``F_tgt``, ``pairs``, ``hash_src``, ``hash_tgt`` (:func:`mesh_hash`) and
    ``params_json``; no entry needs pickle. The name is used as given (no ``.npz`` is appended).

    Parameters
    ----------
    path : str or os.PathLike
        Output file.
    V_src, F_src : array_like
        Source mesh.
    V_tgt, F_tgt : array_like
        Target mesh.
    pairs : array_like (k, 2)
        (source face, target face) pairs, 0-based.
    params : dict
        JSON-serialisable parameters (numpy scalars/arrays and paths are converted).

    Raises
    ------
    InputError
        If a mesh or the pairs are invalid, ``params`` is not a JSON-serialisable dict, or the output
        folder does not exist or is not writable. Nothing is written then.
    """
    shown = os.fspath(path)
    V_src, F_src = as_mesh(V_src, F_src, "source mesh")
    V_tgt, F_tgt = as_mesh(V_tgt, F_tgt, "target mesh")
    pairs = as_index_pairs(pairs, F_src.shape[0], F_tgt.shape[0], "pairs", ("source face", "target face"))
    if not isinstance(params, dict):
        raise InputError(f"params should be a dict, got {type(params).__name__}")
    try:
        params_json = json.dumps(params, sort_keys=True, default=_json_default, allow_nan=False)
    except (TypeError, ValueError) as exc:
        raise InputError(f"cannot write {shown}: params cannot be stored as JSON: {exc}") from None
    arrays = {
        "format": np.array(CORRESPONDENCE_FORMAT),
        "version": np.array(CORRESPONDENCE_VERSION, dtype=np.int64),
        "V_src": V_src,
        "F_src": F_src,
        "V_tgt": V_tgt,
        "F_tgt": F_tgt,
        "pairs": pairs,
        "hash_src": np.array(mesh_hash(V_src, F_src)),
        "hash_tgt": np.array(mesh_hash(V_tgt, F_tgt)),
        "params_json": np.array(params_json),
    }
    with atomic_write(shown, "wb") as f:
        np.savez_compressed(f, **arrays)


_CORR_KEYS = (
    "format",
    "version",
    "V_src",
    "F_src",
    "V_tgt",
    "F_tgt",
    "pairs",
    "hash_src",
    "hash_tgt",
    "params_json",
)


def _scalar_str(a: np.ndarray, key: str, prefix: str) -> str:
    if a.ndim != 0 or a.dtype.kind not in "US":
        raise InputError(
            f"{prefix}: the '{key}' entry should be a string, got a {a.dtype} array of shape {a.shape}"
        )
    v = a.item()
    return v.decode("utf-8", "replace") if isinstance(v, bytes) else str(v)


def load_correspondence(path: PathLike) -> CorrespondenceFile:
    """Load and verify a correspondence file written by :func:`save_correspondence`.

    The file is opened with ``np.load(path, allow_pickle=False)``: pickled content is never loaded.
    Both meshes are checked against their stored hashes and the pairs against the face counts.

    Parameters
    ----------
    path : str or os.PathLike
        The .npz file.

    Returns
    -------
    CorrespondenceFile

    Raises
    ------
    InputError
        If the file does not exist, is not an .npz archive or is corrupt, contains pickled objects, lacks
        an entry, has a wrong ``format`` or an unsupported ``version``, a mesh does not match its hash
        (the file was modified), or a pair is out of range. Every message names the file.
    """
    shown = os.fspath(path)
    prefix = f"cannot load correspondence {shown}"
    try:
        with open(shown, "rb") as fh:
            magic = fh.read(6)
    except FileNotFoundError:
        raise InputError(f"{prefix}: no such file") from None
    except IsADirectoryError:
        raise InputError(f"{prefix}: it is a folder, not a file") from None
    except OSError as exc:
        raise InputError(f"{prefix}: {exc.strerror or exc}") from None
    if magic[:1] == b"\x80":
        raise InputError(
            f"{prefix}: it contains pickled objects, which are never loaded "
            "(the file is a Python pickle, not an .npz archive)"
        )
    if magic[:2] != b"PK":
        what = "an .npy array" if magic == b"\x93NUMPY" else "empty" if not magic else "not a zip archive"
        raise InputError(f"{prefix}: not an .npz correspondence file ({what})")
    got: dict[str, np.ndarray] = {}
    try:
        with np.load(shown, allow_pickle=False) as z:
            missing = [k for k in _CORR_KEYS if k not in z.files]
            if "format" in missing:
                raise InputError(f"{prefix}: not a deftransfer correspondence file (no 'format' entry)")
            if missing:
                raise InputError(f"{prefix}: it lacks the entries {', '.join(missing)}")
            for k in _CORR_KEYS:
                got[k] = z[k]
    except InputError:
        raise
    except ValueError as exc:
        if "pickle" in str(exc).lower() or "object arrays" in str(exc).lower():
            entry = next((k for k in _CORR_KEYS if k not in got), "?")
            raise InputError(
                f"{prefix}: it contains pickled objects, which are never loaded (the entry '{entry}')"
            ) from None
        raise InputError(f"{prefix}: the file is corrupt ({exc})") from None
    except Exception as exc:  # BadZipFile, zlib.error, EOFError, OSError ...
        raise InputError(f"{prefix}: the file is corrupt ({type(exc).__name__}: {exc})") from None

    fmt = _scalar_str(got["format"], "format", prefix)
    if fmt != CORRESPONDENCE_FORMAT:
        raise InputError(f"{prefix}: its format is {fmt!r}, not {CORRESPONDENCE_FORMAT!r}")
    ver = got["version"]
    if ver.ndim != 0 or ver.dtype.kind not in "iu":
        raise InputError(
            f"{prefix}: the 'version' entry should be an integer, got {ver.dtype} of shape {ver.shape}"
        )
    version = int(ver)
    if version != CORRESPONDENCE_VERSION:
        raise InputError(
            f"{prefix}: version {version} is not supported "
            f"(this deftransfer reads version {CORRESPONDENCE_VERSION})"
        )
    try:
        V_src, F_src = as_mesh(got["V_src"], got["F_src"], "source mesh")
        V_tgt, F_tgt = as_mesh(got["V_tgt"], got["F_tgt"], "target mesh")
    except InputError as exc:
        raise InputError(f"{prefix}: {exc}") from None
    for role, V, F, key in (("source", V_src, F_src, "hash_src"), ("target", V_tgt, F_tgt, "hash_tgt")):
        if mesh_hash(V, F) != _scalar_str(got[key], key, prefix):
            raise InputError(
                f"{prefix}: the stored {role} mesh does not match its hash: "
                "the file was modified or is corrupt"
            )
    try:
        pairs = as_index_pairs(
            got["pairs"], F_src.shape[0], F_tgt.shape[0], "pairs", ("source face", "target face")
        )
    except InputError as exc:
        raise InputError(f"{prefix}: {exc}") from None
    try:
        params = json.loads(_scalar_str(got["params_json"], "params_json", prefix))
    except json.JSONDecodeError as exc:
        raise InputError(f"{prefix}: params_json is not valid JSON ({exc})") from None
    if not isinstance(params, dict):
        raise InputError(f"{prefix}: params_json should hold a JSON object, got {type(params).__name__}")
    return CorrespondenceFile(
        V_src=V_src,
        F_src=F_src,
        V_tgt=V_tgt,
        F_tgt=F_tgt,
        pairs=pairs,
        params=params,
        version=version,
        hash_src=_scalar_str(got["hash_src"], "hash_src", prefix),
        hash_tgt=_scalar_str(got["hash_tgt"], "hash_tgt", prefix),
        path=shown,
    )


def check_mesh_matches(
    corr: CorrespondenceFile, V: Any, F: Any, role: Literal["source", "target"], path: PathLike | None = None
) -> None:
    """Check that a mesh is bit-for-bit the source or target mesh a correspondence was computed for.

    Parameters
    ----------
    corr : CorrespondenceFile
        From :func:`load_correspondence`.
    V, F : array_like
        The mesh to check.
    role : {"source", "target"}
        Which of the correspondence's meshes it should be.
    path : str or os.PathLike, optional
        Where the mesh came from, for the message.

    Raises
    ------
    InputError
        If the mesh differs; the message says how: vertex count, face count, faces (the first differing
        one) or positions (how many vertices moved and by how much at most).
    """
    if role not in ("source", "target"):
        raise InputError(f"role should be 'source' or 'target', got {role!r}")
    name = os.fspath(path) if path is not None else f"the given {role} mesh"
    V, F = as_mesh(V, F, name)
    ref_V, ref_F, ref_hash = (
        (corr.V_src, corr.F_src, corr.hash_src)
        if role == "source"
        else (corr.V_tgt, corr.F_tgt, corr.hash_tgt)
    )
    ref_V, ref_F = np.ascontiguousarray(ref_V, dtype=np.float64), np.asarray(ref_F)
    if mesh_hash(V, F) == ref_hash:
        return
    if V.shape[0] != ref_V.shape[0]:
        why = f"vertex count differs: {V.shape[0]} here, {ref_V.shape[0]} in the correspondence"
    elif F.shape[0] != ref_F.shape[0]:
        why = f"face count differs: {F.shape[0]} here, {ref_F.shape[0]} in the correspondence"
    elif (F != ref_F).any():
        i = int(np.argmax((F != ref_F).any(axis=1)))
        why = (
            f"faces differ: face {i} is {tuple(F[i].tolist())} here, "
            f"{tuple(ref_F[i].tolist())} in the correspondence"
        )
    elif (V.view(np.int64) != ref_V.view(np.int64)).any():
        rows = (V.view(np.int64) != ref_V.view(np.int64)).any(axis=1)
        d = np.abs(V - ref_V).max(axis=1)
        i = int(np.argmax(d)) if d.max() > 0 else int(np.argmax(rows))
        why = f"positions differ: {int(rows.sum())} vertices differ, the most by {d.max():.3g} (vertex {i})"
    else:
        why = "the stored hash does not match this mesh"
    where = f" ({corr.path})" if corr.path else ""
    raise InputError(
        f"{name} is not the {role} mesh this correspondence{where} was computed for (hash mismatch: {why})"
    )


# ----------------------------------------------------------------------------------------------------
# triangle pairs (text)
# ----------------------------------------------------------------------------------------------------


def read_triangle_pairs(path: PathLike) -> np.ndarray:
    """Read a text list of triangle pairs: ``source_triangle target_triangle`` per line, 0-based.

    Blank lines and ``#`` comments are ignored.

    Parameters
    ----------
    path : str or os.PathLike
        The text file.

    Returns
    -------
    ndarray (k, 2) int64
        The pairs, in file order.

    Raises
    ------
    InputError
        If the file does not exist, holds no pairs, or a line does not have exactly two non-negative
        integers (the message gives the line number).
    """
    data, shown = _read_bytes(path, "triangle pairs")
    prefix = f"cannot read triangle pairs {shown}"
    T = _Text(data, prefix, "triangle pairs")
    ne = np.flatnonzero(T.ntok > 0)
    if ne.size == 0:
        raise InputError(f"{prefix}: the file holds no pairs")
    bad = T.ntok[ne] != 2
    if bad.any():
        i = int(ne[np.argmax(bad)])
        raise T.fail(i, f"expected 2 fields (source triangle, target triangle), found {int(T.ntok[i])}")
    vals = _numbers(T.block(ne, 0), np.int64, 2 * ne.size)
    if vals is None:
        raise T.bad_token(ne, _is_int, "an integer") or InputError(f"{prefix}: could not parse the pairs")
    P = vals.reshape(-1, 2)
    neg = (P < 0).any(axis=1)
    if neg.any():
        i = int(np.argmax(neg))
        raise T.fail(ne[i], f"negative triangle index {int(P[i].min())} (indices are 0-based)")
    return np.ascontiguousarray(P)
