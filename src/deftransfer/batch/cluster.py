"""Where a batch runs: the choice between serial work and a local cluster (:func:`choose_workers`),
the connection to a scheduler (checked and bounded), the local cluster and its workers, the
chunks submitted and their results collected."""

from __future__ import annotations

import os
import signal
import threading
import time

from ..errors import InputError, missing_extra
from .plan import Chunk
from .work import _fail, _new_result, run_chunk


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
