"""Two copies of the package against each other: correspondence time and transfer steady state.

    python scripts/bench_compare.py --src base=DIR [--src NAME=DIR ...] [--rounds 5] [--out DIR]

Each round runs one fresh process per variant, in turn (the order flips every round, so that load on
a shared machine hits them alike): the installed package (label ``installed``) and each ``--src
NAME=DIR``, a folder whose ``deftransfer`` package is imported instead (say the ``src`` folder of a
checkout of an older commit). A process times, through the public API only, on the bundled horse and
camel: the correspondence from the 107 bundled markers (``compute_correspondence``), the transfer's
setup (``DeformationTransfer``: assembly and factorization), the first 48-frame gallop batch of the
process per pose, and the steady state per pose (the median of five more batches on the set-up
solver), wall clock, with the CPU time (all threads) of the steady state beside it. Prints the medians over the rounds and their
ratios to the first ``--src`` variant; writes ``bench_compare.json`` and ``bench_compare.md``.

Data: the bundled horse and camel of Sumner & Popović 2004 (research use; cite the paper).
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

from _report import write_report

METRICS = ("correspondence_s", "setup_s", "first_batch_ms", "per_pose_ms", "per_pose_cpu_ms")


def worker() -> dict:
    """One variant, in this process: the times of :data:`METRICS`."""
    import numpy as np

    from deftransfer import datasets
    from deftransfer.correspondence import compute_correspondence
    from deftransfer.markers import read_markers
    from deftransfer.transfer import DeformationTransfer

    h, c = datasets.load_horse(), datasets.load_camel()
    M = read_markers(datasets.marker_path("Golevka/horse_camel.cons"))
    t = time.perf_counter()
    pairs = compute_correspondence(h.V, h.F, c.V, c.F, M).pairs
    corr_s = time.perf_counter() - t
    X = np.array(h.gallop)
    t = time.perf_counter()
    dt = DeformationTransfer(h.V, h.F, c.V, c.F, pairs)
    setup_s = time.perf_counter() - t
    t = time.perf_counter()
    dt.transfer(X)  # the first batch: not the steady state
    first_s = time.perf_counter() - t
    batches, cpu = [], []
    for _ in range(5):
        t, c = time.perf_counter(), time.process_time()
        dt.transfer(X)
        batches.append(time.perf_counter() - t)
        cpu.append(time.process_time() - c)
    return {
        "correspondence_s": corr_s,
        "setup_s": setup_s,
        "first_batch_ms": 1000 * first_s / X.shape[0],
        "per_pose_ms": 1000 * statistics.median(batches) / X.shape[0],
        "per_pose_cpu_ms": 1000 * statistics.median(cpu) / X.shape[0],
        "n_pairs": int(pairs.shape[0]),
        "package": __import__("deftransfer").__file__,
    }


def _run(src: str | None) -> dict:
    env = dict(os.environ)
    if src is not None:
        env["PYTHONPATH"] = os.pathsep.join([src, env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    out = subprocess.run(
        [sys.executable, __file__, "--worker"], env=env, capture_output=True, text=True, check=True
    )
    return json.loads(out.stdout.strip().splitlines()[-1])


def _table(names, med, ref) -> str:
    rows = [
        "| variant | correspondence | setup | first batch, per pose | per pose (steady state) | its CPU |",
        "|---|---|---|---|---|---|",
    ]
    for n in names:
        m = med[n]
        ratio = {k: m[k] / med[ref][k] for k in METRICS} if ref else None
        cells = [
            f"{m['correspondence_s']:.3f} s",
            f"{1000 * m['setup_s']:.0f} ms",
            f"{m['first_batch_ms']:.2f} ms",
            f"{m['per_pose_ms']:.2f} ms",
            f"{m['per_pose_cpu_ms']:.2f} ms",
        ]
        if ratio and n != ref:
            cells = [f"{c} ({ratio[k]:.2f}×)" for c, k in zip(cells, METRICS)]
        rows.append(f"| {n} | " + " | ".join(cells) + " |")
    return "\n".join(rows)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--src", action="append", default=[], metavar="NAME=DIR", help="another variant")
    ap.add_argument("--rounds", type=int, default=5, help="fresh processes per variant (median reported)")
    ap.add_argument("--out", type=Path, default=Path("out"))
    ap.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.worker:
        print(json.dumps(worker()))
        return 0
    variants: list[tuple[str, str | None]] = [("installed", None)]
    for spec in args.src:
        name, sep, folder = spec.partition("=")
        if not sep or not (Path(folder) / "deftransfer" / "__init__.py").is_file():
            print(
                f"bench_compare: --src {spec}: expected NAME=DIR with DIR/deftransfer a package",
                file=sys.stderr,
            )
            return 2
        variants.append((name, str(Path(folder).resolve())))
    runs: dict[str, list[dict]] = {n: [] for n, _ in variants}
    for r in range(args.rounds):
        for name, src in variants if r % 2 == 0 else variants[::-1]:
            runs[name].append(_run(src))
            print(
                f"round {r + 1} {name}: " + ", ".join(f"{k} {runs[name][-1][k]:.4g}" for k in METRICS),
                flush=True,
            )
    names = [n for n, _ in variants]
    med = {n: {k: statistics.median(x[k] for x in runs[n]) for k in METRICS} for n in names}
    ref = names[1] if len(names) > 1 else None
    table = _table(names, med, ref)
    print(table)
    write_report(
        args.out, "bench_compare", table + "\n", {"rounds": args.rounds, "runs": runs, "median": med}
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
