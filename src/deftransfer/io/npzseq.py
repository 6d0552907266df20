"""Pose sequences as one ``.npz`` archive: a (T, n, 3) float64 stack, the faces and the frame names.

The archive is plain numpy (no pickled objects; ``np.load(path, allow_pickle=False)`` reads it):

==========  ==================  ==============================================================
key         dtype, shape        meaning
==========  ==================  ==============================================================
``format``  str scalar          ``"deftransfer-sequence"``
``points``  float64 (T, n, 3)   the frames' vertex positions
``faces``   int64 (m, 3)        the triangles, shared by every frame
``names``   str (T,)            one name per frame (used for file names when split into meshes)
``fps``     float64 scalar      frames per second
``start``   float64 scalar      the first frame's number
``meta``    str scalar          JSON: where the frames came from (source, correspondence, ...)
==========  ==================  ==============================================================

Only ``points`` and ``faces`` are required when reading; ``names`` defaults to ``frame-0001``, ...
Positions are stored at full float64 precision, so a round trip is exact.
"""

from __future__ import annotations

import json
import os
import re
import zipfile
from dataclasses import dataclass
from typing import IO, Any

import numpy as np

from .._checks import as_faces, as_mesh
from ..errors import InputError
from ._atomic import add_output_kind, atomic_write
from ._input import (
    MAX_INPUT_BYTES,
    MAX_RANGE_READ_BYTES,
    check_allocation,
    check_npz_members,
    json_loads_bounded,
    open_regular,
)

__all__ = [
    "SEQUENCE_FORMAT",
    "OUTPUT_KIND",
    "SequenceHeader",
    "read_npz_sequence",
    "read_npz_header",
    "read_npz_frames",
    "read_npz_mesh",
    "write_npz_sequence",
    "default_names",
]

#: Value of the ``format`` entry of a sequence archive.
SEQUENCE_FORMAT = "deftransfer-sequence"
#: The output kind (:func:`~deftransfer.io.check_output_path`) of a sequence archive.
OUTPUT_KIND = "npz-sequence"


def _looks_like_npz_sequence(fh) -> bool:
    """Whether the open file is a zip archive with the two arrays a sequence needs (``points``,
    ``faces``): what an output sequence archive may replace."""
    try:
        with zipfile.ZipFile(fh) as zf:
            return {"points.npy", "faces.npy"} <= set(zf.namelist())
    except (zipfile.BadZipFile, OSError, ValueError, EOFError):
        return False


add_output_kind(OUTPUT_KIND, _looks_like_npz_sequence, "a sequence (.npz) file")


def default_names(T: int) -> list[str]:
    """Frame names for a sequence without names: ``frame-0001``, ``frame-0002``, ...

    >>> default_names(2)
    ['frame-0001', 'frame-0002']
    """
    return [f"frame-{i:04d}" for i in range(1, T + 1)]


#: What a frame or shape name may not hold: control characters (C0, DEL, C1), line and paragraph
#: separators and lone surrogates. Names become USD tokens, glTF strings and file names: a NUL would
#: end a token early (two names becoming one), the others make names that break lines and files.
_BAD_NAME_CHARACTER = re.compile("[\x00-\x1f\x7f-\x9f\u2028\u2029\ud800-\udfff]")


def check_names(names: Any, T: int, shown: str, what: str = "frame") -> list[str]:
    """``names`` as a list of ``T`` distinct, non-empty strings, or an InputError naming ``shown``.

    A name may not be empty, have surrounding white space, hold a path separator (``/``, ``\\``) or a
    control character (:data:`_BAD_NAME_CHARACTER`).
    """
    names = [str(s) for s in names]
    if len(names) != T:
        raise InputError(f"{shown}: {len(names)} {what} names for {T} {what}s")
    for s in names:
        bad = _BAD_NAME_CHARACTER.search(s)
        if bad is not None:
            raise InputError(
                f"{shown}: {what} name {s!r} holds the control character U+{ord(bad.group()):04X}"
            )
    if any(not s or s != s.strip() or "/" in s or "\\" in s for s in names):
        bad = next(s for s in names if not s or s != s.strip() or "/" in s or "\\" in s)
        raise InputError(f"{shown}: {what} name {bad!r} is empty, has surrounding spaces or a path separator")
    if len(set(names)) != len(names):
        dup = next(s for s in names if names.count(s) > 1)
        raise InputError(f"{shown}: {what} name {dup!r} appears twice")
    return names


def check_timing(
    fps: Any, start_frame: Any, n_frames: int, prefix: str, *, names: tuple[str, str] = ("fps", "start frame")
) -> tuple[float, np.ndarray]:
    """The frame rate and the ``n_frames`` frame numbers ``start_frame + t`` of a sequence, or an
    InputError starting with ``prefix``.

    Every sequence writer calls this before writing anything, and every reader on what it read.

    Parameters
    ----------
    fps : float
        Frames per second: finite and > 0.
    start_frame : float
        The first frame's number: finite, and small enough that the frames get distinct numbers.
    n_frames : int
        How many frames follow it.
    prefix : str
        Start of the message (the file, e.g. ``"cannot write s.usdc"``).
    names : (str, str)
        What the message calls the two values (``("--fps", "--start-frame")`` on the command line,
        ``("timeCodesPerSecond", "the first time code")`` for a USD layer).

    Returns
    -------
    fps : float
    codes : (n_frames,) float64
        ``start_frame + arange(n_frames)``: the time codes a timed format stores, strictly increasing.

    Raises
    ------
    InputError
        ``"s.usdc: fps should be a positive number of frames per second, got nan"``;
        ``"…: start frame 1e+17 is too large: frames 0 and 1 would share the time code 1e+17
        (frame numbers are exact up to 2**53)"``.

    Notes
    -----
    float64 holds every integer of magnitude up to 2⁵³ ≈ 9.0e15 exactly; beyond, ``start + 1`` rounds
    back to ``start`` and two poses would collapse into one time sample.
    """
    try:
        rate, start = float(fps), float(start_frame)
    except (TypeError, ValueError):
        raise InputError(
            f"{prefix}: {names[0]} and {names[1]} should be numbers, got {fps!r}, {start_frame!r}"
        ) from None
    if not (np.isfinite(rate) and rate > 0):
        raise InputError(
            f"{prefix}: {names[0]} should be a positive number of frames per second, got {rate:g}"
        )
    if not np.isfinite(start):
        raise InputError(f"{prefix}: {names[1]} should be a finite number, got {start:g}")
    codes = start + np.arange(n_frames, dtype=np.float64)
    same = np.flatnonzero(np.diff(codes) <= 0)
    if same.size:
        t = int(same[0])
        raise InputError(
            f"{prefix}: {names[1]} {start:g} is too large: frames {t} and {t + 1} would share the time "
            f"code {codes[t]:g} (frame numbers are exact up to 2**53 ≈ 9.0e15)"
        )
    return rate, codes


def write_npz_sequence(
    path: str | os.PathLike,
    X: Any,
    F: Any,
    names: Any = None,
    *,
    fps: float = 24.0,
    start_frame: float = 1.0,
    meta: dict | None = None,
) -> None:
    """Write frames (T, n, 3) with their faces to an ``.npz`` archive, atomically.

    Parameters
    ----------
    path : str or os.PathLike
        The archive to write (uncompressed; ``.npz``).
    X : (T, n, 3) float
        The frames.
    F : (m, 3) int
        Their triangles.
    names : sequence of str, optional
        One distinct name per frame; default :func:`default_names`.
    fps, start_frame : float
        Frame rate and first frame number (kept for a later conversion to a timed format).
    meta : dict, optional
        JSON-serialisable provenance (stored as the ``meta`` string).

    Examples
    --------
    >>> import tempfile, pathlib
    >>> X = np.zeros((2, 3, 3)); X[:, 1, 0] = 1; X[:, 2, 1] = 1; X[1] *= 2
    >>> p = pathlib.Path(tempfile.mkdtemp()) / "seq.npz"
    >>> write_npz_sequence(p, X, [[0, 1, 2]], ["a", "b"])
    >>> Y, F, names, info = read_npz_sequence(p)
    >>> bool((Y == X).all()), F.tolist(), names
    (True, [[0, 1, 2]], ['a', 'b'])
    """
    shown = os.fspath(path)
    X = np.ascontiguousarray(X, dtype=np.float64)
    if X.ndim != 3 or X.shape[2] != 3 or X.shape[0] == 0:
        raise InputError(f"{shown}: frames should have shape (T, n, 3) with T ≥ 1, got {X.shape}")
    _, F = as_mesh(X[0], F, shown)
    names = check_names(default_names(X.shape[0]) if names is None else names, X.shape[0], shown)
    fps, codes = check_timing(fps, start_frame, X.shape[0], f"cannot write {shown}")
    arrays = {
        "format": np.array(SEQUENCE_FORMAT),
        "points": X,
        "faces": F,
        "names": np.array(names, dtype=str),
        "fps": np.array(fps),
        "start": np.array(codes[0]),
        "meta": np.array(json.dumps(meta or {}, default=str)),
    }
    with atomic_write(shown, "wb") as f:
        np.savez(f, **arrays)


def _open_archive(shown: str, *, by_range: bool = False) -> tuple[IO[bytes], zipfile.ZipFile]:
    """The archive opened through the input policy: a regular file, its zip directory and members
    checked (:func:`~._input.check_npz_members`) before anything is inflated. ``by_range``: the caller
    reads ``points`` by frame ranges, so a member stored uncompressed may be as large as
    :data:`~._input.MAX_RANGE_READ_BYTES`; a whole read keeps every member within
    :data:`~._input.MAX_INPUT_BYTES`."""
    prefix = f"cannot read sequence {shown}"
    limit = MAX_RANGE_READ_BYTES if by_range else MAX_INPUT_BYTES
    try:
        fh = open_regular(shown, prefix, max_bytes=limit)
    except FileNotFoundError:
        raise InputError(f"{prefix}: no such file") from None
    except IsADirectoryError:
        raise InputError(f"{prefix}: it is a folder") from None
    except OSError as exc:
        raise InputError(f"{prefix}: {exc.strerror or exc}") from None
    try:
        zf = zipfile.ZipFile(fh)
        check_npz_members(
            zf,
            prefix,
            max_entry_bytes=MAX_INPUT_BYTES,
            max_total_bytes=MAX_INPUT_BYTES,
            max_stored_bytes=limit if by_range else None,
        )
    except InputError:
        fh.close()
        raise
    except (zipfile.BadZipFile, OSError, EOFError, ValueError) as exc:
        fh.close()
        msg = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise InputError(f"{prefix}: not a numpy .npz archive ({msg})") from None
    return fh, zf


def _load_failure(shown: str, exc: Exception) -> InputError:
    msg = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
    if "pickle" in msg.lower():
        msg = "it holds pickled objects, which are never loaded"
    return InputError(f"cannot read sequence {shown}: not a numpy .npz archive ({msg})")


def _entries(shown: str) -> dict[str, np.ndarray]:
    """Every array of the archive (no pickles), or an InputError saying why it is not readable."""
    fh, zf = _open_archive(shown)
    with fh, zf:
        try:
            fh.seek(0)
            with np.load(fh, allow_pickle=False) as z:
                return {k: z[k] for k in z.files}
        except MemoryError:
            raise InputError(f"cannot read sequence {shown}: not enough memory to load it") from None
        except (ValueError, OSError, zipfile.BadZipFile, EOFError) as exc:
            raise _load_failure(shown, exc) from None


def read_npz_sequence(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray, list[str], dict]:
    """Read a sequence archive written by :func:`write_npz_sequence` (or any with ``points``, ``faces``).

    Parameters
    ----------
    path : str or os.PathLike

    Returns
    -------
    X : (T, n, 3) float64
    F : (m, 3) int64
    names : list of str
    info : dict
        ``fps``, ``start_frame`` and ``meta`` (as stored, or defaults).

    Raises
    ------
    InputError
        Not an archive, pickled content, a missing key, wrong shapes or dtypes, non-finite positions,
        bad faces or names; the message starts with the path.
    """
    shown = os.fspath(path)
    z = _entries(shown)
    for key in ("points", "faces"):
        if key not in z:
            raise InputError(f"cannot read sequence {shown}: no '{key}' array (it has {sorted(z)})")
    X = z["points"]
    if X.ndim != 3 or X.shape[2] != 3 or X.shape[0] == 0 or X.dtype.kind not in "fiu":
        raise InputError(
            f"cannot read sequence {shown}: 'points' should be (T, n, 3) numbers with T ≥ 1, "
            f"got {X.dtype} {X.shape}"
        )
    X = np.ascontiguousarray(X, dtype=np.float64)
    if not np.isfinite(X).all():
        t, i = np.argwhere(~np.isfinite(X).all(axis=2))[0]
        raise InputError(f"cannot read sequence {shown}: frame {t} vertex {i} is not finite")
    _, F = as_mesh(X[0], z["faces"], f"{shown} faces")
    names = default_names(X.shape[0]) if "names" not in z else z["names"].reshape(-1).tolist()
    names = check_names(names, X.shape[0], shown)
    info: dict[str, Any] = {"fps": 24.0, "start_frame": 1.0, "meta": {}}
    for key, name in (("fps", "fps"), ("start", "start_frame")):
        if key in z:
            if z[key].size != 1 or z[key].dtype.kind not in "fiu":
                raise InputError(f"cannot read sequence {shown}: '{key}' should be one number")
            info[name] = float(z[key].reshape(-1)[0])
    check_timing(info["fps"], info["start_frame"], X.shape[0], f"cannot read sequence {shown}")
    if "meta" in z:
        info["meta"] = _meta(z["meta"], shown)
    return X, F, names, info


def _meta(a: np.ndarray, shown: str) -> dict:
    """The ``meta`` entry: a JSON object (nesting bounded, :func:`~._input.json_loads_bounded`)."""
    prefix = f"cannot read sequence {shown}"
    if a.size != 1 or a.dtype.kind not in "US":
        raise InputError(f"{prefix}: 'meta' should be one string, got {a.dtype} {a.shape}")
    try:
        meta = json_loads_bounded(str(a.reshape(-1)[0]), f"{prefix}: 'meta'")
    except InputError:
        raise
    except (ValueError, RecursionError):
        raise InputError(f"{prefix}: 'meta' is not a JSON string") from None
    if not isinstance(meta, dict):
        raise InputError(f"{prefix}: 'meta' should be a JSON object, got {type(meta).__name__}")
    return meta


@dataclass(frozen=True)
class SequenceHeader:
    """What a sequence file says of itself without its frames: frame and vertex counts, the faces
    (m, 3) int64, the frame names and the frame rate (:func:`read_npz_header`,
    :func:`deftransfer.io.usd.read_usd_header`)."""

    n_frames: int
    n_vertices: int
    F: np.ndarray
    names: list[str]
    fps: float


def _npy_header(f, shown: str) -> tuple[tuple, bool, np.dtype]:
    """Shape, Fortran order and dtype of the ``.npy`` stream ``f``, left at the start of its data."""
    version = np.lib.format.read_magic(f)
    if version == (1, 0):
        shape, fortran, dtype = np.lib.format.read_array_header_1_0(f)
    elif version == (2, 0):
        shape, fortran, dtype = np.lib.format.read_array_header_2_0(f)
    else:
        raise InputError(
            f"cannot read sequence {shown}: 'points' is in .npy format {version}, not 1.0 or 2.0"
        )
    if dtype.hasobject:
        raise InputError(f"cannot read sequence {shown}: it holds pickled objects, which are never loaded")
    if len(shape) != 3 or shape[2] != 3 or shape[0] == 0 or dtype.kind not in "fiu":
        raise InputError(
            f"cannot read sequence {shown}: 'points' should be (T, n, 3) numbers with T ≥ 1, got {dtype} {shape}"
        )
    return shape, fortran, dtype


def _npz_open(shown: str, read):
    """``read(fh, zipfile, npz)`` on the archive opened for range reading (:func:`_open_archive`),
    its failures as one-line InputErrors naming it."""
    fh, zf = _open_archive(shown, by_range=True)
    try:
        fh.seek(0)
        with fh, zf, np.load(fh, allow_pickle=False) as z:
            for key in ("points", "faces"):
                if key not in z.files:
                    raise InputError(
                        f"cannot read sequence {shown}: no '{key}' array (it has {sorted(z.files)})"
                    )
            return read(fh, zf, z)
    except InputError:
        raise
    except MemoryError:
        raise InputError(f"cannot read sequence {shown}: not enough memory to read it") from None
    except (ValueError, OSError, KeyError, zipfile.BadZipFile, EOFError) as exc:
        raise _load_failure(shown, exc) from None


def _npz_header(zf, z, shown: str) -> SequenceHeader:
    with zf.open("points.npy") as f:
        shape, _, _ = _npy_header(f, shown)
    F = np.asarray(z["faces"])
    if F.ndim != 2 or F.shape[1] != 3 or F.dtype.kind not in "iu":
        raise InputError(
            f"cannot read sequence {shown}: 'faces' should be (m, 3) integers, got {F.dtype} {F.shape}"
        )
    F = as_faces(F, shape[1], f"{shown} faces")
    T = shape[0]
    names = check_names(z["names"].reshape(-1).tolist() if "names" in z.files else default_names(T), T, shown)
    fps = z["fps"] if "fps" in z.files else np.array(24.0)
    if fps.size != 1 or fps.dtype.kind not in "fiu":
        raise InputError(f"cannot read sequence {shown}: 'fps' should be one number")
    start = z["start"] if "start" in z.files else np.array(1.0)
    if start.size != 1 or start.dtype.kind not in "fiu":
        raise InputError(f"cannot read sequence {shown}: 'start' should be one number")
    rate, _ = check_timing(fps.reshape(-1)[0], start.reshape(-1)[0], T, f"cannot read sequence {shown}")
    return SequenceHeader(T, shape[1], F, names, rate)


def _stored_offset(fh: IO[bytes], info: zipfile.ZipInfo, shown: str) -> int:
    """Where an uncompressed, unencrypted member's data start in the file (its extent was checked by
    :func:`~._input.check_npz_members`)."""
    local = os.pread(fh.fileno(), 30, info.header_offset)
    if len(local) != 30 or local[:4] != b"PK\x03\x04":
        raise InputError(f"cannot read sequence {shown}: a damaged zip entry '{info.filename}'")
    return (
        info.header_offset
        + 30
        + int.from_bytes(local[26:28], "little")
        + int.from_bytes(local[28:30], "little")
    )


def _npz_frames(fh, zf, z, shown: str, start: int, stop: int) -> np.ndarray:
    """Frames ``start:stop`` of the archive's ``points``: only their bytes are read (an uncompressed
    member at its offset in the file; a compressed one decompressed up to there, in bounded steps)."""
    info = zf.getinfo("points.npy")
    with zf.open(info) as f:
        shape, fortran, dtype = _npy_header(f, shown)
        if not 0 <= start <= stop <= shape[0]:
            raise InputError(
                f"cannot read sequence {shown}: it has {shape[0]} frames, frames {start}..{stop - 1} asked"
            )
        if fortran:  # a Fortran-ordered stack has no contiguous frames: read it whole
            check_allocation(shape, dtype.itemsize, f"cannot read sequence {shown}", "'points'")
            return np.array(z["points"][start:stop], dtype=np.float64)
        frame = shape[1] * 3 * dtype.itemsize
        size = (stop - start) * frame
        check_allocation(
            (stop - start, shape[1], 3), dtype.itemsize, f"cannot read sequence {shown}", "the frames"
        )
        if info.compress_type == zipfile.ZIP_STORED and not info.flag_bits & 0x1:
            data = os.pread(fh.fileno(), size, _stored_offset(fh, info, shown) + f.tell() + start * frame)
        else:
            f.seek(start * frame, os.SEEK_CUR)
            data = f.read(size)
    if len(data) != size:
        raise InputError(f"cannot read sequence {shown}: 'points' is truncated")
    return np.frombuffer(data, dtype).reshape(stop - start, shape[1], 3).astype(np.float64)


def read_npz_header(path: str | os.PathLike) -> SequenceHeader:
    """The :class:`SequenceHeader` of a ``.npz`` sequence: its ``points`` array is not read (only its
    ``.npy`` header), its ``faces``, ``names`` and ``fps`` are."""
    shown = os.fspath(path)
    return _npz_open(shown, lambda fh, zf, z: _npz_header(zf, z, shown))


def read_npz_frames(path: str | os.PathLike, start: int, stop: int) -> np.ndarray:
    """Frames ``start:stop`` (k, n, 3) float64 of a ``.npz`` sequence, reading only their bytes where
    the archive stores ``points`` uncompressed (as :func:`write_npz_sequence` does)."""
    shown = os.fspath(path)
    return _npz_open(shown, lambda fh, zf, z: _npz_frames(fh, zf, z, shown, start, stop))


def read_npz_mesh(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray]:
    """The mesh of an ``.npz`` sequence: its first frame (the format stores no rest pose; only that
    frame's bytes are read). A correspondence file holds two meshes and is refused by name.

    Raises
    ------
    InputError
        The archive's own errors (:func:`read_npz_header`), a correspondence file, or an archive
        without ``points`` and ``faces``.
    """
    shown = os.fspath(path)
    prefix = f"cannot read mesh {shown}"
    fh, zf = _open_archive(shown, by_range=True)
    with fh, zf:
        members = {m.removesuffix(".npy") for m in zf.namelist()}
    if {"points", "faces"} <= members:
        head = read_npz_header(shown)
        return as_mesh(read_npz_frames(shown, 0, 1)[0], head.F, shown)
    if {"format", "V_src", "V_tgt", "pairs"} <= members:
        raise InputError(f"{prefix}: it is a correspondence file, which holds two meshes; give the mesh file")
    raise InputError(
        f"{prefix}: an .npz mesh is a sequence (its first frame: 'points' and 'faces' arrays); it has "
        f"{sorted(members)}"
    )
