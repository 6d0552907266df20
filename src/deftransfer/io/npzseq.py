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
import zipfile
from typing import Any

import numpy as np

from .._checks import as_mesh
from ..errors import InputError
from ._atomic import add_output_kind, atomic_write

__all__ = ["SEQUENCE_FORMAT", "OUTPUT_KIND", "read_npz_sequence", "write_npz_sequence", "default_names"]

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


def check_names(names: Any, T: int, shown: str, what: str = "frame") -> list[str]:
    """``names`` as a list of ``T`` distinct, non-empty strings, or an InputError naming ``shown``."""
    names = [str(s) for s in names]
    if len(names) != T:
        raise InputError(f"{shown}: {len(names)} {what} names for {T} {what}s")
    if any(not s or s != s.strip() or "/" in s or "\\" in s or "\n" in s for s in names):
        bad = next(s for s in names if not s or s != s.strip() or "/" in s or "\\" in s or "\n" in s)
        raise InputError(f"{shown}: {what} name {bad!r} is empty, has surrounding spaces or a path separator")
    if len(set(names)) != len(names):
        dup = next(s for s in names if names.count(s) > 1)
        raise InputError(f"{shown}: {what} name {dup!r} appears twice")
    return names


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
    arrays = {
        "format": np.array(SEQUENCE_FORMAT),
        "points": X,
        "faces": F,
        "names": np.array(names, dtype=str),
        "fps": np.array(float(fps)),
        "start": np.array(float(start_frame)),
        "meta": np.array(json.dumps(meta or {}, default=str)),
    }
    with atomic_write(shown, "wb") as f:
        np.savez(f, **arrays)


def _entries(shown: str) -> dict[str, np.ndarray]:
    """Every array of the archive (no pickles), or an InputError saying why it is not readable."""
    try:
        with np.load(shown, allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
    except FileNotFoundError:
        raise InputError(f"cannot read sequence {shown}: no such file") from None
    except IsADirectoryError:
        raise InputError(f"cannot read sequence {shown}: it is a folder") from None
    except (ValueError, OSError, zipfile.BadZipFile, EOFError) as exc:
        msg = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        if "pickle" in msg.lower():
            msg = "it holds pickled objects, which are never loaded"
        raise InputError(f"cannot read sequence {shown}: not a numpy .npz archive ({msg})") from None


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
    if "meta" in z:
        try:
            info["meta"] = json.loads(str(z["meta"].reshape(-1)[0]))
        except (ValueError, IndexError):
            raise InputError(f"cannot read sequence {shown}: 'meta' is not a JSON string") from None
    return X, F, names, info
