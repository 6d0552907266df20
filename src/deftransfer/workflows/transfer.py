"""``deftransfer transfer``: pose files and one-file sequences through a stored correspondence →
one mesh file per pose (resumable) or one sequence file."""

from __future__ import annotations

import os
import time
from collections.abc import Sequence
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np

from .._checks import check_coordinate_range
from ..errors import InputError
from ..options import OutputOptions, Regions, TransferOptions
from ..utils import peak_rss_mib
from .common import (
    Log,
    check_stats_path,
    make_folder,
    plan_outputs,
    quiet,
    read_checked_poses,
    read_paths,
    say_replaced,
    sequence_meta,
    solver_for,
    write_meshes,
)


def _transfer_batches(dt, corr, X, todo, pose_paths, outputs, batch_size, say, read_s, normals=True):
    """Transfer the poses ``todo`` batch by batch (X: the first batch, read already) and write each
    result; ``(read_s, solve_s, write_s, replaced)`` with ``replaced`` pose file name → count."""
    from ..io import write_mesh

    solve_s = write_s = 0.0
    replaced: dict[str, int] = {}
    for start in range(0, len(todo), batch_size):
        chunk = todo[start : start + batch_size]
        t = time.perf_counter()
        if start > 0:
            X = read_checked_poses([pose_paths[i] for i in chunk], corr)
        t1 = time.perf_counter()
        Y = dt.transfer(X)
        t2 = time.perf_counter()
        for i, Yi, r in zip(chunk, Y, dt.last_replaced):
            write_mesh(outputs[i], Yi, corr.F_tgt, normals=normals)
            replaced[pose_paths[i].name] = say_replaced(say, pose_paths[i].name, int(r))
        read_s, solve_s, write_s = read_s + t1 - t, solve_s + t2 - t1, write_s + time.perf_counter() - t2
        say(f"transferred {start + len(chunk)}/{len(todo)} poses")
    return read_s, solve_s, write_s, replaced


def _base_stats(options: TransferOptions, **counts) -> dict[str, Any]:
    return {"formulation": options.formulation, "weighting": options.weighting, **counts}


def transfer_pose_files(
    corr,
    pose_paths: Sequence[str | os.PathLike],
    out_dir: str | os.PathLike,
    *,
    options: TransferOptions | None = None,
    regions: Regions | None = None,
    output_options: OutputOptions | None = None,
    log: Log | None = None,
    inputs: Sequence[str | os.PathLike | None] = (),
    stats_path: str | os.PathLike | None = None,
    batch_size: int = 64,
) -> dict:
    """Transfer pose files through a stored correspondence; write ``out_dir/<pose stem>.<format>``.

    Parameters
    ----------
    corr : io.CorrespondenceFile
        From :func:`deftransfer.io.load_correspondence`.
    pose_paths : list of path
        Source poses; each must have the correspondence's source vertex count and faces.
    out_dir : path
        Output folder (created if missing).
    options : TransferOptions, optional
        How to solve (:class:`~deftransfer.options.TransferOptions`).
    regions : Regions, optional
        Region inputs, arrays or files (read and checked here).
    output_options : OutputOptions, optional
        ``format``, ``normals``, ``overwrite`` (existing outputs are skipped by default, so an
        interrupted run can be resumed).
    log : callable, optional
        Receives progress lines.
    inputs : list of path, optional
        Other files the run reads (e.g. the meshes given to check the correspondence): no output may
        be one of them.
    stats_path : path, optional
        Where the caller will write the statistics: refused, before any work, if it is the output
        folder or one of the outputs.
    batch_size : int
        Poses read and solved together (one back-substitution per batch).

    Returns
    -------
    dict
        ``factor_s`` (assembly + factorization), ``per_pose_s`` (vertex array to result, amortized:
        gradients, right-hand side, back-substitution; file I/O excluded), ``read_s``, ``solve_s``
        and ``write_s``, ``backend``, ``formulation``, counts, ``replaced`` (pose file → source
        gradients replaced by the robust check) and the setup report.
    """
    say, options = log or quiet, options or TransferOptions()
    wo = output_options or OutputOptions()
    out_dir, pose_paths = Path(out_dir), [Path(p) for p in pose_paths]
    outputs = plan_outputs(corr, pose_paths, out_dir, wo.format, inputs)
    if stats_path:
        check_stats_path(stats_path, out_dir, outputs, read_paths(corr, pose_paths, inputs))
    todo = [i for i, o in enumerate(outputs) if wo.overwrite or not o.exists()]
    stats = _base_stats(options, n_poses=len(todo), n_skipped=len(outputs) - len(todo))
    if stats["n_skipped"]:
        say(f"skipping {stats['n_skipped']} poses already in {out_dir} (use --overwrite to replace them)")
    if not todo:
        say("nothing to do")
        return {**stats, "factor_s": 0.0, "per_pose_s": 0.0, "backend": None}
    # The first batch and the region files are read first: a bad input leaves nothing behind.
    t = time.perf_counter()
    X = read_checked_poses([pose_paths[i] for i in todo[:batch_size]], corr)
    read_s = time.perf_counter() - t
    dt = solver_for(corr, options, regions, say)
    make_folder(out_dir)
    read_s, solve_s, write_s, replaced = _transfer_batches(
        dt, corr, X, todo, pose_paths, outputs, batch_size, say, read_s, wo.normals
    )
    if options.robust and not any(replaced.values()):
        say("robust check: no source gradient replaced")
    stats.update(replaced=replaced, read_s=read_s, solve_s=solve_s, write_s=write_s, output_dir=str(out_dir))
    stats.update(_solver_stats(dt, solve_s, len(todo)))
    say(f"per pose {1000 * stats['per_pose_s']:.2f} ms (amortized over {len(todo)}); wrote {out_dir}/")
    return stats


def _solver_stats(dt, solve_s: float, n: int) -> dict:
    rep = dt.report
    return {
        "factor_s": rep.factor_s,
        "per_pose_s": solve_s / n,
        "backend": rep.backend,
        "report": asdict(rep),
    }


def transfer_files(
    correspondence: str | os.PathLike,
    poses: Sequence[str | os.PathLike],
    output: str | os.PathLike,
    *,
    options: TransferOptions | None = None,
    regions: Regions | None = None,
    output_options: OutputOptions | None = None,
    source: str | os.PathLike | None = None,
    target: str | os.PathLike | None = None,
    stats_path: str | os.PathLike | None = None,
    log: Log | None = None,
) -> dict:
    """``deftransfer transfer``: a correspondence file and poses (globs expanded) → poses.

    Parameters
    ----------
    correspondence : path
        From ``deftransfer correspond`` (:func:`~deftransfer.workflows.correspond.correspond_files`).
    poses : list of str or path
        Pose files or glob patterns (:func:`deftransfer.io.expand_pose_args`); a one-file sequence
        (``.npz``, USD; :func:`deftransfer.io.sequences.read_sequence`) gives all its frames.
    output : path
        Output folder, or one file if it ends in ``.npz`` / ``.usd`` / ``.usda`` / ``.usdc``
        (:func:`transfer_sequence`).
    options, regions, output_options
        See :func:`transfer_pose_files`; ``output_options.fps`` and ``start_frame`` are for one-file
        outputs.
    source, target : path, optional
        Mesh files that must be the correspondence's source / target (checked by hash).
    stats_path : path, optional
        Also write the returned statistics as JSON.
    log : callable, optional
        Receives progress lines.

    Returns
    -------
    dict
        The statistics of :func:`transfer_pose_files` or :func:`transfer_sequence` plus
        ``load_correspondence_s`` and ``peak_rss_mib``.
    """
    from ..io import check_mesh_matches, check_output_path, expand_pose_args, read_mesh
    from ..io.sequences import is_sequence_file

    wo = output_options or OutputOptions()
    if stats_path:  # the poses as given (patterns are expanded later, after the correspondence)
        inputs = (correspondence, source, target, *poses)
        check_output_path(stats_path, inputs=inputs, kind="json", overwrite=wo.overwrite)
    t = time.perf_counter()
    corr = _load_first(correspondence, poses)
    load_s = time.perf_counter() - t
    for path, role in ((source, "source"), (target, "target")):
        if path is not None:
            check_mesh_matches(corr, *read_mesh(path), role, path)
    pose_paths = expand_pose_args(poses)
    run = dict(options=options, regions=regions, output_options=wo, log=log, inputs=(source, target))
    if is_sequence_file(output) or any(is_sequence_file(p) for p in pose_paths):
        stats = transfer_sequence(corr, pose_paths, output, stats_path=stats_path, **run)
    else:
        stats = transfer_pose_files(corr, pose_paths, output, stats_path=stats_path, **run)
    stats.update(load_correspondence_s=load_s, peak_rss_mib=peak_rss_mib())
    if stats_path:
        from ..io import write_json

        write_json(stats_path, stats)
    return stats


def _load_first(correspondence, poses):
    """The correspondence file; a mesh given first with the correspondence among the poses is named
    as the argument-order mistake it is."""
    from ..io import MESH_EXTENSIONS, load_correspondence

    try:
        return load_correspondence(correspondence)
    except InputError:
        if Path(correspondence).suffix.lower() not in MESH_EXTENSIONS:
            raise
        for p in poses:
            if Path(p).suffix.lower() == ".npz" and os.path.isfile(p):
                try:
                    load_correspondence(p)
                except InputError:
                    continue
                raise InputError(
                    f"{correspondence} is a mesh and {p} a correspondence: the correspondence comes first "
                    f"(deftransfer transfer {p} POSE [POSE ...] -o OUT)"
                ) from None
        raise


def _joined(blocks: list[np.ndarray]) -> np.ndarray:
    """The blocks of frames stacked along their first axis; the one block itself when there is one
    (a whole sequence read or solved in one batch is not copied)."""
    return blocks[0] if len(blocks) == 1 else np.concatenate(blocks)


def _read_pose_inputs(paths: list[Path], corr) -> tuple[np.ndarray, list[str], float | None]:
    """Every pose of mesh files and one-file sequences, in order: frames, names, a sequence's fps."""
    from ..io.sequences import is_sequence_file, read_sequence_with_info

    blocks, names, fps = [], [], None
    meshes = [p for p in paths if not is_sequence_file(p)]
    X_mesh = iter(read_checked_poses(meshes, corr)) if meshes else iter(())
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


def _check_sequence_output(out: Path, pose_paths, inputs, corr, stats_path, overwrite: bool) -> bool:
    """Check a one-file output before any work; False if it exists and is kept."""
    from ..io import check_output_path
    from ..io.sequences import output_kind

    check_output_path(out, inputs=[*pose_paths, *inputs, getattr(corr, "path", None)], kind=output_kind(out))
    if stats_path and os.path.realpath(stats_path) == os.path.realpath(out):
        raise InputError(f"cannot write {stats_path}: it is also the output; choose another name")
    return overwrite or not out.exists()


def _solve_in_batches(dt, X, todo, names, batch_size, say):
    """The poses ``X[todo]`` transferred batch by batch; (Y, replaced per pose name)."""
    Y, replaced = [], {}
    for s in range(0, len(todo), batch_size):
        Y.append(dt.transfer(X[todo[s : s + batch_size]]))
        for i, r in zip(todo[s : s + batch_size], dt.last_replaced):
            replaced[names[i]] = say_replaced(say, names[i], int(r))
    return _joined(Y), replaced


def transfer_sequence(
    corr,
    pose_paths: Sequence[str | os.PathLike],
    output: str | os.PathLike,
    *,
    options: TransferOptions | None = None,
    regions: Regions | None = None,
    output_options: OutputOptions | None = None,
    log: Log | None = None,
    inputs: Sequence[str | os.PathLike | None] = (),
    stats_path: str | os.PathLike | None = None,
    batch_size: int = 64,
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
        existing one is kept unless ``output_options.overwrite``), or else a folder of
        ``<name>.<format>`` files.
    options, regions, output_options, log, inputs, stats_path, batch_size
        See :func:`transfer_pose_files`; ``output_options.fps`` (default: the first input
        sequence's, else 24) and ``start_frame`` time a one-file output.

    Returns
    -------
    dict
        ``read_s``, ``factor_s``, ``solve_s``, ``per_pose_s``, ``write_s`` (including
        ``writer_import_s``, the import of the writer's library: pxr for USD), counts, ``output``,
        ``replaced`` (pose name → source gradients replaced by the robust check).
    """
    from ..io.sequences import is_sequence_file, load_writer, write_sequence

    say, out, options = log or quiet, Path(output), options or TransferOptions()
    wo = output_options or OutputOptions()
    single = is_sequence_file(out)
    stats = _base_stats(options, output=str(out))
    idle = {"n_poses": 0, "factor_s": 0.0, "per_pose_s": 0.0, "backend": None}
    if single and not _check_sequence_output(out, pose_paths, inputs, corr, stats_path, wo.overwrite):
        say(f"{out} exists already: skipping (use --overwrite to replace it)")
        return {**stats, **idle, "n_skipped": 1}
    t = time.perf_counter()
    X, names, seq_fps = _read_pose_inputs([Path(p) for p in pose_paths], corr)
    read_s = time.perf_counter() - t
    outputs = [] if single else plan_outputs(corr, list(pose_paths), out, wo.format, inputs, names=names)
    if stats_path and not single:
        check_stats_path(stats_path, out, outputs)
    todo = [i for i in range(len(names)) if single or wo.overwrite or not outputs[i].exists()]
    if not todo:
        say("nothing to do")
        return {**stats, **idle, "n_skipped": len(names)}
    dt = solver_for(corr, options, regions, say)
    t = time.perf_counter()
    Y, replaced = _solve_in_batches(dt, X, todo, names, batch_size, say)
    solve_s, t = time.perf_counter() - t, time.perf_counter()
    writer_import_s = 0.0
    if single:
        load_writer(out)
        writer_import_s = time.perf_counter() - t
        meta = sequence_meta(corr, pose_paths, options)
        rate = wo.fps if wo.fps is not None else (seq_fps or 24.0)
        write_sequence(
            out, Y, corr.F_tgt, names, fps=rate, start_frame=wo.start_frame, V_rest=corr.V_tgt, meta=meta
        )
    else:
        write_meshes(out, [outputs[i] for i in todo], Y, corr.F_tgt, wo.normals)
    stats.update(n_poses=len(todo), n_skipped=len(names) - len(todo), read_s=read_s, solve_s=solve_s)
    stats.update(write_s=time.perf_counter() - t, writer_import_s=writer_import_s, replaced=replaced)
    stats.update(_solver_stats(dt, solve_s, len(todo)))
    say(f"transferred {len(todo)} poses, {1000 * stats['per_pose_s']:.2f} ms per pose; wrote {out}")
    return stats
