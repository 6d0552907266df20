"""Write the generated fixtures of tests/data/valid/ and tests/data/bad/, byte for byte reproducibly.

The hand-written bad files (plain text: broken OBJ/OFF/PLY syntax, marker and triangle-pair files)
are committed as they are; this script makes the rest: the valid companions every bad input is run
with (a subdivided octahedron as source, a stretched copy as target, a pose, markers, triangle pairs,
a correspondence file) and the bad files that are derived from them or hold binary bytes
(correspondence files, a cut binary PLY, meshes that differ from the correspondence's, ...).

Zip archives are written uncompressed with a fixed time stamp, so the output does not depend on the
date or the zlib version. Run ``python tests/data/bad/make_bad.py`` after changing it;
``tests/test_bad_inputs.py`` checks that the committed files are what it writes.

Usage: ``python tests/data/bad/make_bad.py [--out DIR]`` writes ``DIR/valid/`` and ``DIR/bad/``
(default DIR: tests/data).
"""

from __future__ import annotations

import argparse
import io
import json
import pickle
import zipfile
from pathlib import Path

import numpy as np

from deftransfer.io import CORRESPONDENCE_FORMAT, CORRESPONDENCE_VERSION, mesh_hash, read_mesh

HERE = Path(__file__).resolve().parent


# ----------------------------------------------------------------------------------------------------
# the valid companions
# ----------------------------------------------------------------------------------------------------


def octahedron_subdivided() -> tuple[np.ndarray, np.ndarray]:
    """An octahedron with every face split in four (flat, not projected): 18 vertices, 32 triangles.

    Vertices 0..5 are the corners +x, -x, +y, -y, +z, -z; the edge midpoints follow, so for example
    corner 0 (+x), the midpoint of (+x, +y) and corner 2 (+y) lie on one line.
    """
    C = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]], dtype=np.float64)
    faces = []
    for x in (0, 1):
        for y in (2, 3):
            for z in (4, 5):
                sign = (1 if x == 0 else -1) * (1 if y == 2 else -1) * (1 if z == 4 else -1)
                faces.append((x, y, z) if sign > 0 else (x, z, y))
    mid: dict[tuple[int, int], int] = {}
    V = [tuple(c) for c in C]

    def m(a: int, b: int) -> int:
        key = (min(a, b), max(a, b))
        if key not in mid:
            mid[key] = len(V)
            V.append(tuple(0.5 * (C[a] + C[b])))
        return mid[key]

    F = []
    for a, b, c in faces:
        ab, bc, ca = m(a, b), m(b, c), m(c, a)
        F += [(a, ab, ca), (b, bc, ab), (c, ca, bc), (ab, bc, ca)]
    return np.array(V, dtype=np.float64), np.array(F, dtype=np.int64)


def obj_text(V: np.ndarray, F: np.ndarray, comment: str) -> str:
    lines = [f"# {comment}"]
    lines += ["v " + " ".join(repr(float(x)) for x in v) for v in V]
    lines += ["f " + " ".join(str(int(i) + 1) for i in f) for f in F]
    return "\n".join(lines) + "\n"


def pose_of(V: np.ndarray) -> np.ndarray:
    """A smooth non-rigid deformation, rounded so the file stays short."""
    x, y, z = V.T
    return np.round(np.c_[x + 0.2 * y * y, y + 0.1 * np.sin(2 * x), z * (1.0 + 0.3 * x)], 6)


# ----------------------------------------------------------------------------------------------------
# reproducible zip archives
# ----------------------------------------------------------------------------------------------------


def npz_bytes(arrays: dict, *, allow_pickle: bool = False) -> bytes:
    """An .npz archive (uncompressed, fixed time stamps) as :func:`numpy.load` reads it."""
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_STORED) as z:
        for key, value in arrays.items():
            info = zipfile.ZipInfo(f"{key}.npy", date_time=(1980, 1, 1, 0, 0, 0))
            info.external_attr = 0o644 << 16
            with z.open(info, "w") as f:
                a = np.asanyarray(value)
                if a.dtype == object and allow_pickle:
                    _write_object_npy(f, a)
                else:
                    np.lib.format.write_array(f, a, allow_pickle=allow_pickle)
    return buf.getvalue()


def _write_object_npy(f, a: np.ndarray) -> None:
    """An object array as an .npy entry: numpy's header, then the pickle of its items as a list.

    numpy's own writer pickles the array itself, naming numpy's internal module (``numpy.core`` or
    ``numpy._core`` by version), so its bytes would depend on the numpy installed; the reader refuses
    the entry from its header's ``|O`` type before any byte of the pickle is read."""
    np.lib.format.write_array_header_1_0(f, {"descr": "|O", "fortran_order": False, "shape": a.shape})
    pickle.dump(a.tolist(), f, protocol=4)


def correspondence_entries(V_src, F_src, V_tgt, F_tgt, pairs, params) -> dict:
    """The entries :func:`deftransfer.io.save_correspondence` writes."""
    return {
        "format": np.array(CORRESPONDENCE_FORMAT),
        "version": np.array(CORRESPONDENCE_VERSION, dtype=np.int64),
        "V_src": V_src,
        "F_src": F_src,
        "V_tgt": V_tgt,
        "F_tgt": F_tgt,
        "pairs": pairs,
        "hash_src": np.array(mesh_hash(V_src, F_src)),
        "hash_tgt": np.array(mesh_hash(V_tgt, F_tgt)),
        "params_json": np.array(json.dumps(params, sort_keys=True)),
    }


# ----------------------------------------------------------------------------------------------------
# the files
# ----------------------------------------------------------------------------------------------------


def make(out: Path) -> list[Path]:
    """Write every generated file under ``out`` (``out/valid``, ``out/bad``); return their paths."""
    valid, bad = out / "valid", out / "bad"
    valid.mkdir(parents=True, exist_ok=True)
    bad.mkdir(parents=True, exist_ok=True)
    written: list[Path] = []

    def put(path: Path, data: bytes | str) -> Path:
        path.write_bytes(data.encode() if isinstance(data, str) else data)
        written.append(path)
        return path

    # valid companions
    Vs, Fs = octahedron_subdivided()
    Vt = Vs * [1.25, 0.75, 0.5]
    P = pose_of(Vs)
    put(valid / "src.obj", obj_text(Vs, Fs, "source rest mesh: octahedron, faces split in four"))
    put(valid / "tgt.obj", obj_text(Vt, Fs, "target rest mesh: the source stretched"))
    put(valid / "pose.obj", obj_text(P, Fs, "a pose of the source"))
    put(valid / "markers.txt", "# the six corners\n" + "".join(f"{i} {i}\n" for i in range(6)))
    put(
        valid / "pairs.txt", "# source triangle, target triangle\n" + "".join(f"{i} {i}\n" for i in range(32))
    )
    # read back, so the stored meshes and hashes are bit-identical to what the CLI reads
    Vs, Fs = read_mesh(valid / "src.obj")
    Vt, Ft = read_mesh(valid / "tgt.obj")
    pairs = np.c_[np.arange(32), np.arange(32)].astype(np.int64)
    entries = correspondence_entries(Vs, Fs, Vt, Ft, pairs, {"method": "triangle-pairs"})
    good_npz = put(valid / "corr.npz", npz_bytes(entries)).read_bytes()

    # meshes derived from the valid ones
    put(bad / "isolated_vertex.obj", obj_text(np.r_[Vs, [[2.0, 2.0, 2.0]]], Fs, "vertex 19 is on no face"))
    put(
        bad / "two_parts.obj",
        obj_text(np.r_[Vs, Vs + [3.0, 0.0, 0.0]], np.r_[Fs, Fs + 18], "two copies side by side"),
    )
    put(bad / "huge_coordinates.obj", obj_text(Vt * 1e200, Ft, "the target scaled by 1e200"))
    put(bad / "other_source.obj", obj_text(np.r_[[Vs[0] + 0.05], Vs[1:]], Fs, "vertex 1 moved by 0.05"))
    put(bad / "other_target.obj", obj_text(np.r_[Vt, [[0.0, 0.0, 0.0]]], Ft, "one vertex more"))
    keep = Fs.max(axis=1) < 17
    put(bad / "pose_fewer_vertices.obj", obj_text(P[:17], Fs[keep], "17 of the 18 vertices"))
    G = Fs.copy()
    G[3] = G[3, [1, 0, 2]]
    put(bad / "pose_other_faces.obj", obj_text(P, G, "face 3 (0-based) has its first two corners swapped"))
    put(bad / "pose_fewer_faces.obj", obj_text(P, Fs[:-1], "the last face is missing"))
    put(bad / "pose_huge.obj", obj_text(P * 1e200, Fs, "the pose scaled by 1e200"))

    # binary bytes
    put(bad / "garbled.obj", b"v 0 0 0\nv 1 0 0\n\x7fELF\x02\x01\x01\x00\x00\x00\nf 1 2 3\n")
    head = (
        b"ply\nformat binary_little_endian 1.0\nelement vertex 18\nproperty double x\nproperty double y\n"
        b"property double z\nelement face 32\nproperty list uchar int vertex_indices\nend_header\n"
    )
    faces = np.empty(32, np.dtype([("n", "u1"), ("i", "<i4", (3,))]))
    faces["n"], faces["i"] = 3, Fs
    ply = head + Vs.astype("<f8").tobytes() + faces.tobytes()
    put(bad / "truncated_binary.ply", ply[: len(head) + 18 * 24 + 5 * 13 + 7])
    signed = head.replace(b"list uchar int", b"list char int")
    faces_signed = faces.copy()
    faces_signed["n"][4] = 255  # -1 as a signed char
    put(bad / "negative_list_count.ply", signed + Vs.astype("<f8").tobytes() + faces_signed.tobytes())
    put(bad / "markers_binary.txt", b"0 0\n1 1\n2\x002\n")
    put(bad / "markers_latin1.txt", "0 0\n1 1\n2 2 # caf\xe9\n".encode("latin-1"))

    # correspondence files
    put(bad / "corr_empty.npz", b"")
    put(bad / "corr_text.npz", "source target\n0 0\n1 1\n")
    put(bad / "corr_truncated.npz", good_npz[: len(good_npz) // 2])
    pos = good_npz.index(b"V_tgt.npy") + 200  # inside the stored bytes of V_tgt
    put(bad / "corr_bad_crc.npz", good_npz[:pos] + bytes([good_npz[pos] ^ 0x40]) + good_npz[pos + 1 :])
    put(bad / "corr_pickle.npz", pickle.dumps({"V_src": [[0.0, 0.0, 0.0]], "pairs": [[0, 0]]}, protocol=4))
    obj = np.array([{"evil": True}, None], dtype=object)
    put(
        bad / "corr_object_arrays.npz",
        npz_bytes({**entries, "V_src": obj, "pairs": obj}, allow_pickle=True),
    )
    npy = io.BytesIO()
    np.lib.format.write_array(npy, pairs)
    put(bad / "corr_npy.npz", npy.getvalue())
    put(bad / "corr_version_99.npz", npz_bytes({**entries, "version": np.array(99, dtype=np.int64)}))
    put(bad / "corr_wrong_format.npz", npz_bytes({**entries, "format": np.array("mesh-morph-pairs")}))
    put(
        bad / "corr_missing_entries.npz",
        npz_bytes({k: v for k, v in entries.items() if k not in ("pairs", "hash_tgt")}),
    )
    W = Vt.copy()
    W[7, 1] += 1e-9
    put(bad / "corr_tampered_target.npz", npz_bytes({**entries, "V_tgt": W}))
    put(bad / "corr_tampered_source.npz", npz_bytes({**entries, "F_src": Fs[:, [1, 0, 2]]}))
    put(bad / "corr_pairs_out_of_range.npz", npz_bytes({**entries, "pairs": np.r_[pairs, [[5, 32]]]}))
    put(bad / "corr_bad_params.npz", npz_bytes({**entries, "params_json": np.array("{'method': 1}")}))
    return written


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=HERE.parent, help="folder that gets valid/ and bad/")
    args = ap.parse_args(argv)
    for p in make(args.out):
        print(p)


if __name__ == "__main__":
    main()
