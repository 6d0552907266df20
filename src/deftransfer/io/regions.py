"""Per-vertex region files of a transfer: index lists (rest masks, rigid parts, pins, stabilisation
sets) and per-vertex scalars (weights), as text (whitespace separated, ``#`` comments) or ``.npy``.

Both are read through the package's input policy (:mod:`._input`): regular files only, at most
:data:`~._input.MAX_INPUT_BYTES`, an ``.npy`` header checked against the bytes that follow it before
anything is allocated; indices are range-checked as the numbers they are in the file (never after a
cast that could wrap them).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from ..errors import InputError
from ._input import load_npy, read_regular

__all__ = ["read_index_file", "read_scalar_file", "read_regions"]


def _read(path: Path, what: str) -> bytes:
    """The file's bytes through :func:`~._input.read_regular`, failures worded with the file."""
    prefix = f"cannot read {what} file {path}"
    try:
        return read_regular(path, prefix)
    except FileNotFoundError:
        raise InputError(f"{prefix}: no such file") from None
    except IsADirectoryError:
        raise InputError(f"{prefix}: it is a folder, not a file") from None
    except OSError as exc:
        raise InputError(f"{prefix}: {exc.strerror or exc}") from None


def _read_number_lines(path: Path, what: str) -> list[tuple[int, str]]:
    """The whitespace-separated words of a text file (``#`` starts a comment) with their line numbers."""
    try:
        text = _read(path, what).decode("utf-8")
    except UnicodeDecodeError:
        raise InputError(f"{path}: {what} file is not text (expected numbers, one or more a line)") from None
    words = []
    for line_no, line in enumerate(text.splitlines(), 1):
        words += [(line_no, w) for w in line.split("#", 1)[0].split()]
    if not words:
        raise InputError(f"{path}: {what} file holds no numbers")
    return words


def _load_npy(path: Path, what: str) -> np.ndarray:
    a = load_npy(_read(path, what), f"{path}: cannot read {what} file as .npy")
    if a.ndim != 1 or a.size == 0:
        raise InputError(f"{path}: {what} should be a non-empty 1-D array, got shape {a.shape}")
    return a


def _out_of_range(where: str, value: int, n: int) -> InputError:
    return InputError(f"{where}: vertex index {value} out of range: the target has {n} vertices (0..{n - 1})")


def read_index_file(path, n: int, what: str = "index") -> np.ndarray:
    """Vertex indices from a hand-written or exported list: ``.txt`` (whitespace separated, ``#``
    comments) or ``.npy`` (1-D integers). Checked against ``n`` vertices; sorted, unique (k,) int64.

    Raises
    ------
    InputError
        Unreadable file (a FIFO, a device, a folder: not a regular file), an ``.npy`` whose header
        promises other bytes than it holds, a word that is not an integer (with its line), an index
        out of range (shown as written: ``99999999999999999999999``, ``9223372036854775813``).
    """
    path = Path(path)
    if path.suffix.lower() == ".npy":
        a = _load_npy(path, what)
        if not np.issubdtype(a.dtype, np.integer):
            raise InputError(f"{path}: {what} file should hold integers, got dtype {a.dtype}")
        out = (a >= n) if a.dtype.kind == "u" else (a < 0) | (a >= n)  # compared in the file's own type
        if out.any():
            raise _out_of_range(str(path), int(a[np.argmax(out)]), n)
        return np.unique(a.astype(np.int64))
    words = _read_number_lines(path, what)
    idx = np.empty(len(words), np.int64)
    for k, (line_no, w) in enumerate(words):
        try:
            v = int(w)
        except ValueError:
            raise InputError(f"{path}, line {line_no}: {w!r} is not a vertex index") from None
        if not 0 <= v < n:
            raise _out_of_range(f"{path}, line {line_no}", v, n)
        idx[k] = v
    return np.unique(idx)


def read_scalar_file(path, n: int, what: str = "weight") -> np.ndarray:
    """One number per vertex (or per face): ``.txt`` (whitespace separated, ``#`` comments) or
    ``.npy`` (1-D, no pickles). Returns (len,) float64; the length is checked by the caller."""
    path = Path(path)
    if path.suffix.lower() == ".npy":
        a = _load_npy(path, what)
        if not (np.issubdtype(a.dtype, np.integer) or np.issubdtype(a.dtype, np.floating)):
            raise InputError(f"{path}: {what} file should hold numbers, got dtype {a.dtype}")
        w = a.astype(np.float64)
    else:
        words = _read_number_lines(path, what)
        w = np.empty(len(words))
        for k, (line_no, word) in enumerate(words):
            try:
                w[k] = float(word)
            except ValueError:
                raise InputError(f"{path}, line {line_no}: {word!r} is not a number") from None
    if w.size != n:
        raise InputError(f"{path}: {w.size} {what}s, but the target has {n} vertices (one a vertex)")
    if not np.all(np.isfinite(w)) or np.any(w <= 0):
        raise InputError(f"{path}: {what}s should be finite and > 0 (hold a region at rest with --rest-mask)")
    return w


def read_regions(regions, n_src: int, n_tgt: int):
    """The region inputs with every file read and checked against the meshes.

    Parameters
    ----------
    regions : deftransfer.options.Regions or None
        Arrays and / or file names.
    n_src, n_tgt : int
        Vertex counts of the source (for ``stabilize``) and the target (everything else).

    Returns
    -------
    deftransfer.options.Regions
        The same inputs, files replaced by their arrays (index files: sorted unique int64; weights:
        one positive number per target vertex).

    Raises
    ------
    InputError
        An unreadable file, a bad word (with its line), an index out of range, a weight count that is
        not the target's vertex count.
    """
    from dataclasses import replace

    from ..options import Regions

    if regions is None:
        return Regions()
    read = {}
    for name, path in regions.files().items():
        if name == "weights":
            read[name] = read_scalar_file(path, n_tgt)
        elif name == "stabilize":
            read[name] = read_index_file(path, n_src, "stabilize")
        elif name != "rigid_masks" and not name.startswith("rigid_masks["):
            read[name] = read_index_file(path, n_tgt, name.replace("_", " "))
    masks = tuple(
        read_index_file(m, n_tgt, "rigid mask") if isinstance(m, (str, os.PathLike)) else m
        for m in regions.rigid_masks
    )
    return replace(regions, **read, rigid_masks=masks)
