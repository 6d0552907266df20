"""The workflow layer: files in, stages in order, files out.

The stages (:mod:`~deftransfer.preprocess`, :mod:`~deftransfer.correspondence`,
:mod:`~deftransfer.transfer`) work on arrays and know nothing of files, folders or each other; the
readers and writers (:mod:`deftransfer.io`, :mod:`deftransfer.markers`) know nothing of the stages.
This module joins them the way the command line does: every ``deftransfer`` subcommand is one
function here, which checks every output path before any work, reads, runs the stages, writes
atomically and reports through a ``log`` callable. :mod:`deftransfer.cli` only parses arguments
and calls these functions.

- :func:`correspond_files` — ``deftransfer correspond``: markers (optionally cleaned / resampled
  meshes, :func:`correspond_preprocessed`) or a triangle-pair file → a correspondence file.
- :func:`transfer_files` and :func:`transfer_pose_files` — ``deftransfer transfer``: pose files →
  batches → one output file per pose, resumable.
- :func:`propose_marker_files` — ``deftransfer propose-markers``: marker pairs without a hand-placed
  marker (:mod:`deftransfer.landmarks`); ``correspond --auto`` proposes and corresponds in one go.
- :func:`clean_file` — ``deftransfer clean``.
- :func:`run_demo` — ``deftransfer demo``: the bundled horse gallop on the camel.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from . import geometry as geo
from ._checks import as_index_pairs, as_mesh, check_coordinate_range, check_pose_scale
from .errors import InputError
from .io._atomic import check_destination, name_max
from .io.regions import read_index_file, read_scalar_file
from .transfer import DeformationTransfer

if TYPE_CHECKING:
    from .correspondence import CorrespondenceParams, CorrespondenceResult, IterationStats
    from .preprocess import CleanResult, RemeshResult

# The correspondence, marker and preprocessing stages are imported by the functions that run them,
# so that `deftransfer transfer` and `deftransfer blendshapes` start without loading them.

__all__ = [
    "ResampledCorrespondence",
    "PreprocessedCorrespondence",
    "correspond_resampled",
    "correspond_preprocessed",
    "correspond_files",
    "propose_marker_files",
    "transfer_pose_files",
    "transfer_files",
    "transfer_sequence",
    "blendshapes_files",
    "clean_file",
    "run_demo",
]

Log = Callable[[str], None]


def _quiet(_msg: str) -> None:
    """The default ``log``: say nothing."""


def peak_rss_mib() -> float:
    """This process's peak resident memory so far, in MiB."""
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


# ----------------------------------------------------------------------------------------------------
# correspondence on cleaned or resampled meshes
# ----------------------------------------------------------------------------------------------------


def _carry_deformation(V_src, F_src, V_src_r, F_src_r, V_def_r, V_tgt, F_tgt, params: CorrespondenceParams):
    """The deformed resampled source interpolated onto the original source (closest point, barycentric),
    matched with the original target by :func:`~deftransfer.correspondence.match_triangles`."""
    import igl

    from .correspondence import match_triangles

    _, I, C = igl.point_mesh_squared_distance(V_src, V_src_r, F_src_r)
    T = F_src_r[I]
    B = igl.barycentric_coordinates(
        np.ascontiguousarray(C), V_src_r[T[:, 0]], V_src_r[T[:, 1]], V_src_r[T[:, 2]]
    )
    V_def = np.einsum("ij,ijk->ik", B, V_def_r[T])
    thr = params.match_threshold * geo.bounding_box_diagonal(V_tgt)
    pairs, cov_s, cov_t = match_triangles(
        V_def, F_src, V_tgt, F_tgt, thr, params.candidates, reject_boundary=params.reject_boundary
    )
    return pairs, cov_s, cov_t


@dataclass(frozen=True, eq=False)
class ResampledCorrespondence:
    """The result of :func:`correspond_resampled`.

    Attributes
    ----------
    pairs : (k, 2) int64
        (original source face, original target face), unique, sorted.
    coverage_source, coverage_target : float
        Share of the original source / target triangles in at least one pair.
    correspondence : CorrespondenceResult
        The correspondence computed on the resampled copies.
    source, target : RemeshResult
        The resampled copies.
    markers : (l, 2) int64
        The markers on the resampled copies.
    marker_shift_source, marker_shift_target : float
        Largest distance a marker moved to its resampled vertex ÷ that mesh's bounding-box diagonal.
    carry : str
        How the pairs were carried back (see :data:`deftransfer.preprocess.CARRY_METHODS`).
    remesh_s, correspond_s, carry_s, time_s : float
        Wall times: both remeshings, the correspondence, the carrying back, everything.
    """

    pairs: np.ndarray
    coverage_source: float
    coverage_target: float
    correspondence: CorrespondenceResult
    source: RemeshResult
    target: RemeshResult
    markers: np.ndarray
    marker_shift_source: float
    marker_shift_target: float
    carry: str
    remesh_s: float
    correspond_s: float
    carry_s: float
    time_s: float

    def stats(self) -> dict:
        """A JSON-ready summary (the correspondence's own stats under ``resampled_correspondence``)."""
        return {
            "carry": self.carry,
            "n_pairs": int(self.pairs.shape[0]),
            "coverage_source": self.coverage_source,
            "coverage_target": self.coverage_target,
            "remesh_source": self.source.stats(),
            "remesh_target": self.target.stats(),
            "marker_shift_source": self.marker_shift_source,
            "marker_shift_target": self.marker_shift_target,
            "remesh_s": self.remesh_s,
            "correspond_s": self.correspond_s,
            "carry_s": self.carry_s,
            "time_s": self.time_s,
            "resampled_correspondence": self.correspondence.stats(),
        }


def correspond_resampled(
    V_src,
    F_src,
    V_tgt,
    F_tgt,
    markers,
    *,
    edge_length: float,
    params: CorrespondenceParams | None = None,
    progress: Callable[[IterationStats], None] | None = None,
    method: str = "isotropic",
    iterations: int = 10,
    carry: str = "pairs",
    clean: bool = True,
) -> ResampledCorrespondence:
    """Triangle correspondence computed on resampled copies, carried back to the original meshes.

    Parameters
    ----------
    V_src, F_src, V_tgt, F_tgt : arrays
        Source and target rest meshes (as the user has them; they are not modified).
    markers : (l, 2) int
        (source vertex, target vertex) pairs on the original meshes.
    edge_length : float
        Edge length of the copies, as a fraction of each mesh's own bounding-box diagonal.
    params : CorrespondenceParams, optional
        For the correspondence on the copies; its ``match_threshold`` and ``candidates`` also bound
        the carrying back.
    progress : callable, optional
        Passed to :func:`~deftransfer.correspondence.compute_correspondence`.
    method : {"isotropic", "decimate"}
        See :func:`~deftransfer.preprocess.remesh`.
    iterations : int
        See :func:`~deftransfer.preprocess.remesh`.
    carry : {"pairs", "deformation"}
        ``"pairs"``: :func:`~deftransfer.preprocess.carry_pairs_back`. ``"deformation"``: interpolate the deformed copy of the
        source onto the original source vertices (closest point on the copy, barycentric weights) and
        match the original source and target triangles directly (the correspondence's own last step).
    clean : bool
        Clean each mesh before resampling it (:func:`~deftransfer.preprocess.remesh`); False for meshes that are cleaned
        already (cleaning is idempotent, so this only saves the time).

    Returns
    -------
    ResampledCorrespondence
        Pairs on the original meshes; the transfer then runs on the original target topology.

    Raises
    ------
    InputError
        Invalid meshes, markers or edge length, or two markers landing on one resampled vertex.

    Notes
    -----
    Each marker vertex is moved to the nearest vertex of the resampled copy (the largest move is
    reported as ``marker_shift_*``, ÷ the diagonal; it is at most about one edge length).
    """
    from .correspondence import CorrespondenceParams, compute_correspondence
    from .markers import validate_markers
    from .preprocess import CARRY_METHODS, carry_pairs_back, remesh, snap_markers

    t0 = time.perf_counter()
    if carry not in CARRY_METHODS:
        raise InputError(f"carry should be one of {CARRY_METHODS}, got {carry!r}")
    params = params or CorrespondenceParams()
    V_src, F_src = as_mesh(V_src, F_src, "source")
    V_tgt, F_tgt = as_mesh(V_tgt, F_tgt, "target")
    M = validate_markers(markers, V_src.shape[0], V_tgt.shape[0])
    rs = remesh(V_src, F_src, edge_length=edge_length, method=method, iterations=iterations, clean=clean)
    rt = remesh(V_tgt, F_tgt, edge_length=edge_length, method=method, iterations=iterations, clean=clean)
    ms, shift_s = snap_markers(V_src, M[:, 0], rs.V, "source")
    mt, shift_t = snap_markers(V_tgt, M[:, 1], rt.V, "target")
    Mr = np.c_[ms, mt]
    t1 = time.perf_counter()
    corr = compute_correspondence(rs.V, rs.F, rt.V, rt.F, Mr, params, progress)
    t2 = time.perf_counter()
    if carry == "pairs":
        pairs, cov_s, cov_t = carry_pairs_back(
            corr.pairs,
            V_src,
            F_src,
            rs.V,
            rs.F,
            V_tgt,
            F_tgt,
            rt.V,
            rt.F,
            threshold=params.match_threshold,
            candidates=params.candidates,
        )
    else:
        pairs, cov_s, cov_t = _carry_deformation(
            V_src, F_src, rs.V, rs.F, corr.V_src_deformed, V_tgt, F_tgt, params
        )
    t3 = time.perf_counter()
    if pairs.shape[0] == 0:
        raise InputError("no triangle pair survived carrying the correspondence back to the original meshes")
    return ResampledCorrespondence(
        pairs=pairs,
        coverage_source=cov_s,
        coverage_target=cov_t,
        correspondence=corr,
        source=rs,
        target=rt,
        markers=Mr,
        marker_shift_source=shift_s,
        marker_shift_target=shift_t,
        carry=carry,
        remesh_s=rs.time_s + rt.time_s,
        correspond_s=t2 - t1,
        carry_s=t3 - t2,
        time_s=t3 - t0,
    )


# ----------------------------------------------------------------------------------------------------
# the whole preprocessing in front of the correspondence (what the CLI calls)
# ----------------------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class PreprocessedCorrespondence:
    """The result of :func:`correspond_preprocessed`: what to store in the correspondence file.

    Attributes
    ----------
    V_src, F_src : arrays
        The source to store: always the original source (its poses transfer as they are).
    V_tgt, F_tgt : arrays
        The target to store: the cleaned target with ``clean=True``, the original one otherwise. The
        transfer's output has this topology.
    pairs : (k, 2) int64
        (stored source face, stored target face).
    coverage_source, coverage_target : float
        Of the stored meshes.
    correspondence : CorrespondenceResult
        The correspondence solve (on the cleaned and/or resampled meshes).
    clean_source, clean_target : CleanResult or None
    resampled : ResampledCorrespondence or None
    params : dict
        The correspondence parameters plus ``clean`` and ``remesh`` (for the file's ``params``).
    time_s : float
    """

    V_src: np.ndarray
    F_src: np.ndarray
    V_tgt: np.ndarray
    F_tgt: np.ndarray
    pairs: np.ndarray
    coverage_source: float
    coverage_target: float
    correspondence: CorrespondenceResult
    clean_source: CleanResult | None = None
    clean_target: CleanResult | None = None
    resampled: ResampledCorrespondence | None = None
    params: dict = field(default_factory=dict)
    time_s: float = 0.0

    def stats(self) -> dict:
        """A JSON-ready summary; ``coverage_*`` and ``n_pairs`` refer to the stored meshes."""
        out = self.correspondence.stats()
        out.update(
            time_s=self.time_s,
            n_pairs=int(self.pairs.shape[0]),
            coverage_source=self.coverage_source,
            coverage_target=self.coverage_target,
            params=self.params,
        )
        if self.clean_source is not None:
            out["clean_source"] = self.clean_source.to_json(maps=False)
            out["clean_target"] = self.clean_target.to_json(maps=False)
        if self.resampled is not None:
            r = self.resampled.stats()
            r.pop("resampled_correspondence")
            out["remesh"] = r
        return out

    def describe(self) -> list[str]:
        """Lines for the user: what was cleaned / resampled, sizes before → after, times, what is stored."""
        lines = []
        if self.clean_source is not None:
            lines.append(f"cleaned source: {self.clean_source.summary()}")
            lines.append(f"cleaned target: {self.clean_target.summary()}")
        if self.resampled is not None:
            r = self.resampled
            lines.append(
                f"remeshed ({r.source.method}, edge {r.source.edge_length:g} of the diagonal) in {r.remesh_s:.2f} s: "
                f"source {r.source.n_vertices_before} → {r.source.V.shape[0]} vertices, "
                f"{r.source.n_faces_before} → {r.source.F.shape[0]} triangles; target "
                f"{r.target.n_vertices_before} → {r.target.V.shape[0]} vertices, "
                f"{r.target.n_faces_before} → {r.target.F.shape[0]} triangles; markers moved by at most "
                f"{r.marker_shift_source:.3g} / {r.marker_shift_target:.3g} of the diagonal"
            )
            lines.append(
                f"correspondence on the remeshed copies {r.correspond_s:.2f} s "
                f"({r.correspondence.pairs.shape[0]} pairs); carried back to the meshes below "
                f"({r.carry}) in {r.carry_s:.2f} s"
            )
        if self.clean_target is not None:
            lines.append(
                f"stored: the original source ({self.V_src.shape[0]} vertices: its poses transfer as they are) "
                f"and the CLEANED target ({self.V_tgt.shape[0]} vertices, {self.F_tgt.shape[0]} triangles): "
                "transferred poses have the cleaned target's topology"
            )
        else:
            lines.append(
                f"stored: the original source and target ({self.V_tgt.shape[0]} vertices, "
                f"{self.F_tgt.shape[0]} triangles): transferred poses have the target's own topology"
            )
        return lines


def correspond_preprocessed(
    V_src,
    F_src,
    V_tgt,
    F_tgt,
    markers,
    *,
    clean: bool = False,
    close_holes: int | None = None,
    remesh_edge: float | None = None,
    params: CorrespondenceParams | None = None,
    progress: Callable[[IterationStats], None] | None = None,
    carry: str = "pairs",
) -> PreprocessedCorrespondence:
    """Clean and/or resample both meshes, compute the correspondence, and say what to store.

    Parameters
    ----------
    V_src, F_src, V_tgt, F_tgt : arrays
        Source and target rest meshes, as read.
    markers : (l, 2) int
        Markers on these meshes.
    clean : bool
        Clean both meshes (:func:`~deftransfer.preprocess.clean_mesh`, defaults plus ``close_holes``); markers are mapped with
        :func:`~deftransfer.preprocess.remap_markers`.
    close_holes : int, optional
        Passed to :func:`~deftransfer.preprocess.clean_mesh` (with ``clean=True`` only).
    remesh_edge : float, optional
        Compute the correspondence on resampled copies with this edge length (÷ the diagonal) and
        carry it back (:func:`correspond_resampled`).
    params, progress, carry
        See :func:`correspond_resampled`.

    Returns
    -------
    PreprocessedCorrespondence

    Notes
    -----
    What is stored: the *target* the transfer runs on is the cleaned target with ``clean=True`` (that
    is the point of cleaning it: a crack of duplicated vertices or a fin would otherwise show in every
    transferred pose) and the original target otherwise; resampling never changes it. The *source*
    stored is always the original one: the source enters the transfer only through per-triangle
    deformation gradients, so pairs on cleaned source triangles are mapped to the original triangles
    they come from (``face_map``; pairs on hole-closing triangles are dropped), and the user's source
    poses, which have the original topology, transfer without conversion.
    """
    from .correspondence import CorrespondenceParams, compute_correspondence
    from .markers import validate_markers
    from .preprocess import clean_mesh, remap_markers

    t0 = time.perf_counter()
    if close_holes is not None and not clean:
        raise InputError("close_holes is a cleaning option: pass clean=True (--clean) as well")
    params = params or CorrespondenceParams()
    V_src, F_src = as_mesh(V_src, F_src, "source")
    V_tgt, F_tgt = as_mesh(V_tgt, F_tgt, "target")
    M = validate_markers(markers, V_src.shape[0], V_tgt.shape[0])
    cs = ct = None
    Vs, Fs, Vt, Ft = V_src, F_src, V_tgt, F_tgt
    if clean:
        cs = clean_mesh(V_src, F_src, close_holes=close_holes)
        ct = clean_mesh(V_tgt, F_tgt, close_holes=close_holes)
        M = remap_markers(M, cs, ct)
        Vs, Fs, Vt, Ft = cs.V, cs.F, ct.V, ct.F
    rc = None
    if remesh_edge is not None:
        rc = correspond_resampled(
            Vs,
            Fs,
            Vt,
            Ft,
            M,
            edge_length=remesh_edge,
            params=params,
            progress=progress,
            carry=carry,
            clean=not clean,  # cleaned just above: not a second time
        )
        corr, pairs = rc.correspondence, rc.pairs
    else:
        corr = compute_correspondence(Vs, Fs, Vt, Ft, M, params, progress)
        pairs = corr.pairs
    if cs is not None:
        src_face = cs.face_map[pairs[:, 0]]
        pairs = geo.unique_pairs(np.c_[src_face, pairs[:, 1]][src_face >= 0], Ft.shape[0])
        if pairs.shape[0] == 0:
            raise InputError("no triangle pair is left on the original source's triangles")
    p = {**asdict(params), "clean": bool(clean), "close_holes": close_holes, "remesh": remesh_edge}
    if rc is not None:
        p["remesh_method"] = rc.source.method
        p["carry"] = rc.carry
    cov = geo.pair_coverage(pairs, F_src.shape[0], Ft.shape[0])
    return PreprocessedCorrespondence(
        V_src=V_src,
        F_src=F_src,
        V_tgt=Vt,
        F_tgt=Ft,
        pairs=pairs,
        coverage_source=cov[0],
        coverage_target=cov[1],
        correspondence=corr,
        clean_source=cs,
        clean_target=ct,
        resampled=rc,
        params=p,
        time_s=time.perf_counter() - t0,
    )


# ----------------------------------------------------------------------------------------------------
# deftransfer correspond
# ----------------------------------------------------------------------------------------------------


def _check_correspond_request(markers, triangle_pairs, clean, close_holes, remesh_edge, auto=False) -> None:
    """The combinations of options :func:`correspond_files` refuses, before anything is read."""
    if (markers is not None) + (triangle_pairs is not None) + bool(auto) != 1:
        if auto:
            raise InputError("give one of --markers FILE, --triangle-pairs FILE or --auto, not several")
        raise InputError("give exactly one of --markers FILE or --triangle-pairs FILE")
    if triangle_pairs is not None and (clean or remesh_edge is not None or close_holes is not None):
        raise InputError(
            "--clean and --remesh work with --markers only (the pairs refer to the given meshes)"
        )


def _pairs_from_file(path, F_src, F_tgt) -> tuple[np.ndarray, dict, dict]:
    """A triangle-pair file checked against the meshes: (pairs, file params, stats)."""
    from .io import read_triangle_pairs

    pairs = as_index_pairs(
        read_triangle_pairs(path),
        F_src.shape[0],
        F_tgt.shape[0],
        str(path),
        ("source triangle", "target triangle"),
    )
    pairs = geo.unique_pairs(pairs, F_tgt.shape[0])
    cov = geo.pair_coverage(pairs, F_src.shape[0], F_tgt.shape[0])
    params = {"method": "triangle-pairs", "triangle_pairs_file": str(path)}
    return pairs, params, {"coverage_source": cov[0], "coverage_target": cov[1]}


@dataclass(frozen=True, eq=False)
class _MarkerRun:
    """What :func:`_pairs_from_markers` found: the pairs, the target to store, the file's params."""

    pairs: np.ndarray
    V_tgt: np.ndarray
    F_tgt: np.ndarray
    params: dict
    stats: dict
    result: CorrespondenceResult


def _propose(V_src, F_src, V_tgt, F_tgt, options: dict, log: Log):
    """Automatic marker pairs (:func:`deftransfer.landmarks.propose_markers`), refused when unreliable
    unless ``options["force"]``."""
    from .landmarks import propose_markers

    options = dict(options)
    force = bool(options.pop("force", False))
    prop = propose_markers(V_src, F_src, V_tgt, F_tgt, **options)
    c = prop.confidence
    log(
        f"proposed {len(prop.markers)} marker pairs in {prop.time_s:.2f} s (confidence median "
        f"{float(np.median(c)) if c.size else 0.0:.2f}, min {float(c.min()) if c.size else 0.0:.2f}; alignment "
        f"residual {prop.alignment.residual:.3g}, ambiguity {prop.alignment.ambiguity:.2f})"
    )
    if not prop.reliable:
        if not force:
            raise InputError(
                f"automatic markers are unreliable: {prop.reason}; check the meshes, give --up/--forward hints, "
                "or pass --force to use them anyway"
            )
        log(f"warning: automatic markers are unreliable ({prop.reason}); used anyway (--force)")
    if len(prop.markers) < 3:
        raise InputError(f"automatic markers: only {len(prop.markers)} pairs, the correspondence needs 3")
    return prop


def _pairs_from_markers(
    names, V_src, F_src, V_tgt, F_tgt, markers, *, params, clean, close_holes, remesh_edge, log, progress
) -> _MarkerRun:
    """The paper's correspondence from marker pairs, on the meshes as read or preprocessed."""
    from .correspondence import compute_correspondence

    if clean or remesh_edge is not None or close_holes is not None:
        pre = correspond_preprocessed(
            V_src,
            F_src,
            V_tgt,
            F_tgt,
            markers,
            clean=clean,
            close_holes=close_holes,
            remesh_edge=remesh_edge,
            params=params,
            progress=progress,
        )
        for line in pre.describe():
            log(line)
        res, pairs, V_tgt, F_tgt, stats = pre.correspondence, pre.pairs, pre.V_tgt, pre.F_tgt, pre.stats()
    else:
        res = compute_correspondence(
            V_src, F_src, V_tgt, F_tgt, markers, params, progress=progress, names=names
        )
        pairs, stats = res.pairs, res.stats()
    if pairs.shape[0] == 0:
        raise InputError(
            f"no triangle pairs found: no triangle of the deformed source {names[0]} came close to a "
            f"target triangle facing the same way; check that {names[2]} pairs matching features"
        )
    log(
        f"marker RMS ÷ diagonal: {res.marker_rms_before:.4g} before alignment, {res.marker_rms_after:.4g} after, "
        f"{res.marker_rms_deformed:.4g} on the deformed source"
    )
    file_params = {"method": "markers", "markers_file": names[2], **stats["params"]}
    return _MarkerRun(pairs, V_tgt, F_tgt, file_params, stats, res)


def correspond_files(
    source: str | os.PathLike,
    target: str | os.PathLike,
    output: str | os.PathLike,
    *,
    markers: str | os.PathLike | None = None,
    triangle_pairs: str | os.PathLike | None = None,
    auto: dict | None = None,
    one_based: bool = False,
    params: CorrespondenceParams | None = None,
    clean: bool = False,
    close_holes: int | None = None,
    remesh_edge: float | None = None,
    stats_path: str | os.PathLike | None = None,
    log: Log | None = None,
    progress: Callable[[IterationStats], None] | None = None,
) -> dict:
    """``deftransfer correspond``: two mesh files and a marker or triangle-pair file → a correspondence file.

    Parameters
    ----------
    source, target : path
        Source and target rest meshes (.obj, .ply, .off).
    output : path
        The correspondence file to write (.npz, :func:`deftransfer.io.save_correspondence`).
    markers, triangle_pairs : path
        A marker file (:func:`deftransfer.markers.read_markers`; the paper's correspondence is
        computed) or a file of ``srcTri tgtTri`` lines (stored as given).
    auto : dict, optional
        Instead of either: propose the markers (:func:`deftransfer.landmarks.propose_markers`; the
        dict holds its options ``up``, ``forward``, and ``force`` to use an unreliable proposal),
        then compute the paper's correspondence with them. The statistics name what was proposed.
    one_based : bool
        Marker indices start at 1.
    params : CorrespondenceParams, optional
        The correspondence's weights and schedule.
    clean, close_holes, remesh_edge
        Preprocessing (:func:`correspond_preprocessed`); with ``markers`` only.
    stats_path : path, optional
        Also write the returned statistics as JSON.
    log : callable, optional
        Receives progress lines.
    progress : callable, optional
        Receives an :class:`~deftransfer.correspondence.IterationStats` after every solve.

    Returns
    -------
    dict
        Timings (``time_s``, ``total_s``), ``coverage_source``, ``coverage_target``, ``n_pairs``,
        ``peak_rss_mib`` and, for markers, the correspondence's statistics.

    Raises
    ------
    InputError
        A bad option combination, file or output path; nothing is written then.
    """
    from .correspondence import CorrespondenceParams
    from .io import check_outputs, read_mesh, save_correspondence
    from .markers import read_markers

    log = log or _quiet
    _check_correspond_request(markers, triangle_pairs, clean, close_holes, remesh_edge, auto is not None)
    inputs = (source, target, markers, triangle_pairs)
    check_outputs([(output, "correspondence"), (stats_path or None, "json")], inputs=inputs)
    t0 = time.perf_counter()
    V_src, F_src = read_mesh(source)
    V_tgt, F_tgt = read_mesh(target)
    log(f"source {source}: {V_src.shape[0]} vertices, {F_src.shape[0]} triangles")
    log(f"target {target}: {V_tgt.shape[0]} vertices, {F_tgt.shape[0]} triangles")
    proposal = None
    if triangle_pairs is not None:
        pairs, file_params, stats = _pairs_from_file(triangle_pairs, F_src, F_tgt)
    else:
        if auto is not None:
            proposal = _propose(V_src, F_src, V_tgt, F_tgt, auto, log)
            M, label = proposal.markers, "the proposed markers"
        else:
            M = read_markers(markers, one_based=one_based, n_source=V_src.shape[0], n_target=V_tgt.shape[0])
            log(f"markers {markers}: {M.shape[0]} pairs")
            label = str(markers)
        run = _pairs_from_markers(
            (str(source), str(target), label),
            V_src,
            F_src,
            V_tgt,
            F_tgt,
            M,
            params=params or CorrespondenceParams(),
            clean=clean,
            close_holes=close_holes,
            remesh_edge=remesh_edge,
            log=log,
            progress=progress,
        )
        pairs, V_tgt, F_tgt, file_params, stats = run.pairs, run.V_tgt, run.F_tgt, run.params, dict(run.stats)
        if proposal is not None:
            file_params = {**file_params, "method": "auto", "markers_file": None}
            stats["proposal"] = {
                **proposal.stats(),
                "markers": proposal.markers.tolist(),
                "confidence": proposal.confidence.tolist(),
            }
    save_correspondence(output, V_src, F_src, V_tgt, F_tgt, pairs, file_params)
    stats["time_s"] = stats.get("time_s", time.perf_counter() - t0)
    stats.update(total_s=time.perf_counter() - t0, peak_rss_mib=peak_rss_mib(), n_pairs=int(pairs.shape[0]))
    log(
        f"{pairs.shape[0]} triangle pairs; coverage {100 * stats['coverage_source']:.2f}% of source, "
        f"{100 * stats['coverage_target']:.2f}% of target triangles; correspondence {stats['time_s']:.2f} s, "
        f"peak memory {stats['peak_rss_mib']:.0f} MiB; wrote {output}"
    )
    if stats_path:
        from .io import write_json

        write_json(stats_path, stats)
    return stats


def propose_marker_files(
    source: str | os.PathLike,
    target: str | os.PathLike,
    output: str | os.PathLike,
    *,
    up=None,
    forward=None,
    force: bool = False,
    stats_path: str | os.PathLike | None = None,
    log: Log | None = None,
) -> dict:
    """``deftransfer propose-markers``: marker pairs proposed from two mesh files, with confidences.

    The marker file is the canonical one (:func:`deftransfer.markers.write_markers`), each pair with
    its confidence in a trailing comment (``12 345  # confidence 0.873``), so that every marker reader
    of the toolkit reads it and ``deftransfer pick --markers`` opens it for review.

    Parameters
    ----------
    source, target : path
        Source and target rest meshes.
    output : path
        The marker file to write.
    up, forward : (3,) array_like, optional
        Axis hints (:func:`deftransfer.landmarks.align_meshes`).
    force : bool
        Write the proposal even when it is unreliable (it is refused otherwise, and nothing written).
    stats_path : path, optional
        Also write the proposal's statistics as JSON.
    log : callable, optional
        Receives progress lines.

    Returns
    -------
    dict
        :meth:`deftransfer.landmarks.MarkerProposal.stats`.
    """
    from .io import check_outputs, read_mesh, write_json
    from .markers import write_markers

    log = log or _quiet
    check_outputs([(output, None), (stats_path or None, "json")], inputs=(source, target))
    V_src, F_src = read_mesh(source)
    V_tgt, F_tgt = read_mesh(target)
    prop = _propose(V_src, F_src, V_tgt, F_tgt, {"up": up, "forward": forward, "force": force}, log)
    verdict = "reliable" if prop.reliable else f"UNRELIABLE ({prop.reason})"
    comment = f"proposed by deftransfer propose-markers from {source} and {target}: {verdict}"
    write_markers(output, prop.markers, confidences=prop.confidence, comment=comment)
    log(f"wrote {len(prop.markers)} marker pairs to {output} (review them with 'deftransfer pick --markers')")
    stats = prop.stats()
    if stats_path:
        write_json(stats_path, stats)
    return stats


# ----------------------------------------------------------------------------------------------------
# deftransfer transfer
# ----------------------------------------------------------------------------------------------------


def _read_checked_poses(paths, corr) -> np.ndarray:
    """Read pose files against the correspondence's source mesh; check every coordinate's range."""
    from .io import read_poses

    X = read_poses(paths, corr.V_src, corr.F_src)
    for p, Xi in zip(paths, X):
        check_coordinate_range(Xi, str(p))
    check_pose_scale(X, corr.V_src, [str(p) for p in paths])
    return X


def _plan_outputs(
    corr,
    pose_paths: list[Path],
    out_dir: Path,
    ext: str,
    inputs: Sequence = (),
    names: Sequence[str] | None = None,
) -> list[Path]:
    """``out_dir/<name>.<ext>`` for every pose, refusing collisions, non-files, links, devices, names
    too long for the file system and inputs (the poses, the correspondence file and ``inputs``).

    The names are the pose files' stems, or ``names`` (the frames of sequence files)."""
    labels = list(pose_paths) if names is None else list(names)
    outputs = [out_dir / f"{Path(p).stem if names is None else p}.{ext}" for p in labels]
    seen: dict = {}
    for p, o in zip(labels, outputs):
        if o in seen:
            raise InputError(f"{p} and {seen[o]} would both be written to {o}: pose file names must differ")
        seen[o] = p
    if out_dir.exists() and not out_dir.is_dir():
        raise InputError(f"output folder {out_dir} exists and is not a folder")
    for o in outputs:
        if o.is_dir() or (o.exists() and not o.is_file()):
            raise InputError(f"{o} exists and is not a file; refusing to replace it")
    read = _read_paths(corr, pose_paths, inputs)
    for o in outputs:
        if os.path.realpath(o) in read:
            raise InputError(
                f"{o} would overwrite the input {read[os.path.realpath(o)]}; choose another output folder"
            )
        check_destination(o)  # no link, device or FIFO, wherever it points
    if outputs:
        limit = name_max(next((a for a in (out_dir, *out_dir.parents) if a.is_dir()), Path(".")))
        too_long = next((o for o in outputs if len(os.fsencode(o.name)) > limit), None)
        if too_long is not None:
            raise InputError(
                f"cannot write {too_long}: its name is {len(os.fsencode(too_long.name))} bytes, "
                f"more than the {limit} the file system allows"
            )
    return outputs


def _read_paths(corr, pose_paths: Sequence, inputs: Sequence) -> dict:
    """Every file a transfer reads, by real path: the poses, ``inputs`` and the correspondence."""
    read = {os.path.realpath(p): p for p in [*pose_paths, *inputs] if p is not None}
    if getattr(corr, "path", None):
        read[os.path.realpath(corr.path)] = corr.path
    return read


def _check_stats_path(stats_path, out_dir: Path, outputs: Sequence[Path], read: dict | None = None) -> None:
    """The statistics file may be neither the output folder, nor one of the outputs, nor a file read."""
    real = os.path.realpath(stats_path)
    if real == os.path.realpath(out_dir):
        raise InputError(f"cannot write {stats_path}: it is the output folder; choose another name")
    clash = {os.path.realpath(o): o for o in outputs}.get(real)
    if clash is not None:
        raise InputError(
            f"cannot write {stats_path}: a transferred pose is written there ({clash}); choose another name"
        )
    if read and real in read:
        raise InputError(
            f"cannot write {stats_path}: it is also an input ({read[real]}); choose another name"
        )


def _region_options(
    corr, weights=None, rest_mask=None, pin=None, stabilize=None, rigid_masks=()
) -> tuple[dict, np.ndarray | None]:
    """Read the per-region files of a transfer: weights, rest mask, pinned vertices, and the source
    vertices of ``stabilize`` (``"all"`` or an index file)."""
    n_t = corr.V_tgt.shape[0]
    opts: dict[str, Any] = {}
    if stabilize is not None:
        opts["stabilize"] = (
            "all" if str(stabilize) == "all" else read_index_file(stabilize, corr.V_src.shape[0], "stabilize")
        )
    if weights is not None:
        opts["face_weights"] = read_scalar_file(weights, n_t)
    if rest_mask is not None:
        opts["rest_vertices"] = read_index_file(rest_mask, n_t, "rest mask")
    if rigid_masks:
        opts["rigid_parts"] = [read_index_file(p, n_t, "rigid mask") for p in rigid_masks]
    pins = None if pin is None else read_index_file(pin, n_t, "pin")
    return opts, pins


def _say_replaced(say: Log, name: str, n: int) -> int:
    """Report a pose's replaced source gradients (if any); returns n."""
    if n:
        say(f"{name}: {n} implausible source gradients replaced")
    return n


def _transfer_batches(dt, constraints, corr, X, todo, pose_paths, outputs, batch_size, say, read_s):
    """Transfer the poses ``todo`` batch by batch (X: the first batch, read already) and write each
    result; ``(read_s, solve_s, write_s, replaced)`` with ``replaced`` pose file name → count."""
    from .io import write_mesh

    solve_s = write_s = 0.0
    replaced: dict[str, int] = {}
    for start in range(0, len(todo), batch_size):
        chunk = todo[start : start + batch_size]
        t = time.perf_counter()
        if start > 0:
            X = _read_checked_poses([pose_paths[i] for i in chunk], corr)
        t1 = time.perf_counter()
        Y = dt.transfer(X, constraints)
        t2 = time.perf_counter()
        for i, Yi, r in zip(chunk, Y, dt.last_replaced):
            write_mesh(outputs[i], Yi, corr.F_tgt)
            replaced[pose_paths[i].name] = _say_replaced(say, pose_paths[i].name, int(r))
        read_s, solve_s, write_s = read_s + t1 - t, solve_s + t2 - t1, write_s + time.perf_counter() - t2
        say(f"transferred {start + len(chunk)}/{len(todo)} poses")
    return read_s, solve_s, write_s, replaced


def _solver_for(
    corr, formulation, weighting, backend, say, *, unmatched="auto", robust=True, hold_regions=True, **files
):
    """The factored transfer with the region files read and checked (``weights``, ``rest_mask``,
    ``pin``, ``stabilize``, ``rigid_masks``: see :func:`transfer_pose_files`), and the pins'
    constraints (None without pins)."""
    region, pins = _region_options(corr, **files)
    region.update(unmatched=unmatched, robust=robust, hold_regions=hold_regions)
    dt = _transfer_solver(corr, formulation, weighting, backend, say, **region)
    return dt, _pin_constraints(dt, corr, pins, files.get("pin"))


def _pin_constraints(dt: DeformationTransfer, corr, pins, pin_path):
    """The pinned vertices as positional constraints at their rest positions, checked (and their
    factor built) on the source rest pose; None without pins."""
    if pins is None:
        return None
    constraints = (pins, corr.V_tgt[pins])
    try:
        dt.transfer(corr.V_src, constraints)
    except InputError as exc:
        raise InputError(f"{pin_path}: {exc}") from None
    return constraints


def _transfer_solver(
    corr, formulation: str, weighting: str, backend: str | None, log: Log, **options
) -> DeformationTransfer:
    """The factored transfer of a stored correspondence, with its setup reported in one line."""
    try:
        dt = DeformationTransfer(
            corr.V_src,
            corr.F_src,
            corr.V_tgt,
            corr.F_tgt,
            corr.pairs,
            formulation=formulation,
            weighting=weighting,
            backend=backend,
            **options,
        )
    except InputError as exc:
        name = getattr(corr, "path", None) or "the correspondence"
        raise InputError(f"{name}: {exc}") from None
    rep = dt.report
    notes = [
        f"{rep.n_filled_faces} unmatched target triangles filled" if rep.n_filled_faces else "",
        f"{rep.n_identity_faces} held to the identity" if rep.n_identity_faces else "",
        f"{rep.n_held_vertices} vertices held at rest" if rep.n_held_vertices else "",
        f"{rep.n_degenerate_source} degenerate source triangles left out" if rep.n_degenerate_source else "",
        f"{rep.n_degenerate_target} degenerate target triangles left out" if rep.n_degenerate_target else "",
    ]
    log(
        f"factored {rep.n_unknowns} unknowns ({rep.formulation} formulation, {rep.backend}) in {rep.factor_s:.3f} s"
        + "".join(f"; {n}" for n in notes if n)
    )
    return dt


def transfer_pose_files(
    corr,
    pose_paths: Sequence[str | os.PathLike],
    out_dir: str | os.PathLike,
    *,
    formulation: str = "gradient",
    weighting: str = "uniform",
    backend: str | None = None,
    ext: str = "obj",
    overwrite: bool = False,
    batch_size: int = 64,
    log: Log | None = None,
    inputs: Sequence[str | os.PathLike | None] = (),
    stats_path: str | os.PathLike | None = None,
    unmatched: str = "auto",
    robust: bool = True,
    hold_regions: bool = True,
    weights: str | os.PathLike | None = None,
    rest_mask: str | os.PathLike | None = None,
    pin: str | os.PathLike | None = None,
    stabilize: str | os.PathLike | None = None,
    rigid_masks: Sequence[str | os.PathLike] = (),
) -> dict:
    """Transfer pose files through a stored correspondence; write ``out_dir/<pose stem>.<ext>``.

    Parameters
    ----------
    corr : io.CorrespondenceFile
        From :func:`deftransfer.io.load_correspondence`.
    pose_paths : list of path
        Source poses; each must have the correspondence's source vertex count and faces.
    out_dir : path
        Output folder (created if missing).
    formulation, weighting, backend
        See :class:`~deftransfer.transfer.DeformationTransfer`.
    ext : {"obj", "ply", "off"}
        Output format.
    overwrite : bool
        Replace outputs that exist already; by default they are skipped (and reported), so an
        interrupted run can be resumed.
    batch_size : int
        Poses read and solved together (one back-substitution per batch).
    log : callable, optional
        Receives progress lines.
    inputs : list of path, optional
        Other files the run reads (e.g. the meshes given to check the correspondence): no output may
        be one of them.
    stats_path : path, optional
        Where the caller will write the statistics: refused, before any work, if it is the output
        folder or one of the outputs.
    unmatched, robust, hold_regions
        See :class:`~deftransfer.transfer.DeformationTransfer`.
    weights : path, optional
        Per-vertex weights of the target (:func:`read_scalar_file`): ``face_weights``.
    rest_mask : path, optional
        Target vertices held at rest, their triangles held to the identity (:func:`read_index_file`):
        ``rest_vertices``.
    pin : path, optional
        Target vertices held at their rest position (positional constraints; the energy unchanged).
    stabilize : "all" or path, optional
        Remove each source pose's rigid motion, fitted on all source vertices or on those listed.
    rigid_masks : list of path
        Index files, each a set of target vertices that moves as one rigid body (``rigid_parts``).

    Returns
    -------
    dict
        ``factor_s`` (assembly + factorization), ``per_pose_s`` (vertex array to result, amortized:
        gradients, right-hand side, back-substitution; file I/O excluded), ``read_s``, ``solve_s``
        and ``write_s`` (wall time reading the poses, solving, writing the outputs), ``backend``,
        ``formulation``, counts, ``replaced`` (pose file → source gradients replaced by the robust
        check) and the setup report.
    """
    say = log or _quiet
    out_dir = Path(out_dir)
    pose_paths = [Path(p) for p in pose_paths]
    outputs = _plan_outputs(corr, pose_paths, out_dir, ext, inputs)
    if stats_path:
        _check_stats_path(stats_path, out_dir, outputs, _read_paths(corr, pose_paths, inputs))
    todo = [i for i, o in enumerate(outputs) if overwrite or not o.exists()]
    skipped = len(outputs) - len(todo)
    if skipped:
        say(f"skipping {skipped} poses already in {out_dir} (use --overwrite to replace them)")
    stats: dict[str, Any] = {
        "formulation": formulation,
        "weighting": weighting,
        "n_poses": len(todo),
        "n_skipped": skipped,
    }
    if not todo:
        say("nothing to do")
        stats.update(factor_s=0.0, per_pose_s=0.0, backend=None)
        return stats
    # The first batch and the region files are read first: a bad input leaves nothing behind.
    t = time.perf_counter()
    X = _read_checked_poses([pose_paths[i] for i in todo[:batch_size]], corr)
    read_s = time.perf_counter() - t
    region = dict(unmatched=unmatched, robust=robust, hold_regions=hold_regions, weights=weights)
    region.update(rest_mask=rest_mask, pin=pin, stabilize=stabilize, rigid_masks=rigid_masks)
    dt, constraints = _solver_for(corr, formulation, weighting, backend, say, **region)
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InputError(f"cannot create output folder {out_dir}: {exc.strerror or exc}") from None
    read_s, solve_s, write_s, replaced = _transfer_batches(
        dt, constraints, corr, X, todo, pose_paths, outputs, batch_size, say, read_s
    )
    rep = dt.report
    if robust and not any(replaced.values()):
        say("robust check: no source gradient replaced")
    stats.update(
        replaced=replaced,
        read_s=read_s,
        solve_s=solve_s,
        write_s=write_s,
        factor_s=rep.factor_s,
        per_pose_s=solve_s / len(todo),
        backend=rep.backend,
        report=asdict(rep),
        output_dir=str(out_dir),
    )
    say(f"per pose {1000 * stats['per_pose_s']:.2f} ms (amortized over {len(todo)}); wrote {out_dir}/")
    return stats


def transfer_files(
    correspondence: str | os.PathLike,
    poses: Sequence[str | os.PathLike],
    output: str | os.PathLike,
    *,
    source: str | os.PathLike | None = None,
    target: str | os.PathLike | None = None,
    stats_path: str | os.PathLike | None = None,
    log: Log | None = None,
    **options,
) -> dict:
    """``deftransfer transfer``: a correspondence file and poses (globs expanded) → poses.

    Parameters
    ----------
    correspondence : path
        From ``deftransfer correspond`` (:func:`correspond_files`).
    poses : list of str or path
        Pose files or glob patterns (:func:`deftransfer.io.expand_pose_args`); a one-file sequence
        (``.npz``, USD; :func:`deftransfer.io.sequences.read_sequence`) gives all its frames.
    output : path
        Output folder, or one file if it ends in ``.npz`` / ``.usd`` / ``.usda`` / ``.usdc``
        (:func:`transfer_sequence`).
    source, target : path, optional
        Mesh files that must be the correspondence's source / target (checked by hash).
    stats_path : path, optional
        Also write the returned statistics as JSON.
    log : callable, optional
        Receives progress lines.
    **options
        ``formulation``, ``weighting``, ``backend``, ``ext``, ``overwrite``, ``batch_size``,
        ``unmatched``, ``robust``, ``hold_regions``, ``weights``, ``rest_mask``, ``pin``,
        ``stabilize``, ``rigid_masks``: see :func:`transfer_pose_files`; ``fps``, ``start_frame``:
        see :func:`transfer_sequence`.

    Returns
    -------
    dict
        The statistics of :func:`transfer_pose_files` or :func:`transfer_sequence` plus
        ``load_correspondence_s`` and ``peak_rss_mib``.
    """
    from .io import check_mesh_matches, check_output_path, expand_pose_args, load_correspondence, read_mesh
    from .io.sequences import is_sequence_file

    if stats_path:  # the poses as given (patterns are expanded later, after the correspondence)
        check_output_path(
            stats_path,
            inputs=(correspondence, source, target, *poses),
            kind="json",
            overwrite=bool(options.get("overwrite")),
        )
    t = time.perf_counter()
    corr = load_correspondence(correspondence)
    load_s = time.perf_counter() - t
    if source is not None:
        check_mesh_matches(corr, *read_mesh(source), "source", source)
    if target is not None:
        check_mesh_matches(corr, *read_mesh(target), "target", target)
    timing = {k: options.pop(k) for k in ("fps", "start_frame") if k in options}
    pose_paths = expand_pose_args(poses)
    if is_sequence_file(output) or any(is_sequence_file(p) for p in pose_paths):
        stats = transfer_sequence(
            corr,
            pose_paths,
            output,
            log=log,
            inputs=(source, target),
            stats_path=stats_path,
            **timing,
            **options,
        )
    else:
        stats = transfer_pose_files(
            corr, pose_paths, output, log=log, inputs=(source, target), stats_path=stats_path, **options
        )
    stats.update(load_correspondence_s=load_s, peak_rss_mib=peak_rss_mib())
    if stats_path:
        from .io import write_json

        write_json(stats_path, stats)
    return stats


# ----------------------------------------------------------------------------------------------------
# deftransfer transfer, one-file sequences in and out
# ----------------------------------------------------------------------------------------------------


def _joined(blocks: list[np.ndarray]) -> np.ndarray:
    """The blocks of frames stacked along their first axis; the one block itself when there is one
    (a whole sequence read or solved in one batch is not copied)."""
    return blocks[0] if len(blocks) == 1 else np.concatenate(blocks)


def _read_pose_inputs(paths: list[Path], corr) -> tuple[np.ndarray, list[str], float | None]:
    """Every pose of mesh files and one-file sequences, in order: frames, names, a sequence's fps."""
    from .io.sequences import is_sequence_file, read_sequence_with_info

    blocks, names, fps = [], [], None
    meshes = [p for p in paths if not is_sequence_file(p)]
    X_mesh = iter(_read_checked_poses(meshes, corr)) if meshes else iter(())
    for p in paths:
        if is_sequence_file(p):
            X, frame_names, info = read_sequence_with_info(
                p, corr.V_src, corr.F_src, names=("sequence", "source rest pose")
            )
            for Xi in X:
                check_coordinate_range(Xi, str(p))
            blocks.append(X)
            names += frame_names
            fps = fps if fps is not None else info["fps"]
        else:
            blocks.append(next(X_mesh)[None])
            names.append(p.stem)
    seen: dict = {}
    for n in names:
        if n in seen:
            raise InputError(f"two poses are named {n!r}: frame and file names must differ")
        seen[n] = True
    return _joined(blocks), names, fps


def _sequence_meta(corr, pose_paths, formulation: str, weighting: str) -> dict:
    """Provenance written into a one-file output."""
    from . import __version__

    return {
        "generator": f"deftransfer {__version__}",
        "source": [str(p) for p in pose_paths],
        "correspondence": str(getattr(corr, "path", "") or ""),
        "correspondence_source_hash": corr.hash_src,
        "correspondence_target_hash": corr.hash_tgt,
        "formulation": formulation,
        "weighting": weighting,
    }


def transfer_sequence(
    corr,
    pose_paths: Sequence[str | os.PathLike],
    output: str | os.PathLike,
    *,
    formulation: str = "gradient",
    weighting: str = "uniform",
    backend: str | None = None,
    ext: str = "obj",
    overwrite: bool = False,
    batch_size: int = 64,
    fps: float | None = None,
    start_frame: float = 1.0,
    log: Log | None = None,
    inputs: Sequence[str | os.PathLike | None] = (),
    stats_path: str | os.PathLike | None = None,
    **solver_options,
) -> dict:
    """Transfer poses (mesh files and / or one-file sequences) into one sequence file or a folder.

    Parameters
    ----------
    corr : io.CorrespondenceFile
    pose_paths : list of path
        Mesh files (one pose each, named by the stem) and ``.npz`` / USD sequences (every frame a
        pose, named by the file's frame names).
    output : path
        A ``.npz`` / USD file (:func:`deftransfer.io.sequences.write_sequence`: complete or absent; an
        existing one is kept unless ``overwrite``), or else a folder of ``<name>.<ext>`` files.
    formulation, weighting, backend, ext, overwrite, batch_size
        See :func:`transfer_pose_files` (all poses are read and solved in one batch of blocks).
    fps : float, optional
        Frame rate of a USD / npz output; default the first input sequence's, else 24.
    start_frame : float
        Frame number of the first output frame.
    log : callable, optional
    inputs, stats_path
        See :func:`transfer_pose_files`.
    **solver_options
        ``unmatched``, ``robust``, ``hold_regions``, ``weights``, ``rest_mask``, ``pin``,
        ``stabilize``, ``rigid_masks``: see :func:`transfer_pose_files`.

    Returns
    -------
    dict
        ``read_s``, ``factor_s``, ``solve_s``, ``per_pose_s``, ``write_s`` (including
        ``writer_import_s``, the import of the writer's library: pxr for USD), counts, ``output``,
        ``replaced`` (pose name → source gradients replaced by the robust check).
    """
    from .io import check_output_path
    from .io.sequences import is_sequence_file, load_writer, output_kind, write_sequence

    say, out = log or _quiet, Path(output)
    single = is_sequence_file(out)
    stats: dict[str, Any] = {"formulation": formulation, "weighting": weighting, "output": str(out)}
    idle = {"n_poses": 0, "factor_s": 0.0, "per_pose_s": 0.0, "backend": None}
    if single:
        check_output_path(
            out, inputs=[*pose_paths, *inputs, getattr(corr, "path", None)], kind=output_kind(out)
        )
        if stats_path and os.path.realpath(stats_path) == os.path.realpath(out):
            raise InputError(f"cannot write {stats_path}: it is also the output; choose another name")
        if out.exists() and not overwrite:
            say(f"{out} exists already: skipping (use --overwrite to replace it)")
            return {**stats, **idle, "n_skipped": 1}
    t = time.perf_counter()
    X, names, seq_fps = _read_pose_inputs([Path(p) for p in pose_paths], corr)
    read_s = time.perf_counter() - t
    outputs = [] if single else _plan_outputs(corr, list(pose_paths), out, ext, inputs, names=names)
    if stats_path and not single:
        _check_stats_path(stats_path, out, outputs)
    todo = [i for i in range(len(names)) if single or overwrite or not outputs[i].exists()]
    if not todo:
        say("nothing to do")
        return {**stats, **idle, "n_skipped": len(names)}
    dt, constraints = _solver_for(corr, formulation, weighting, backend, say, **solver_options)
    t = time.perf_counter()
    Y, replaced = [], {}
    for s in range(0, len(todo), batch_size):
        Y.append(dt.transfer(X[todo[s : s + batch_size]], constraints))
        for i, r in zip(todo[s : s + batch_size], dt.last_replaced):
            replaced[names[i]] = _say_replaced(say, names[i], int(r))
    Y = _joined(Y)
    solve_s = time.perf_counter() - t
    t = time.perf_counter()
    writer_import_s = 0.0
    if single:
        load_writer(out)
        writer_import_s = time.perf_counter() - t
        meta = _sequence_meta(corr, pose_paths, formulation, weighting)
        rate = fps if fps is not None else (seq_fps or 24.0)
        write_sequence(
            out, Y, corr.F_tgt, names, fps=rate, start_frame=start_frame, V_rest=corr.V_tgt, meta=meta
        )
    else:
        _write_meshes(out, [outputs[i] for i in todo], Y, corr.F_tgt)
    stats.update(
        n_poses=len(todo),
        n_skipped=len(names) - len(todo),
        read_s=read_s,
        factor_s=dt.report.factor_s,
        solve_s=solve_s,
        per_pose_s=solve_s / len(todo),
        write_s=time.perf_counter() - t,
        writer_import_s=writer_import_s,
        backend=dt.report.backend,
        report=asdict(dt.report),
        replaced=replaced,
    )
    say(f"transferred {len(todo)} poses, {1000 * stats['per_pose_s']:.2f} ms per pose; wrote {out}")
    return stats


def _write_meshes(out_dir: Path, outputs: list[Path], Y: np.ndarray, F: np.ndarray) -> None:
    """One mesh file per pose, each atomic, into ``out_dir`` (created if missing)."""
    from .io import write_mesh

    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InputError(f"cannot create output folder {out_dir}: {exc.strerror or exc}") from None
    for o, Yi in zip(outputs, Y):
        write_mesh(o, Yi, F)


# ----------------------------------------------------------------------------------------------------
# deftransfer blendshapes
# ----------------------------------------------------------------------------------------------------

#: Largest distance (÷ the bounding-box diagonal) between a set's neutral and the correspondence's
#: source rest pose, on top of float32 rounding (glTF and USD store float32).
NEUTRAL_TOL = 1e-6


def _check_neutral(bset, corr, shown: str) -> None:
    """The set's neutral must be the correspondence's source rest pose: counts, faces, positions."""
    n, m = corr.V_src.shape[0], corr.F_src.shape[0]
    ref = "the correspondence's source rest pose"
    if bset.neutral.shape[0] != n:
        raise InputError(f"{shown}: the neutral has {bset.neutral.shape[0]} vertices but {ref} has {n}")
    if bset.F.shape[0] != m:
        raise InputError(f"{shown}: the neutral has {bset.F.shape[0]} faces but {ref} has {m}")
    diff = (bset.F != corr.F_src).any(axis=1)
    if diff.any():
        i = int(np.argmax(diff))
        raise InputError(
            f"{shown}: neutral face {i} is {tuple(bset.F[i].tolist())} but {ref} has {tuple(corr.F_src[i].tolist())}"
        )
    d = np.linalg.norm(bset.neutral - corr.V_src, axis=1)
    diag = geo.bounding_box_diagonal(corr.V_src)
    # float32 storage moves a coordinate by up to 2^-24 of its size, however far from the origin it is
    if d.max() > NEUTRAL_TOL * diag + 4 * 2.0**-24 * np.abs(corr.V_src).max():
        i = int(np.argmax(d))
        raise InputError(
            f"{shown}: the neutral is not {ref}: vertex {i} is {d[i] / diag:.3g} of the diagonal away "
            f"(more than {NEUTRAL_TOL:g})"
        )


def blendshapes_files(
    correspondence: str | os.PathLike,
    source_set: str | os.PathLike,
    output: str | os.PathLike,
    *,
    neutral: str = "neutral",
    sparse_tol: float | None = None,
    formulation: str = "gradient",
    weighting: str = "uniform",
    backend: str | None = None,
    ext: str = "obj",
    overwrite: bool = False,
    stats_path: str | os.PathLike | None = None,
    log: Log | None = None,
) -> dict:
    """``deftransfer blendshapes``: a source blendshape set → the target's set, in one batch.

    Parameters
    ----------
    correspondence : path
        From ``deftransfer correspond``.
    source_set : path
        A folder of meshes, a ``.glb`` / ``.gltf`` or a USD file
        (:func:`deftransfer.io.sequences.read_blendshapes`); its neutral must be the correspondence's
        source rest pose (same vertex count and faces, positions within :data:`NEUTRAL_TOL` × diagonal).
    output : path
        The target set; its extension chooses the format (a folder without one). A one-file output is
        complete or absent and kept if it exists, unless ``overwrite``; a folder's existing files are
        kept unless ``overwrite``.
    neutral : str
        For a source folder: the neutral's file name or stem.
    sparse_tol : float, optional
        USD output: see :func:`deftransfer.io.usd.write_usd_blendshapes`.
    formulation, weighting, backend
        See :class:`~deftransfer.transfer.DeformationTransfer`.
    ext : {"obj", "ply", "off"}
        Folder output: mesh format.
    overwrite : bool
    stats_path : path, optional
    log : callable, optional

    Returns
    -------
    dict
        Timings (``read_s``, ``factor_s``, ``solve_s``, ``write_s``), counts, what was written.

    Notes
    -----
    Shape k of the source, ``V_src + D_k``, is transferred as a pose; the target's shape is
    ``V_tgt + (DT(V_src + D_k) − V_tgt)``, the neutral written is the correspondence's target rest.
    """
    from .io import check_output_path, load_correspondence
    from .io.sequences import (
        DEFAULT_SPARSE_TOL,
        BlendshapeSet,
        output_kind,
        read_blendshapes,
        set_kind,
        write_blendshapes,
    )

    say, out = log or _quiet, Path(output)
    if stats_path:
        check_output_path(stats_path, inputs=(correspondence, source_set), kind="json")
    corr = load_correspondence(correspondence)
    stats: dict[str, Any] = {"output": str(out), "formulation": formulation, "weighting": weighting}
    if set_kind(out) != "folder":
        check_output_path(out, inputs=(correspondence, source_set), kind=output_kind(out))
        if out.exists() and not overwrite:
            say(f"{out} exists already: skipping (use --overwrite to replace it)")
            return {**stats, "n_shapes": 0, "n_skipped": 1}
    elif os.path.realpath(out) == os.path.realpath(source_set):
        raise InputError(f"cannot write {out}: it is also the input set; choose another output")
    elif out.exists() and not out.is_dir():
        raise InputError(f"cannot write blendshape set {out}: it exists and is not a folder")
    t = time.perf_counter()
    src = read_blendshapes(source_set, neutral=neutral)
    _check_neutral(src, corr, os.fspath(source_set))
    read_s = time.perf_counter() - t
    dt = _transfer_solver(corr, formulation, weighting, backend, say)
    t = time.perf_counter()
    Y = dt.transfer(corr.V_src + src.deltas)
    solve_s = time.perf_counter() - t
    meta = _sequence_meta(corr, [source_set], formulation, weighting)
    tgt = BlendshapeSet(corr.V_tgt, corr.F_tgt, Y - corr.V_tgt, src.names, meta)
    t = time.perf_counter()
    tol = DEFAULT_SPARSE_TOL if sparse_tol is None else sparse_tol
    written = write_blendshapes(out, tgt, sparse_tol=tol, ext=ext, overwrite=overwrite)
    stats.update(
        n_shapes=len(src.names),
        names=src.names,
        read_s=read_s,
        factor_s=dt.report.factor_s,
        solve_s=solve_s,
        write_s=time.perf_counter() - t,
        backend=dt.report.backend,
        written=written,
        peak_rss_mib=peak_rss_mib(),
    )
    say(f"transferred {len(src.names)} shapes in one batch ({solve_s:.3f} s); wrote {out}")
    if stats_path:
        from .io import write_json

        write_json(stats_path, stats)
    return stats


# ----------------------------------------------------------------------------------------------------
# deftransfer clean
# ----------------------------------------------------------------------------------------------------


def clean_file(
    input: str | os.PathLike,
    output: str | os.PathLike,
    *,
    report: str | os.PathLike | None = None,
    log: Log | None = None,
    **options,
) -> CleanResult:
    """``deftransfer clean``: clean a mesh file (:func:`~deftransfer.preprocess.clean_mesh`) into another.

    Parameters
    ----------
    input, output : path
        The mesh to clean and the cleaned mesh to write.
    report : path, optional
        Write the per-filter counts and the vertex / face maps as JSON.
    log : callable, optional
        Receives the one-line summary.
    **options
        ``close_holes``, ``orient``, ``min_component_faces``: see
        :func:`~deftransfer.preprocess.clean_mesh`.

    Returns
    -------
    CleanResult
    """
    from .io import check_outputs, read_mesh, write_json, write_mesh
    from .preprocess import clean_mesh

    check_outputs([(output, "mesh"), (report or None, "json")], inputs=(input,))
    V, F = read_mesh(input)
    res = clean_mesh(V, F, **options)
    write_mesh(output, res.V, res.F)
    (log or _quiet)(f"{input} → {output}: {res.summary()}")
    if report:
        write_json(report, {"input": str(input), "output": str(output), **res.to_json()})
    return res


# ----------------------------------------------------------------------------------------------------
# deftransfer demo
# ----------------------------------------------------------------------------------------------------

#: The bundled marker file the demo uses.
DEMO_MARKERS = "Golevka/horse_camel.cons"


def _demo_correspondence(out: Path, say: Log):
    """The demo's first step: markers → correspondence, stored as ``out/horse_camel.npz``."""
    from . import datasets
    from .correspondence import compute_correspondence
    from .io import save_correspondence
    from .markers import read_markers

    horse, camel = datasets.load_horse(), datasets.load_camel()
    markers = read_markers(
        datasets.marker_path(DEMO_MARKERS), n_source=horse.V.shape[0], n_target=camel.V.shape[0]
    )
    say(
        f"horse {horse.V.shape[0]} v / {horse.F.shape[0]} f → camel {camel.V.shape[0]} v / {camel.F.shape[0]} f, "
        f"{markers.shape[0]} markers ({DEMO_MARKERS})"
    )
    res = compute_correspondence(
        horse.V,
        horse.F,
        camel.V,
        camel.F,
        markers,
        progress=lambda s: (
            say(
                f"  correspondence level {s.level} (w_C={s.w_C:g}) solve {s.resolve + 1}: "
                f"valid closest points {100 * s.valid_fraction:.1f}%"
            )
            if s.resolve == 0
            else None
        ),
    )
    say(
        f"correspondence: {res.pairs.shape[0]} triangle pairs in {res.time_s:.2f} s; coverage "
        f"{100 * res.coverage_source:.1f}% horse, {100 * res.coverage_target:.1f}% camel"
    )
    save_correspondence(
        out / "horse_camel.npz",
        horse.V,
        horse.F,
        camel.V,
        camel.F,
        res.pairs,
        {"method": "markers", "markers_file": DEMO_MARKERS, **res.stats()["params"]},
    )
    return horse, camel, res


def _check_demo_outputs(out: Path) -> None:
    """The demo's folders and files, checked by the output policy before any work."""
    for folder in (out, out / "camel-gallop"):
        if os.path.lexists(folder) and not folder.is_dir():
            raise InputError(f"output folder {folder} exists and is not a folder")
    names = [
        "horse_camel.npz",
        "summary.json",
        *(f"camel-gallop/camel-gallop-{i:02d}.obj" for i in range(1, 49)),
    ]
    for name in names:
        check_destination(out / name)


def run_demo(out_dir: str | os.PathLike, log: Log | None = None) -> dict:
    """``deftransfer demo``: markers → correspondence → the horse gallop on the camel, from ``assets/``.

    Writes ``out_dir/horse_camel.npz`` (the correspondence), ``out_dir/camel-gallop/*.obj`` (the 48
    transferred frames) and ``out_dir/summary.json`` (horse-01..10 transferred against the paper's
    own camel-01..10, ÷ the bounding-box diagonal). The data are Sumner & Popović 2004's (research
    use; cite the paper).

    Parameters
    ----------
    out_dir : path
        Output folder (created if missing).
    log : callable, optional
        Receives progress lines.

    Returns
    -------
    dict
        The summary written to ``summary.json``.
    """
    from .io import write_json, write_mesh

    say = log or _quiet
    out = Path(out_dir)
    _check_demo_outputs(out)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InputError(f"cannot create output folder {out}: {exc.strerror or exc}") from None
    horse, camel, res = _demo_correspondence(out, say)
    dt = DeformationTransfer(horse.V, horse.F, camel.V, camel.F, res.pairs)
    say(
        f"transfer: factored {dt.report.n_unknowns} unknowns ({dt.report.backend}, {dt.report.kernels} kernels) "
        f"in {dt.report.factor_s:.3f} s"
    )
    t = time.perf_counter()
    gallop = dt.transfer(horse.gallop)
    per_pose = (time.perf_counter() - t) / gallop.shape[0]
    gdir = out / "camel-gallop"
    gdir.mkdir(exist_ok=True)
    for i, V in enumerate(gallop, start=1):
        write_mesh(gdir / f"camel-gallop-{i:02d}.obj", V, camel.F)
    say(
        f"gallop: {gallop.shape[0]} frames in one batch, {1000 * per_pose:.2f} ms per pose (the first batch "
        f"of a new solver; scripts/bench_transfer.py times the steady state); wrote {gdir}/"
    )
    rms, mx = geo.pose_errors(dt.transfer(horse.poses), camel.poses)
    say(
        f"against the paper's camel-01..10: mean RMS {rms.mean():.4f}, mean max {mx.mean():.4f} (÷ bounding-box diagonal)"
    )
    summary = {
        "correspondence_s": res.time_s,
        "n_pairs": int(res.pairs.shape[0]),
        "factor_s": dt.report.factor_s,
        "per_pose_s": per_pose,
        "backend": dt.report.backend,
        "kernels": dt.report.kernels,
        "rms_per_frame": rms.tolist(),
        "max_per_frame": mx.tolist(),
        "mean_rms": float(rms.mean()),
        "mean_max": float(mx.mean()),
    }
    write_json(out / "summary.json", summary)
    say(f"results in {out}/ (correspondence horse_camel.npz, camel-gallop/*.obj, summary.json)")
    return summary
