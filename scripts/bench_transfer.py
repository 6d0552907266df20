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

With ``--robust``: the steady state per pose with the robust source-gradient check on and off, the
two solvers built once and run in turn (on, off, on, ...), medians over ``--repeats`` (at least 9),
with the replacements counted; writes ``bench_robust.json`` and ``bench_robust.md``.

With ``--kernels``: each kernel of ``deftransfer._kernels`` against the plain numpy computation it
replaces, and each compiled kernel of ``deftransfer._native`` (where it is built) against the numpy
or CHOLMOD code it replaces, on a 12-pose chunk and on the whole batch, on the same gallop and
camel, interleaved (plain, kernel, plain, ...), medians over ``--repeats`` (at least 5); writes
``bench_kernels.json`` and ``bench_kernels.md``.

Data: the bundled horse and camel of Sumner & Popović 2004 (research use; cite the paper).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from _report import write_report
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
        "assembly_s": dt.report.assembly_s,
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


def _interleaved(fns: dict, repeats: int) -> dict:
    """Median seconds of each callable, run in turn ``repeats`` times (after one warm-up call each)."""
    for f in fns.values():
        f()
    t = {k: [] for k in fns}
    for _ in range(repeats):
        for k, f in fns.items():
            t0 = time.perf_counter()
            f()
            t[k].append(time.perf_counter() - t0)
    return {k: float(np.median(v)) for k, v in t.items()}


def robust_cost(pairs_file: str, repeats: int) -> dict:
    """Per-pose steady state of the gallop transfer with the robust check on and off, interleaved."""
    from deftransfer import datasets
    from deftransfer.transfer import DeformationTransfer

    h, c = datasets.load_horse(), datasets.load_camel()
    P = np.load(pairs_file, allow_pickle=False)["pairs"]
    X = np.array(h.gallop)
    dts = {on: DeformationTransfer(h.V, h.F, c.V, c.F, P, robust=on) for on in (True, False)}
    t = _interleaved({on: (lambda dt=dt: dt.transfer(X)) for on, dt in dts.items()}, max(9, repeats))
    return {
        "n_poses": int(X.shape[0]),
        "per_pose_on_s": t[True] / X.shape[0],
        "per_pose_off_s": t[False] / X.shape[0],
        "ratio": t[True] / t[False],
        "replaced": dts[True].last_replaced.tolist(),
        "repeats": max(9, repeats),
    }


def _write_robust(args, r: dict) -> int:

    text = "\n".join(
        [
            "# Robust source gradients: their cost on the 48-frame gallop → camel",
            "",
            f"Steady state per pose, the two solvers run in turn, medians of {r['repeats']} batches of "
            f"{r['n_poses']}. Machine: {platform.machine()}, {platform.python_version()}, {os.cpu_count()} cores.",
            "",
            "| robust | per pose | on ÷ off | gradients replaced (all poses) |",
            "|---|---|---|---|",
            f"| on | {r['per_pose_on_s'] * 1000:.3f} ms | {r['ratio']:.3f} | {sum(r['replaced'])} |",
            f"| off | {r['per_pose_off_s'] * 1000:.3f} ms | 1 | – |",
        ]
    )
    print(text)
    write_report(args.out, "bench_robust", text + "\n", {"pairs": args.pairs, **r})
    return 0


def kernels(pairs_file: str, repeats: int) -> list[dict]:
    """Each kernel against its plain counterpart on the 48-frame gallop onto the camel."""
    from deftransfer import _kernels as kn
    from deftransfer import datasets
    from deftransfer import geometry as geo
    from deftransfer.transfer import DeformationTransfer

    h, c = datasets.load_horse(), datasets.load_camel()
    P = np.load(pairs_file, allow_pickle=False)["pairs"]
    X = np.array(h.gallop)
    T, n_s, F = X.shape[0], X.shape[1], h.F
    dt = DeformationTransfer(h.V, h.F, c.V, c.F, P)
    XE = np.empty((n_s + F.shape[0], 3, T))

    def stacked_plain():  # pose-major offsets, then one transposition of [X; E]
        E = geo.fourth_vertex_offsets(X, F)
        return np.ascontiguousarray(np.concatenate([X, E], axis=1).transpose(1, 2, 0))

    def stacked_vm():
        XE[:n_s] = X.transpose(1, 2, 0)
        XE[n_s:] = kn.fourth_vertex_offsets_vm(XE[:n_s], F)

    def stacked_blocked():
        XE[:n_s] = X.transpose(1, 2, 0)
        kn.fourth_vertex_offsets_blocked(XE[:n_s], F, XE[n_s:])

    def stacked_cm():
        XE[:n_s] = X.transpose(1, 2, 0)
        kn.fourth_vertex_offsets_cm(X, F, XE[n_s:])

    sysm, n_t = dt.system, c.V.shape[0]
    Y = dt.solve(dt.rhs(X))
    rows = np.flatnonzero(sysm.unknowns[sysm.free] < n_t)
    verts = sysm.unknowns[sysm.free][rows]
    rn = kn.runs(rows, verts)
    Xt = np.zeros((n_t, 3 * T))
    Xt[verts] = Y[rows]
    out = np.empty((T, n_t, 3))

    def pose_plain():
        out[...] = Xt.reshape(n_t, 3, T).transpose(2, 0, 1)
        return bool(np.isfinite(Xt).all())

    cases = [
        (
            "fourth vertices + vertex-major [X; E]",
            "pose-major, one transposition",
            stacked_plain,
            "vertex-major, one thread",
            stacked_vm,
        ),
        (
            "fourth vertices + vertex-major [X; E]",
            "pose-major, one transposition",
            stacked_plain,
            "vertex-major, blocks on threads",
            stacked_blocked,
        ),
        (
            "fourth vertices + vertex-major [X; E]",
            "vertex-major, blocks on threads",
            stacked_blocked,
            "coordinate-major, blocks on threads",
            stacked_cm,
        ),
        (
            "scatter of the solution",
            "fancy-indexed copy",
            lambda: Xt.__setitem__(verts, Y[rows]),
            f"{0 if rn is None else len(rn)} run(s) of slice copies",
            lambda: kn.scatter_rows(Xt, verts, Y, rows, rn),
        ),
        (
            "transposition to (T, n, 3) + finiteness",
            "one strided copy + isfinite",
            pose_plain,
            "256-row blocks",
            lambda: kn.pose_major(Xt, out),
        ),
    ]
    cases += _native_cases(dt, X, P)
    res = []
    for name, pn, pf, kname, kf in cases:
        t = _interleaved({"plain": pf, "kernel": kf}, max(5, repeats))
        res.append(
            {
                "kernel": name,
                "plain": pn,
                "variant": kname,
                "plain_s": t["plain"],
                "kernel_s": t["kernel"],
                "speedup": t["plain"] / t["kernel"],
                "n_unknowns": sysm.n_unknowns,
                "n_poses": T,
            }
        )
    return res


def _native_cases(dt, X, P) -> list:
    """The compiled kernels (deftransfer._native) against the numpy / CHOLMOD code they replace, on
    one chunk of 12 poses (what each of the two threads runs on the camel) and on the whole batch;
    none where the kernels are not built."""
    import deftransfer.transfer as tr
    from deftransfer import _native
    from deftransfer.transfer import DeformationTransfer

    k = _native.kernels()
    if k is None:
        return []
    h, c = _datasets()
    f = dt._factor_for(dt._held)
    Xc = X[:12]
    XE = dt._stacked(Xc)
    R = tr._rhs(XE, f.B, f.b0, f.native)
    Y = f.fac.solve(R, split=False)
    out = np.empty((12, c.V.shape[0], 3))
    cf = f.fac._cholmod
    simp = cf._simplicial
    idx = np.zeros(0, np.int64)
    Xs = XE.reshape(XE.shape[0], -1)

    def numpy_stacked():
        XE[: X.shape[1]] = Xc.transpose(1, 2, 0)
        kn_cm(Xc, dt.F_src, XE[X.shape[1] :])

    def solve2():
        cf._simplicial = None
        try:
            f.fac.solve(R, split=False)
        finally:
            cf._simplicial = simp

    def numpy_finish():
        real = _native.kernels
        _native.kernels = lambda: None
        try:
            dt._finish(f, idx, out, (0, 12), (XE, None), Y)
        finally:
            _native.kernels = real

    def numpy_batch():
        os.environ[_native.ENV] = "0"
        try:
            ref.transfer(X)
        finally:
            os.environ.pop(_native.ENV)

    from deftransfer._kernels import fourth_vertex_offsets_cm as kn_cm

    os.environ[_native.ENV] = "0"
    ref = DeformationTransfer(h.V, h.F, c.V, c.F, P)
    os.environ.pop(_native.ENV)
    chunk = "a 12-pose chunk"
    return [
        (f"[X; E] of {chunk}", "numpy, coordinate-major blocks on threads", numpy_stacked,
         "compiled, one thread", lambda: dt._stacked(Xc)),
        (f"right-hand side B [X; E] of {chunk}", "scipy CSR product", lambda: f.B @ Xs,
         "compiled, one thread", lambda: tr._rhs(XE, f.B, f.b0, f.native)),
        (f"back-substitution of {chunk} (36 columns, one thread)", "CHOLMOD's cholmod_solve2", solve2,
         "compiled row-block solve", lambda: f.fac.solve(R, split=False)),
        (f"finish of {chunk}", "numpy, one pass", numpy_finish,
         "compiled", lambda: dt._finish(f, idx, out, (0, 12), (XE, None), Y)),
        ("the whole 48-pose batch", "numpy kernels, CHOLMOD's solve, chunks overlapped", numpy_batch,
         "compiled kernels, 4 chunks on 2 threads", lambda: dt.transfer(X)),
    ]  # fmt: skip


def _datasets():
    from deftransfer import datasets

    return datasets.load_horse(), datasets.load_camel()


def _run_child(args: list[str]) -> dict:
    out = subprocess.run([sys.executable, __file__, *args], check=True, capture_output=True, text=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, default=Path("out"))
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--naive-poses", type=int, default=5, help="poses timed for the naive baseline")
    ap.add_argument("--pairs", choices=("markers", "bundled"), default="markers")
    ap.add_argument("--kernels", action="store_true", help="time each kernel against its plain counterpart")
    ap.add_argument(
        "--robust", action="store_true", help="time the robust check: on against off, interleaved"
    )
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
    if args.kernels:
        return _write_kernels(args, kernels(str(pairs_file), args.repeats))
    if args.robust:
        return _write_robust(args, robust_cost(str(pairs_file), args.repeats))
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
    write_report(
        args.out,
        "bench_transfer",
        text,
        {"pairs": args.pairs, "n_pairs": int(P.shape[0]), "rows": rows, "naive": base},
    )
    return 0


def _write_kernels(args, res: list[dict]) -> int:

    lines = [
        "# Kernels against their plain computations: 48-frame gallop → camel",
        "",
        f"Interleaved, medians of {max(5, args.repeats)} runs; times for the whole batch of "
        f"{res[0]['n_poses']} poses ({res[0]['n_unknowns']} unknowns), or for the chunk the row names. "
        f"Machine: {platform.machine()}, {platform.python_version()}, {os.cpu_count()} cores.",
        "",
        "| step | plain | time | kernel | time | plain ÷ kernel |",
        "|---|---|---|---|---|---|",
    ]
    for r in res:
        lines.append(
            f"| {r['kernel']} | {r['plain']} | {r['plain_s'] * 1000:.2f} ms | {r['variant']} | "
            f"{r['kernel_s'] * 1000:.2f} ms | {r['speedup']:.2f} |"
        )
    text = "\n".join(lines) + "\n"
    print(text)
    write_report(
        args.out, "bench_kernels", text, {"pairs": args.pairs, "repeats": max(5, args.repeats), "rows": res}
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
