"""Sequences and blendshape sets as arrays, whatever file they are in.

- A **sequence** is frames ``X`` (T, n, 3) of one mesh with faces ``F`` and one name per frame. One
  file holds it: ``.npz`` (:mod:`deftransfer.io.npzseq`, float64) or ``.usd`` / ``.usda`` / ``.usdc``
  (:mod:`deftransfer.io.usd`, a time-sampled mesh, float32). :func:`read_sequence`,
  :func:`write_sequence`.
- A **blendshape set** (:class:`BlendshapeSet`) is a neutral mesh plus named shapes, stored as
  deltas from the neutral. It is a folder of mesh files (the neutral is ``neutral.obj`` or the file
  ``neutral=`` names; every other mesh file is a shape named by its stem, in natural order), a glTF
  file with morph targets (:mod:`deftransfer.io.gltf`) or a USD file with ``UsdSkelBlendShape`` prims
  (:mod:`deftransfer.io.usd`). :func:`read_blendshapes`, :func:`write_blendshapes`.

The file's extension chooses the format (compared case-insensitively); for sets, a path with none
of the set extensions is a folder.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .._checks import as_mesh
from ..errors import InputError
from . import gltf, npzseq, usd
from ._atomic import check_folder_outputs
from ._dispatch import MESH_EXTENSIONS, read_mesh, write_mesh
from .gltf import GLTF_EXTENSIONS, read_gltf_blendshapes, write_gltf_blendshapes
from .npzseq import SequenceHeader, check_names, read_npz_sequence, write_npz_sequence
from .poses import _natural_key, check_same_mesh, read_poses
from .usd import (
    DEFAULT_SPARSE_TOL,
    USD_EXTENSIONS,
    read_usd_blendshapes,
    read_usd_sequence,
    write_usd_blendshapes,
    write_usd_sequence,
)

__all__ = [
    "SEQUENCE_EXTENSIONS",
    "SET_EXTENSIONS",
    "DEFAULT_SPARSE_TOL",
    "BlendshapeSet",
    "SequenceHeader",
    "is_sequence_file",
    "read_sequence_header",
    "read_sequence_frames",
    "set_kind",
    "output_kind",
    "load_writer",
    "load_sequence",
    "read_sequence",
    "read_sequence_with_info",
    "write_sequence",
    "read_blendshapes",
    "write_blendshapes",
]

#: Extensions of one-file sequences.
SEQUENCE_EXTENSIONS = (".npz",) + USD_EXTENSIONS
#: Extensions of one-file blendshape sets (anything else is a folder of mesh files).
SET_EXTENSIONS = GLTF_EXTENSIONS + USD_EXTENSIONS


def is_sequence_file(path: str | os.PathLike) -> bool:
    """Whether ``path`` names a one-file sequence (by its extension).

    >>> is_sequence_file("gallop.USDC"), is_sequence_file("horse-01.obj")
    (True, False)
    """
    return Path(os.fspath(path)).suffix.lower() in SEQUENCE_EXTENSIONS


def set_kind(path: str | os.PathLike) -> str:
    """``"gltf"``, ``"usd"`` or ``"folder"``: how a blendshape set at ``path`` is stored.

    >>> set_kind("face.glb"), set_kind("face.usda"), set_kind("face-shapes")
    ('gltf', 'usd', 'folder')
    """
    ext = Path(os.fspath(path)).suffix.lower()
    return "gltf" if ext in GLTF_EXTENSIONS else "usd" if ext in USD_EXTENSIONS else "folder"


def output_kind(path: str | os.PathLike) -> str | None:
    """The output kind (:func:`~deftransfer.io.check_output_path`) of a one-file sequence or set at
    ``path``, by its extension: an existing file there may be replaced only by a file of its kind.
    None for a folder or a mesh file.

    >>> output_kind("gallop.npz"), output_kind("gallop.usdc"), output_kind("face.glb"), output_kind("out")
    ('npz-sequence', 'usd', 'gltf', None)
    """
    ext = Path(os.fspath(path)).suffix.lower()
    if ext == ".npz":
        return npzseq.OUTPUT_KIND
    if ext in USD_EXTENSIONS:
        return usd.OUTPUT_KIND
    return gltf.OUTPUT_KIND if ext in GLTF_EXTENSIONS else None


def load_writer(path: str | os.PathLike) -> None:
    """Import what writing a one-file sequence or set at ``path`` needs (``pxr`` for USD), so that a
    caller can time it apart from the writing; writing imports it anyway.

    Raises
    ------
    MissingDependencyError
        A USD path without the usd-core package.
    """
    if Path(os.fspath(path)).suffix.lower() in USD_EXTENSIONS:
        usd._sdf()


def load_sequence(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray, list[str], dict]:
    """Everything a one-file sequence holds: frames (T, n, 3) float64, faces, names, info.

    ``info`` has ``fps``, ``start_frame`` and ``meta``; see :func:`deftransfer.io.npzseq.read_npz_sequence`
    and :func:`deftransfer.io.usd.read_usd_sequence`.
    """
    shown = os.fspath(path)
    ext = Path(shown).suffix.lower()
    if ext == ".npz":
        return read_npz_sequence(shown)
    if ext in USD_EXTENSIONS:
        return read_usd_sequence(shown)
    raise InputError(f"cannot read sequence {shown}: the extension should be one of {SEQUENCE_EXTENSIONS}")


def read_sequence(
    path: str | os.PathLike, V_rest: Any, F_rest: Any, *, names: tuple[str, str] = ("sequence", "rest pose")
) -> tuple[np.ndarray, list[str]]:
    """Read a one-file sequence of poses of a rest mesh: same vertex count, the very same faces.

    Parameters
    ----------
    path : str or os.PathLike
        ``.npz`` or USD.
    V_rest : (n, 3) float
        Only its vertex count is used.
    F_rest : (m, 3) int
        Every frame must have exactly these triangles.
    names : (str, str)
        How messages call the file and the reference.

    Returns
    -------
    X : (T, n, 3) float64
    frame_names : list of str

    Raises
    ------
    InputError
        The file's own errors, or a vertex count or faces that differ from the rest pose's (the
        message names the file and the first difference).
    """
    X, frame_names, _ = read_sequence_with_info(path, V_rest, F_rest, names=names)
    return X, frame_names


def read_sequence_with_info(
    path: str | os.PathLike, V_rest: Any, F_rest: Any, *, names: tuple[str, str] = ("sequence", "rest pose")
) -> tuple[np.ndarray, list[str], dict]:
    """:func:`read_sequence` plus the file's ``info`` (``fps``, ``start_frame``, ``meta``)."""
    _, ref = names
    V_rest, F_rest = as_mesh(V_rest, F_rest, ref)
    shown = os.fspath(path)
    X, F, frame_names, info = load_sequence(shown)
    check_same_mesh(shown, X.shape[1], F, V_rest.shape[0], F_rest, ref, "vertices per frame")
    return X, frame_names, info


def write_sequence(
    path: str | os.PathLike,
    X: Any,
    F: Any,
    names: Any = None,
    *,
    fps: float = 24.0,
    start_frame: float = 1.0,
    V_rest: Any = None,
    meta: dict | None = None,
) -> None:
    """Write frames (T, n, 3) with their faces to one file, atomically (format from the extension).

    ``.npz``: :func:`deftransfer.io.npzseq.write_npz_sequence` (float64); USD:
    :func:`deftransfer.io.usd.write_usd_sequence` (float32 points, ``V_rest`` as the default points).

    Examples
    --------
    >>> import tempfile, pathlib
    >>> X = np.zeros((3, 3, 3)); X[:, 1, 0] = 1; X[:, 2, 1] = 1; X[:, :, 2] = [[0], [1], [2]]
    >>> p = pathlib.Path(tempfile.mkdtemp()) / "seq.usda"
    >>> write_sequence(p, X, [[0, 1, 2]], fps=30, start_frame=101)
    >>> Y, names = read_sequence(p, X[0], [[0, 1, 2]])
    >>> bool((Y == X).all()), names[0], load_sequence(p)[3]["start_frame"]
    (True, 'frame-0001', 101.0)
    """
    shown = os.fspath(path)
    ext = Path(shown).suffix.lower()
    if ext == ".npz":
        write_npz_sequence(shown, X, F, names, fps=fps, start_frame=start_frame, meta=meta)
    elif ext in USD_EXTENSIONS:
        write_usd_sequence(shown, X, F, names, fps=fps, start_frame=start_frame, V_rest=V_rest, meta=meta)
    else:
        raise InputError(
            f"cannot write sequence {shown}: the extension should be one of {SEQUENCE_EXTENSIONS}"
        )


# ----------------------------------------------------------------------------------------------------
# blendshape sets
# ----------------------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class BlendshapeSet:
    """A neutral mesh and named shapes, stored as deltas from the neutral.

    Attributes
    ----------
    neutral : (n, 3) float64
    F : (m, 3) int64
    deltas : (S, n, 3) float64
        Shape k is ``neutral + deltas[k]``.
    names : list of str
        S distinct names, in the set's order.
    meta : dict
        Provenance read from or written to the file.
    """

    neutral: np.ndarray
    F: np.ndarray
    deltas: np.ndarray
    names: list[str]
    meta: dict = field(default_factory=dict)

    def __post_init__(self):
        V, F = as_mesh(self.neutral, self.F, "blendshape set neutral")
        D = np.ascontiguousarray(self.deltas, dtype=np.float64)
        if D.ndim != 3 or D.shape[1:] != V.shape or D.shape[0] == 0:
            raise InputError(
                f"blendshape deltas should have shape (S, {V.shape[0]}, 3), S ≥ 1, got {D.shape}"
            )
        if not np.isfinite(D).all():
            raise InputError("blendshape deltas have NaN or Inf values")
        object.__setattr__(self, "neutral", V)
        object.__setattr__(self, "F", F)
        object.__setattr__(self, "deltas", D)
        object.__setattr__(self, "names", check_names(self.names, D.shape[0], "blendshape set", "shape"))

    @property
    def shapes(self) -> np.ndarray:
        """(S, n, 3) float64: every shape's vertex positions, ``neutral + deltas``."""
        return self.neutral + self.deltas

    @classmethod
    def from_shapes(
        cls, neutral: Any, F: Any, shapes: Any, names: Any, meta: dict | None = None
    ) -> BlendshapeSet:
        """The set of full shapes (S, n, 3) over ``neutral``."""
        V = np.asarray(neutral, dtype=np.float64)
        return cls(V, F, np.asarray(shapes, dtype=np.float64) - V, list(names), dict(meta or {}))


def _folder_files(folder: Path, neutral: str) -> tuple[Path, list[Path]]:
    """The neutral's file and the shapes' files (natural order) of a folder set."""
    if not folder.is_dir():
        raise InputError(
            f"cannot read blendshape set {folder}: no such folder (or a file of an unknown kind)"
        )
    files = [p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in MESH_EXTENSIONS]
    by_name = [p for p in files if p.name == neutral] or [p for p in files if p.stem == neutral]
    if not by_name:
        raise InputError(
            f"cannot read blendshape set {folder}: no neutral '{neutral}' among its mesh files "
            "(name the neutral's file with --neutral)"
        )
    if len(by_name) > 1:
        raise InputError(
            f"cannot read blendshape set {folder}: {len(by_name)} files could be the neutral '{neutral}'"
        )
    shapes = sorted((p for p in files if p != by_name[0]), key=lambda p: _natural_key(p.stem))
    if not shapes:
        raise InputError(
            f"cannot read blendshape set {folder}: it has a neutral but no shapes (an empty set)"
        )
    stems = [p.stem for p in shapes]
    dup = next((s for s in stems if stems.count(s) > 1), None)
    if dup is not None:
        raise InputError(f"cannot read blendshape set {folder}: two shape files are named {dup!r}")
    return by_name[0], shapes


def read_blendshapes(path: str | os.PathLike, *, neutral: str = "neutral") -> BlendshapeSet:
    """Read a blendshape set from a folder of meshes, a glTF file or a USD file.

    Parameters
    ----------
    path : str or os.PathLike
        ``.glb`` / ``.gltf``, ``.usd`` / ``.usda`` / ``.usdc``, or a folder of ``.obj`` / ``.ply``
        / ``.off`` files.
    neutral : str
        For a folder: the neutral's file name or stem (default ``neutral``, so ``neutral.obj``).

    Returns
    -------
    BlendshapeSet

    Raises
    ------
    InputError
        An unreadable or malformed file; a folder without the neutral or without shapes; a shape with
        another vertex count or other faces than the neutral.
    """
    shown = os.fspath(path)
    kind = set_kind(shown)
    if kind == "gltf":
        V, F, D, names, info = read_gltf_blendshapes(shown)
    elif kind == "usd":
        V, F, D, names, info = read_usd_blendshapes(shown)
    else:
        n_file, s_files = _folder_files(Path(shown), neutral)
        V, F = read_mesh(n_file)
        X = read_poses(s_files, V, F, names=("shape", f"neutral {n_file}"))
        D, names, info = X - V, [p.stem for p in s_files], {"meta": {}}
    return BlendshapeSet(V, F, D, names, dict(info.get("meta", {})))


def _write_folder_set(
    folder: Path, bset: BlendshapeSet, ext: str, overwrite: bool, normals: bool = True
) -> dict:
    """``folder/neutral.<ext>`` and ``folder/<name>.<ext>``, each atomic; existing files kept unless
    ``overwrite``."""
    names = ["neutral", *bset.names]
    if "neutral" in bset.names:
        raise InputError(f"cannot write blendshape set {folder}: a shape is called 'neutral'")
    if f".{ext.lower()}" not in MESH_EXTENSIONS:
        raise InputError(f"cannot write blendshape set {folder}: unknown mesh format {ext!r}")
    if folder.exists() and not folder.is_dir():
        raise InputError(f"cannot write blendshape set {folder}: it exists and is not a folder")
    outputs = check_folder_outputs(folder, [f"{name}.{ext}" for name in names])  # all, before any
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InputError(f"cannot create folder {folder}: {exc.strerror or exc}") from None
    written = skipped = 0
    for out, V in zip(outputs, [bset.neutral, *bset.shapes]):
        if out.exists() and not overwrite:
            skipped += 1
            continue
        write_mesh(out, V, bset.F, normals=normals)
        written += 1
    return {"n_written": written, "n_skipped": skipped}


def write_blendshapes(
    path: str | os.PathLike,
    bset: BlendshapeSet,
    *,
    sparse_tol: float = DEFAULT_SPARSE_TOL,
    ext: str = "obj",
    overwrite: bool = True,
    normals: bool = True,
) -> dict:
    """Write a blendshape set; the path's extension chooses glTF, USD or a folder of meshes.

    Parameters
    ----------
    path : str or os.PathLike
    bset : BlendshapeSet
    sparse_tol : float
        USD only: offsets no longer than this × the neutral's bounding-box diagonal are left out.
    ext : {"obj", "ply", "off"}
        Folder only: the mesh format.
    overwrite : bool
        Folder only: replace files that exist (otherwise they are kept, so a run can resume).
    normals : bool
        Store smooth vertex normals where the format holds them: glTF (``NORMAL`` on the neutral and
        on each morph target), OBJ and PLY files of a folder (:func:`~deftransfer.io.write_mesh`). A
        USD layer carries none either way: a ``Mesh`` with ``subdivisionScheme = "none"`` and no
        authored normals is shaded with smooth normals computed from its points by USD's renderers
        (Hydra) and importers, and authored ones would have to follow every shape as
        ``normalOffsets`` sharing the offsets' sparse ``pointIndices``.

    Returns
    -------
    dict
        What was written (per format: stored offsets per shape, files written / skipped).
    """
    shown = os.fspath(path)
    kind = set_kind(shown)
    if kind == "gltf":
        write_gltf_blendshapes(
            shown, bset.neutral, bset.F, bset.deltas, bset.names, meta=bset.meta, normals=normals
        )
        return {"format": "gltf"}
    if kind == "usd":
        out = write_usd_blendshapes(
            shown, bset.neutral, bset.F, bset.deltas, bset.names, sparse_tol=sparse_tol, meta=bset.meta
        )
        return {"format": "usd", **out}
    return {"format": ext, **_write_folder_set(Path(shown), bset, ext, overwrite, normals)}


def read_sequence_header(path: str | os.PathLike) -> SequenceHeader:
    """Frame and vertex counts, faces, frame names and rate of a sequence file, its frames unread
    (:func:`~deftransfer.io.npzseq.read_npz_header`, :func:`~deftransfer.io.usd.read_usd_header`)."""
    if Path(path).suffix.lower() == ".npz":
        return npzseq.read_npz_header(path)
    return usd.read_usd_header(path)


def read_sequence_frames(path: str | os.PathLike, start: int, stop: int) -> np.ndarray:
    """Frames ``start:stop`` (k, n, 3) float64 of a sequence file, reading no more of it than the
    format allows (:func:`~deftransfer.io.npzseq.read_npz_frames`,
    :func:`~deftransfer.io.usd.read_usd_frames`)."""
    if Path(path).suffix.lower() == ".npz":
        return npzseq.read_npz_frames(path, start, stop)
    return usd.read_usd_frames(path, start, stop)
