"""What the project's own scripts share: report files, timing, the benchmark's meshes, the paper's data.

The scripts under ``scripts/`` (``benchmarks/``, ``validation/``, ``figures/``, ``assets/``) import
this room, so that each one runs as ``python scripts/GROUP/NAME.py --out DIR`` without path tricks;
:mod:`deftransfer.devtools.figures` holds the figure helpers. It is not the toolkit's interface, and
it uses only the public one of the other rooms (a benchmark that reads a private part says so where
it does).

Data: Sumner & Popović's horse, camel and face → head sets ("Deformation Transfer for Triangle
Meshes", SIGGRAPH 2004; research use, cite the paper): bundled (:mod:`deftransfer.datasets`), or the
full folder ``shared/data`` beside the checkout (:func:`shared_data`).
"""

from __future__ import annotations

import os
import platform
import statistics
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

__all__ = [
    "EXPRESSIONS",
    "BenchMeshes",
    "FaceData",
    "HORSE_CAMEL_MARKERS",
    "HorseCamel",
    "STAGES",
    "benchmark_meshes",
    "carry",
    "closest_barycentrics",
    "growth_exponent",
    "interleaved",
    "load_faces",
    "load_horse_camel",
    "pose_scores",
    "machine",
    "say",
    "shared_data",
    "subdivide",
    "time_transfer",
    "write_report",
]

#: The marker file of the horse → camel benchmark and figures (the original set).
HORSE_CAMEL_MARKERS = "Golevka/horse_camel.cons"
#: The four captured face expressions whose transfers the paper shows (and gives as heads).
EXPRESSIONS = ("01-anger", "03-fury", "04-grin", "05-laugh")


# -- report files ----------------------------------------------------------------------------------
def write_report(out: Path, stem: str, text: str, doc) -> None:
    """``out/stem.md`` holding ``text`` and ``out/stem.json`` holding ``doc`` (indented JSON, numpy
    values converted), each written atomically; ``out`` is created if missing."""
    from ..io import atomic_write, write_json

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    with atomic_write(out / f"{stem}.md") as fh:
        fh.write(text)
    write_json(out / f"{stem}.json", doc)


def say(msg: str) -> None:
    """A progress line on stderr (the table goes to stdout)."""
    print(msg, file=sys.stderr, flush=True)


def machine() -> dict:
    """The machine a measurement ran on: architecture, Python, CPUs."""
    return {"machine": platform.machine(), "python": platform.python_version(), "cores": os.cpu_count()}


# -- timing ----------------------------------------------------------------------------------------
def growth_exponent(x, y) -> float:
    """k of ``y ∝ x^k``: the slope of the least-squares line through ``(log x, log y)`` (NaN for one point).

    Examples
    --------
    >>> round(growth_exponent([1e4, 1e5, 1e6], [2.0, 20.0, 200.0]), 12)
    1.0
    """
    lx, ly = np.log(np.asarray(x, float)), np.log(np.asarray(y, float))
    return float(np.polyfit(lx, ly, 1)[0]) if lx.size > 1 else float("nan")


def interleaved(fns: dict[str, Callable[[], object]], repeats: int) -> dict[str, float]:
    """Median seconds of each callable, the callables run in turn ``repeats`` times (after one
    untimed call each), so that a machine whose speed drifts slows them alike."""
    for f in fns.values():
        f()
    t: dict[str, list[float]] = {k: [] for k in fns}
    for _ in range(max(1, repeats)):
        for k, f in fns.items():
            t0 = time.perf_counter()
            f()
            t[k].append(time.perf_counter() - t0)
    return {k: statistics.median(v) for k, v in t.items()}


#: The stages of :class:`~deftransfer.transfer.CallTimings` that :func:`time_transfer` reports per pose.
STAGES = ("stack", "rhs", "solve", "finish")


def time_transfer(make: Callable[[], object], X: np.ndarray, repeats: int, batches: int = 3) -> dict:
    """Time a transfer solver built by ``make()`` on the poses X (T, n_s, 3); medians over runs.

    Per run: the set-up (``make()``: assembly and factorization), the first batch of the fresh
    solver (it also pays the first touch of its work arrays), then ``batches`` more batches, the
    steady state (``per_pose_s``: a batch's wall time ÷ T). The steady state's stages come from the
    solver's own read-out (``last_timings``: stacking, right-hand side, back-substitution, finish,
    each summed over the chunks of a batch, which may run on two threads at once) ÷ T.
    The solver of the last run is returned as ``"dt"``.
    """
    setup, first, warm = [], [], []
    parts: dict[str, list[float]] = {s: [] for s in STAGES}
    T = X.shape[0]
    dt = None
    for _ in range(max(1, repeats)):
        t = time.perf_counter()
        dt = make()
        setup.append(time.perf_counter() - t)
        t = time.perf_counter()
        dt.transfer(X)
        first.append((time.perf_counter() - t) / T)
        for _ in range(batches):
            t = time.perf_counter()
            dt.transfer(X)
            warm.append((time.perf_counter() - t) / T)
            for s in STAGES:
                parts[s].append(getattr(dt.last_timings, f"{s}_s") / T)
    return {
        "dt": dt,
        "setup_s": statistics.median(setup),
        "setup_runs_s": setup,
        "first_batch_per_pose_s": statistics.median(first),
        "per_pose_s": statistics.median(warm),
        "per_pose_runs_s": warm,
        **{f"{s}_per_pose_s": statistics.median(v) for s, v in parts.items()},
    }


# -- the benchmark's meshes ------------------------------------------------------------------------
def subdivide(V: np.ndarray, F: np.ndarray, levels: int, poses: np.ndarray | None = None):
    """Midpoint subdivision ``levels`` times: each triangle into four, a new vertex at the middle of
    each edge; ``(V, F, poses)`` with the same linear operator applied to the poses (T, n, 3).

    The original vertices keep their indices (a marker file still applies) and face j's children
    are faces ``j``, ``m + j``, ``2m + j``, ``3m + j`` of the m faces before.

    Examples
    --------
    >>> V = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0]])
    >>> V2, F2, _ = subdivide(V, np.array([[0, 1, 2]]), 1)
    >>> V2.shape, F2.shape
    ((6, 3), (4, 3))
    """
    import scipy.sparse as sp

    for _ in range(levels):
        n, m = V.shape[0], F.shape[0]
        E = np.sort(np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]]), axis=1)
        uniq, inv = np.unique(E, axis=0, return_inverse=True)
        mid = sp.csr_matrix(
            (np.full(2 * len(uniq), 0.5), (np.repeat(np.arange(len(uniq)), 2), uniq.ravel())),
            shape=(len(uniq), n),
        )
        S = sp.vstack([sp.identity(n, format="csr"), mid]).tocsr()
        idx = n + inv.reshape(3, m).T
        a, b, c = F[:, 0], F[:, 1], F[:, 2]
        ab, bc, ca = idx[:, 0], idx[:, 1], idx[:, 2]
        F = np.concatenate([np.c_[a, ab, ca], np.c_[b, bc, ab], np.c_[c, ca, bc], np.c_[ab, bc, ca]])
        V = S @ V
        if poses is not None:
            poses = np.stack([S @ P for P in poses])
    return np.ascontiguousarray(V), np.ascontiguousarray(F, dtype=np.int64), poses


@dataclass(frozen=True)
class BenchMeshes:
    """The benchmark's horse → camel at one subdivision level, with the gallop and the markers."""

    level: int
    V_src: np.ndarray
    F_src: np.ndarray
    V_tgt: np.ndarray
    F_tgt: np.ndarray
    markers: np.ndarray  # (107, 2): the original markers (subdivision keeps the vertex indices)
    gallop: np.ndarray | None  # (48, n_s, 3), or None when not asked for


def benchmark_meshes(level: int = 0, poses: bool = True) -> BenchMeshes:
    """The bundled horse (16,843 faces) and camel (43,814) subdivided ``level`` times (×4 faces each:
    the camel 175,256 at level 1, 701,024 at 2), the 48-frame gallop with them (``poses``)."""
    from .. import datasets
    from ..markers import read_markers

    h, c = datasets.load_horse(), datasets.load_camel()
    Vs, Fs, G = subdivide(np.array(h.V), np.array(h.F), level, np.array(h.gallop) if poses else None)
    Vt, Ft, _ = subdivide(np.array(c.V), np.array(c.F), level)
    M = read_markers(datasets.marker_path(HORSE_CAMEL_MARKERS))
    return BenchMeshes(level, Vs, Fs, Vt, Ft, M, G)


# -- the paper's data folder -----------------------------------------------------------------------
def shared_data() -> Path | None:
    """The full data folder ``shared/data`` beside the checkout this package runs from (a source
    checkout: ``CHECKOUT/../shared/data``), or None where there is none."""
    p = Path(__file__).resolve().parents[4] / "shared" / "data"
    return p if p.is_dir() else None


@dataclass(frozen=True)
class HorseCamel:
    """The paper's horse → camel: both at rest, horse-01..10 (the sources), the paper's camel-01..10
    (its transfers of them: the ground truth) and the markers."""

    V_src: np.ndarray
    F_src: np.ndarray
    V_tgt: np.ndarray
    F_tgt: np.ndarray
    poses_src: np.ndarray  # (10, n_s, 3)
    poses_tgt: np.ndarray  # (10, n_t, 3)
    markers: np.ndarray
    marker_file: Path


def load_horse_camel(d: Path | None = None, markers: Path | None = None) -> HorseCamel:
    """:class:`HorseCamel` from the full data folder d (``sumner-horse-poses/``,
    ``sumner-camel-poses/``, ``markers/``), or with d None from the bundled copy (the same values
    bit for bit, :mod:`deftransfer.datasets`); markers ``Golevka/horse_camel.cons`` unless given."""
    from .. import datasets
    from ..io import read_mesh, read_poses
    from ..markers import read_markers

    if d is None:
        h, c = datasets.load_horse(), datasets.load_camel()
        V_s, F_s, V_t, F_t = (np.array(a) for a in (h.V, h.F, c.V, c.F))
        X, G = np.array(h.poses), np.array(c.poses)
        mpath = Path(markers) if markers else datasets.marker_path(HORSE_CAMEL_MARKERS)
    else:
        d = Path(d)
        V_s, F_s = read_mesh(d / "sumner-horse-poses" / "horse-reference.obj")
        V_t, F_t = read_mesh(d / "sumner-camel-poses" / "camel-reference.obj")
        names = [f"{i:02d}" for i in range(1, 11)]
        X = read_poses([d / "sumner-horse-poses" / f"horse-{n}.obj" for n in names], V_s, F_s)
        G = read_poses([d / "sumner-camel-poses" / f"camel-{n}.obj" for n in names], V_t, F_t)
        mpath = Path(markers) if markers else d / "markers" / HORSE_CAMEL_MARKERS
    M = read_markers(mpath, n_source=V_s.shape[0], n_target=V_t.shape[0])
    return HorseCamel(V_s, F_s, V_t, F_t, X, G, M, mpath)


def pose_scores(Y: np.ndarray, G: np.ndarray, V_rest: np.ndarray | None = None) -> dict:
    """Transferred poses Y against the truth G (T, n, 3), for the reports: per pose and the means of
    :func:`~deftransfer.geometry.pose_errors` (``rms``, ``max``, ``mean_rms``, ``mean_max``) and, given
    the target's rest pose, of :func:`~deftransfer.geometry.moving_part_error` (``moving``,
    ``mean_moving``)."""
    from .. import geometry as geo

    rms, mx = geo.pose_errors(Y, G)
    out = {
        "rms": rms.tolist(),
        "max": mx.tolist(),
        "mean_rms": float(rms.mean()),
        "mean_max": float(mx.mean()),
    }
    if V_rest is not None:
        mov = geo.moving_part_error(Y, G, V_rest)
        out.update(moving=mov.tolist(), mean_moving=float(mov.mean()))
    return out


@dataclass(frozen=True)
class FaceData:
    """The paper's face → head set: the face mask and the head at rest, the captured expressions
    (the sources), the paper's transferred heads (the ground truth) and the markers."""

    V_src: np.ndarray
    F_src: np.ndarray
    V_tgt: np.ndarray
    F_tgt: np.ndarray
    poses_src: np.ndarray  # (4, n_s, 3): face-01-anger, -03-fury, -04-grin, -05-laugh
    poses_tgt: np.ndarray  # (4, n_t, 3): the paper's head-NN
    markers: np.ndarray | None  # None when loaded without markers
    marker_file: Path | None


def load_faces(d: Path, markers: Path | None = None, *, with_markers: bool = True) -> FaceData:
    """:class:`FaceData` from the full data folder d (``sumner-face-poses-rescaled/``,
    ``sumner-head-poses/``; markers ``markers/guyafeng/face_head_40.txt`` unless given, none read
    unless ``with_markers``)."""
    from ..io import read_mesh, read_poses
    from ..markers import read_markers

    d = Path(d)
    V_s, F_s = read_mesh(d / "sumner-face-poses-rescaled" / "face-reference.obj")
    V_t, F_t = read_mesh(d / "sumner-head-poses" / "head-reference.obj")
    X = read_poses([d / "sumner-face-poses-rescaled" / f"face-{e}.obj" for e in EXPRESSIONS], V_s, F_s)
    G = read_poses([d / "sumner-head-poses" / f"head-{e}.obj" for e in EXPRESSIONS], V_t, F_t)
    if not with_markers:
        return FaceData(V_s, F_s, V_t, F_t, X, G, None, None)
    mpath = Path(markers) if markers else d / "markers" / "guyafeng" / "face_head_40.txt"
    M = read_markers(mpath, n_source=V_s.shape[0], n_target=V_t.shape[0])
    return FaceData(V_s, F_s, V_t, F_t, X, G, M, mpath)


# -- poses carried onto another surface ------------------------------------------------------------
# A mesh resampled from a rest surface (decimated, remeshed, cropped) has no poses of its own; each of
# its vertices is given the closest point of the rest surface, as a triangle and barycentric
# coordinates there, and every pose of the original surface is evaluated at those coordinates. Where
# the original poses are the ground truth, the carried ones are too, up to the resampling.
def closest_barycentrics(V: np.ndarray, F: np.ndarray, P: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The closest point of each P on the surface (V, F): its triangle (k,) and barycentric coordinates
    (k, 3) there (libigl's AABB and ``barycentric_coordinates``)."""
    import igl

    _, face, C = igl.point_mesh_squared_distance(np.ascontiguousarray(P, np.float64), V, F)
    A, B, Cc = (np.ascontiguousarray(V[F[face, k]]) for k in range(3))
    L = np.clip(igl.barycentric_coordinates(np.ascontiguousarray(C), A, B, Cc), 0.0, 1.0)
    return face.astype(np.int64), L / L.sum(axis=1, keepdims=True)


def carry(X: np.ndarray, F: np.ndarray, face: np.ndarray, bary: np.ndarray) -> np.ndarray:
    """Poses X (T, n, 3) of the surface with triangles F, evaluated at ``(face, bary)``: (T, k, 3)."""
    corners = X[:, F[face]]  # (T, k, 3 corners, 3)
    return np.einsum("tkcd,kc->tkd", corners, bary)
