"""One validation layer: turn user input into clean arrays or raise a clear error.

Every public function of the toolkit passes its inputs through these helpers, so the same input gets
the same message from the API and from the command line. The errors are subclasses of ``ValueError``
(and ``OSError`` for files) so that callers can catch them in the usual way; the CLI turns any
:class:`DeftransferError` into one line on stderr and exit code 2.
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "DeftransferError",
    "InputError",
    "as_vertices",
    "as_faces",
    "as_mesh",
    "as_index_pairs",
    "as_poses",
]


class DeftransferError(Exception):
    """Base class of every error the toolkit raises on purpose."""


class InputError(DeftransferError, ValueError):
    """User input (an argument, an array, a file's content) is not what was expected."""


def as_vertices(V, name: str = "V", *, n: int | None = None) -> np.ndarray:
    """Return ``V`` as a C-contiguous float64 (n, 3) array, or raise :class:`InputError`.

    Parameters
    ----------
    V : array_like (n, 3)
        Vertex positions.
    name : str
        The argument's name, used in the message.
    n : int, optional
        The expected vertex count.

    Raises
    ------
    InputError
        If the shape is not (n, 3), the array is empty, or a coordinate is NaN or infinite.
    """
    try:
        A = np.asarray(V, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InputError(f"{name} should be an (n, 3) array of numbers: {exc}") from None
    if A.ndim != 2 or A.shape[1] != 3:
        raise InputError(f"{name} should have shape (n, 3), got {A.shape}")
    if A.shape[0] == 0:
        raise InputError(f"{name} is empty: it has no vertices")
    if n is not None and A.shape[0] != n:
        raise InputError(f"{name} should have {n} vertices, got {A.shape[0]}")
    bad = ~np.isfinite(A)
    if bad.any():
        i = int(np.argwhere(bad.any(axis=1))[0, 0])
        raise InputError(
            f"{name} has {int(bad.any(axis=1).sum())} vertices with NaN or Inf coordinates (first: vertex {i})"
        )
    return np.ascontiguousarray(A)


def as_faces(F, n_vertices: int, name: str = "F") -> np.ndarray:
    """Return ``F`` as a C-contiguous int64 (m, 3) array of valid vertex indices, or raise.

    Parameters
    ----------
    F : array_like (m, 3)
        Triangle vertex indices, 0-based.
    n_vertices : int
        Number of vertices the indices refer to.
    name : str
        The argument's name, used in the message.

    Raises
    ------
    InputError
        If the shape is not (m, 3), the array is empty, holds non-integers, or an index is out of range.
    """
    A = np.asarray(F)
    if A.ndim != 2 or A.shape[1] != 3:
        raise InputError(f"{name} should have shape (m, 3) (triangles), got {A.shape}")
    if A.shape[0] == 0:
        raise InputError(f"{name} is empty: it has no faces")
    if not np.issubdtype(A.dtype, np.integer):
        if not np.issubdtype(A.dtype, np.floating) or not np.all(np.isfinite(A)) or np.any(A != np.round(A)):
            raise InputError(f"{name} should hold integer vertex indices, got dtype {A.dtype}")
    A = np.ascontiguousarray(A, dtype=np.int64)
    lo, hi = int(A.min()), int(A.max())
    if lo < 0 or hi >= n_vertices:
        bad = int(np.argwhere((A < 0) | (A >= n_vertices))[0, 0])
        raise InputError(
            f"{name} face {bad} refers to vertex {int(A[bad][(A[bad] < 0) | (A[bad] >= n_vertices)][0])} "
            f"but there are {n_vertices} vertices (valid indices 0..{n_vertices - 1})"
        )
    return A


def as_mesh(V, F, name: str = "mesh") -> tuple[np.ndarray, np.ndarray]:
    """Validate a triangle mesh; return ``(V, F)`` as float64 / int64 C-contiguous arrays."""
    V = as_vertices(V, f"{name} V")
    F = as_faces(F, V.shape[0], f"{name} F")
    return V, F


def as_poses(P, n: int, name: str = "poses") -> tuple[np.ndarray, bool]:
    """Return poses as a (T, n, 3) float64 array and whether the input was a single (n, 3) pose."""
    try:
        A = np.asarray(P, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InputError(f"{name} should be an (n, 3) or (T, n, 3) array of numbers: {exc}") from None
    single = A.ndim == 2
    if single:
        A = A[None]
    if A.ndim != 3 or A.shape[1:] != (n, 3):
        raise InputError(f"{name} should have shape ({n}, 3) or (T, {n}, 3), got {np.asarray(P).shape}")
    if A.shape[0] == 0:
        raise InputError(f"{name} is empty: no poses given")
    bad = ~np.isfinite(A)
    if bad.any():
        t, i = (int(x) for x in np.argwhere(bad.any(axis=2))[0])
        raise InputError(f"{name} has NaN or Inf coordinates (first: pose {t}, vertex {i})")
    return np.ascontiguousarray(A), single


def as_index_pairs(
    P, n_first: int, n_second: int, name: str = "pairs", what=("source", "target")
) -> np.ndarray:
    """Return index pairs as a C-contiguous int64 (k, 2) array with each column in range, or raise.

    Parameters
    ----------
    P : array_like (k, 2)
        Pairs (first index, second index), 0-based.
    n_first, n_second : int
        Number of elements the first and the second column refer to.
    name : str
        The argument's name, used in the message.
    what : tuple of str
        What the columns refer to, e.g. ("source face", "target face").
    """
    A = np.asarray(P)
    if A.ndim != 2 or A.shape[1] != 2:
        raise InputError(f"{name} should have shape (k, 2), got {A.shape}")
    if A.shape[0] == 0:
        raise InputError(f"{name} is empty")
    if not np.issubdtype(A.dtype, np.integer):
        if not np.issubdtype(A.dtype, np.floating) or not np.all(np.isfinite(A)) or np.any(A != np.round(A)):
            raise InputError(f"{name} should hold integer indices, got dtype {A.dtype}")
    A = np.ascontiguousarray(A, dtype=np.int64)
    for col, n_col in ((0, n_first), (1, n_second)):
        bad = (A[:, col] < 0) | (A[:, col] >= n_col)
        if bad.any():
            r = int(np.argmax(bad))
            raise InputError(
                f"{name} row {r} refers to {what[col]} {int(A[r, col])} but there are {n_col} "
                f"(valid 0..{n_col - 1})"
            )
    return A
