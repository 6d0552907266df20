"""Benchmark the correspondence's closest valid points: the compiled search against libigl's AABB.

    python scripts/bench_closest.py [--out DIR] [--rounds N]

In one process, on the bundled horse and camel with the 107 bundled markers (the defaults of
``compute_correspondence``): whole correspondences alternating with the compiled kernels and without
them (``DEFTRANSFER_NATIVE=0``: libigl's AABB, scipy's k-d tree of the centroids and the numpy
candidate search), ``--rounds`` of each (at least 3), medians of the total and of the closest-point
queries' part (``IterationStats.closest_s``), and their ratios. Then, on the 28 query batches of one
more run, not timed (the deformed source's vertices, as the solver asks them), the searches alone,
interleaved, one batch after the other: libigl's AABB as the solver lays it out, the compiled
hierarchy without a starting face and started from each vertex's closest face of the batch before,
and the whole closest-valid search both ways. Writes ``bench_closest.json`` and ``bench_closest.md``.

Interleaving in one process is what makes the ratios trustworthy on a shared machine whose speed
drifts between runs. Data: the bundled horse and camel of Sumner & Popović 2004 (research use; cite
the paper).
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

from _report import write_report


def _inputs():
    from deftransfer import datasets
    from deftransfer.markers import read_markers

    h, c = datasets.load_horse(), datasets.load_camel()
    M = read_markers(datasets.marker_path("Golevka/horse_camel.cons"))
    return np.array(h.V), np.array(h.F), np.array(c.V), np.array(c.F), M


def _correspondences(rounds: int) -> tuple[dict, list, object]:
    """Whole correspondences, compiled and not in turn; then one more compiled run, not timed, that
    records its query batches (positions and normals in the solver's order) and its solver."""
    from deftransfer import _closest as cl
    from deftransfer import _native
    from deftransfer import correspondence as co

    args = _inputs()
    batches: list = []
    seen: dict = {}
    plain_closest = co.CorrespondenceSolver._closest

    def recording(self, V):
        o = self._order
        N = np.take(cl.vertex_normals(V, self.F_src, self._incid), o, axis=0)
        batches.append((np.take(V, o, axis=0), N))
        seen["solver"] = self
        return plain_closest(self, V)

    out: dict = {"native": [], "libigl": []}
    saved = os.environ.get(_native.ENV)
    try:
        for r in range(rounds):
            for name in ("native", "libigl") if r % 2 == 0 else ("libigl", "native"):
                os.environ[_native.ENV] = "1" if name == "native" else "0"
                t0 = time.perf_counter()
                res = co.compute_correspondence(*args)
                total = time.perf_counter() - t0
                out[name].append(
                    {
                        "total_s": total,
                        "closest_s": float(sum(it.closest_s for it in res.iterations)),
                        "pairs": int(len(res.pairs)),
                    }
                )
                print(f"round {r + 1} {name}: total {total:.3f} s, closest points "
                      f"{out[name][-1]['closest_s']:.3f} s", file=sys.stderr)  # fmt: skip
        os.environ[_native.ENV] = "1"
        co.CorrespondenceSolver._closest = recording
        co.compute_correspondence(*args)
    finally:
        co.CorrespondenceSolver._closest = plain_closest
        if saved is None:
            os.environ.pop(_native.ENV, None)
        else:
            os.environ[_native.ENV] = saved
    return out, batches, seen["solver"]


def _searches(batches: list, solver, repeats: int) -> dict:
    """The query batches through each search, interleaved batch by batch (seconds summed over the
    28 batches; medians over ``repeats``)."""
    import igl

    from deftransfer import _closest as cl
    from deftransfer import _native

    V, F = solver.V_tgt, solver.F_tgt
    aabb = igl.AABB()
    aabb.init(V, F)
    tree = cl.HintedTree(_native.kernels(), V, F)
    kd = solver.centroid_tree
    inc = solver._tgt_incid
    fn = solver._tn
    cand = solver.params.candidates
    names = [
        "libigl AABB",
        "compiled, no start",
        "compiled, started",
        "valid: numpy + AABB",
        "valid: compiled",
    ]
    runs = {n: [] for n in names}
    for _ in range(repeats):
        t = dict.fromkeys(names, 0.0)
        hint = None
        for P, N in batches:
            s = time.perf_counter()
            cl._aabb_query(aabb, V, F, P)
            t[names[0]] += time.perf_counter() - s
            s = time.perf_counter()
            tree.squared_distance(V, F, P)
            t[names[1]] += time.perf_counter() - s
            s = time.perf_counter()
            _, I, _ = tree.squared_distance(V, F, P, hint)
            t[names[2]] += time.perf_counter() - s
            s = time.perf_counter()
            cl.closest_valid_points(P, N, V, F, aabb, fn, kd, cand, inc)
            t[names[3]] += time.perf_counter() - s
            s = time.perf_counter()
            tree.closest_valid(P, N, fn, inc, cand, hint)
            t[names[4]] += time.perf_counter() - s
            hint = I
        for n in names:
            runs[n].append(t[n])
    return {n: float(np.median(v)) for n, v in runs.items()}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("out"))
    ap.add_argument("--rounds", type=int, default=5, help="correspondences of each kind (at least 3)")
    args = ap.parse_args(argv)
    from deftransfer import _native

    if not _native.load():
        print(
            f"bench_closest: the compiled kernels are not available ({_native.load_error})", file=sys.stderr
        )
        return 2
    rounds = max(3, args.rounds)
    corr, batches, solver = _correspondences(rounds)
    med = {
        k: {m: float(np.median([r[m] for r in v])) for m in ("total_s", "closest_s")} for k, v in corr.items()
    }
    search = _searches(batches, solver, max(3, rounds // 2))
    base = search["libigl AABB"]
    lines = [
        f"Horse → camel correspondence, {rounds} of each kind alternating in one process (medians):",
        "",
        "| closest points by | total | closest-point queries | pairs |",
        "|---|---|---|---|",
    ]
    for k, label in (("native", "the compiled search"), ("libigl", "libigl's AABB + numpy")):
        lines.append(f"| {label} | {med[k]['total_s']:.3f} s ({med[k]['total_s'] / med['libigl']['total_s']:.2f}×) "
                     f"| {med[k]['closest_s']:.3f} s ({med[k]['closest_s'] / med['libigl']['closest_s']:.2f}×) "
                     f"| {corr[k][0]['pairs']} |")  # fmt: skip
    lines += [
        "",
        f"The {len(batches)} query batches of one run ({batches[0][0].shape[0]} points each), each search in "
        "turn (seconds for all batches, medians):",
        "",
        "| search | time | ÷ libigl's AABB |",
        "|---|---|---|",
    ]
    lines += [f"| {n} | {v:.3f} s | {v / base:.2f} |" for n, v in search.items()]
    text = "\n".join(lines) + "\n"
    print(text)
    write_report(
        args.out, "bench_closest", text,
        {"rounds": corr, "medians": med, "searches_s": search, "machine": platform.platform(),
         "cpus": os.cpu_count()},
    )  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
