"""The whole ``deftransfer transfer`` process for the 48-frame gallop: one-file binary against OBJ.

    python scripts/benchmarks/bench_formats.py [--out DIR] [--repeats N] [--frames N] [--smoke]

The bundled horse gallop (48 frames, 8,431 vertices) onto the bundled camel (21,887 vertices)
through the bundled markers' correspondence (computed once, kept in ``DIR/work``). Every run is a
fresh ``python -m deftransfer transfer ... --overwrite --stats`` subprocess timed from outside
(wall time: interpreter start, imports, reading, correspondence load, factorization, solve, writing;
CPU time: the child's user + system time); the cases run interleaved, round after round, and the
table gives medians:

- OBJ in → OBJ out: 48 OBJ files → a folder of 48 OBJ files (the toolkit's text at full precision);
- npz in → USD out, USD in → USD out, npz in → npz out: one file each way.

The breakdown comes from the run's ``--stats`` JSON (correspondence load, reading, factorization,
solve, writing, and inside the writing the import of the writer's library: pxr for USD); "start-up"
is the rest of the wall time (interpreter, imports, argument parsing), and ``import`` rows time
``python -c "import ..."`` of the modules the run needs, alone.

Conditions, the same for every case: the runs use byte-compiled modules, as an installed package
does (``PYTHONPYCACHEPREFIX=DIR/work/pycache``, filled by one untimed warm-up round, even where
``PYTHONDONTWRITEBYTECODE`` is set: without a bytecode cache every process compiles deftransfer's
modules again); and ``os.sync()`` runs before each timed process, so that the disk work one case
leaves behind (the OBJ case writes about 100 MB) is not timed inside the next one.

``--frames N``: the first N frames of the gallop only; ``--smoke``: 4 frames, the bundled triangle
pairs, one round and no warm-up round (the test suite's run).

Writes ``bench_formats.json`` and ``bench_formats.md`` to --out. Data: Sumner & Popović 2004.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from deftransfer.devtools import write_report

CASES = {
    "OBJ in -> OBJ out": ("obj", "objs"),
    "npz in -> USD out": ("npz", "camel.usdc"),
    "USD in -> USD out": ("usd", "camel-from-usd.usdc"),
    "npz in -> npz out": ("npz", "camel.npz"),
}
PARTS = ("load_correspondence_s", "read_s", "factor_s", "solve_s", "write_s")
IMPORTS = {
    "python (no imports)": "pass",
    "deftransfer.cli + pipeline + transfer": "import deftransfer.cli, deftransfer.workflows, deftransfer.transfer",
    "pxr (usd-core: Sdf, Tf, Vt, what the writer imports)": "from pxr import Sdf, Tf, Vt",
}


def prepare(work: Path, frames: int = 48, bundled: bool = False) -> dict:
    """The correspondence (from the markers; with ``bundled``, the bundled triangle pairs) and the
    gallop (its first ``frames``) as OBJ files, one .npz and one .usdc (kept between runs)."""
    from deftransfer import datasets
    from deftransfer.correspondence import compute_correspondence
    from deftransfer.io import save_correspondence, write_mesh
    from deftransfer.io.sequences import write_sequence
    from deftransfer.markers import read_markers
    from deftransfer.workflows.demo import DEMO_MARKERS

    work.mkdir(parents=True, exist_ok=True)
    horse, camel = datasets.load_horse(), datasets.load_camel()
    corr = work / "horse_camel.npz"
    if bundled:
        P = datasets.triangle_pairs_horse_camel()
        save_correspondence(corr, horse.V, horse.F, camel.V, camel.F, P, {"method": "bundled pairs"})
    elif not corr.is_file():
        M = read_markers(datasets.marker_path(DEMO_MARKERS), n_source=len(horse.V), n_target=len(camel.V))
        res = compute_correspondence(horse.V, horse.F, camel.V, camel.F, M)
        save_correspondence(corr, horse.V, horse.F, camel.V, camel.F, res.pairs, {"method": "markers"})
    gallop = horse.gallop[:frames]
    names = [f"horse-gallop-{i:02d}" for i in range(1, gallop.shape[0] + 1)]
    objs = work / "gallop-obj"
    shutil.rmtree(objs, ignore_errors=True)
    objs.mkdir()
    for name, V in zip(names, gallop):
        write_mesh(objs / f"{name}.obj", V, horse.F)
    write_sequence(work / "gallop.npz", gallop, horse.F, names)
    write_sequence(work / "gallop.usdc", gallop, horse.F, names, V_rest=horse.V)
    return {
        "corr": corr,
        "obj": sorted(objs.glob("*.obj")),
        "npz": [work / "gallop.npz"],
        "usd": [work / "gallop.usdc"],
        "n_frames": len(names),
        "n_src": int(horse.V.shape[0]),
        "n_tgt": int(camel.V.shape[0]),
    }


def child_env(work: Path) -> dict:
    """The subprocesses' environment: this one, with a bytecode cache under ``work``."""
    env = {k: v for k, v in os.environ.items() if k != "PYTHONDONTWRITEBYTECODE"}
    env["PYTHONPYCACHEPREFIX"] = str(work / "pycache")
    return env


def timed(cmd: list[str], env: dict) -> tuple[float, float]:
    """Run ``cmd`` after ``os.sync()``: its wall time and its CPU time (user + system)."""
    os.sync()
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t = time.perf_counter()
    subprocess.run(cmd, check=True, env=env)
    wall = time.perf_counter() - t
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    return wall, (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)


def run_case(inputs: dict, kind: str, out: Path, stats: Path, env: dict) -> dict:
    """One CLI process; its wall and CPU time and its --stats."""
    cmd = [sys.executable, "-m", "deftransfer", "transfer", str(inputs["corr"]), *map(str, inputs[kind])]
    cmd += ["-o", str(out), "--overwrite", "--stats", str(stats), "-q"]
    wall, cpu = timed(cmd, env)
    s = json.loads(stats.read_text())
    row = {"wall_s": wall, "cpu_s": cpu, **{k: float(s.get(k, 0.0)) for k in PARTS}}
    row["writer_import_s"] = float(s.get("writer_import_s", 0.0))
    row["startup_s"] = wall - sum(row[k] for k in PARTS)
    return row


def time_import(code: str, env: dict) -> dict:
    wall, cpu = timed([sys.executable, "-c", code], env)
    return {"wall_s": wall, "cpu_s": cpu}


def _median(rows: list[dict], key: str) -> float:
    return float(np.median([r[key] for r in rows]))


def table(results: dict, imports: dict, meta: dict) -> str:
    base = _median(results["OBJ in -> OBJ out"], "wall_s")
    lines = [
        f"{meta['n_frames']}-frame gallop, horse ({meta['n_src']} v) → camel ({meta['n_tgt']} v); medians of {meta['repeats']} "
        "interleaved runs, seconds, whole CLI process (byte-compiled, os.sync() before each run); "
        f"load average {meta['load_average_1min'][0]:.1f} at the start, {meta['load_average_1min'][1]:.1f} at the end",
        "",
        "| case | wall | CPU | start-up | load corr. | read | factor | solve | write (of which import) "
        "| speed-up vs OBJ |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for case, rows in results.items():
        cells = [f"{_median(rows, k):.3f}" for k in ("wall_s", "cpu_s", "startup_s", *PARTS)]
        cells[-1] += f" ({_median(rows, 'writer_import_s'):.3f})"
        lines.append(f"| {case} | " + " | ".join(cells) + f" | {base / _median(rows, 'wall_s'):.2f}× |")
    lines += ["", "| imports alone (fresh interpreter) | wall | CPU |", "|---|---|---|"]
    lines += [f"| {k} | {_median(v, 'wall_s'):.3f} | {_median(v, 'cpu_s'):.3f} |" for k, v in imports.items()]
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, default=Path("out"))
    ap.add_argument("--repeats", type=int, default=3, help="interleaved rounds (median; at least 3)")
    ap.add_argument("--frames", type=int, default=48, help="the first N frames of the gallop (1..48)")
    ap.add_argument("--smoke", action="store_true", help="4 frames, one round, no warm-up: does it run")
    args = ap.parse_args(argv)
    if args.smoke:
        args.frames = 4
    if not 1 <= args.frames <= 48:
        print(f"error: --frames should be 1..48, got {args.frames}", file=sys.stderr)
        return 2
    repeats = 1 if args.smoke else max(3, args.repeats)
    args.out.mkdir(parents=True, exist_ok=True)
    work = args.out / "work"
    inputs = prepare(work, args.frames, bundled=args.smoke)
    env = child_env(work)
    load_before = os.getloadavg()[0]
    results: dict[str, list] = {c: [] for c in CASES}
    imports: dict[str, list] = {k: [] for k in IMPORTS}
    first = 1 if args.smoke else 0  # round 0: untimed warm-up (bytecode cache, page cache)
    for r in range(first, repeats + 1):
        for case, (kind, out) in CASES.items():
            row = run_case(inputs, kind, work / out, work / "stats.json", env)
            if r:
                results[case].append(row)
        for k, code in IMPORTS.items():
            row = time_import(code, env)
            if r:
                imports[k].append(row)
        print(f"round {r}/{repeats} done{' (warm-up)' if not r else ''}", file=sys.stderr)
    meta = {
        "repeats": repeats,
        "n_frames": inputs["n_frames"],
        "n_src": inputs["n_src"],
        "n_tgt": inputs["n_tgt"],
        "python": platform.python_version(),
        "machine": platform.machine(),
        "cpus": os.cpu_count(),
        "bytecode": "cached (PYTHONPYCACHEPREFIX under --out" + (")" if args.smoke else ", warm-up round)"),
        "sync_before_each_run": True,
        "load_average_1min": [round(load_before, 2), round(os.getloadavg()[0], 2)],
    }
    md = table(results, imports, meta)
    print(md)
    write_report(args.out, "bench_formats", md, {"meta": meta, "runs": results, "imports": imports})
    shutil.rmtree(work / "objs", ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
