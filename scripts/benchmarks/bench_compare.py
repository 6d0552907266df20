"""Copies of the package against each other, in alternating fresh processes: correspondence and transfer.

    python scripts/benchmarks/bench_compare.py --src base=DIR [--src NAME=DIR ...] [--rounds 5]
        [--level 0] [--kernels native|numpy] [--only correspond|transfer] [--poses 48] [--interleave N]
        [--smoke] [--out DIR]

A variant is a folder whose ``deftransfer`` package is imported instead of the installed one (say the
``src`` folder of a checkout of an older commit, or a copy with one tuning removed); without
``--src``, the installed package alone. Each round runs one fresh process per variant, in turn, the
order flipped every round, so that load on a shared machine hits them alike; the table gives the
medians over the rounds and their ratios to the first variant.

The inputs are made once, here, and read by every process: the benchmark's horse → camel
(:func:`deftransfer.devtools.benchmark_meshes`: ``--level`` subdivisions, each ×4 faces), the
48-frame gallop (or its first ``--poses``) and the triangle pairs of this package's correspondence
from the 107 markers, so that every variant transfers the same pairs. A process times, through the
public API only: the correspondence from the markers (wall and CPU time, all threads); the
transfer's set-up (assembly and factorization), the first batch of the process per pose and the
steady state per pose (the median of five more batches), with its CPU time and the solver's own
stage read-out (``last_timings``) where the variant has one. ``--kernels numpy`` runs every process
without the compiled kernels (``DEFTRANSFER_NATIVE=0``); ``--only`` skips the other half.
``--interleave N``: each round is one fresh process holding every variant (each imported under a
name of its own) and alternating them call by call, N calls of each (correspondences, set-ups,
steady-state batches after an untimed one; no first batch), the ratios taken call pair by call
pair: far less exposed to a shared machine's drift than separate processes, for what a process's
history does not change. ``--smoke``: one round of 4 poses, the transfer only, the pairs of a short
schedule (the test suite's run).
Writes ``bench_compare.json`` (every run) and ``bench_compare.md``.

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

import numpy as np

CORRESPOND = ("correspondence_s", "correspondence_cpu_s")
TRANSFER = (
    "setup_s",
    "setup_cpu_s",
    "first_batch_ms",
    "first_batch_cpu_ms",
    "per_pose_ms",
    "per_pose_cpu_ms",
)
PARTS = ("stack_ms", "rhs_ms", "solve_ms", "finish_ms")


def worker(inputs: str, only: str | None) -> dict:
    """One variant, in this process: the times of :data:`CORRESPOND` and :data:`TRANSFER` (only the
    public API: this may be an older copy of the package)."""
    from deftransfer.correspondence import compute_correspondence
    from deftransfer.transfer import DeformationTransfer

    d = np.load(inputs, allow_pickle=False)
    Vs, Fs, Vt, Ft, M, X, P = (
        d[k] for k in ("V_src", "F_src", "V_tgt", "F_tgt", "markers", "gallop", "pairs")
    )
    res: dict = {"package": __import__("deftransfer").__file__}
    if only != "transfer":
        t, c = time.perf_counter(), time.process_time()
        pairs = compute_correspondence(Vs, Fs, Vt, Ft, M).pairs
        res.update(correspondence_s=time.perf_counter() - t, correspondence_cpu_s=time.process_time() - c)
        res["same_pairs"] = bool(np.array_equal(pairs, P))
    if only == "correspond":
        return res
    t, c = time.perf_counter(), time.process_time()
    dt = DeformationTransfer(Vs, Fs, Vt, Ft, P)
    res.update(setup_s=time.perf_counter() - t, setup_cpu_s=time.process_time() - c)
    T = X.shape[0]
    t, c = time.perf_counter(), time.process_time()
    Y = dt.transfer(X)  # the first batch of the process: not the steady state
    res["first_batch_ms"] = 1000 * (time.perf_counter() - t) / T
    res["first_batch_cpu_ms"] = 1000 * (time.process_time() - c) / T
    wall, cpu, parts = [], [], {k: [] for k in PARTS}
    for _ in range(5):
        t, c = time.perf_counter(), time.process_time()
        dt.transfer(X)
        wall.append(time.perf_counter() - t)
        cpu.append(time.process_time() - c)
        lt = getattr(dt, "last_timings", None)
        for k in PARTS if lt is not None else ():
            parts[k].append(getattr(lt, k.replace("_ms", "_s")))
    res.update(
        per_pose_ms=1000 * statistics.median(wall) / T, per_pose_cpu_ms=1000 * statistics.median(cpu) / T
    )
    res.update({k: 1000 * statistics.median(v) / T for k, v in parts.items() if v})
    res["result_digest"] = float(np.abs(Y).sum())  # the same pairs and poses: the same result
    return res


def _import_copy(alias: str, folder: str):
    """``folder/deftransfer`` imported as the package ``alias`` (its own modules and state, beside
    any other copy in this process; the package imports itself only relatively)."""
    import importlib
    import importlib.util

    init = Path(folder) / "deftransfer" / "__init__.py"
    spec = importlib.util.spec_from_file_location(alias, init, submodule_search_locations=[str(init.parent)])
    pkg = importlib.util.module_from_spec(spec)
    sys.modules[alias] = pkg
    spec.loader.exec_module(pkg)
    return importlib.import_module(f"{alias}.transfer"), importlib.import_module(f"{alias}.correspondence")


def _timed(fn) -> tuple[object, float, float]:
    t, c = time.perf_counter(), time.process_time()
    out = fn()
    return out, time.perf_counter() - t, time.process_time() - c


def worker_interleaved(inputs: str, only: str | None, repeats: int, folders: list[tuple[str, str]]) -> dict:
    """Every variant in this one process, alternating call by call (the order flipped every
    repetition): per repetition, a correspondence of each, a set-up of each, a batch of each on its
    set-up solver (after an untimed first one), after one untimed repetition (a process's first
    calls pay for its thread pools, caches and fresh memory). Per variant, one record per timed
    repetition."""
    d = np.load(inputs, allow_pickle=False)
    Vs, Fs, Vt, Ft, M, X, P = (
        d[k] for k in ("V_src", "F_src", "V_tgt", "F_tgt", "markers", "gallop", "pairs")
    )
    mods = {name: _import_copy(f"_bench_variant_{i}", folder) for i, (name, folder) in enumerate(folders)}
    dts: dict = {}
    out: dict[str, list[dict]] = {n: [] for n in mods}
    T = X.shape[0]
    for r in range(-1, repeats):  # repetition -1: untimed
        order = list(mods) if r % 2 == 0 else list(mods)[::-1]
        rec: dict[str, dict] = {n: {} for n in mods}
        for n in order if only != "transfer" else ():
            corr = mods[n][1]
            _, w, c = _timed(lambda corr=corr: corr.compute_correspondence(Vs, Fs, Vt, Ft, M))
            rec[n].update(correspondence_s=w, correspondence_cpu_s=c)
        for n in order if only != "correspond" else ():
            tr = mods[n][0]
            dts.pop(n, None)  # the previous solver freed first, in every variant alike
            dts[n], w, c = _timed(lambda tr=tr: tr.DeformationTransfer(Vs, Fs, Vt, Ft, P))
            rec[n].update(setup_s=w, setup_cpu_s=c)
        for n in order if only != "correspond" else ():
            dts[n].transfer(X)  # the new solver's first batch, untimed: the steady state next
            _, w, c = _timed(lambda n=n: dts[n].transfer(X))
            rec[n].update(per_pose_ms=1000 * w / T, per_pose_cpu_ms=1000 * c / T)
            lt = getattr(dts[n], "last_timings", None)
            rec[n].update(
                {k: 1000 * getattr(lt, k.replace("_ms", "_s")) / T for k in PARTS if lt is not None}
            )
        for n in mods if r >= 0 else ():
            out[n].append(rec[n])
    return out


def make_inputs(path: Path, level: int, n_poses: int, short: bool = False) -> int:
    """The inputs every process reads (see the module docstring) in ``path``; the number of pairs.
    With ``short``, the pairs of a short correspondence schedule (the smoke run's)."""
    from deftransfer.correspondence import CorrespondenceParams, compute_correspondence
    from deftransfer.devtools import benchmark_meshes
    from deftransfer.io import atomic_write

    b = benchmark_meshes(level)
    params = CorrespondenceParams(w_C=(1.0, 1000.0), resolves=1) if short else None
    P = compute_correspondence(b.V_src, b.F_src, b.V_tgt, b.F_tgt, b.markers, params).pairs
    arrays = dict(V_src=b.V_src, F_src=b.F_src, V_tgt=b.V_tgt, F_tgt=b.F_tgt, markers=b.markers, pairs=P)
    with atomic_write(path, "wb") as fh:
        np.savez(fh, gallop=b.gallop[:n_poses], **arrays)
    return int(P.shape[0])


def _run(src: str | None, inputs: Path, only: str | None, kernels: str, extra: tuple = ()):
    env = dict(os.environ)
    if src is not None:
        env["PYTHONPATH"] = os.pathsep.join([src, env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    if kernels == "numpy":
        env["DEFTRANSFER_NATIVE"] = "0"
    cmd = [sys.executable, __file__, "--worker", str(inputs), *(["--only", only] if only else []), *extra]
    out = subprocess.run(cmd, env=env, capture_output=True, text=True)
    if out.returncode:
        raise RuntimeError(f"{' '.join(cmd)} failed:\n{out.stderr}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def ratios(runs: dict[str, list[dict]], names: list[str], metrics: list[str]) -> dict:
    """Per variant and metric, the ratio to the first variant in each round, as (median, lowest
    quartile, highest quartile) over the rounds: a round's processes ran close together, so its
    ratio is less exposed to the machine's drift than the ratio of the medians."""
    ref, out = names[0], {}
    for n in names[1:]:
        out[n] = {}
        for k in metrics:
            r = [a[k] / b[k] for a, b in zip(runs[n], runs[ref]) if k in a and b.get(k)]
            if r:
                out[n][k] = tuple(float(x) for x in np.percentile(r, [50, 25, 75]))
    return out


def _table(names: list[str], med: dict, rat: dict, metrics: list[str]) -> str:
    rows = ["| variant | " + " | ".join(metrics) + " |", "|---|" + "---|" * len(metrics)]
    for n in names:
        cells = []
        for k in metrics:
            v = med[n].get(k)
            cell = "–" if v is None else (f"{v:.3f} s" if k.endswith("_s") else f"{v:.3f} ms")
            if v is not None and k in rat.get(n, {}):
                m, lo, hi = rat[n][k]
                cell += f" ({m:.3f}× [{lo:.2f}–{hi:.2f}])"
            cells.append(cell)
        rows.append(f"| {n} | " + " | ".join(cells) + " |")
    return "\n".join(rows)


def _variants(specs: list[str]) -> list[tuple[str, str | None]] | None:
    if not specs:
        return [("installed", None)]
    out = []
    for spec in specs:
        name, sep, folder = spec.partition("=")
        if not sep or not name or not (Path(folder) / "deftransfer" / "__init__.py").is_file():
            print(f"error: --src {spec}: expected NAME=DIR with DIR/deftransfer a package", file=sys.stderr)
            return None
        out.append((name, str(Path(folder).resolve())))
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--src", action="append", default=[], metavar="NAME=DIR", help="a variant (repeatable)")
    ap.add_argument("--rounds", type=int, default=5, help="fresh processes per variant (median reported)")
    ap.add_argument("--level", type=int, default=0, help="midpoint subdivisions of horse and camel")
    ap.add_argument("--kernels", choices=("native", "numpy"), default="native")
    ap.add_argument("--only", choices=("correspond", "transfer"))
    ap.add_argument("--poses", type=int, default=48, help="gallop frames per batch (at most 48)")
    ap.add_argument("--smoke", action="store_true", help="one round of 4 poses, the transfer only")
    ap.add_argument(
        "--interleave",
        type=int,
        metavar="N",
        help="every variant in each round's one process, alternating call by call, N calls each",
    )
    ap.add_argument("--out", type=Path, default=Path("out"))
    ap.add_argument("--worker", metavar="INPUTS", help=argparse.SUPPRESS)
    ap.add_argument("--variants", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.worker and args.variants:
        folders = [tuple(v.split("=", 1)) for v in args.variants.split(os.pathsep)]
        print(json.dumps(worker_interleaved(args.worker, args.only, args.interleave, folders)))
        return 0
    if args.worker:
        print(json.dumps(worker(args.worker, args.only)))
        return 0
    # The package of this process (devtools), not a variant's: imported only here.
    from deftransfer.devtools import machine, say, write_report

    if args.smoke:
        args.rounds, args.poses, args.only = 1, 4, "transfer"
    variants = _variants(args.src)
    if variants is None or (args.interleave and variants[0][1] is None):
        if variants is not None:
            say("error: --interleave needs every variant given as --src NAME=DIR")
        return 2
    if not 1 <= args.poses <= 48 or args.level < 0 or args.rounds < 1:
        print("error: --poses must be 1..48, --level ≥ 0, --rounds ≥ 1", file=sys.stderr)
        return 2
    args.out.mkdir(parents=True, exist_ok=True)
    inputs = args.out / f"bench_compare_inputs_L{args.level}.npz"
    say(f"inputs: level {args.level}, {args.poses} poses ...")
    n_pairs = make_inputs(inputs, args.level, args.poses, args.smoke)
    runs: dict[str, list[dict]] = {n: [] for n, _ in variants}
    for r in range(args.rounds):
        if args.interleave:  # one process, every variant in it: one record per call
            spec = os.pathsep.join(f"{n}={f}" for n, f in variants)
            got = _run(
                None,
                inputs,
                args.only,
                args.kernels,
                ("--interleave", str(args.interleave), "--variants", spec),
            )
            for name, recs in got.items():
                runs[name] += recs
            say(f"round {r + 1}: {sum(len(v) for v in got.values())} calls")
            continue
        for name, src in variants if r % 2 == 0 else variants[::-1]:
            runs[name].append(_run(src, inputs, args.only, args.kernels))
            shown = {k: v for k, v in runs[name][-1].items() if isinstance(v, float)}
            say(f"round {r + 1} {name}: " + ", ".join(f"{k} {v:.4g}" for k, v in shown.items()))
    inputs.unlink()
    names = [n for n, _ in variants]
    metrics = [k for k in (*CORRESPOND, *TRANSFER, *PARTS) if any(k in x for n in names for x in runs[n])]
    med = {
        n: {k: statistics.median(x[k] for x in runs[n]) for k in metrics if all(k in x for x in runs[n])}
        for n in names
    }
    head = (
        f"# Variants: {', '.join(names)}\n\n"
        f"Level {args.level}, {args.poses} poses, {args.kernels} kernels, {n_pairs} pairs; medians of "
        + (
            f"{args.rounds} fresh processes, each holding every variant and alternating them call by "
            f"call, {args.interleave} calls each; in parentheses the median of the per-call ratios to "
            f"{names[0]} (the calls of one repetition) [their quartiles]. CPU: all threads.\n\n"
            if args.interleave
            else f"{args.rounds} fresh processes per variant, alternating; in parentheses the median of the "
            f"per-round ratios to {names[0]} [their quartiles]. CPU: all threads.\n\n"
        )
    )
    rat = ratios(runs, names, metrics)
    text = head + _table(names, med, rat, metrics) + "\n"
    print(text)
    doc = {
        "level": args.level,
        "poses": args.poses,
        "kernels": args.kernels,
        "only": args.only,
        "rounds": args.rounds,
        "interleave": args.interleave,
        "n_pairs": n_pairs,
        "variants": dict(variants),
        "median": med,
        "ratio_per_round": rat,
        "runs": runs,
        "machine": machine(),
    }
    write_report(args.out, "bench_compare", text, doc)
    return 0


if __name__ == "__main__":
    sys.exit(main())
