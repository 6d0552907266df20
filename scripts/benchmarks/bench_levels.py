"""The compiled kernels' instruction-set levels against each other: the gallop per pose, batch by batch.

    python scripts/benchmarks/bench_levels.py [--levels x86-64,x86-64-v3] [--rounds 21]
        [--pairs bundled|markers] [--no-numpy] [--smoke] [--out DIR]

One worker process per library holds a transfer solver of the bundled horse → camel, set up once
(the bundled triangle pairs, or the correspondence from the bundled markers, computed here once so
that every worker solves the same system): the loader's own choice (the reference), each level of
``--levels`` (chosen with ``DEFTRANSFER_NATIVE_LEVEL``; a level this CPU does not run, or that was
not built, loads nothing and is left out) and the numpy kernels (``DEFTRANSFER_NATIVE=0``; not with
``--no-numpy``). Then every round asks each worker in turn, in an order rotated every round, for one
batch of the 48-frame gallop, so that the load of a shared machine hits every library alike. Prints
and writes the median per pose (wall clock, and CPU time of the worker's threads) of each, its ratio
to the reference, and checks that every library gives the same poses to 1e-12 of the bounding-box
diagonal (exit 1 if not). ``--smoke``: two rounds of 4 poses (the test suite's run).

Data: the bundled horse and camel of Sumner & Popović 2004 (research use; cite the paper).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from deftransfer.devtools import HORSE_CAMEL_MARKERS, say, write_report

LEVEL_ENV, NATIVE_ENV = "DEFTRANSFER_NATIVE_LEVEL", "DEFTRANSFER_NATIVE"


def worker(work: Path, poses: int) -> int:
    """One library, in this process (chosen by the environment): set up, answer ``run`` requests
    on stdin with one batch's times per pose on stdout (a JSON line each) until stdin closes."""
    import warnings

    from deftransfer import datasets
    from deftransfer.transfer import DeformationTransfer

    h, c = datasets.load_horse(), datasets.load_camel()
    X = np.array(h.gallop)[:poses]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the numpy path announces itself once; the report says it
        dt = DeformationTransfer(h.V, h.F, c.V, c.F, np.load(work / "pairs.npy"))
        Y = dt.transfer(X)
    name = os.environ["BENCH_LEVELS_NAME"]
    np.save(work / f"poses-{name}.npy", Y)
    print(json.dumps({"kernels": dt.report.kernels}), flush=True)
    for line in sys.stdin:
        if line.strip() != "run":
            break
        t, p = time.perf_counter(), time.process_time()
        dt.transfer(X)
        wall = 1000 * (time.perf_counter() - t) / len(X)
        print(json.dumps({"wall_ms": wall, "cpu_ms": 1000 * (time.process_time() - p) / len(X)}), flush=True)
    return 0


def _start(name: str, env_set: dict, work: Path, poses: int) -> subprocess.Popen:
    env = {k: v for k, v in os.environ.items() if k not in (LEVEL_ENV, NATIVE_ENV)}
    env.update(env_set, BENCH_LEVELS_NAME=name)
    cmd = [sys.executable, __file__, "--worker", str(work), "--poses", str(poses)]
    return subprocess.Popen(cmd, env=env, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)


def _ask(proc: subprocess.Popen, request: str | None = None) -> dict:
    if request is not None:
        proc.stdin.write(request + "\n")
        proc.stdin.flush()
    line = proc.stdout.readline()
    if not line:
        raise SystemExit(f"bench_levels: a worker ended early (exit {proc.wait()})")
    return json.loads(line)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument(
        "--levels", default="x86-64,x86-64-v3", help="levels of the build to try (comma-separated)"
    )
    ap.add_argument("--rounds", type=int, default=21)
    ap.add_argument("--pairs", choices=("bundled", "markers"), default="bundled")
    ap.add_argument("--no-numpy", action="store_true", help="leave out the numpy kernels")
    ap.add_argument("--smoke", action="store_true", help="two rounds of 4 poses: does it run")
    ap.add_argument("--out", type=Path, default=Path("out"))
    ap.add_argument("--worker", type=Path, help=argparse.SUPPRESS)
    ap.add_argument("--poses", type=int, default=48, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.worker:
        return worker(args.worker, args.poses)
    rounds, poses = (2, 4) if args.smoke else (args.rounds, 48)

    from deftransfer import datasets
    from deftransfer import geometry as geo

    configs = {"loader's choice": {}}
    configs.update({lv: {LEVEL_ENV: lv} for lv in filter(None, (s.strip() for s in args.levels.split(",")))})
    if not args.no_numpy:
        configs["numpy"] = {NATIVE_ENV: "0"}
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        if args.pairs == "markers":
            from deftransfer.correspondence import compute_correspondence
            from deftransfer.markers import read_markers

            h, c = datasets.load_horse(), datasets.load_camel()
            M = read_markers(datasets.marker_path(HORSE_CAMEL_MARKERS))
            pairs = compute_correspondence(h.V, h.F, c.V, c.F, M).pairs
        else:
            pairs = datasets.triangle_pairs_horse_camel()
        np.save(work / "pairs.npy", pairs)
        procs = {n: _start(n, e, work, poses) for n, e in configs.items()}
        try:
            kernels = {n: _ask(p)["kernels"] for n, p in procs.items()}
            for n in [n for n in procs if n != "numpy" and kernels[n] != "native"]:
                say(
                    f"bench_levels: {n}: no compiled library loaded (not built, or not run by this CPU); left out"
                )
                procs.pop(n).stdin.close()
            if "loader's choice" not in procs:
                print("error: the compiled kernels are not available here", file=sys.stderr)
                return 2
            names = list(procs)
            wall: dict = {n: [] for n in names}
            cpu: dict = {n: [] for n in names}
            for r in range(rounds):
                for n in names[r % len(names) :] + names[: r % len(names)]:
                    t = _ask(procs[n], "run")
                    wall[n].append(t["wall_ms"])
                    cpu[n].append(t["cpu_ms"])
        finally:
            for p in procs.values():
                if p.stdin and not p.stdin.closed:
                    p.stdin.close()
                p.wait()
        Y = {n: np.load(work / f"poses-{n}.npy") for n in names}
    ref = "loader's choice"
    diag = geo.bounding_box_diagonal(datasets.load_camel().V)
    spread = {n: float(np.abs(Y[n] - Y[ref]).max() / diag) for n in names}
    med = {n: {"wall_ms": statistics.median(wall[n]), "cpu_ms": statistics.median(cpu[n])} for n in names}
    rows = [
        f"Per pose of the {poses}-frame gallop, medians of {rounds} batches per library, one worker process "
        f"each, asked in turn; ratios to the {ref}.",
        "",
        "| library | per pose | ratio | CPU per pose | ratio | poses vs the reference (÷ diagonal) |",
        "|---|---|---|---|---|---|",
    ]
    for n in names:
        m = med[n]
        rows.append(
            f"| {n} | {m['wall_ms']:.3f} ms | {m['wall_ms'] / med[ref]['wall_ms']:.3f} | {m['cpu_ms']:.3f} ms | "
            f"{m['cpu_ms'] / med[ref]['cpu_ms']:.3f} | {spread[n]:.1e} |"
        )
    table = "\n".join(rows)
    print(table)
    doc = {"rounds": rounds, "poses": poses, "reference": ref, "wall_ms": wall, "cpu_ms": cpu}
    write_report(args.out, "bench_levels", table + "\n", {**doc, "median": med, "spread": spread})
    return 0 if max(spread.values()) <= 1e-12 else 1


if __name__ == "__main__":
    sys.exit(main())
