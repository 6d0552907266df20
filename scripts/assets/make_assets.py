#!/usr/bin/env python
"""Build the compact bundled test data in ``assets/`` from Sumner & Popović's OBJ files.

Usage::

    python scripts/assets/make_assets.py ../shared/data --out assets

``DATA_DIR`` is the folder described by its ``SOURCES.md`` (``sumner-horse-poses/``,
``sumner-camel-poses/``, ``sumner-horse-gallop/``, ``markers/``). Written into ``--out``:

* ``horse.npz``, ``camel.npz``: the meshes, coordinates stored losslessly as integers (see
  ``assets/README.md``), decoded by :mod:`deftransfer.datasets` to exactly the float64 values that
  parsing the OBJ text gives;
* ``horse_camel_triangle_pairs.npz``: the yeduk3 triangle pairs, (k, 2) int64;
* ``markers/<owner>/<file>``: verbatim copies of the small marker files;
* ``SUMNER_README.txt``: Sumner's README of the data set.

The script checks its input (fixed number of decimals, identical faces across a set, one ``vn`` per
vertex, ``f a//a b//b c//c`` faces), then re-reads its output through :mod:`deftransfer.datasets` and
compares every coordinate bit for bit with the OBJ text, and prints the size of each file.
``assets/README.md`` is hand-written and is not touched.
"""

from __future__ import annotations

import argparse
import os
import re
import shutil
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from deftransfer import datasets

REPO = Path(__file__).resolve().parents[2]  # the checkout

#: Small marker files copied byte for byte (paths below DATA_DIR/markers/ and OUT/markers/).
MARKER_FILES = [
    "Golevka/horse_camel.cons",
    "jiongchen-riemann/dt_horse_camel.cons",  # malformed on purpose (header 107, 109 pairs): keep it
    "mickare/markers-horse-camel.yml",
    "yeduk3/marker-horse-camel.txt",
    "hx-w/markers.txt",
    "kyle-gh/horse_camel_vert.corr",
    "kyle-gh/camel_horse_vert.corr",
]
PAIRS_FILE = "yeduk3/correspondence-horse-camel.txt"

# One decimal number as printed in the OBJ files: optional sign, digits, '.', digits.
_NUM = rb"(-?)(\d+)\.(\d+)"
_V_LINE = re.compile(rb"v[ \t]+" + _NUM + rb"[ \t]+" + _NUM + rb"[ \t]+" + _NUM + rb"[ \t]*")
_F_LINE = re.compile(rb"f[ \t]+(\d+)//(\d+)[ \t]+(\d+)//(\d+)[ \t]+(\d+)//(\d+)[ \t]*")


@dataclass
class ObjMesh:
    path: Path
    q: np.ndarray  # (n, 3) int64: the coordinates in units of 10**-decimals, exactly as printed
    x: np.ndarray  # (n, 3) float64: the coordinates as parsed from the text
    negzero: np.ndarray  # (n, 3) bool: printed as "-0.000..." (float -0.0)
    F: np.ndarray  # (m, 3) int64, 0-based
    decimals: int


def parse_obj(path: Path) -> ObjMesh:
    """Parse a triangle OBJ with ``v x y z``, ``vn``, ``f a//a b//b c//c`` and ``#`` lines only."""
    vlines, flines, n_vn = [], [], 0
    for lineno, line in enumerate(path.read_bytes().splitlines(), 1):
        if line.startswith(b"v "):
            vlines.append(line)
        elif line.startswith(b"f "):
            flines.append(line)
        elif line.startswith(b"vn "):
            n_vn += 1
        elif line.strip() and not line.startswith(b"#"):
            raise ValueError(f"{path}:{lineno}: unexpected line {line[:60]!r}")

    groups = []
    for line in vlines:
        m = _V_LINE.fullmatch(line)
        if m is None:
            raise ValueError(f"{path}: vertex line not of the form 'v x.xxx y.yyy z.zzz': {line!r}")
        groups.append(m.groups())
    g = np.array(groups, dtype=object).reshape(len(vlines), 3, 3)  # (n, axis, [sign, int, frac])
    frac_len = {len(f) for f in g[:, :, 2].ravel()}
    if len(frac_len) != 1:
        raise ValueError(f"{path}: coordinates are printed with varying decimals {sorted(frac_len)}")
    decimals = frac_len.pop()
    sign = np.where(g[:, :, 0] == b"-", -1, 1).astype(np.int64)
    digits = [int(a + b) for a, b in zip(g[:, :, 1].ravel(), g[:, :, 2].ravel(), strict=True)]
    q = sign * np.array(digits, dtype=np.int64).reshape(-1, 3)
    if np.abs(q).max() >= 2**53:
        raise ValueError(f"{path}: coordinates too large for an exact float64 decode")
    negzero = (sign < 0) & (q == 0)

    # The reference parse of the text: numpy's string -> float64 conversion, cross-checked with Python's.
    tokens = np.array(b" ".join(line[1:] for line in vlines).split())
    x = tokens.astype(np.float64).reshape(-1, 3)
    x_py = np.array([float(t) for t in tokens.tolist()], dtype=np.float64).reshape(-1, 3)
    assert np.array_equal(x.view(np.uint64), x_py.view(np.uint64)), f"{path}: numpy and float() disagree"

    faces = []
    for line in flines:
        m = _F_LINE.fullmatch(line)
        if m is None:
            raise ValueError(f"{path}: face line not of the form 'f a//a b//b c//c': {line!r}")
        a = [int(s) for s in m.groups()]
        if a[0::2] != a[1::2]:
            raise ValueError(f"{path}: face line with vertex index != normal index: {line!r}")
        faces.append(a[0::2])
    F = np.array(faces, dtype=np.int64).reshape(-1, 3) - 1
    n = len(vlines)
    if n_vn != n:
        raise ValueError(f"{path}: {n_vn} vn lines for {n} vertices")
    if F.size and (F.min() < 0 or F.max() >= n):
        raise ValueError(f"{path}: face index out of range 1..{n}")
    return ObjMesh(path=path, q=q, x=x, negzero=negzero, F=F, decimals=decimals)


def bits_equal(a: np.ndarray, b: np.ndarray) -> bool:
    """Whether two float64 arrays are identical bit for bit (so -0.0 != 0.0, NaN == same NaN)."""
    a = np.ascontiguousarray(a, dtype=np.float64)
    b = np.ascontiguousarray(b, dtype=np.float64)
    return a.shape == b.shape and np.array_equal(a.view(np.uint64), b.view(np.uint64))


def check_set(meshes: list[ObjMesh], ref: ObjMesh) -> int:
    """Check that a set of meshes matches its reference's faces and decimals; return the decimals."""
    for m in meshes:
        if m.q.shape != ref.q.shape:
            raise ValueError(f"{m.path}: {len(m.q)} vertices, the reference {ref.path.name} has {len(ref.q)}")
        if not np.array_equal(m.F, ref.F):
            raise ValueError(f"{m.path}: face list differs from the reference {ref.path.name}")
        if m.decimals != ref.decimals:
            raise ValueError(f"{m.path}: {m.decimals} decimals, the reference has {ref.decimals}")
    return ref.decimals


def decode_matches_text(meshes: list[ObjMesh], d: int) -> None:
    """Assert that ``float64(q) / 10**d`` (plus the stored signs of zero) is the text's float64."""
    div = np.float64(10**d)
    for m in meshes:
        x = m.q.astype(np.float64) / div
        x[m.negzero] = -0.0
        assert bits_equal(x, m.x), f"{m.path}: float64(q) / 10**{d} does not reproduce the text"


def stack_deltas(meshes: list[ObjMesh], ref: ObjMesh, what: str) -> tuple[np.ndarray, np.ndarray]:
    dq = np.stack([m.q for m in meshes]) - ref.q[None]
    if np.abs(dq).max() > np.iinfo(np.int32).max:
        raise ValueError(f"{what}: deltas do not fit in int32")
    negzero = np.flatnonzero(np.stack([m.negzero for m in meshes])).astype(np.int64)
    return dq.astype(np.int32), negzero


def write_mesh_npz(path: Path, name: str, ref: ObjMesh, sets: dict[str, list[ObjMesh]], data_dir: Path):
    d = check_set([m for ms in sets.values() for m in ms], ref)
    decode_matches_text([ref, *[m for ms in sets.values() for m in ms]], d)
    if np.abs(ref.q).max() > np.iinfo(np.int32).max:
        raise ValueError(f"{ref.path}: coordinates do not fit in int32")
    fields = {
        "format": np.array(datasets.MESH_FORMAT),
        "name": np.array(name),
        "decimals": np.array(d, dtype=np.int64),
        "V_ref_q": ref.q.astype(np.int32),
        "V_ref_negzero": np.flatnonzero(ref.negzero).astype(np.int64),
        "F": ref.F.astype(np.int64),
        "ref_file": np.array(ref.path.relative_to(data_dir).as_posix()),
    }
    for key, meshes in sets.items():
        dq, negzero = stack_deltas(meshes, ref, f"{name} {key}")
        fields[f"{key}_dq"] = dq
        fields[f"{key}_negzero"] = negzero
        fields[f"{key}_files"] = np.array([m.path.relative_to(data_dir).as_posix() for m in meshes])
    np.savez_compressed(path, **fields)

    # Verify the written file through the loader the package uses.
    ds = datasets.read_dataset(path)
    assert ds.name == name
    assert bits_equal(ds.V, ref.x), f"{path}: V_ref does not decode to the OBJ values"
    assert ds.F.dtype == np.int64 and np.array_equal(ds.F, ref.F), f"{path}: F differs"
    for key, meshes in sets.items():
        arr = getattr(ds, key)
        assert arr.shape == (len(meshes), *ref.x.shape)
        for i, m in enumerate(meshes):
            assert bits_equal(arr[i], m.x), f"{path}: {key}[{i}] does not decode to {m.path.name}"
    n_negzero = sum(int(np.count_nonzero(m.negzero)) for m in [ref, *sum(sets.values(), [])])
    n_coords = sum(m.x.size for m in [ref, *sum(sets.values(), [])])
    print(
        f"  verified {path.name}: {n_coords} coordinates bit-exact "
        f"({d} decimals, {n_negzero} negative zeros), faces identical"
    )


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("data_dir", type=Path, help="the shared data folder, e.g. ../shared/data")
    ap.add_argument("--out", type=Path, default=REPO / "assets", help="output folder (default: assets/)")
    args = ap.parse_args(argv)
    data: Path = args.data_dir.resolve()
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)

    hp, cp, hg = data / "sumner-horse-poses", data / "sumner-camel-poses", data / "sumner-horse-gallop"
    print("parsing horse ...")
    h_ref = parse_obj(hp / "horse-reference.obj")
    h_poses = [parse_obj(hp / f"horse-{i:02d}.obj") for i in range(1, 11)]
    h_gallop = [parse_obj(hg / f"horse-gallop-{i:02d}.obj") for i in range(1, 49)]
    write_mesh_npz(out / "horse.npz", "horse", h_ref, {"poses": h_poses, "gallop": h_gallop}, data)
    del h_poses, h_gallop

    print("parsing camel ...")
    c_ref = parse_obj(cp / "camel-reference.obj")
    c_poses = [parse_obj(cp / f"camel-{i:02d}.obj") for i in range(1, 11)]
    write_mesh_npz(out / "camel.npz", "camel", c_ref, {"poses": c_poses}, data)

    print("triangle pairs ...")
    src = data / "markers" / PAIRS_FILE
    pairs = np.loadtxt(src, dtype=np.int64, ndmin=2)
    if pairs.shape[1] != 2:
        raise ValueError(f"{src}: expected two columns, got {pairs.shape[1]}")
    if pairs.min() < 0 or pairs[:, 0].max() >= len(h_ref.F) or pairs[:, 1].max() >= len(c_ref.F):
        raise ValueError(f"{src}: triangle index out of range of the horse / camel faces")
    pairs_path = out / "horse_camel_triangle_pairs.npz"
    np.savez_compressed(pairs_path, pairs=pairs, source_file=np.array(f"markers/{PAIRS_FILE}"))
    saved = os.environ.get(datasets.ASSETS_ENV_VAR)
    os.environ[datasets.ASSETS_ENV_VAR] = str(out)  # the loader reads the folder just written
    try:
        assert np.array_equal(datasets.triangle_pairs_horse_camel(), pairs)
    finally:
        if saved is None:
            del os.environ[datasets.ASSETS_ENV_VAR]
        else:
            os.environ[datasets.ASSETS_ENV_VAR] = saved
    print(f"  verified {pairs_path.name}: {pairs.shape} int64")

    print("copying marker files and Sumner's README ...")
    copies = [(data / "markers" / name, out / "markers" / name) for name in MARKER_FILES]
    copies.append((hp / "README.txt", out / "SUMNER_README.txt"))
    for s, t in copies:
        t.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(s, t)
        assert t.read_bytes() == s.read_bytes()

    print(f"\nfiles in {out}:")
    total = 0
    for p in sorted(out.rglob("*")):
        if p.is_file():
            size = p.stat().st_size
            total += size
            print(f"  {size:>10,d}  {p.relative_to(out).as_posix()}")
    print(f"  {total:>10,d}  total ({total / 2**20:.2f} MiB)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
