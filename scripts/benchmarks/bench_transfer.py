"""Where a batch's time goes: the transfer's stages, with and without the compiled kernels, on one or all CPUs.

    python scripts/benchmarks/bench_transfer.py [--out DIR] [--rounds N] [--repeats N] [--level L]
                                                [--pairs markers|bundled] [--robust] [--smoke]

The 48-frame gallop onto the camel (``--level``: subdivided as in ``bench.py``), on a set-up solver:
per pose, the steady state (a batch's wall time) and the solver's own read-out of its stages
(``DeformationTransfer.last_timings``: the stacked source and fourth vertices, the right-hand side,
the back-substitution, the finish; each summed over the chunks, which may run on several threads
at once). Four configurations, each in its own fresh processes, alternating round after round:
the compiled kernels and the numpy path (``DEFTRANSFER_NATIVE=0``), each on every usable CPU and
pinned to one (the process's CPU affinity: the chunks then run one after the other on the calling
thread). Medians of ``--repeats`` batches per process and of ``--rounds`` processes. Writes
``bench_transfer.json`` and ``bench_transfer.md``.

With ``--robust``: the steady state with the robust source-gradient check on and off, the two
solvers built once in one process and run in turn (on, off, on, ...), medians over ``--repeats`` (at
least 9), with the replacements counted; writes ``bench_robust.json`` and ``bench_robust.md``.

``--smoke``: one round of two batches, the compiled kernels on all CPUs and the numpy path on one, the
paper's size (the test suite's run). Data: the bundled
horse and camel of Sumner & Popović 2004 (research use; cite the paper).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from deftransfer.devtools import STAGES, benchmark_meshes, interleaved, machine, say, write_report

#: (name, compiled kernels, one CPU) of the configurations.
CONFIGS = (
    ("compiled, all CPUs", True, False),
    ("compiled, one CPU", True, True),
    ("numpy, all CPUs", False, False),
    ("numpy, one CPU", False, True),
)


def _inputs(level: int, kind: str):
    """The meshes, the gallop and the triangle pairs (the bundled pairs only at the paper's size)."""
    from deftransfer import datasets
    from deftransfer.correspondence import compute_correspondence

    b = benchmark_meshes(level)
    if kind == "bundled" and level == 0:
        return b, datasets.triangle_pairs_horse_camel()
    return b, compute_correspondence(b.V_src, b.F_src, b.V_tgt, b.F_tgt, b.markers).pairs


def worker(inputs: str, one_cpu: bool, repeats: int) -> dict:
    """One configuration in this process: the steady state per pose and its stages per pose."""
    if one_cpu and hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})  # before the solver starts its threads
    from deftransfer.transfer import DeformationTransfer

    d = np.load(inputs, allow_pickle=False)
    X = d["gallop"]
    dt = DeformationTransfer(d["V_src"], d["F_src"], d["V_tgt"], d["F_tgt"], d["pairs"])
    dt.transfer(X)  # the first batch: not the steady state
    wall, parts = [], {s: [] for s in STAGES}
    for _ in range(max(1, repeats)):
        t = time.perf_counter()
        dt.transfer(X)
        wall.append(time.perf_counter() - t)
        for s in STAGES:
            parts[s].append(getattr(dt.last_timings, f"{s}_s"))
    T = X.shape[0]
    return {
        "kernels": dt.report.kernels,
        "n_unknowns": dt.report.n_unknowns,
        "cpus": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count(),
        "per_pose_s": statistics.median(wall) / T,
        **{f"{s}_per_pose_s": statistics.median(v) / T for s, v in parts.items()},
    }


def _child(inputs: Path, native: bool, one_cpu: bool, repeats: int) -> dict:
    env = dict(os.environ)
    if not native:
        env["DEFTRANSFER_NATIVE"] = "0"
    cmd = [sys.executable, __file__, "--worker", str(inputs), str(int(one_cpu)), str(repeats)]
    out = subprocess.run(cmd, env=env, capture_output=True, text=True)
    if out.returncode:
        raise RuntimeError(f"{' '.join(cmd)} failed:\n{out.stderr}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def stages(args) -> int:
    from deftransfer.io import atomic_write

    b, P = _inputs(args.level, args.pairs)
    args.out.mkdir(parents=True, exist_ok=True)
    inputs = args.out / "bench_transfer_inputs.npz"
    with atomic_write(inputs, "wb") as fh:
        np.savez(fh, V_src=b.V_src, F_src=b.F_src, V_tgt=b.V_tgt, F_tgt=b.F_tgt, pairs=P, gallop=b.gallop)
    configs = (CONFIGS[0], CONFIGS[3]) if args.smoke else CONFIGS
    runs: dict[str, list[dict]] = {name: [] for name, _, _ in configs}
    for r in range(args.rounds):
        for name, native, one in configs if r % 2 == 0 else configs[::-1]:
            runs[name].append(_child(inputs, native, one, args.repeats))
            say(f"round {r + 1} {name}: {1000 * runs[name][-1]['per_pose_s']:.3f} ms per pose")
    inputs.unlink()
    keys = ["per_pose_s", *(f"{s}_per_pose_s" for s in STAGES)]
    med = {n: {k: statistics.median(x[k] for x in v) for k in keys} for n, v in runs.items()}
    ref = med[CONFIGS[0][0]]["per_pose_s"]
    lines = [
        f"# Where a batch's time goes: {b.gallop.shape[0]}-frame gallop → camel, level {args.level}",
        "",
        f"{P.shape[0]} triangle pairs ({args.pairs}), {runs[CONFIGS[0][0]][0]['n_unknowns']} unknowns; "
        f"medians of {args.repeats} batches per process and {args.rounds} processes per configuration, "
        "alternating. Stages: the solver's `last_timings`, summed over the chunks of a batch (which may "
        "run on several threads at once), per pose.",
        "",
        "| configuration | kernels | per pose | ÷ compiled, all CPUs | stack | rhs | back-substitution | finish |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for name, _, _ in configs:
        m = med[name]
        cells = " | ".join(f"{1000 * m[f'{s}_per_pose_s']:.3f} ms" for s in STAGES)
        lines.append(
            f"| {name} | {runs[name][0]['kernels']} | {1000 * m['per_pose_s']:.3f} ms | "
            f"{m['per_pose_s'] / ref:.2f} | {cells} |"
        )
    text = "\n".join(lines) + "\n"
    print(text)
    doc = {"level": args.level, "pairs": args.pairs, "n_pairs": int(P.shape[0]), "rounds": args.rounds}
    write_report(args.out, "bench_transfer", text, {**doc, "median": med, "runs": runs, "machine": machine()})
    return 0


def robust(args) -> int:
    """Per-pose steady state of the gallop transfer with the robust check on and off, interleaved."""
    from deftransfer.transfer import DeformationTransfer

    b, P = _inputs(args.level, args.pairs)
    X = b.gallop
    dts = {on: DeformationTransfer(b.V_src, b.F_src, b.V_tgt, b.F_tgt, P, robust=on) for on in (True, False)}
    repeats = max(9, args.repeats) if not args.smoke else 1
    t = interleaved({str(on): (lambda dt=dt: dt.transfer(X)) for on, dt in dts.items()}, repeats)
    T = X.shape[0]
    r = {
        "n_poses": T,
        "per_pose_on_s": t["True"] / T,
        "per_pose_off_s": t["False"] / T,
        "ratio": t["True"] / t["False"],
        "replaced": dts[True].last_replaced.tolist(),
        "repeats": repeats,
    }
    text = "\n".join(
        [
            f"# Robust source gradients: their cost on the {T}-frame gallop → camel",
            "",
            f"Steady state per pose, the two solvers run in turn, medians of {repeats} batches.",
            "",
            "| robust | per pose | on ÷ off | gradients replaced (all poses) |",
            "|---|---|---|---|",
            f"| on | {r['per_pose_on_s'] * 1000:.3f} ms | {r['ratio']:.3f} | {sum(r['replaced'])} |",
            f"| off | {r['per_pose_off_s'] * 1000:.3f} ms | 1 | – |",
        ]
    )
    print(text)
    write_report(args.out, "bench_robust", text + "\n", {"pairs": args.pairs, **r, "machine": machine()})
    return 0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, default=Path("out"))
    ap.add_argument("--rounds", type=int, default=5, help="fresh processes per configuration")
    ap.add_argument("--repeats", type=int, default=5, help="batches per process")
    ap.add_argument("--level", type=int, default=0, help="midpoint subdivisions of horse and camel")
    ap.add_argument("--pairs", choices=("markers", "bundled"), default="markers")
    ap.add_argument("--robust", action="store_true", help="the robust check: on against off, interleaved")
    ap.add_argument("--smoke", action="store_true", help="one round of two batches: does it run")
    ap.add_argument("--worker", nargs=3, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.worker:
        inputs, one, repeats = args.worker
        print(json.dumps(worker(inputs, one == "1", int(repeats))))
        return 0
    if args.smoke:
        args.rounds, args.repeats, args.level = 1, 2, 0
    if args.rounds < 1 or args.repeats < 1 or args.level < 0:
        say("error: --rounds and --repeats must be at least 1, --level at least 0")
        return 2
    return robust(args) if args.robust else stages(args)


if __name__ == "__main__":
    sys.exit(main())
