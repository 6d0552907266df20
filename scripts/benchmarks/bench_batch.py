"""Throughput of ``deftransfer batch``: a synthetic library onto two characters, 1 and 2 local workers.

    python scripts/benchmarks/bench_batch.py [--out DIR] [--clips 50] [--frames 48] [--repeats 2] [--read-only]
                                  [--correspondence X.npz] [--format ply|obj|off|npz|usdc|usda] [--work DIR]

The library: the bundled 48-frame horse gallop (written once as binary PLY) repeated as ``--clips``
clips, each transferred onto the camel and onto a midpoint-subdivided camel (4× the triangles;
its correspondence is the camel's with every camel triangle replaced by its four children), so
``2 × clips`` jobs of ``frames`` poses. The camel correspondence is ``--correspondence`` (a file
from ``deftransfer correspond``) or, without it, the bundled horse → camel triangle pairs. With a
sequence format (``npz``, ``usdc``, ``usda``) the gallop is one sequence file and every job writes
one sequence file (``<target>/clip-NNN.<format>``): frames read by range, parts joined by the main
process; the report then adds what reading one chunk's frames costs against reading the whole file.

Each repeat runs the whole batch on a local Dask cluster of 1 worker and of 2 workers, interleaved
(1, 2, 1, 2, ...), into an emptied output folder. Throughput is poses per second, end to end
(``run_batch`` from its call to its return: planning, cluster start and shutdown included) and
with the workers up (first task submitted to last result: every load, factorization, read, solve
and write); the ratio 2 ÷ 1 worker is the median over the repeats. Before and after, the
machine's own ceiling for that ratio: the work two pure-Python loops on two CPUs do against one
loop on one CPU (2.0 on two free cores). From the batch summaries: the per-job overheads (worker start,
correspondence load and factorization per worker, and per pose: read, solve, write).

``--read-only`` measures only the reading: the last 64 frames (one task's chunk) of a ``--frames``
gallop against the whole file, in each sequence format, in fresh processes (seconds and how far
the peak resident set rises), into ``bench_batch_read.json`` and ``bench_batch_read.md``.

Writes ``bench_batch.json`` and ``bench_batch.md`` to --out; the library and the outputs go to
--work (default: a temporary folder, removed at the end). Data: Sumner & Popović 2004.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from deftransfer.devtools import machine, say, subdivide, write_report

#: Formats written as one sequence file per job (the others: one mesh file per pose).
SEQUENCE_FORMATS = ("npz", "usdc", "usda")


def _subdivided_pairs(pairs: np.ndarray, n_faces_tgt: int) -> np.ndarray:
    """Pairs onto a once-subdivided target: :func:`deftransfer.devtools.subdivide` puts face f's
    children at f + k·m."""
    return np.concatenate([np.c_[pairs[:, 0], pairs[:, 1] + k * n_faces_tgt] for k in range(4)])


def _frames(gallop, frames: int) -> np.ndarray:
    """The first ``frames`` frames of the gallop, repeated as often as needed."""
    G = np.asarray(gallop)
    return G[np.arange(frames) % len(G)]


def build_library(work: Path, clips: int, frames: int, fmt: str, correspondence: Path | None) -> Path:
    """The poses, the two correspondences and the jobs file in ``work``; returns the jobs file."""
    from deftransfer import datasets
    from deftransfer.io import load_correspondence, save_correspondence, write_mesh
    from deftransfer.io.sequences import write_sequence

    h = datasets.load_horse()
    if fmt in SEQUENCE_FORMATS:
        write_sequence(work / f"gallop.{fmt}", _frames(h.gallop, frames), h.F)
    else:
        gallop = work / "gallop"
        gallop.mkdir(parents=True, exist_ok=True)
        for i, V in enumerate(_frames(h.gallop, frames), start=1):
            write_mesh(gallop / f"gallop-{i:02d}.ply", V, h.F)
    if correspondence is not None:
        c = load_correspondence(correspondence)
        Vs, Fs, Vt, Ft, pairs = c.V_src, c.F_src, c.V_tgt, c.F_tgt, c.pairs
    else:
        cam = datasets.load_camel()
        Vs, Fs, Vt, Ft = np.array(h.V), np.array(h.F), np.array(cam.V), np.array(cam.F)
        pairs = np.array(datasets.triangle_pairs_horse_camel())
    save_correspondence(work / "camel.npz", Vs, Fs, Vt, Ft, pairs, {"bench": "camel"})
    Vt2, Ft2, _ = subdivide(np.array(Vt), np.array(Ft), 1)
    save_correspondence(
        work / "camel-sub.npz",
        Vs,
        Fs,
        Vt2,
        Ft2,
        _subdivided_pairs(pairs, Ft.shape[0]),
        {"bench": "subdivided"},
    )
    if fmt in SEQUENCE_FORMATS:
        jobs = [
            {"correspondence": f"{t}.npz", "poses": f"gallop.{fmt}", "output": f"{t}/clip-{c:03d}.{fmt}"}
            for t in ("camel", "camel-sub")
            for c in range(clips)
        ]
    else:
        jobs = [
            {
                "correspondence": f"{t}.npz",
                "poses": "gallop/*.ply",
                "output": f"{t}/clip-{c:03d}",
                "format": fmt,
            }
            for t in ("camel", "camel-sub")
            for c in range(clips)
        ]
    (work / "jobs.json").write_text(json.dumps({"jobs": jobs}))
    return work / "jobs.json"


def _spin(cpu: int, n: int, q) -> None:
    """A pure-Python loop of ``n`` steps on one CPU; puts its seconds on ``q``."""
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {cpu})
    t = time.perf_counter()
    x = 0
    for i in range(n):
        x += i * i
    q.put(time.perf_counter() - t)


def parallel_capacity(n: int = 10_000_000, repeats: int = 3) -> float:
    """How much more work 2 processes on 2 CPUs do than 1 (2.0 on two free cores), median of repeats.

    The ceiling of the 2 ÷ 1 worker ratio on this machine at this moment, independent of the batch.
    """
    import multiprocessing as mp

    ratios = []
    for _ in range(repeats):
        times = {}
        for cpus in ((0,), (0, 1)):
            q = mp.Queue()
            ps = [mp.Process(target=_spin, args=(c % (os.cpu_count() or 1), n, q)) for c in cpus]
            for p in ps:
                p.start()
            for p in ps:
                p.join()
            times[len(cpus)] = max(q.get() for _ in ps)
        ratios.append(2 * times[1] / times[2])
    return statistics.median(ratios)


def run_once(jobs: Path, out: Path, workers: int) -> dict:
    """One whole batch into an empty ``out``; the throughput and the summary's per-stage sums."""
    from deftransfer.batch import run_batch

    shutil.rmtree(out, ignore_errors=True)
    res = run_batch(jobs, out, workers=workers)
    assert res.ok, [j.errors for j in res.jobs if j.errors]
    s = res.to_json()
    n = s["totals"]["written"]
    per_target: dict = {}
    for j in s["jobs"]:
        t = per_target.setdefault(j["output"].split("/")[0], {"poses": 0, **dict.fromkeys(j["timings"], 0.0)})
        t["poses"] += j["written"]
        for k, v in j["timings"].items():
            t[k] += v
    factorizations = {}
    for w in s["factorizations"].values():
        for key, count in w.items():
            factorizations[key] = factorizations.get(key, 0) + count
    shutil.rmtree(out, ignore_errors=True)
    return {
        "workers": workers,
        "poses": n,
        "wall_s": s["wall_s"],
        "cluster_start_s": s["cluster_start_s"],
        "poses_per_s": n / s["wall_s"],
        "run_s": s["run_s"],
        "poses_per_s_running": n / s["run_s"],
        "per_target": per_target,
        "factorizations": factorizations,
    }


def overheads(runs: list[dict], target_keys: dict) -> dict:
    """Per target: correspondence load and factorization per worker that built it, and per pose costs."""
    out: dict = {"worker_start_s": statistics.median(r["cluster_start_s"] for r in runs)}
    for target in runs[0]["per_target"]:
        rows = []
        for r in runs:
            t = r["per_target"][target]
            n_fact = sum(n for k, n in r["factorizations"].items() if k in target_keys[target]) or 1
            rows.append(
                {
                    "load_s": t["load_s"] / n_fact,
                    "factor_s": t["factor_s"] / n_fact,
                    "read_per_pose_s": t["read_s"] / t["poses"],
                    "solve_per_pose_s": t["solve_s"] / t["poses"],
                    "write_per_pose_s": t["write_s"] / t["poses"],
                    "assemble_per_pose_s": t.get("assemble_s", 0.0) / t["poses"],
                }
            )
        out[target] = {k: statistics.median(row[k] for row in rows) for k in rows[0]}
    return out


def report(res: dict) -> str:
    L = [
        "# Benchmark: deftransfer batch, 1 and 2 local workers",
        "",
        f"{res['clips']} clips × {res['frames']} frames onto {', '.join(res['targets'])} "
        f"({res['poses']} poses per run, format {res['format']}); {res['repeats']} repeats, interleaved; "
        f"{res['machine']['cores']} cores; load average at the start {res['machine']['load_average']}.",
        "",
        "| workers | wall s | cluster start s | tasks s | poses/s (end to end) | poses/s (workers up) | factorizations |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in res["runs"]:
        L.append(
            f"| {r['workers']} | {r['wall_s']:.1f} | {r['cluster_start_s']:.1f} | {r['run_s']:.1f} | {r['poses_per_s']:.1f} | "
            f"{r['poses_per_s_running']:.1f} | {sum(r['factorizations'].values())} |"
        )
    L += [
        "",
        f"Median ratio 2 ÷ 1 worker: **{res['ratio_running']:.2f}×** with the workers up, "
        f"{res['ratio_end_to_end']:.2f}× end to end. The machine's own ceiling (2 pure-Python loops on 2 CPUs "
        f"÷ 1 on 1, before and after): {res['parallel_capacity'][0]:.2f}×, {res['parallel_capacity'][1]:.2f}×.",
        "",
        "| per-job overhead | " + " | ".join(res["targets"]) + " |",
        "|---|" + "---|" * len(res["targets"]),
    ]
    o = res["overheads"]
    keys = ["load_s", "factor_s", "read_per_pose_s", "solve_per_pose_s", "write_per_pose_s"]
    for k in keys + (["assemble_per_pose_s"] if res["format"] in SEQUENCE_FORMATS else []):
        L.append(f"| {k} | " + " | ".join(f"{1000 * o[t][k]:.1f} ms" for t in res["targets"]) + " |")
    L += ["", f"Worker start (local cluster of the run): {o['worker_start_s']:.1f} s.", ""]
    r = res.get("sequence_read")
    if r:
        L += [
            f"Reading frames {r['frames'][0]}–{r['frames'][1] - 1} of the {res['frames']}-frame {res['format']} "
            f"gallop as a task does: {1000 * r['range_s']:.1f} ms, peak resident set +{r['range_peak_mib']:.1f} MiB; "
            f"the whole file: {1000 * r['whole_s']:.1f} ms, +{r['whole_peak_mib']:.1f} MiB "
            f"(fresh processes, medians of {r['repeats']}).",
            "",
        ]
    return "\n".join(L)


#: Run in a fresh process: read frames ``start:stop`` of a sequence file as a batch task does
#: ("range") or the whole file ("whole"); print the seconds and how far the peak resident set
#: (USD's own C++ allocations included) rose above the resident set before the read (Linux: the
#: peak is reset through /proc/self/clear_refs first).
_READ_PROBE = """
import sys, time
def kib(key):
    return int(open("/proc/self/status").read().split(key + ":")[1].split()[0])
from pxr import Sdf, Usd, UsdGeom, Vt
import numpy as np
from deftransfer.io.sequences import load_sequence, read_sequence_frames
path, how, start, stop = sys.argv[1], sys.argv[2], int(sys.argv[3]), int(sys.argv[4])
open("/proc/self/clear_refs", "w").write("5")
base = kib("VmRSS")
t = time.perf_counter()
X = read_sequence_frames(path, start, stop) if how == "range" else load_sequence(path)[0]
t = time.perf_counter() - t
print(t, (kib("VmHWM") - base) / 1024, X.shape[0])
"""


def sequence_read(path: Path, frames: int, chunk: int = 64, repeats: int = 3) -> dict:
    """Seconds and peak-memory growth of reading the last ``chunk`` frames of a sequence file the way
    a batch task does (:func:`deftransfer.io.sequences.read_sequence_frames`), against reading the whole file (:func:`deftransfer.io.sequences.load_sequence`),
    each in a fresh process; medians of ``repeats``."""
    import subprocess

    start = max(0, frames - chunk)
    out: dict = {"frames": [start, frames], "repeats": repeats}
    for how in ("range", "whole"):
        rows = []
        for _ in range(repeats):
            argv = [sys.executable, "-c", _READ_PROBE, str(path), how, str(start), str(frames)]
            line = subprocess.run(argv, check=True, capture_output=True, text=True).stdout.split()
            rows.append((float(line[0]), float(line[1])))
        out[f"{how}_s"] = statistics.median(r[0] for r in rows)
        out[f"{how}_peak_mib"] = statistics.median(r[1] for r in rows)
    return out


def read_only(out: Path, frames: int, repeats: int = 3) -> int:
    """``--read-only``: :func:`sequence_read` on the gallop (``frames`` frames) in every sequence format,
    and in a compressed ``.npz`` (which this project never writes)."""
    from deftransfer import datasets
    from deftransfer.io.sequences import write_sequence

    h = datasets.load_horse()
    X = _frames(h.gallop, frames)
    rows = {}
    with tempfile.TemporaryDirectory(prefix="bench_batch-read-") as tmp:
        for fmt in SEQUENCE_FORMATS:
            write_sequence(Path(tmp) / f"g.{fmt}", X, h.F)
            rows[fmt] = sequence_read(Path(tmp) / f"g.{fmt}", frames, repeats=repeats)
        np.savez_compressed(Path(tmp) / "c.npz", points=X, faces=h.F)
        rows["npz (compressed)"] = sequence_read(Path(tmp) / "c.npz", frames, repeats=repeats)
    L = [
        f"# Reading one task's frames of a {frames}-frame horse sequence ({len(h.V)} vertices)",
        "",
        f"Frames {rows['npz']['frames'][0]}–{frames - 1} as a batch task reads them, against the whole file; "
        f"fresh processes, medians of {repeats}; peak resident set above the one before the read.",
        "",
        "| format | chunk ms | chunk peak MiB | whole ms | whole peak MiB |",
        "|---|---|---|---|---|",
    ]
    for fmt, r in rows.items():
        L.append(
            f"| {fmt} | {1000 * r['range_s']:.1f} | {r['range_peak_mib']:.1f} | {1000 * r['whole_s']:.1f} | "
            f"{r['whole_peak_mib']:.1f} |"
        )
    text = "\n".join(L) + "\n"
    doc = {"frames": frames, "n_vertices": len(h.V), "formats": rows, "machine": machine()}
    write_report(out, "bench_batch_read", text, doc)
    print(text)
    return 0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, default=Path("out"))
    ap.add_argument("--clips", type=int, default=50)
    ap.add_argument("--frames", type=int, default=48)
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--format", choices=("obj", "ply", "off", *SEQUENCE_FORMATS), default="ply")
    ap.add_argument("--correspondence", type=Path, help="horse → camel correspondence file")
    ap.add_argument("--work", type=Path, help="folder for the library and the outputs (default: temporary)")
    ap.add_argument(
        "--read-only",
        action="store_true",
        help="only measure reading one task's frames against the whole file, for every sequence format",
    )
    ap.add_argument("--smoke", action="store_true", help="1 clip of 4 frames, one repeat: does it run")
    args = ap.parse_args(argv)
    if args.smoke:
        args.clips, args.frames, args.repeats = 1, 4, 1
    if min(args.clips, args.frames, args.repeats) < 1:
        say("error: --clips, --frames and --repeats must be at least 1")
        return 2
    if args.read_only:
        return read_only(args.out, args.frames, 1 if args.smoke else 3)
    if args.correspondence is not None and not args.correspondence.is_file():
        print(f"error: --correspondence {args.correspondence}: no such file", file=sys.stderr)
        return 2
    from deftransfer.batch import read_jobs

    args.out.mkdir(parents=True, exist_ok=True)
    work = args.work or Path(tempfile.mkdtemp(prefix="bench_batch-"))
    target_keys: dict = {}
    try:
        jobs = build_library(work, args.clips, args.frames, args.format, args.correspondence)
        load_before = [round(x, 2) for x in os.getloadavg()]
        for j in read_jobs(jobs, work / "out"):
            target_keys.setdefault(j.output.split("/")[0], set()).add(j.solver_key)
        capacity_before = parallel_capacity(*((100_000, 1) if args.smoke else ()))
        runs = []
        for r in range(args.repeats):
            for workers in (1, 2):
                runs.append(run_once(jobs, work / "out", workers))
                x = runs[-1]
                print(
                    f"repeat {r + 1}, {workers} worker(s): {x['poses']} poses in {x['wall_s']:.1f} s "
                    f"({x['poses_per_s_running']:.1f} poses/s with the workers up)",
                    file=sys.stderr,
                    flush=True,
                )
        capacity_after = parallel_capacity(*((100_000, 1) if args.smoke else ()))
        seq_read = (
            sequence_read(work / f"gallop.{args.format}", args.frames, repeats=1 if args.smoke else 3)
            if args.format in SEQUENCE_FORMATS
            else None
        )
    finally:
        if args.work is None:
            shutil.rmtree(work, ignore_errors=True)
    one = [r for r in runs if r["workers"] == 1]
    two = [r for r in runs if r["workers"] == 2]
    res = {
        "clips": args.clips,
        "frames": args.frames,
        "format": args.format,
        "repeats": args.repeats,
        "targets": sorted(target_keys),
        "poses": runs[0]["poses"],
        "runs": runs,
        "ratio_running": statistics.median(
            b["poses_per_s_running"] / a["poses_per_s_running"] for a, b in zip(one, two)
        ),
        "ratio_end_to_end": statistics.median(b["poses_per_s"] / a["poses_per_s"] for a, b in zip(one, two)),
        "overheads": overheads(runs, target_keys),
        "parallel_capacity": [capacity_before, capacity_after],
        "sequence_read": seq_read,
        "machine": {**machine(), "load_average": load_before},
    }
    text = report(res)
    write_report(args.out, "bench_batch", text, res)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
