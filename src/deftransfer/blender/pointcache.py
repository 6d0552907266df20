"""PC2 point caches: the per-frame vertex positions a Mesh Cache modifier plays back.

The add-on writes an animated target as one PC2 file (the format of 3ds Max's Point Cache 2, which
Blender's Mesh Cache modifier reads) rather than MDD: PC2 stores little-endian float32, which is
Blender's own vertex type on every platform it runs on, so a frame is written as it is held; its
header carries the first frame and the sampling (one sample per frame), so the file says which
scene frames it covers; MDD is big-endian and stores each frame's time in seconds, which ties the
file to the frame rate at the time of writing.

The layout (all little-endian)::

    char[12]  "POINTCACHE2\\0"
    int32     version (1)
    int32     number of points n
    float32   first frame
    float32   frames per sample (1.0)
    int32     number of samples T
    float32   T × n × 3 positions, frame after frame

This module needs numpy only (no ``bpy``), so its tests run anywhere.

Examples
--------
>>> import numpy as np, tempfile, os
>>> X = np.arange(2 * 3 * 3, dtype=np.float32).reshape(2, 3, 3)
>>> path = os.path.join(tempfile.mkdtemp(), "a.pc2")
>>> write_pc2(path, X, start=5)
>>> cache = read_pc2(path)
>>> cache.start, cache.rate, cache.frames.shape, bool((cache.frames == X).all())
(5.0, 1.0, (2, 3, 3), True)
"""

from __future__ import annotations

import os
import struct
from dataclasses import dataclass

import numpy as np

from ..errors import InputError
from ..io import atomic_write

__all__ = ["PC2_MAGIC", "PointCache", "write_pc2", "read_pc2"]

PC2_MAGIC = b"POINTCACHE2\0"
_HEADER = struct.Struct("<12siiffi")


@dataclass(frozen=True, eq=False)
class PointCache:
    """A PC2 file's content.

    Attributes
    ----------
    frames : (T, n, 3) float32
    start : float
        The frame of the first sample.
    rate : float
        Frames per sample.
    """

    frames: np.ndarray
    start: float
    rate: float


def write_pc2(path: str | os.PathLike, frames, start: float = 1.0, rate: float = 1.0) -> None:
    """Write per-frame vertex positions as a PC2 file, atomically.

    Parameters
    ----------
    path : str or os.PathLike
    frames : (T, n, 3) array_like
        Positions, stored as float32.
    start : float
        The frame of the first sample (stored in the header).
    rate : float
        Frames per sample.

    Raises
    ------
    InputError
        If ``frames`` is not a non-empty (T, n, 3) array of finite numbers.
    """
    X = np.asarray(frames)
    if X.ndim != 3 or X.shape[2] != 3 or X.shape[0] == 0 or X.shape[1] == 0:
        raise InputError(f"point cache {os.fspath(path)}: frames should have shape (T, n, 3), got {X.shape}")
    X = np.ascontiguousarray(X, dtype="<f4")
    if not np.isfinite(X).all():
        raise InputError(f"point cache {os.fspath(path)}: the frames hold non-finite positions")
    header = _HEADER.pack(PC2_MAGIC, 1, X.shape[1], float(start), float(rate), X.shape[0])
    with atomic_write(path, "wb") as fh:
        fh.write(header)
        fh.write(X.tobytes())


def read_pc2(path: str | os.PathLike) -> PointCache:
    """Read a PC2 file (the layout in the module's docstring), checking its header against its size.

    Raises
    ------
    InputError
        A missing file, a wrong magic or version, or a size that does not match the header.
    """
    shown = os.fspath(path)
    try:
        with open(shown, "rb") as fh:
            data = fh.read()
    except OSError as exc:
        raise InputError(f"cannot read point cache {shown}: {exc.strerror or exc}") from None
    if len(data) < _HEADER.size:
        raise InputError(f"cannot read point cache {shown}: {len(data)} bytes, shorter than a PC2 header")
    magic, version, n, start, rate, T = _HEADER.unpack_from(data)
    if magic != PC2_MAGIC or version != 1:
        raise InputError(f"cannot read point cache {shown}: not a PC2 version 1 file")
    expected = _HEADER.size + 12 * n * T
    if n < 0 or T < 0 or len(data) != expected:
        raise InputError(
            f"cannot read point cache {shown}: the header announces {T} samples of {n} points "
            f"({expected} bytes), the file has {len(data)} bytes"
        )
    X = np.frombuffer(data, dtype="<f4", offset=_HEADER.size).reshape(T, n, 3).astype(np.float32)
    return PointCache(X, float(start), float(rate))
