"""USD layers in and out: a pose sequence as a time-sampled ``UsdGeomMesh``, a blendshape set as
``UsdSkelBlendShape`` prims.

Both kinds of file hold one triangle mesh under the default prim ``/Root``:

- **sequence** (:func:`write_usd_sequence`, :func:`read_usd_sequence`): ``/Root`` is an ``Xform``,
  ``/Root/<mesh>`` a ``Mesh`` whose ``points`` have one time sample per frame (frame ``start_frame +
  t`` for frame ``t``; the stage's ``timeCodesPerSecond`` and ``framesPerSecond`` are ``fps``), with
  ``extent`` sampled alongside; the default ``points`` value is the rest pose.
- **blendshape set** (:func:`write_usd_blendshapes`, :func:`read_usd_blendshapes`): ``/Root`` is a
  ``SkelRoot``, the mesh (``UsdSkelBindingAPI`` applied) holds the neutral as its ``points`` and names
  its shapes in ``skel:blendShapes``; each shape is a ``BlendShape`` child prim with sparse
  ``offsets`` and ``pointIndices`` (only the vertices that move by more than ``sparse_tol`` × the
  neutral's bounding-box diagonal). In-betweens, normal offsets and skeletons are not written; read
  in-betweens are ignored with a warning.

Provenance (source, correspondence, frame names) goes to the layer's ``customLayerData`` under
``deftransfer``. USD stores ``points`` and ``offsets`` as float32: a round trip changes a position by
at most half a float32 ulp of its coordinates (relative 2⁻²⁴ ≈ 6e-8). Writing is atomic (:func:`~deftransfer.io.atomic_write`). Faces must be
triangles; the mesh's transform is not applied (points are read in the mesh's own space).

A sequence file that is one plain layer (no sublayers, composition arcs, variants or inactive
prims; one animated triangle mesh, as :func:`write_usd_sequence` writes) is read from its specs
(``Sdf``), which is what a stage would compose from it; any other file is read through a composed
``Usd.Stage``. Either way the layers are opened by the reader first, each checked by the input
policy (:func:`_open_layers`: sublayers, references, payloads and value clips included), and the
stage is composed from them. Writers check names, timing and the float32 range before writing; no
normals are authored (renderers compute smooth ones for a ``subdivisionScheme = "none"`` mesh).
``pxr`` (the ``usd-core`` wheel) is imported on first use only, and ``pxr.Usd`` only when a stage is
needed.
"""

from __future__ import annotations

import os
import re
import warnings
from collections import OrderedDict
from pathlib import Path
from typing import Any

import numpy as np

from .._checks import as_mesh, check_float32_range, check_set_float32_range
from ..errors import InputError, missing_extra
from ._atomic import add_output_kind, atomic_path, atomic_write, check_output_path
from ._input import MAX_INPUT_BYTES, MAX_SHAPES, check_allocation, open_regular
from .npzseq import SequenceHeader, check_names, check_timing, default_names

__all__ = [
    "USD_EXTENSIONS",
    "OUTPUT_KIND",
    "DEFAULT_SPARSE_TOL",
    "write_usd_sequence",
    "read_usd_sequence",
    "read_usd_header",
    "read_usd_frames",
    "MAX_CACHED_STAGES",
    "write_usd_blendshapes",
    "read_usd_blendshapes",
    "read_usd_mesh",
]

#: File extensions of USD layers (``.usd`` is written in the binary crate format).
USD_EXTENSIONS = (".usd", ".usda", ".usdc")
#: Default sparsity threshold of blendshape offsets, × the neutral's bounding-box diagonal.
DEFAULT_SPARSE_TOL = 1e-6
#: The output kind (:func:`~deftransfer.io.check_output_path`) of a USD layer.
OUTPUT_KIND = "usd"
#: How a USD layer starts: the binary crate's magic, or the text format's header.
_CRATE_MAGIC, _USDA_HEADER = b"PXR-USDC", b"#usda "


def _looks_like_usd(fh) -> bool:
    """Whether the open file starts as a USD layer does (crate or text): what a USD output may replace."""
    head = fh.read(8)
    return head == _CRATE_MAGIC or head.startswith(_USDA_HEADER)


add_output_kind(OUTPUT_KIND, _looks_like_usd, "a USD layer")


def _pxr():
    """The pxr modules this file uses, imported on first use."""
    try:
        from pxr import Sdf, Tf, Usd, UsdGeom, UsdSkel, Vt
    except ImportError:
        raise missing_extra("usd-core", "USD files") from None
    return Sdf, Tf, Usd, UsdGeom, UsdSkel, Vt


def _sdf():
    """The layer-level pxr modules the writers use (``Usd`` and its schema registry are not needed)."""
    try:
        from pxr import Sdf, Tf, Vt
    except ImportError:
        raise missing_extra("usd-core", "USD files") from None
    return Sdf, Tf, Vt


def _vt_value(v: Any):
    """A JSON-like value as something ``customLayerData`` stores (lists of strings as string arrays)."""
    _, _, Vt = _sdf()
    if isinstance(v, dict):
        return {str(k): _vt_value(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return Vt.StringArray([str(x) for x in v])
    if isinstance(v, (bool, int, float, str)):
        return v
    return str(v)


def _plain(v: Any):
    """``customLayerData`` read back as plain Python (string arrays as lists)."""
    if isinstance(v, dict):
        return {str(k): _plain(x) for k, x in v.items()}
    if isinstance(v, (bool, int, float, str)):
        return v
    try:
        return [str(x) for x in v]
    except TypeError:
        return str(v)


def _layer_meta(custom, shown: str) -> dict:
    """``customLayerData["deftransfer"]``: the provenance this package writes (a dictionary), or {}."""
    meta = custom.get("deftransfer", {})
    if not isinstance(meta, dict):
        raise InputError(
            f"cannot read {shown}: customLayerData['deftransfer'] should be a dictionary, got {type(meta).__name__}"
        )
    return _plain(dict(meta))


def _export_atomic(layer, path: str | os.PathLike) -> None:
    """Write ``layer`` to ``path`` all-or-nothing.

    A text layer is exported to a string and written through :func:`~deftransfer.io.atomic_write`; a
    binary (crate) layer, which USD writes only to a path, is exported straight to the temporary file
    of :func:`~deftransfer.io._atomic.atomic_path` (named with the destination's extension, which
    chooses USD's format), which is then fsync'ed and renamed onto ``path``.
    """
    _, Tf, _ = _sdf()
    shown = os.fspath(path)
    check_output_path(shown)
    ext = Path(shown).suffix.lower()
    if ext == ".usda":
        data = layer.ExportToString().encode("utf-8")
        with atomic_write(shown, "wb") as f:
            f.write(data)
        return
    with atomic_path(shown, suffix=ext) as tmp:
        try:
            done = layer.Export(tmp)
        except Tf.ErrorException as exc:
            raise InputError(f"cannot write {shown}: {_export_reason(exc)}") from None
        if not done:
            raise InputError(f"cannot write {shown}: USD could not export the layer")


#: The reason in USD's message when writing a file fails: the system's words (``strerror``).
_WRITE_REASON = re.compile(r"Error occurred writing file: ([^'\n]+)")


def _export_reason(exc: Exception) -> str:
    """The system's reason a crate export failed ("No space left on device"), else USD's first message."""
    text = str(exc)
    found = _WRITE_REASON.search(text)
    if found:
        return found.group(1).strip()
    first = re.search(r": '([^']+)'", text)
    return f"USD could not export the layer ({first.group(1) if first else ' '.join(text.split())[:200]})"


def _new_layer(root_type: str, meta: dict | None):
    """An anonymous layer with ``/Root`` (of ``root_type``) as default prim, y up, metres.

    The writers author the layer's specs directly (``Sdf``), with the types and variabilities the
    ``UsdGeom`` / ``UsdSkel`` schemas declare; the tests check the result with USD's validators.
    """
    Sdf, _, _ = _sdf()
    layer = Sdf.Layer.CreateAnonymous("deftransfer.usda")
    layer.pseudoRoot.SetInfo("upAxis", "Y")
    layer.pseudoRoot.SetInfo("metersPerUnit", 1.0)
    layer.customLayerData = {"deftransfer": _vt_value(meta or {})}
    root = Sdf.PrimSpec(layer, "Root", Sdf.SpecifierDef, root_type)
    layer.defaultPrim = "Root"
    return layer, root


def _vec3f(Vt, A: np.ndarray):
    return Vt.Vec3fArray.FromNumpy(np.ascontiguousarray(A, dtype=np.float32))


def _attribute(prim, name: str, type_name: str, value=None, uniform: bool = False):
    """An attribute spec of the Sdf value type ``type_name``, with a default value if given."""
    Sdf, _, _ = _sdf()
    variability = Sdf.VariabilityUniform if uniform else Sdf.VariabilityVarying
    attr = Sdf.AttributeSpec(prim, name, getattr(Sdf.ValueTypeNames, type_name), variability)
    if value is not None:
        attr.default = value
    return attr


def _define_mesh(root, name: str, V: np.ndarray, F: np.ndarray):
    """A triangle ``Mesh`` spec under ``root`` with ``V`` as its default points; its points and extent."""
    Sdf, Tf, Vt = _sdf()
    mesh = Sdf.PrimSpec(root, Tf.MakeValidIdentifier(name), Sdf.SpecifierDef, "Mesh")
    _attribute(mesh, "faceVertexCounts", "IntArray", Vt.IntArray.FromNumpy(np.full(F.shape[0], 3, np.int32)))
    _attribute(mesh, "faceVertexIndices", "IntArray", Vt.IntArray.FromNumpy(F.astype(np.int32).ravel()))
    _attribute(mesh, "subdivisionScheme", "Token", "none", uniform=True)
    pts = _attribute(mesh, "points", "Point3fArray", _vec3f(Vt, V))
    ext = _attribute(mesh, "extent", "Float3Array", _vec3f(Vt, np.stack([V.min(axis=0), V.max(axis=0)])))
    return mesh, pts, ext


def _extents(X: np.ndarray) -> np.ndarray:
    """Every frame's extent, (T, n, 3) → (T, 2, 3): the minimum and the maximum over the vertices.

    Reduced one coordinate at a time, so that each reduction runs along the n vertices (reducing
    the (T, n, 3) stack over its middle axis at once makes numpy's inner loop the 3 coordinates).
    """
    lo = np.stack([X[:, :, c].min(axis=1) for c in range(3)], axis=1)
    hi = np.stack([X[:, :, c].max(axis=1) for c in range(3)], axis=1)
    return np.stack([lo, hi], axis=1)


def write_usd_sequence(
    path: str | os.PathLike,
    X: Any,
    F: Any,
    names: Any = None,
    *,
    fps: float = 24.0,
    start_frame: float = 1.0,
    V_rest: Any = None,
    mesh_name: str = "Target",
    meta: dict | None = None,
) -> None:
    """Write frames (T, n, 3) as one USD layer: a mesh with time-sampled points, atomically.

    Parameters
    ----------
    path : str or os.PathLike
        ``.usd`` / ``.usdc`` (binary) or ``.usda`` (text).
    X : (T, n, 3) float
        The frames; frame ``t`` is the time sample at ``start_frame + t``.
    F : (m, 3) int
        Triangles.
    names : sequence of str, optional
        Frame names (kept in ``customLayerData``); default ``frame-0001``, ...
    fps : float
        ``timeCodesPerSecond`` and ``framesPerSecond``.
    start_frame : float
        Time code of the first frame (the stage's ``startTimeCode``).
    V_rest : (n, 3) float, optional
        The mesh's default (untimed) points; default the first frame.
    mesh_name : str
        Name of the mesh prim under ``/Root``.
    meta : dict, optional
        Provenance, stored in ``customLayerData["deftransfer"]``.

    Notes
    -----
    Points are stored as float32 (``point3f[]``, the schema's type).
    """
    _, _, Vt = _sdf()
    shown = os.fspath(path)
    X = np.ascontiguousarray(X, dtype=np.float64)
    if X.ndim != 3 or X.shape[2] != 3 or X.shape[0] == 0:
        raise InputError(f"{shown}: frames should have shape (T, n, 3) with T ≥ 1, got {X.shape}")
    V0, F = as_mesh(X[0] if V_rest is None else V_rest, F, shown)
    if V0.shape != X.shape[1:]:
        raise InputError(f"{shown}: the rest pose has {V0.shape[0]} vertices, the frames {X.shape[1]}")
    names = check_names(default_names(X.shape[0]) if names is None else names, X.shape[0], shown)
    fps, codes = check_timing(fps, start_frame, X.shape[0], f"cannot write {shown}")
    check_float32_range(V0, f"cannot write {shown}: the rest pose")
    check_float32_range(X, f"cannot write {shown}")
    layer, root = _new_layer("Xform", {**(meta or {}), "frameNames": names})
    _, pts, ext = _define_mesh(root, mesh_name, V0, F)
    X32 = X.astype(np.float32)
    box = _extents(X32)
    for t, code in enumerate(codes.tolist()):
        layer.SetTimeSample(pts.path, code, Vt.Vec3fArray.FromNumpy(X32[t]))
        layer.SetTimeSample(ext.path, code, _vec3f(Vt, box[t]))
    layer.startTimeCode = float(codes[0])
    layer.endTimeCode = float(codes[-1])
    layer.timeCodesPerSecond = fps
    layer.framesPerSecond = fps
    _export_atomic(layer, shown)


#: What a USD layer calls the frame rate and the first frame, for messages.
_USD_TIMING = ("timeCodesPerSecond", "the first time code")


def _guard(read, shown: str):
    """``read(shown)``, with what a malformed layer makes USD or numpy raise as one-line InputErrors."""
    _, Tf, _ = _sdf()
    try:
        return read(shown)
    except InputError:
        raise
    except RecursionError:
        raise InputError(f"cannot read {shown}: malformed USD content (nested too deep)") from None
    except (Tf.ErrorException, ValueError, TypeError, AttributeError) as exc:
        msg = " ".join(str(exc).split()) or type(exc).__name__
        raise InputError(
            f"cannot read {shown}: malformed USD content ({type(exc).__name__}: {msg[:200]})"
        ) from None


#: Most layers one USD file may bring in: itself, its sublayers, references, payloads and clips.
MAX_USD_LAYERS = 256


def _open_layers(shown: str) -> list:
    """Every layer a stage of ``shown`` would open, each one checked by the input policy before USD
    opens it: the file and, recursively, every sublayer, reference, payload and value clip its layers
    name. Returns the opened layers (the root first); while they are held, a stage opened on the root
    finds them in USD's layer registry and opens no file itself.

    The policy (:func:`~._input.open_regular`): a regular file (never a FIFO, which would hang USD's
    open, or a device), at most :data:`~._input.MAX_INPUT_BYTES` in all, at most
    :data:`MAX_USD_LAYERS` layers. A layer named but missing is refused (USD would go on without it).
    A file swapped for a FIFO between the check and USD's open is not caught: USD opens files by
    path.
    """
    Sdf, Tf, _ = _sdf()
    todo: list[tuple[str, str | None]] = [(os.path.abspath(shown), None)]
    seen: set[str] = set()
    layers, total = [], 0
    while todo:
        path, kind = todo.pop()
        key = os.path.realpath(path)
        if key in seen:
            continue
        seen.add(key)
        where = f"cannot read {shown}" if kind is None else f"cannot read {shown}: its {kind} {path}"
        if len(seen) > MAX_USD_LAYERS:
            raise InputError(f"cannot read {shown}: it brings in more than {MAX_USD_LAYERS} layers")
        total += _policy_size(path, where)
        if total > MAX_INPUT_BYTES:
            raise InputError(
                f"cannot read {shown}: its layers hold more than the {MAX_INPUT_BYTES} bytes deftransfer reads"
            )
        try:
            layer = Sdf.Layer.FindOrOpen(path)
        except Tf.ErrorException as exc:
            first = str(exc).strip().splitlines()[-1] if str(exc).strip() else "unreadable"
            raise InputError(f"{where}: not a USD layer ({' '.join(first.split())[:200]})") from None
        if layer is None:
            raise InputError(f"{where}: not a USD layer")
        layers.append(layer)
        for what, asset in _layer_assets(layer, where):
            todo.append((layer.ComputeAbsolutePath(asset), what))
    return layers


def _policy_size(path: str, where: str) -> int:
    """The size of the regular file ``path``, checked by :func:`~._input.open_regular` (then closed)."""
    try:
        with open_regular(path, where) as fh:
            return os.fstat(fh.fileno()).st_size
    except FileNotFoundError:
        raise InputError(f"{where}: no such file") from None
    except IsADirectoryError:
        raise InputError(f"{where}: it is a folder") from None
    except OSError as exc:
        raise InputError(f"{where}: {exc.strerror or exc}") from None


def _list_items(list_op) -> list:
    """Every item a list op names (explicit, added, prepended, appended, ordered; not deleted)."""
    return [
        *list_op.explicitItems,
        *list_op.addedItems,
        *list_op.prependedItems,
        *list_op.appendedItems,
        *list_op.orderedItems,
    ]


def _layer_assets(layer, where: str) -> list[tuple[str, str]]:
    """(kind, asset path) of every other layer that composing ``layer`` opens: its sublayers, and
    the references, payloads and value clips of its prims (inside variants too)."""
    Sdf, _, _ = _sdf()
    found = [("sublayer", str(p)) for p in layer.subLayerPaths]
    specs = []
    layer.Traverse(
        Sdf.Path.absoluteRootPath,
        lambda path: specs.append(path) if path.IsPrimPath() or path.IsPrimVariantSelectionPath() else None,
    )
    for path in specs:
        spec = layer.GetPrimAtPath(path)
        if spec is None:
            continue
        for kind, list_op in (("reference", spec.referenceList), ("payload", spec.payloadList)):
            found += [(kind, item.assetPath) for item in _list_items(list_op) if item.assetPath]
        found += [("value clip", a) for a in _clip_assets(spec, where)]
    return found


def _clip_assets(spec, where: str) -> list[str]:
    """The asset paths of a prim's value clips (``clips``, and the older ``clip*`` metadata where this
    USD still knows it); clips named by a template are refused (the files a template names are known
    only when USD resolves values)."""
    keys = set(spec.ListInfoKeys())
    groups = []
    if "clips" in keys and isinstance(spec.GetInfo("clips"), dict):
        groups += [dict(g) for g in spec.GetInfo("clips").values() if isinstance(g, dict)]
    old = {"clipAssetPaths": "assetPaths", "clipManifestAssetPath": "manifestAssetPath"}
    old["clipTemplateAssetPath"] = "templateAssetPath"
    if keys & set(old):
        groups.append({new: spec.GetInfo(k) for k, new in old.items() if k in keys})
    out = []
    for g in groups:
        if g.get("templateAssetPath"):
            raise InputError(f"{where}: it names value clips by a template, which deftransfer does not read")
        out += [a.path for a in g.get("assetPaths") or []]
        if g.get("manifestAssetPath"):
            out.append(g["manifestAssetPath"].path)
    return [a for a in out if a]


def _open_stage(shown: str, layers: list | None = None):
    """The stage of a USD file, its layers opened through :func:`_open_layers` first, or an
    InputError saying why it cannot be opened."""
    _, Tf, Usd, _, _, _ = _pxr()
    layers = _open_layers(shown) if layers is None else layers
    try:
        stage = Usd.Stage.Open(layers[0], Usd.Stage.LoadAll)
    except Tf.ErrorException as exc:
        first = str(exc).strip().splitlines()[-1] if str(exc).strip() else "unreadable"
        raise InputError(f"cannot read {shown}: not a USD layer ({first.strip()})") from None
    if stage is None:
        raise InputError(f"cannot read {shown}: not a USD layer")
    return stage


def _find_mesh(stage, shown: str, want: str):
    """The one ``Mesh`` prim of the stage that holds what is wanted ("sequence" or "blendshapes")."""
    _, _, Usd, UsdGeom, UsdSkel, _ = _pxr()
    meshes = [UsdGeom.Mesh(p) for p in Usd.PrimRange(stage.GetPseudoRoot()) if p.IsA(UsdGeom.Mesh)]
    if not meshes:
        raise InputError(f"cannot read {shown}: it has no mesh (no UsdGeomMesh prim)")
    if want == "blendshapes":
        found = [m for m in meshes if UsdSkel.BindingAPI(m.GetPrim()).GetBlendShapesAttr().HasAuthoredValue()]
        if not found:
            raise InputError(f"cannot read {shown}: no mesh has blend shapes (skel:blendShapes)")
    else:
        animated = [m for m in meshes if m.GetPointsAttr().GetNumTimeSamples() > 0]
        found = animated or meshes
    if len(found) > 1:
        paths = ", ".join(str(m.GetPath()) for m in found[:4])
        raise InputError(f"cannot read {shown}: it has {len(found)} meshes ({paths}); give one mesh per file")
    return found[0]


def _int_samples(attr) -> list[np.ndarray]:
    """The attribute's default value and every time sample, as int64 arrays."""
    vals = [attr.Get()] + [attr.Get(t) for t in attr.GetTimeSamples()]
    return [np.asarray(v, dtype=np.int64) for v in vals if v is not None]


def _mesh_faces(mesh, shown: str) -> np.ndarray:
    """The mesh's triangles (m, 3) int64; refuses polygons and topology that changes over time."""
    counts = _int_samples(mesh.GetFaceVertexCountsAttr())
    index = _int_samples(mesh.GetFaceVertexIndicesAttr())
    where = f"cannot read {shown}: mesh {mesh.GetPath()}"
    if not counts or not index:
        raise InputError(f"{where} has no faces (faceVertexCounts / faceVertexIndices not authored)")
    if any(not np.array_equal(c, counts[0]) for c in counts) or any(
        not np.array_equal(i, index[0]) for i in index
    ):
        raise InputError(f"{where} changes its topology over time (time-sampled faces differ)")
    counts, index = counts[0], index[0]
    if counts.size == 0:
        raise InputError(f"{where} has no faces")
    if (counts != 3).any():
        i = int(np.argmax(counts != 3))
        raise InputError(
            f"{where}: face {i} has {counts[i]} corners; only triangles are read (triangulate first)"
        )
    if index.size != 3 * counts.size:
        raise InputError(f"{where}: {index.size} face vertex indices for {counts.size} triangles")
    return index.reshape(-1, 3)


def _points(attr, code, shown: str, what: str) -> np.ndarray:
    v = attr.Get(code)
    if v is None:
        raise InputError(f"cannot read {shown}: {what} has no points")
    P = np.asarray(v, dtype=np.float64).reshape(-1, 3)
    if not np.isfinite(P).all():
        raise InputError(f"cannot read {shown}: {what} has non-finite points")
    return P


def read_usd_sequence(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray, list[str], dict]:
    """Read every time sample of a USD mesh's points as one frame.

    Parameters
    ----------
    path : str or os.PathLike
        A USD layer with one mesh (or one mesh with time-sampled points among others).

    Returns
    -------
    X : (T, n, 3) float64
        One frame per time sample of ``points`` in time order; the default value if there is none.
    F : (m, 3) int64
    names : list of str
        ``customLayerData["deftransfer"]["frameNames"]`` if it names every frame, else ``frame-0001``, ...
    info : dict
        ``fps``, ``start_frame``, ``times`` (the time codes) and ``meta`` (``customLayerData["deftransfer"]``).

    Raises
    ------
    InputError
        Not a USD file, no mesh, several candidate meshes, polygons, changing topology, a frame with
        another vertex count, non-finite points.
    """
    shown = os.fspath(path)
    return _guard(_read_sequence, shown)


def _read_sequence(shown: str):
    """:func:`read_usd_sequence` on a path: a plain layer through :func:`_layer_sequence`, anything
    else (or anything that layer reading does not accept) through the stage."""
    layers = _open_layers(shown)
    X, F, samples, fps, custom = _layer_sequence(layers[0]) or _stage_sequence(shown, layers)
    as_mesh(X[0], F, shown)
    meta = _layer_meta(custom, shown)
    names = [str(s) for s in meta.pop("frameNames", [])]
    T = X.shape[0]
    names = check_names(names if len(names) == T else default_names(T), T, shown)
    check_timing(fps, samples[0] if samples else 1.0, 1, f"cannot read {shown}", names=_USD_TIMING)
    info = {
        "fps": float(fps),
        "start_frame": float(samples[0]) if samples else 1.0,
        "times": [float(t) for t in samples],
        "meta": meta,
    }
    return X, F, names, info


def _stage_sequence(shown: str, layers: list):
    """The sequence as the composed stage has it: frames, faces, time samples, fps, customLayerData."""
    _, _, Usd, _, _, _ = _pxr()
    stage = _open_stage(shown, layers)
    mesh = _find_mesh(stage, shown, "sequence")
    F = _mesh_faces(mesh, shown)
    attr = mesh.GetPointsAttr()
    samples = list(attr.GetTimeSamples())
    times = samples or [Usd.TimeCode.Default()]
    frames = [_points(attr, t, shown, f"mesh {mesh.GetPath()} at time {t}") for t in times]
    n = frames[0].shape[0]
    for t, P in zip(times, frames):
        if P.shape[0] != n:
            raise InputError(
                f"cannot read {shown}: mesh {mesh.GetPath()} changes its topology over time "
                f"({P.shape[0]} points at time {t}, {n} at the first)"
            )
    custom = stage.GetRootLayer().customLayerData
    return np.stack(frames), F, samples, stage.GetTimeCodesPerSecond(), custom


#: What a prim of a plain layer may carry: no composition arc (references, payloads, inherits,
#: specializes, variants), no ``active`` / ``instanceable`` / clips: nothing a stage would compose.
_PLAIN_PRIM_INFO = frozenset(
    {"specifier", "typeName", "kind", "documentation", "comment", "customData", "hidden"}
)
_PLAIN_TYPES = frozenset({"", "Xform", "Scope", "Mesh"})


def _plain_meshes(layer) -> list | None:
    """The ``Mesh`` prim specs of a layer a stage would show as it is, or None if it is not one: it
    has sublayers, or a prim that is not a ``def`` of a plain type with plain metadata."""
    Sdf, _, _ = _sdf()
    if layer.subLayerPaths:
        return None
    meshes, todo = [], list(layer.rootPrims)
    while todo:
        p = todo.pop()
        if p.specifier != Sdf.SpecifierDef or p.typeName not in _PLAIN_TYPES or len(p.variantSets):
            return None
        if not set(p.ListInfoKeys()) <= _PLAIN_PRIM_INFO:
            return None
        meshes += [p] if p.typeName == "Mesh" else []
        todo.extend(p.nameChildren)
    return meshes


def _spec_values(layer, attr) -> list:
    """An attribute spec's default value (if authored) and its time samples in time order."""
    vals = [attr.default] if attr.HasDefaultValue() else []
    return vals + [layer.QueryTimeSample(attr.path, t) for t in layer.ListTimeSamplesForPath(attr.path)]


def _layer_sequence(layer):
    """What :func:`_stage_sequence` returns, read from the layer's specs without a stage (no schema
    registry, no composition; ``Usd`` is not imported) when the file is one plain layer with one
    animated triangle mesh whose values are all well formed; None otherwise, and then the stage
    reads the file (and words any error)."""
    meshes = None if layer is None else _plain_meshes(layer)
    if not meshes:
        return None
    animated = [
        m
        for m in meshes
        if "points" in m.attributes and layer.ListTimeSamplesForPath(m.attributes["points"].path)
    ]
    if len(animated or meshes) != 1:
        return None
    mesh = (animated or meshes)[0]
    types = {"points": "point3f[]", "faceVertexCounts": "int[]", "faceVertexIndices": "int[]"}
    attrs = [mesh.attributes[k] if k in mesh.attributes else None for k in types]
    if any(a is None or str(a.typeName) != t for a, t in zip(attrs, types.values())):
        return None
    counts, index = (_spec_values(layer, a) for a in attrs[1:])
    if len(counts) != 1 or len(index) != 1:  # one value each: the topology does not change
        return None
    counts, index = np.asarray(counts[0], np.int64), np.asarray(index[0], np.int64)
    if counts.size == 0 or (counts != 3).any() or index.size != 3 * counts.size:
        return None
    samples = list(layer.ListTimeSamplesForPath(attrs[0].path))
    values = [layer.QueryTimeSample(attrs[0].path, t) for t in samples] or [attrs[0].default]
    if any(v is None for v in values) or len({len(v) for v in values}) != 1:
        return None
    X = np.stack([np.asarray(v, dtype=np.float64).reshape(-1, 3) for v in values])
    if not np.isfinite(X).all():
        return None
    return X, index.reshape(-1, 3), samples, layer.timeCodesPerSecond, layer.customLayerData


def _sparse(D: np.ndarray, tol: float) -> np.ndarray:
    """Indices of the rows of ``D`` (n, 3) longer than ``tol``."""
    return np.flatnonzero(np.linalg.norm(D, axis=1) > tol).astype(np.int32)


def write_usd_blendshapes(
    path: str | os.PathLike,
    neutral: Any,
    F: Any,
    deltas: Any,
    names: Any,
    *,
    sparse_tol: float = DEFAULT_SPARSE_TOL,
    mesh_name: str = "Target",
    meta: dict | None = None,
) -> dict:
    """Write a blendshape set as ``UsdSkelBlendShape`` prims with sparse offsets, atomically.

    Parameters
    ----------
    path : str or os.PathLike
        ``.usd`` / ``.usdc`` / ``.usda``.
    neutral : (n, 3) float
        The mesh's points.
    F : (m, 3) int
    deltas : (S, n, 3) float
        Shape k is ``neutral + deltas[k]``.
    names : sequence of str
        Shape names (any text; the prims get valid identifiers derived from them).
    sparse_tol : float
        Offsets no longer than ``sparse_tol`` × the neutral's bounding-box diagonal are left out.
    mesh_name : str
    meta : dict, optional

    Returns
    -------
    dict
        ``n_offsets`` (stored offsets per shape) and ``sparse_tol``.

    Notes
    -----
    Reading back gives each shape within ``sparse_tol`` × diagonal plus float32 rounding.
    """
    Sdf, Tf, Vt = _sdf()
    shown = os.fspath(path)
    V, F = as_mesh(neutral, F, shown)
    D = np.asarray(deltas, dtype=np.float64)
    if D.ndim != 3 or D.shape[1:] != V.shape or D.shape[0] == 0:
        raise InputError(f"{shown}: deltas should have shape (S, {V.shape[0]}, 3) with S ≥ 1, got {D.shape}")
    names = check_names(names, D.shape[0], shown, "shape")
    if not sparse_tol >= 0:
        raise InputError(f"sparse_tol should be ≥ 0, got {sparse_tol}")
    check_set_float32_range(V, D, f"cannot write {shown}")
    tol = sparse_tol * float(np.linalg.norm(V.max(axis=0) - V.min(axis=0)))
    layer, root = _new_layer("SkelRoot", meta)
    mesh, _, _ = _define_mesh(root, mesh_name, V, F)
    mesh.SetInfo("apiSchemas", Sdf.TokenListOp.Create(prependedItems=["SkelBindingAPI"]))
    used: set[str] = set()
    targets, counts = [], []
    for k, name in enumerate(names):
        ident = Tf.MakeValidIdentifier(name)
        while ident in used:
            ident = f"{ident}_{k}"
        used.add(ident)
        shape = Sdf.PrimSpec(mesh, ident, Sdf.SpecifierDef, "BlendShape")
        idx = _sparse(D[k], tol)
        _attribute(shape, "offsets", "Vector3fArray", _vec3f(Vt, D[k][idx]), uniform=True)
        _attribute(shape, "pointIndices", "IntArray", Vt.IntArray.FromNumpy(idx), uniform=True)
        targets.append(shape.path)
        counts.append(int(idx.size))
    _attribute(mesh, "skel:blendShapes", "TokenArray", Vt.TokenArray(names), uniform=True)
    rel = Sdf.RelationshipSpec(mesh, "skel:blendShapeTargets", custom=False)
    rel.targetPathList.explicitItems = targets
    _export_atomic(layer, shown)
    return {"n_offsets": counts, "sparse_tol": sparse_tol}


def _shape_deltas(stage, target, n: int, shown: str) -> np.ndarray:
    """One ``BlendShape`` prim's offsets as a dense (n, 3) array."""
    _, _, _, _, UsdSkel, _ = _pxr()
    shape = UsdSkel.BlendShape(stage.GetPrimAtPath(target))
    if not shape:
        raise InputError(f"cannot read {shown}: blend shape target {target} is not a BlendShape prim")
    where = f"cannot read {shown}: blend shape {target}"
    off = shape.GetOffsetsAttr().Get()
    off = np.zeros((0, 3)) if off is None else np.asarray(off, dtype=np.float64).reshape(-1, 3)
    if not np.isfinite(off).all():
        raise InputError(f"{where} has non-finite offsets")
    if shape.GetInbetweens():
        warnings.warn(f"{shown}: the in-betweens of blend shape {target} are ignored", stacklevel=3)
    D = np.zeros((n, 3))
    idx_attr = shape.GetPointIndicesAttr()
    if not idx_attr.HasAuthoredValue():
        if off.shape[0] != n:
            raise InputError(f"{where} has {off.shape[0]} dense offsets but the mesh has {n} points")
        return off
    idx = np.asarray(idx_attr.Get(), dtype=np.int64)
    if idx.size != off.shape[0]:
        raise InputError(f"{where} has {off.shape[0]} offsets for {idx.size} point indices")
    if idx.size and (idx.min() < 0 or idx.max() >= n):
        raise InputError(f"{where} refers to point {idx.max() if idx.max() >= n else idx.min()} of {n}")
    if np.unique(idx).size != idx.size:
        raise InputError(f"{where} names a point twice in pointIndices")
    D[idx] = off
    return D


def read_usd_blendshapes(
    path: str | os.PathLike,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[str], dict]:
    """Read a mesh's ``UsdSkelBlendShape`` set: the neutral, the faces, dense deltas and the names.

    Parameters
    ----------
    path : str or os.PathLike

    Returns
    -------
    neutral : (n, 3) float64
        The mesh's default points.
    F : (m, 3) int64
    deltas : (S, n, 3) float64
        Dense offsets (zero where a sparse shape names no offset), in ``skel:blendShapes`` order.
    names : list of str
        ``skel:blendShapes``.
    info : dict
        ``meta`` (``customLayerData["deftransfer"]``).

    Raises
    ------
    InputError
        No mesh with blend shapes, names and targets of different counts, offsets that do not fit the
        mesh, polygons or changing topology.
    """
    return _guard(_read_blendshapes, os.fspath(path))


def _read_blendshapes(shown: str):
    """:func:`read_usd_blendshapes` on a path."""
    _, _, Usd, _, UsdSkel, _ = _pxr()
    stage = _open_stage(shown)
    mesh = _find_mesh(stage, shown, "blendshapes")
    F = _mesh_faces(mesh, shown)
    V = _points(mesh.GetPointsAttr(), Usd.TimeCode.Default(), shown, f"mesh {mesh.GetPath()}")
    V, F = as_mesh(V, F, shown)
    binding = UsdSkel.BindingAPI(mesh.GetPrim())
    names = [str(s) for s in binding.GetBlendShapesAttr().Get() or []]
    targets = binding.GetBlendShapeTargetsRel().GetTargets()
    if not names:
        raise InputError(f"cannot read {shown}: mesh {mesh.GetPath()} names no blend shapes")
    if len(names) != len(targets):
        raise InputError(
            f"cannot read {shown}: mesh {mesh.GetPath()} names {len(names)} blend shapes "
            f"but has {len(targets)} blend shape targets"
        )
    if len(names) > MAX_SHAPES:
        raise InputError(
            f"cannot read {shown}: mesh {mesh.GetPath()} has {len(names)} blend shapes, more than the "
            f"{MAX_SHAPES} deftransfer reads from one set"
        )
    check_allocation((len(names), V.shape[0], 3), 8, f"cannot read {shown}", f"{len(names)} blend shapes")
    names = check_names(names, len(names), shown, "shape")
    D = np.stack([_shape_deltas(stage, t, V.shape[0], shown) for t in targets])
    meta = _layer_meta(stage.GetRootLayer().customLayerData, shown)
    return V, F, D, names, {"meta": meta}


def read_usd_mesh(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray]:
    """The mesh of a USD file: its mesh with blend shapes (a set), else its animated mesh (a
    sequence), else its one mesh; the mesh's default points (a set's neutral, the rest pose
    :func:`write_usd_sequence` stores), or its first time sample where it has no default.

    Raises
    ------
    InputError
        As :func:`read_usd_sequence`: not USD, no mesh or several candidates, polygons, changing
        topology, non-finite points; layers that the input policy refuses.
    """
    return _guard(_read_mesh, os.fspath(path))


def _read_mesh(shown: str):
    Usd = _pxr()[2]
    UsdSkel = _pxr()[4]
    stage = _open_stage(shown)
    meshes = [m for m in _all_meshes(stage)]
    shaped = [m for m in meshes if UsdSkel.BindingAPI(m.GetPrim()).GetBlendShapesAttr().HasAuthoredValue()]
    mesh = shaped[0] if len(shaped) == 1 else _find_mesh(stage, shown, "sequence")
    F = _mesh_faces(mesh, shown)
    attr = mesh.GetPointsAttr()
    times = list(attr.GetTimeSamples())
    has_default = attr.Get(Usd.TimeCode.Default()) is not None
    code = Usd.TimeCode.Default() if has_default or not times else times[0]
    V = _points(attr, code, shown, f"mesh {mesh.GetPath()}")
    return as_mesh(V, F, shown)


def _all_meshes(stage) -> list:
    _, _, Usd, UsdGeom, _, _ = _pxr()
    return [UsdGeom.Mesh(p) for p in Usd.PrimRange(stage.GetPseudoRoot()) if p.IsA(UsdGeom.Mesh)]


def _usd_header(shown: str) -> SequenceHeader:
    Usd = _pxr()[2]
    stage = _open_stage(shown)
    mesh = _find_mesh(stage, shown, "sequence")
    F = _mesh_faces(mesh, shown)
    attr = mesh.GetPointsAttr()
    times = list(attr.GetTimeSamples())
    first = _points(attr, times[0] if times else Usd.TimeCode.Default(), shown, f"mesh {mesh.GetPath()}")
    meta = _layer_meta(stage.GetRootLayer().customLayerData, shown)
    T = len(times) or 1
    names = [str(s) for s in meta.get("frameNames", [])]
    names = check_names(names if len(names) == T else default_names(T), T, shown)
    fps, _ = check_timing(stage.GetTimeCodesPerSecond(), 1.0, 1, f"cannot read {shown}", names=_USD_TIMING)
    return SequenceHeader(T, first.shape[0], F, names, fps)


#: USD stages this process opened for tasks: (path, size, mtime) → (stage, mesh, time codes). A text
#: layer is parsed whole when opened, so each worker parses a file once, not once per chunk.
_STAGES: OrderedDict[tuple, tuple] = OrderedDict()
MAX_CACHED_STAGES = 2


def _usd_stage(shown: str) -> tuple:
    """(stage, mesh, time codes) of a sequence file, from this process's cache if the file is unchanged."""
    st = os.stat(shown)
    key = (os.path.realpath(shown), st.st_size, st.st_mtime_ns)
    if key in _STAGES:
        _STAGES.move_to_end(key)
        return _STAGES[key]
    stage = _open_stage(shown)  # kept with the mesh: prims are valid while their stage lives
    mesh = _find_mesh(stage, shown, "sequence")
    times = list(mesh.GetPointsAttr().GetTimeSamples()) or [_pxr()[2].TimeCode.Default()]
    _STAGES[key] = (stage, mesh, times)
    while len(_STAGES) > MAX_CACHED_STAGES:
        _STAGES.popitem(last=False)
    return _STAGES[key]


def _usd_frames(shown: str, start: int, stop: int) -> np.ndarray:
    """The points of time samples ``start:stop`` only (a crate file's other samples stay unread)."""
    _, mesh, times = _usd_stage(shown)
    attr = mesh.GetPointsAttr()
    if stop > len(times):
        raise InputError(f"cannot read sequence {shown}: it has {len(times)} frames, frame {stop - 1} asked")
    P = [_points(attr, t, shown, f"mesh {mesh.GetPath()} at time {t}") for t in times[start:stop]]
    if any(x.shape != P[0].shape for x in P):
        raise InputError(
            f"cannot read sequence {shown}: mesh {mesh.GetPath()} changes its vertex count over time"
        )
    return np.stack(P)


def read_usd_header(path: str | os.PathLike) -> SequenceHeader:
    """The :class:`~deftransfer.io.npzseq.SequenceHeader` of a USD sequence (the first time sample's
    points are read for the vertex count; the other samples are not)."""
    return _guard(_usd_header, os.fspath(path))


def read_usd_frames(path: str | os.PathLike, start: int, stop: int) -> np.ndarray:
    """Time samples ``start:stop`` (k, n, 3) float64 of a USD sequence; the stage stays open in this
    process's small cache (``MAX_CACHED_STAGES``), so that the next range of the same unchanged file
    does not parse it again."""
    return _guard(lambda s: _usd_frames(s, start, stop), os.fspath(path))
