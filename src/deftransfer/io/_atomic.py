"""Writing files all-or-nothing, and the policy for which output paths may be written.

Every writer of the package goes through :func:`atomic_write`; the command line calls
:func:`check_output_path` before a long run so that a bad ``-o`` fails in its first second.
"""

from __future__ import annotations

import contextlib
import itertools
import os
import re
import stat
import tempfile
import zipfile
from collections.abc import Callable, Iterable, Iterator, Sequence
from pathlib import Path
from typing import IO, Any, Literal

from .._checks import InputError
from ._input import file_kind, open_regular

PathLike = str | os.PathLike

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


def name_max(folder: PathLike) -> int:
    """The longest file name, in bytes, the file system holding ``folder`` accepts (NAME_MAX; 255 when
    it cannot be asked)."""
    try:
        n = os.pathconf(os.fspath(folder) or ".", "PC_NAME_MAX")
    except (OSError, ValueError, AttributeError):
        n = -1
    return n if n > 0 else 255


#: Characters no output name may hold: the C0 and C1 controls and DEL (a NUL cannot be in a path at
#: all; the others make names that terminals, shells and other tools show or split wrongly).
_CONTROL_CHARACTERS = re.compile("[\x00-\x1f\x7f-\x9f]")


def check_name_characters(name: str, shown: str) -> None:
    """Refuse an output file name (one path component) with a control character.

    Raises
    ------
    InputError
        ``"cannot write 'a\\x00b.obj': its name holds the control character U+0000"``.
    """
    bad = _CONTROL_CHARACTERS.search(name)
    if bad is not None:
        raise InputError(
            f"cannot write {shown!r}: its name holds the control character U+{ord(bad.group()):04X}"
        )


def _check_path_text(shown: str) -> None:
    """Refuse an output path with a NUL anywhere or a control character in its file name."""
    if "\x00" in shown:
        raise InputError(f"cannot write {shown!r}: a path cannot hold a NUL character")
    check_name_characters(os.path.basename(shown), shown)


def _check_output_folder(shown: str, target: Path) -> None:
    _check_path_text(shown)
    folder = target.parent
    name = os.fspath(folder) or "."
    if not folder.exists():
        raise InputError(f"cannot write {shown}: folder {name} does not exist")
    if not folder.is_dir():
        raise InputError(f"cannot write {shown}: {name} is not a folder")
    if not os.access(folder, os.W_OK | os.X_OK):
        raise InputError(f"cannot write {shown}: folder {name} is not writable")
    size, limit = len(os.fsencode(target.name)), name_max(folder)
    if size > limit:
        raise InputError(
            f"cannot write {shown}: its name is {size} bytes, more than the {limit} the file system allows"
        )


def _looks_like_npz_correspondence(fh: IO[bytes]) -> bool:
    try:
        with zipfile.ZipFile(fh) as zf:
            return "format.npy" in zf.namelist()
    except (zipfile.BadZipFile, OSError, ValueError, EOFError):
        return False


#: Bytes no text mesh file holds (all control characters but tab, LF, VT, FF, CR).
_BINARY = bytes([*range(0, 9), *range(14, 32), 127])


def _looks_like_mesh(fh: IO[bytes]) -> bool:
    """A PLY (any encoding), or a text file (OBJ, OFF): no control bytes in its first 4 KiB."""
    head = fh.read(4096)
    return head.startswith(b"ply") or not head.translate(None, bytes(sorted(set(range(256)) - set(_BINARY))))


#: What an existing file must look like before an output of that kind replaces it: a test on the
#: file opened for reading (at its start) and the words for messages. :func:`add_output_kind` adds one.
_OUTPUT_KINDS: dict[str, tuple[Callable[[IO[bytes]], bool], str]] = {
    "correspondence": (_looks_like_npz_correspondence, "a correspondence (.npz) file"),
    "json": (lambda fh: fh.read(64).lstrip()[:1] in (b"{", b"["), "a JSON file"),
    "mesh": (_looks_like_mesh, "a mesh file"),
    "png": (lambda fh: fh.read(8) == b"\x89PNG\r\n\x1a\n", "a PNG image"),
}


def add_output_kind(name: str, looks_like: Callable[[IO[bytes]], bool], description: str) -> None:
    """Register a kind of output for ``check_output_path(..., kind=name)``.

    Parameters
    ----------
    name : str
        The kind's name, e.g. ``"gltf"``.
    looks_like : callable
        Takes the existing file opened in binary mode (at its start; read only what you need) and says
        whether it is a file of this kind, which an output of this kind may then replace.
    description : str
        Words for messages, e.g. ``"a glTF file"``.
    """
    _OUTPUT_KINDS[name] = (looks_like, description)


def check_destination(path: PathLike, *, kind: str | None = None, overwrite: bool = False) -> None:
    """Refuse a destination that is not a regular file or is a file of another kind (the output policy).

    The destination itself is examined with ``lstat``: a symbolic link is refused whatever it points
    to (deftransfer never writes through a link, nor replaces one), and so are folders, devices, FIFOs
    and sockets. A regular file that exists may be replaced only by an output of its own ``kind``,
    unless ``overwrite``. A destination that does not exist is fine.

    Parameters
    ----------
    path : str or os.PathLike
        The output file.
    kind : str, optional
        One of ``"correspondence"``, ``"json"``, ``"mesh"``, ``"png"`` or a kind added with
        :func:`add_output_kind`; None checks no content.
    overwrite : bool
        Replace a regular file of another kind too (the command line's ``--overwrite``).

    Raises
    ------
    InputError
        ``"cannot write P: it is a symbolic link (to T); deftransfer never writes through a link ..."``,
        ``"…: it is a folder"``, ``"…: it is a character device, not a regular file; refusing to
        replace it"``, ``"…: it exists and is not a JSON file; refusing to replace it …"``.
    """
    shown = os.fspath(path)
    _check_path_text(shown)
    try:
        st = os.lstat(shown)
    except (FileNotFoundError, NotADirectoryError):
        return  # nothing there (the folder checks report a missing folder)
    except OSError as exc:
        raise InputError(f"cannot write {shown}: {exc.strerror or exc}") from None
    if stat.S_ISLNK(st.st_mode):
        raise InputError(
            f"cannot write {shown}: it is a symbolic link (to {os.readlink(shown)}); deftransfer never "
            "writes through a link: remove it or choose another name"
        )
    if stat.S_ISDIR(st.st_mode):
        raise InputError(f"cannot write {shown}: it is a folder")
    if not stat.S_ISREG(st.st_mode):
        raise InputError(
            f"cannot write {shown}: it is {file_kind(st.st_mode)}, not a regular file; refusing to replace it"
        )
    if kind is None or overwrite or st.st_size == 0:
        return
    looks_like, desc = _OUTPUT_KINDS[kind]
    try:
        with open_regular(shown, f"cannot write {shown}") as fh:
            ok = looks_like(fh)
    except (OSError, InputError):
        return  # unreadable (or swapped): atomic_write replaces the entry without reading it
    if not ok:
        raise InputError(
            f"cannot write {shown}: it exists and is not {desc}; refusing to replace it "
            "(remove it first or choose another name)"
        )


def _same_entry(path: PathLike) -> str:
    """The absolute name of the directory entry ``path`` (links in its folder resolved, not the
    entry itself): two outputs with the same value are the same file."""
    p = Path(os.fspath(path))
    return os.path.join(os.path.realpath(p.parent), p.name)


def check_output_path(
    path: PathLike,
    *,
    inputs: Iterable[PathLike | None] = (),
    kind: str | None = None,
    overwrite: bool = False,
) -> None:
    """Refuse, before any work is done, an output file that cannot or should not be written.

    :func:`atomic_write` makes the same checks when it writes; calling this first lets a long
    computation fail in its first second rather than after its last.

    Parameters
    ----------
    path : str or os.PathLike
        The output file.
    inputs : iterable of str or os.PathLike
        Files the run reads (``None`` entries are ignored); the output may not be one of them, nor a
        link to one.
    kind : str, optional
        If the output exists already and is not empty, it must be this kind of file
        (:func:`check_destination`): a slip of ``-o`` never replaces, say, a mesh with a
        correspondence file.
    overwrite : bool
        Let an output replace an existing regular file of another kind.

    Raises
    ------
    InputError
        If the output's folder does not exist, is not a folder or is not writable, the name is longer
        than the file system allows, the output is one of ``inputs`` (or a link to one), or
        :func:`check_destination` refuses it.
    """
    shown = os.fspath(path)
    _check_path_text(shown)
    real = os.path.realpath(shown)
    for p in inputs:
        if p is not None and os.path.realpath(os.fspath(p)) in (real, _same_entry(shown)):
            raise InputError(
                f"cannot write {shown}: it is also an input ({os.fspath(p)}); choose another name"
            )
    _check_output_folder(shown, Path(shown))
    check_destination(shown, kind=kind, overwrite=overwrite)


def check_folder_outputs(folder: PathLike, file_names: Sequence[str]) -> list[Path]:
    """Refuse, before the first of them is written, files a writer would put into ``folder``.

    For a writer that fills a folder with many files (a blendshape set as mesh files, one mesh per
    frame): every name is checked before any file is written, so that a bad name late in the list
    cannot leave the folder half written.

    Parameters
    ----------
    folder : str or os.PathLike
        The folder (it need not exist yet; an existing entry there must be a folder).
    file_names : sequence of str
        The files' names (one path component each, extension included).

    Returns
    -------
    list of Path
        ``folder / name`` for each name, in order.

    Raises
    ------
    InputError
        ``folder`` exists and is not a folder, or a folder still to be made on its path has a name
        with a control character; a name holds a path separator or a control character,
        is longer (in bytes) than the file system's NAME_MAX, or comes twice; an existing file at a
        name is a link, a folder, a device, a FIFO or a socket (:func:`check_destination`).
    """
    folder = Path(os.fspath(folder))
    if folder.exists() and not folder.is_dir():
        raise InputError(f"cannot write into {folder}: it exists and is not a folder")
    existing = next((a for a in (folder, *folder.parents) if a.is_dir()), Path("."))
    for part in folder.relative_to(existing).parts if folder.is_relative_to(existing) else ():
        check_name_characters(part, os.fspath(folder))  # a folder still to be created
    limit = name_max(existing)
    outputs, seen = [], set()
    for name in file_names:
        out = folder / name
        shown = os.fspath(out)
        if not name or "/" in name or os.sep in name or name in (".", ".."):
            raise InputError(f"cannot write {shown!r}: {name!r} is not a file name")
        _check_path_text(shown)
        size = len(os.fsencode(name))
        if size > limit:
            raise InputError(
                f"cannot write {shown}: its name is {size} bytes, more than the {limit} the file system allows"
            )
        if name in seen:
            raise InputError(f"cannot write {shown}: two outputs have this name")
        seen.add(name)
        check_destination(out)
        outputs.append(out)
    return outputs


def check_outputs(
    outputs: Sequence[tuple[PathLike, str | None]],
    *,
    inputs: Iterable[PathLike | None] = (),
    overwrite: bool = False,
) -> None:
    """:func:`check_output_path` for every output of a command, and no two outputs the same file.

    Parameters
    ----------
    outputs : sequence of (path, kind)
        Every file the command will write (``None`` paths are skipped), with its kind.
    inputs : iterable of path
        Every file the command reads.
    overwrite : bool
        See :func:`check_output_path`.

    Raises
    ------
    InputError
        The first refusal of :func:`check_output_path`, or ``"cannot write B: it is also the output A;
        choose another name"``.
    """
    inputs = [p for p in inputs if p is not None]
    seen: dict[str, str] = {}
    for path, kind in outputs:
        if path is None:
            continue
        shown = os.fspath(path)
        check_output_path(shown, inputs=inputs, kind=kind, overwrite=overwrite)
        key = _same_entry(shown)
        if key in seen:
            raise InputError(f"cannot write {shown}: it is also the output {seen[key]}; choose another name")
        seen[key] = shown


def _temp_prefix(name: str, limit: int) -> str:
    """``.NAME.<pid>-<n>-``, with NAME cut so that the prefix, mkstemp's 8 random characters and
    ``.tmp`` fit in ``limit`` bytes. No other call uses the prefix: if Ctrl-C lands inside mkstemp,
    after it created the file but before it returned the name, the clean-up still finds the file."""
    tag = f".{os.getpid()}-{next(_TMP_COUNTER)}-"
    room = limit - 1 - len(tag) - 8 - len(".tmp")
    stem = os.fsencode(name)[: max(room, 0)].decode("utf-8", "ignore")
    return f".{stem}{tag}"


@contextlib.contextmanager
def atomic_write(
    path: PathLike, mode: Literal["w", "wb"] = "w", *, encoding: str = "utf-8", newline: str | None = "\n"
) -> Iterator[IO[Any]]:
    """Write a file all-or-nothing: yield a temporary file that replaces ``path`` on success.

    The temporary file is created in the target's folder (so the final :func:`os.replace` is atomic),
    flushed and fsync'ed before the replace. If the ``with`` body raises (anything, including
    ``KeyboardInterrupt``), the temporary file is deleted, the target is left as it was and the
    exception propagates. A new file gets the permissions ``open`` would give it (0o666 minus the
    umask); replacing an existing file keeps that file's permissions. The destination must be a
    regular file or absent (:func:`check_destination`, without the content check): a symbolic link,
    device, FIFO or folder is refused, and examined again just before the rename. The temporary name
    is cut to fit the file system's NAME_MAX.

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
        If the target's folder does not exist, is not a folder or is not writable, the target's name
        is longer than NAME_MAX, holds a control character, or the target is a folder, a symbolic
        link, a device, a FIFO or a socket (then nothing is written and the entry is left as it is);
        or writing fails: an ``OSError`` raised by the body or by the flush, fsync or rename (a full
        disk, a quota) becomes ``"cannot write P: No space left on device"``, the temporary file removed.
    """
    if mode not in ("w", "wb"):
        raise InputError(f"atomic_write: mode should be 'w' or 'wb', got {mode!r}")
    shown = os.fspath(path)
    target = Path(shown)
    prefix = _prepare(shown, target, 0)
    fd, tmp = -1, None
    owned = False  # whether a file object has taken over fd (and closes it)
    try:
        fd, tmp = _new_temporary(shown, target, prefix, "")
        if mode == "wb":
            f = os.fdopen(fd, "wb")
        else:
            f = os.fdopen(fd, "w", encoding=encoding, newline=newline)
        owned = True
        with f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        _replace(shown, tmp, target)
    except BaseException as exc:
        if not owned and fd >= 0:
            with contextlib.suppress(OSError):
                os.close(fd)
        _remove_temporary(target.parent, tmp, prefix)
        if isinstance(exc, OSError):
            raise _write_error(shown, exc) from None
        raise
    _sync_folder(target.parent)


def _write_error(shown: str, exc: OSError) -> InputError:
    """What a failed write (a full disk, a quota, an I/O error) says: the file and the reason."""
    return InputError(f"cannot write {shown}: {exc.strerror or exc}")


#: Bytes left free in a temporary name handed to a writer: room for the writer's own temporary name
#: beside it (USD writes ``<name without extension>.XXXXXX`` and renames it onto the path given).
_EXPORT_RESERVE = 8


@contextlib.contextmanager
def atomic_path(path: PathLike, suffix: str = "") -> Iterator[str]:
    """Write a file all-or-nothing through a library that writes only to a path of its own choosing.

    Yields the name of an empty temporary file in the target's folder (ending in ``.tmp`` +
    ``suffix``, so that a writer which picks the format by extension sees it); the body writes that
    file (replacing it, as exporters do, is fine; the name leaves room in NAME_MAX for the writer's
    own temporary name beside it). On success it is fsync'ed and renamed onto
    ``path``, under the same policy as :func:`atomic_write` (permissions, refusal of links, devices
    and folders, examined again just before the rename); if the body raises, the temporary file is
    deleted and ``path`` is left as it was.

    Parameters
    ----------
    path : str or os.PathLike
        The file to write.
    suffix : str
        The temporary name's ending after ``.tmp``, e.g. ``".usdc"``.

    Yields
    ------
    str
        The temporary file's path.

    Raises
    ------
    InputError
        As :func:`atomic_write`; also when the body leaves no file at the temporary path.
    """
    shown = os.fspath(path)
    target = Path(shown)
    prefix = _prepare(shown, target, _EXPORT_RESERVE + len(os.fsencode(suffix)))
    tmp = None
    try:
        fd, tmp = _new_temporary(shown, target, prefix, suffix)
        os.close(fd)
        yield tmp
        try:
            out = os.open(tmp, os.O_RDONLY)
        except FileNotFoundError:
            raise InputError(f"cannot write {shown}: the writer left no file") from None
        try:
            os.fsync(out)
        finally:
            os.close(out)
        with contextlib.suppress(OSError):
            os.chmod(tmp, _file_mode(target))
        _replace(shown, tmp, target)
    except BaseException as exc:
        _remove_temporary(target.parent, tmp, prefix)
        if isinstance(exc, OSError):
            raise _write_error(shown, exc) from None
        raise
    _sync_folder(target.parent)


def _file_mode(target: Path) -> int:
    """The permissions of the file being replaced, or what ``open`` would give a new one."""
    try:
        return stat.S_IMODE(os.stat(target).st_mode)
    except OSError:
        return 0o666 & ~_umask()


def _prepare(shown: str, target: Path, reserve: int) -> str:
    """The checks of the output policy; the prefix of the temporary name (see :func:`_temp_prefix`),
    cut so that the name fits NAME_MAX with ``reserve`` bytes to spare."""
    _check_output_folder(shown, target)
    check_destination(shown)
    return _temp_prefix(target.name, name_max(target.parent) - reserve)


def _new_temporary(shown: str, target: Path, prefix: str, suffix: str) -> tuple[int, str]:
    """A new temporary file beside ``target``, with the permissions the output will have: its
    descriptor and name."""
    try:
        fd, tmp = tempfile.mkstemp(prefix=prefix, suffix=".tmp" + suffix, dir=target.parent)
    except PermissionError:
        folder = os.fspath(target.parent) or "."
        raise InputError(f"cannot write {shown}: folder {folder} is not writable") from None
    with contextlib.suppress(OSError):
        os.chmod(tmp, _file_mode(target))
    return fd, tmp


def _replace(shown: str, tmp: str, target: Path) -> None:
    check_destination(shown)  # a link or device put there while writing is refused, not replaced
    os.replace(tmp, target)


def _remove_temporary(folder: Path, tmp: str | None, prefix: str) -> None:
    """Delete the temporary file (found by its prefix if mkstemp was interrupted before returning)."""
    with contextlib.suppress(OSError):
        if tmp is not None:
            os.unlink(tmp)
        else:
            for name in os.listdir(folder):
                if name.startswith(prefix) and ".tmp" in name:
                    os.unlink(folder / name)


def _sync_folder(folder: Path) -> None:
    """Make the rename itself durable (best effort: not every platform / file system allows it)."""
    with contextlib.suppress(OSError, AttributeError):
        dfd = os.open(folder, os.O_RDONLY)
        try:
            os.fsync(dfd)
        finally:
            os.close(dfd)
