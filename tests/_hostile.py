"""Builders of hostile files and the checks every hostile case shares: one ``error:`` line, nothing
changed on disk, a run under an address-space limit. Zip archives and glTF documents are written by
hand here so that any field can lie (a member inflating far beyond its size, an accessor reading
outside its view)."""

from __future__ import annotations

import hashlib
import io
import json
import os
import resource
import stat
import struct
import subprocess
import sys
import zlib
from pathlib import Path

import numpy as np

GiB = 2**30


def one_error(err: str) -> str:
    """The single error line, which must come last (after any progress lines); no traceback."""
    lines = err.strip().splitlines()
    errors = [line for line in lines if line.startswith("error:")]
    assert len(errors) == 1 and lines[-1] == errors[0] and "Traceback" not in err, err
    return errors[0]


def tree(root: Path) -> dict[str, tuple]:
    """Every entry under ``root`` (not following links): kind and content hash / link target."""
    out = {}
    for dirpath, dirnames, filenames in os.walk(root):
        for name in dirnames + filenames:
            p = Path(dirpath) / name
            st_ = os.lstat(p)
            if stat.S_ISLNK(st_.st_mode):
                out[str(p)] = ("link", os.readlink(p))
            elif stat.S_ISREG(st_.st_mode):
                out[str(p)] = ("file", hashlib.sha256(p.read_bytes()).hexdigest())
            else:
                out[str(p)] = (stat.S_IFMT(st_.st_mode),)
    return out


def run_limited(argv: list[str], *, address_space: int = 4 * GiB, timeout: float = 60):
    """``python -m deftransfer.cli ARGV`` under an address-space limit; (exit code, stderr)."""

    def limit():
        resource.setrlimit(resource.RLIMIT_AS, (address_space, address_space))

    r = subprocess.run(
        [sys.executable, "-m", "deftransfer.cli", *map(str, argv)],
        preexec_fn=limit,
        capture_output=True,
        text=True,
        timeout=timeout,
    )
    return r.returncode, r.stderr


def _zip(path: Path, members: list[tuple]) -> None:
    """A zip archive of (name, stored bytes, method, crc, uncompressed size[, compressed size]),
    written by hand so that a member can be a deflate stream far larger once inflated than what is
    written, or claim more stored bytes than it has."""
    local, central = bytearray(), bytearray()
    for name, data, method, crc, size, *claimed in members:
        n = name.encode()
        off = len(local)
        csize = claimed[0] if claimed else len(data)
        local += struct.pack("<IHHHHHIIIHH", 0x04034B50, 20, 0, method, 0, 0x21, crc, csize, size, len(n), 0)
        local += n + data
        central += struct.pack(
            "<IHHHHHHIIIHHHHHII", 0x02014B50, 20, 20, 0, method, 0, 0x21, crc, csize, size, len(n),
            0, 0, 0, 0, 0, off,
        )  # fmt: skip
        central += n
    eocd = struct.pack("<IHHHHIIH", 0x06054B50, 0, 0, len(members), len(members), len(central), len(local), 0)
    path.write_bytes(bytes(local + central + eocd))


def _stored(name: str, data: bytes) -> tuple[str, bytes, int, int, int]:
    return (name, data, 0, zlib.crc32(data), len(data))


def _bomb_member(name: str, n_rows: int, shape: tuple | None = None) -> tuple[str, bytes, int, int, int]:
    """``name`` as an honest (n_rows, 3) float64 .npy of zeros (its header saying ``shape`` instead,
    of as many items), deflated: ~1000 times smaller."""
    hdr = np.lib.format.header_data_from_array_1_0(np.zeros((0, 3)))
    hdr["shape"] = (n_rows, 3) if shape is None else shape
    buf = io.BytesIO()
    np.lib.format.write_array_header_1_0(buf, hdr)
    head, size = buf.getvalue(), len(buf.getvalue()) + 24 * n_rows
    chunk = bytes(1 << 24)
    c = zlib.compressobj(9, zlib.DEFLATED, -15)
    parts = [c.compress(head) + c.flush(zlib.Z_FULL_FLUSH)]
    block = c.compress(chunk) + c.flush(zlib.Z_FULL_FLUSH)  # the same bytes for every further chunk
    n_full, rest = divmod(24 * n_rows - len(chunk), len(chunk))
    parts += [block] * (n_full + 1) + [c.compress(bytes(rest)) + c.flush()]
    crc = zlib.crc32(head)
    for _ in range(n_full + 1):
        crc = zlib.crc32(chunk, crc)
    return (name, b"".join(parts), 8, zlib.crc32(bytes(rest), crc), size)


def _doc(V, F, D, names, *, index_type="<u4", stride=False, sparse=False, indices=True, external=None):
    """A glTF document (dict) and its buffer, built without the library's writer."""
    blob, views, accessors = bytearray(), [], []

    def view(data: bytes, target=None, byte_stride=None):
        while len(blob) % 4:
            blob.append(0)
        v = {"buffer": 0, "byteOffset": len(blob), "byteLength": len(data)}
        if target:
            v["target"] = target
        if byte_stride:
            v["byteStride"] = byte_stride
        blob.extend(data)
        views.append(v)
        return len(views) - 1

    def vec3(A, **extra):
        A = np.asarray(A, np.float32)
        acc = {
            "componentType": 5126,
            "count": len(A),
            "type": "VEC3",
            "min": A.min(0).tolist(),
            "max": A.max(0).tolist(),
        }
        acc.update(extra)
        accessors.append(acc)
        return len(accessors) - 1

    if stride:  # positions interleaved with a second (unused) VEC3, stride 24
        inter = np.hstack([V, -V]).astype("<f4")
        pos = vec3(V, bufferView=view(inter.tobytes(), 34962, 24))
    else:
        pos = vec3(V, bufferView=view(V.astype("<f4").tobytes(), 34962))
    targets = []
    for d in D:
        if sparse:
            idx = np.flatnonzero(np.abs(d).max(axis=1) > 0).astype("<u4")
            d32 = d.astype(np.float32)
            acc = {
                "componentType": 5126,
                "count": len(V),
                "type": "VEC3",
                "min": d32.min(0).tolist(),
                "max": d32.max(0).tolist(),
            }
            if idx.size:  # an all-zero target is an accessor without data
                acc["sparse"] = {
                    "count": int(idx.size),
                    "indices": {"bufferView": view(idx.tobytes()), "componentType": 5125},
                    "values": {"bufferView": view(d32[idx].tobytes())},
                }
            accessors.append(acc)
            targets.append({"POSITION": len(accessors) - 1})
        else:
            targets.append({"POSITION": vec3(d, bufferView=view(d.astype("<f4").tobytes(), 34962))})
    prim = {"attributes": {"POSITION": pos}, "mode": 4, "targets": targets}
    if indices:
        ctype = {"<u2": 5123, "<u4": 5125}[index_type]
        accessors.append(
            {
                "bufferView": view(F.astype(index_type).tobytes(), 34963),
                "componentType": ctype,
                "count": F.size,
                "type": "SCALAR",
            }
        )
        prim["indices"] = len(accessors) - 1
    while len(blob) % 4:
        blob.append(0)
    buf = {"byteLength": len(blob)}
    if external:
        buf["uri"] = external
    doc = {
        "asset": {"version": "2.0"},
        "scene": 0,
        "scenes": [{"nodes": [0]}],
        "nodes": [{"mesh": 0}],
        "meshes": [{"primitives": [prim], "weights": [0.0] * len(D), "extras": {"targetNames": names}}],
        "buffers": [buf],
        "bufferViews": views,
        "accessors": accessors,
    }
    return doc, bytes(blob)


def _glb(doc, blob) -> bytes:
    js = json.dumps(doc).encode()
    js += b" " * (-len(js) % 4)
    total = 12 + 8 + len(js) + 8 + len(blob)
    return (
        struct.pack("<4sII", b"glTF", 2, total)
        + struct.pack("<II", len(js), 0x4E4F534A)
        + js
        + struct.pack("<II", len(blob), 0x004E4942)
        + blob
    )


def correspondence_dir(d: Path):
    """A sphere → ellipsoid correspondence ``d/c.npz`` (identity pairs) and three source poses
    ``d/pose-{1,2,3}.obj``; returns (Vs, Fs, Vt, Ft, poses)."""
    from _meshes import bend, icosphere
    from deftransfer.io import save_correspondence, write_mesh

    Vs, Fs = icosphere(1, (1.0, 0.8, 0.6))
    Vt, Ft = icosphere(1, (1.1, 0.75, 0.6))
    P = np.c_[np.arange(len(Fs)), np.arange(len(Fs))]
    save_correspondence(d / "c.npz", Vs, Fs, Vt, Ft, P, {"method": "test"})
    X = np.stack([bend(Vs, a) for a in (0.2, -0.3, 0.5)])
    for i, Xi in enumerate(X, start=1):
        write_mesh(d / f"pose-{i}.obj", Xi, Fs)
    return Vs, Fs, Vt, Ft, X


def glb_set(path: Path, V, F, D, names, edit=None) -> Path:
    """A .glb blendshape set built by hand (no checks of the project's writer); ``edit(doc, blob)``
    may change the document (a dict) in place or return a new (doc, blob)."""
    doc, blob = _doc(V, F, D, names)
    if edit is not None:
        doc, blob = edit(doc, blob) or (doc, blob)
    path.write_bytes(_glb(doc, blob))
    return path


def npz_sequence(path: Path, X, F, **arrays) -> Path:
    """An ``.npz`` sequence written with plain numpy, any entry replaced or added by ``arrays``."""
    entries = {"format": np.array("deftransfer-sequence"), "points": X, "faces": F, **arrays}
    np.savez(path, **{k: v for k, v in entries.items() if v is not None})
    return path


def npy_bytes(A, shape: tuple | None = None) -> bytes:
    """The ``.npy`` bytes of ``A``, its header saying ``shape`` instead if given (a header that lies)."""
    A = np.ascontiguousarray(A)
    hdr = np.lib.format.header_data_from_array_1_0(A)
    if shape is not None:
        hdr["shape"] = shape
    buf = io.BytesIO()
    np.lib.format.write_array_header_1_0(buf, hdr)
    return buf.getvalue() + A.tobytes()


def npz_members(path: Path) -> dict[str, bytes]:
    """The members of a zip archive, by name."""
    import zipfile

    with zipfile.ZipFile(path) as z:
        return {i.filename: z.read(i) for i in z.infolist()}


def short_stored_member(name: str, data: bytes, claimed: int) -> tuple[str, bytes, int, int, int]:
    """A stored member of ``data`` whose zip directory entry claims ``claimed`` bytes (compressed and
    uncompressed alike): a reader taking it by offset runs past it into what follows."""
    return (name, data, 0, zlib.crc32(data), claimed, claimed)


def _position_view(doc) -> dict:
    return doc["bufferViews"][
        doc["accessors"][doc["meshes"][0]["primitives"][0]["attributes"]["POSITION"]]["bufferView"]
    ]


def _position_accessor(doc) -> dict:
    return doc["accessors"][doc["meshes"][0]["primitives"][0]["attributes"]["POSITION"]]


def _set_uri(doc, blob, uri):
    doc["buffers"][0]["uri"] = uri
    return doc, blob


def _many_targets(doc, blob, S):
    prim = doc["meshes"][0]["primitives"][0]
    prim["targets"] = [prim["targets"][0]] * S
    doc["meshes"][0]["weights"] = [0.0] * S
    del doc["meshes"][0]["extras"]
    return doc, blob


def _phantom_position(doc, blob, count):
    acc = _position_accessor(doc)
    del acc["bufferView"]
    acc["count"] = count
    return doc, blob


def _deep(doc, blob, depth):
    doc["asset"]["extras"] = {"deep": None}
    text = json.dumps(doc).replace('{"deep": null}', '{"deep": ' + "[" * depth + "]" * depth + "}")
    return json.loads(text) if depth < 500 else ("raw", text, blob)


#: Ways to break a glTF set built by :func:`_doc`: name → edit(doc, blob) (see :func:`glb_set`).
GLTF_ATTACKS = {
    # accessors and views that point outside their bytes
    "negative accessor offset": lambda doc, b: _position_accessor(doc).update(byteOffset=-12),
    "negative view offset": lambda doc, b: _position_view(doc).update(byteOffset=-24),
    "negative stride": lambda doc, b: _position_view(doc).update(byteStride=-12),
    "stride below the element": lambda doc, b: _position_view(doc).update(byteStride=4),
    "stride above 252": lambda doc, b: _position_view(doc).update(byteStride=256),
    "stride not an integer": lambda doc, b: _position_view(doc).update(byteStride=12.5),
    "offset past the view": lambda doc, b: _position_accessor(doc).update(
        byteOffset=_position_view(doc)["byteLength"]
    ),
    "view past the buffer": lambda doc, b: _position_view(doc).update(byteLength=len(b) + 4),
    "count past the view": lambda doc, b: _position_accessor(doc).update(
        count=_position_accessor(doc)["count"] + 1
    ),
    "boolean offset": lambda doc, b: _position_accessor(doc).update(byteOffset=True),
    # buffer URIs that lead elsewhere
    "uri ../": lambda doc, b: _set_uri(doc, b, "../outside/blob.bin"),
    "uri %2e%2e": lambda doc, b: _set_uri(doc, b, "%2e%2e/outside/blob.bin"),
    "uri absolute": lambda doc, b: _set_uri(doc, b, "/etc/passwd"),
    "uri file:": lambda doc, b: _set_uri(doc, b, "file:///etc/passwd"),
    "uri http:": lambda doc, b: _set_uri(doc, b, "http://127.0.0.1:1/blob.bin"),
    "uri drive": lambda doc, b: _set_uri(doc, b, "C:/blob.bin"),
    "uri link out": lambda doc, b: _set_uri(doc, b, "link.bin"),
    "uri fifo": lambda doc, b: _set_uri(doc, b, "fifo.bin"),
    "uri dev zero": lambda doc, b: _set_uri(doc, b, "zero.bin"),
    "uri data not base64": lambda doc, b: _set_uri(doc, b, "data:application/octet-stream,abc"),
    # counts that would allocate what the file does not hold
    "phantom positions": lambda doc, b: _phantom_position(doc, b, 10**10),
    "a million targets": lambda doc, b: _many_targets(doc, b, 10**6),
    "70,000 targets": lambda doc, b: _many_targets(doc, b, 70_000),
    # JSON nested deep; provenance of the wrong type
    "deep JSON": lambda doc, b: _deep(doc, b, 200_000),
    "meta a list": lambda doc, b: doc["asset"].update(extras={"deftransfer": [1, 2]}),
    "meta a string": lambda doc, b: doc["asset"].update(extras={"deftransfer": "made by hand"}),
}


def gltf_attack(d: Path, how: str, V, F, D, names, ext: str = "glb") -> Path:
    """``d/attack.<ext>``: a set broken the way ``how`` (a key of :data:`GLTF_ATTACKS`) says, with what
    it points to made beside it (a file outside the folder, a FIFO, a link to /dev/zero)."""
    sub = d / "set"
    sub.mkdir(exist_ok=True)
    (d / "outside").mkdir(exist_ok=True)
    doc, blob = _doc(V, F, D, names)
    (d / "outside" / "blob.bin").write_bytes(blob)
    if how == "uri link out":
        (sub / "link.bin").symlink_to(d / "outside" / "blob.bin")
    if how == "uri fifo":
        os.mkfifo(sub / "fifo.bin")
    if how == "uri dev zero":
        (sub / "zero.bin").symlink_to("/dev/zero")
    got = GLTF_ATTACKS[how](doc, blob)
    if isinstance(got, tuple) and got[0] == "raw":
        text = got[1].encode()
    else:
        doc = got[0] if isinstance(got, tuple) else got if isinstance(got, dict) else doc
        text = None
    p = sub / f"attack.{ext}"
    if ext == "glb" and doc["buffers"][0].get("uri") is None:
        js = text if text is not None else json.dumps(doc).encode()
        js += b" " * (-len(js) % 4)
        p.write_bytes(
            struct.pack("<4sII", b"glTF", 2, 12 + 8 + len(js) + 8 + len(blob))
            + struct.pack("<II", len(js), 0x4E4F534A)
            + js
            + struct.pack("<II", len(blob), 0x004E4942)
            + blob
        )
    else:
        if doc["buffers"][0].get("uri") is None:
            import base64

            doc["buffers"][0]["uri"] = (
                "data:application/octet-stream;base64," + base64.b64encode(blob).decode()
            )
        p = p.with_suffix(".gltf")
        p.write_bytes(text if text is not None else json.dumps(doc).encode())
    return p


def usd_naming(path: Path, arc: str, asset: str, inner: Path) -> Path:
    """A text USD layer that brings in ``inner`` (a valid sequence) as a sublayer and names ``asset``
    through ``arc``: "sublayer", "reference", "payload", "variant reference" or "value clip"."""
    head = f"@{inner.name}@"
    subs = [head, f"@{asset}@"] if arc == "sublayer" else [head]
    body = ""
    if arc == "reference":
        body = f'def Xform "Other" (\n    references = @{asset}@\n)\n{{\n}}\n'
    elif arc == "payload":
        body = f'def Xform "Other" (\n    payload = @{asset}@\n)\n{{\n}}\n'
    elif arc == "variant reference":
        body = (
            'def Xform "Other" (\n    variants = {\n        string look = "a"\n    }\n'
            '    prepend variantSets = "look"\n)\n{\n    variantSet "look" = {\n'
            f'        "a" (\n            references = @{asset}@\n        ) {{\n        }}\n    }}\n}}\n'
        )
    elif arc == "value clip":
        body = (
            'def Xform "Other" (\n    clips = {\n        dictionary default = {\n'
            f'            asset[] assetPaths = [@{asset}@]\n            string primPath = "/Other"\n'
            "            double2[] active = [(0, 0)]\n        }\n    }\n)\n{\n}\n"
        )
    path.write_text(f"#usda 1.0\n(\n    subLayers = [{', '.join(subs)}]\n)\n\n{body}")
    return path
