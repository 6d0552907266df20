"""Why the first batch of a new process costs more per pose than the next ones, part by part.

    python scripts/bench_first_batch.py [--out DIR] [--runs N] [--backends cholespy,cholmod]

Each run is a fresh process that sets up the horse→camel transfer (bundled data and triangle pairs),
then transfers the 48-frame gallop three times in a row (``DeformationTransfer.transfer``). The parts
of a transfer are timed by wrapping them: the stacking of the source poses (``_stacked``: the
vertices and fourth-vertex offsets), the whole right-hand side (``_prepare``: the stacking, the sparse
product and the robust check), the back-substitution (the factor's ``solve`` or ``solve_ordered``)
and the scatter, placement and output (``_finish``), each as wall clock and as CPU time of the calling
thread (summed over the chunks, which run on two threads), and the process's minor page faults per
batch (first touch of fresh memory). Variants, each in its own processes:

* ``plain``: the library as it is, nothing else before the first batch;
* ``warm-solve``: as ``plain``, and one solve of zeros with a chunk's number of columns first (the
  back-substitution's workspace allocated and faulted in);
* ``tables``: as ``plain``, and the tables that a batch builds on first use built first, on the
  calling thread (the robust check's ring of neighbour faces and ``AᵀW`` on the free rows: the
  gallop has poses with faces the check flags).

Writes ``first_batch.json`` and ``first_batch.md`` (medians over ``--runs`` processes).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

from _report import write_report

PARTS = ("_stacked", "_prepare", "solve", "_finish")
_LOG_LOCK = threading.Lock()


def _wrap(obj, name, log, key=None):
    fn = getattr(obj, name)

    def timed(*a, **k):
        w, c = time.perf_counter(), time.thread_time()
        out = fn(*a, **k)
        with _LOG_LOCK:  # the chunks run on two threads
            log.setdefault(key or name, []).append((time.perf_counter() - w, time.thread_time() - c))
        return out

    setattr(obj, name, timed)


def worker(backend: str, variant: str) -> dict:
    """One process: set up, optionally warm up, transfer the gallop three times, return the timings."""
    t0 = time.perf_counter()
    from deftransfer import datasets, transfer
    from deftransfer.transfer import DeformationTransfer

    h, c = datasets.load_horse(), datasets.load_camel()
    X = np.array(h.gallop)
    t_import = time.perf_counter() - t0
    dt = DeformationTransfer(h.V, h.F, c.V, c.F, datasets.triangle_pairs_horse_camel(), backend=backend)
    fac = dt._factor_for(np.zeros(0, np.int64)).fac
    if variant == "warm-solve":
        fac.solve(np.zeros((fac.n, 3 * transfer._NATIVE_POSES)))
    if variant == "tables":
        f = dt._factor_for(np.zeros(0, np.int64))
        dt._robust.nb()
        (f.native.AtW if f.native is not None else f.AtW)()
    log: dict = {}
    for name in ("_stacked", "_prepare", "_finish"):
        _wrap(dt, name, log)
    for name in ("solve", "solve_ordered"):
        _wrap(fac, name, log, "solve")
    batches = []
    for _ in range(3):
        n_before = {k: len(v) for k, v in log.items()}
        w, cpu = time.perf_counter(), time.process_time()
        faults = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
        dt.transfer(X)
        faults = resource.getrusage(resource.RUSAGE_SELF).ru_minflt - faults
        parts = {k: np.sum(v[n_before.get(k, 0) :], axis=0).tolist() for k, v in log.items()}
        batches.append(
            {
                "wall_s": time.perf_counter() - w, "cpu_s": time.process_time() - cpu, "faults": faults,
                "parts": parts,
            }
        )  # fmt: skip
    return {"backend": backend, "variant": variant, "import_s": t_import, "batches": batches}


def _run(backend, variant) -> dict:
    path = [str(Path(__file__).resolve().parent), os.environ.get("PYTHONPATH", "")]
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(p for p in path if p))
    cmd = [sys.executable, __file__, "--worker", backend, variant]
    out = subprocess.run(cmd, capture_output=True, text=True, env=env, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def _markdown(rows, n_poses=48) -> str:
    head = "| backend | variant | batch | per pose ms | CPU per pose ms | page faults | "
    out = [head + " | ".join(PARTS) + " |", "|" + "---|" * (6 + len(PARTS))]
    for r in rows:
        for i, b in enumerate(r["batches"]):
            parts = " | ".join(
                f"{1e3 * b['parts'][p][0]:.1f} ({1e3 * b['parts'][p][1]:.1f})" if p in b["parts"] else "–"
                for p in PARTS
            )
            out.append(
                f"| {r['backend']} | {r['variant']} | {i + 1} | {1e3 * b['wall_s'] / n_poses:.3f} | "
                f"{1e3 * b['cpu_s'] / n_poses:.3f} | {b['faults']:.0f} | {parts} |"
            )
    out.append("")
    out.append("Parts: whole batch, ms wall (CPU of the calling thread); medians over the runs.")
    return "\n".join(out) + "\n"


def _median_rows(runs: list[dict]) -> dict:
    """Element-wise median of the runs of one configuration."""
    first = runs[0]
    batches = []
    for i in range(len(first["batches"])):
        bs = [r["batches"][i] for r in runs]
        parts = {p: np.median([b["parts"][p] for b in bs], axis=0).tolist() for p in bs[0]["parts"]}
        batches.append(
            {
                "wall_s": float(np.median([b["wall_s"] for b in bs])),
                "cpu_s": float(np.median([b["cpu_s"] for b in bs])),
                "faults": float(np.median([b["faults"] for b in bs])),
                "parts": parts,
            }
        )
    return {"backend": first["backend"], "variant": first["variant"], "batches": batches, "runs": runs}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("bench-out"))
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--backends", default="cholespy,cholmod")
    ap.add_argument("--worker", nargs=2, help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.worker:
        print(json.dumps(worker(*a.worker)))
        return 0
    if a.runs < 1:
        print(f"error: --runs should be at least 1, got {a.runs}")
        return 2
    variants = ("plain", "warm-solve", "tables")
    configs = [(b, v) for b in a.backends.split(",") for v in variants]
    raw: dict = {}
    for _ in range(a.runs):  # interleaved: every configuration once per round
        for cfg in configs:
            raw.setdefault(cfg, []).append(_run(*cfg))
    rows = [_median_rows(raw[cfg]) for cfg in configs]
    doc = {"loadavg_at_start": os.getloadavg(), "runs": a.runs, "rows": rows}
    write_report(a.out, "first_batch", _markdown(rows), doc)
    print(_markdown(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
