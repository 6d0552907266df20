"""Running a batch: the chunks on a Dask cluster or serially (:func:`run_batch`), the results per job,
sequence outputs joined from their parts, the summary."""

from __future__ import annotations

import os
import shutil
import signal
import threading
import time
import zipfile
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from ..errors import InputError, missing_extra
from ..workflows.common import Log, quiet, sequence_meta
from .jobs import SUMMARY_NAME, BatchJob, read_jobs
from .plan import (
    Chunk,
    _existing_parts,
    _job_part_key,
    _part_path,
    _parts_dir,
    _remove_stale_temporaries,
    _remove_unusable_parts,
    _tile,
    plan_chunks,
)
from .work import _INPUT_ERRORS, _MAX_ERRORS, TIMINGS, _checked_correspondence, _fail, _new_result, run_chunk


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


def default_workers() -> int:
    """Worker processes for a local cluster: the cores this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


#: The cost model of :func:`choose_workers`: seconds to start a local cluster of worker processes
#: (spawning them and importing the toolkit in each), to load and factor one solver, and per byte
#: of pose input read, solved and written (the horse → camel: 61 poses of 1.4 MB, 3 solvers, about
#: 3.8 s serially; the same on two local workers 7.1 s).
CLUSTER_START_S = 3.0
SOLVER_S = 0.3
POSE_BYTE_S = 3e-8


def choose_workers(chunks, cpus: int) -> tuple[int, str]:
    """Local workers for a batch (0: serially) and why: a local cluster only where the model says it
    pays off, ``CLUSTER_START_S + work / cpus + SOLVER_S × solvers`` (every worker factors its own)
    below three quarters of the serial ``work = SOLVER_S × solvers + POSE_BYTE_S × bytes``, and only
    where dask is installed."""
    solvers = len({c.solver_key for c in chunks})
    total = 0
    for path in {p for c in chunks for p in c.poses}:  # a sequence file once, for all its frames
        try:
            total += os.path.getsize(path)
        except OSError:
            pass
    serial = SOLVER_S * solvers + POSE_BYTE_S * total
    cluster = CLUSTER_START_S + serial / max(cpus, 1) + SOLVER_S * solvers
    if cpus <= 1 or cluster >= 0.75 * serial:
        return 0, (
            f"running serially: a local cluster would not pay off here (about {CLUSTER_START_S:.0f} s to start "
            f"against about {serial:.1f} s of work; --workers N runs one anyway)"
        )
    try:
        import dask.distributed  # noqa: F401
    except ImportError:
        return (
            0,
            "running serially: dask is not installed (pip install 'deftransfer[batch]' for worker processes)",
        )
    return cpus, f"running on a local cluster of {cpus} workers (about {serial:.0f} s of work serially)"


#: Seconds a scheduler has to answer, connection and handshake together.
CONNECT_TIMEOUT_S = 30.0


def check_scheduler_address(address: str) -> None:
    """A Dask scheduler address as ``scheme://host:port`` with a scheme Dask knows and, for the
    network schemes, a port 1..65535; InputError naming what is wrong."""
    import re

    m = re.fullmatch(r"(?:([a-z][a-z0-9+.-]*)://)?([^/]*)", address.strip())
    if not m or not m.group(2):
        raise InputError(f"--scheduler {address!r}: expected an address such as tcp://host:8786")
    scheme = m.group(1) or "tcp"
    try:
        from distributed.comm.registry import backends
    except ImportError:
        exc = missing_extra("dask.distributed", "batch on a scheduler")
        raise type(exc)(f"{exc} (or run serially with --workers 0)") from None

    if scheme not in backends:
        raise InputError(
            f"--scheduler {address!r}: unknown scheme {scheme!r} (Dask knows {', '.join(sorted(backends))})"
        )
    if scheme in ("tcp", "tls", "ws", "wss"):
        host, _, port = m.group(2).rpartition(":")
        if not host or not port.isdigit() or not 0 < int(port) < 65536:
            raise InputError(
                f"--scheduler {address!r}: expected host:port with a port 1..65535, got {m.group(2)!r}"
            )


def _connect(Client, scheduler: str):
    """A client of the scheduler, or one line saying why not: a bad address, no answer within
    :data:`CONNECT_TIMEOUT_S` (a peer that accepts and never speaks Dask), or anything the peer
    sends that is not Dask's protocol."""
    check_scheduler_address(scheduler)
    box: dict = {}

    def connect():
        try:
            box["client"] = Client(scheduler, timeout=CONNECT_TIMEOUT_S)
        except BaseException as exc:  # relayed below as one line, whatever the peer did
            box["error"] = exc

    t = threading.Thread(target=connect, name="deftransfer-connect", daemon=True)
    t.start()
    t.join(CONNECT_TIMEOUT_S + 5.0)
    if t.is_alive():
        raise InputError(
            f"the Dask scheduler {scheduler} did not answer within {CONNECT_TIMEOUT_S:.0f} s (is it a Dask scheduler?)"
        )
    if "error" in box:
        exc = box["error"]
        why = " ".join(str(exc).split()) or type(exc).__name__
        raise InputError(f"cannot connect to the Dask scheduler {scheduler}: {why}") from None
    return box["client"]


def _dask_client(workers: int, scheduler: str | None):
    """A ``dask.distributed.Client``: to ``scheduler``, or to a new local cluster of processes."""
    try:
        import logging

        from dask.distributed import Client, LocalCluster
    except ImportError:
        exc = missing_extra("dask.distributed", "batch with workers")
        raise type(exc)(f"{exc} (or run serially with --workers 0)") from None
    if scheduler is not None:
        return _connect(Client, scheduler)
    # Ctrl-C reaches every process of the terminal's group; the worker processes ignore it (they
    # inherit the ignored SIGINT) and this process, which gets KeyboardInterrupt, closes the cluster.
    in_main = threading.current_thread() is threading.main_thread()
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN) if in_main else None
    try:
        cluster = LocalCluster(
            n_workers=workers,
            threads_per_worker=1,
            processes=True,
            dashboard_address=None,
            silence_logs=logging.ERROR,
        )
    finally:
        if in_main:
            signal.signal(signal.SIGINT, previous)
    # The embedded scheduler runs in this process: its logs would interleave with the progress
    # lines, and on an interruption it logs the closed connections with tracebacks. Failed tasks are
    # reported through their results, job by job.
    quiet_dask_logs()
    return Client(cluster)


def _pin_to_one_cpu(addresses: list[str], cpus: list[int], dask_worker=None) -> int:
    """Run on each local worker: confine every thread of this process to one CPU; returns it.

    Worker ``i`` (in the order of ``addresses``) gets ``cpus[i % len(cpus)]``; threads started
    later inherit it from the thread that starts them.
    """
    cpu = cpus[addresses.index(dask_worker.address) % len(cpus)]
    for tid in os.listdir("/proc/self/task"):
        try:
            os.sched_setaffinity(int(tid), {cpu})
        except OSError:
            pass
    return cpu


def _pin_local_workers(client) -> None:
    """One CPU per local worker, so that N workers use N cores (where the platform allows it)."""
    if not (hasattr(os, "sched_setaffinity") and os.path.isdir("/proc/self/task")):
        return
    addresses = sorted(client.scheduler_info()["workers"])
    client.run(_pin_to_one_cpu, addresses, sorted(os.sched_getaffinity(0)))


def quiet_dask_logs() -> None:
    """Silence the loggers of Dask's scheduler and its event loop in this process: closing a cluster
    (after an interruption in particular) races the scheduler's last messages, and the "comm closed"
    errors it then logs, with tracebacks, say nothing about the jobs."""
    import logging

    roots = ("distributed", "tornado", "asyncio")  # the scheduler and the event loop it runs on
    names = [n for n in logging.root.manager.loggerDict if n.split(".")[0] in roots]
    for name in [*roots, *names]:
        logging.getLogger(name).setLevel(logging.CRITICAL + 1)  # it logs those at CRITICAL


def _close_client(client, own_cluster: bool) -> None:
    quiet_dask_logs()
    cluster = client.cluster if own_cluster else None
    client.close()
    if cluster is not None:
        cluster.close()


def _run_on_dask(chunks: list[Chunk], on_result, workers: int, scheduler: str | None) -> tuple[float, float]:
    """Every chunk as a task on a Dask cluster; ``on_result(res)`` as each finishes.

    Returns the seconds spent starting (or connecting to) the cluster and the seconds from the first
    task submitted to the last result.
    """
    t0 = time.perf_counter()
    client = _dask_client(workers, scheduler)
    try:
        from dask.distributed import as_completed

        if scheduler is None:
            client.wait_for_workers(workers, timeout=120)
            _pin_local_workers(client)
        t1 = time.perf_counter()
        futures = {client.submit(run_chunk, c, pure=False): c for c in chunks}
        try:
            _collect(futures, as_completed, on_result)
        except BaseException:
            client.cancel(list(futures))  # an existing cluster would otherwise run them on
            raise
        return t1 - t0, time.perf_counter() - t1
    finally:
        _close_client(client, own_cluster=scheduler is None)


def _collect(futures: dict, as_completed, on_result) -> None:
    """Each task's result, as it finishes, to ``on_result``; a task that could not run fails its chunk."""
    for fut in as_completed(futures):
        try:
            res = fut.result()
        except Exception as exc:  # the task itself could not run (a worker died, ...)
            res = _new_result(futures[fut])
            _fail(res, res["n_poses"], f"the task failed on the cluster ({type(exc).__name__}: {exc})")
        on_result(res)
        fut.release()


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


def _execute(
    jobs, chunks, skipped, summary, n_workers, scheduler, stale, overwrite, t0, say, progress
) -> BatchResult:
    """Run the planned chunks, fold their results, write the summary (also when interrupted)."""
    from ..io import write_json

    planned = Counter()
    for c in chunks:
        planned[c.job] += len(c.poses)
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
