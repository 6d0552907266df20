"""glTF 2.0 blendshape sets: one triangle mesh with named morph targets (``.glb`` or ``.gltf``).

A set is written as one mesh with one primitive: ``POSITION`` (float32, the neutral), ``NORMAL`` (its
smooth vertex normals), ``indices`` (uint32 triangles) and one morph target per shape whose
``POSITION`` holds the shape's float32 vertex deltas and ``NORMAL`` the displacement of its normals;
the shapes' names are in ``mesh.extras.targetNames`` (the convention Blender and three.js use), the
default weights are zero, and the provenance is in ``asset.extras.deftransfer``. A ``.glb`` carries
its data in the binary chunk, a ``.gltf`` as one base64 ``data:`` URI, so each is a single file.
Writing is atomic, after the names and the float32 range of every value are checked.

Reading accepts what exporters write for such a set: ``.glb`` or ``.gltf`` (buffers in the binary
chunk, in ``data:`` URIs or in files next to it), interleaved buffer views (``byteStride``), sparse
accessors, ``uint8`` / ``uint16`` / ``uint32`` indices or none. It refuses, with the file and the
reason: several meshes or primitives (the vertex numbering would be ambiguous), non-triangle
primitives, a primitive without ``POSITION``, morph targets whose vertex count differs from the
mesh's, a set without morph targets, names that do not match the targets. glTF stores float32:
positions and deltas read back within float32 rounding (relative 2⁻²⁴ ≈ 6e-8). The node hierarchy
(transforms) is not applied: positions are the mesh's own.

The reader works on the document's plain JSON, through the package's input policy: the file and any
buffer file are read with ``read_regular`` (a regular file, bounded), the JSON with bounded nesting,
and every offset, stride and count is checked against the bytes it refers to before an array is made
(:class:`_Reader`); a buffer URI is a ``data:`` URI or a file inside the glTF's own folder.
``pygltflib`` (for writing) is imported on first use only.
"""

from __future__ import annotations

import base64
import json
import os
import re
import struct
import urllib.parse
from pathlib import Path
from typing import Any

import numpy as np

from .._checks import as_mesh, check_set_float32_range
from ..errors import InputError, missing_extra
from ._atomic import add_output_kind, atomic_write
from ._input import MAX_SHAPES, check_allocation, json_loads_bounded, read_regular
from .npzseq import check_names

__all__ = [
    "GLTF_EXTENSIONS",
    "OUTPUT_KIND",
    "write_gltf_blendshapes",
    "read_gltf_blendshapes",
    "read_gltf_mesh",
]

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
    except ImportError:
        raise missing_extra("pygltflib", "glTF files") from None
    return pygltflib


def _float_accessor(g, view: int, A: np.ndarray, bounds: bool = True) -> int:
    """Append a float32 VEC3 accessor on bufferView ``view``, with the min / max glTF requires of
    positions when ``bounds``."""
    extent = {}
    if bounds:
        extent = {"min": A.min(axis=0).tolist(), "max": A.max(axis=0).tolist()}
    g.accessors.append(
        _pygltflib().Accessor(
            bufferView=view, componentType=_FLOAT, count=int(A.shape[0]), type="VEC3", **extent
        )
    )
    return len(g.accessors) - 1


def _set_normals(V32: np.ndarray, F: np.ndarray, D32: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The neutral's vertex normals and each shape's normal displacement, computed on the positions
    the file stores (float32 neutral, neutral + float32 delta)."""
    from ..geometry import vertex_normals

    N0 = vertex_normals(V32.astype(np.float64), F)
    shapes = V32.astype(np.float64) + D32.astype(np.float64)
    return N0, vertex_normals(shapes, F) - N0


def _build(neutral: np.ndarray, F: np.ndarray, D: np.ndarray, names: list[str], meta: dict, normals: bool):
    """The glTF document and its one binary buffer: bufferViews in the order of the blobs (neutral
    positions, indices, [neutral normals], then per target its position deltas [and normal deltas])."""
    from .. import __version__

    gl = _pygltflib()
    V32, D32 = neutral.astype("<f4"), D.astype("<f4")
    base = [V32, F.astype("<u4")]
    per_target: list[list[np.ndarray]] = [[d] for d in D32]
    if normals:
        N0, dN = _set_normals(V32, F, D32)
        base.append(N0.astype("<f4"))
        for k, d in enumerate(dN):
            per_target[k].append(d.astype("<f4"))
    blobs = base + [b for t in per_target for b in t]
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
    attributes = gl.Attributes(POSITION=0)
    if normals:
        attributes.NORMAL = _float_accessor(g, 2, blobs[2], bounds=False)
    view, targets = len(base), []
    for t in per_target:
        a = gl.Attributes(POSITION=_float_accessor(g, view, t[0]))
        if normals:
            a.NORMAL = _float_accessor(g, view + 1, t[1], bounds=False)
        targets.append(a)
        view += len(t)
    prim = gl.Primitive(attributes=attributes, indices=1, mode=gl.TRIANGLES, targets=targets)
    g.meshes.append(
        gl.Mesh(name="Target", primitives=[prim], weights=[0.0] * len(D), extras={"targetNames": names})
    )
    return g, b"".join(b.tobytes() for b in blobs)


def write_gltf_blendshapes(
    path: str | os.PathLike,
    neutral: Any,
    F: Any,
    deltas: Any,
    names: Any,
    *,
    meta: dict | None = None,
    normals: bool = True,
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
    normals : bool
        Store smooth vertex normals: ``NORMAL`` on the primitive (the neutral's unit normals) and on
        every morph target (the displacement of the normals, as glTF defines a morph target's
        ``NORMAL``), :func:`deftransfer.geometry.vertex_normals` of the stored positions. Without
        them glTF viewers shade the mesh flat.

    Notes
    -----
    A viewer shows weights w as positions ``P0 + Σ w_k ΔP_k`` and normals
    ``normalize(N0 + Σ w_k ΔN_k)``; with ``ΔN_k = N(P0 + ΔP_k) − N(P0)`` each shape at weight 1
    carries its own exact normals.

    Examples
    --------
    >>> import tempfile, pathlib
    >>> V = np.eye(3); F = [[0, 1, 2]]; D = np.zeros((1, 3, 3)); D[0, 0, 2] = 0.5
    >>> p = pathlib.Path(tempfile.mkdtemp()) / "set.glb"
    >>> write_gltf_blendshapes(p, V, F, D, ["lift"])
    >>> N, F2, D2, names, info = read_gltf_blendshapes(p)
    >>> bool((N == V).all() and (D2 == D).all()), names, info["normals"].shape
    (True, ['lift'], (3, 3))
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
    g, blob = _build(V, F, D, names, meta, normals)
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


class _Reader:
    """One glTF document being read: its JSON (plain dicts and lists), its buffers, and field access
    that checks every value it hands out (type, range) so that a malformed document is refused with
    the field named rather than failing somewhere inside."""

    def __init__(self, shown: str, doc: dict, blob: bytes | None):
        self.shown, self.doc, self.blob = shown, doc, blob
        self.prefix = f"cannot read {shown}"
        self.buffers: dict[int, bytes] = {}

    def fail(self, msg: str) -> InputError:
        return InputError(f"{self.prefix}: {msg}")

    def items(self, key: str) -> list:
        """The top-level array ``key`` (absent: empty), each item an object."""
        got = self.doc.get(key, [])
        if not isinstance(got, list) or not all(isinstance(x, dict) for x in got):
            raise self.fail(f"'{key}' should be an array of objects")
        return got

    def item(self, key: str, i: Any, what: str) -> dict:
        """``doc[key][i]``, ``i`` checked to be an index of that array."""
        got = self.items(key)
        if not _is_int(i) or not 0 <= i < len(got):
            raise self.fail(f"{what} refers to {key[:-1]} {i!r}, which does not exist")
        return got[i]

    def uint(self, obj: dict, key: str, where: str, default: int | None = None, minimum: int = 0) -> int:
        """``obj[key]`` as an integer ≥ ``minimum`` (``default`` when absent; required without one)."""
        v = obj.get(key, default)
        if v is None:
            raise self.fail(f"{where} has no {key}")
        if not _is_int(v) or v < minimum:
            raise self.fail(f"{where} has {key} {v!r}; it should be an integer ≥ {minimum}")
        return int(v)

    def buffer(self, i: Any, what: str) -> bytes:
        """The bytes of buffer ``i``: the .glb binary chunk, a ``data:`` URI or a file beside the glTF."""
        if i in self.buffers:
            return self.buffers[i]
        b = self.item("buffers", i, what)
        length = self.uint(b, "byteLength", f"buffer {i}", minimum=1)
        uri = b.get("uri")
        if uri is None:
            if i != 0 or self.blob is None:
                raise self.fail(f"buffer {i} has no data (no uri and no binary chunk)")
            data = self.blob
        elif not isinstance(uri, str):
            raise self.fail(f"buffer {i} has a uri that is not a string")
        elif uri[:5].lower() == "data:":  # schemes are case-insensitive (RFC 3986, 3.1)
            data = self._data_uri(i, uri)
        else:
            data = self._beside(i, uri)
        if len(data) < length:
            raise self.fail(f"buffer {i} has {len(data)} bytes, not {length}")
        self.buffers[i] = data
        return data

    def _data_uri(self, i: int, uri: str) -> bytes:
        head, comma, body = uri.partition(",")
        if not comma or not head.endswith(";base64"):
            raise self.fail(f"buffer {i} has a data URI that is not base64 (data:...;base64,...)")
        try:
            return base64.b64decode(body, validate=True)
        except ValueError:
            raise self.fail(f"buffer {i} has a malformed data URI") from None

    def _beside(self, i: int, uri: str) -> bytes:
        """A buffer file named by a relative URI: it must resolve inside the glTF's own folder (no
        scheme, no absolute path, no ``..`` or link leading out) and be a regular file."""
        shown_uri = uri if len(uri) <= 80 else uri[:77] + "..."
        if _URI_SCHEME.match(uri):
            raise self.fail(
                f"buffer {i} has the URI {shown_uri!r}: deftransfer reads only data: URIs and files "
                "beside the glTF file"
            )
        path = urllib.parse.unquote(uri)
        if "\x00" in path or "\\" in path or path.startswith("/") or os.path.isabs(path):
            raise self.fail(
                f"buffer {i} has the URI {shown_uri!r}: an absolute path (a buffer file is named "
                "relative to the glTF file)"
            )
        folder = os.path.realpath(os.path.dirname(self.shown) or ".")
        target = os.path.realpath(os.path.join(folder, path))
        if os.path.commonpath([folder, target]) != folder:
            raise self.fail(
                f"buffer {i} has the URI {shown_uri!r}, which resolves outside the glTF file's folder"
            )
        prefix = f"{self.prefix}: buffer {i} ({shown_uri})"
        try:
            return read_regular(target, prefix)
        except FileNotFoundError:
            raise InputError(f"{prefix}: no such file") from None
        except OSError as exc:
            raise InputError(f"{prefix}: {exc.strerror or exc}") from None

    def view_array(
        self, view_i: Any, offset: int, count: int, dtype: str, width: int, what: str
    ) -> np.ndarray:
        """``count`` elements of ``width`` components from a buffer view, every byte bounds-checked:
        offsets and stride non-negative, the view inside its buffer, the elements inside the view."""
        view = self.item("bufferViews", view_i, what)
        where = f"bufferView {view_i}"
        item = np.dtype(dtype).itemsize
        elem = item * width
        v_off = self.uint(view, "byteOffset", where, default=0)
        v_len = self.uint(view, "byteLength", where, minimum=1)
        stride = view.get("byteStride")
        if stride is None:
            stride = elem
        elif not _is_int(stride) or not elem <= stride <= 252:
            raise self.fail(f"{where} has byteStride {stride!r}; {what} needs {elem}..252 bytes")
        data = self.buffer(view.get("buffer"), where)
        if v_off + v_len > len(data):
            raise self.fail(
                f"{where} holds bytes {v_off}..{v_off + v_len} of a buffer of {len(data)} bytes: it runs past "
                "the end of its buffer"
            )
        start = v_off + offset
        end = start + stride * (count - 1) + elem
        if end > v_off + v_len:
            raise self.fail(
                f"{what} reads bytes {start}..{end} but its {where} holds bytes {v_off}..{v_off + v_len}: "
                "it runs past the end of its buffer view"
            )
        A = np.ndarray((count, width), dtype=dtype, buffer=data, offset=start, strides=(stride, item))
        return A.astype(np.float64 if dtype == "<f4" else np.int64)

    def accessor(self, i: Any, what: str, kind: str, count: int | None = None) -> np.ndarray:
        """Accessor ``i`` as (count, width) float64 (``kind="float"``, VEC3) or int64 (``"index"``,
        unsigned scalars), sparse substitution applied; ``count``: the count it must have."""
        a = self.item("accessors", i, what)
        dtype, width = _COMPONENTS.get(a.get("componentType")), _WIDTH.get(a.get("type"))
        if dtype is None or width is None:
            raise self.fail(f"{what} has component type {a.get('componentType')!r} / type {a.get('type')!r}")
        if kind == "float" and (dtype != "<f4" or width != 3 or a.get("normalized", False) is not False):
            raise self.fail(
                f"{what} should be float VEC3, got {a.get('type')} of type {a.get('componentType')}"
            )
        if kind == "index" and (dtype not in ("u1", "<u2", "<u4") or width != 1):
            raise self.fail(f"{what} should be unsigned integer scalars")
        n = self.uint(a, "count", what, minimum=1)
        if count is not None and n != count:
            raise self.fail(f"{what} has {n} vertices but the mesh has {count}")
        check_allocation((n, width), 8, self.prefix, what)
        if a.get("bufferView") is None:
            if "byteOffset" in a:
                raise self.fail(f"{what} has a byteOffset but no bufferView")
            A = np.zeros((n, width), dtype=np.float64 if kind == "float" else np.int64)
        else:
            offset = self.uint(a, "byteOffset", what, default=0)
            A = self.view_array(a["bufferView"], offset, n, dtype, width, what)
        sp = a.get("sparse")
        if sp is not None:
            A = self._sparse(sp, A, dtype, width, what)
        if kind == "float" and not np.isfinite(A).all():
            raise self.fail(f"{what} has non-finite values")
        return A

    def _sparse(self, sp: Any, A: np.ndarray, dtype: str, width: int, what: str) -> np.ndarray:
        """``A`` with a sparse accessor's values substituted at its indices."""
        where = f"{what} (sparse)"
        if (
            not isinstance(sp, dict)
            or not isinstance(sp.get("indices"), dict)
            or not isinstance(sp.get("values"), dict)
        ):
            raise self.fail(f"{where} should have 'indices' and 'values' objects")
        count = self.uint(sp, "count", where, minimum=1)
        if count > A.shape[0]:
            raise self.fail(f"{where} substitutes {count} values in an accessor of {A.shape[0]}")
        ind, vals = sp["indices"], sp["values"]
        idt = _COMPONENTS.get(ind.get("componentType"))
        if idt not in ("u1", "<u2", "<u4"):
            raise self.fail(f"{where} has sparse indices that are not unsigned integers")
        idx = self.view_array(
            ind.get("bufferView"), self.uint(ind, "byteOffset", where, 0), count, idt, 1, where
        )
        val = self.view_array(
            vals.get("bufferView"), self.uint(vals, "byteOffset", where, 0), count, dtype, width, where
        )
        if idx.max() >= A.shape[0]:
            raise self.fail(f"{where} has a sparse index outside 0..{A.shape[0] - 1}")
        out = A.copy()
        out[idx[:, 0]] = val
        return out


def _is_int(v: Any) -> bool:
    """Whether a JSON value is an integer (not a boolean, not a float)."""
    return isinstance(v, int) and not isinstance(v, bool)


#: A URI with a scheme (``http:``, ``file:``, also a drive letter ``C:``): RFC 3986, section 3.1.
_URI_SCHEME = re.compile(r"^[A-Za-z][A-Za-z0-9+.\-]*:")


def _document(shown: str) -> _Reader:
    """The file read through the input policy (a regular file, at most ``MAX_INPUT_BYTES``), its
    JSON parsed with bounded nesting."""
    prefix = f"cannot read {shown}"
    try:
        data = read_regular(shown, prefix)
    except FileNotFoundError:
        raise InputError(f"{prefix}: no such file") from None
    except IsADirectoryError:
        raise InputError(f"{prefix}: it is a folder") from None
    except OSError as exc:
        raise InputError(f"{prefix}: {exc.strerror or exc}") from None
    text, blob = _split_glb(data, shown) if data[:4] == _GLB_MAGIC else (data, None)
    try:
        doc = json_loads_bounded(text.decode("utf-8"), prefix)
        if not isinstance(doc, dict) or not isinstance(doc.get("asset"), dict):
            raise ValueError("no 'asset' object")
        if not str(doc["asset"].get("version", "")).startswith("2."):
            raise ValueError(f"version {doc['asset'].get('version')!r}, 2.x expected")
    except InputError:
        raise
    except (ValueError, RecursionError) as exc:
        msg = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise InputError(f"{prefix}: not a glTF 2.0 file ({msg})") from None
    return _Reader(shown, doc, blob)


def _primitive(r: _Reader) -> tuple[dict, dict]:
    """The file's one mesh and its one triangle primitive."""
    meshes = r.items("meshes")
    if not meshes:
        raise r.fail("it has no mesh")
    prims = [m.get("primitives") for m in meshes]
    if not all(isinstance(p, list) and p and all(isinstance(x, dict) for x in p) for p in prims):
        raise r.fail("a mesh should have an array of primitive objects")
    if len(meshes) > 1 or len(prims[0]) != 1:
        k = sum(len(p) for p in prims)
        raise r.fail(
            f"it has {len(meshes)} meshes with {k} primitives; a blendshape set is read from one mesh "
            "with one primitive (join them first)"
        )
    prim = prims[0][0]
    if prim.get("mode", 4) != 4:
        raise r.fail(f"the primitive has mode {prim.get('mode')!r}, not triangles (4)")
    if not isinstance(prim.get("attributes"), dict) or prim["attributes"].get("POSITION") is None:
        raise r.fail("the primitive has no POSITION attribute")
    return meshes[0], prim


def _mesh(r: _Reader, prim: dict) -> tuple[np.ndarray, np.ndarray]:
    """The primitive's positions and triangles."""
    V = r.accessor(prim["attributes"]["POSITION"], "POSITION", "float")
    n = V.shape[0]
    if prim.get("indices") is None:
        if n % 3:
            raise r.fail(f"{n} vertices without indices is not a list of triangles")
        F = np.arange(n, dtype=np.int64).reshape(-1, 3)
    else:
        idx = r.accessor(prim["indices"], "indices", "index").ravel()
        if idx.size % 3:
            raise r.fail(f"{idx.size} indices is not a list of triangles")
        F = idx.reshape(-1, 3)
    return as_mesh(V, F, r.shown)


def _target_names(r: _Reader, mesh: dict, S: int) -> list[str]:
    extras = mesh.get("extras") if isinstance(mesh.get("extras"), dict) else {}
    names = extras.get("targetNames")
    if names is None:
        return [f"target-{k:02d}" for k in range(S)]
    if not isinstance(names, list) or len(names) != S or not all(isinstance(x, str) for x in names):
        got = len(names) if isinstance(names, list) else type(names).__name__
        raise r.fail(f"mesh.extras.targetNames has {got} names for {S} morph targets")
    return check_names(names, S, r.shown, "shape")


def _meta(r: _Reader) -> dict:
    """``asset.extras.deftransfer``: the provenance this package writes (a JSON object), or {}."""
    extras = r.doc["asset"].get("extras")
    meta = extras.get("deftransfer", {}) if isinstance(extras, dict) else {}
    if not isinstance(meta, dict):
        raise r.fail(f"asset.extras.deftransfer should be a JSON object, got {type(meta).__name__}")
    return meta


def read_gltf_mesh(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray]:
    """The triangle mesh of a glTF file's one mesh primitive, its morph targets (if any) unread.

    Parameters
    ----------
    path : str or os.PathLike
        ``.glb`` or ``.gltf``.

    Returns
    -------
    V : (n, 3) float64
        The primitive's ``POSITION`` (for a blendshape set, its neutral).
    F : (m, 3) int64

    Raises
    ------
    InputError
        As :func:`read_gltf_blendshapes`, but a file without morph targets is fine.
    """
    shown = os.fspath(path)
    return _guarded(shown, lambda r: _mesh(r, _primitive(r)[1]))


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
        ``meta`` (``asset.extras.deftransfer``, if any); ``normals`` (n, 3), the primitive's
        ``NORMAL`` or None; ``normal_deltas`` (S, n, 3), the targets' ``NORMAL`` displacements, or
        None unless every target has one.

    Raises
    ------
    InputError
        See the module docstring; also every field that is not what glTF 2.0 says it is (a negative
        or out-of-view offset or stride, a buffer URI that is not ``data:`` or a file beside the glTF,
        a buffer file that is not a regular file, counts that would allocate more than
        :data:`~._input.MAX_ARRAY_BYTES` per array, JSON nested deeper than
        :data:`~._input.MAX_JSON_DEPTH`, ``asset.extras.deftransfer`` that is not an object).
    """
    return _guarded(os.fspath(path), _read)


def _guarded(shown: str, read):
    """``read(reader)`` on the file, with what a structure of unexpected types makes Python raise
    as a one-line InputError."""
    r = _document(shown)
    try:
        return read(r)
    except InputError:
        raise
    except (AttributeError, TypeError, KeyError, IndexError, ValueError) as exc:
        msg = " ".join(str(exc).split()) or type(exc).__name__
        raise r.fail(f"malformed glTF structure ({type(exc).__name__}: {msg[:200]})") from None


def _read(r: _Reader):
    """:func:`read_gltf_blendshapes` on a document."""
    mesh, prim = _primitive(r)
    V, F = _mesh(r, prim)
    n = V.shape[0]
    targets = prim.get("targets")
    if not targets:
        raise r.fail("the mesh has no morph targets (an empty set)")
    if not isinstance(targets, list) or not all(isinstance(t, dict) for t in targets):
        raise r.fail("the primitive's 'targets' should be an array of objects")
    S = len(targets)
    if S > MAX_SHAPES:
        raise r.fail(f"it has {S} morph targets, more than the {MAX_SHAPES} deftransfer reads from one set")
    check_allocation((S, n, 3), 8, r.prefix, f"{S} morph targets of {n} vertices")
    names = _target_names(r, mesh, S)
    D = np.empty((S, n, 3))
    for k, t in enumerate(targets):
        what = f"morph target {k} ({names[k]!r})"
        if t.get("POSITION") is None:
            raise r.fail(f"{what} has no POSITION")
        n_k = r.uint(r.item("accessors", t["POSITION"], what), "count", f"{what} POSITION", minimum=1)
        if n_k != n:
            raise r.fail(f"{what} has {n_k} vertices but the mesh has {n}")
        D[k] = r.accessor(t["POSITION"], f"{what} POSITION", "float", count=n)
    normals = normal_deltas = None
    if prim["attributes"].get("NORMAL") is not None:
        normals = r.accessor(prim["attributes"]["NORMAL"], "NORMAL", "float", count=n)
    if all(t.get("NORMAL") is not None for t in targets):
        normal_deltas = np.empty((S, n, 3))
        for k, t in enumerate(targets):
            normal_deltas[k] = r.accessor(
                t["NORMAL"], f"morph target {k} ({names[k]!r}) NORMAL", "float", count=n
            )
    return V, F, D, names, {"meta": _meta(r), "normals": normals, "normal_deltas": normal_deltas}
