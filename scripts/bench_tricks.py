"""What each tuning trick of the transfer's hot path buys: with it against without it, interleaved.

    python scripts/bench_tricks.py [--batches 31] [--level 0] [--tricks NAME,...] [--smoke] [--out DIR]

A trick is switched off by editing the source of the one function that holds it (the edits in
``TRICKS``, applied in memory; nothing on disk changes; an edit that no longer applies stops the
script). Per trick, one process (``DEFTRANSFER_NATIVE=0`` for the numpy path's tricks): one solver
on the bundled horse → camel pairs (``--level`` L: both meshes midpoint-subdivided L times, as in
``bench.py``, each pair split into its four children), the 48-frame gallop as one batch, batches
alternating with and without the trick (the order flips every round; two rounds untimed); the
median per pose of each, and how far the two results are apart.

Prints, per trick, the medians and the ratio without / with (above 1: the trick buys that much),
with the one-minute load average before and after; writes ``bench_tricks.json`` and
``bench_tricks.md``. ``--smoke``: one timed batch of four frames each: whether every edit applies
and every worker runs, nothing measured.

Data: the bundled horse and camel of Sumner & Popović 2004 (research use; cite the paper).
"""

from __future__ import annotations
import __future__

import argparse
import importlib
import inspect
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path
from typing import NamedTuple

from _report import write_report


class Trick(NamedTuple):
    kernels: str  # "native" or "numpy" (DEFTRANSFER_NATIVE=0)
    module: str  # in deftransfer
    function: str  # a function of the module
    edits: list  # (old, new): each old must occur exactly once in the function's source


#: name → the edit that switches the trick off.
TRICKS = {
    "threaded_chunks": Trick(
        "native", "transfer", "_run_chunks", [("if nat is not None and T > 1 and small:", "if False:")]
    ),
    "fused_finish": Trick(
        "numpy", "_assembly", "finish", [("if fused and not idx.size", "if False and not idx.size")]
    ),
    "cm_offsets": Trick(
        "numpy",
        "transfer",
        "_stacked",
        [
            (
                "kn.fourth_vertex_offsets_cm(X, F_src, out=XE[n_s:])",
                "XE[n_s:] = kn.fourth_vertex_offsets_vm(XE[:n_s], F_src)",
            )
        ],
    ),
}


def edited(name: str):
    """The function of trick ``name`` compiled from its edited source (in the module's namespace)."""
    t = TRICKS[name]
    mod = importlib.import_module(f"deftransfer.{t.module}")
    src = inspect.getsource(getattr(mod, t.function))
    for old, new in t.edits:
        if src.count(old) != 1:
            raise SystemExit(f"bench_tricks: {name}: the edit no longer applies ({old!r})")
        src = src.replace(old, new)
    ns = dict(vars(mod))
    exec(compile(src, mod.__file__, "exec", flags=__future__.annotations.compiler_flag), ns)
    return ns[t.function]


def _split_pairs(P, m_s: int, m_t: int, level: int):
    """The pairs of the meshes subdivided ``level`` times: child k of face j is face j + k·m."""
    import numpy as np

    for _ in range(level):
        P = np.concatenate([P + k * np.array([m_s, m_t]) for k in range(4)])
        m_s, m_t = 4 * m_s, 4 * m_t
    return P


def _data(level: int, frames: int):
    """Source, target, pairs, gallop (its first ``frames``), at subdivision ``level``."""
    import numpy as np

    from deftransfer import datasets

    h, c = datasets.load_horse(), datasets.load_camel()
    Vs, Fs, X = np.array(h.V), np.array(h.F), np.array(h.gallop)[:frames]
    Vt, Ft = np.array(c.V), np.array(c.F)
    P = datasets.triangle_pairs_horse_camel()
    if level:
        from bench import subdivide

        P = _split_pairs(P, Fs.shape[0], Ft.shape[0], level)
        Vs, Fs, X = subdivide(Vs, Fs, level, X)
        Vt, Ft, _ = subdivide(Vt, Ft, level)
    return Vs, Fs, Vt, Ft, P, X


def worker(name: str, batches: int, level: int, frames: int) -> dict:
    """One process: batches with and without the trick, alternating; medians per pose."""
    import numpy as np

    from deftransfer.transfer import DeformationTransfer

    t = TRICKS[name]
    mod = importlib.import_module(f"deftransfer.{t.module}")
    variant = {True: getattr(mod, t.function), False: edited(name)}
    Vs, Fs, Vt, Ft, P, X = _data(level, frames)
    dt = DeformationTransfer(Vs, Fs, Vt, Ft, P)
    times = {True: [], False: []}
    results = {}
    for r in range(batches + 2):  # the first two rounds warm both up
        for on in (True, False) if r % 2 == 0 else (False, True):
            setattr(mod, t.function, variant[on])
            t0 = time.perf_counter()
            results[on] = dt.transfer(X)
            if r >= 2:
                times[on].append(1000 * (time.perf_counter() - t0) / X.shape[0])
    setattr(mod, t.function, variant[True])
    return {
        "kernels": dt.report.kernels,
        "faces_tgt": int(Ft.shape[0]),
        "with_ms": statistics.median(times[True]),
        "without_ms": statistics.median(times[False]),
        "max_difference": float(np.abs(results[True] - results[False]).max()),
    }


def measure(name: str, batches: int, level: int, frames: int) -> dict:
    """:func:`worker` for trick ``name`` in its own process, and the ratio without / with."""
    env = dict(os.environ)
    if TRICKS[name].kernels == "numpy":
        env["DEFTRANSFER_NATIVE"] = "0"
    args = ["--worker", name, str(batches), str(level), str(frames)]
    out = subprocess.run([sys.executable, __file__, *args], env=env, capture_output=True, text=True)
    if out.returncode:
        raise SystemExit(f"bench_tricks: the worker for {name} failed:\n{out.stderr}")
    r = json.loads(out.stdout.strip().splitlines()[-1])
    return {**r, "ratio": r["without_ms"] / r["with_ms"]}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--batches", type=int, default=31, help="timed batches per variant")
    ap.add_argument("--level", type=int, default=0, help="midpoint subdivisions of both meshes")
    ap.add_argument("--tricks", default=",".join(TRICKS), help="comma-separated names (default: all)")
    ap.add_argument("--smoke", action="store_true", help="one batch of four frames: does it run")
    ap.add_argument("--out", type=Path, default=Path("out"))
    ap.add_argument("--worker", nargs=4, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.worker:
        name, batches, level, frames = args.worker
        print(json.dumps(worker(name, int(batches), int(level), int(frames))))
        return 0
    names = args.tricks.split(",")
    unknown = [n for n in names if n not in TRICKS]
    if unknown:
        print(
            f"bench_tricks: --tricks: unknown {', '.join(unknown)} (known: {', '.join(TRICKS)})",
            file=sys.stderr,
        )
        return 2
    batches, frames = (1, 4) if args.smoke else (args.batches, 48)
    report = {"batches": batches, "level": args.level, "frames": frames, "tricks": {}}
    lines = [
        "| trick | kernels | target faces | with | without | without / with | load |",
        "|---|---|---|---|---|---|---|",
    ]
    for name in names:
        load = os.getloadavg()[0]
        r = measure(name, batches, args.level, frames)
        r["load"] = [load, os.getloadavg()[0]]  # one-minute load average before and after
        report["tricks"][name] = r
        line = (
            f"| {name} | {TRICKS[name].kernels} | {r['faces_tgt']:,} | {r['with_ms']:.3f} ms "
            f"| {r['without_ms']:.3f} ms | {r['ratio']:.3f} | {load:.1f}–{r['load'][1]:.1f} |"
        )
        lines.append(line)
        print(line, flush=True)
    text = [
        "# What each hot-path trick buys",
        "",
        f"Per pose: medians of {batches} interleaved {frames}-pose batches with and without each trick, "
        f"one process per trick (level {args.level}).",
        "",
        *lines,
        "",
    ]
    write_report(args.out, "bench_tricks", "\n".join(text), report)
    return 0


if __name__ == "__main__":
    sys.exit(main())
