"""The options that travel between layers, each as one frozen value.

The command line, the workflow functions, batch jobs and the Blender add-on all build the same
values and hand them down unchanged:

- :class:`TransferOptions` — how the transfer is solved (formulation, weighting, backend, what
  unmatched target triangles do, the robust source gradients). It has a stable :meth:`~TransferOptions.key`
  for caches of factored solvers.
- :class:`Regions` — the per-target (and per-source) region inputs: weights, a rest mask, rigid parts,
  pinned vertices, the stabilisation set. Each is an array or a file name; files are read by
  :func:`deftransfer.io.read_regions`, which checks them against the meshes.
- :class:`OutputOptions` — how results are written (mesh format, normals, overwriting, the timing of
  one-file sequences).
- :class:`CorrespondOptions` — where a correspondence's markers come from (a file, the pairs, an
  automatic proposal, triangle pairs) and how the meshes are prepared.

Every field is checked when the value is made, so a bad option fails before any work with a message
naming it. A mapping with the same field names (a jobs file's job, the add-on's panel) is turned into
these values by :meth:`TransferOptions.from_mapping` and its siblings.

This module imports numpy only, so that building options costs nothing.

Examples
--------
>>> from deftransfer.options import TransferOptions
>>> opts = TransferOptions(formulation="paper")
>>> opts.weighting, opts.formulation
('uniform', 'paper')
>>> opts.key() == TransferOptions(formulation="paper").key() != TransferOptions().key()
True
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import stat
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .errors import InputError

__all__ = [
    "FORMULATIONS",
    "WEIGHTINGS",
    "UNMATCHED",
    "BACKENDS",
    "MESH_FORMATS",
    "REGION_DEPTH",
    "RobustParams",
    "TransferOptions",
    "Regions",
    "OutputOptions",
    "CorrespondOptions",
]

from ._choices import BACKENDS, FORMULATIONS, MESH_FORMATS, REGION_DEPTH, UNMATCHED, WEIGHTINGS


def _fail(where: str, name: str, expected: str, value: Any) -> InputError:
    return InputError(f"{where}: {name} should be {expected}, got {value!r}")


def _check_choice(where: str, name: str, value: Any, choices: tuple) -> None:
    if value not in choices:
        raise _fail(where, name, f"one of {', '.join(map(repr, choices))}", value)


def _check_bool(where: str, name: str, value: Any) -> None:
    if not isinstance(value, (bool, np.bool_)):
        raise _fail(where, name, "true or false", value)


def _number(where: str, name: str, value: Any, *, low: float = 0.0, strict: bool = False) -> float:
    """``value`` as a finite float ``> low`` (``strict``) or ``>= low``."""
    ok = isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, (bool, np.bool_))
    v = float(value) if ok else math.nan
    if not (math.isfinite(v) and (v > low if strict else v >= low)):
        raise _fail(where, name, f"a finite number {'>' if strict else '>='} {low:g}", value)
    return v


def _from_mapping(cls, raw: Mapping, where: str, convert=None):
    """``cls(**raw)`` with unknown keys named; ``convert`` maps a field's raw value first."""
    if not isinstance(raw, Mapping):
        raise InputError(f"{where}: expected a mapping of {cls.__name__} fields, got {type(raw).__name__}")
    names = [f.name for f in dataclasses.fields(cls)]
    unknown = sorted(str(k) for k in raw if k not in names)
    if unknown:
        raise InputError(f"{where}: unknown option(s) {', '.join(unknown)}; known: {', '.join(names)}")
    values = {k: (convert(k, v) if convert else v) for k, v in raw.items()}
    return cls(**values)


@dataclass(frozen=True)
class RobustParams:
    """Thresholds of the detector of implausible source gradients (:mod:`deftransfer._robust`).

    Attributes
    ----------
    tau : float
        Neighbour outlier ratio ``e_f``.
    stretch : float
        Largest singular value of ``S_f`` still plausible.
    grow, shrink : float
        A face whose double area grows (shrinks) by more than this factor is a candidate.
    iters : int
        Peeling passes.
    odd : float
        Border patches: a face is odd if ``σ_max > odd`` or ``σ_min < 1/odd`` ...
    rings : int
        ... and its patch reaches within this many vertex rings of a long boundary loop ...
    loop : float
        ... at least this times √(source area) long.
    spike : float
        A vertex of a candidate face is a spike if its Laplacian grew by more than this many of its
        mean rest edge lengths (times the pose's scale); its faces are flagged.
    spike_size : float
        ... or by more than this times √(source area), whichever is less.
    spike_grow : float
        The vertices of faces whose double area grew by more than this are spike-tested too.
    """

    tau: float = 10.0
    stretch: float = 20.0
    grow: float = 8.0
    shrink: float = 16.0
    iters: int = 4
    odd: float = 4.0
    rings: int = 3
    loop: float = 0.5
    spike: float = 3.5
    spike_size: float = 0.06
    spike_grow: float = 3.0

    def __post_init__(self):
        for name in ("tau", "stretch", "grow", "shrink", "odd", "loop", "spike", "spike_size", "spike_grow"):
            object.__setattr__(self, name, _number("robust_params", name, getattr(self, name), strict=True))
        for name in ("iters", "rings"):
            v = getattr(self, name)
            if isinstance(v, (bool, np.bool_)) or not isinstance(v, (int, np.integer)) or v < 1:
                raise _fail("robust_params", name, "a whole number >= 1", v)
            object.__setattr__(self, name, int(v))


@dataclass(frozen=True)
class TransferOptions:
    """How :class:`~deftransfer.transfer.DeformationTransfer` sets up and solves the transfer.

    Attributes
    ----------
    formulation : {"gradient", "paper"}
        Unknowns: target vertices only (default, faster), or vertices and fourth vertices; both give
        the same vertices to round-off with uniform weights.
    weighting : {"uniform", "area"}
        Weight of each pair's term: equal (the paper) or the target triangle's area / mean area.
    backend : {"cholmod", "cholespy", "igl", "scipy"} or None
        Sparse Cholesky backend; None chooses the fastest available
        (:func:`deftransfer.linalg.default_backend`).
    unmatched : {"auto", "fill", "identity", "none"}
        What the target triangles without a partner do. ``"fill"``: each takes the partner of its
        nearest matched triangle (breadth-first over shared edges). ``"identity"``: each is held to the
        identity (stays at rest). ``"auto"`` (default): the unmatched triangles fall into connected
        sets; a set whose deepest triangle is at most ``region_depth · √(target area)`` from the
        matched ones (geodesic on the face graph) is a *gap* and is filled, a deeper set is a *region*
        and stays at rest. ``"none"``: no term; a target vertex on no matched triangle is an error.
    region_depth : float
        The depth that separates a gap from a region, relative to √(target area) (default 0.05).
    hold_regions : bool
        Hold the vertices inside a region (those whose triangles are all held to the identity, in a
        part of the target that has real pairs) at their rest position (default), so that the
        region's border cannot bend it.
    robust : bool
        Detect implausible source gradients per pose (a captured pose's broken triangles) and replace
        them (default).
    robust_params : RobustParams
        The detector's thresholds.
    """

    formulation: str = "gradient"
    weighting: str = "uniform"
    backend: str | None = None
    unmatched: str = "auto"
    region_depth: float = REGION_DEPTH
    hold_regions: bool = True
    robust: bool = True
    robust_params: RobustParams = field(default_factory=RobustParams)

    def __post_init__(self):
        w = "transfer options"
        _check_choice(w, "formulation", self.formulation, FORMULATIONS)
        _check_choice(w, "weighting", self.weighting, WEIGHTINGS)
        _check_choice(w, "backend", self.backend, (None, *BACKENDS))
        _check_choice(w, "unmatched", self.unmatched, UNMATCHED)
        object.__setattr__(self, "region_depth", _number(w, "region_depth", self.region_depth))
        _check_bool(w, "hold_regions", self.hold_regions)
        _check_bool(w, "robust", self.robust)
        if not isinstance(self.robust_params, RobustParams):
            raise _fail(w, "robust_params", "a RobustParams", self.robust_params)

    def to_dict(self) -> dict:
        """The fields as plain values (``robust_params`` a dict), as a jobs file writes them."""
        return dataclasses.asdict(self)

    def key(self) -> str:
        """A stable digest of every field: equal options give equal keys, in any process."""
        text = json.dumps(self.to_dict(), sort_keys=True)
        return hashlib.sha256(text.encode()).hexdigest()[:20]

    @classmethod
    def from_mapping(cls, raw: Mapping, where: str = "transfer options") -> TransferOptions:
        """Options from a mapping of field names (e.g. a job of a jobs file); unknown names refused.

        Examples
        --------
        >>> TransferOptions.from_mapping({"weighting": "area", "robust_params": {"tau": 5}}).robust_params.tau
        5.0
        """

        def convert(name, value):
            if name == "robust_params" and isinstance(value, Mapping):
                return _from_mapping(RobustParams, value, f"{where}: robust_params")
            return value

        try:
            return _from_mapping(cls, raw, where, convert)
        except InputError as exc:
            raise InputError(str(exc).replace("transfer options: ", f"{where}: ", 1)) from None


def _as_file(value) -> Path | None:
    return Path(value) if isinstance(value, (str, os.PathLike)) else None


def _frozen_array(value, where: str, name: str, kind: str) -> np.ndarray:
    """A read-only copy of an index ("i") or number ("f") array given for a region."""
    a = np.array(value)
    if a.ndim != 1 or (a.size and not (np.issubdtype(a.dtype, np.number) or a.dtype == bool)):
        raise InputError(
            f"{where}: {name} should be a 1-D array or a file name, got shape {a.shape}, dtype {a.dtype}"
        )
    if kind == "i" and a.size and not np.issubdtype(a.dtype, np.integer):
        raise InputError(f"{where}: {name} should hold vertex indices (integers), got dtype {a.dtype}")
    a = a.astype(np.int64 if kind == "i" else np.float64)
    a.flags.writeable = False
    return a


#: Regions' fields: name → "i" (vertex indices) or "f" (one number per vertex or face).
_REGION_KINDS = {"weights": "f", "rest_mask": "i", "pin": "i", "stabilize": "i"}


@dataclass(frozen=True, eq=False)
class Regions:
    """The per-region inputs of a transfer; each an array or a file (text or ``.npy``).

    Attributes
    ----------
    weights : (n_t,) or (m_t,) float64, or file, optional
        Per-vertex (or per-face) weights of the target: each target face's terms are multiplied by its
        weight (a per-vertex map gives each face the mean of its three vertices). Positive and finite.
    rest_mask : (r,) int64 or file, optional
        Target vertices held at their rest position; every target face touching one of them is held
        to the identity.
    rigid_masks : tuple of ((r,) int64 or file)
        Each a set of target vertices that moves as one rigid body (teeth, eyes): every triangle with
        its three vertices in a part targets the part's common rotation per pose (the polar rotation of
        the mean of the targets its pairs would otherwise have), with its weight multiplied by 1e4.
    pin : (p,) int64 or file, optional
        Target vertices held at their rest position by positional constraints (the energy unchanged).
    stabilize : "all", (s,) int64 or file, optional
        Remove each source pose's global rigid motion relative to the source rest pose before the
        transfer: the best rotation and translation (Kabsch) fitted on all source vertices or on the
        listed ones. Off by default: the gallop's global motion is part of the pose.

    Notes
    -----
    Arrays are copied and made read-only. A value holding files is resolved into arrays, checked
    against the meshes, by :func:`deftransfer.io.read_regions`; the transfer itself takes arrays only.
    """

    weights: Any = None
    rest_mask: Any = None
    rigid_masks: tuple = ()
    pin: Any = None
    stabilize: Any = None

    def __post_init__(self):
        w = "regions"
        for name, kind in _REGION_KINDS.items():
            v = getattr(self, name)
            if v is None or _as_file(v) is not None or (name == "stabilize" and isinstance(v, str)):
                if name == "stabilize" and isinstance(v, str) and v != "all" and not v:
                    raise _fail(w, name, "'all', vertex indices or a file name", v)
                continue
            object.__setattr__(self, name, _frozen_array(v, w, name, kind))
        masks = self.rigid_masks
        if masks is None or isinstance(masks, (str, os.PathLike, np.ndarray)):
            masks = () if masks is None else (masks,)
        object.__setattr__(
            self,
            "rigid_masks",
            tuple(
                m if _as_file(m) is not None else _frozen_array(m, w, f"rigid_masks[{k}]", "i")
                for k, m in enumerate(masks)
            ),
        )

    def files(self) -> dict:
        """The fields given as files: name → path (``rigid_masks[k]`` for the rigid masks)."""
        out = {}
        for name in _REGION_KINDS:
            v = getattr(self, name)
            if _as_file(v) is not None and not (name == "stabilize" and v == "all"):
                out[name] = _as_file(v)
        for k, m in enumerate(self.rigid_masks):
            if _as_file(m) is not None:
                out[f"rigid_masks[{k}]"] = _as_file(m)
        return out

    def is_empty(self) -> bool:
        """True when no region input is given."""
        return not self.rigid_masks and all(getattr(self, n) is None for n in _REGION_KINDS)

    def key(self) -> str:
        """A digest of the contents (array bytes; a file's name and bytes): equal inputs, equal keys."""
        h = hashlib.sha256()

        def add(name, v):
            h.update(name.encode() + b"\0")
            p = None if isinstance(v, np.ndarray) else _as_file(v)
            if v is None:
                h.update(b"-")
            elif isinstance(v, str) and v == "all" and name == "stabilize":
                h.update(b"all")
            elif p is not None:
                h.update(os.fsencode(os.path.abspath(p)) + b"\0" + _file_digest(p))
            else:
                h.update(v.dtype.str.encode() + np.ascontiguousarray(v).tobytes())

        for name in _REGION_KINDS:
            add(name, getattr(self, name))
        for k, m in enumerate(self.rigid_masks):
            add(f"rigid{k}", m)
        return h.hexdigest()[:20]

    @classmethod
    def from_mapping(cls, raw: Mapping, where: str = "regions", base: str | os.PathLike = ".") -> Regions:
        """Regions from a mapping of field names whose values are file names (a jobs file's job),
        resolved against ``base``; ``stabilize`` may also be ``"all"`` and ``rigid_masks`` a list."""

        def convert(name, value):
            if name == "stabilize" and value == "all":
                return value
            many = name == "rigid_masks"
            items = value if many and isinstance(value, list) else [value]
            if not all(isinstance(i, str) and i for i in items) or (not many and isinstance(value, list)):
                what = "a list of file names" if many else "a file name"
                raise InputError(f"{where}: '{name}' should be {what}, got {value!r}")
            paths = tuple(Path(base) / os.path.expanduser(i) for i in items)
            return paths if many else paths[0]

        return _from_mapping(cls, raw, where, convert)


#: Largest region file digested for a key (bytes); a larger one digests as its size.
_MAX_DIGEST_BYTES = 1 << 30


def _file_digest(path: Path) -> bytes:
    """SHA-256 of a region file's bytes; a missing, unreadable, oversized file or one that is not a
    regular file (a FIFO, a device: opened without blocking, judged on the descriptor) digests as
    what it is, and its reader refuses it later with a message."""
    try:
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0))
    except OSError as exc:
        return type(exc).__name__.encode()
    with os.fdopen(fd, "rb") as fh:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            return b"not a regular file"
        if st.st_size > _MAX_DIGEST_BYTES:
            return f"{st.st_size} bytes".encode()
        h = hashlib.sha256()
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
        return h.digest()


@dataclass(frozen=True)
class OutputOptions:
    """How the workflows write results.

    Attributes
    ----------
    format : {"obj", "ply", "off"}
        Mesh format of folder outputs.
    normals : bool
        Write smooth per-vertex normals where the format holds them (OBJ ``vn``, glTF ``NORMAL``),
        computed per pose (default).
    overwrite : bool
        Replace outputs that exist already; by default they are skipped (and reported), so an
        interrupted run can be resumed.
    fps : float or None
        Frame rate of a one-file sequence output; default the first input sequence's, else 24.
    start_frame : float
        Frame number of the first frame of a one-file sequence output.
    sparse_tol : float or None
        USD blendshape output: leave out offsets shorter than this times the bounding-box diagonal
        (None: the writer's default).
    """

    format: str = "obj"
    normals: bool = True
    overwrite: bool = False
    fps: float | None = None
    start_frame: float = 1.0
    sparse_tol: float | None = None

    def __post_init__(self):
        w = "output options"
        _check_choice(w, "format", self.format, MESH_FORMATS)
        _check_bool(w, "normals", self.normals)
        _check_bool(w, "overwrite", self.overwrite)
        if self.fps is not None:
            object.__setattr__(self, "fps", _number(w, "fps", self.fps, strict=True))
        sf = self.start_frame
        ok = isinstance(sf, (int, float, np.integer, np.floating)) and not isinstance(sf, (bool, np.bool_))
        if not (ok and math.isfinite(float(sf)) and abs(float(sf)) <= 2.0**52):
            raise _fail(w, "start_frame", "a finite number of magnitude at most 2^52", sf)
        object.__setattr__(self, "start_frame", float(sf))
        if self.sparse_tol is not None:
            object.__setattr__(self, "sparse_tol", _number(w, "sparse_tol", self.sparse_tol))

    @classmethod
    def from_mapping(cls, raw: Mapping, where: str = "output options") -> OutputOptions:
        """Output options from a mapping of field names; unknown names refused."""
        try:
            return _from_mapping(cls, raw, where)
        except InputError as exc:
            raise InputError(str(exc).replace("output options: ", f"{where}: ", 1)) from None


@dataclass(frozen=True)
class CorrespondOptions:
    """Where a correspondence's markers come from and how the meshes are prepared
    (:func:`deftransfer.workflows.correspond.correspond_files`).

    Exactly one of ``markers``, ``triangle_pairs`` and ``auto``.

    Attributes
    ----------
    markers : path or (l, 2) int64, optional
        A marker file (:func:`deftransfer.markers.read_markers`) or the (source vertex, target
        vertex) pairs themselves; the paper's correspondence is computed from them.
    triangle_pairs : path, optional
        A file of ``srcTri tgtTri`` lines, stored as the correspondence as given.
    auto : bool
        Propose the markers automatically (:func:`deftransfer.landmarks.propose_markers`), then
        compute the paper's correspondence with them.
    one_based : bool
        The marker file's indices start at 1.
    up, forward : (3,) float, optional
        Axis hints for the automatic alignment.
    force : bool
        Use automatic markers, or keep a correspondence, that the checks flag as unreliable.
    clean : bool
        Clean both meshes first (:func:`deftransfer.preprocess.clean_mesh`); the cleaned target is
        stored.
    close_holes : int, optional
        With ``clean``: close holes of at most this many edges.
    remesh_edge : float, optional
        Solve on remeshed copies with this edge length (÷ the bounding-box diagonal) and carry the
        pairs back to the meshes.
    """

    markers: Any = None
    triangle_pairs: Any = None
    auto: bool = False
    one_based: bool = False
    up: tuple | None = None
    forward: tuple | None = None
    force: bool = False
    clean: bool = False
    close_holes: int | None = None
    remesh_edge: float | None = None

    def __post_init__(self):
        w = "correspond options"
        for name in ("auto", "one_based", "force", "clean"):
            _check_bool(w, name, getattr(self, name))
        if (self.markers is not None) + (self.triangle_pairs is not None) + bool(self.auto) != 1:
            raise InputError("give exactly one of --markers FILE, --triangle-pairs FILE or --auto")
        if self.triangle_pairs is not None and (
            self.clean or self.remesh_edge is not None or self.close_holes is not None
        ):
            raise InputError(
                "--clean and --remesh work with --markers or --auto only (the pairs refer to the given meshes)"
            )
        if self.close_holes is not None and not self.clean:
            raise InputError("--close-holes is a cleaning option: pass --clean as well")
        if self.close_holes is not None and (
            not isinstance(self.close_holes, (int, np.integer)) or self.close_holes < 1
        ):
            raise _fail(w, "close_holes", "a whole number >= 1", self.close_holes)
        for name in ("up", "forward"):
            v = getattr(self, name)
            if v is not None:
                a = np.asarray(v, dtype=float)
                if a.shape != (3,) or not np.all(np.isfinite(a)) or not a.any():
                    raise _fail(w, name, "three finite numbers, not all zero", v)
                object.__setattr__(self, name, tuple(float(x) for x in a))

    @property
    def auto_options(self) -> dict:
        """The automatic proposal's hints: ``up``, ``forward``."""
        return {"up": self.up, "forward": self.forward}
