"""Pose sequences: many files of one mesh in different poses, and shell-style patterns naming them."""

from __future__ import annotations

import glob
import os
import re
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any, Literal

import numpy as np

from .._checks import InputError, as_mesh
from ._atomic import PathLike
from ._dispatch import read_mesh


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
        check_same_mesh(shown, V.shape[0], F, n, F_rest, ref)
        out[t] = V
    return out


def _folder_meshes(folder: str) -> list[str]:
    """The mesh files directly in ``folder`` (by extension), sorted naturally; refused when none."""
    from ._dispatch import MESH_EXTENSIONS

    try:
        names = os.listdir(folder)
    except OSError as exc:
        raise InputError(f"cannot read pose folder {folder}: {(exc.strerror or str(exc)).lower()}") from None
    found = [
        os.path.join(folder, n)
        for n in names
        if os.path.splitext(n)[1].lower() in MESH_EXTENSIONS and os.path.isfile(os.path.join(folder, n))
    ]
    if not found:
        raise InputError(f"pose folder {folder} holds no mesh files ({', '.join(MESH_EXTENSIONS)})")
    return sorted(found, key=_natural_key)


def _natural_key(s: str) -> tuple:
    parts = re.split(r"(\d+)", s)
    return tuple((0, int(p), p) if p.isdigit() else (1, 0, p) for p in parts), s


def expand_pose_args(args: Sequence[PathLike]) -> list[Path]:
    """Expand shell-style patterns in a list of pose arguments (for shells that don't expand them).

    An argument that names an existing file is taken as it is, even if it contains ``*``, ``?`` or
    ``[``; a folder stands for the mesh files in it (``.obj``, ``.off``, ``.ply``; not its
    sub-folders); any other argument with such characters is a pattern, expanded with
    :func:`glob.glob`. Folders and patterns are sorted naturally (``frame-2`` before ``frame-10``).
    The order of the arguments is kept.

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
        If no argument is given, a pattern or a folder yields no file, an explicit path does not
        exist, or the same file comes twice (directly or through patterns and folders).
    """
    if not args:
        raise InputError("no pose files given")
    out: list[Path] = []
    seen: dict[str, str] = {}
    for arg in args:
        s = os.fspath(arg)
        if os.path.isdir(s):
            found = _folder_meshes(s)
        elif os.path.exists(s) or not glob.has_magic(s):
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


def check_same_mesh(
    shown: str, n: int, F: np.ndarray, n_rest: int, F_rest: np.ndarray, ref: str, unit: str = "vertices"
) -> None:
    """Raise :class:`InputError` unless a pose (or a sequence's frames) has the rest mesh's vertex
    count and the very same faces, in order.

    ``shown`` names the file, ``ref`` the rest mesh in the messages (``"source rest pose"``),
    ``unit`` the vertex count's unit (``"vertices per frame"`` for a sequence).
    """
    if n != n_rest:
        raise InputError(f"{shown} has {n} {unit} but the {ref} has {n_rest}")
    if F.shape[0] != F_rest.shape[0]:
        raise InputError(f"{shown} has {F.shape[0]} faces but the {ref} has {F_rest.shape[0]}")
    diff = (F != F_rest).any(axis=1)
    if diff.any():
        i = int(np.argmax(diff))
        raise InputError(
            f"{shown}: face {i} is {tuple(F[i].tolist())} but the {ref} has {tuple(F_rest[i].tolist())}"
        )
