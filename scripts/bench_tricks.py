"""What each tuning trick of the transfer's hot path buys: with it against without it, interleaved.

    python scripts/bench_tricks.py [--rounds 15] [--batches 31] [--level 0] [--tricks NAME,...]
                                   [--smoke] [--out DIR]

A trick is switched off by editing the source of the one function that holds it (the edits in
``TRICKS``, applied in memory; nothing on disk changes; an edit that no longer applies stops the
script). Three kinds:

- steady state (``"steady"``): one solver on the bundled horse → camel pairs (``--level`` L: both
  meshes midpoint-subdivided L times, as in ``bench.py``, each pair split into its four children),
  the gallop as one batch, batches alternating with and without the trick (the order flips every
  batch), in one process (``DEFTRANSFER_NATIVE=0`` for the numpy path's tricks); the median per pose
  of each, and how far the two results are apart;
- fresh process (``"fresh"``): per round one fresh process with the trick and one without (the
  order flips every round): the set-up (``DeformationTransfer``) and the first batch of the process
  per pose; medians over the rounds;
- correspondence (``"correspondence"``): as fresh, the horse → camel correspondence from the bundled
  markers.

Prints, per trick and measure, the medians and the ratio without / with (above 1: the trick buys
that much); writes ``bench_tricks.json`` and ``bench_tricks.md``. ``--smoke``: one round, one batch,
four frames: whether every edit applies and every worker runs, nothing measured.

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
    kind: str  # "steady", "fresh" or "correspondence"
    kernels: str  # "native" or "numpy" (DEFTRANSFER_NATIVE=0)
    module: str  # in deftransfer
    function: str  # a function of the module, or "Class.method"
    edits: list  # (old, new): each old must occur exactly once in the function's source


#: name → the edit that switches the trick off.
TRICKS = {
    "threaded_chunks": Trick(
        "steady",
        "native",
        "transfer",
        "_run_chunks",
        [("if nat is not None and T > 1 and small:", "if False:")],
    ),
    "chunk_poses": Trick(
        "steady", "numpy", "transfer", "_run_chunks", [("if T > _PIPELINE_POSES:", "if False:")]
    ),
    "fused_finish": Trick(
        "steady", "numpy", "_assembly", "finish", [("if fused and not idx.size", "if False and not idx.size")]
    ),
    "cm_offsets": Trick(
        "steady",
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
    "correspondence_overlap": Trick(
        "correspondence",
        "native",
        "correspondence",
        "CorrespondenceSolver.__init__",
        [("overlap = overlaps(self._K0.shape[0])", "overlap = False")],
    ),
    "correspondence_blas_one_thread": Trick(
        "correspondence",
        "native",
        "correspondence",
        "CorrespondenceSolver.solve",
        [('threadpool_limits(limits=1, user_api="blas")', '__import__("contextlib").nullcontext()')],
    ),
}


def _owner(name: str):
    """``(object that holds the function, attribute name)`` of trick ``name``."""
    t = TRICKS[name]
    owner = importlib.import_module(f"deftransfer.{t.module}")
    attr = t.function
    if "." in attr:
        cls, attr = attr.split(".")
        owner = getattr(owner, cls)
    return owner, attr


def edited(name: str):
    """The function of trick ``name`` compiled from its edited source (in the module's namespace)."""
    t = TRICKS[name]
    mod = importlib.import_module(f"deftransfer.{t.module}")
    owner, attr = _owner(name)
    src = inspect.getsource(getattr(owner, attr))
    for old, new in t.edits:
        if src.count(old) != 1:
            raise SystemExit(f"bench_tricks: {name}: the edit no longer applies ({old!r})")
        src = src.replace(old, new)
    lines = src.splitlines(keepends=True)
    indent = len(lines[0]) - len(lines[0].lstrip())
    src = "".join(line[indent:] for line in lines)
    ns = dict(vars(mod))
    exec(compile(src, mod.__file__, "exec", flags=__future__.annotations.compiler_flag), ns)
    return ns[attr]


def _split_pairs(P, m_s: int, m_t: int, level: int):
    """The pairs of the meshes subdivided ``level`` times: child k of face j is face j + k·m."""
    import numpy as np

    for _ in range(level):
        P = np.concatenate([P + k * np.array([m_s, m_t]) for k in range(4)])
        m_s, m_t = 4 * m_s, 4 * m_t
    return P


def _data(level: int = 0, frames: int = 48):
    """Source, target, pairs, gallop (the first ``frames``), at subdivision ``level``."""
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


def fresh_worker(name: str, off: bool, frames: int) -> dict:
    """One fresh process: the set-up and the first batch, or the correspondence."""
    if off:
        setattr(*_owner(name), edited(name))
    Vs, Fs, Vt, Ft, P, X = _data(0, frames)
    if TRICKS[name].kind == "correspondence":
        from deftransfer import datasets
        from deftransfer.correspondence import compute_correspondence
        from deftransfer.markers import read_markers

        M = read_markers(datasets.marker_path("Golevka/horse_camel.cons"))
        t = time.perf_counter()
        res = compute_correspondence(Vs, Fs, Vt, Ft, M)
        return {"correspondence_s": time.perf_counter() - t, "n_pairs": int(res.pairs.shape[0])}
    from deftransfer.transfer import DeformationTransfer

    t = time.perf_counter()
    dt = DeformationTransfer(Vs, Fs, Vt, Ft, P)
    out = {"setup_ms": 1000 * (time.perf_counter() - t), "kernels": dt.report.kernels}
    t = time.perf_counter()
    dt.transfer(X)
    out["first_batch_ms"] = 1000 * (time.perf_counter() - t) / X.shape[0]
    return out


def steady_worker(name: str, batches: int, level: int, frames: int) -> dict:
    """One process: batches with and without the trick, alternating; medians per pose."""
    import numpy as np

    from deftransfer.transfer import DeformationTransfer

    owner, attr = _owner(name)
    variant = {True: getattr(owner, attr), False: edited(name)}
    Vs, Fs, Vt, Ft, P, X = _data(level, frames)
    dt = DeformationTransfer(Vs, Fs, Vt, Ft, P)
    times = {True: [], False: []}
    results = {}
    for r in range(batches + 2):  # the first two rounds warm both up
        for on in (True, False) if r % 2 == 0 else (False, True):
            setattr(owner, attr, variant[on])
            t = time.perf_counter()
            results[on] = dt.transfer(X)
            if r >= 2:
                times[on].append(1000 * (time.perf_counter() - t) / X.shape[0])
    setattr(owner, attr, variant[True])
    return {
        "kernels": dt.report.kernels,
        "faces_tgt": int(Ft.shape[0]),
        "with_ms": statistics.median(times[True]),
        "without_ms": statistics.median(times[False]),
        "max_difference": float(np.abs(results[True] - results[False]).max()),
    }


def _run(args: list[str], kernels: str) -> dict:
    env = dict(os.environ)
    if kernels == "numpy":
        env["DEFTRANSFER_NATIVE"] = "0"
    out = subprocess.run([sys.executable, __file__, *args], env=env, capture_output=True, text=True)
    if out.returncode:
        raise SystemExit(f"bench_tricks: the worker {' '.join(args)} failed:\n{out.stderr}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def measure(name: str, rounds: int, batches: int, level: int, frames: int) -> tuple[dict, list]:
    """The medians of trick ``name``: its report entry and its table rows."""
    t = TRICKS[name]
    if t.kind == "steady":
        r = _run(["--steady-worker", name, str(batches), str(level), str(frames)], t.kernels)
        r["ratio"] = r["without_ms"] / r["with_ms"]
        measure = f"per pose, steady state, {r['faces_tgt']:,} faces"
        return r, [(measure, r["with_ms"], r["without_ms"], r["ratio"], "ms")]
    runs = {"on": [], "off": []}
    for k in range(rounds):
        for v in ("on", "off") if k % 2 == 0 else ("off", "on"):
            runs[v].append(_run(["--fresh-worker", name, v, str(frames)], t.kernels))
    r, rows = {"runs": runs}, []
    for key in ("setup_ms", "first_batch_ms", "correspondence_s"):
        if key in runs["on"][0]:
            a = statistics.median(x[key] for x in runs["on"])
            b = statistics.median(x[key] for x in runs["off"])
            r[key] = {"with": a, "without": b, "ratio": b / a}
            rows.append((key, a, b, b / a, "s" if key.endswith("_s") else "ms"))
    return r, rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument(
        "--rounds", type=int, default=15, help="fresh processes per variant (fresh, correspondence)"
    )
    ap.add_argument("--batches", type=int, default=31, help="batches per variant of a steady-state trick")
    ap.add_argument("--level", type=int, default=0, help="subdivisions of both meshes (steady state only)")
    ap.add_argument("--tricks", default=",".join(TRICKS), help="comma-separated names (default: all)")
    ap.add_argument("--smoke", action="store_true", help="one round, one batch, four frames: does it run")
    ap.add_argument("--out", type=Path, default=Path("out"))
    ap.add_argument("--fresh-worker", nargs=3, help=argparse.SUPPRESS)
    ap.add_argument("--steady-worker", nargs=4, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.fresh_worker:
        name, variant, frames = args.fresh_worker
        print(json.dumps(fresh_worker(name, variant == "off", int(frames))))
        return 0
    if args.steady_worker:
        name, batches, level, frames = args.steady_worker
        print(json.dumps(steady_worker(name, int(batches), int(level), int(frames))))
        return 0
    names = args.tricks.split(",")
    unknown = [n for n in names if n not in TRICKS]
    if unknown:
        print(
            f"bench_tricks: --tricks: unknown {', '.join(unknown)} (known: {', '.join(TRICKS)})",
            file=sys.stderr,
        )
        return 2
    rounds, batches, frames = (1, 1, 4) if args.smoke else (args.rounds, args.batches, 48)
    report = {"rounds": rounds, "batches": batches, "level": args.level, "frames": frames, "tricks": {}}
    lines = [
        "| trick | kernels | measure | with | without | without / with | load |",
        "|---|---|---|---|---|---|---|",
    ]
    for name in names:
        load = os.getloadavg()[0]
        r, rows = measure(name, rounds, batches, args.level, frames)
        r["load"] = [load, os.getloadavg()[0]]  # one-minute load average before and after
        report["tricks"][name] = r
        for what, a, b, ratio, unit in rows:
            line = (
                f"| {name} | {TRICKS[name].kernels} | {what} | {a:.3f} {unit} | {b:.3f} {unit} | {ratio:.3f} "
                f"| {r['load'][0]:.1f}–{r['load'][1]:.1f} |"
            )
            lines.append(line)
            print(line, flush=True)
    md = "\n".join(
        [
            "# What each hot-path trick buys",
            "",
            f"Steady state: medians of {batches} interleaved {frames}-pose batches each in one process "
            f"(level {args.level}); fresh process and correspondence: medians of {rounds} alternating "
            "processes each.",
            "",
            *lines,
            "",
        ]
    )
    write_report(args.out, "bench_tricks", md, report)
    return 0


if __name__ == "__main__":
    sys.exit(main())
