"""Plots of the benchmark: the transfer's per-pose and set-up time of every configuration at the paper's
size against the naive baseline, and how every stage's time grows with the mesh size (log-log, slopes).

    python scripts/figures/fig_performance.py --bench out/bench.json --out DIR

``--bench`` is the JSON that ``scripts/benchmarks/bench.py --out out`` writes. ``fig_performance.png``:
the transfer rows of its smallest size (``{formulation, backend, kernels, setup_s, per_pose_s, ...}``)
against ``naive``, the baseline that rebuilds and refactors the system for every pose.
``fig_scaling.png``, when the JSON holds at least two sizes: time against target faces on log-log axes
for the correspondence and the default configuration's assembly, factorization and per-pose time,
each with the slope k of time ∝ faces^k. Without ``--bench``, or with a JSON that lacks these, the
script says so and exits with status 2: it plots measurements, it does not make them.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from deftransfer.devtools import figures as fig
from deftransfer.devtools import growth_exponent


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--bench", type=Path, help="bench.json from scripts/benchmarks/bench.py")
    ap.add_argument("--out", type=Path, required=True, help="folder for the figures")
    args = ap.parse_args(argv)
    if args.bench is None:
        fig.say(
            "error: no benchmark JSON given; run `python scripts/benchmarks/bench.py --out out`, then "
            "`python scripts/figures/fig_performance.py --bench out/bench.json --out DIR`"
        )
        return 2
    try:
        doc = json.loads(args.bench.read_text())
        smallest = min(r["faces_tgt"] for r in doc["transfer"])
        rows = [r for r in doc["transfer"] if r["faces_tgt"] == smallest]
        labels = [f"{r['formulation']}\n{r['backend']}\n{r.get('kernels', 'native')}" for r in rows]
        per_pose = np.array([r["per_pose_s"] for r in rows]) * 1e3
        setup = np.array([r["setup_s"] for r in rows]) * 1e3
        naive_ms = float(doc["naive"][0]["per_pose_s"]) * 1e3
        series = _series(doc)
    except (OSError, ValueError, KeyError, TypeError, IndexError) as exc:
        fig.say(f"error: cannot read the benchmark {args.bench}: {exc}")
        return 2
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    args.out.mkdir(parents=True, exist_ok=True)
    x = np.arange(len(rows))
    colors = ["#3b6fb6" if r["formulation"] == "gradient" else "#d08c3c" for r in rows]
    f, (a1, a2) = plt.subplots(1, 2, figsize=(11, 4.2), dpi=100)
    a1.bar(x, per_pose, color=colors)
    a1.axhline(naive_ms, color="#b22222", ls="--", lw=1.2)
    a1.text(
        len(rows) - 0.5,
        naive_ms * 1.12,
        f"naive: rebuild + refactor per pose, {naive_ms:.0f} ms",
        ha="right",
        va="bottom",
        fontsize=8,
        color="#b22222",
    )
    for xi, v in zip(x, per_pose):
        a1.text(xi, v * 1.08, f"{v:.1f}", ha="center", va="bottom", fontsize=8)
    a1.set_yscale("log")
    a1.set_ylim(min(per_pose.min(), naive_ms) / 2, max(per_pose.max(), naive_ms) * 3)
    a1.set_ylabel("per pose (ms, log scale)")
    a1.set_title(f"per pose, batch of 48 frames ({smallest} target faces)", fontsize=10)
    a2.bar(x, setup, color=colors)
    for xi, v in zip(x, setup):
        a2.text(xi, v + setup.max() * 0.02, f"{v:.0f}", ha="center", va="bottom", fontsize=8)
    a2.set_ylim(0, setup.max() * 1.15)
    a2.set_ylabel("setup: assembly + factorization (ms)")
    a2.set_title("setup, once per correspondence", fontsize=10)
    for a in (a1, a2):
        a.set_xticks(x, labels, fontsize=8)
        a.spines[["top", "right"]].set_visible(False)
    f.tight_layout()
    fig.save_figure(f, args.out / "fig_performance.png")
    if series is not None:
        scaling(series, args.out)
    return 0


def _series(doc: dict) -> list | None:
    """The scaling figure's series from bench.json: the correspondence, and the assembly,
    factorization and per pose of the gradient formulation with the compiled kernels and the backend
    measured at the most sizes; None with fewer than two sizes."""
    corr = sorted(doc["correspond"], key=lambda r: r["faces_tgt"])
    rows = [r for r in doc["transfer"] if r["formulation"] == "gradient" and r.get("kernels") != "numpy"]
    sizes = {b: {r["faces_tgt"] for r in rows if r["backend"] == b} for b in {r["backend"] for r in rows}}
    if not sizes or len(corr) < 2:
        return None
    best = max(sorted(sizes), key=lambda b: len(sizes[b]))
    tr = sorted((r for r in rows if r["backend"] == best), key=lambda r: r["faces_tgt"])
    if len(tr) < 2:
        return None
    x = [r["faces_tgt"] for r in tr]
    return [
        ("correspondence", [r["faces_tgt"] for r in corr], [r["time_s"] for r in corr]),
        (f"transfer assembly ({best})", x, [r["assembly_s"] for r in tr]),
        (f"transfer factorization ({best})", x, [r["factor_s"] for r in tr]),
        (f"transfer per pose ({best})", x, [r["per_pose_s"] for r in tr]),
    ]


def scaling(series: list, out: Path) -> None:
    """fig_scaling.png: the series of :func:`_series` on log-log axes, each with its slope."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    f, a = plt.subplots(figsize=(6.4, 4.6), dpi=100)
    for (name, x, y), c, m in zip(series, ("#b22222", "#3b6fb6", "#2e8b57", "#d08c3c"), "osD^"):
        x, y = np.asarray(x, float), np.asarray(y, float)
        k = growth_exponent(x, y)
        a.loglog(x, y, marker=m, color=c, label=f"{name}: k = {k:.2f}")
        for xi, yi in zip(x, y):
            a.annotate(
                f"{yi:.3g} s", (xi, yi), textcoords="offset points", xytext=(4, -10), fontsize=7, color=c
            )
    a.set_xlabel("target faces")
    a.set_ylabel("time (s)")
    a.set_title("growth with the mesh size: time ∝ faces^k (least squares on log-log)", fontsize=9)
    a.legend(fontsize=8, frameon=False)
    a.spines[["top", "right"]].set_visible(False)
    f.tight_layout()
    fig.save_figure(f, out / "fig_scaling.png")


if __name__ == "__main__":
    sys.exit(main())
