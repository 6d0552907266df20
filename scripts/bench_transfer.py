"""Benchmark the transfer: the 48-frame horse gallop onto the camel.

    python scripts/bench_transfer.py [--out DIR] [--repeats N] [--pairs markers|bundled]

For every formulation and every available Cholesky backend, in a fresh process each (so that peak
memory is that configuration's own): setup (assembly + factorization) and the per-pose time amortized
over the 48-frame batch on a set-up solver (source vertex arrays to target vertex arrays: gradients,
right-hand side, back-substitution; no file I/O), the first batch of a freshly built solver apart, as
medians over ``--repeats`` runs, and the peak resident memory.
In the same run, a naive baseline rebuilds and refactors the system for every pose (scipy SuperLU),
and the table gives each configuration's speed-up against it. Writes ``bench_transfer.json`` and
``bench_transfer.md``.

Data: the bundled horse and camel of Sumner & Popović 2004 (research use; cite the paper).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
from pathlib import Path

import numpy as np

from bench import _rss_mib, time_naive, time_transfer


def _pairs(kind: str):
    from deftransfer import datasets

    if kind == "bundled":
        return datasets.triangle_pairs_horse_camel()
    from deftransfer.correspondence import compute_correspondence
    from deftransfer.markers import read_markers

    h, c = datasets.load_horse(), datasets.load_camel()
    M = read_markers(datasets.marker_path("Golevka/horse_camel.cons"))
    return compute_correspondence(h.V, h.F, c.V, c.F, M).pairs


def worker(formulation: str, backend: str, pairs_file: str, repeats: int) -> dict:
    """One configuration, in this process (timed as in scripts/bench.py: :func:`bench.time_transfer`)."""
    from deftransfer import datasets
    from deftransfer.transfer import DeformationTransfer

    h, c = datasets.load_horse(), datasets.load_camel()
    P = np.load(pairs_file, allow_pickle=False)["pairs"]
    X = np.array(h.gallop)
    r = time_transfer(
        lambda: DeformationTransfer(h.V, h.F, c.V, c.F, P, formulation=formulation, backend=backend),
        X,
        repeats,
    )
    dt = r.pop("dt")
    return {
        "formulation": formulation,
        "backend": dt.report.backend,
        "n_unknowns": dt.report.n_unknowns,
        **r,
        "peak_rss_mib": _rss_mib(),
    }


def naive(pairs_file: str, n_poses: int) -> dict:
    """Baseline: for every pose, assemble and factor the system again (scipy SuperLU), then solve."""
    from deftransfer import datasets

    h, c = datasets.load_horse(), datasets.load_camel()
    P = np.load(pairs_file, allow_pickle=False)["pairs"]
    times = time_naive(h.V, h.F, c.V, c.F, P, h.gallop[:n_poses])
    return {
        "formulation": "paper",
        "backend": "scipy (rebuild + refactor per pose)",
        "per_pose_s": float(np.median(times)),
        "per_pose_runs_s": times,
        "peak_rss_mib": _rss_mib(),
    }


def _run_child(args: list[str]) -> dict:
    out = subprocess.run([sys.executable, __file__, *args], check=True, capture_output=True, text=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, default=Path("out"))
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--naive-poses", type=int, default=5, help="poses timed for the naive baseline")
    ap.add_argument("--pairs", choices=("markers", "bundled"), default="markers")
    ap.add_argument(
        "--worker", nargs=4, metavar=("FORMULATION", "BACKEND", "PAIRS", "REPEATS"), help=argparse.SUPPRESS
    )
    ap.add_argument("--naive", nargs=2, metavar=("PAIRS", "N"), help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.worker:
        f, b, p, r = args.worker
        print(json.dumps(worker(f, b, p, int(r))))
        return 0
    if args.naive:
        print(json.dumps(naive(args.naive[0], int(args.naive[1]))))
        return 0

    from deftransfer.io import atomic_write
    from deftransfer.linalg import available_backends
    from deftransfer.transfer import FORMULATIONS

    args.out.mkdir(parents=True, exist_ok=True)
    pairs_file = args.out / "bench_pairs.npz"
    P = _pairs(args.pairs)
    with atomic_write(pairs_file, "wb") as fh:
        np.savez_compressed(fh, pairs=P)
    rows = []
    for f in FORMULATIONS:
        for b in available_backends():
            print(f"  {f} / {b} ...", file=sys.stderr, flush=True)
            rows.append(_run_child(["--worker", f, b, str(pairs_file), str(args.repeats)]))
    print("  naive baseline ...", file=sys.stderr, flush=True)
    base = _run_child(["--naive", str(pairs_file), str(args.naive_poses)])
    for r in rows:
        r["speedup_vs_naive"] = base["per_pose_s"] / r["per_pose_s"]
    lines = [
        "# Transfer benchmark: 48-frame horse gallop → camel",
        "",
        f"{P.shape[0]} triangle pairs ({args.pairs}); medians of {args.repeats} runs; per pose = the batch of 48 "
        "on a set-up solver, amortized (3 batches per run); first batch = the first batch of a freshly built "
        "solver (it also pays the first touch of its work arrays); naive = rebuild + refactor per pose "
        f"(median of {args.naive_poses} poses). "
        f"Machine: {platform.machine()}, {platform.python_version()}, {os.cpu_count()} cores.",
        "",
        "| formulation | backend | unknowns | setup (assembly + factor) | per pose | first batch, per pose | peak RSS | vs naive |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['formulation']} | {r['backend']} | {r['n_unknowns']} | {r['setup_s'] * 1000:.0f} ms | "
            f"{r['per_pose_s'] * 1000:.2f} ms | {r['first_batch_per_pose_s'] * 1000:.2f} ms | "
            f"{r['peak_rss_mib']:.0f} MiB | {r['speedup_vs_naive']:.0f}× |"
        )
    lines.append(
        f"| {base['formulation']} | {base['backend']} | – | – | {base['per_pose_s'] * 1000:.0f} ms | – | "
        f"{base['peak_rss_mib']:.0f} MiB | 1× |"
    )
    text = "\n".join(lines) + "\n"
    print(text)
    with atomic_write(args.out / "bench_transfer.md") as fh:
        fh.write(text)
    with atomic_write(args.out / "bench_transfer.json") as fh:
        json.dump(
            {"pairs": args.pairs, "n_pairs": int(P.shape[0]), "rows": rows, "naive": base}, fh, indent=2
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
