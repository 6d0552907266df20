"""With and without cvxopt: the correspondence and the transfer at three sizes, in fresh processes.

    python scripts/benchmarks/bench_backends.py [--levels 0 1 2] [--rounds 1] [--repeats 2] [--old-src DIR]
        [--smoke] [--out DIR]

Whether the cvxopt install (GPL-3; the ``cholmod`` backend's CHOLMOD and BLAS) earns its place, at
scripts/benchmarks/bench.py's sizes (horse → camel: 16.8k → 43.8k faces; subdivided once, 67k → 175k; twice,
270k → 701k). Each measurement is one of bench.py's jobs (``--job correspond``: markers → pairs with
the defaults; ``--job transfer``: the gallop's set-up, factorization and per pose) in a fresh process,
under each configuration:

- ``cvxopt``: as installed with cvxopt (the ``cholmod`` backend: cvxopt's CHOLMOD, its OpenBLAS for
  the compiled supernodal factorization);
- ``core``: cvxopt made unimportable (a folder on PYTHONPATH whose ``cvxopt`` raises ImportError), the
  ``cholmod`` backend then on the CHOLMOD that cholespy's module exports, scipy's BLAS;
- ``core, cholespy``: the same process, the transfer with the ``cholespy`` backend (cholespy's own
  interface; the correspondence is not run again);
- ``old core`` (with ``--old-src DIR``, the ``src`` of a checkout before the cholespy lookup): what the
  core gave without cvxopt before it, the ``cholespy`` backend everywhere.

The pairs of each size come from the first ``cvxopt`` correspondence and serve every transfer. Rounds
alternate the configurations' order. Writes ``bench_backends.md`` and ``.json`` to --out (medians).
``--smoke``: the bundled size, one round, one transfer run, the correspondence of a short schedule
(the test suite's run).
Data: the bundled horse and camel of Sumner & Popović 2004 (research use; cite the paper).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

from deftransfer.devtools import write_report

BENCH = Path(__file__).with_name("bench.py")


def _job(args: list, pythonpath: list[str]) -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([*pythonpath, env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    out = subprocess.run(
        [sys.executable, str(BENCH), "--job", *map(str, args)], env=env, capture_output=True, text=True
    )
    if out.returncode:
        raise SystemExit(f"bench_backends: {' '.join(map(str, args))} failed:\n{out.stderr[-3000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--levels", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--rounds", type=int, default=1)
    ap.add_argument("--repeats", type=int, default=2, help="transfer runs per job (bench.py's median)")
    ap.add_argument("--old-src", type=Path, help="src folder of a checkout without the cholespy lookup")
    ap.add_argument("--smoke", action="store_true", help="the bundled size, one short run each: does it run")
    ap.add_argument("--out", type=Path, default=Path("out"))
    args = ap.parse_args(argv)
    if args.smoke:
        args.levels, args.rounds, args.repeats = [0], 1, 1
    args.out.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="no-cvxopt-") as tmp:
        return _main(args, Path(tmp))


def _main(args, stub: Path) -> int:
    (stub / "cvxopt").mkdir()
    (stub / "cvxopt" / "__init__.py").write_text('raise ImportError("cvxopt is left out of this run")\n')
    configs = [
        ("cvxopt", [], "cholmod"),
        ("core", [str(stub)], "cholmod"),
        ("core, cholespy", None, "cholespy"),
    ]
    if args.old_src:
        configs.append(("old core", [str(stub), str(args.old_src.resolve())], "cholespy"))
    rows: list[dict] = []
    for level in args.levels:
        pairs = str(args.out / f"bench_backends_pairs_L{level}.npy")
        for r in range(args.rounds):
            order = configs if r % 2 == 0 else configs[::-1]
            for name, path, _backend in order:
                where = path if path is not None else [str(stub)]
                row = {"level": level, "config": name, "round": r}
                if path is not None:
                    scratch = pairs if (name == "cvxopt" and r == 0) else str(args.out / "scratch_pairs.npy")
                    c = _job(["correspond", level, scratch, int(args.smoke)], where)
                    row.update({f"corr_{k}": c[k] for k in ("time_s", "factor_s", "solve_s", "setup_s")})
                    row.update(faces_src=c["faces_src"], faces_tgt=c["faces_tgt"])
                rows.append(row)
            for name, path, backend in order:
                where = path if path is not None else [str(stub)]
                t = _job(["transfer", level, pairs, "gradient", backend, args.repeats], where)
                row = next(x for x in rows if x["level"] == level and x["config"] == name and x["round"] == r)
                row.update(
                    backend=t["backend"], setup_s=t["setup_s"], factor_s=t["factor_s"],
                    per_pose_s=t["per_pose_s"], first_batch_s=t.get("first_batch_per_pose_s"),
                    peak_rss_mib=t["peak_rss_mib"],
                )  # fmt: skip
                print(json.dumps(row), flush=True)
    keys = (
        "corr_time_s",
        "corr_factor_s",
        "corr_solve_s",
        "setup_s",
        "factor_s",
        "per_pose_s",
        "peak_rss_mib",
    )
    med = {}
    for level in args.levels:
        for name, _, _ in configs:
            rs = [x for x in rows if x["level"] == level and x["config"] == name]
            med[(level, name)] = {
                k: statistics.median(x[k] for x in rs) if k in rs[0] else None for k in keys
            }
            med[(level, name)]["backend"] = rs[0]["backend"]
    faces = {x["level"]: (x.get("faces_src"), x.get("faces_tgt")) for x in rows if "faces_src" in x}
    lines = [
        f"Medians of {args.rounds} round(s), each job a fresh process; ratios to the cvxopt configuration.",
        "",
        "| faces (source → target) | configuration | transfer backend | correspondence | its factorizations "
        "| its solves | transfer set-up | its factorization | per pose | peak RSS (transfer) |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for level in args.levels:
        ref = med[(level, "cvxopt")]
        for name, _, _ in configs:
            m = med[(level, name)]

            def cell(k, unit, scale, m=m, ref=ref):
                if m[k] is None:
                    return "–"
                ratio = f" ({m[k] / ref[k]:.2f}×)" if ref[k] and m is not ref else ""
                return f"{scale * m[k]:.{3 if unit == 's' else 2}f} {unit}{ratio}"

            fs, ft = faces[level]
            lines.append(
                f"| {fs} → {ft} | {name} | {m['backend']} | {cell('corr_time_s', 's', 1)} | "
                f"{cell('corr_factor_s', 's', 1)} | {cell('corr_solve_s', 's', 1)} | {cell('setup_s', 's', 1)} | "
                f"{cell('factor_s', 's', 1)} | {cell('per_pose_s', 'ms', 1000)} | {m['peak_rss_mib']:.0f} MiB |"
            )
    table = "\n".join(lines)
    print(table)
    doc = {"rows": rows, "median": {f"L{k[0]} {k[1]}": v for k, v in med.items()}}
    write_report(args.out, "bench_backends", table + "\n", doc)
    return 0


if __name__ == "__main__":
    sys.exit(main())
