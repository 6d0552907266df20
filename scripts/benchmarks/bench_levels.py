"""The compiled kernels' instruction-set levels against each other: the gallop per pose, in one process.

    python scripts/benchmarks/bench_levels.py [--library NAME=PATH ...] [--rounds 21] [--pairs bundled|markers]
                                   [--no-numpy] [--out DIR]

One transfer solver of the bundled horse → camel is set up once (the bundled triangle pairs, or the
correspondence from the bundled markers); then every round transfers the 48-frame gallop once with
each library, in an order rotated every round, the library swapped in between two batches: each
level of the installed build that this CPU runs (``deftransfer._native``'s record) and each
``--library NAME=PATH``, a library compiled from the same ``_native.c`` some other way (say with
``-march=native``, as the package compiled it at run time before the kernels were built at install
time), and the numpy kernels (what runs without a library: the same solver, the compiled kernels
switched off; not with ``--no-numpy``). Alternating batch by batch in one process, the load of a
shared machine hits every library alike. Prints and writes the median per pose (wall clock, and CPU time of all threads) of each, its
ratio to the first ``--library`` (or, without one, to the level the loader chooses), and checks that
every library gives the same poses to 1e-12 of the bounding-box diagonal.

Data: the bundled horse and camel of Sumner & Popović 2004 (research use; cite the paper).
"""

from __future__ import annotations

import argparse
import ctypes
import statistics
import sys
import time
from pathlib import Path

import numpy as np

from deftransfer.devtools import write_report


def _libraries(extra: list[str]) -> tuple[dict, str]:
    """``({name: kernels}, reference name)``: the levels built that this CPU runs and the extra
    libraries, each loaded (the extra ones checked for the kernels' symbols)."""
    from deftransfer import _native as nat

    if not nat.load():
        raise SystemExit(f"bench_levels: the compiled kernels are not available ({nat.load_error})")
    record = nat.read_record(nat._HERE)
    libs = sorted(record["libraries"], key=lambda e: e["rank"])
    cpu = nat._open(nat._HERE, libs[0]).dt_cpu_level() if libs[0]["rank"] else 0
    out = {}
    for e in libs:
        if e["rank"] <= max(cpu, 0) or not e["rank"]:
            out[e["level"]] = nat._wrap(nat._open(nat._HERE, e))
    ref = nat.level
    for spec in extra:
        name, sep, path = spec.partition("=")
        if not sep or not Path(path).is_file():
            raise SystemExit(f"bench_levels: --library {spec}: expected NAME=PATH of a library")
        lib = ctypes.CDLL(str(Path(path).resolve()))
        missing = [s for s in nat.SYMBOLS if not hasattr(lib, s)]
        if missing:
            raise SystemExit(f"bench_levels: {path} lacks {', '.join(missing[:3])}")
        out[name] = nat._wrap(lib)
        if ref == nat.level:
            ref = name
    return out, ref


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--library", action="append", default=[], metavar="NAME=PATH")
    ap.add_argument("--rounds", type=int, default=21)
    ap.add_argument("--pairs", choices=("bundled", "markers"), default="bundled")
    ap.add_argument("--no-numpy", action="store_true", help="leave out the numpy kernels")
    ap.add_argument("--out", type=Path, default=Path("out"))
    args = ap.parse_args(argv)

    from deftransfer import _native as nat
    from deftransfer import datasets
    from deftransfer import geometry as geo
    from deftransfer.transfer import DeformationTransfer

    libs, ref = _libraries(args.library)
    h, c = datasets.load_horse(), datasets.load_camel()
    if args.pairs == "markers":
        from deftransfer.correspondence import compute_correspondence
        from deftransfer.markers import read_markers

        M = read_markers(datasets.marker_path("Golevka/horse_camel.cons"))
        pairs = compute_correspondence(h.V, h.F, c.V, c.F, M).pairs
    else:
        pairs = datasets.triangle_pairs_horse_camel()
    X = np.array(h.gallop)
    dt = DeformationTransfer(h.V, h.F, c.V, c.F, pairs)
    if not args.no_numpy:
        libs["numpy"] = None
    names = list(libs)
    wall: dict = {n: [] for n in names}
    cpu: dict = {n: [] for n in names}
    poses = {}
    loaded = nat._KERNELS

    def use(n):  # the library of n, or none (the numpy kernels: nat.enabled() False)
        nat._KERNELS, nat._FAILED = libs[n], libs[n] is None

    try:
        for n in names:  # one batch each first: not timed (the first batch of a library)
            use(n)
            poses[n] = dt.transfer(X)
        for r in range(args.rounds):
            for n in names[r % len(names) :] + names[: r % len(names)]:
                use(n)
                t, p = time.perf_counter(), time.process_time()
                dt.transfer(X)
                wall[n].append(1000 * (time.perf_counter() - t) / X.shape[0])
                cpu[n].append(1000 * (time.process_time() - p) / X.shape[0])
    finally:
        nat._KERNELS, nat._FAILED = loaded, False
    diag = geo.bounding_box_diagonal(c.V)
    spread = {n: float(np.abs(poses[n] - poses[ref]).max() / diag) for n in names}
    med = {n: {"wall_ms": statistics.median(wall[n]), "cpu_ms": statistics.median(cpu[n])} for n in names}
    rows = [
        f"Per pose of the 48-frame gallop, medians of {args.rounds} batches per library alternating in one "
        f"process; ratios to {ref}.",
        "",
        "| library | per pose | ratio | CPU per pose | ratio | poses vs the reference (÷ diagonal) |",
        "|---|---|---|---|---|---|",
    ]
    for n in names:
        m = med[n]
        rows.append(
            f"| {n}{' (chosen by the loader)' if n == nat.level else ''} | {m['wall_ms']:.3f} ms | "
            f"{m['wall_ms'] / med[ref]['wall_ms']:.3f} | {m['cpu_ms']:.3f} ms | "
            f"{m['cpu_ms'] / med[ref]['cpu_ms']:.3f} | {spread[n]:.1e} |"
        )
    table = "\n".join(rows)
    print(table)
    write_report(
        args.out,
        "bench_levels",
        table + "\n",
        {
            "rounds": args.rounds,
            "reference": ref,
            "wall_ms": wall,
            "cpu_ms": cpu,
            "median": med,
            "spread": spread,
        },
    )
    return 0 if max(spread.values()) <= 1e-12 else 1


if __name__ == "__main__":
    sys.exit(main())
