"""Mesh formats by file extension: the one registry :func:`read_mesh` and :func:`write_mesh` consult."""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any, Literal

import numpy as np

from .._checks import InputError, as_mesh
from . import obj, off, ply
from ._atomic import PathLike
from ._text import _read_bytes


@dataclasses.dataclass(frozen=True)
class _MeshFormat:
    """How to read and write one mesh format (see the package docstring for the two signatures)."""

    read: Callable[[bytes, str, str], tuple[np.ndarray, np.ndarray]]
    write: Callable[..., None]
    #: Whether the format stores vertex normals: its writer then takes them as a fourth argument,
    #: (n, 3) unit vectors or None.
    normals: bool = False


#: The mesh formats by lower-case extension, in the order messages list them.
_FORMATS: dict[str, _MeshFormat] = {
    ".obj": _MeshFormat(obj.read_obj, obj.write_obj, normals=True),
    ".off": _MeshFormat(off.read_off, off.write_off),
    ".ply": _MeshFormat(ply.read_ply, ply.write_ply, normals=True),
}

#: Mesh file extensions :func:`read_mesh` and :func:`write_mesh` accept (compared case-insensitively).
MESH_EXTENSIONS = tuple(_FORMATS)
#: Files of sets and sequences :func:`read_mesh` also takes, as the one mesh they hold (a set's
#: neutral, a sequence's rest or first frame): read by path, through their own modules.
SCENE_EXTENSIONS = (".glb", ".gltf", ".usd", ".usda", ".usdc", ".npz")
#: Everything :func:`read_mesh` reads.
READ_MESH_EXTENSIONS = MESH_EXTENSIONS + SCENE_EXTENSIONS


def _extension(shown: str, verb: str) -> str:
    ext = Path(shown).suffix.lower()
    if ext not in _FORMATS and not (verb == "read" and ext in SCENE_EXTENSIONS):
        what = f"unknown extension '{Path(shown).suffix}'" if ext else "no extension"
        also = f"; the mesh of a set or sequence: {', '.join(SCENE_EXTENSIONS)}" if verb == "read" else ""
        raise InputError(f"cannot {verb} mesh {shown}: {what} (accepted: {', '.join(_FORMATS)}{also})")
    return ext


def _scene_mesh(shown: str, ext: str) -> tuple[np.ndarray, np.ndarray]:
    """The mesh a set or sequence file holds (see :func:`read_mesh`)."""
    if ext in (".glb", ".gltf"):
        from .gltf import read_gltf_mesh

        return read_gltf_mesh(shown)
    if ext == ".npz":
        from .npzseq import read_npz_mesh

        return read_npz_mesh(shown)
    from .usd import read_usd_mesh

    return read_usd_mesh(shown)


def read_mesh(
    path: PathLike, *, polygons: Literal["triangulate", "refuse"] = "triangulate"
) -> tuple[np.ndarray, np.ndarray]:
    """Read a triangle mesh from an OBJ, OFF or PLY file, validating everything.

    OBJ: ``v x y z [w]`` lines (extra values such as vertex colours are ignored), ``f`` lines with
    corners ``v``, ``v/vt``, ``v//vn`` or ``v/vt/vn`` and negative (relative) indices; comments and all
    other lines (``vt``, ``vn``, ``g``, ``usemtl``, ...) are ignored. OFF: text OFF/COFF/NOFF with
    optional per-vertex and per-face extras. PLY: ASCII, binary little- and big-endian, with any
    further elements and properties.

    A file that holds a blendshape set or a sequence gives the one mesh it is of, so that it can be
    used wherever a mesh is taken: glTF (``.glb``, ``.gltf``) the primitive's positions (a set's
    neutral; morph targets unread); USD (``.usd``, ``.usda``, ``.usdc``) the mesh's default points (a
    set's neutral, the rest pose a sequence file stores) or, without them, its first time sample;
    ``.npz`` the first frame of a sequence (the format stores no rest pose). These read as what they
    are: float32 for glTF and USD.

    Parameters
    ----------
    path : str or os.PathLike
        The file; the format is chosen by the extension (.obj, .off, .ply, or a set or sequence
        extension, any case).
    polygons : {"triangulate", "refuse"}
        What to do with faces of more than 3 vertices: split them with a fan around their first
        vertex and emit a :class:`UserWarning` saying how many were split, or raise.

    Returns
    -------
    V : ndarray (n, 3) float64, C-contiguous
        Vertex positions.
    F : ndarray (m, 3) int64, C-contiguous
        Triangles, 0-based vertex indices.

    Raises
    ------
    InputError
        If the file does not exist, has an unknown extension, is empty, has no vertices or no faces, is
        truncated or garbled (with the line number for the text formats), has a NaN or infinite
        coordinate, a face index out of range, a face of fewer than 3 vertices, or (with
        ``polygons="refuse"``) a face that is not a triangle. Every message names the file.
    """
    if polygons not in ("triangulate", "refuse"):
        raise InputError(f"polygons should be 'triangulate' or 'refuse', got {polygons!r}")
    shown = os.fspath(path)
    ext = _extension(shown, "read")
    if ext in SCENE_EXTENSIONS:
        return _scene_mesh(shown, ext)
    data, shown = _read_bytes(shown, "mesh")
    if not data.strip():
        raise InputError(f"cannot read mesh {shown}: the file is empty: it has no vertices")
    try:
        return _FORMATS[ext].read(data, shown, polygons)
    except MemoryError:
        raise InputError(
            f"cannot read mesh {shown}: not enough memory to parse its {len(data)} bytes"
        ) from None


def write_mesh(path: PathLike, V: Any, F: Any, *, normals: bool = True) -> None:
    """Write a triangle mesh as OBJ, OFF or PLY (by extension), atomically and losslessly.

    Coordinates are written with 17 significant digits (``%.17g``), so reading the file back gives
    bit-identical float64 values; PLY is written as binary little-endian with double coordinates and
    int32 indices (also exact). The file is written via :func:`atomic_write`: either the complete file
    appears or nothing changes. ``V`` and ``F`` are not modified.

    Parameters
    ----------
    path : str or os.PathLike
        Output file; .obj, .off or .ply (any case).
    V : array_like (n, 3)
        Vertex positions.
    F : array_like (m, 3)
        Triangles, 0-based vertex indices.
    normals : bool
        Also write smooth vertex normals (:func:`deftransfer.geometry.vertex_normals`, angle-weighted)
        where the format holds them: OBJ ``vn`` lines (faces ``f a//a b//b c//c``), PLY ``nx ny nz``.
        OFF never carries them. Without normals viewers shade the mesh flat (or compute their own).

    Raises
    ------
    InputError
        If the extension is unknown, the mesh is invalid (shape, NaN/Inf coordinate, index out of
        range), or the output folder does not exist or is not writable. Nothing is written then.
    """
    shown = os.fspath(path)
    ext = _extension(shown, "write")
    try:
        V, F = as_mesh(V, F)
    except InputError as exc:
        raise InputError(f"cannot write mesh {shown}: {exc}") from None
    fmt = _FORMATS[ext]
    if not fmt.normals:
        fmt.write(shown, V, F)
        return
    from ..geometry import vertex_normals

    fmt.write(shown, V, F, vertex_normals(V, F) if normals else None)
