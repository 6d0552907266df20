"""One validation layer: turn user input into clean arrays or raise a clear error.

Every public function of the toolkit passes its inputs through these helpers, so the same input gets
the same message from the API and from the command line. The errors are subclasses of ``ValueError``
(and ``OSError`` for files) so that callers can catch them in the usual way; the CLI turns any
:class:`DeftransferError` into one line on stderr and exit code 2.
"""

from __future__ import annotations

import warnings

import numpy as np

from .errors import DeftransferError, InputError

__all__ = [
    "DeftransferError",
    "InputError",
    "whole_numbers",
    "as_vertices",
    "as_faces",
    "as_mesh",
    "as_index_pairs",
    "as_poses",
    "MAX_COORDINATE",
    "check_coordinate_range",
    "MIN_POSE_SCALE",
    "check_pose_scale",
    "MAX_FLOAT32",
    "check_float32_range",
    "check_set_float32_range",
]


_ComplexWarning = getattr(np, "exceptions", np).ComplexWarning


def whole_numbers(A) -> np.ndarray:
    """Where the entries of a numeric array are whole numbers: the one integrality test of the toolkit.

    Parameters
    ----------
    A : array_like
        Any array or scalar.

    Returns
    -------
    ndarray of bool, the shape of ``A``
        Every entry of an integer array; for a float array the finite entries with no fractional part;
        no entry of any other dtype (bool, complex, strings, objects).

    Notes
    -----
    A float ``a`` is whole when ``isfinite(a)`` and ``a == round(a)``. Range limits (int64, the 2**53
    of exact float64 integers, non-negative indices) are the callers' to add.

    Examples
    --------
    >>> whole_numbers(np.array([1.0, 1.5, np.inf, -3.0])).tolist()
    [True, False, False, True]
    >>> bool(whole_numbers(7)), bool(whole_numbers(True))
    (True, False)
    """
    A = np.asarray(A)
    if A.dtype.kind in "iu":
        return np.ones(A.shape, bool)
    if A.dtype.kind == "f":
        return np.isfinite(A) & (A == np.round(A))
    return np.zeros(A.shape, bool)


def _as_float64(X, name: str) -> np.ndarray:
    """``np.asarray(X, float64)``, refusing complex numbers (numpy would drop their imaginary part
    with only a warning)."""
    if isinstance(X, np.ndarray):  # the common case, without touching the warning filters
        if X.dtype.kind == "c":
            raise InputError(f"{name} should hold real numbers, got complex ones ({X.dtype})")
        return np.asarray(X, dtype=np.float64)
    with warnings.catch_warnings():
        warnings.simplefilter("error", _ComplexWarning)
        try:
            return np.asarray(X, dtype=np.float64)
        except _ComplexWarning:
            raise InputError(f"{name} should hold real numbers, got complex ones") from None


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
        A = _as_float64(V, name)
    except InputError:
        raise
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
    try:
        A = np.asarray(F)
    except (TypeError, ValueError) as exc:
        raise InputError(f"{name} should be an (m, 3) array of vertex indices: {exc}") from None
    if A.ndim != 2 or A.shape[1] != 3:
        raise InputError(f"{name} should have shape (m, 3) (triangles), got {A.shape}")
    if A.shape[0] == 0:
        raise InputError(f"{name} is empty: it has no faces")
    if not whole_numbers(A).all():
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
        A = _as_float64(P, name)
    except InputError:
        raise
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
    try:
        A = np.asarray(P)
    except (TypeError, ValueError) as exc:
        raise InputError(f"{name} should be a (k, 2) array of indices: {exc}") from None
    if A.ndim != 2 or A.shape[1] != 2:
        raise InputError(f"{name} should have shape (k, 2), got {A.shape}")
    if A.shape[0] == 0:
        raise InputError(f"{name} is empty")
    if not whole_numbers(A).all():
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


#: Largest coordinate magnitude the solvers accept. Beyond it the squared edge lengths and the cross
#: products behind the fourth vertex (Sumner & Popović 2004, eq. 1) overflow float64:
#: ``|e|² < 1.8e308`` needs ``|e| < 1.3e154``.
MAX_COORDINATE = 1e150


def check_coordinate_range(V, name: str = "V") -> None:
    """Raise :class:`InputError` if a coordinate of ``V`` exceeds :data:`MAX_COORDINATE` in magnitude.

    Parameters
    ----------
    V : array_like (n, 3) or (T, n, 3)
        Finite vertex positions (one mesh, or a batch of poses).
    name : str
        What ``V`` is, used at the start of the message (a file name, "source", ...).

    Raises
    ------
    InputError
        ``"pose.obj has coordinates as large as 1e+200 (first: vertex 3); ..."``.
    """
    A = np.asarray(V, dtype=np.float64)
    if A.size == 0 or max(float(A.max()), -float(A.min())) <= MAX_COORDINATE:
        return  # the common case: two passes over the array, no temporary
    A = np.abs(A)
    big = A > MAX_COORDINATE
    if big.any():
        where = [int(x) for x in np.argwhere(big.any(axis=-1))[0]]
        at = f"pose {where[0]}, vertex {where[1]}" if len(where) == 2 else f"vertex {where[0]}"
        raise InputError(
            f"{name} has coordinates as large as {float(np.nanmax(A)):.3g} (first: {at}); deftransfer works "
            f"with coordinates up to {MAX_COORDINATE:g} in magnitude (beyond, its products overflow): "
            "rescale the mesh"
        )


#: Largest magnitude a float32 holds (about 3.4e38): the limit of the formats that store float32
#: coordinates (USD ``point3f``, glTF accessors); beyond, a value is stored as infinity.
MAX_FLOAT32 = float(np.finfo(np.float32).max)


def check_float32_range(A, prefix: str, what: str = "vertex", outer: str = "frame") -> None:
    """Raise :class:`InputError` if a value of ``A`` is beyond what float32 holds.

    Parameters
    ----------
    A : array_like (n, 3) or (T, n, 3)
        Finite coordinates a float32 format is about to store.
    prefix : str
        Start of the message, e.g. ``"cannot write s.usdc"``.
    what, outer : str
        What the rows and, for a stack, the leading index are called ("vertex", "frame").

    Raises
    ------
    InputError
        ``"cannot write s.usdc: frame 1, vertex 3 has a coordinate of 1e+50, beyond the float32 range
        of the format (±3.4e+38)"``.

    Notes
    -----
    A value is refused when ``|a| > MAX_FLOAT32``; the few values within half a float32 ulp above it
    (which round to ``MAX_FLOAT32``) are refused with them.
    """
    A = np.asarray(A, dtype=np.float64)
    if A.size == 0 or max(float(A.max()), -float(A.min())) <= MAX_FLOAT32:
        return
    big = np.abs(A) > MAX_FLOAT32
    where = [int(x) for x in np.argwhere(big.any(axis=-1) if A.ndim > 1 else big)[0]]
    at = f"{outer} {where[0]}, {what} {where[1]}" if len(where) == 2 else f"{what} {where[0]}"
    value = (
        float(A[tuple(where)][np.abs(A[tuple(where)]) > MAX_FLOAT32][0]) if A.ndim > 1 else float(A[where[0]])
    )
    raise InputError(
        f"{prefix}: {at} has a coordinate of {value:.3g}, beyond the float32 range of the format "
        f"(±{MAX_FLOAT32:.2g})"
    )


def check_set_float32_range(V, D, prefix: str) -> None:
    """:func:`check_float32_range` for a blendshape set: its neutral ``V`` (n, 3), its offsets ``D``
    (S, n, 3) and its shapes ``V + D``, each of which a float32 format stores or a reader rebuilds."""
    check_float32_range(V, f"{prefix}: the neutral")
    check_float32_range(D, f"{prefix}: the offsets", outer="shape")
    check_float32_range(np.asarray(V) + np.asarray(D), f"{prefix}: the shapes", outer="shape")


#: A pose whose extent is below this fraction of its rest pose's extent gets a warning: no real pose
#: shrinks a mesh a millionfold, and far below it the transfer collapses the target to a point.
MIN_POSE_SCALE = 1e-6


def _extent(V: np.ndarray) -> np.ndarray:
    """The largest side of the bounding box of each mesh in ``V`` (n, 3) or (T, n, 3)."""
    return (V.max(axis=-2) - V.min(axis=-2)).max(axis=-1)


def check_pose_scale(X, V_rest, names=None) -> int:
    """Warn (one line) when poses are far smaller than their rest pose.

    Parameters
    ----------
    X : array_like (T, n, 3)
        Finite poses.
    V_rest : array_like (n, 3)
        The rest pose they deform.
    names : sequence of str, optional
        The poses' names (file names) for the message.

    Returns
    -------
    int
        How many poses were warned about.

    Notes
    -----
    The extent of a mesh is the largest side of its bounding box, ``max_k (max_i V_ik − min_i V_ik)``; pose ``t`` is flagged when
    ``extent(X_t) < MIN_POSE_SCALE · extent(V_rest)``.

    Examples
    --------
    >>> import warnings
    >>> V = np.eye(3)
    >>> with warnings.catch_warnings(record=True) as w:
    ...     warnings.simplefilter("always")
    ...     check_pose_scale(np.stack([V, 1e-20 * V]), V, ["a.obj", "b.obj"])
    1
    >>> str(w[0].message).split(";")[0]
    'b.obj is 1e-20 times the size of the rest pose'
    """
    X = np.asarray(X, dtype=np.float64)
    rest = float(_extent(np.asarray(V_rest, dtype=np.float64)))
    if X.ndim != 3 or X.shape[0] == 0 or rest == 0:
        return 0
    ratio = _extent(X) / rest
    small = np.flatnonzero(ratio < MIN_POSE_SCALE)
    if small.size:
        i = int(small[0])
        name = names[i] if names is not None else f"pose {i}"
        more = f" (and {small.size - 1} more poses)" if small.size > 1 else ""
        warnings.warn(
            f"{name} is {ratio[i]:.3g} times the size of the rest pose{more}; far below "
            f"{MIN_POSE_SCALE:g} the transferred pose collapses towards a point: is the pose in other units?",
            UserWarning,
            stacklevel=2,
        )
    return int(small.size)
