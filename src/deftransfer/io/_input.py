"""What the package agrees to read: the input policy every reader of ``deftransfer.io`` follows.

- **Regular files only.** :func:`read_regular` and :func:`open_regular` open the path first
  (non-blocking, so a FIFO with no writer cannot hang the open) and then ``fstat`` the descriptor: the
  kind of file is judged on what was opened, so swapping the path between a check and the open changes
  nothing. FIFOs, devices (``/dev/zero``), sockets and folders are refused.
- **A size bound before anything is allocated.** A file larger than :data:`MAX_INPUT_BYTES` is refused
  before it is read; an ``.npz`` member is checked in the zip directory (:func:`check_npz_members`)
  against the size its own ``.npy`` header promises and against :data:`MAX_NPZ_ENTRY_BYTES` /
  :data:`MAX_NPZ_TOTAL_BYTES` before ``np.load`` decompresses it.
- **Bounded nesting.** JSON text nested deeper than :data:`MAX_JSON_DEPTH` is refused before it is
  parsed (:func:`json_loads_bounded`); YAML marker files may not use aliases (:func:`yaml_load_no_aliases`),
  so a few hundred bytes cannot expand into gigabytes.

Format readers add their own count checks (a PLY header's element counts against the bytes that follow,
list counts that must not be negative) on top of these.
"""

from __future__ import annotations

import io
import json
import os
import stat
import zipfile
from typing import IO, Any

import numpy as np

from .._checks import InputError

#: Largest input file read, in bytes (2 GiB): a mesh file beyond this would need several times its
#: size in memory to parse.
MAX_INPUT_BYTES = 2**31
#: Largest marker file read, in bytes (64 MiB: millions of pairs; the paper's files hold tens).
MAX_MARKER_BYTES = 2**26
#: Largest uncompressed size of one ``.npz`` member (1 GiB: a mesh of 44 million vertices).
MAX_NPZ_ENTRY_BYTES = 2**30
#: Largest uncompressed size of all members of one ``.npz`` file together (2 GiB).
MAX_NPZ_TOTAL_BYTES = 2**31
#: A member inflating to more than :data:`NPZ_RATIO_FROM` bytes may not be compressed more than this
#: (zeros deflate 1000:1; mesh coordinates and face indices a few to one).
MAX_NPZ_RATIO = 200
NPZ_RATIO_FROM = 2**26
#: Largest array a reader allocates for counts a file declares without the bytes to back them (an
#: accessor without data, a stack of morph targets): 2 GiB.
MAX_ARRAY_BYTES = 2**31
#: Most shapes (morph targets, blend shapes) read from one set: far more than any rig has (hundreds),
#: few enough that reading them one by one takes seconds, not hours, when a file lists millions.
MAX_SHAPES = 2**16
#: Largest ``.npz`` sequence read by frame ranges (its ``points`` stored uncompressed, read by offset,
#: never whole): 1 TiB.
MAX_RANGE_READ_BYTES = 2**40
#: Deepest nesting of ``[`` / ``{`` accepted in JSON text.
MAX_JSON_DEPTH = 64


def file_kind(mode: int) -> str:
    """What a file whose ``st_mode`` is ``mode`` is, in words ("a FIFO (named pipe)", "a folder", ...)."""
    for test, what in (
        (stat.S_ISREG, "a regular file"),
        (stat.S_ISDIR, "a folder"),
        (stat.S_ISLNK, "a symbolic link"),
        (stat.S_ISFIFO, "a FIFO (named pipe)"),
        (stat.S_ISCHR, "a character device"),
        (stat.S_ISBLK, "a block device"),
        (stat.S_ISSOCK, "a socket"),
    ):
        if test(mode):
            return what
    return "not a regular file"


def _open_fd(path: str, prefix: str, max_bytes: int) -> tuple[int, int]:
    """A descriptor on the regular file ``path`` (blocking again) and its size; ``OSError`` from
    ``os.open`` propagates, everything else the policy refuses raises ``InputError``."""
    flags = os.O_RDONLY | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_CLOEXEC", 0)
    fd = os.open(path, flags)
    try:
        st = os.fstat(fd)
        if stat.S_ISDIR(st.st_mode):
            raise IsADirectoryError(21, "Is a directory", path)
        if not stat.S_ISREG(st.st_mode):
            raise InputError(f"{prefix}: it is {file_kind(st.st_mode)}, not a regular file")
        if st.st_size > max_bytes:
            raise InputError(
                f"{prefix}: the file is {st.st_size} bytes, more than the {max_bytes} bytes deftransfer reads"
            )
        if hasattr(os, "set_blocking"):
            os.set_blocking(fd, True)
    except BaseException:
        os.close(fd)
        raise
    return fd, st.st_size


def read_regular(path: str | os.PathLike, prefix: str, *, max_bytes: int = MAX_INPUT_BYTES) -> bytes:
    """The bytes of a regular file, refusing anything else before reading a byte.

    Parameters
    ----------
    path : str or os.PathLike
        The file (a symbolic link to a regular file is fine: it is the opened file that counts).
    prefix : str
        Start of every message, e.g. ``"cannot read mesh m.obj"``.
    max_bytes : int
        Largest size accepted (:data:`MAX_INPUT_BYTES` by default).

    Returns
    -------
    bytes
        The whole file; never more than the size ``fstat`` reported when it was opened.

    Raises
    ------
    InputError
        ``"{prefix}: it is a FIFO (named pipe), not a regular file"`` (or a device, a socket), or the
        file is larger than ``max_bytes``.
    OSError
        From ``os.open`` (no such file, permission denied, ``IsADirectoryError``): the caller words it.
    """
    fd, size = _open_fd(os.fspath(path), prefix, max_bytes)
    with os.fdopen(fd, "rb") as fh:
        data = fh.read(size + 1)
    if len(data) > size:  # the file grew after fstat: read exactly what was promised
        data = data[:size]
    return data


def open_regular(path: str | os.PathLike, prefix: str, *, max_bytes: int = MAX_INPUT_BYTES) -> IO[bytes]:
    """A binary file object on a regular file (the same refusals as :func:`read_regular`)."""
    fd, _ = _open_fd(os.fspath(path), prefix, max_bytes)
    return os.fdopen(fd, "rb")


def _npy_promise(zf: zipfile.ZipFile, info: zipfile.ZipInfo, prefix: str) -> int | None:
    """The uncompressed size an ``.npy`` member's header promises (header plus data), or None when
    the header cannot be read (``np.load`` then reports the member as corrupt)."""
    try:
        with zf.open(info) as fh:
            version = np.lib.format.read_magic(fh)
            if version == (1, 0):
                shape, _, dtype = np.lib.format.read_array_header_1_0(fh)
            elif version in ((2, 0), (3, 0)):
                shape, _, dtype = np.lib.format.read_array_header_2_0(fh)
            else:
                return None
            header = fh.tell()
    except Exception:  # a corrupt header is np.load's to report, with its usual message
        return None
    if dtype.hasobject:
        return None  # refused by allow_pickle=False, naming the entry
    return header + int(np.prod(shape, dtype=object)) * dtype.itemsize


def _check_member_extent(zf: zipfile.ZipFile, info: zipfile.ZipInfo, prefix: str, name: str) -> None:
    """Refuse a member whose stored bytes, as the zip directory states them, would run into the zip
    directory itself (or whose local header is not where the directory says): a reader taking the
    member by its offset would read the directory's bytes as data."""
    fp = zf.fp
    start_dir = getattr(zf, "start_dir", None)
    if fp is None or start_dir is None:  # pragma: no cover - zipfile always sets both when reading
        return
    fp.seek(info.header_offset)  # ZipFile seeks its shared file before every read of its own
    local = fp.read(30)
    if len(local) != 30 or local[:4] != b"PK\x03\x04":
        raise InputError(f"{prefix}: the entry '{name}' has no local header where the zip directory says")
    end = info.header_offset + 30 + int.from_bytes(local[26:28], "little")
    end += int.from_bytes(local[28:30], "little") + info.compress_size
    if end > start_dir:
        raise InputError(
            f"{prefix}: the entry '{name}' runs {end - start_dir} bytes past its data, into the zip "
            "directory: the file is corrupt"
        )
    if info.compress_type == zipfile.ZIP_STORED and info.compress_size != info.file_size:
        raise InputError(
            f"{prefix}: the stored entry '{name}' is {info.compress_size} bytes but the zip directory "
            f"says {info.file_size}: the file is corrupt"
        )


def check_npz_members(
    zf: zipfile.ZipFile,
    prefix: str,
    *,
    max_entry_bytes: int = MAX_NPZ_ENTRY_BYTES,
    max_total_bytes: int = MAX_NPZ_TOTAL_BYTES,
    max_stored_bytes: int | None = None,
) -> None:
    """Refuse an ``.npz`` archive whose members would inflate beyond what they promise or the ceilings.

    Only the zip directory, each member's local header and the first bytes of each member (its
    ``.npy`` header) are read.

    Parameters
    ----------
    zf : zipfile.ZipFile
        The open archive.
    prefix : str
        Start of every message.
    max_entry_bytes, max_total_bytes : int
        Ceilings on one member's and on all members' uncompressed size.
    max_stored_bytes : int, optional
        A higher ceiling for members stored uncompressed (which cannot inflate beyond the file, and
        which a range reader takes by offset without loading them); they then do not count towards
        ``max_total_bytes``. Default: ``max_entry_bytes``, like the others.

    Raises
    ------
    InputError
        If a member's uncompressed size exceeds its ceiling, the sum exceeds ``max_total_bytes``, a
        member over :data:`NPZ_RATIO_FROM` bytes is compressed more than :data:`MAX_NPZ_RATIO` to one,
        a member's size in the zip directory differs from what its ``.npy`` header promises, or a
        member's bytes would run into the zip directory.

    Notes
    -----
    An ``.npy`` member of shape ``s`` and dtype ``d`` holds ``h + prod(s) * d.itemsize`` bytes, ``h``
    its header; the zip directory states the size the member inflates to, and zlib stops there. The
    members' data precede the zip directory: a member of ``c`` stored bytes whose local header
    (30 bytes, its name and extra field) starts at ``o`` must end by the directory's offset.
    """
    total = 0
    for info in zf.infolist():
        name = info.filename.removesuffix(".npy")
        stored = info.compress_type == zipfile.ZIP_STORED and max_stored_bytes is not None
        _check_member_extent(zf, info, prefix, name)
        if stored:
            if info.file_size > max_stored_bytes:
                raise InputError(
                    f"{prefix}: the entry '{name}' is {info.file_size} bytes, more than the "
                    f"{max_stored_bytes} bytes deftransfer reads per entry"
                )
        elif info.file_size > max_entry_bytes:
            raise InputError(
                f"{prefix}: the entry '{name}' inflates to {info.file_size} bytes, more than the "
                f"{max_entry_bytes} bytes deftransfer loads per entry"
            )
        if info.file_size > NPZ_RATIO_FROM and info.file_size > MAX_NPZ_RATIO * max(info.compress_size, 1):
            raise InputError(
                f"{prefix}: the entry '{name}' inflates {info.file_size / max(info.compress_size, 1):.0f} "
                f"times (to {info.file_size} bytes): more than the {MAX_NPZ_RATIO} times a real array "
                "compresses; refusing a zip bomb"
            )
        total += 0 if stored else info.file_size
        if total > max_total_bytes:
            raise InputError(
                f"{prefix}: its entries inflate to more than the {max_total_bytes} bytes deftransfer loads"
            )
        promised = _npy_promise(zf, info, prefix) if info.filename.endswith(".npy") else None
        if promised is not None and promised != info.file_size:
            raise InputError(
                f"{prefix}: the entry '{name}' is {info.file_size} bytes in the zip directory but its "
                f"header promises {promised}: the file is corrupt"
            )


def check_allocation(
    shape: tuple, itemsize: int, prefix: str, what: str, *, max_bytes: int = MAX_ARRAY_BYTES
) -> None:
    """Refuse to allocate an array of ``shape`` whose size comes from counts a file declares, when it
    would exceed ``max_bytes``: the check a reader makes before ``np.empty`` / ``np.zeros``.

    Raises
    ------
    InputError
        ``"{prefix}: {what} would take 240000000000 bytes (10000000000 × 3 × 8), more than the
        2147483648 bytes deftransfer allocates for one array"``.
    """
    count = 1
    for k in shape:
        count *= int(k)
    if count * itemsize > max_bytes:
        dims = " × ".join(str(int(k)) for k in (*shape, itemsize))
        raise InputError(
            f"{prefix}: {what} would take {count * itemsize} bytes ({dims}), more than the {max_bytes} "
            "bytes deftransfer allocates for one array"
        )


def load_npy(data: bytes, prefix: str) -> np.ndarray:
    """The array in the bytes of an ``.npy`` file, once its header has been checked against them.

    Parameters
    ----------
    data : bytes
        The whole file (read with :func:`read_regular`).
    prefix : str
        Start of every message.

    Raises
    ------
    InputError
        Not an ``.npy`` file, an object (pickled) dtype, or a header whose shape and dtype promise
        another number of bytes than follow it (``"… header promises 800000000000 bytes of data,
        the file holds 24"``).
    """
    fh = io.BytesIO(data)
    try:
        version = np.lib.format.read_magic(fh)
        if version == (1, 0):
            shape, fortran, dtype = np.lib.format.read_array_header_1_0(fh)
        elif version in ((2, 0), (3, 0)):
            shape, fortran, dtype = np.lib.format.read_array_header_2_0(fh)
        else:
            raise ValueError(f"format version {version}")
    except ValueError as exc:
        raise InputError(f"{prefix}: not an .npy file ({' '.join(str(exc).split())[:120]})") from None
    if dtype.hasobject:
        raise InputError(f"{prefix}: it holds pickled objects, which are never loaded")
    promised = int(np.prod(shape, dtype=object)) * dtype.itemsize
    held = len(data) - fh.tell()
    if promised != held:
        raise InputError(
            f"{prefix}: its header promises {promised} bytes of data (shape {shape}, {dtype}), the file "
            f"holds {held}: truncated or corrupt"
        )
    A = np.frombuffer(data, dtype=dtype, count=int(np.prod(shape, dtype=object)), offset=fh.tell())
    return A.reshape(shape, order="F" if fortran else "C")


#: Bytes of JSON text :func:`json_depth` scans at a time (its working arrays are a few times this).
_JSON_CHUNK = 1 << 20


def json_depth(text: str | bytes, *, chunk: int = _JSON_CHUNK) -> int:
    """The deepest nesting of arrays and objects in JSON text (strings skipped), without parsing it.

    Scanned with numpy ``chunk`` bytes at a time (linear time, memory bounded by the chunk, whatever
    the text holds: millions of short strings cost no more than one long one).

    Notes
    -----
    A quote starts or ends a string unless an odd number of backslashes precedes it; a bracket
    (``[``, ``{`` up, ``]``, ``}`` down) counts only outside strings, where the parity of the
    unescaped quotes before it is even. The depth is the largest running sum of those steps. Each
    chunk carries over the depth, whether it ends inside a string and its trailing backslashes.

    >>> json_depth('{"a": [1, [2, "]]]"]]}')
    3
    """
    raw = text.encode("utf-8", "surrogatepass") if isinstance(text, str) else text
    depth = best = 0
    in_string = False
    backslashes = 0  # backslashes right before the chunk
    for start in range(0, len(raw), chunk):
        a = np.frombuffer(raw, np.uint8, min(chunk, len(raw) - start), start)
        idx = np.arange(a.size, dtype=np.int64)
        last_other = np.maximum.accumulate(np.where(a != 92, idx, -1))  # last non-backslash at or before
        before = np.empty(a.size, np.int64)  # backslashes right before each byte
        before[0] = backslashes
        before[1:] = idx[:-1] - last_other[:-1]
        before[1:][last_other[:-1] < 0] += backslashes
        quote = (a == 34) & (before % 2 == 0)
        inside = (np.cumsum(quote) + in_string) % 2 == 1  # at a bracket: the quotes before it
        step = (a == 91).astype(np.int64) + (a == 123) - (a == 93) - (a == 125)
        step[inside] = 0
        run = depth + np.cumsum(step)
        best = max(best, int(run.max()))
        depth = int(run[-1])
        in_string = bool((np.count_nonzero(quote) + in_string) % 2)
        backslashes = int(before[-1]) + 1 if a[-1] == 92 else 0
    return best


def json_loads_bounded(text: str, name: str, *, max_depth: int = MAX_JSON_DEPTH) -> Any:
    """``json.loads(text)``, refusing text nested deeper than ``max_depth`` before parsing it.

    Raises
    ------
    InputError
        ``"{name}: not valid JSON: nested N deep, more than the M levels deftransfer reads"``.
    json.JSONDecodeError
        As ``json.loads`` (the caller words it, with the line).
    """
    depth = json_depth(text)
    if depth > max_depth:
        raise InputError(
            f"{name}: not valid JSON: nested {depth} deep, more than the {max_depth} levels deftransfer reads"
        )
    return json.loads(text)


def _compose_node(self, parent, index):  # PyYAML's signature
    """``compose_node`` of the no-alias loader: refuses aliases (``*name``), so no expansion bomb can
    be built, and nesting deeper than :data:`MAX_JSON_DEPTH`."""
    import yaml

    event = self.peek_event()
    if isinstance(event, yaml.AliasEvent):
        raise yaml.composer.ComposerError(
            None, None, "aliases (*name) are not accepted in deftransfer files", event.start_mark
        )
    if self._depth >= MAX_JSON_DEPTH:
        raise yaml.composer.ComposerError(
            None, None, f"nested more than {MAX_JSON_DEPTH} levels deep", event.start_mark
        )
    self._depth += 1
    try:
        return yaml.SafeLoader.compose_node(self, parent, index)
    finally:
        self._depth -= 1


#: The no-alias loader class, made on first use (PyYAML is imported only by the readers that need it).
_LOADER: list[type] = []


def _no_alias_loader() -> type:
    """``yaml.SafeLoader`` with :func:`_compose_node`."""
    if not _LOADER:
        import yaml

        _LOADER.append(
            type("_NoAliasLoader", (yaml.SafeLoader,), {"_depth": 0, "compose_node": _compose_node})
        )
    return _LOADER[0]


def yaml_load_no_aliases(text: str) -> Any:
    """``yaml.safe_load(text)`` with aliases and deep nesting refused (``yaml.YAMLError`` with the line).

    >>> yaml_load_no_aliases("markers: ['1:2']")
    {'markers': ['1:2']}
    """
    import yaml

    return yaml.load(text, Loader=_no_alias_loader())  # noqa: S506 - a SafeLoader subclass
