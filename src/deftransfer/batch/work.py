"""A batch's tasks: what a worker process does with one chunk (:func:`run_chunk`) — load and check
the correspondence, factor the transfer once per process and keep it, read, solve and write."""

from __future__ import annotations

import itertools
import os
import socket
import time
from collections import Counter, OrderedDict
from typing import Any

import numpy as np

from .._checks import check_coordinate_range
from ..errors import DeftransferError, InputError
from ..io.sequences import read_sequence_frames
from ..workflows.common import quiet, read_checked_poses, solver_for
from .jobs import _file_sha256
from .plan import Chunk, _part_key

#: The timings of a chunk's result.
TIMINGS = ("load_s", "factor_s", "read_s", "solve_s", "write_s", "assemble_s")


#: Solvers one worker process keeps (least recently used dropped first).
MAX_CACHED_SOLVERS = 8


_MAX_ERRORS = 5  # reasons kept per job in the summary


def _read_frames(path: str, start: int, stop: int, corr, stamp: tuple[int, int] | None) -> np.ndarray:
    """Frames ``start:stop`` (k, n, 3) float64 of a sequence file, checked: the file is the one the
    batch was planned with (size and time), the vertex count is the source's, every value finite and
    in range."""
    st = os.stat(path)
    if stamp is not None and (st.st_size, st.st_mtime_ns) != tuple(stamp):
        raise InputError(
            f"{path} changed after the batch was planned (its size or time differs); run the batch again"
        )
    X = read_sequence_frames(path, start, stop)
    n = corr.V_src.shape[0]
    if X.shape[1] != n:
        raise InputError(f"{path} has {X.shape[1]} vertices per frame but the source rest pose has {n}")
    if not np.isfinite(X).all():
        t, i = np.argwhere(~np.isfinite(X).all(axis=2))[0]
        raise InputError(f"{path}: frame {start + int(t)} vertex {int(i)} is not finite")
    for t, Xt in enumerate(X):
        check_coordinate_range(Xt, f"{path} frame {start + t}")
    return X


#: This process's factored solvers: solver key → (correspondence file, DeformationTransfer).
_SOLVERS: OrderedDict[str, tuple[Any, Any]] = OrderedDict()


#: How often this process has factored each solver key.
_FACTORIZATIONS: Counter = Counter()


#: What a chunk's bad input raises (anything else is reported as an internal error).
_INPUT_ERRORS = (DeftransferError, OSError, FloatingPointError)


def _worker_name() -> str:
    return f"{socket.gethostname()}:{os.getpid()}"


def _checked_correspondence(path: str, sha256: str):
    """The correspondence file, if its bytes are still those the batch was planned with."""
    from ..io import load_correspondence

    if _file_sha256(path) != sha256:
        raise InputError(
            f"{path} changed after the batch was planned (its SHA-256 differs); run the batch again"
        )
    return load_correspondence(path)


def _solver_for(chunk: Chunk) -> tuple[Any, Any, float, float]:
    """(correspondence, solver, load s, factor s) for ``chunk``, from this process's cache if there."""
    key = chunk.solver_key
    if key in _SOLVERS:
        _SOLVERS.move_to_end(key)
        return (*_SOLVERS[key], 0.0, 0.0)
    t0 = time.perf_counter()
    corr = _checked_correspondence(chunk.correspondence, chunk.sha256)
    if chunk.regions.key() != chunk.regions_key:
        raise InputError("a region file changed after the batch was planned; run the batch again")
    t1 = time.perf_counter()
    dt = solver_for(corr, chunk.options, chunk.regions, quiet)
    t2 = time.perf_counter()
    _FACTORIZATIONS[key] += 1
    _SOLVERS[key] = (corr, dt)
    while len(_SOLVERS) > MAX_CACHED_SOLVERS:
        _SOLVERS.popitem(last=False)
    return corr, dt, t1 - t0, t2 - t1


def _read_chunk(chunk: Chunk, todo: list[int], corr, res: dict) -> tuple[list[np.ndarray], list[int]]:
    """The poses ``todo`` (indices into the chunk) and those of them that were read: consecutive mesh
    files together, consecutive frames of one sequence as one range; a bad pose fails alone."""
    frames = chunk.frames or (-1,) * len(chunk.poses)
    X, kept = [], []
    for path, group in itertools.groupby(todo, key=lambda i: chunk.poses[i] if frames[i] >= 0 else None):
        idx = list(group)
        if path is None:
            Xg, ok = _read_meshes([chunk.poses[i] for i in idx], corr, res)
        else:
            stamp = next((st[1:] for st in chunk.stamps if st[0] == path), None)
            Xg, ok = _read_sequence_frames(path, [frames[i] for i in idx], corr, stamp, res)
        X += Xg
        kept += [i for i, good in zip(idx, ok) if good]
    return X, kept


def _read_meshes(paths: list[str], corr, res: dict) -> tuple[list[np.ndarray], list[bool]]:
    """Mesh files read together; if one is bad, one by one, the bad ones counted as failed."""
    try:
        return list(read_checked_poses(paths, corr)), [True] * len(paths)
    except _INPUT_ERRORS:
        pass
    X, ok = [], []
    for p in paths:
        try:
            X.append(read_checked_poses([p], corr)[0])
            ok.append(True)
        except _INPUT_ERRORS as exc:
            _fail(res, 1, exc)
            ok.append(False)
    return X, ok


def _read_sequence_frames(path: str, frames: list[int], corr, stamp, res: dict) -> tuple[list, list[bool]]:
    """Frames of one sequence file, read as one range; if that fails, frame by frame."""
    try:
        X = _read_frames(path, frames[0], frames[-1] + 1, corr, stamp)
        return [X[f - frames[0]] for f in frames], [True] * len(frames)
    except _INPUT_ERRORS:
        pass
    X, ok = [], []
    for f in frames:
        try:
            X.append(_read_frames(path, f, f + 1, corr, stamp)[0])
            ok.append(True)
        except _INPUT_ERRORS as exc:
            _fail(res, 1, exc)
            ok.append(False)
    return X, ok


def _fail(res: dict, n: int, exc: BaseException | str) -> None:
    res["failed"] += n
    msg = exc if isinstance(exc, str) else " ".join(str(exc).split()) or type(exc).__name__
    res["errors"].append(msg)


def _chunk_source(chunk: Chunk) -> tuple:
    return chunk.solver_key, chunk.poses, chunk.frames or (-1,) * len(chunk.poses), chunk.stamps


def _chunk_todo(chunk: Chunk) -> list[int]:
    """The chunk's poses whose output is missing (all, or none, for a part)."""
    if chunk.part is not None:
        return [] if not chunk.overwrite and os.path.exists(chunk.part) else list(range(len(chunk.poses)))
    return [i for i, o in enumerate(chunk.outputs) if chunk.overwrite or not os.path.exists(o)]


def _solve_chunk(chunk: Chunk, res: dict) -> None:
    """Skip, read, solve and write one chunk, filling ``res`` (counts, reasons, timings)."""
    todo = _chunk_todo(chunk)
    res["skipped"] = len(chunk.poses) - len(todo)
    if not todo:
        return
    try:
        corr, dt, res["load_s"], res["factor_s"] = _solver_for(chunk)
    except _INPUT_ERRORS as exc:
        _fail(res, len(todo), exc)
        return
    res["factorizations"] = {chunk.solver_key: _FACTORIZATIONS[chunk.solver_key]}
    t0 = time.perf_counter()
    X, kept = _read_chunk(chunk, todo, corr, res)
    t1 = time.perf_counter()
    res["read_s"] = t1 - t0
    if chunk.part is not None and len(kept) < len(todo):
        res["failed"] += len(kept)  # a part holds all its frames or is not written
        return
    if not X:
        return
    try:
        Y = dt.transfer(np.stack(X))
    except _INPUT_ERRORS as exc:
        _fail(res, len(X), exc)
        return
    t2 = time.perf_counter()
    res["solve_s"] = t2 - t1
    _write_chunk(chunk, kept, Y, corr.F_tgt, res)
    res["write_s"] = time.perf_counter() - t2


def _write_chunk(chunk: Chunk, kept: list[int], Y: np.ndarray, F: np.ndarray, res: dict) -> None:
    """Each pose to its own file, or all of them into the chunk's part; each file atomic."""
    from ..io import atomic_write, write_mesh

    if chunk.part is not None:
        try:
            os.makedirs(os.path.dirname(chunk.part), exist_ok=True)
            with atomic_write(chunk.part, "wb") as f:
                np.savez(f, points=Y, key=np.array(_part_key(*_chunk_source(chunk))))
            res["written"] += len(kept)
        except _INPUT_ERRORS as exc:
            _fail(res, len(kept), _write_error(chunk.part, exc))
        return
    for i, Yi in zip(kept, Y):
        o = chunk.outputs[i]
        try:
            os.makedirs(os.path.dirname(o), exist_ok=True)
            write_mesh(o, Yi, F, normals=chunk.normals)
            res["written"] += 1
        except _INPUT_ERRORS as exc:
            _fail(res, 1, _write_error(o, exc))


def _write_error(path, exc: BaseException) -> str:
    """One line for a failed write: the writers' own "cannot write …" messages as they are, others
    prefixed with the path."""
    text = " ".join(str(exc).split())
    return text if text.startswith("cannot write") else f"cannot write {path}: {text}"


def _new_result(chunk: Chunk) -> dict:
    return {
        "job": chunk.job,
        "worker": _worker_name(),
        "n_poses": len(chunk.poses),
        "written": 0,
        "skipped": 0,
        "failed": 0,
        "errors": [],
        "factorizations": {},
        **dict.fromkeys(TIMINGS, 0.0),
    }


def run_chunk(chunk: Chunk) -> dict:
    """The task: one chunk of one job, on whichever process runs it. Never raises for bad input.

    Returns a plain dict: ``job``, ``worker`` (host:pid), ``n_poses``, ``written``, ``skipped``,
    ``failed``, ``errors`` (reasons), ``factorizations`` (solver key → how often this process has
    factored it so far) and the timings ``load_s``, ``factor_s``, ``read_s``, ``solve_s``,
    ``write_s``.
    """
    res = _new_result(chunk)
    try:
        _solve_chunk(chunk, res)
    except Exception as exc:  # a bug, not bad input: this chunk fails, the batch goes on
        left = res["n_poses"] - res["written"] - res["skipped"] - res["failed"]
        _fail(res, left, f"internal error ({type(exc).__name__}: {' '.join(str(exc).split())})")
    return res
