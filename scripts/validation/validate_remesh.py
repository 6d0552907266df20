"""Correspondence on resampled copies versus on the meshes themselves, on the paper's horse and camel.

    python scripts/validation/validate_remesh.py [--out DIR] [--dense] [--edges 0.01,0.015]
        [--methods isotropic,decimate] [--carries pairs,deformation] [--smoke]

For the meshes as bundled (and, with ``--dense``, for copies subdivided once with ``igl.upsample``:
the same surfaces with four times the triangles, horse 33,705 and camel 87,532 vertices), the
correspondence is computed directly and on copies resampled by
:func:`deftransfer.workflows.correspond_resampled` for every edge length × method × carry-back
mode; horse-01..10 are then transferred onto the camel (its own topology) and compared with the
paper's camel-01..10 (:func:`deftransfer.geometry.pose_errors` on the camel's original vertices:
upsampling keeps them first). Prints a table and writes ``validate_remesh.json`` and ``validate_remesh.md``.
``--smoke``: the bundled meshes, one edge length (0.015), decimation, pairs carried back (the test
suite's run).

Data: Sumner & Popović, "Deformation Transfer for Triangle Meshes", SIGGRAPH 2004 (research use).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from deftransfer import datasets
from deftransfer import geometry as geo
from deftransfer.correspondence import compute_correspondence
from deftransfer.devtools import write_report
from deftransfer.markers import read_markers
from deftransfer.transfer import DeformationTransfer
from deftransfer.workflows import correspond_resampled


def _upsample(V, F):
    """One midpoint subdivision (the same surface, 4× the triangles); the original vertices stay first."""
    import igl

    V2, F2 = igl.upsample(np.ascontiguousarray(V), np.ascontiguousarray(F))
    return V2, F2.astype(np.int64)


def _row(name, pairs, corr_s, detail, horse, camel, V_s, F_s, V_t, F_t, X) -> dict:
    t = time.perf_counter()
    Y = DeformationTransfer(V_s, F_s, V_t, F_t, pairs).transfer(X)
    transfer_s = time.perf_counter() - t
    n = camel.V.shape[0]
    rms, mx = geo.pose_errors(Y[:, :n], camel.poses)
    return {
        "name": name,
        "mean_rms": float(rms.mean()),
        "mean_max": float(mx.mean()),
        "correspondence_s": corr_s,
        "transfer_s": transfer_s,
        "n_pairs": int(pairs.shape[0]),
        **detail,
    }


def run(dense: bool, edges, methods, carries) -> list[dict]:
    horse, camel = datasets.load_horse(), datasets.load_camel()
    M = read_markers(datasets.marker_path("Golevka/horse_camel.cons"))
    V_s, F_s, X = np.asarray(horse.V), np.asarray(horse.F), np.asarray(horse.poses)
    V_t, F_t = np.asarray(camel.V), np.asarray(camel.F)
    if dense:
        X = np.stack([_upsample(P, F_s)[0] for P in X])
        V_s, F_s = _upsample(V_s, F_s)
        V_t, F_t = _upsample(V_t, F_t)
    data = f"{'subdivided' if dense else 'bundled'}: horse {V_s.shape[0]}, camel {V_t.shape[0]} vertices"
    rows = []
    res = compute_correspondence(V_s, F_s, V_t, F_t, M)
    rows.append(_row("direct", res.pairs, res.time_s, {"data": data}, horse, camel, V_s, F_s, V_t, F_t, X))
    print(_fmt(rows[-1]), flush=True)
    for e in edges:
        for method in methods:
            for carry in carries:
                rc = correspond_resampled(V_s, F_s, V_t, F_t, M, edge_length=e, method=method, carry=carry)
                detail = {
                    "data": data,
                    "edge_length": e,
                    "method": method,
                    "carry": carry,
                    "remesh_s": rc.remesh_s,
                    "solve_s": rc.correspond_s,
                    "carry_s": rc.carry_s,
                    "source_resampled": [int(rc.source.V.shape[0]), int(rc.source.F.shape[0])],
                    "target_resampled": [int(rc.target.V.shape[0]), int(rc.target.F.shape[0])],
                    "coverage_source": rc.coverage_source,
                    "coverage_target": rc.coverage_target,
                }
                name = f"{method} {e:g}, carry {carry}"
                rows.append(_row(name, rc.pairs, rc.time_s, detail, horse, camel, V_s, F_s, V_t, F_t, X))
                print(_fmt(rows[-1]), flush=True)
    return rows


def _fmt(r: dict) -> str:
    sizes = ""
    if "source_resampled" in r:
        sizes = (
            f"{r['source_resampled'][0]} / {r['target_resampled'][0]} | {r['remesh_s']:.2f} + {r['solve_s']:.2f} + "
            f"{r['carry_s']:.2f}"
        )
    return (
        f"| {r['name']} | {sizes or '–'} | {r['correspondence_s']:.2f} | {r['mean_rms']:.4f} | "
        f"{r['mean_max']:.4f} | {r['n_pairs']} |"
    )


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, default=Path("out"))
    ap.add_argument("--dense", action="store_true", help="also on the subdivided meshes")
    ap.add_argument("--edges", default="0.01,0.015", help="edge lengths ÷ diagonal, comma separated")
    ap.add_argument("--methods", default="isotropic,decimate")
    ap.add_argument("--carries", default="pairs,deformation")
    ap.add_argument("--smoke", action="store_true", help="one resampling, the bundled size: does it run")
    args = ap.parse_args(argv)
    if args.smoke:
        args.dense, args.edges, args.methods, args.carries = False, "0.015", "decimate", "pairs"
    edges = [float(x) for x in args.edges.split(",")]
    methods, carries = args.methods.split(","), args.carries.split(",")
    head = [
        "| run | resampled vertices src / tgt, s: remesh + solve + carry | correspondence s | mean RMS | "
        "mean max | pairs |",
        "|---|---|---|---|---|---|",
    ]
    print("\n".join(head))
    rows = run(False, edges, methods, carries)
    if args.dense:
        rows += run(True, edges, methods, carries)
    lines = ["# Correspondence on resampled copies (horse → camel, vs the paper's camel-01..10)", ""]
    for data in dict.fromkeys(r["data"] for r in rows):
        lines += ["", f"## {data}", "", *head, *(_fmt(r) for r in rows if r["data"] == data)]
    text = "\n".join(lines) + "\n"
    write_report(args.out, "validate_remesh", text, rows)
    print(f"wrote {args.out / 'validate_remesh.md'} and validate_remesh.json")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
