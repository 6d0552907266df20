"""Where the back-substitution sits against this machine's dense BLAS and memory bandwidth.

    python scripts/roofline.py [--out DIR] [--repeats N] [--columns 1,3,16,48,144]

Measures, with numpy/scipy's BLAS at 1 and at 2 threads (threadpoolctl):

* GEMM (``C = A B``, n×n, 2n³ flops) and TRSM (triangular solve with n right-hand sides, n³ flops),
  for a large n and for the small shapes of a supernode (h×w blocks times w×k right-hand sides);
* memory bandwidth: a streaming copy (16 bytes moved per element) and a triad ``a = b + s c`` in two
  ufunc passes (``t = s c``, ``a = b + t``: 40 bytes per element), on arrays far larger than cache;

then the back-substitution of each Cholesky backend on the camel transfer system (as in
scripts/bench_solve.py) for blocks of k right-hand sides: flops 4·nnz(L) per column (nnz(L) of
CHOLMOD's analysis), and the roofline bound ``min(GEMM peak, I · bandwidth)`` with the arithmetic
intensity ``I = 4·nnz(L)·k / (12·nnz(L)·2 + 8·n·k·4)`` flop/byte (the factor's values and row indices
read on each of the two sweeps, the block of right-hand sides read and written on each), with the
default backend's rate as a fraction of that bound. Writes
``roofline.json`` and ``roofline.md``.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np
import scipy.linalg.blas as fblas
from threadpoolctl import threadpool_limits


def _best(fn, repeats: int) -> float:
    """Median wall time of ``fn()`` over ``repeats`` calls, after one untimed call."""
    fn()
    t = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        t.append(time.perf_counter() - t0)
    return float(np.median(t))


def dense_rates(repeats: int, rng) -> dict:
    """GFlop/s of GEMM and TRSM (large and supernode-sized) and GB/s of copy and triad, by thread count."""
    n = 1500
    A, B = rng.standard_normal((n, n)), rng.standard_normal((n, n))
    T = np.asfortranarray(np.tril(A) + n * np.eye(n))
    Bf = np.asfortranarray(B)
    m = 1 << 24  # 128 MiB per array
    a, b, c, tmp = np.empty(m), rng.standard_normal(m), rng.standard_normal(m), np.empty(m)
    small = [(22, 7, 3), (22, 7, 144), (60, 20, 144)]  # (rows h, width w, right-hand sides k)
    out = {}
    for threads in (1, 2):
        with threadpool_limits(limits=threads, user_api="blas"):
            r = {"gemm_gflops": 2 * n**3 / _best(lambda: A @ B, repeats) / 1e9}
            r["trsm_gflops"] = n**3 / _best(lambda: fblas.dtrsm(1.0, T, Bf, lower=1), repeats) / 1e9
            for h, w, k in small:
                L, X = rng.standard_normal((h, w)), rng.standard_normal((w, k))
                reps = max(repeats, 200)
                t = _best(lambda L=L, X=X: [L @ X for _ in range(100)], reps // 100 + 1) / 100
                r[f"gemm_{h}x{w}x{k}_gflops"] = 2 * h * w * k / t / 1e9
                r[f"gemm_{h}x{w}x{k}_us"] = t * 1e6
        out[str(threads)] = r
    out["copy_gbs"] = 16 * m / _best(lambda: np.copyto(a, b), repeats) / 1e9
    out["triad_gbs"] = (
        40 * m / _best(lambda: (np.multiply(c, 3.0, out=tmp), np.add(b, tmp, out=a)), repeats) / 1e9
    )
    return out


def backsub(columns, repeats, rng) -> dict:
    """Per-column back-substitution time of every backend on the camel system, interleaved rounds."""
    from bench_solve import camel_system
    from deftransfer.linalg import CholeskyFactor, available_backends

    K = camel_system()
    n = K.shape[0]
    nnz_L = (
        CholeskyFactor(K, "cholmod")._cholmod.structure()["nnz_L"]
        if "cholmod" in available_backends()
        else None
    )
    facs = {b: CholeskyFactor(K, b) for b in available_backends()}
    Bs = {k: rng.standard_normal((n, k)) for k in columns}
    raw: dict = {}
    for _ in range(repeats):
        for b, f in facs.items():
            for k in columns:
                f.solve(Bs[k])  # the workspace of this k, once
                t0 = time.perf_counter()
                f.solve(Bs[k])
                raw.setdefault(b, {}).setdefault(k, []).append((time.perf_counter() - t0) / k)
    per = {b: {str(k): float(np.median(v)) for k, v in d.items()} for b, d in raw.items()}
    return {"n": n, "nnz_L": nnz_L, "per_column_s": per}


def _bound(nnz_L, n, k, peak, bw):
    intensity = 4 * nnz_L * k / (12 * nnz_L * 2 + 8 * n * k * 4)
    return intensity, min(peak, intensity * bw)


def _markdown(doc) -> str:
    d, s = doc["dense"], doc["backsub"]
    out = ["# Roofline of the back-substitution (camel transfer system)", ""]
    out += [
        f"{doc['cpus']} CPUs, load average at the start {doc['loadavg_at_start'][0]:.1f}; medians of {doc['repeats']}.",
        "",
    ]
    out += [
        "| BLAS threads | GEMM GFlop/s | TRSM GFlop/s | "
        + " | ".join(k for k in d["1"] if k.endswith("_us"))
        + " |"
    ]
    out += ["|---|---|---|" + "---|" * sum(k.endswith("_us") for k in d["1"])]
    for th in ("1", "2"):
        r = d[th]
        small = " | ".join(
            f"{r[k]:.2f} µs ({r[k.replace('_us', '_gflops')]:.1f} GF/s)" for k in r if k.endswith("_us")
        )
        out.append(f"| {th} | {r['gemm_gflops']:.1f} | {r['trsm_gflops']:.1f} | {small} |")
    out += ["", f"Memory bandwidth: copy {d['copy_gbs']:.1f} GB/s, triad {d['triad_gbs']:.1f} GB/s.", ""]
    nnz, n = s["nnz_L"], s["n"]
    cols = doc["columns"]
    out += [f"n = {n}, nnz(L) = {nnz}: {4 * nnz / 1e6:.2f} MFlop per right-hand side.", ""]
    best = doc.get("default_backend")
    ratio_head = f" | {best} ÷ bound" if best in s["per_column_s"] else ""
    out += [
        "| k | intensity flop/B | bound GFlop/s (1 thread) | "
        + " | ".join(s["per_column_s"])
        + ratio_head
        + " |"
    ]
    out += ["|---|---|---|" + "---|" * (len(s["per_column_s"]) + bool(ratio_head))]
    for k in cols:
        inten, bound = _bound(nnz, n, k, d["1"]["gemm_gflops"], d["triad_gbs"])
        cells = [
            f"{4 * nnz / v[str(k)] / 1e9:.2f} GF/s ({1e3 * v[str(k)]:.3f} ms)"
            for v in s["per_column_s"].values()
        ]
        if ratio_head:
            cells.append(f"{4 * nnz / s['per_column_s'][best][str(k)] / 1e9 / bound:.2f}")
        out.append(f"| {k} | {inten:.2f} | {bound:.1f} | " + " | ".join(cells) + " |")
    return "\n".join(out) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("bench-out"))
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--columns", default="1,3,16,48,144")
    a = ap.parse_args(argv)
    try:
        columns = [int(x) for x in a.columns.split(",")]
        if a.repeats < 1 or min(columns) < 1:
            raise ValueError
    except ValueError:
        print(
            f"error: --columns should be positive whole numbers and --repeats ≥ 1, got {a.columns!r}, {a.repeats}"
        )
        return 2
    from deftransfer.linalg import default_backend

    rng = np.random.default_rng(0)
    doc = {
        "columns": columns,
        "repeats": a.repeats,
        "cpus": os.cpu_count(),
        "loadavg_at_start": os.getloadavg(),
        "default_backend": default_backend(),
    }
    doc["dense"] = dense_rates(a.repeats, rng)
    doc["backsub"] = backsub(columns, a.repeats, rng)
    if doc["backsub"]["nnz_L"] is None:
        print("error: the roofline needs the cholmod backend (for nnz(L)), which is not installed here")
        return 2
    a.out.mkdir(parents=True, exist_ok=True)
    (a.out / "roofline.json").write_text(json.dumps(doc, indent=1))
    (a.out / "roofline.md").write_text(_markdown(doc))
    print(_markdown(doc))
    return 0


if __name__ == "__main__":
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    sys.exit(main())
