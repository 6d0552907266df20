"""Planning a batch: every job's poses still to do cut into chunks (:func:`plan_chunks`), the parts
of sequence outputs found and checked, stale temporary files of dead runs removed."""

from __future__ import annotations

import hashlib
import json
import os
import re
import shutil
import zipfile
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from ..errors import InputError
from ..options import Regions, TransferOptions
from .jobs import BatchJob, parts_folder_name, solver_key


@dataclass(frozen=True, eq=False)
class Chunk:
    """A piece of a job sent to a worker: paths and options only (factors cannot be pickled).

    ``frames[i]`` is pose ``i``'s frame in the sequence file ``poses[i]`` (-1: a mesh file); a chunk
    of a sequence output writes all its poses into the one file ``part`` instead of ``outputs``.
    ``regions_key`` is the region files' key when the batch was planned: a worker refuses files
    that changed since.
    """

    job: int
    correspondence: str
    sha256: str
    options: TransferOptions
    regions: Regions
    regions_key: str
    poses: tuple[str, ...]
    outputs: tuple[str, ...]
    overwrite: bool = False
    normals: bool = True
    frames: tuple[int, ...] = ()
    part: str | None = None
    stamps: tuple[tuple[str, int, int], ...] = ()

    @property
    def solver_key(self) -> str:
        return solver_key(self.sha256, self.options, self.regions_key)


#: A temporary file :func:`deftransfer.io.atomic_write` creates: ``.<name>.<pid>-<n>-<random>.tmp``.
_TEMPORARY = re.compile(r"^\.(?P<name>.+)\.(?P<pid>\d+)-\d+-[^/]*\.tmp$")


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except OSError:
        return True
    return True


#: A part of a sequence output: frames ``start`` (inclusive) to ``stop`` (exclusive), 0-based.
_PART = re.compile(r"^frames-(?P<start>\d+)-(?P<stop>\d+)\.npz$")


def _parts_dir(file: str) -> str:
    """The folder of a sequence output's parts: ``.<name>.parts`` next to it."""
    return parts_folder_name(file)


def _part_path(file: str, start: int, stop: int) -> str:
    return os.path.join(_parts_dir(file), f"frames-{start:06d}-{stop:06d}.npz")


def _existing_parts(file: str) -> dict[int, list[int]]:
    """The complete parts of a sequence output on disk: first frame → the stops of the parts there."""
    try:
        entries = os.listdir(_parts_dir(file))
    except OSError:
        return {}
    parts: dict[int, list[int]] = {}
    for e in entries:
        m = _PART.match(e)
        if m:
            parts.setdefault(int(m.group("start")), []).append(int(m.group("stop")))
    return parts


def _tile(n: int, chunk_size: int, parts: dict[int, list[int]]) -> tuple[list, list]:
    """Frames 0..n-1 as parts that exist (from frame 0 on, the longest at each start) and ranges of at
    most ``chunk_size`` frames still to solve, ending where a usable part begins."""
    kept, todo, s = [], [], 0
    while s < n:
        ends = [e for e in parts.get(s, ()) if s < e <= n]
        if ends:
            kept.append((s, max(ends)))
            s = max(ends)
            continue
        e = min([s + chunk_size, n, *(t for t in parts if t > s)])
        todo.append((s, e))
        s = e
    return kept, todo


def _remove_stale_temporaries(jobs: Sequence[BatchJob]) -> int:
    """Delete the temporary files a killed writer left next to planned outputs; return how many.

    Only files named like :func:`~deftransfer.io.atomic_write`'s temporaries of a planned output
    (or of a part of a sequence output), whose writing process no longer runs on this machine, are
    removed.
    """
    places = []
    for job in jobs:
        if job.file is not None:
            places += [
                (os.path.dirname(job.file), {os.path.basename(job.file)}),
                (_parts_dir(job.file), None),
            ]
        elif job.outputs:
            places.append((os.path.dirname(job.outputs[0]), {os.path.basename(o) for o in job.outputs}))
    removed = 0
    for folder, names in places:
        try:
            entries = os.listdir(folder)
        except OSError:
            continue
        for e in entries:
            m = _TEMPORARY.match(e)
            mine = m and (m.group("name") in names if names is not None else _PART.match(m.group("name")))
            if mine and not _pid_alive(int(m.group("pid"))):
                try:
                    os.unlink(os.path.join(folder, e))
                    removed += 1
                except OSError:
                    pass
    return removed


def _part_key(solver_key: str, poses: Sequence[str], frames: Sequence[int], stamps: Sequence) -> str:
    """What a part was solved from (solver, poses, frames, the sequences' size and time), hashed:
    a part is reused only by a run that would solve the very same."""
    used = set(poses)
    text = json.dumps([solver_key, list(poses), list(frames), [list(st) for st in stamps if st[0] in used]])
    return hashlib.sha256(text.encode()).hexdigest()


def _job_part_key(job: BatchJob, start: int, stop: int) -> str:
    frames = job.frames or (-1,) * len(job.poses)
    return _part_key(job.solver_key, job.poses[start:stop], frames[start:stop], job.stamps)


def _part_key_on_disk(part: str) -> str | None:
    try:
        with np.load(part, allow_pickle=False) as z:
            return str(z["key"]) if "key" in z.files else None
    except (OSError, ValueError, EOFError, zipfile.BadZipFile):
        return None


def _remove_unusable_parts(jobs: Sequence[BatchJob], overwrite: bool) -> None:
    """Parts no run will use: all of a sequence output that is complete (an interrupted run joined
    them but did not remove them) or is to be overwritten, and those solved from other inputs."""
    for job in jobs:
        if job.file is None:
            continue
        if overwrite or os.path.exists(job.file):
            shutil.rmtree(_parts_dir(job.file), ignore_errors=True)
            continue
        for start, stops in _existing_parts(job.file).items():
            for stop in stops:
                part = _part_path(job.file, start, stop)
                if stop > len(job.poses) or _part_key_on_disk(part) != _job_part_key(job, start, stop):
                    try:
                        os.unlink(part)
                    except OSError:
                        pass


def plan_chunks(
    jobs: Sequence[BatchJob], chunk_size: int = 64, overwrite: bool = False
) -> tuple[list[Chunk], list[int]]:
    """Cut every job's poses still to do into chunks; count the outputs that exist already.

    Parameters
    ----------
    jobs : list of BatchJob
    chunk_size : int
        Poses per chunk (one read, one back-substitution, one task).
    overwrite : bool
        Plan every pose, also those whose output exists.

    Returns
    -------
    chunks : list
        Grouped by solver (correspondence and options), then in job order, so that a worker tends
        to finish with one factor before it needs the next.
    skipped : list of int
        Per job, the outputs that exist already (0 with ``overwrite``); a sequence output counts all
        its poses once the file exists. Poses in the parts of an unfinished sequence output are in
        neither (they are reused, not planned again).
    """
    if chunk_size < 1:
        raise InputError(f"chunk size should be at least 1, got {chunk_size}")
    order = {k: n for n, k in enumerate(dict.fromkeys(j.solver_key for j in jobs))}
    chunks, skipped = [], []
    for job in sorted(jobs, key=lambda j: (order[j.solver_key], j.index)):
        chunks += [_chunk(job, part, overwrite) for part in _job_parts(job, chunk_size, overwrite)]
    for job in jobs:
        if job.file is not None:
            skipped.append(len(job.poses) if not overwrite and os.path.exists(job.file) else 0)
        else:
            skipped.append(0 if overwrite else sum(os.path.exists(o) for o in job.outputs))
    return chunks, skipped


def _job_parts(job: BatchJob, chunk_size: int, overwrite: bool) -> list[tuple[list[int], str | None]]:
    """A job's chunks as (pose indices, part file or None)."""
    if job.file is None:
        todo = [i for i, o in enumerate(job.outputs) if overwrite or not os.path.exists(o)]
        return [(todo[s : s + chunk_size], None) for s in range(0, len(todo), chunk_size)]
    if not overwrite and os.path.exists(job.file):
        return []
    _, todo = _tile(len(job.poses), chunk_size, {} if overwrite else _existing_parts(job.file))
    return [(list(range(s, e)), _part_path(job.file, s, e)) for s, e in todo]


def _chunk(job: BatchJob, part: tuple[list[int], str | None], overwrite: bool) -> Chunk:
    idx, file = part
    frames = job.frames or (-1,) * len(job.poses)
    used = {job.poses[i] for i in idx}
    return Chunk(
        job.index,
        job.correspondence,
        job.sha256,
        job.options,
        job.regions,
        job.regions_key,
        tuple(job.poses[i] for i in idx),
        () if file is not None else tuple(job.outputs[i] for i in idx),
        overwrite,
        normals=job.output_options.normals,
        frames=tuple(frames[i] for i in idx),
        part=file,
        stamps=tuple(st for st in job.stamps if st[0] in used),
    )
