"""What writing smooth vertex normals costs: each mesh output with and without them.

    python scripts/benchmarks/bench_normals.py [--out DIR] [--repeats 7] [--smoke]

The bundled camel (21,887 vertices, 43,814 triangles; Sumner & Popović 2004) and its ten poses
(the paper's transfers of horse-01..10) written as: one OBJ, one PLY, a folder set of 11 OBJ files,
a .glb set of 10 morph targets; each with ``normals=True`` (the default) and ``normals=False``. The
two variants alternate call by call (the order flips every round), so that load on a shared machine
hits both alike; ``vertex_normals`` alone is timed too. Prints the medians and their ratios and
writes ``bench_normals.md`` / ``bench_normals.json`` to ``--out``.
"""

from __future__ import annotations

import argparse
import platform
import shutil
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

from deftransfer.datasets import load_camel
from deftransfer.devtools import write_report
from deftransfer.geometry import vertex_normals
from deftransfer.io import write_mesh
from deftransfer.io.sequences import BlendshapeSet, write_blendshapes


def _cases(work: Path, V, F, bset, n: int):
    return {
        "vertex_normals (one pose)": lambda normals: vertex_normals(V, F) if normals else None,
        "OBJ, one pose": lambda normals: write_mesh(work / "m.obj", V, F, normals=normals),
        "PLY, one pose": lambda normals: write_mesh(work / "m.ply", V, F, normals=normals),
        f"folder set, {n + 1} OBJ": lambda normals: write_blendshapes(work / "set", bset, normals=normals),
        f".glb set, {n} targets": lambda normals: write_blendshapes(work / "s.glb", bset, normals=normals),
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default=".", help="folder for bench_normals.md / .json")
    ap.add_argument("--repeats", type=int, default=7, help="rounds (the median is reported)")
    ap.add_argument("--smoke", action="store_true", help="one round, sets of two poses: does it run")
    args = ap.parse_args(argv)
    if args.smoke:
        args.repeats = 1
    camel = load_camel()
    V, F = np.array(camel.V), np.array(camel.F)
    P = np.array(camel.poses)[: 2 if args.smoke else None]
    bset = BlendshapeSet.from_shapes(V, F, P, [f"camel-{i:02d}" for i in range(1, len(P) + 1)])
    work = Path(tempfile.mkdtemp(prefix="bench_normals-"))
    try:
        cases = _cases(work, V, F, bset, len(P))
        times = {name: {True: [], False: []} for name in cases}
        for r in range(args.repeats):
            for name, run in cases.items():
                for normals in (True, False) if r % 2 == 0 else (False, True):
                    t = time.perf_counter()
                    run(normals)
                    times[name][normals].append(time.perf_counter() - t)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    rows, lines = [], ["| output | with normals (s) | without (s) | ratio |", "|---|---:|---:|---:|"]
    for name in times:
        on, off = statistics.median(times[name][True]), statistics.median(times[name][False])
        ratio = on / off if name != "vertex_normals (one pose)" else None  # "without" does nothing there
        rows.append({"output": name, "with_s": on, "without_s": off, "ratio": ratio, "times_s": times[name]})
        lines.append(
            f"| {name} | {on:.4f} | {'–' if ratio is None else f'{off:.4f}'} | {'–' if ratio is None else f'{ratio:.2f}'} |"
        )
    text = "\n".join(lines) + "\n"
    print(text, end="")
    doc = {
        "repeats": args.repeats,
        "vertices": len(V),
        "faces": len(F),
        "machine": platform.machine(),
        "rows": rows,
    }
    write_report(Path(args.out), "bench_normals", text, doc)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
