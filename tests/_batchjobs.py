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
