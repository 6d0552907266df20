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

import json
import os
import re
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


def check_npz_members(
    zf: zipfile.ZipFile,
    prefix: str,
    *,
    max_entry_bytes: int = MAX_NPZ_ENTRY_BYTES,
    max_total_bytes: int = MAX_NPZ_TOTAL_BYTES,
) -> None:
    """Refuse an ``.npz`` archive whose members would inflate beyond what they promise or the ceilings.

    Only the zip directory and the first bytes of each member (its ``.npy`` header) are decompressed.

    Parameters
    ----------
    zf : zipfile.ZipFile
        The open archive.
    prefix : str
        Start of every message.
    max_entry_bytes, max_total_bytes : int
        Ceilings on one member's and on all members' uncompressed size.

    Raises
    ------
    InputError
        If a member's uncompressed size exceeds ``max_entry_bytes``, the sum exceeds
        ``max_total_bytes``, a member over :data:`NPZ_RATIO_FROM` bytes is compressed more than
        :data:`MAX_NPZ_RATIO` to one, or a member's size in the zip directory differs from what its ``.npy``
        header promises.

    Notes
    -----
    An ``.npy`` member of shape ``s`` and dtype ``d`` holds ``h + prod(s) * d.itemsize`` bytes, ``h``
    its header; the zip directory states the size the member inflates to, and zlib stops there.
    """
    total = 0
    for info in zf.infolist():
        name = info.filename.removesuffix(".npy")
        if info.file_size > max_entry_bytes:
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
        total += info.file_size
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


_JSON_STRING = re.compile(rb'"(?:[^"\\]|\\.)*"', re.S)


def json_depth(text: str | bytes) -> int:
    """The deepest nesting of arrays and objects in JSON text (strings skipped), without parsing it.

    >>> json_depth('{"a": [1, [2, "]]]"]]}')
    3
    """
    raw = text.encode("utf-8", "surrogatepass") if isinstance(text, str) else text
    a = np.frombuffer(_JSON_STRING.sub(b'""', raw), np.uint8)
    step = np.isin(a, (91, 123)).astype(np.int64) - np.isin(a, (93, 125))
    return int(np.cumsum(step).max(initial=0))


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
