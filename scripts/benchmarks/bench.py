"""How every stage's cost grows with the mesh size: horse → camel and subdivided copies.

    python scripts/benchmarks/bench.py [--quick | --smoke] [--out DIR] [--levels 0 1 2] [--repeats N]
                                       [--correspondence-runs N] [--correspondence-only]

The benchmark of record is ``--levels 0 2 --repeats 3`` (maintainers/benchmarks.md).

Sizes: the paper's horse (16,843 faces) and camel (43,814), and copies made by midpoint subdivision
(each level ×4 faces: camel 175k and 700k). Midpoint subdivision is linear in the vertex positions,
so the same operator subdivides every gallop frame and the markers keep their vertex indices.
Every measurement runs in a fresh process, so its peak resident memory is its own. In one run:

- correspondence (markers → triangle pairs, the defaults): total time (wall clock and CPU), peak
  memory, and the parts summed over iterations (closest points, factorizations, solves) plus setup
  and matching; the medians of --correspondence-runs fresh processes (default 3), the largest peak;
  the first factorization runs on a second thread during the setup, so setup and factorizations
  overlap;
- transfer of the 48-frame gallop: assembly, factorization, and per pose (amortized over the batch,
  on a set-up solver; the first batch of a fresh solver separately) with the solver's own read-out
  of its stages (``DeformationTransfer.last_timings``: stacking and right-hand side, back-substitution,
  finish, summed over the chunks, which may run on two threads at once); peak memory; for every formulation and backend (cholespy, CHOLMOD through cvxopt,
  libigl's min_quad_with_fixed, scipy SuperLU) at the smaller sizes, the default (gradient,
  cholmod) at the largest, all with the compiled kernels (``deftransfer._native``), and at every
  size the default once more without them (``DEFTRANSFER_NATIVE=0``): the same-run baseline;
- a naive baseline at the paper's size: rebuild and refactor for every pose (scipy SuperLU);
- the limit: nonzeros and bytes of the Cholesky factor (CHOLMOD through cvxopt reports it) and the
  time to stream that many bytes from memory once, next to the back-substitution per right-hand side;
- growth exponents k of time ∝ faces^k (least squares on log-log) per stage.

Writes ``bench.json`` and ``bench.md`` to --out. Medians over --repeats. ``--quick``: levels 0 and 1,
one repeat, the default backend only; ``--smoke``: level 0, one run of each kind, the default backend and
kernels only, a short correspondence schedule (the test suite's run). Data: Sumner & Popović 2004.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from deftransfer.devtools import benchmark_meshes, growth_exponent, machine, say, time_transfer, write_report
from deftransfer.utils import peak_rss_mib


def _data(level: int, with_poses: bool):
    b = benchmark_meshes(level, with_poses)
    return b.V_src, b.F_src, b.V_tgt, b.F_tgt, b.markers, b.gallop


def job_correspond(level: int, out_pairs: str, short: int = 0) -> dict:
    """One correspondence from the markers (the defaults; with ``short``, two closest-point weights
    and one solve each, the smoke run's)."""
    from deftransfer.correspondence import CorrespondenceParams, compute_correspondence

    Vs, Fs, Vt, Ft, M, _ = _data(level, False)
    base = peak_rss_mib()
    params = CorrespondenceParams(w_C=(1.0, 1000.0), resolves=1) if short else None
    cpu = time.process_time()
    res = compute_correspondence(Vs, Fs, Vt, Ft, M, params)
    cpu = time.process_time() - cpu
    np.save(out_pairs, res.pairs)
    it = res.iterations
    return {
        "level": level,
        "faces_src": int(Fs.shape[0]),
        "faces_tgt": int(Ft.shape[0]),
        "time_s": res.time_s,
        "cpu_s": cpu,
        "setup_s": res.timings["setup_s"],
        "closest_s": float(sum(s.closest_s for s in it)),
        "factor_s": float(sum(s.factor_s for s in it)),
        "solve_s": float(sum(s.solve_s for s in it)),
        "match_s": res.timings["match_s"],
        "n_solves": len(it),
        "coverage_target": res.coverage_target,
        "peak_rss_mib": peak_rss_mib(),
        "data_rss_mib": base,
    }


#: The times of a correspondence run, of which :func:`correspond_runs` reports the medians.
_CORRESPOND_TIMES = ("time_s", "cpu_s", "setup_s", "closest_s", "factor_s", "solve_s", "match_s")


def correspond_runs(level: int, out_pairs: str, runs: int, short: bool = False) -> dict:
    """:func:`job_correspond` in ``runs`` fresh processes, one after the other: the medians of the
    times, the largest peak memory, and every run's total (``time_all_s``)."""
    rs = [_child("correspond", level, out_pairs, int(short)) for _ in range(max(1, runs))]
    med = {k: float(np.median([r[k] for r in rs])) for k in _CORRESPOND_TIMES}
    peak = max(r["peak_rss_mib"] for r in rs)
    return {**rs[0], **med, "peak_rss_mib": peak, "runs": len(rs), "time_all_s": [r["time_s"] for r in rs]}


def job_transfer(level: int, pairs_file: str, formulation: str, backend: str, repeats: int) -> dict:
    from deftransfer.linalg import CholeskyFactor
    from deftransfer.transfer import DeformationTransfer

    Vs, Fs, Vt, Ft, _, X = _data(level, True)
    P = np.load(pairs_file, allow_pickle=False)
    r = time_transfer(
        lambda: DeformationTransfer(Vs, Fs, Vt, Ft, P, formulation=formulation, backend=backend), X, repeats
    )
    dt = r.pop("dt")
    # Factorization alone, once more on the assembled matrix.
    K = dt.system.anchored()
    t = time.perf_counter()
    CholeskyFactor(K, dt.report.backend)
    factor_only = time.perf_counter() - t
    return {
        "level": level,
        "faces_tgt": int(Ft.shape[0]),
        "formulation": formulation,
        "backend": dt.report.backend,
        "kernels": dt.report.kernels,
        "n_unknowns": dt.report.n_unknowns,
        "nnz_K": int(K.nnz),
        **r,
        "factor_s": factor_only,
        "assembly_s": r["setup_s"] - factor_only,
        "n_poses": int(X.shape[0]),
        "peak_rss_mib": peak_rss_mib(),
    }


def time_naive(Vs, Fs, Vt, Ft, P, X) -> list[float]:
    """The naive baseline: for every pose of X, assemble and factor the system again (paper
    formulation, scipy SuperLU), then solve; the time of each pose."""
    from deftransfer.transfer import DeformationTransfer

    times = []
    for Xi in X:
        t = time.perf_counter()
        DeformationTransfer(Vs, Fs, Vt, Ft, P, formulation="paper", backend="scipy").transfer(Xi)
        times.append(time.perf_counter() - t)
    return times


def job_naive(level: int, pairs_file: str, n_poses: int) -> dict:
    Vs, Fs, Vt, Ft, _, X = _data(level, True)
    times = time_naive(Vs, Fs, Vt, Ft, np.load(pairs_file, allow_pickle=False), X[:n_poses])
    return {
        "level": level,
        "per_pose_s": float(np.median(times)),
        "runs_s": times,
        "peak_rss_mib": peak_rss_mib(),
    }


def job_cli(level: int, pairs_file: str, repeats: int, out_dir: str) -> dict:
    """The CLI on the gallop: ``deftransfer transfer corr.npz gallop.npz -o out.npz --stats s.json``,
    each run a fresh process; its own ``factor_s`` and ``per_pose_s`` and the whole command's wall
    clock, medians over ``repeats`` runs. The inputs are written once into ``out_dir``."""
    from deftransfer.io import save_correspondence, write_sequence

    Vs, Fs, Vt, Ft, _, X = _data(level, True)
    d = Path(out_dir)
    d.mkdir(parents=True, exist_ok=True)
    corr, seq, stats, res = d / "corr.npz", d / "gallop.npz", d / "stats.json", d / "out.npz"
    save_correspondence(corr, Vs, Fs, Vt, Ft, np.load(pairs_file, allow_pickle=False), {})
    write_sequence(seq, X, Fs)
    runs = []
    for _ in range(repeats):
        cmd = [sys.executable, "-m", "deftransfer", "transfer", str(corr), str(seq), "-o", str(res)]
        t = time.perf_counter()
        subprocess.run([*cmd, "--stats", str(stats), "--overwrite", "-q"], check=True, capture_output=True)
        wall = time.perf_counter() - t
        st = json.loads(stats.read_text())
        runs.append({"command_s": wall, "factor_s": st["factor_s"], "per_pose_s": st["per_pose_s"]})
    for f in (corr, seq, stats, res):
        f.unlink(missing_ok=True)
    med = {k: float(np.median([r[k] for r in runs])) for k in runs[0]}
    return {"level": level, "faces_tgt": int(Ft.shape[0]), "n_poses": int(X.shape[0]), **med, "runs": runs}


def job_limit(level: int, pairs_file: str) -> dict:
    """Size of the transfer's Cholesky factor (the cholmod backend: CHOLMOD's AMD ordering, its own
    choice of a simplicial or supernodal factor) and the time to stream the stored entries once."""
    from deftransfer.linalg import CholeskyFactor
    from deftransfer.transfer import DeformationTransfer

    Vs, Fs, Vt, Ft, _, _ = _data(level, False)
    P = np.load(pairs_file, allow_pickle=False)
    dt = DeformationTransfer(Vs, Fs, Vt, Ft, P, backend="cholmod")
    K = dt.system.anchored()
    # The factor's size has no public read-out yet: the one private read of the benchmarks (it
    # fails loudly, in tests/test_scripts.py, when the backend changes).
    st = CholeskyFactor(K, "cholmod").structure()
    nnz = st["nnz_L"]
    nbytes = st["stored"] * 12  # a double and an int32 row index per stored entry
    buf = np.ones(nbytes // 8)
    ts = []
    for _ in range(7):
        t = time.perf_counter()
        buf.sum()
        ts.append(time.perf_counter() - t)
    stream = float(np.median(ts))
    return {
        "level": level,
        "n": int(K.shape[0]),
        "nnz_L": int(nnz),
        "stored": int(st["stored"]),
        "supernodal": st["supernodal"],
        "factor_mib": nbytes / 2**20,
        "stream_once_s": stream,
        "bandwidth_gib_s": nbytes / stream / 2**30,
    }


# ---------------------------------------------------------------------------------------------------
#: The environment variable that switches the compiled kernels off (docs/performance.md).
NATIVE_ENV = "DEFTRANSFER_NATIVE"


def _child(*args, env: dict | None = None) -> dict:
    cmd = [sys.executable, os.path.abspath(__file__), "--job", *map(str, args)]
    out = subprocess.run(cmd, check=True, capture_output=True, text=True, env={**os.environ, **(env or {})})
    return json.loads(out.stdout.strip().splitlines()[-1])


#: The issue's goals for the transfer: (what, faces of the target, key of the row, limit in seconds).
GOALS = (
    ("per pose, 48-frame gallop (public API)", 43814, "per_pose_s", 1.2e-3),
    ("setup = assembly + factorization", 43814, "setup_s", 0.15),
    ("per pose (701k faces)", 701024, "per_pose_s", 0.10),
    ("setup (701k faces)", 701024, "setup_s", 6.0),
)


def _goals(res: dict, default: list) -> list:
    """The table of the goals: measured against each limit (the default formulation and backend)."""
    out = ["", "## Against the goals", "", "| goal | limit | measured | met |", "|---|---|---|---|"]
    rows = [
        (what, lim, next((r[key] for r in default if r["faces_tgt"] == f), None))
        for what, f, key, lim in GOALS
    ]
    for c in res["cli"]:
        rows.append(("CLI `--stats` per_pose_s, 48 frames", 3e-3, c["per_pose_s"]))
        rows.append(("CLI `--stats` factor_s", 0.2, c["factor_s"]))
        rows.append(("CLI, whole command (fresh process: imports, reading, writing)", None, c["command_s"]))
    for what, lim, got in rows:
        if got is None:
            continue
        shown = f"{got * 1000:.2f} ms" if got < 1 else f"{got:.2f} s"
        limit = "–" if lim is None else (f"{lim * 1000:g} ms" if lim < 1 else f"{lim:g} s")
        met = "–" if lim is None else ("yes" if got <= lim else "**no**")
        out.append(f"| {what} | {limit} | {shown} | {met} |")
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, default=Path("out"))
    ap.add_argument("--quick", action="store_true", help="levels 0 and 1, one repeat, default backends only")
    ap.add_argument("--smoke", action="store_true", help="level 0, one run of each kind: does it run")
    ap.add_argument("--levels", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--naive-poses", type=int, default=3)
    ap.add_argument("--correspondence-runs", type=int, default=3, help="fresh processes per correspondence")
    ap.add_argument("--correspondence-only", action="store_true", help="skip the transfer measurements")
    ap.add_argument("--job", nargs="+", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.job:
        kind, *rest = args.job
        jobs = {
            "correspond": job_correspond,
            "transfer": job_transfer,
            "naive": job_naive,
            "limit": job_limit,
        }
        fn = {**jobs, "cli": job_cli}[kind]
        conv = [int(a) if a.lstrip("-").isdigit() else a for a in rest]
        print(json.dumps(fn(*conv)))
        return 0

    from deftransfer.linalg import available_backends, default_backend
    from deftransfer.transfer import FORMULATIONS

    levels = [0] if args.smoke else [0, 1] if args.quick else args.levels
    repeats = 1 if args.quick or args.smoke else args.repeats
    if args.smoke:
        args.correspondence_runs, args.naive_poses = 1, 1
    if repeats < 1 or args.correspondence_runs < 1 or min(levels) < 0:
        say("error: --repeats and --correspondence-runs must be at least 1, --levels at least 0")
        return 2
    args.out.mkdir(parents=True, exist_ok=True)
    res: dict = {"correspond": [], "transfer": [], "naive": [], "limit": [], "cli": []}

    for L in levels:
        pf = str(args.out / f"bench_pairs_L{L}.npy")
        say(f"level {L}: correspondence ...")
        res["correspond"].append(correspond_runs(L, pf, args.correspondence_runs, args.smoke))
        if args.correspondence_only:
            continue
        configs = [("gradient", default_backend(), "native")]
        if not (args.quick or args.smoke) and L < 2:
            configs = [(f, b, "native") for f in FORMULATIONS for b in available_backends()]
        if not args.smoke:
            configs.append(("gradient", default_backend(), "numpy"))  # the same-run baseline
        for f, b, k in configs:
            if k == "numpy" and not any(r["kernels"] == "native" for r in res["transfer"]):
                continue  # no compiled kernels: every row above is the numpy path already
            say(f"level {L}: transfer {f} / {b} / {k} kernels ...")
            env = {NATIVE_ENV: "0"} if k == "numpy" else None
            res["transfer"].append(_child("transfer", L, pf, f, b, repeats, env=env))
        say(f"level {L}: factor size ...")
        res["limit"].append(_child("limit", L, pf))
        if L == 0:
            say("level 0: the CLI on the gallop ...")
            res["cli"].append(_child("cli", 0, pf, repeats, str(args.out / "cli_L0")))
            say("level 0: naive baseline ...")
            res["naive"].append(_child("naive", 0, pf, args.naive_poses))

    best = default_backend()
    kern = "native" if any(r["kernels"] == "native" for r in res["transfer"]) else "numpy"
    default = [
        r
        for r in res["transfer"]
        if r["formulation"] == "gradient" and r["backend"] == best and r["kernels"] == kern
    ]
    faces = [r["faces_tgt"] for r in default]
    res["exponents"] = {
        "correspondence": growth_exponent(
            [r["faces_tgt"] for r in res["correspond"]], [r["time_s"] for r in res["correspond"]]
        ),
        "transfer_setup": growth_exponent(faces, [r["setup_s"] for r in default]),
        "transfer_factor": growth_exponent(faces, [r["factor_s"] for r in default]),
        "transfer_per_pose": growth_exponent(faces, [r["per_pose_s"] for r in default]),
    }
    res["machine"] = machine()

    L = ["# Benchmark: horse → camel and subdivided copies", ""]
    L += [
        f"Medians of {repeats} runs. Per pose: the 48-frame gallop as one batch on a set-up solver, amortized "
        "(3 batches per run); first batch: the first batch of a freshly built solver, which also pays the first "
        f"touch of its work arrays. {os.cpu_count()} cores.",
        "",
    ]
    L += [
        "## Correspondence (defaults)",
        "",
        f"Medians of {args.correspondence_runs} fresh processes (every run's total in bench.json); the first "
        "factorization overlaps the setup (a second thread).",
        "",
        "| target faces | source faces | total | CPU | setup | closest points | factorizations | solves | matching | solves run | peak RSS |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in res["correspond"]:
        L.append(
            f"| {r['faces_tgt']} | {r['faces_src']} | {r['time_s']:.2f} s | {r['cpu_s']:.2f} s | {r['setup_s']:.2f} s | "
            f"{r['closest_s']:.2f} s | {r['factor_s']:.2f} s | {r['solve_s']:.2f} s | {r['match_s']:.2f} s | "
            f"{r['n_solves']} | {r['peak_rss_mib']:.0f} MiB |"
        )
    L += [
        "",
        "## Transfer (48-frame gallop)",
        "",
        "Stages per pose: the solver's read-out (`last_timings`), summed over the chunks of a batch, which "
        "may run on two threads at once (so they may add up to more than the per-pose time).",
        "",
        "| target faces | formulation | backend | kernels | unknowns | setup | assembly | factorization | per pose | first batch, per pose | stack + rhs / pose | back-subst. / pose | finish / pose | peak RSS | vs naive |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    naive = res["naive"][0]["per_pose_s"] if res["naive"] else None
    for r in res["transfer"]:
        ratio = f"{naive / r['per_pose_s']:.0f}×" if naive and r["level"] == 0 else "–"
        L.append(
            f"| {r['faces_tgt']} | {r['formulation']} | {r['backend']} | {r['kernels']} | {r['n_unknowns']} | {r['setup_s'] * 1000:.0f} ms | {r['assembly_s'] * 1000:.0f} ms | "
            f"{r['factor_s'] * 1000:.0f} ms | {r['per_pose_s'] * 1000:.2f} ms | {r['first_batch_per_pose_s'] * 1000:.2f} ms | "
            f"{(r['stack_per_pose_s'] + r['rhs_per_pose_s']) * 1000:.2f} ms | "
            f"{r['solve_per_pose_s'] * 1000:.2f} ms | {r['finish_per_pose_s'] * 1000:.2f} ms | "
            f"{r['peak_rss_mib']:.0f} MiB | {ratio} |"
        )
    if naive:
        L.append(
            f"| {res['transfer'][0]['faces_tgt']} | paper | scipy, rebuild + refactor per pose | numpy | – | – | – | – | {naive * 1000:.0f} ms | – | – | – | – | {res['naive'][0]['peak_rss_mib']:.0f} MiB | 1× |"
        )
    L += [
        "",
        "## The limit: streaming the Cholesky factor",
        "",
        "| target faces | unknowns | factor | nnz(L) | stored | factor size | stream once | back-substitution per right-hand side (measured) |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r, d in zip(res["limit"], default):
        kind = "supernodal" if r["supernodal"] else "simplicial"
        L.append(
            f"| {d['faces_tgt']} | {r['n']} | {kind} | {r['nnz_L']} | {r['stored']} | {r['factor_mib']:.0f} MiB | "
            f"{r['stream_once_s'] * 1000:.2f} ms | {d['solve_per_pose_s'] / 3 * 1000:.2f} ms |"
        )
    L += _goals(res, default)
    ex = res["exponents"]
    L += ["", "## Growth exponents (time ∝ target faces^k)", "", "| stage | k |", "|---|---|"]
    L += [f"| {k} | {v:.2f} |" for k, v in ex.items()]
    text = "\n".join(L) + "\n"
    print(text)
    write_report(args.out, "bench", text, res)
    return 0


if __name__ == "__main__":
    sys.exit(main())
