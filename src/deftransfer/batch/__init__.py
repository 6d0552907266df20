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

The rooms: :mod:`.jobs` (the jobs file), :mod:`.plan` (chunks and parts), :mod:`.work` (one chunk
in a worker process), :mod:`.cluster` (serial or a cluster, the scheduler's connection), :mod:`.run`
(the results, sequence outputs joined, the summary).
"""

from __future__ import annotations

from .cluster import default_workers
from .jobs import JOB_KEYS, MAX_JOBS_BYTES, SUMMARY_NAME, BatchJob, read_jobs
from .plan import plan_chunks
from .run import BatchResult, JobResult, run_batch

__all__ = [
    "JOB_KEYS",
    "MAX_JOBS_BYTES",
    "SUMMARY_NAME",
    "BatchJob",
    "JobResult",
    "BatchResult",
    "default_workers",
    "read_jobs",
    "plan_chunks",
    "run_batch",
]
