"""Tests of the bundled real data (``assets/``) and its loader :mod:`deftransfer.datasets`.

The comparisons with the original OBJ text run only where the source data folder exists beside the
repository (``../shared/data``); everything else runs on a fresh checkout.
"""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
import pytest

from _data import SHARED_DATA  # noqa: E402
from deftransfer import datasets

needs_shared = pytest.mark.skipif(not SHARED_DATA.is_dir(), reason=f"source data {SHARED_DATA} not present")

# Git blob sha1 of each marker file as listed in the data set's SOURCES.md: the copies must be verbatim.
MARKER_BLOBS = {
    "Golevka/horse_camel.cons": "f1fad56dc2a33d8685f4c5e4763ad9826549b7d8",
    "hx-w/markers.txt": "89c5ebf89635d2306b4ab1083c3a23bbf1c9e2d2",
    "jiongchen-riemann/dt_horse_camel.cons": "e38e980136c5f410d3cf96c9898af94614bd7cc7",
    "kyle-gh/camel_horse_vert.corr": "4690a91d8d1280cf1676f7233306f2a6824c3fac",
    "kyle-gh/horse_camel_vert.corr": "30f0783c87e3b22dc65ba9df184c4d7d1411752b",
    "mickare/markers-horse-camel.yml": "d3ef3bdcdb8f5691612405300147ceabe72e98d7",
    "yeduk3/marker-horse-camel.txt": "1de6a114d666c63077dbdeef89d485158137e831",
}


@pytest.fixture(scope="module")
def horse() -> datasets.Dataset:
    return datasets.load_horse()


@pytest.fixture(scope="module")
def camel() -> datasets.Dataset:
    return datasets.load_camel()


def _frames(ds: datasets.Dataset) -> list[np.ndarray]:
    return [ds.V, *ds.poses, *([] if ds.gallop is None else ds.gallop)]


def _edge_lengths(V: np.ndarray, F: np.ndarray) -> np.ndarray:
    return np.linalg.norm(V[F[:, [1, 2, 0]]] - V[F], axis=-1)


def _bits(a: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(a, dtype=np.float64).view(np.uint64)


def _parse_obj(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Independent plain-Python OBJ reading: vertices via float(text), faces 1-based -> 0-based."""
    V, F = [], []
    for line in path.read_text().splitlines():
        parts = line.split()
        if parts and parts[0] == "v":
            V.append([float(t) for t in parts[1:4]])
        elif parts and parts[0] == "f":
            F.append([int(t.split("/")[0]) - 1 for t in parts[1:4]])
    return np.array(V, dtype=np.float64), np.array(F, dtype=np.int64)


def _git_blob_sha1(data: bytes) -> str:
    return hashlib.sha1(b"blob %d\0" % len(data) + data).hexdigest()


# --- shapes, dtypes, layout ---------------------------------------------------------------------------


def test_horse_shapes_and_dtypes(horse):
    assert horse.name == "horse"
    n = horse.V.shape[0]
    assert horse.V.shape == (n, 3) and horse.V.dtype == np.float64 and horse.V.flags.c_contiguous
    assert horse.F.shape[1] == 3 and horse.F.dtype == np.int64 and horse.F.flags.c_contiguous
    assert horse.poses.shape == (10, n, 3) and horse.poses.dtype == np.float64
    assert horse.gallop is not None
    assert horse.gallop.shape == (48, n, 3) and horse.gallop.dtype == np.float64
    assert (n, horse.F.shape[0]) == (8431, 16843)


def test_camel_shapes_and_dtypes(camel):
    assert camel.name == "camel"
    n = camel.V.shape[0]
    assert camel.V.shape == (n, 3) and camel.V.dtype == np.float64 and camel.V.flags.c_contiguous
    assert camel.F.shape[1] == 3 and camel.F.dtype == np.int64 and camel.F.flags.c_contiguous
    assert camel.poses.shape == (10, n, 3) and camel.poses.dtype == np.float64
    assert camel.gallop is None
    assert (n, camel.F.shape[0]) == (21887, 43814)


def test_all_coordinates_finite(horse, camel):
    for ds in (horse, camel):
        for X in _frames(ds):
            assert np.isfinite(X).all()


# --- connectivity -------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", ["horse", "camel"])
def test_face_indices_in_range_and_valid(name):
    ds = getattr(datasets, f"load_{name}")()
    n = ds.V.shape[0]
    assert ds.F.min() >= 0 and ds.F.max() < n
    assert np.unique(ds.F).size == n  # every vertex is used by some triangle
    a, b, c = ds.F.T
    assert np.all((a != b) & (b != c) & (a != c))  # no triangle repeats a vertex


def test_gallop_frames_have_reference_vertex_count(horse):
    assert horse.gallop.shape[1:] == horse.V.shape
    assert horse.poses.shape[1:] == horse.V.shape


@pytest.mark.parametrize("name", ["horse", "camel"])
def test_faces_fit_every_frame(name):
    """The shared F must be the right connectivity for every pose and gallop frame: with it, poses are
    near-isometric deformations of the reference (median edge-length change of a few percent, while a
    vertex permutation would make it ~100x), and no triangle collapses."""
    ds = getattr(datasets, f"load_{name}")()
    L0 = _edge_lengths(ds.V, ds.F)
    assert L0.min() > 0
    for X in _frames(ds)[1:]:
        assert np.median(np.abs(_edge_lengths(X, ds.F) / L0 - 1)) < 0.05
        e1, e2 = X[ds.F[:, 1]] - X[ds.F[:, 0]], X[ds.F[:, 2]] - X[ds.F[:, 0]]
        assert np.linalg.norm(np.cross(e1, e2), axis=1).min() > 0


@needs_shared
def test_faces_identical_between_reference_and_gallop_obj(horse):
    _, F_ref = _parse_obj(SHARED_DATA / "sumner-horse-poses" / "horse-reference.obj")
    for i in (1, 24, 48):
        _, F_gal = _parse_obj(SHARED_DATA / "sumner-horse-gallop" / f"horse-gallop-{i:02d}.obj")
        assert np.array_equal(F_gal, F_ref)
    assert np.array_equal(horse.F, F_ref)


# --- content ------------------------------------------------------------------------------------------


def test_gallop_duplicate_frames(horse):
    """SOURCES.md: gallop frames 04=28, 12=36, 13=37, 18=42, 24=48 are identical, and only those."""
    G = horse.gallop
    same = {
        (i + 1, j + 1)
        for i in range(len(G))
        for j in range(i + 1, len(G))
        if np.array_equal(_bits(G[i]), _bits(G[j]))
    }
    assert same == {(4, 28), (12, 36), (13, 37), (18, 42), (24, 48)}


def test_poses_differ_from_reference(horse, camel):
    for ds in (horse, camel):
        for X in _frames(ds)[1:]:
            assert not np.array_equal(X, ds.V)


@needs_shared
@pytest.mark.parametrize(
    "obj, which",
    [
        ("sumner-horse-poses/horse-reference.obj", ("horse", None, None)),
        ("sumner-horse-poses/horse-05.obj", ("horse", "poses", 4)),
        ("sumner-horse-gallop/horse-gallop-22.obj", ("horse", "gallop", 21)),  # holds a "-0.000000000"
        ("sumner-camel-poses/camel-reference.obj", ("camel", None, None)),
        ("sumner-camel-poses/camel-10.obj", ("camel", "poses", 9)),
    ],
)
def test_decoded_coordinates_equal_obj_text(obj, which):
    """Lossless: every decoded coordinate is, bit for bit, float() of the OBJ text (sign of zero too)."""
    name, field, index = which
    ds = getattr(datasets, f"load_{name}")()
    X = ds.V if field is None else getattr(ds, field)[index]
    V_text, F_text = _parse_obj(SHARED_DATA / obj)
    assert np.array_equal(_bits(X), _bits(V_text))
    assert np.array_equal(ds.F, F_text)


@needs_shared
def test_first_vertices_match_text_literally(horse, camel):
    with open(SHARED_DATA / "sumner-horse-poses" / "horse-reference.obj") as f:
        vlines = [line.split()[1:] for line in f if line.startswith("v ")][:5]
    for i, tokens in enumerate(vlines):
        for k, t in enumerate(tokens):
            assert horse.V[i, k] == float(t) and np.signbit(horse.V[i, k]) == t.startswith("-")


@needs_shared
def test_negative_zero_preserved(horse):
    V_text, _ = _parse_obj(SHARED_DATA / "sumner-horse-gallop" / "horse-gallop-22.obj")
    negzero = (V_text == 0) & np.signbit(V_text)
    assert negzero.any()
    assert np.array_equal(np.signbit(horse.gallop[21]) & (horse.gallop[21] == 0), negzero)


# --- read-only cache ----------------------------------------------------------------------------------


def test_returned_arrays_are_read_only_and_cached(horse, camel):
    arrays = [horse.V, horse.F, horse.poses, horse.gallop, camel.V, camel.F, camel.poses]
    arrays.append(datasets.triangle_pairs_horse_camel())
    for a in arrays:
        assert not a.flags.writeable
    with pytest.raises(ValueError):
        horse.V[0, 0] = 1.0
    with pytest.raises(ValueError):
        datasets.triangle_pairs_horse_camel()[0, 0] = 1
    assert datasets.load_horse() is horse
    assert datasets.load_horse().V[0, 0] == horse.V[0, 0]
    with pytest.raises(AttributeError):  # frozen dataclass
        horse.V = np.zeros((1, 3))


# --- triangle pairs and markers -----------------------------------------------------------------------


def test_triangle_pairs(horse, camel):
    pairs = datasets.triangle_pairs_horse_camel()
    assert pairs.ndim == 2 and pairs.shape[1] == 2 and pairs.dtype == np.int64
    assert pairs.shape[0] == 49793
    assert pairs.min() >= 0
    assert pairs[:, 0].max() < horse.F.shape[0] and pairs[:, 1].max() < camel.F.shape[0]


@pytest.mark.parametrize("name", sorted(MARKER_BLOBS))
def test_marker_files_exist_and_are_verbatim(name):
    path = datasets.marker_path(name)
    assert path.is_file()
    assert _git_blob_sha1(path.read_bytes()) == MARKER_BLOBS[name]


def test_marker_names_lists_the_bundled_files():
    assert datasets.marker_names() == sorted(MARKER_BLOBS)


def _cons_pairs(name: str) -> tuple[int, np.ndarray]:
    lines = datasets.marker_path(name).read_text().split("\n")
    body = [line for line in lines[1:] if line.strip()]
    return int(lines[0]), np.array([[int(s) for s in line.split(",")] for line in body], dtype=np.int64)


def test_marker_indices_in_range(horse, camel):
    count, pairs = _cons_pairs("Golevka/horse_camel.cons")
    assert count == len(pairs)
    assert pairs.min() >= 0 and pairs[:, 0].max() < len(horse.V) and pairs[:, 1].max() < len(camel.V)
    _, fwd = _cons_pairs("kyle-gh/horse_camel_vert.corr")
    _, rev = _cons_pairs("kyle-gh/camel_horse_vert.corr")
    assert np.array_equal(fwd, rev[:, ::-1])


def test_malformed_marker_file_kept():
    count, pairs = _cons_pairs("jiongchen-riemann/dt_horse_camel.cons")
    _, original = _cons_pairs("Golevka/horse_camel.cons")
    assert count == len(original) < len(pairs)
    assert np.array_equal(pairs[: len(original)], original)


def test_marker_path_errors():
    with pytest.raises(FileNotFoundError, match="available"):
        datasets.marker_path("Golevka/no_such_file.cons")
    with pytest.raises(FileNotFoundError):
        datasets.marker_path("../horse.npz")  # outside assets/markers/


# --- locating the assets ------------------------------------------------------------------------------


def test_assets_dir_default_and_override(monkeypatch, tmp_path):
    monkeypatch.delenv(datasets.ASSETS_ENV_VAR, raising=False)
    default = datasets.assets_dir()
    assert default == Path(__file__).resolve().parents[1] / "assets"
    monkeypatch.setenv(datasets.ASSETS_ENV_VAR, str(default))
    assert datasets.load_horse().V.shape == (8431, 3)
    monkeypatch.setenv(datasets.ASSETS_ENV_VAR, str(tmp_path))
    assert datasets.assets_dir() == tmp_path.resolve()
    with pytest.raises(FileNotFoundError, match="horse.npz"):
        datasets.load_horse()
    monkeypatch.setenv(datasets.ASSETS_ENV_VAR, str(tmp_path / "missing"))
    with pytest.raises(FileNotFoundError, match=datasets.ASSETS_ENV_VAR):
        datasets.assets_dir()


def test_assets_are_compact():
    total = sum(p.stat().st_size for p in datasets.assets_dir().rglob("*") if p.is_file())
    assert total < 15 * 2**20
