"""The correspondence on cleaned or resampled meshes, carried back to the meshes as the user has them
(``correspond --clean``, ``correspond --remesh``): arrays in, pairs and what to store out."""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from .. import geometry as geo
from .._checks import as_mesh
from ..errors import InputError

if TYPE_CHECKING:
    from ..correspondence import CorrespondenceParams, CorrespondenceResult, IterationStats
    from ..preprocess import CleanResult, RemeshResult


def _carry_deformation(V_src, F_src, V_src_r, F_src_r, V_def_r, V_tgt, F_tgt, params: CorrespondenceParams):
    """The deformed resampled source interpolated onto the original source (closest point, barycentric),
    matched with the original target by :func:`~deftransfer.correspondence.match_triangles`."""
    import igl

    from ..correspondence import match_triangles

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


def _carry_back(carry: str, corr, meshes, rs, rt, params):
    """The pairs of the correspondence ``corr`` on the remeshed copies ``rs``, ``rt`` carried back to
    the original ``meshes``: ``(pairs, coverage_source, coverage_target)``."""
    from ..preprocess import carry_pairs_back

    V_src, F_src, V_tgt, F_tgt = meshes
    if carry == "pairs":
        return carry_pairs_back(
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
    return _carry_deformation(V_src, F_src, rs.V, rs.F, corr.V_src_deformed, V_tgt, F_tgt, params)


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
    from ..correspondence import CorrespondenceParams, compute_correspondence
    from ..markers import validate_markers
    from ..preprocess import CARRY_METHODS, remesh, snap_markers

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
    pairs, cov_s, cov_t = _carry_back(carry, corr, (V_src, F_src, V_tgt, F_tgt), rs, rt, params)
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


def _on_original_source(pairs, cs, m_t: int):
    """Pairs on the cleaned source's triangles mapped to the original triangles they come from
    (pairs on hole-closing triangles dropped)."""
    src_face = cs.face_map[pairs[:, 0]]
    pairs = geo.unique_pairs(np.c_[src_face, pairs[:, 1]][src_face >= 0], m_t)
    if pairs.shape[0] == 0:
        raise InputError("no triangle pair is left on the original source's triangles")
    return pairs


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
    from ..correspondence import CorrespondenceParams, compute_correspondence
    from ..markers import validate_markers
    from ..preprocess import clean_mesh, remap_markers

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
            Vs, Fs, Vt, Ft, M, edge_length=remesh_edge, params=params, progress=progress, carry=carry,
            clean=not clean,  # cleaned just above: not a second time
        )  # fmt: skip
        corr, pairs = rc.correspondence, rc.pairs
    else:
        corr = compute_correspondence(Vs, Fs, Vt, Ft, M, params, progress)
        pairs = corr.pairs
    if cs is not None:
        pairs = _on_original_source(pairs, cs, Ft.shape[0])
    p = {**asdict(params), "clean": bool(clean), "close_holes": close_holes, "remesh": remesh_edge}
    if rc is not None:
        p.update(remesh_method=rc.source.method, carry=rc.carry)
    cov = geo.pair_coverage(pairs, F_src.shape[0], Ft.shape[0])
    return PreprocessedCorrespondence(
        V_src, F_src, Vt, Ft, pairs, *cov, corr, cs, ct, rc, p, time.perf_counter() - t0
    )
