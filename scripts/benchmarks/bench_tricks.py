"""What each tuning trick of the transfer's hot path buys: with it against without it, interleaved.

    python scripts/benchmarks/bench_tricks.py [--batches 31] [--level 0] [--tricks NAME,...] [--smoke]
        [--out DIR]

Per trick, a copy of the package with the trick edited out of its source (the edits in ``TRICKS``,
applied to the copy's file; an edit that no longer applies stops the script), and one process that
imports the package and the copy side by side (each under a name of its own) and uses only their
public API: one solver each on the benchmark's horse → camel (:func:`deftransfer.devtools.
benchmark_meshes`; ``--level`` L: both meshes subdivided L times, each bundled triangle pair split
into its four children), the 48-frame gallop as one batch, batches alternating with and without the
trick (the order flipped every round; two rounds untimed), ``DEFTRANSFER_NATIVE=0`` for the numpy
path's tricks. The medians per pose of each, their ratio without / with (above 1: the trick buys
that much) and how far the two results are apart, with the one-minute load average before and after.
What the tricks measured here bought, and which were removed, is in maintainers/benchmarks.md.

Writes ``bench_tricks.json`` and ``bench_tricks.md``. ``--smoke``: one timed batch of four frames per
trick: whether every edit applies and both copies give the same poses; nothing measured.

Data: the bundled horse and camel of Sumner & Popović 2004 (research use; cite the paper).
"""

from __future__ import annotations

import argparse
import importlib
import importlib.util
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import NamedTuple


class Trick(NamedTuple):
    kernels: str  # "native" or "numpy" (DEFTRANSFER_NATIVE=0)
    file: str  # in the package
    edits: list  # (old, new): each old must occur exactly once in the file


#: name → the edit that switches the trick off.
TRICKS = {
    "threaded_chunks": Trick(  # transfer._run_chunks: chunks on the threads of _kernels.span_pool
        "native", "transfer.py", [("if nat is not None and T > 1 and small:", "if False:")]
    ),
    "fused_finish": Trick(  # _assembly.finish: _kernels.pose_major_runs
        "numpy", "_assembly.py", [("if fused and not idx.size", "if False and not idx.size")]
    ),
    "cm_offsets": Trick(  # transfer._stacked: the fourth vertices coordinate-major
        "numpy",
        "transfer.py",
        [
            (
                "kn.fourth_vertex_offsets_cm(X, F_src, out=XE[n_s:])",
                "XE[n_s:] = kn.fourth_vertex_offsets_vm(XE[:n_s], F_src)",
            )
        ],
    ),
}


def edited_copy(name: str, package: Path, dest: Path) -> Path:
    """``dest/deftransfer``: a copy of ``package`` with trick ``name`` edited out; returns ``dest``."""
    shutil.copytree(package, dest / "deftransfer", ignore=shutil.ignore_patterns("__pycache__"))
    path = dest / "deftransfer" / TRICKS[name].file
    text = path.read_text()
    for old, new in TRICKS[name].edits:
        if text.count(old) != 1:
            raise SystemExit(f"bench_tricks: {name}: the edit no longer applies ({old!r})")
        text = text.replace(old, new)
    path.write_text(text)
    return dest


def _import_copy(alias: str, folder: str):
    """``folder/deftransfer`` imported as the package ``alias``, beside any other copy (the package
    imports itself only relatively); its ``transfer`` module."""
    init = Path(folder) / "deftransfer" / "__init__.py"
    spec = importlib.util.spec_from_file_location(alias, init, submodule_search_locations=[str(init.parent)])
    pkg = importlib.util.module_from_spec(spec)
    sys.modules[alias] = pkg
    spec.loader.exec_module(pkg)
    return importlib.import_module(f"{alias}.transfer")


def split_pairs(P, m_s: int, m_t: int, level: int):
    """The pairs of the meshes subdivided ``level`` times (:func:`deftransfer.devtools.subdivide`:
    child k of face j is face j + k·m), each pair into the pairs of its four children."""
    import numpy as np

    for _ in range(level):
        P = np.concatenate([P + k * np.array([m_s, m_t]) for k in range(4)])
        m_s, m_t = 4 * m_s, 4 * m_t
    return P


def worker(folders: dict[str, str], batches: int, level: int, frames: int) -> dict:
    """One process: a solver of each copy, batches alternating between them; medians per pose."""
    import numpy as np

    from deftransfer import datasets
    from deftransfer.devtools import benchmark_meshes

    b = benchmark_meshes(level)
    X = b.gallop[:frames]
    P = split_pairs(datasets.triangle_pairs_horse_camel(), 16843, 43814, level)
    mods = {on: _import_copy(f"_bench_tricks_{on}", folders[on]) for on in ("with", "without")}
    dts = {on: m.DeformationTransfer(b.V_src, b.F_src, b.V_tgt, b.F_tgt, P) for on, m in mods.items()}
    times: dict[str, list] = {"with": [], "without": []}
    results = {}
    for r in range(batches + 2):  # the first two rounds warm both up
        for on in ("with", "without") if r % 2 == 0 else ("without", "with"):
            t = time.perf_counter()
            results[on] = dts[on].transfer(X)
            if r >= 2:
                times[on].append(1000 * (time.perf_counter() - t) / X.shape[0])
    kernels = {dt.report.kernels for dt in dts.values()}
    if len(kernels) != 1:
        raise SystemExit(f"bench_tricks: the two copies ran different kernels ({kernels})")
    return {
        "kernels": kernels.pop(),
        "faces_tgt": int(b.F_tgt.shape[0]),
        "with_ms": statistics.median(times["with"]),
        "without_ms": statistics.median(times["without"]),
        "max_difference": float(np.abs(results["with"] - results["without"]).max()),
    }


def measure(name: str, batches: int, level: int, frames: int) -> dict:
    """:func:`worker` for trick ``name`` in its own process, and the ratio without / with."""
    import deftransfer

    package = Path(deftransfer.__file__).parent
    with tempfile.TemporaryDirectory(prefix="bench_tricks_") as tmp:
        folders = {"with": str(package.parent), "without": str(edited_copy(name, package, Path(tmp)))}
        env = dict(os.environ)
        if TRICKS[name].kernels == "numpy":
            env["DEFTRANSFER_NATIVE"] = "0"
        args = ["--worker", json.dumps(folders), str(batches), str(level), str(frames)]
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
    ap.add_argument("--smoke", action="store_true", help="one batch of four frames per trick: does it run")
    ap.add_argument("--out", type=Path, default=Path("out"))
    ap.add_argument("--worker", nargs=4, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.worker:
        folders, batches, level, frames = args.worker
        print(json.dumps(worker(json.loads(folders), int(batches), int(level), int(frames))))
        return 0
    from deftransfer.devtools import write_report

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
