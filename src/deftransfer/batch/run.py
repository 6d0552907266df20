"""Running a batch: the chunks on a Dask cluster or serially (:func:`run_batch`), the results per job,
sequence outputs joined from their parts, the summary."""

from __future__ import annotations

import os
import shutil
import time
import zipfile
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..workflows.common import Log, quiet, sequence_meta
from .cluster import _run_on_dask, check_scheduler_address, choose_workers, default_workers
from .jobs import SUMMARY_NAME, BatchJob, read_jobs
from .plan import (
    _existing_parts,
    _job_part_key,
    _part_path,
    _parts_dir,
    _remove_stale_temporaries,
    _remove_unusable_parts,
    _tile,
    plan_chunks,
)
from .work import _INPUT_ERRORS, _MAX_ERRORS, TIMINGS, _checked_correspondence, run_chunk


@dataclass(frozen=True)
class JobResult:
    """What became of one job.

    Attributes
    ----------
    output, correspondence : str
    n_poses : int
        Poses the job names.
    written, skipped, failed : int
        Outputs written by this run, found complete already, not written because of an error.
        ``written + skipped + failed == n_poses`` once the job has run to its end.
        For a sequence output, ``written`` is every pose of the file this run wrote and
        ``skipped`` all of them or none.
    errors : tuple of str
        The first reasons of failure.
    timings : dict
        Worker seconds summed over the job's chunks: ``load_s`` (correspondence), ``factor_s``
        (assembly and factorization, where a worker built the solver for this job's chunk),
        ``read_s``, ``solve_s``, ``write_s``; and ``assemble_s``, this process's seconds joining a
        sequence output's parts into its file.
    reused : int
        Poses of a sequence output taken from the parts an earlier, unfinished run left.
    in_parts : int
        Poses of a sequence output solved into parts but not yet in its file (the run was
        interrupted or another pose failed); the next run reuses them.
    """

    output: str
    correspondence: str
    n_poses: int
    written: int
    skipped: int
    failed: int
    errors: tuple[str, ...]
    timings: dict
    reused: int = 0
    in_parts: int = 0

    @property
    def status(self) -> str:
        """``"ok"``, ``"failed"`` (some poses failed) or ``"incomplete"`` (interrupted before its end)."""
        if self.failed:
            return "failed"
        return "ok" if self.written + self.skipped == self.n_poses else "incomplete"


@dataclass(frozen=True)
class BatchResult:
    """What a batch did (:func:`run_batch`); :meth:`to_json` is what ``batch-summary.json`` holds.

    Attributes
    ----------
    jobs : tuple of JobResult
        In the jobs file's order.
    workers : int
        Worker processes (0: serial, in this process).
    scheduler : str or None
        The address of an existing Dask scheduler, if one was used.
    wall_s, cluster_start_s, run_s : float
        The whole run; the part spent starting or connecting to the cluster; the part from the
        first task started to the last result (the throughput is poses written ÷ ``run_s``).
    factorizations : dict
        Worker (host:pid) → solver key → how often that worker factored it.
    interrupted : bool
        The run was stopped (Ctrl-C, SIGTERM) before every chunk had run.
    stale_removed : int
        Temporary files of an earlier, killed run that were deleted.
    """

    jobs: tuple[JobResult, ...]
    workers: int
    scheduler: str | None
    wall_s: float
    cluster_start_s: float
    run_s: float = 0.0
    factorizations: dict = field(default_factory=dict)
    interrupted: bool = False
    stale_removed: int = 0

    @property
    def ok(self) -> bool:
        """Every job complete, no pose failed."""
        return not self.interrupted and all(j.status == "ok" for j in self.jobs)

    def totals(self) -> dict:
        return {k: sum(getattr(j, k) for j in self.jobs) for k in ("n_poses", "written", "skipped", "failed")}

    def to_json(self) -> dict:
        jobs = [{**asdict(j), "errors": list(j.errors), "status": j.status} for j in self.jobs]
        return {
            "ok": self.ok,
            "interrupted": self.interrupted,
            "workers": self.workers,
            "scheduler": self.scheduler,
            "wall_s": self.wall_s,
            "cluster_start_s": self.cluster_start_s,
            "run_s": self.run_s,
            "stale_temporaries_removed": self.stale_removed,
            "totals": self.totals(),
            "n_failed_jobs": sum(j.status == "failed" for j in self.jobs),
            "factorizations": self.factorizations,
            "jobs": jobs,
        }


class _Tally:
    """Chunk results folded into per-job counts as they arrive.

    A sequence output's solved poses wait in ``pending`` (they are in parts) until the file is
    written (:meth:`assembled`); then they, and the parts reused from an earlier run, are written.
    """

    def __init__(self, jobs: Sequence[BatchJob], skipped: Sequence[int], planned: Sequence[int]):
        self.jobs = list(jobs)
        self.counts = [{"written": 0, "skipped": s, "failed": 0} for s in skipped]
        self.timings = [dict.fromkeys(TIMINGS, 0.0) for _ in jobs]
        self.errors: list[list[str]] = [[] for _ in jobs]
        self.factorizations: dict[str, dict[str, int]] = {}
        self.pending = [0] * len(self.jobs)
        self.reused = [len(j.poses) - s - p for j, s, p in zip(jobs, skipped, planned)]
        self.n_done = sum(s == len(j.poses) for j, s in zip(jobs, skipped))

    def add(self, res: dict) -> bool:
        """Fold one chunk's result in; True if it completes the parts of a sequence output."""
        j = res["job"]
        c, n = self.counts[j], len(self.jobs[j].poses)
        if self.jobs[j].file is None:
            # a chunk's own "skipped" are outputs that appeared after planning; the plan counted the rest
            for k in ("written", "skipped", "failed"):
                c[k] += res[k]
            self.n_done += sum(c.values()) == n
        else:
            self.pending[j] += res["written"] + res["skipped"]
            c["failed"] += res["failed"]
            self.n_done += c["failed"] > 0 and self.pending[j] + self.reused[j] + c["failed"] == n
        for k in TIMINGS:
            self.timings[j][k] += res[k]
        self.errors[j].extend(res["errors"][: _MAX_ERRORS - len(self.errors[j])])
        mine = self.factorizations.setdefault(res["worker"], {})
        for key, n_fact in res["factorizations"].items():
            mine[key] = max(n_fact, mine.get(key, 0))
        return self.ready(j)

    def ready(self, j: int) -> bool:
        """A sequence output whose every pose is in a part and whose file is not written yet."""
        c, n = self.counts[j], len(self.jobs[j].poses)
        unwritten = c["written"] == 0 and c["skipped"] == 0
        return (
            self.jobs[j].file is not None
            and unwritten
            and not c["failed"]
            and self.pending[j] + self.reused[j] == n
        )

    def assembled(self, j: int, seconds: float) -> None:
        self.counts[j]["written"] = self.pending[j] + self.reused[j]
        self.pending[j] = 0
        self.timings[j]["assemble_s"] += seconds
        self.n_done += 1

    def assembly_failed(self, j: int, reason: str) -> None:
        self.counts[j]["failed"] = len(self.jobs[j].poses)
        self.errors[j].insert(0, reason)
        del self.errors[j][_MAX_ERRORS:]
        self.n_done += 1

    def recount_from_disk(self) -> None:
        """After an interruption: ``written`` from the outputs on disk (tasks in flight when the run was
        stopped may have written outputs whose results never came back), a sequence output's
        ``pending`` from its parts."""
        for j, (job, c) in enumerate(zip(self.jobs, self.counts)):
            if job.file is None:
                c["written"] = max(c["written"], sum(os.path.exists(o) for o in job.outputs) - c["skipped"])
            elif not (c["written"] or c["skipped"]):
                kept, _ = _tile(len(job.poses), 1, _existing_parts(job.file))
                self.pending[j] = max(self.pending[j], sum(e - s for s, e in kept) - self.reused[j])

    def jobs_done(self) -> int:
        """Jobs with every pose written, skipped or failed."""
        return self.n_done

    def result(self, **kw) -> BatchResult:
        jobs = []
        for j, (job, c, e, t) in enumerate(zip(self.jobs, self.counts, self.errors, self.timings)):
            waiting = 0 if c["written"] or c["skipped"] else self.pending[j] + self.reused[j]
            jobs.append(
                JobResult(
                    job.output,
                    job.correspondence,
                    len(job.poses),
                    **c,
                    errors=tuple(e),
                    timings=t,
                    reused=self.reused[j] if job.file is not None and c["written"] else 0,
                    in_parts=waiting,
                )
            )
        return BatchResult(jobs=tuple(jobs), factorizations=self.factorizations, **kw)


def _assemble(job: BatchJob) -> float:
    """Join a sequence output's parts into its file (atomically, with ``deftransfer transfer``'s
    provenance), then remove them; returns the seconds it took."""
    from ..io.sequences import write_sequence

    t0 = time.perf_counter()
    file, n = job.file, len(job.poses)
    kept, missing = _tile(n, n, _existing_parts(file))
    if missing:
        raise InputError(f"cannot write {file}: frames {missing[0][0]} to {missing[0][1] - 1} are in no part")
    corr = _checked_correspondence(job.correspondence, job.sha256)
    blocks = []
    for s, e in kept:
        part = _part_path(file, s, e)
        with np.load(part, allow_pickle=False) as z:
            Y = z["points"] if "points" in z.files and "key" in z.files else None
            key = str(z["key"]) if Y is not None else None
        shape_ok = Y is not None and Y.shape == (e - s, *corr.V_tgt.shape) and Y.dtype == np.float64
        if not shape_ok or key != _job_part_key(job, s, e):
            raise InputError(f"cannot write {file}: the part {part} is not this job's frames {s} to {e - 1}")
        blocks.append(Y)
    meta = sequence_meta(corr, list(dict.fromkeys(job.poses)), job.options)
    os.makedirs(os.path.dirname(file), exist_ok=True)
    write_sequence(
        file,
        np.concatenate(blocks),
        corr.F_tgt,
        list(job.names),
        fps=job.fps,
        start_frame=1.0,
        V_rest=corr.V_tgt,
        meta=meta,
    )
    shutil.rmtree(_parts_dir(file), ignore_errors=True)
    return time.perf_counter() - t0


def _assemble_job(tally: _Tally, j: int, say: Log) -> None:
    job = tally.jobs[j]
    try:
        tally.assembled(j, _assemble(job))
    except (*_INPUT_ERRORS, ValueError, zipfile.BadZipFile) as exc:
        reason = " ".join(str(exc).split()) or type(exc).__name__
        tally.assembly_failed(j, reason)
        say(f"job {j + 1} ({job.output!r}) failed: {reason}")


def run_batch(
    jobs_file: str | os.PathLike,
    out_dir: str | os.PathLike,
    *,
    workers: int | None = None,
    scheduler: str | None = None,
    chunk_size: int = 64,
    overwrite: bool = False,
    log: Log | None = None,
    progress: Callable[[int, int, int, int], None] | None = None,
) -> BatchResult:
    """``deftransfer batch``: every job of a jobs file, on worker processes, resumable.

    Parameters
    ----------
    jobs_file : path
        See :func:`read_jobs`.
    out_dir : path
        Output folder (created if missing); job ``output`` folders go below it, and the summary
        :data:`SUMMARY_NAME` into it.
    workers : int, optional
        Worker processes of a local Dask cluster (one thread each); 0 runs the chunks one after the
        other in this process, without Dask; by default :func:`choose_workers` decides (serially
        unless a cluster of :func:`default_workers` pays off).
    scheduler : str, optional
        Address of a running Dask scheduler (``tcp://host:8786``) to run on instead. Its workers
        must have deftransfer installed and see the files under the same paths.
    chunk_size : int
        Poses per task.
    overwrite : bool
        Replace outputs that exist; by default they are skipped.
    log : callable, optional
        Receives lines: the plan, each job that fails (with its reason), the end.
    progress : callable, optional
        ``progress(poses_done, poses_total, jobs_done, jobs_total)`` after each chunk, counting the
        poses of this run's plan and the jobs that have run to their end.

    Returns
    -------
    BatchResult
        Also written, as JSON, to ``out_dir/batch-summary.json`` (atomically), after an
        interruption too.

    Raises
    ------
    InputError
        A bad jobs file or output folder, or bad options; nothing is run then.
    """
    from ..io import check_output_path

    say = log or quiet
    t0 = time.perf_counter()
    if workers is not None and workers < 0:
        raise InputError(f"workers should be 0 (serial) or more, got {workers}")
    if scheduler is not None:
        check_scheduler_address(scheduler)
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise InputError(f"output folder {out} exists and is not a folder")
    if chunk_size < 1:
        raise InputError(f"chunk size should be at least 1, got {chunk_size}")
    jobs = read_jobs(jobs_file, out)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InputError(f"cannot create output folder {out}: {exc.strerror or exc}") from None
    summary = out / SUMMARY_NAME
    check_output_path(summary, inputs=(jobs_file,), kind="json")
    stale = _remove_stale_temporaries(jobs)
    _remove_unusable_parts(jobs, overwrite)
    chunks, skipped = plan_chunks(jobs, chunk_size, overwrite)
    n_workers = workers
    if workers is None and scheduler is None:
        n_workers, why = choose_workers(chunks, default_workers())
        say(why)
    return _execute(jobs, chunks, skipped, summary, n_workers, scheduler, stale, overwrite, t0, say, progress)


def _planned(chunks) -> Counter:
    """Poses planned per job."""
    planned = Counter()
    for c in chunks:
        planned[c.job] += len(c.poses)
    return planned


def _execute(
    jobs, chunks, skipped, summary, n_workers, scheduler, stale, overwrite, t0, say, progress
) -> BatchResult:
    """Run the planned chunks, fold their results, write the summary (also when interrupted)."""
    from ..io import write_json

    planned = _planned(chunks)
    tally = _Tally(jobs, skipped, [planned[j.index] for j in jobs])
    total = sum(len(c.poses) for c in chunks)
    where = f"on {scheduler}" if scheduler else (f"on {n_workers} local workers" if n_workers else "serially")
    say(
        f"{len(jobs)} jobs, {sum(len(j.poses) for j in jobs)} poses: {sum(skipped)} done already, "
        f"{total} to do in {len(chunks)} chunks {where}"
        + (f"; removed {stale} temporary files of an interrupted run" if stale else "")
    )
    done = [0]
    failed_jobs: set[int] = set()

    def on_result(res: dict) -> None:
        if tally.add(res):
            _assemble_job(tally, res["job"], say)
        done[0] += res["n_poses"]
        if res["failed"] and res["job"] not in failed_jobs:
            failed_jobs.add(res["job"])
            say(f"job {res['job'] + 1} ({jobs[res['job']].output!r}) failed: {res['errors'][0]}")
        if progress is not None:
            progress(done[0], total, tally.jobs_done(), len(jobs))

    start_s, run_s, interrupted = 0.0, 0.0, True
    try:
        for j in range(len(jobs)):  # sequence outputs whose every pose is in a part already
            if tally.ready(j):
                _assemble_job(tally, j, say)
        if n_workers == 0 and scheduler is None:
            t1 = time.perf_counter()
            for c in chunks:
                on_result(run_chunk(c))
            run_s = time.perf_counter() - t1
        elif chunks:
            start_s, run_s = _run_on_dask(chunks, on_result, n_workers, scheduler)
        interrupted = False
    finally:
        if interrupted and not overwrite:
            tally.recount_from_disk()
        result = tally.result(
            workers=n_workers if scheduler is None else 0,
            scheduler=scheduler,
            wall_s=time.perf_counter() - t0,
            cluster_start_s=start_s,
            run_s=run_s,
            interrupted=interrupted,
            stale_removed=stale,
        )
        write_json(summary, result.to_json())
    t = result.totals()
    n_failed = sum(j.status == "failed" for j in result.jobs)
    failed = (
        f"{t['failed']} failed in {n_failed} of {len(jobs)} jobs"
        if n_failed
        else f"none failed ({len(jobs)} jobs)"
    )
    say(f"wrote {t['written']} poses, skipped {t['skipped']}, {failed}; summary {summary}")
    return result
