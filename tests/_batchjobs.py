"""Helpers of the batch tests: a jobs file, and an empty solver cache in this process."""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

from deftransfer.batch import work as dbw


def write_jobs(path: Path, jobs) -> Path:
    """A JSON jobs file at ``path`` with the list ``jobs``."""
    path.write_text(json.dumps({"jobs": jobs}))
    return path


def clear_worker_cache() -> None:
    """Empty this process's solver cache and factorization counts (the libraries of different tests
    have equal hashes)."""
    dbw._SOLVERS.clear()
    dbw._FACTORIZATIONS.clear()


def wait_for_group_exit(pgid: int, timeout: float = 10.0) -> None:
    """Wait until no process of the group ``pgid`` is left (at most ``timeout`` seconds)."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        try:
            os.killpg(pgid, 0)
        except ProcessLookupError:
            return
        time.sleep(0.05)


def signal_after_progress(
    proc, progress, enough: int, sig: int, *, group: bool = False, timeout: float = 600.0
):
    """Send ``sig`` to the running ``proc`` (to its process group if ``group``) as soon as
    ``progress()`` (outputs or parts on disk, counted) reaches ``enough``: the signal then lands in
    the middle of the run, after evidence that work was done. Fails, without signalling, if the
    process ends first (the run would not be interrupted at all) or shows no such progress within
    ``timeout`` seconds (generous: the machine may be loaded). Returns the count seen."""
    deadline = time.monotonic() + timeout
    while True:
        if proc.poll() is not None:
            raise AssertionError(
                f"the run ended (exit {proc.returncode}) after {progress()} outputs, before the signal: "
                "it must still be running to be interrupted"
            )
        n = progress()
        if n >= enough:
            break
        if time.monotonic() > deadline:
            raise AssertionError(f"only {n} of {enough} outputs after {timeout} s: no signal sent")
        time.sleep(0.005)  # a polling interval
    if group:
        os.killpg(proc.pid, sig)
    else:
        proc.send_signal(sig)
    return n
