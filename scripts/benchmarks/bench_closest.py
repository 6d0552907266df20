"""The correspondence's closest valid points: the compiled search against libigl's AABB and numpy.

    python scripts/benchmarks/bench_closest.py [--out DIR] [--rounds N] [--level L] [--smoke]

In one process, on the benchmark's horse → camel (``--level`` subdivisions, as in ``bench.py``) with
the 107 bundled markers (the defaults of ``compute_correspondence``): whole correspondences
alternating with the compiled kernels and without them (``DEFTRANSFER_NATIVE=0``: libigl's AABB,
scipy's k-d tree of the centroids and the numpy candidate search), ``--rounds`` of each (at least 3),
medians of the total and of the closest-point queries' part (the sum of ``IterationStats.closest_s``
over the solves), and their ratios. Interleaving in one process is what makes the ratios trustworthy
on a shared machine whose speed drifts between runs. ``--smoke``: one round each, on a short schedule
(two closest-point weights, one solve each: the test suite's run). Writes ``bench_closest.json`` and ``bench_closest.md``.

Data: the bundled horse and camel of Sumner & Popović 2004 (research use; cite the paper).
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path

from deftransfer.devtools import benchmark_meshes, machine, say, write_report

#: The environment variable that switches the compiled kernels off (read on every call).
NATIVE_ENV = "DEFTRANSFER_NATIVE"
KINDS = ("compiled", "libigl")


def correspondences(level: int, rounds: int, params=None) -> dict:
    """Whole correspondences, compiled and not in turn: per kind, every run's times and pairs
    (``params``: the :class:`~deftransfer.correspondence.CorrespondenceParams`, default the defaults)."""
    from deftransfer.correspondence import compute_correspondence

    b = benchmark_meshes(level, poses=False)
    out: dict = {k: [] for k in KINDS}
    saved = os.environ.get(NATIVE_ENV)
    try:
        for r in range(rounds):
            for kind in KINDS if r % 2 == 0 else KINDS[::-1]:
                os.environ[NATIVE_ENV] = "1" if kind == "compiled" else "0"
                t0 = time.perf_counter()
                res = compute_correspondence(b.V_src, b.F_src, b.V_tgt, b.F_tgt, b.markers, params)
                total = time.perf_counter() - t0
                closest = float(sum(it.closest_s for it in res.iterations))
                out[kind].append({"total_s": total, "closest_s": closest, "pairs": int(len(res.pairs))})
                say(f"round {r + 1} {kind}: total {total:.3f} s, closest points {closest:.3f} s")
    finally:
        if saved is None:
            os.environ.pop(NATIVE_ENV, None)
        else:
            os.environ[NATIVE_ENV] = saved
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("out"))
    ap.add_argument("--rounds", type=int, default=5, help="correspondences of each kind (at least 3)")
    ap.add_argument("--level", type=int, default=0, help="midpoint subdivisions of horse and camel")
    ap.add_argument("--smoke", action="store_true", help="one round of each: does it run")
    args = ap.parse_args(argv)
    if args.level < 0:
        say("error: --level must be at least 0")
        return 2
    from deftransfer.correspondence import CorrespondenceParams

    rounds = 1 if args.smoke else max(3, args.rounds)
    params = CorrespondenceParams(w_C=(1.0, 1000.0), resolves=1) if args.smoke else None
    runs = correspondences(args.level, rounds, params)
    med = {
        k: {m: statistics.median(r[m] for r in v) for m in ("total_s", "closest_s")} for k, v in runs.items()
    }
    ref = med["libigl"]
    lines = [
        f"Horse → camel correspondence (level {args.level}), {rounds} of each kind alternating in one "
        "process (medians):",
        "",
        "| closest points by | total | closest-point queries | pairs |",
        "|---|---|---|---|",
    ]
    for k, label in (("compiled", "the compiled search"), ("libigl", "libigl's AABB + numpy")):
        m = med[k]
        lines.append(
            f"| {label} | {m['total_s']:.3f} s ({m['total_s'] / ref['total_s']:.2f}×) | "
            f"{m['closest_s']:.3f} s ({m['closest_s'] / ref['closest_s']:.2f}×) | {runs[k][0]['pairs']} |"
        )
    text = "\n".join(lines) + "\n"
    print(text)
    doc = {"level": args.level, "rounds": runs, "medians": med, "machine": machine()}
    write_report(args.out, "bench_closest", text, doc)
    return 0


if __name__ == "__main__":
    sys.exit(main())
