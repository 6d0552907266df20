"""The workflow layer for many jobs: a library of clips onto several characters, locally or on Dask.

``deftransfer batch JOBS -o OUTDIR`` (:func:`run_batch`) reads a jobs file (:func:`read_jobs`), each
job a correspondence file, poses (mesh files and one-file sequences, every frame a pose) and an
output (a sub-folder, or one sequence file), checks all of it before any work,
cuts every job's poses into chunks and solves the chunks on a pool of worker processes
(:mod:`dask.distributed`: an embedded ``LocalCluster`` or an existing scheduler) or, with
``workers=0``, one after the other in this process, through the same function
(:func:`_run_chunk`).

A chunk carries paths, never arrays or factors: a worker loads the correspondence, checks that the
file is the one the batch was planned with (SHA-256 of its bytes), assembles and factors the
transfer once and keeps it (a per-process cache keyed by that hash and the transfer options), then
reads, solves and writes its poses. Outputs are written atomically by the workers, each as
``OUTDIR/<output>/<pose stem>.<format>``, the name ``deftransfer transfer`` gives it; outputs that
exist are skipped, so an interrupted batch is resumed by running it again. A job whose input turns
out to be bad (a pose that does not parse, a correspondence that does not load) fails alone; the
others run to the end, and ``OUTDIR/batch-summary.json`` lists every job with its counts and
timings.

A task reads only its own frames of a sequence: the byte range of its frames in an ``.npz``
archive's ``points`` member (a zip member cannot be memory-mapped, but an uncompressed one can be
read from an offset), the chunk's time samples of a USD mesh. A job whose output is one sequence
file (``.npz``, ``.usd``, ``.usda``, ``.usdc``) is solved in chunks like any other; each task writes
its frames into a part (``.<name>.parts/frames-<start>-<stop>.npz`` next to the output, atomically)
and this process, the one writer, joins the parts into the file once all are there (atomically,
with the provenance ``deftransfer transfer`` writes) and removes them. Parts left by an interrupted
run are reused by the next.
"""

from __future__ import annotations

import hashlib
import itertools
import json
import os
import re
import shutil
import signal
import socket
import threading
import time
import zipfile
from collections import Counter, OrderedDict
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np

from ._checks import check_coordinate_range
from .errors import DeftransferError, InputError, MissingDependencyError
from .io import MESH_EXTENSIONS
from .io.npzseq import check_names
from .io.poses import check_same_mesh
from .io.sequences import (
    SEQUENCE_EXTENSIONS,
    is_sequence_file,
    read_sequence_frames,
    read_sequence_header,
)
from .linalg import BACKENDS
from .pipeline import _plan_outputs, _quiet, _read_checked_poses, _sequence_meta, _transfer_solver
from .transfer import FORMULATIONS, WEIGHTINGS

__all__ = [
    "JOB_KEYS",
    "MAX_JOBS_BYTES",
    "SUMMARY_NAME",
    "BatchJob",
    "JobResult",
    "BatchResult",
    "read_jobs",
    "plan_chunks",
    "run_batch",
]

#: The keys a job may have (the first three are required).
JOB_KEYS = ("correspondence", "poses", "output", "formulation", "weighting", "backend", "format")
#: Largest jobs file read (bytes).
MAX_JOBS_BYTES = 16 * 2**20
#: The summary written into the output folder.
SUMMARY_NAME = "batch-summary.json"
#: Solvers one worker process keeps (least recently used dropped first).
MAX_CACHED_SOLVERS = 8
_FORMATS = ("obj", "ply", "off")
_MAX_ERRORS = 5  # reasons kept per job in the summary

Log = Callable[[str], None]


@dataclass(frozen=True)
class BatchJob:
    """One job of a jobs file, checked: what to read, how to solve, where to write.

    Attributes
    ----------
    index : int
        0-based position in the jobs file.
    output : str
        The output sub-folder or sequence file, normalized, relative to the output folder.
    correspondence : str
        The correspondence file (resolved against the jobs file's folder).
    sha256 : str
        SHA-256 of the correspondence file's bytes when the batch was planned.
    poses, outputs : tuple of str
        Per pose, the file it is read from (globs expanded, in order; a sequence file once per
        frame) and, for a folder output, the file it is written to (empty for a sequence output).
    formulation, weighting, backend, ext : str
        Transfer options (see :class:`~deftransfer.transfer.DeformationTransfer`) and output format.
    frames : tuple of int
        Per pose, its frame in the sequence file ``poses[i]``, or -1 for a mesh file.
    names : tuple of str
        Per pose, its name: the mesh file's stem or the sequence's frame name.
    file : str or None
        The one sequence file a sequence output writes (None for a folder output).
    fps : float
        Frame rate of a sequence output: the first input sequence's, else 24.
    stamps : tuple of (str, int, int)
        (path, size, modification time in ns) of every input sequence when the batch was planned.
    """

    index: int
    output: str
    correspondence: str
    sha256: str
    poses: tuple[str, ...]
    outputs: tuple[str, ...]
    formulation: str = "gradient"
    weighting: str = "uniform"
    backend: str | None = None
    ext: str = "obj"
    frames: tuple[int, ...] = ()
    names: tuple[str, ...] = ()
    file: str | None = None
    fps: float = 24.0
    stamps: tuple[tuple[str, int, int], ...] = ()

    @property
    def solver_key(self) -> str:
        """What identifies one factored solver: the correspondence's hash and the transfer options."""
        return f"{self.sha256}:{self.formulation}:{self.weighting}:{self.backend or 'default'}"


@dataclass(frozen=True)
class _Chunk:
    """A piece of a job sent to a worker: paths and options only (factors cannot be pickled).

    ``frames[i]`` is pose ``i``'s frame in the sequence file ``poses[i]`` (-1: a mesh file); a chunk
    of a sequence output writes all its poses into the one file ``part`` instead of ``outputs``.
    """

    job: int
    correspondence: str
    sha256: str
    formulation: str
    weighting: str
    backend: str | None
    poses: tuple[str, ...]
    outputs: tuple[str, ...]
    overwrite: bool = False
    frames: tuple[int, ...] = ()
    part: str | None = None
    stamps: tuple[tuple[str, int, int], ...] = ()

    @property
    def solver_key(self) -> str:
        return f"{self.sha256}:{self.formulation}:{self.weighting}:{self.backend or 'default'}"


# ----------------------------------------------------------------------------------------------------
# the jobs file
# ----------------------------------------------------------------------------------------------------


def _file_sha256(path: str | os.PathLike) -> str:
    """SHA-256 of a file's bytes (hex)."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _load_document(path: Path) -> Any:
    """The parsed jobs file (YAML by ``yaml.safe_load``, or JSON), size-bounded."""
    shown = os.fspath(path)
    if not path.is_file():
        raise InputError(
            f"cannot read jobs file {shown}: " + ("it is a folder" if path.is_dir() else "no such file")
        )
    size = path.stat().st_size
    if size > MAX_JOBS_BYTES:
        raise InputError(f"jobs file {shown} is {size} bytes; the limit is {MAX_JOBS_BYTES}")
    ext = path.suffix.lower()
    if ext not in (".yaml", ".yml", ".json"):
        raise InputError(
            f"jobs file {shown} should end in .yaml, .yml or .json, got {ext or 'no extension'!r}"
        )
    try:
        text = path.read_bytes().decode("utf-8")
    except UnicodeDecodeError as exc:
        raise InputError(f"jobs file {shown} is not UTF-8 text (byte {exc.start})") from None
    if ext == ".json":
        try:
            return json.loads(text)
        except json.JSONDecodeError as exc:
            raise InputError(f"{shown}: line {exc.lineno}: invalid JSON: {exc.msg}") from None
    import yaml

    try:
        return yaml.safe_load(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f"line {mark.line + 1}: " if mark is not None else ""
        raise InputError(f"{shown}: {where}invalid YAML: {getattr(exc, 'problem', None) or exc}") from None


#: Extensions of mesh and scene files that an ``output`` cannot be: a name ending in one of these would
#: otherwise become a folder silently (``clip.obj/``). Other dotted names (``take.v2``) are folders.
_FILE_EXTENSIONS = frozenset(MESH_EXTENSIONS) | frozenset(
    ".glb .gltf .abc .fbx .stl .dae .vtk .json .yaml .yml".split()
)


def _output_name(value: Any, out_dir: Path, label: str) -> str:
    """A job's ``output``: a relative folder name that stays inside ``out_dir`` (symlinks resolved)."""
    if not isinstance(value, str) or not value.strip():
        raise InputError(f"{label}: 'output' should be a non-empty folder name, got {value!r}")
    if os.path.isabs(value):
        raise InputError(f"{label}: 'output' should be relative to the output folder, got {value!r}")
    norm = os.path.normpath(value)
    if norm == "." or norm == os.pardir or norm.startswith(os.pardir + os.sep):
        raise InputError(f"{label}: 'output' {value!r} is not a sub-folder of the output folder")
    if norm.split(os.sep)[0] == SUMMARY_NAME:
        raise InputError(f"{label}: 'output' {value!r} is the name of the batch summary")
    ext = os.path.splitext(norm)[1]
    if ext.lower() in _FILE_EXTENSIONS:
        raise InputError(
            f"{label}: 'output' {value!r} ends in {ext!r}, a file format that batch does not write: a "
            f"folder name does not end in a file extension, a one-file output ends in "
            f"{', '.join(SEQUENCE_EXTENSIONS)}"
        )
    root = os.path.realpath(out_dir)
    if not os.path.realpath(os.path.join(root, norm)).startswith(root + os.sep):
        raise InputError(f"{label}: 'output' {value!r} leads out of the output folder (through a symlink)")
    return norm


def _option(raw: dict, key: str, choices: Sequence, default: Any, label: str) -> Any:
    value = raw.get(key, default)
    if value not in choices:
        raise InputError(f"{label}: '{key}' should be one of {list(choices)}, got {value!r}")
    return value


def _pose_args(value: Any, base: Path, label: str) -> list[str]:
    """A job's ``poses`` (a string or a list of strings), resolved against the jobs file's folder."""
    items = [value] if isinstance(value, str) else value
    if not isinstance(items, list) or not items or not all(isinstance(p, str) and p for p in items):
        raise InputError(
            f"{label}: 'poses' should be a file, a glob or a non-empty list of them, got {value!r}"
        )
    return [os.path.join(base, os.path.expanduser(p)) for p in items]


def _parse_job(i: int, raw: Any, base: Path, out_dir: Path, shown: str, cache: dict) -> BatchJob:
    """One entry of the ``jobs`` list, checked against the file system (``cache``: loaded
    correspondences, by path, for the jobs with sequences)."""
    from .io import expand_pose_args

    label = f"{shown}: job {i + 1}"
    if not isinstance(raw, dict):
        raise InputError(f"{label} should be a mapping with correspondence, poses and output, got {raw!r}")
    if isinstance(raw.get("output"), str):
        label += f" (output {raw['output']!r})"
    unknown = sorted(str(k) for k in raw if k not in JOB_KEYS)
    if unknown:
        raise InputError(f"{label}: unknown key(s) {', '.join(unknown)}; a job has {', '.join(JOB_KEYS)}")
    missing = [k for k in JOB_KEYS[:3] if k not in raw]
    if missing:
        raise InputError(f"{label}: missing {', '.join(missing)}")
    output = _output_name(raw["output"], out_dir, label)
    corr = raw["correspondence"]
    if not isinstance(corr, str) or not corr:
        raise InputError(f"{label}: 'correspondence' should be a file name, got {corr!r}")
    corr = os.path.join(base, os.path.expanduser(corr))
    if not os.path.isfile(corr):
        raise InputError(f"{label}: correspondence {corr}: no such file")
    formulation = _option(raw, "formulation", FORMULATIONS, "gradient", label)
    weighting = _option(raw, "weighting", WEIGHTINGS, "uniform", label)
    backend = _option(raw, "backend", (None, *BACKENDS), None, label)
    ext = _option(raw, "format", _FORMATS, "obj", label)
    if is_sequence_file(output) and "format" in raw:
        raise InputError(f"{label}: 'format' is for a folder output; {output!r} is one sequence file")
    try:
        paths = expand_pose_args(_pose_args(raw["poses"], base, label))
        sha = _file_sha256(corr)
        inputs = _job_inputs(paths, corr, cache)
        outputs, file = _job_outputs(paths, inputs, corr, out_dir / output, ext)
    except InputError as exc:
        raise InputError(f"{label}: {exc}") from None
    except OSError as exc:
        raise InputError(f"{label}: cannot read {exc.filename or corr}: {exc.strerror or exc}") from None
    return BatchJob(
        i,
        output,
        corr,
        sha,
        inputs["poses"],
        outputs,
        formulation,
        weighting,
        backend,
        ext,
        frames=inputs["frames"],
        names=inputs["names"],
        file=file,
        fps=inputs["fps"],
        stamps=inputs["stamps"],
    )


def _job_inputs(paths: list[Path], corr_path: str, cache: dict) -> dict:
    """Every pose of a job's files, in order: ``poses`` (the file of each), ``frames``, ``names``,
    the sequences' ``stamps`` and the output ``fps``; each sequence checked against the
    correspondence's source mesh (vertex count and faces), its frames not yet read."""
    poses, frames, names, stamps, fps = [], [], [], [], None
    for p in paths:
        if not is_sequence_file(p):
            poses.append(str(p))
            frames.append(-1)
            names.append(p.stem)
            continue
        head = read_sequence_header(p)
        src = _cached_correspondence(corr_path, cache)
        check_same_mesh(
            str(p), head.n_vertices, head.F, len(src.V_src), src.F_src, "correspondence's source mesh",
            "vertices per frame",
        )  # fmt: skip
        st = os.stat(p)
        poses += [str(p)] * head.n_frames
        frames += range(head.n_frames)
        names += head.names
        stamps.append((str(p), st.st_size, st.st_mtime_ns))
        fps = head.fps if fps is None else fps
    return {
        "poses": tuple(poses),
        "frames": tuple(frames),
        "names": tuple(names),
        "stamps": tuple(stamps),
        "fps": 24.0 if fps is None else fps,
    }


def _job_outputs(paths: list[Path], inputs: dict, corr: str, out: Path, ext: str) -> tuple[tuple, str | None]:
    """A folder output's file per pose (the names ``deftransfer transfer`` gives them), or a
    sequence output's one file: not an input, a folder, a link or a device; distinct frame names."""
    from .io import check_destination

    if not is_sequence_file(out):
        names = list(inputs["names"]) if inputs["stamps"] else None
        planned = _plan_outputs(SimpleNamespace(path=corr), paths, out, ext, names=names)
        return tuple(map(str, planned)), None
    check_names(inputs["names"], len(inputs["names"]), f"output {out}", "pose")
    blocked = next((d for d in out.parents if d.exists() and not d.is_dir()), None)
    if blocked is not None:
        raise InputError(f"cannot write {out}: {blocked} is a file, not a folder")
    real = os.path.realpath(out)
    for p in [*paths, corr]:
        if os.path.realpath(p) == real:
            raise InputError(f"cannot write {out}: it is also an input ({p})")
    check_destination(out)
    return (), str(out)


# ----------------------------------------------------------------------------------------------------
# one-file sequences: what planning reads (counts, faces, names) and what a task reads (its frames)
# ----------------------------------------------------------------------------------------------------


def _cached_correspondence(path: str, cache: dict):
    """The correspondence file at ``path``, loaded once per :func:`read_jobs`."""
    from .io import load_correspondence

    key = os.path.realpath(path)
    if key not in cache:
        cache[key] = load_correspondence(path)
    return cache[key]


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


def read_jobs(path: str | os.PathLike, out_dir: str | os.PathLike) -> list[BatchJob]:
    """Read and check a jobs file: every job, every file it names, every output it would write.

    Parameters
    ----------
    path : path
        A YAML (``.yaml``, ``.yml``; read with ``yaml.safe_load``) or JSON file, at most
        :data:`MAX_JOBS_BYTES`, holding a mapping with one key, ``jobs``: a list of jobs, each a
        mapping with ``correspondence`` (a file from ``deftransfer correspond``), ``poses`` (a mesh
        file, a one-file sequence, a glob, or a list of them), ``output`` (a sub-folder of
        ``out_dir``, or a sequence file below it: ``.npz``, ``.usd``, ``.usda``, ``.usdc``) and
        optionally ``formulation``, ``weighting``, ``backend`` and ``format`` (folder outputs).
        Relative paths are relative to the jobs file's folder.
    out_dir : path
        The batch's output folder (it need not exist yet).

    Returns
    -------
    list of BatchJob

    Raises
    ------
    InputError
        Naming the jobs file and the job: a file that cannot be read or parsed, an unknown or
        missing key, a bad option, a missing correspondence, a pattern that matches nothing, two
        poses of a job with one output name, an output that would replace an input, that leaves
        ``out_dir``, that is another job's output or inside it, or whose extension is not a
        sequence's; a sequence input that is missing, not a sequence, or not of the
        correspondence's source mesh (vertex count, faces).

    Examples
    --------
    >>> import tempfile, pathlib
    >>> d = pathlib.Path(tempfile.mkdtemp())
    >>> _ = (d / "jobs.yaml").write_text("jobs: []\\n")
    >>> read_jobs(d / "jobs.yaml", d / "out")
    Traceback (most recent call last):
    ...
    deftransfer.errors.InputError: ...jobs.yaml: 'jobs' should be a non-empty list of jobs, got []
    """
    path, out_dir = Path(path), Path(out_dir)
    shown = os.fspath(path)
    doc = _load_document(path)
    if not isinstance(doc, dict) or set(doc) != {"jobs"}:
        got = sorted(map(str, doc)) if isinstance(doc, dict) else type(doc).__name__
        raise InputError(f"{shown}: the file should hold a mapping with one key, 'jobs', got {got}")
    raw = doc["jobs"]
    if not isinstance(raw, list) or not raw:
        raise InputError(f"{shown}: 'jobs' should be a non-empty list of jobs, got {raw!r}")
    base, cache = path.parent, {}
    jobs = [_parse_job(i, r, base, out_dir, shown, cache) for i, r in enumerate(raw)]
    seen: dict[str, BatchJob] = {}
    for j in jobs:
        seen.setdefault(j.output, j)
    for j in jobs:
        first = seen[j.output]
        if first is not j:
            raise InputError(
                f"{shown}: job {j.index + 1} (output {j.output!r}) has the same output as job {first.index + 1}"
            )
        parent = os.path.dirname(j.output)
        while parent:
            if parent in seen:
                raise InputError(
                    f"{shown}: job {j.index + 1} (output {j.output!r}) is inside the output of job "
                    f"{seen[parent].index + 1} ({parent!r})"
                )
            parent = os.path.dirname(parent)
    return jobs


# ----------------------------------------------------------------------------------------------------
# planning: chunks of poses still to do, stale temporary files
# ----------------------------------------------------------------------------------------------------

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
    folder, name = os.path.split(file)
    return os.path.join(folder, f".{name}.parts")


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
) -> tuple[list[_Chunk], list[int]]:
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


def _chunk(job: BatchJob, part: tuple[list[int], str | None], overwrite: bool) -> _Chunk:
    idx, file = part
    frames = job.frames or (-1,) * len(job.poses)
    used = {job.poses[i] for i in idx}
    return _Chunk(
        job.index,
        job.correspondence,
        job.sha256,
        job.formulation,
        job.weighting,
        job.backend,
        tuple(job.poses[i] for i in idx),
        () if file is not None else tuple(job.outputs[i] for i in idx),
        overwrite,
        frames=tuple(frames[i] for i in idx),
        part=file,
        stamps=tuple(st for st in job.stamps if st[0] in used),
    )


# ----------------------------------------------------------------------------------------------------
# on a worker: one solver per correspondence and options, kept; chunks of poses through it
# ----------------------------------------------------------------------------------------------------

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
    from .io import load_correspondence

    if _file_sha256(path) != sha256:
        raise InputError(
            f"{path} changed after the batch was planned (its SHA-256 differs); run the batch again"
        )
    return load_correspondence(path)


def _solver_for(chunk: _Chunk) -> tuple[Any, Any, float, float]:
    """(correspondence, solver, load s, factor s) for ``chunk``, from this process's cache if there."""
    key = chunk.solver_key
    if key in _SOLVERS:
        _SOLVERS.move_to_end(key)
        return (*_SOLVERS[key], 0.0, 0.0)
    t0 = time.perf_counter()
    corr = _checked_correspondence(chunk.correspondence, chunk.sha256)
    t1 = time.perf_counter()
    dt = _transfer_solver(corr, chunk.formulation, chunk.weighting, chunk.backend, _quiet)
    t2 = time.perf_counter()
    _FACTORIZATIONS[key] += 1
    _SOLVERS[key] = (corr, dt)
    while len(_SOLVERS) > MAX_CACHED_SOLVERS:
        _SOLVERS.popitem(last=False)
    return corr, dt, t1 - t0, t2 - t1


def _read_chunk(chunk: _Chunk, todo: list[int], corr, res: dict) -> tuple[list[np.ndarray], list[int]]:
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
        return list(_read_checked_poses(paths, corr)), [True] * len(paths)
    except _INPUT_ERRORS:
        pass
    X, ok = [], []
    for p in paths:
        try:
            X.append(_read_checked_poses([p], corr)[0])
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


def _chunk_source(chunk: _Chunk) -> tuple:
    return chunk.solver_key, chunk.poses, chunk.frames or (-1,) * len(chunk.poses), chunk.stamps


def _chunk_todo(chunk: _Chunk) -> list[int]:
    """The chunk's poses whose output is missing (all, or none, for a part)."""
    if chunk.part is not None:
        return [] if not chunk.overwrite and os.path.exists(chunk.part) else list(range(len(chunk.poses)))
    return [i for i, o in enumerate(chunk.outputs) if chunk.overwrite or not os.path.exists(o)]


def _solve_chunk(chunk: _Chunk, res: dict) -> None:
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


def _write_chunk(chunk: _Chunk, kept: list[int], Y: np.ndarray, F: np.ndarray, res: dict) -> None:
    """Each pose to its own file, or all of them into the chunk's part; each file atomic."""
    from .io import atomic_write, write_mesh

    if chunk.part is not None:
        try:
            os.makedirs(os.path.dirname(chunk.part), exist_ok=True)
            with atomic_write(chunk.part, "wb") as f:
                np.savez(f, points=Y, key=np.array(_part_key(*_chunk_source(chunk))))
            res["written"] += len(kept)
        except _INPUT_ERRORS as exc:
            _fail(res, len(kept), f"cannot write {chunk.part}: {' '.join(str(exc).split())}")
        return
    for i, Yi in zip(kept, Y):
        o = chunk.outputs[i]
        try:
            os.makedirs(os.path.dirname(o), exist_ok=True)
            write_mesh(o, Yi, F)
            res["written"] += 1
        except _INPUT_ERRORS as exc:
            _fail(res, 1, f"cannot write {o}: {' '.join(str(exc).split())}")


def _new_result(chunk: _Chunk) -> dict:
    return {
        "job": chunk.job,
        "worker": _worker_name(),
        "n_poses": len(chunk.poses),
        "written": 0,
        "skipped": 0,
        "failed": 0,
        "errors": [],
        "factorizations": {},
        **dict.fromkeys(_TIMINGS, 0.0),
    }


def _run_chunk(chunk: _Chunk) -> dict:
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


# ----------------------------------------------------------------------------------------------------
# results
# ----------------------------------------------------------------------------------------------------

_TIMINGS = ("load_s", "factor_s", "read_s", "solve_s", "write_s", "assemble_s")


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
        self.timings = [dict.fromkeys(_TIMINGS, 0.0) for _ in jobs]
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
        for k in _TIMINGS:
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
    from .io.sequences import write_sequence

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
    meta = _sequence_meta(corr, list(dict.fromkeys(job.poses)), job.formulation, job.weighting)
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


# ----------------------------------------------------------------------------------------------------
# running the chunks
# ----------------------------------------------------------------------------------------------------


def default_workers() -> int:
    """Worker processes for a local cluster: the cores this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


def _dask_client(workers: int, scheduler: str | None):
    """A ``dask.distributed.Client``: to ``scheduler``, or to a new local cluster of processes."""
    try:
        import logging

        from dask.distributed import Client, LocalCluster
    except ImportError:
        raise MissingDependencyError(
            "deftransfer batch with workers needs dask.distributed: pip install 'dask[distributed]' "
            "(or run serially with --workers 0)"
        ) from None
    if scheduler is not None:
        try:
            return Client(scheduler, timeout=30)
        except (OSError, TimeoutError) as exc:
            raise InputError(f"cannot connect to the Dask scheduler {scheduler}: {exc}") from None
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
    _quiet_dask_logs()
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


def _quiet_dask_logs() -> None:
    """Silence the loggers of Dask's scheduler and its event loop in this process: closing a cluster
    (after an interruption in particular) races the scheduler's last messages, and the "comm closed"
    errors it then logs, with tracebacks, say nothing about the jobs."""
    import logging

    roots = ("distributed", "tornado", "asyncio")  # the scheduler and the event loop it runs on
    names = [n for n in logging.root.manager.loggerDict if n.split(".")[0] in roots]
    for name in [*roots, *names]:
        logging.getLogger(name).setLevel(logging.CRITICAL + 1)  # it logs those at CRITICAL


def _close_client(client, own_cluster: bool) -> None:
    _quiet_dask_logs()
    cluster = client.cluster if own_cluster else None
    client.close()
    if cluster is not None:
        cluster.close()


def _run_on_dask(chunks: list[_Chunk], on_result, workers: int, scheduler: str | None) -> tuple[float, float]:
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
        futures = {client.submit(_run_chunk, c, pure=False): c for c in chunks}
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
        Worker processes of a local Dask cluster (one thread each); default
        :func:`default_workers`; 0 runs the chunks one after the other in this process, without Dask.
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
    from .io import check_output_path

    say = log or _quiet
    t0 = time.perf_counter()
    n_workers = default_workers() if workers is None else workers
    if n_workers < 0:
        raise InputError(f"workers should be 0 (serial) or more, got {workers}")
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
    return _execute(jobs, chunks, skipped, summary, n_workers, scheduler, stale, overwrite, t0, say, progress)


def _execute(
    jobs, chunks, skipped, summary, n_workers, scheduler, stale, overwrite, t0, say, progress
) -> BatchResult:
    """Run the planned chunks, fold their results, write the summary (also when interrupted)."""
    from .io import write_json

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
                on_result(_run_chunk(c))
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
    say(
        f"wrote {t['written']} poses, skipped {t['skipped']}, {t['failed']} failed "
        f"({sum(j.status == 'failed' for j in result.jobs)} of {len(jobs)} jobs); summary {summary}"
    )
    return result
