"""Benchmark the sparse Cholesky backends on the two systems the toolkit factors.

    python scripts/benchmarks/bench_solve.py [--out DIR] [--repeats N] [--columns 1,3,16,48,144,192]
                                             [--systems camel,horse] [--smoke]

Systems, assembled here through the public geometry functions:

* ``camel``: the transfer's normal matrix on the camel (gradient formulation, unit weights, the
  bundled horse→camel triangle pairs, one anchor vertex removed), 21,886 unknowns;
* ``horse``: the correspondence's matrix on the horse (smoothness + identity, w_C = 1000 on every
  vertex), 25,274 unknowns (vertices and fourth vertices).

For every available backend of :mod:`deftransfer.linalg`, and for cvxopt's own CHOLMOD interface as a
reference (``cvxopt-api``: the same library, solved one column at a time by cvxopt), and for the
``cholmod`` backend without the compiled kernels (``cholmod-solve2``: every call under
``DEFTRANSFER_NATIVE=0``, so CHOLMOD's own factorization and ``cholmod_solve2``): the first
factorization, a refactorization with the same pattern, and the back-substitution per right-hand
side for blocks of k columns (a fresh factor's first solve of k columns apart from the second), as medians over ``--repeats`` interleaved rounds, wall clock and CPU
time (all threads), and GFlop/s counted as 4·nnz(L) per column with nnz(L) of CHOLMOD's analysis.
Writes ``bench_solve.json`` and ``bench_solve.md``. ``--smoke``: one round, 3 and 16 columns, the
camel only (the test suite's run).

Data: the bundled horse and camel of Sumner & Popović 2004 (research use; cite the paper).
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np
import scipy.sparse as sp

from deftransfer.devtools import machine, say, write_report

#: The environment variable that switches the compiled kernels off (read on every call).
NATIVE_ENV = "DEFTRANSFER_NATIVE"


def camel_system() -> sp.csc_matrix:
    """The transfer's normal matrix ``Aᵀ A`` on the camel, the lowest used vertex anchored."""
    from deftransfer import datasets
    from deftransfer import geometry as geo

    c, pairs = datasets.load_camel(), datasets.triangle_pairs_horse_camel()
    V, F = np.array(c.V), np.array(c.F)
    A = geo.gradient_operator(V, F, pairs[:, 1], geo.inverse_frames(V, F))
    used = geo.unique_ints(F[geo.unique_ints(pairs[:, 1])].ravel())
    keep = used[1:]
    return (A.T @ A).tocsc()[keep][:, keep].tocsc()


def horse_system(w_C: float = 1000.0) -> sp.csc_matrix:
    """The correspondence's matrix on the horse: ``A_Sᵀ A_S + 0.001 A_Iᵀ A_I + w_C`` on the vertices."""
    from deftransfer import datasets
    from deftransfer import geometry as geo

    h = datasets.load_horse()
    V, F = np.array(h.V), np.array(h.F)
    A = geo.frame_operator(V, F)
    adj = geo.face_adjacency(F, V.shape[0])
    rows = lambda f: (3 * f[:, None] + np.arange(3)).ravel()  # noqa: E731
    A_S = (A[rows(adj[:, 0])] - A[rows(adj[:, 1])]).tocsr()
    N = A.shape[1]
    d = np.r_[np.full(V.shape[0], w_C), np.zeros(N - V.shape[0])]
    return (A_S.T @ A_S + 1e-3 * (A.T @ A) + sp.diags(d)).tocsc()


class _CvxoptApi:
    """cvxopt's CHOLMOD interface (``cholmod.symbolic`` / ``numeric`` / ``solve``) as a reference."""

    backend = "cvxopt-api"

    def __init__(self, K):
        import cvxopt
        import cvxopt.cholmod

        self._c = cvxopt
        cvxopt.cholmod.options["supernodal"] = 2
        self._A = self._lower(K)
        self._F = cvxopt.cholmod.symbolic(self._A, uplo="L")
        cvxopt.cholmod.numeric(self._A, self._F)

    def _lower(self, K):
        L = sp.tril(K).tocoo()
        c = self._c
        return c.spmatrix(c.matrix(L.data), c.matrix(L.row.astype(int)), c.matrix(L.col.astype(int)), K.shape)

    def refactor(self, K):
        self._c.cholmod.numeric(self._lower(K), self._F)

    def solve(self, B):
        X = self._c.matrix(B)
        self._c.cholmod.solve(self._F, X)
        return np.array(X)


class _CholmodSolve2:
    """The ``cholmod`` backend without the compiled kernels: CHOLMOD's own factorization and
    ``cholmod_solve2``, every call made under ``DEFTRANSFER_NATIVE=0``."""

    backend = "cholmod-solve2"

    def __init__(self, K):
        from deftransfer.linalg import CholeskyFactor

        self._f = self._numpy(CholeskyFactor, K, "cholmod")

    @staticmethod
    def _numpy(fn, *args):
        saved = os.environ.get(NATIVE_ENV)
        os.environ[NATIVE_ENV] = "0"
        try:
            return fn(*args)
        finally:
            if saved is None:
                os.environ.pop(NATIVE_ENV)
            else:
                os.environ[NATIVE_ENV] = saved

    def refactor(self, K):
        self._numpy(self._f.refactor, K)

    def solve(self, B):
        return self._numpy(self._f.solve, B)


def _timed(fn):
    w, c = time.perf_counter(), time.process_time()
    out = fn()
    return out, time.perf_counter() - w, time.process_time() - c


def _make(backend, K):
    from deftransfer.linalg import CholeskyFactor

    extra = {"cvxopt-api": _CvxoptApi, "cholmod-solve2": _CholmodSolve2}
    return extra[backend](K) if backend in extra else CholeskyFactor(K, backend)


def bench_system(K, backends, columns, repeats, rng) -> list[dict]:
    """Interleaved rounds: every backend's factor, refactor and solves in each round; medians."""
    raw: dict = {}
    factors = {b: _make(b, K) for b in backends}  # a first factorization each, untimed (warm-up)
    Bs = {k: rng.standard_normal((K.shape[0], k)) for k in columns}
    for _ in range(repeats):
        for b in backends:
            f, w, c = _timed(lambda b=b: _make(b, K))
            raw.setdefault((b, "factor"), []).append((w, c))
            _, w, c = _timed(lambda f=f: f.refactor(K))
            raw.setdefault((b, "refactor"), []).append((w, c))
            factors[b] = f
            for k in columns:
                _, w, c = _timed(lambda f=f, k=k: f.solve(Bs[k]))  # a fresh factor's first solve of k columns
                raw.setdefault((b, f"first{k}"), []).append((w / k, c / k))
                X, w, c = _timed(lambda f=f, k=k: f.solve(Bs[k]))
                raw.setdefault((b, k), []).append((w / k, c / k))
                rel = float(np.linalg.norm(K @ X - Bs[k]) / np.linalg.norm(Bs[k]))
                raw.setdefault((b, "residual"), []).append(rel)
    rows = []
    for b in backends:
        med = {key[1]: np.median(np.array(v), axis=0) for key, v in raw.items() if key[0] == b}
        row = {"backend": b, "max_rel_residual": float(np.max(raw[(b, "residual")]))}
        row.update(factor_s=float(med["factor"][0]), factor_cpu_s=float(med["factor"][1]))
        row.update(refactor_s=float(med["refactor"][0]), refactor_cpu_s=float(med["refactor"][1]))
        row["solve_per_column_s"] = {str(k): float(med[k][0]) for k in columns}
        row["solve_per_column_cpu_s"] = {str(k): float(med[k][1]) for k in columns}
        row["first_solve_per_column_s"] = {str(k): float(med[f"first{k}"][0]) for k in columns}
        row["first_solve_per_column_cpu_s"] = {str(k): float(med[f"first{k}"][1]) for k in columns}
        rows.append(row)
    return rows


def _structure(K) -> dict:
    """nnz(L), stored entries and supernodes of the cholmod backend's factor of K. The factor's size
    has no public read-out yet: this is the one private read of this maintainer's tool (it fails
    loudly, in tests/test_scripts.py, when the backend changes)."""
    from deftransfer.linalg import CholeskyFactor, available_backends

    if "cholmod" not in available_backends():
        return {"nnz_L": 0, "stored": 0, "supernodal": None, "n_supernodes": 0}
    return CholeskyFactor(K, "cholmod").structure()


def _markdown(doc) -> str:
    cols = doc["columns"]
    out = [
        f"# Cholesky backends ({doc['machine']['cpus']} CPUs, {doc['repeats']} interleaved rounds, medians)",
        "",
    ]
    for name, s in doc["systems"].items():
        out += [f"## {name}: n = {s['n']}, nnz(K) = {s['nnz_K']}, nnz(L) = {s['nnz_L']} "
                f"({'supernodal' if s.get('supernodal') else 'simplicial'} factor of the cholmod backend, "
                f"{s['n_supernodes']} supernodes, {s['stored']} stored)", ""]  # fmt: skip
        head = "| backend | factor ms | refactor ms | " + " | ".join(f"k={k} ms/col" for k in cols)
        out += [head + " | GFlop/s at k=max |", "|" + "---|" * (len(cols) + 4)]
        for r in s["backends"]:
            per = [r["solve_per_column_s"][str(k)] for k in cols]
            cpu = [r["solve_per_column_cpu_s"][str(k)] for k in cols]
            cells = [f"{1e3 * p:.3f} ({1e3 * c:.3f})" for p, c in zip(per, cpu)]
            gf = 4 * s["nnz_L"] / per[-1] / 1e9  # 0 without CHOLMOD's analysis
            out.append(
                f"| {r['backend']} | {1e3 * r['factor_s']:.1f} ({1e3 * r['factor_cpu_s']:.1f}) | "
                f"{1e3 * r['refactor_s']:.1f} ({1e3 * r['refactor_cpu_s']:.1f}) | " + " | ".join(cells) + f" | {gf:.1f} |"
            )  # fmt: skip
        out.append("")
    out.append(
        "Wall clock, CPU time (all threads) in parentheses; the second solve of each k on a fresh factor."
    )
    out.append("")
    for name, s in doc["systems"].items():
        out.append(f"First solve of a fresh factor, {name}, ms per column (CPU):")
        for r in s["backends"]:
            cells = ", ".join(f"k={k}: {1e3 * r['first_solve_per_column_s'][str(k)]:.3f} "
                              f"({1e3 * r['first_solve_per_column_cpu_s'][str(k)]:.3f})" for k in cols)  # fmt: skip
            out.append(f"- {r['backend']}: {cells}")
        out.append("")
    return "\n".join(out) + "\n"


def main(argv=None) -> int:
    from deftransfer.linalg import available_backends

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("out"))
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--columns", default="1,3,16,48,144,192")
    ap.add_argument("--systems", default="camel,horse")
    ap.add_argument("--smoke", action="store_true", help="one round, 3 and 16 columns, the camel only")
    a = ap.parse_args(argv)
    build = {"camel": camel_system, "horse": horse_system}
    if a.smoke:
        a.repeats, a.columns, a.systems = 1, "3,16", "camel"
    try:
        columns = [int(x) for x in a.columns.split(",")]
        systems = a.systems.split(",")
        if a.repeats < 1 or min(columns) < 1 or not set(systems) <= set(build):
            raise ValueError
    except ValueError:
        say(
            "error: --columns should be positive whole numbers, --repeats ≥ 1 and --systems among "
            f"{', '.join(build)}; got {a.columns!r}, {a.repeats}, {a.systems!r}"
        )
        return 2
    backends = [b for b in available_backends() if b != "igl"]
    if "cholmod" in backends:
        backends += ["cvxopt-api", "cholmod-solve2"]
    if "igl" in available_backends():
        backends.append("igl")
    doc = {"columns": columns, "repeats": a.repeats, "systems": {}}
    doc["machine"] = {**machine(), "cpus": os.cpu_count()}
    rng = np.random.default_rng(0)
    for name in systems:
        K = build[name]()
        s = {"n": int(K.shape[0]), "nnz_K": int(K.nnz), **_structure(K)}
        s["backends"] = bench_system(K, backends, columns, a.repeats, rng)
        doc["systems"][name] = s
    write_report(a.out, "bench_solve", _markdown(doc), doc)
    print(_markdown(doc))
    return 0


if __name__ == "__main__":
    sys.exit(main())
