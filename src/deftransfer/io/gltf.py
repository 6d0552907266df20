"""glTF 2.0 blendshape sets: one triangle mesh with named morph targets (``.glb`` or ``.gltf``).

A set is written as one mesh with one primitive: ``POSITION`` (float32, the neutral), ``indices``
(uint32 triangles) and one morph target per shape whose ``POSITION`` holds the shape's float32
vertex deltas; the shapes' names are in ``mesh.extras.targetNames`` (the convention Blender and
three.js use), the default weights are zero, and the provenance is in ``asset.extras.deftransfer``.
A ``.glb`` carries its data in the binary chunk, a ``.gltf`` as one base64 ``data:`` URI, so each is
a single file. Writing is atomic.

Reading accepts what exporters write for such a set: ``.glb`` or ``.gltf`` (buffers in the binary
chunk, in ``data:`` URIs or in files next to it), interleaved buffer views (``byteStride``), sparse
accessors, ``uint8`` / ``uint16`` / ``uint32`` indices or none. It refuses, with the file and the
reason: several meshes or primitives (the vertex numbering would be ambiguous), non-triangle
primitives, a primitive without ``POSITION``, morph targets whose vertex count differs from the
mesh's, a set without morph targets, names that do not match the targets. glTF stores float32:
positions and deltas read back within float32 rounding (relative 2⁻²⁴ ≈ 6e-8). The node hierarchy
(transforms) is not applied: positions are the mesh's own.

``pygltflib`` is imported on first use only.
"""

from __future__ import annotations

import base64
import json
import os
import re
import struct
from pathlib import Path
from typing import Any

import numpy as np

from .._checks import as_mesh, check_set_float32_range
from ..errors import InputError, MissingDependencyError
from ._atomic import add_output_kind, atomic_write
from .npzseq import check_names

__all__ = ["GLTF_EXTENSIONS", "OUTPUT_KIND", "write_gltf_blendshapes", "read_gltf_blendshapes"]

#: File extensions of glTF 2.0 files (binary, JSON).
GLTF_EXTENSIONS = (".glb", ".gltf")

_ARRAY_BUFFER, _ELEMENT_ARRAY_BUFFER = 34962, 34963
_FLOAT, _UINT = 5126, 5125
_COMPONENTS = {5120: "i1", 5121: "u1", 5122: "<i2", 5123: "<u2", 5125: "<u4", 5126: "<f4"}
_WIDTH = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT2": 4, "MAT3": 9, "MAT4": 16}
_GLB_MAGIC, _JSON_CHUNK, _BIN_CHUNK = b"glTF", 0x4E4F534A, 0x004E4942
#: The output kind (:func:`~deftransfer.io.check_output_path`) of a glTF file.
OUTPUT_KIND = "gltf"
#: Bytes of an existing ``.gltf`` searched for the ``"asset"`` object every glTF document has.
_PROBE_BYTES = 1 << 20
_ASSET_OBJECT = re.compile(rb'"asset"\s*:\s*\{')


def _looks_like_gltf(fh) -> bool:
    """Whether the open file is a ``.glb`` (its magic) or a JSON object with an ``"asset"`` object in
    its first MiB (a ``.gltf``): what a glTF output may replace."""
    head = fh.read(_PROBE_BYTES)
    return head[:4] == _GLB_MAGIC or (head.lstrip()[:1] == b"{" and _ASSET_OBJECT.search(head) is not None)


add_output_kind(OUTPUT_KIND, _looks_like_gltf, "a glTF file")


def _pygltflib():
    """:mod:`pygltflib`, imported on first use."""
    try:
        import pygltflib
    except ImportError as exc:
        raise MissingDependencyError(
            f"glTF files need the pygltflib package (pip install pygltflib): {exc}"
        ) from None
    return pygltflib


def _float_accessor(g, view: int, A: np.ndarray) -> int:
    """Append a float32 VEC3 accessor (with the min / max glTF requires) on bufferView ``view``."""
    g.accessors.append(
        _pygltflib().Accessor(
            bufferView=view,
            componentType=_FLOAT,
            count=int(A.shape[0]),
            type="VEC3",
            min=A.min(axis=0).tolist() if A.shape[0] else [0.0] * 3,
            max=A.max(axis=0).tolist() if A.shape[0] else [0.0] * 3,
        )
    )
    return len(g.accessors) - 1


def _build(neutral: np.ndarray, F: np.ndarray, D: np.ndarray, names: list[str], meta: dict):
    """The glTF document and its one binary buffer."""
    from .. import __version__

    gl = _pygltflib()
    blobs = [neutral.astype("<f4"), F.astype("<u4")] + [d.astype("<f4") for d in D]
    g = gl.GLTF2(
        asset=gl.Asset(version="2.0", generator=f"deftransfer {__version__}", extras={"deftransfer": meta}),
        scenes=[gl.Scene(nodes=[0])],
        scene=0,
        nodes=[gl.Node(mesh=0, name="Target")],
    )
    offset = 0
    for i, b in enumerate(blobs):
        target = _ELEMENT_ARRAY_BUFFER if i == 1 else _ARRAY_BUFFER
        g.bufferViews.append(gl.BufferView(buffer=0, byteOffset=offset, byteLength=b.nbytes, target=target))
        offset += b.nbytes
    _float_accessor(g, 0, blobs[0])
    g.accessors.append(gl.Accessor(bufferView=1, componentType=_UINT, count=int(F.size), type="SCALAR"))
    targets = [gl.Attributes(POSITION=_float_accessor(g, 2 + k, blobs[2 + k])) for k in range(len(D))]
    prim = gl.Primitive(attributes=gl.Attributes(POSITION=0), indices=1, mode=gl.TRIANGLES, targets=targets)
    g.meshes.append(
        gl.Mesh(name="Target", primitives=[prim], weights=[0.0] * len(D), extras={"targetNames": names})
    )
    return g, b"".join(b.tobytes() for b in blobs)


def write_gltf_blendshapes(
    path: str | os.PathLike, neutral: Any, F: Any, deltas: Any, names: Any, *, meta: dict | None = None
) -> None:
    """Write a blendshape set as a glTF mesh with named morph targets, atomically.

    Parameters
    ----------
    path : str or os.PathLike
        ``.glb`` (binary) or ``.gltf`` (JSON with the data embedded as a ``data:`` URI).
    neutral : (n, 3) float
        The mesh (stored float32).
    F : (m, 3) int
        Triangles (stored uint32).
    deltas : (S, n, 3) float
        Shape k is ``neutral + deltas[k]`` (stored as float32 morph-target deltas).
    names : sequence of str
        Shape names, stored in ``mesh.extras.targetNames``.
    meta : dict, optional
        JSON-serialisable provenance, stored in ``asset.extras.deftransfer``.

    Examples
    --------
    >>> import tempfile, pathlib
    >>> V = np.eye(3); F = [[0, 1, 2]]; D = np.zeros((1, 3, 3)); D[0, 0, 2] = 0.5
    >>> p = pathlib.Path(tempfile.mkdtemp()) / "set.glb"
    >>> write_gltf_blendshapes(p, V, F, D, ["lift"])
    >>> N, F2, D2, names, info = read_gltf_blendshapes(p)
    >>> bool((N == V).all() and (D2 == D).all()), names
    (True, ['lift'])
    """
    shown = os.fspath(path)
    ext = Path(shown).suffix.lower()
    if ext not in GLTF_EXTENSIONS:
        raise InputError(f"cannot write {shown}: a glTF file ends in .glb or .gltf")
    V, F = as_mesh(neutral, F, shown)
    D = np.asarray(deltas, dtype=np.float64)
    if D.ndim != 3 or D.shape[1:] != V.shape or D.shape[0] == 0:
        raise InputError(f"{shown}: deltas should have shape (S, {V.shape[0]}, 3) with S ≥ 1, got {D.shape}")
    names = check_names(names, D.shape[0], shown, "shape")
    check_set_float32_range(V, D, f"cannot write {shown}")
    meta = json.loads(json.dumps(meta or {}, default=str))
    g, blob = _build(V, F, D, names, meta)
    gl = _pygltflib()
    if ext == ".glb":
        g.buffers = [gl.Buffer(byteLength=len(blob))]
        g.set_binary_blob(blob)
        data = b"".join(g.save_to_bytes())
    else:
        uri = "data:application/octet-stream;base64," + base64.b64encode(blob).decode("ascii")
        g.buffers = [gl.Buffer(byteLength=len(blob), uri=uri)]
        data = g.gltf_to_json(separators=(",", ":"), indent=None).encode("utf-8")
    with atomic_write(shown, "wb") as f:
        f.write(data)


# ----------------------------------------------------------------------------------------------------
# reading
# ----------------------------------------------------------------------------------------------------


def _split_glb(data: bytes, shown: str) -> tuple[bytes, bytes | None]:
    """The JSON and binary chunks of a ``.glb`` container, checked against its header."""
    bad = f"cannot read {shown}: not a valid .glb file"
    if len(data) < 20:
        raise InputError(f"{bad} ({len(data)} bytes)")
    magic, version, length = struct.unpack_from("<4sII", data)
    if magic != _GLB_MAGIC or version != 2:
        raise InputError(f"{bad} (header {magic!r}, version {version}; glTF 2.0 expected)")
    if length != len(data):
        raise InputError(f"{bad} (the header says {length} bytes, the file has {len(data)}: truncated?)")
    chunks, pos = {}, 12
    while pos + 8 <= len(data):
        size, kind = struct.unpack_from("<II", data, pos)
        if pos + 8 + size > len(data):
            raise InputError(f"{bad} (chunk at byte {pos} runs past the end of the file)")
        chunks.setdefault(kind, data[pos + 8 : pos + 8 + size])
        pos += 8 + size
    if _JSON_CHUNK not in chunks:
        raise InputError(f"{bad} (no JSON chunk)")
    return chunks[_JSON_CHUNK], chunks.get(_BIN_CHUNK)


def _document(shown: str):
    """The parsed glTF document and its binary chunk (``.glb``) or ``None``."""
    gl = _pygltflib()
    try:
        data = Path(shown).read_bytes()
    except FileNotFoundError:
        raise InputError(f"cannot read {shown}: no such file") from None
    except IsADirectoryError:
        raise InputError(f"cannot read {shown}: it is a folder") from None
    text, blob = _split_glb(data, shown) if data[:4] == _GLB_MAGIC else (data, None)
    try:
        obj = json.loads(text.decode("utf-8"))
        if not isinstance(obj, dict) or not isinstance(obj.get("asset"), dict):
            raise ValueError("no 'asset' object")
        if not str(obj["asset"].get("version", "")).startswith("2."):
            raise ValueError(f"version {obj['asset'].get('version')!r}, 2.x expected")
        g = gl.GLTF2.from_json(json.dumps(obj), infer_missing=True)
    except (ValueError, TypeError, KeyError, AttributeError) as exc:
        msg = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise InputError(f"cannot read {shown}: not a glTF 2.0 file ({msg})") from None
    return g, blob


def _buffer(g, i: int, blob: bytes | None, shown: str, cache: dict) -> bytes:
    """The bytes of buffer ``i``: the .glb binary chunk, a ``data:`` URI or a file next to ``shown``."""
    if i in cache:
        return cache[i]
    if not 0 <= i < len(g.buffers):
        raise InputError(f"cannot read {shown}: buffer {i} does not exist")
    uri = g.buffers[i].uri
    if uri is None:
        if blob is None:
            raise InputError(f"cannot read {shown}: buffer {i} has no data (no uri and no binary chunk)")
        data = blob
    elif uri.startswith("data:"):
        try:
            data = base64.b64decode(uri.split(",", 1)[1], validate=True)
        except (IndexError, ValueError):
            raise InputError(f"cannot read {shown}: buffer {i} has a malformed data URI") from None
    else:
        ref = Path(shown).parent / uri
        try:
            data = ref.read_bytes()
        except OSError as exc:
            raise InputError(f"cannot read {shown}: buffer {i} ({uri}): {exc.strerror or exc}") from None
    if len(data) < (g.buffers[i].byteLength or 0):
        raise InputError(
            f"cannot read {shown}: buffer {i} has {len(data)} bytes, not {g.buffers[i].byteLength}"
        )
    cache[i] = data
    return data


def _view_array(g, view_i, offset, count, dtype, width, blob, shown, cache, what) -> np.ndarray:
    """``count`` elements of ``width`` components from a buffer view, bounds-checked."""
    if view_i is None or not 0 <= view_i < len(g.bufferViews):
        raise InputError(f"cannot read {shown}: {what} refers to bufferView {view_i}, which does not exist")
    view = g.bufferViews[view_i]
    data = _buffer(g, view.buffer, blob, shown, cache)
    item = np.dtype(dtype).itemsize
    stride = view.byteStride or item * width
    start = (view.byteOffset or 0) + (offset or 0)
    end = start + stride * (count - 1) + item * width if count else start
    if end > (view.byteOffset or 0) + view.byteLength or (view.byteOffset or 0) + view.byteLength > len(data):
        raise InputError(f"cannot read {shown}: {what} runs past the end of its buffer view")
    A = np.ndarray((count, width), dtype=dtype, buffer=data, offset=start, strides=(stride, item))
    return A.astype(np.float64 if dtype == "<f4" else np.int64)


def _accessor(g, i, blob, shown: str, cache: dict, what: str, kind: str) -> np.ndarray:
    """Accessor ``i`` as (count, width) float64 (``kind="float"``) or int64 (``"index"``), sparse applied."""
    if i is None or not 0 <= i < len(g.accessors):
        raise InputError(f"cannot read {shown}: {what} refers to accessor {i}, which does not exist")
    a = g.accessors[i]
    dtype, width = _COMPONENTS.get(a.componentType), _WIDTH.get(a.type)
    if dtype is None or width is None:
        raise InputError(f"cannot read {shown}: {what} has component type {a.componentType} / type {a.type}")
    if kind == "float" and (dtype != "<f4" or width != 3 or a.normalized):
        raise InputError(
            f"cannot read {shown}: {what} should be float VEC3, got {a.type} of type {a.componentType}"
        )
    if kind == "index" and (dtype not in ("u1", "<u2", "<u4") or width != 1):
        raise InputError(f"cannot read {shown}: {what} should be unsigned integer scalars")
    if a.bufferView is None:
        A = np.zeros((a.count, width), dtype=np.float64 if kind == "float" else np.int64)
    else:
        A = _view_array(g, a.bufferView, a.byteOffset, a.count, dtype, width, blob, shown, cache, what)
    sp = a.sparse
    if sp is not None and _field(sp, "count"):
        A = _apply_sparse(g, sp, A, dtype, width, blob, shown, cache, what)
    if kind == "float" and not np.isfinite(A).all():
        raise InputError(f"cannot read {shown}: {what} has non-finite values")
    return A


def _apply_sparse(
    g, sp, A: np.ndarray, dtype, width: int, blob, shown: str, cache: dict, what: str
) -> np.ndarray:
    """``A`` with a sparse accessor's values substituted at its indices."""
    ind, vals, count = _field(sp, "indices"), _field(sp, "values"), int(_field(sp, "count"))
    idt = _COMPONENTS.get(_field(ind, "componentType"))
    if idt not in ("u1", "<u2", "<u4"):
        raise InputError(f"cannot read {shown}: {what} has sparse indices that are not unsigned integers")
    args = (blob, shown, cache, what)
    idx = _view_array(g, _field(ind, "bufferView"), _field(ind, "byteOffset"), count, idt, 1, *args)
    val = _view_array(g, _field(vals, "bufferView"), _field(vals, "byteOffset"), count, dtype, width, *args)
    if idx.max() >= A.shape[0]:
        raise InputError(f"cannot read {shown}: {what} has a sparse index outside 0..{A.shape[0] - 1}")
    out = A.copy()
    out[idx[:, 0]] = val
    return out


def _field(obj, key: str):
    """``obj.key`` of a parsed glTF object, which the parser leaves as a dict in some cases."""
    if isinstance(obj, dict):
        return obj.get(key)
    return getattr(obj, key, None)


def _primitive(g, shown: str):
    """The file's one mesh and its one triangle primitive."""
    if not g.meshes:
        raise InputError(f"cannot read {shown}: it has no mesh")
    if len(g.meshes) > 1 or len(g.meshes[0].primitives) != 1:
        k = sum(len(m.primitives) for m in g.meshes)
        raise InputError(
            f"cannot read {shown}: it has {len(g.meshes)} meshes with {k} primitives; a blendshape set "
            "is read from one mesh with one primitive (join them first)"
        )
    prim = g.meshes[0].primitives[0]
    if prim.mode not in (None, 4):
        raise InputError(f"cannot read {shown}: the primitive has mode {prim.mode}, not triangles (4)")
    if _field(prim.attributes, "POSITION") is None:
        raise InputError(f"cannot read {shown}: the primitive has no POSITION attribute")
    return g.meshes[0], prim


def _target_names(mesh, S: int, shown: str) -> list[str]:
    extras = mesh.extras if isinstance(mesh.extras, dict) else {}
    names = extras.get("targetNames")
    if names is None:
        return [f"target-{k:02d}" for k in range(S)]
    if not isinstance(names, list) or len(names) != S:
        got = len(names) if isinstance(names, list) else type(names).__name__
        raise InputError(
            f"cannot read {shown}: mesh.extras.targetNames has {got} names for {S} morph targets"
        )
    return check_names(names, S, shown, "shape")


def read_gltf_blendshapes(
    path: str | os.PathLike,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[str], dict]:
    """Read a glTF mesh with morph targets as a blendshape set.

    Parameters
    ----------
    path : str or os.PathLike
        ``.glb`` or ``.gltf``.

    Returns
    -------
    neutral : (n, 3) float64
        The primitive's ``POSITION``.
    F : (m, 3) int64
        Its triangles (``indices``, or consecutive vertex triples without indices).
    deltas : (S, n, 3) float64
        Each morph target's ``POSITION`` deltas.
    names : list of str
        ``mesh.extras.targetNames``, or ``target-00``, ... without them.
    info : dict
        ``meta`` (``asset.extras.deftransfer``, if any).

    Raises
    ------
    InputError
        See the module docstring.
    """
    shown = os.fspath(path)
    try:
        return _read(shown)
    except (AttributeError, TypeError, KeyError, IndexError, ValueError) as exc:
        if isinstance(exc, InputError):
            raise
        msg = " ".join(str(exc).split()) or type(exc).__name__
        raise InputError(
            f"cannot read {shown}: malformed glTF structure ({type(exc).__name__}: {msg})"
        ) from None


def _read(shown: str):
    """:func:`read_gltf_blendshapes` on a path, letting malformed structures raise what they raise."""
    g, blob = _document(shown)
    mesh, prim = _primitive(g, shown)
    cache: dict = {}
    V = _accessor(g, _field(prim.attributes, "POSITION"), blob, shown, cache, "POSITION", "float")
    n = V.shape[0]
    if prim.indices is None:
        if n % 3:
            raise InputError(f"cannot read {shown}: {n} vertices without indices is not a list of triangles")
        F = np.arange(n, dtype=np.int64).reshape(-1, 3)
    else:
        idx = _accessor(g, prim.indices, blob, shown, cache, "indices", "index").ravel()
        if idx.size % 3:
            raise InputError(f"cannot read {shown}: {idx.size} indices is not a list of triangles")
        F = idx.reshape(-1, 3)
    V, F = as_mesh(V, F, shown)
    if not prim.targets:
        raise InputError(f"cannot read {shown}: the mesh has no morph targets (an empty set)")
    names = _target_names(mesh, len(prim.targets), shown)
    D = np.empty((len(prim.targets), n, 3))
    for k, t in enumerate(prim.targets):
        what = f"morph target {k} ({names[k]!r})"
        pos = _field(t, "POSITION")
        if pos is None:
            raise InputError(f"cannot read {shown}: {what} has no POSITION")
        Dk = _accessor(g, pos, blob, shown, cache, f"{what} POSITION", "float")
        if Dk.shape[0] != n:
            raise InputError(f"cannot read {shown}: {what} has {Dk.shape[0]} vertices but the mesh has {n}")
        D[k] = Dk
    extras = g.asset.extras if isinstance(g.asset.extras, dict) else {}
    return V, F, D, names, {"meta": extras.get("deftransfer", {})}
