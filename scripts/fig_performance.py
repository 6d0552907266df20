"""Plots of the benchmarks: the transfer's per-pose and setup time of every configuration against the
naive baseline, and how every stage's time grows with the mesh size (log-log, with the fitted slope).

    python scripts/fig_performance.py --bench out/bench_transfer.json --out DIR
    python scripts/fig_performance.py --scaling out/bench.json --out DIR

``--bench`` is the JSON that ``scripts/bench_transfer.py --out out`` writes (rows
``{formulation, backend, setup_s, per_pose_s, ...}`` and ``naive``, the baseline that rebuilds and
refactors the system for every pose): ``fig_performance.png``. ``--scaling`` is the JSON of
``scripts/bench.py --out out``: ``fig_scaling.png``, time against target faces on log-log axes for the
correspondence, the transfer's assembly, factorization and per-pose time, each with the slope k of
time ∝ faces^k. Without either the script says so and exits with status 2: it plots measurements, it
does not make them.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

import _figures as fig
from bench import _slope


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--bench", type=Path, help="bench_transfer.json from scripts/bench_transfer.py")
    ap.add_argument("--scaling", type=Path, help="bench.json from scripts/bench.py")
    ap.add_argument("--out", type=Path, required=True, help="folder for the figure")
    args = ap.parse_args(argv)
    if args.bench is None and args.scaling is None:
        fig.say(
            "error: no benchmark JSON given; run `python scripts/bench_transfer.py --out out` (or "
            "`python scripts/bench.py --out out`) and then `python scripts/fig_performance.py --bench "
            "out/bench_transfer.json --out DIR` (or `--scaling out/bench.json`)"
        )
        return 2
    if args.scaling is not None:
        rc = scaling(args.scaling, args.out)
        if rc or args.bench is None:
            return rc
    try:
        doc = json.loads(args.bench.read_text())
        rows, naive = doc["rows"], doc["naive"]
        labels = [f"{r['formulation']}\n{r['backend']}" for r in rows]
        per_pose = np.array([r["per_pose_s"] for r in rows]) * 1e3
        setup = np.array([r["setup_s"] for r in rows]) * 1e3
        naive_ms = float(naive["per_pose_s"]) * 1e3
    except (OSError, ValueError, KeyError, TypeError) as exc:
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
    a1.set_title(f"per pose, batch of 48 frames ({doc.get('n_pairs', '?')} triangle pairs)", fontsize=10)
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
    return 0


def scaling(path: Path, out: Path) -> int:
    """fig_scaling.png from scripts/bench.py's JSON."""
    try:
        doc = json.loads(path.read_text())
        corr = sorted(doc["correspond"], key=lambda r: r["faces_tgt"])
        tr = sorted(
            (r for r in doc["transfer"] if r["formulation"] == "gradient" and r["backend"] == "cholespy"),
            key=lambda r: r["faces_tgt"],
        )
        series = [
            ("correspondence", [r["faces_tgt"] for r in corr], [r["time_s"] for r in corr]),
            ("transfer assembly", [r["faces_tgt"] for r in tr], [r["assembly_s"] for r in tr]),
            ("transfer factorization", [r["faces_tgt"] for r in tr], [r["factor_s"] for r in tr]),
            ("transfer per pose", [r["faces_tgt"] for r in tr], [r["per_pose_s"] for r in tr]),
        ]
        if min(len(x) for _, x, _ in series) < 2:
            raise ValueError("fewer than two sizes")
    except (OSError, ValueError, KeyError, TypeError) as exc:
        fig.say(f"error: cannot read the benchmark {path}: {exc}")
        return 2
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out.mkdir(parents=True, exist_ok=True)
    f, a = plt.subplots(figsize=(6.4, 4.6), dpi=100)
    for (name, x, y), c, m in zip(series, ("#b22222", "#3b6fb6", "#2e8b57", "#d08c3c"), "osD^"):
        x, y = np.asarray(x, float), np.asarray(y, float)
        k = _slope(x, y)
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
    return 0


if __name__ == "__main__":
    sys.exit(main())
