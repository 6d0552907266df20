"""Run the whole pipeline on the paper's data and compare with the paper's own results.

    python scripts/validation/validate_paper.py [DATA_DIR] [--out DIR] [--markers FILE] [--hard-markers]
                                              [--triangle-pairs FILE] [--perturb K] [--smoke]

DATA_DIR holds ``sumner-horse-poses/`` (horse-reference.obj, horse-01..10.obj),
``sumner-camel-poses/`` (camel-reference.obj, camel-01..10.obj, the paper's transfers of horse-NN)
and ``markers/``; without it, the bundled copy of the same (bit for bit). ``--smoke``: two poses
and a short correspondence schedule (the test suite's run; its errors are not the paper's). The horse rest pose and the markers give the correspondence; horse-01..10 are
transferred and compared with camel-01..10: per frame, RMS and max vertex distance after removing the
best translation, ÷ the bounding-box diagonal of that camel-NN. Also printed: the do-nothing baseline (the
camel rest pose against each camel-NN). Writes ``validate_paper.md`` and ``validate_paper.json``.

Data: Sumner & Popović, "Deformation Transfer for Triangle Meshes", SIGGRAPH 2004 (research use).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

from deftransfer import geometry as geo
from deftransfer.correspondence import CorrespondenceParams, compute_correspondence
from deftransfer.devtools import load_horse_camel, write_report
from deftransfer.errors import DeftransferError
from deftransfer.io import read_triangle_pairs
from deftransfer.transfer import DeformationTransfer
from deftransfer.utils import peak_rss_mib


def perturb_markers(markers, V_tgt, k, seed=0):
    """Move each target marker to a random one of its k nearest target vertices (a sloppy user)."""
    from scipy.spatial import cKDTree

    rng = np.random.default_rng(seed)
    _, nn = cKDTree(V_tgt).query(V_tgt[markers[:, 1]], k=k + 1)
    pick = nn[np.arange(len(markers)), rng.integers(1, k + 1, size=len(markers))]
    out = markers.copy()
    out[:, 1] = pick
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("data_dir", type=Path, nargs="?", help="default: the bundled horse and camel")
    ap.add_argument("--out", type=Path, default=Path("out"))
    ap.add_argument("--markers", type=Path, help="default: DATA_DIR/markers/Golevka/horse_camel.cons")
    ap.add_argument("--smoke", action="store_true", help="two poses, a short schedule: does it run")
    ap.add_argument("--hard-markers", action="store_true", help="the paper's hard marker constraints")
    ap.add_argument("--triangle-pairs", type=Path, help="use these triangle pairs instead of markers")
    ap.add_argument("--perturb", type=int, default=0, help="move each target marker to one of its K nearest")
    ap.add_argument("--formulation", default="gradient")
    ap.add_argument(
        "--remesh",
        type=float,
        metavar="EDGE",
        help="correspond on remeshed copies (edge ÷ diagonal), carried back",
    )
    ap.add_argument("--carry", choices=("pairs", "deformation"), default="pairs", help="with --remesh")
    ap.add_argument(
        "--remesh-method", choices=("isotropic", "decimate"), default="isotropic", help="with --remesh"
    )
    args = ap.parse_args(argv)
    try:
        hc = load_horse_camel(args.data_dir, args.markers)
        V_s, F_s, V_t, F_t, X, G = hc.V_src, hc.F_src, hc.V_tgt, hc.F_tgt, hc.poses_src, hc.poses_tgt
        names = [f"{i:02d}" for i in range(1, 11)]
        if args.smoke:
            names, X, G = names[:2], X[:2], G[:2]
        corr = {}
        if args.triangle_pairs:
            pairs = read_triangle_pairs(args.triangle_pairs)
            corr_s = 0.0
            label = f"triangle pairs {args.triangle_pairs.name}"
        else:
            mpath, markers = hc.marker_file, hc.markers
            if args.perturb:
                markers = perturb_markers(markers, V_t, args.perturb)
            short = {"w_C": (1.0, 1000.0), "resolves": 1} if args.smoke else {}
            params = CorrespondenceParams(markers="hard" if args.hard_markers else "soft", **short)
            if args.remesh:
                from deftransfer.workflows import correspond_resampled

                rc = correspond_resampled(
                    V_s,
                    F_s,
                    V_t,
                    F_t,
                    markers,
                    edge_length=args.remesh,
                    params=params,
                    carry=args.carry,
                    method=args.remesh_method,
                )
                pairs, corr_s = rc.pairs, rc.time_s
                corr = {**rc.correspondence.stats(), **rc.stats()}
                del corr["resampled_correspondence"]
            else:
                res = compute_correspondence(V_s, F_s, V_t, F_t, markers, params)
                pairs, corr_s = res.pairs, res.time_s
                corr = res.stats()
            label = f"{markers.shape[0]} markers ({mpath.name}), {params.markers}" + (
                f", perturbed (k={args.perturb})" if args.perturb else ""
            )
            if args.remesh:
                label += (
                    f", {args.remesh_method} remesh (edge {args.remesh:g}: source {rc.source.V.shape[0]}, target "
                    f"{rc.target.V.shape[0]} vertices; carried back by {args.carry})"
                )
    except DeftransferError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    peak = peak_rss_mib()
    t = time.perf_counter()
    dt = DeformationTransfer(V_s, F_s, V_t, F_t, pairs, formulation=args.formulation)
    out = dt.transfer(X)
    transfer_s = time.perf_counter() - t
    rms, mx = geo.pose_errors(out, G)
    rms0, mx0 = geo.pose_errors(np.broadcast_to(V_t, G.shape), G)

    lines = [
        f"# Validation against the paper's camel-01..10 ({label})",
        "",
        "Vertex distances after removing the best translation, ÷ the bounding-box diagonal of each "
        "camel-NN. Data: Sumner & Popović 2004.",
        "",
        "| frame | RMS | max | do-nothing RMS | do-nothing max |",
        "|---|---|---|---|---|",
    ]
    for n, a, b, c, z in zip(names, rms, mx, rms0, mx0):
        lines.append(f"| {n} | {a:.4f} | {b:.4f} | {c:.4f} | {z:.4f} |")
    lines.append(
        f"| **mean** | **{rms.mean():.4f}** | **{mx.mean():.4f}** | {rms0.mean():.4f} | {mx0.mean():.4f} |"
    )
    lines += [
        "",
        f"correspondence {corr_s:.2f} s ({pairs.shape[0]} pairs), peak memory {peak:.0f} MiB; "
        f"transfer setup + {len(X)} poses {transfer_s:.2f} s ({dt.report.formulation}, {dt.report.backend})",
    ]
    if corr:
        lines.append(
            f"coverage {100 * corr['coverage_source']:.2f}% source, {100 * corr['coverage_target']:.2f}% target; "
            f"marker RMS ÷ diagonal {corr['marker_rms_after']:.4f} aligned, {corr['marker_rms_deformed']:.4f} deformed"
        )
    text = "\n".join(lines) + "\n"
    print(text)
    write_report(
        args.out,
        "validate_paper",
        text,
        {
            "label": label,
            "frames": names,
            "rms": rms.tolist(),
            "max": mx.tolist(),
            "mean_rms": float(rms.mean()),
            "mean_max": float(mx.mean()),
            "baseline_rms": rms0.tolist(),
            "baseline_max": mx0.tolist(),
            "correspondence_s": corr_s,
            "peak_rss_mib": peak,
            "n_pairs": int(pairs.shape[0]),
            "transfer_s": transfer_s,
            "correspondence": corr,
        },
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
