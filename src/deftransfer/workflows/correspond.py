"""``deftransfer correspond`` and ``deftransfer propose-markers``: two mesh files and markers (a
marker file, automatic ones, or triangle pairs) → a correspondence file or a marker file."""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from .. import geometry as geo
from .._checks import as_index_pairs
from ..errors import InputError
from ..options import CorrespondOptions
from ..plausibility import assess
from ..utils import peak_rss_mib
from .common import Log, quiet
from .preprocessed import correspond_preprocessed

if TYPE_CHECKING:
    from ..correspondence import CorrespondenceParams, CorrespondenceResult, IterationStats


def _pairs_from_file(path, F_src, F_tgt) -> tuple[np.ndarray, dict, dict]:
    """A triangle-pair file checked against the meshes: (pairs, file params, stats)."""
    from ..io import read_triangle_pairs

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
    from ..landmarks import propose_markers

    options = dict(options)
    force = bool(options.pop("force", False))
    prop = propose_markers(V_src, F_src, V_tgt, F_tgt, **options)
    c = prop.confidence
    log(
        f"proposed {len(prop.markers)} marker pairs in {prop.time_s:.2f} s (confidence median "
        f"{float(np.median(c)) if c.size else 0.0:.2f}, min {float(c.min()) if c.size else 0.0:.2f}; alignment "
        f"residual {prop.alignment.residual:.3g}, ambiguity {prop.alignment.ambiguity:.2f})"
    )
    for line in prop.describe():
        log(line)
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
    names, meshes, markers, opts: CorrespondOptions, params, log, progress, computed=None
) -> _MarkerRun:
    """The paper's correspondence from marker pairs, on the meshes as read or preprocessed.

    ``computed``: the correspondence of these markers on these meshes with default parameters,
    already made (an automatic proposal's, :attr:`deftransfer.landmarks.MarkerProposal.correspondence`);
    used instead of solving again when ``params`` are the defaults and the meshes are not preprocessed.
    """
    from ..correspondence import CorrespondenceParams, compute_correspondence

    V_src, F_src, V_tgt, F_tgt = meshes
    if opts.clean or opts.remesh_edge is not None:
        pre = correspond_preprocessed(
            V_src,
            F_src,
            V_tgt,
            F_tgt,
            markers,
            clean=opts.clean,
            close_holes=opts.close_holes,
            remesh_edge=opts.remesh_edge,
            params=params,
            progress=progress,
        )
        for line in pre.describe():
            log(line)
        res, pairs, V_tgt, F_tgt, stats = pre.correspondence, pre.pairs, pre.V_tgt, pre.F_tgt, pre.stats()
    else:
        if computed is not None and params == CorrespondenceParams():
            res = computed
            log("correspondence: the one the proposal computed from these markers")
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


def _read_marker_file(opts: CorrespondOptions, meshes):
    """The marker file's pairs; a file that fits only the other order of the meshes is named so."""
    from ..markers import read_markers
    from ..plausibility import swapped_markers_fit

    V_src, V_tgt = meshes[0], meshes[2]
    counts = {"n_source": V_src.shape[0], "n_target": V_tgt.shape[0]}
    try:
        return read_markers(opts.markers, one_based=opts.one_based, **counts)
    except InputError as exc:
        if "out of range" not in str(exc):
            raise
        try:
            M = read_markers(
                opts.markers,
                one_based=opts.one_based,
                n_source=counts["n_target"],
                n_target=counts["n_source"],
            )
        except InputError:
            raise exc from None
        fit = swapped_markers_fit(V_src, V_tgt, M)
        if fit is None:
            raise
        raise InputError(
            f"{exc}; but every marker fits the meshes the other way round (alignment residual "
            f"{fit.residual:.3g} of the diagonal): the source and target meshes look swapped, give the source mesh first"
        ) from None


def _markers_of(opts: CorrespondOptions, meshes, names, log: Log):
    """The marker pairs (l, 2), how to name them, the proposal (automatic markers) and the
    markers' check (:func:`deftransfer.plausibility.check_markers`)."""
    from ..markers import validate_markers
    from ..plausibility import check_markers

    V_src, F_src, V_tgt, F_tgt = meshes
    prop = None
    if opts.auto:
        prop = _propose(V_src, F_src, V_tgt, F_tgt, {**opts.auto_options, "force": opts.force}, log)
        M, label = prop.markers, "the proposed markers"
    elif isinstance(opts.markers, (str, os.PathLike)):
        M, label = _read_marker_file(opts, meshes), str(opts.markers)
        log(f"markers {opts.markers}: {M.shape[0]} pairs")
    else:
        M, label = validate_markers(opts.markers, V_src.shape[0], V_tgt.shape[0]), "the given markers"
        log(f"markers: {M.shape[0]} pairs given")
    if not (opts.clean or opts.remesh_edge is not None):  # else the cleaned meshes are checked
        from ..correspondence import check_correspondence_inputs

        check_correspondence_inputs(V_src, F_src, V_tgt, F_tgt, M, (*names, label))
    check = check_markers(V_src, V_tgt, M, opts.one_based and not opts.auto)
    _refuse_or_warn(check[1], opts.force, log)
    return M, label, prop, check


def _refuse_or_warn(problems: list[str], force: bool, log: Log) -> None:
    """Refuse on the first problem (one line), or with ``force`` warn about each and go on."""
    if problems and not force:
        raise InputError(f"{problems[0]} (pass --force to use them anyway)")
    for p in problems:
        log(f"warning: {p}; going on (--force)")


@dataclass(frozen=True, eq=False)
class Correspondence:
    """What :func:`correspond_meshes` found: what to store in a correspondence file and the statistics.

    Attributes
    ----------
    pairs : (k, 2) int64
        (source face, target face) on the stored meshes.
    V_tgt, F_tgt : arrays
        The target to store (the cleaned target with ``clean``, else the target as given).
    params : dict
        The correspondence file's ``params``: the method, the marker file, the solver's settings.
    stats : dict
        Timings, coverage, marker residuals; ``proposal`` for automatic markers.
    """

    pairs: np.ndarray
    V_tgt: np.ndarray
    F_tgt: np.ndarray
    params: dict
    stats: dict


def correspond_meshes(
    meshes: tuple,
    options: CorrespondOptions,
    *,
    params: CorrespondenceParams | None = None,
    names: tuple[str, str] = ("the source", "the target"),
    log: Log | None = None,
    progress: Callable[[IterationStats], None] | None = None,
) -> Correspondence:
    """The correspondence of two meshes in memory, as :func:`correspond_files` computes it.

    Parameters
    ----------
    meshes : (V_src, F_src, V_tgt, F_tgt)
        The rest meshes, checked arrays.
    options : CorrespondOptions
        Where the markers come from and how the meshes are prepared.
    params : CorrespondenceParams, optional
    names : (str, str)
        How to name the two meshes in messages (their file names, or object names).
    log, progress : callable, optional
        As for :func:`correspond_files`.

    Returns
    -------
    Correspondence
    """
    from ..correspondence import CorrespondenceParams

    log = log or quiet
    if options.triangle_pairs is not None:
        pairs, file_params, stats = _pairs_from_file(options.triangle_pairs, meshes[1], meshes[3])
        found = assess(meshes, pairs, (stats["coverage_source"], stats["coverage_target"]))
        log(found.summary())
        _refuse_or_warn(found.problems, options.force, log)
        stats["plausibility"] = found.measures
        return Correspondence(
            pairs, meshes[2], meshes[3], {**file_params, "plausibility": found.measures}, stats
        )
    M, label, proposal, check = _markers_of(options, meshes, names, log)
    computed = None if proposal is None else proposal.correspondence
    run = _pairs_from_markers(
        (*names, label), meshes, M, options, params or CorrespondenceParams(), log, progress, computed
    )
    file_params, stats = run.params, dict(run.stats)
    if proposal is not None:
        file_params = {**file_params, "method": "auto", "markers_file": None}
        stats["proposal"] = {
            **proposal.stats(),
            "markers": proposal.markers.tolist(),
            "confidence": proposal.confidence.tolist(),
        }
    elif not isinstance(options.markers, (str, os.PathLike)):
        file_params = {**file_params, "markers_file": None}
    found = assess(
        (meshes[0], meshes[1], run.V_tgt, run.F_tgt),
        run.pairs,
        (stats["coverage_source"], stats["coverage_target"]),
        (check[0], []),
        run.result.marker_rms_deformed,
    )
    log(found.summary())
    _refuse_or_warn(found.problems, options.force, log)
    stats["plausibility"] = found.measures
    file_params = {**file_params, "plausibility": found.measures}
    return Correspondence(run.pairs, run.V_tgt, run.F_tgt, file_params, stats)


def correspond_files(
    source: str | os.PathLike,
    target: str | os.PathLike,
    output: str | os.PathLike,
    options: CorrespondOptions,
    *,
    params: CorrespondenceParams | None = None,
    stats_path: str | os.PathLike | None = None,
    log: Log | None = None,
    progress: Callable[[IterationStats], None] | None = None,
) -> dict:
    """``deftransfer correspond``: two mesh files and markers → a correspondence file.

    Parameters
    ----------
    source, target : path
        Source and target rest meshes (.obj, .ply, .off).
    output : path
        The correspondence file to write (.npz, :func:`deftransfer.io.save_correspondence`).
    options : CorrespondOptions
        Where the markers come from (a marker file, the pairs themselves, an automatic proposal, or
        triangle pairs stored as given) and how the meshes are prepared (cleaning, remeshing).
    params : CorrespondenceParams, optional
        The correspondence's weights and schedule.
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
        ``peak_rss_mib`` and, for markers, the correspondence's statistics (with ``proposal`` for
        automatic markers).

    Raises
    ------
    InputError
        A bad file or output path; nothing is written then.
    """
    from ..io import check_outputs, read_mesh, save_correspondence, write_json

    log = log or quiet
    files = [f for f in (options.markers, options.triangle_pairs) if isinstance(f, (str, os.PathLike))]
    check_outputs([(output, "correspondence"), (stats_path or None, "json")], inputs=(source, target, *files))
    t0 = time.perf_counter()
    V_src, F_src = read_mesh(source)
    V_tgt, F_tgt = read_mesh(target)
    log(f"source {source}: {V_src.shape[0]} vertices, {F_src.shape[0]} triangles")
    log(f"target {target}: {V_tgt.shape[0]} vertices, {F_tgt.shape[0]} triangles")
    meshes = (V_src, F_src, V_tgt, F_tgt)
    res = correspond_meshes(
        meshes, options, params=params, names=(str(source), str(target)), log=log, progress=progress
    )
    pairs, stats = res.pairs, res.stats
    save_correspondence(output, V_src, F_src, res.V_tgt, res.F_tgt, pairs, res.params)
    stats["time_s"] = stats.get("time_s", time.perf_counter() - t0)
    stats.update(total_s=time.perf_counter() - t0, peak_rss_mib=peak_rss_mib(), n_pairs=int(pairs.shape[0]))
    log(
        f"{pairs.shape[0]} triangle pairs; coverage {100 * stats['coverage_source']:.2f}% of source, "
        f"{100 * stats['coverage_target']:.2f}% of target triangles; correspondence {stats['time_s']:.2f} s, "
        f"peak memory {stats['peak_rss_mib']:.0f} MiB; wrote {output}"
    )
    if stats_path:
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
    from ..io import check_outputs, read_mesh, write_json
    from ..markers import write_markers

    log = log or quiet
    check_outputs([(output, None), (stats_path or None, "json")], inputs=(source, target))
    V_src, F_src = read_mesh(source)
    V_tgt, F_tgt = read_mesh(target)
    prop = _propose(V_src, F_src, V_tgt, F_tgt, {"up": up, "forward": forward, "force": force}, log)
    verdict = "reliable" if prop.reliable else f"UNRELIABLE ({prop.reason})"
    part = "; ".join(prop.describe())
    comment = f"proposed by deftransfer propose-markers from {source} and {target}: {verdict}" + (
        f"; {part}" if part else ""
    )
    write_markers(output, prop.markers, confidences=prop.confidence, comment=comment)
    log(f"wrote {len(prop.markers)} marker pairs to {output} (review them with 'deftransfer pick --markers')")
    stats = prop.stats()
    if stats_path:
        write_json(stats_path, stats)
    return stats
