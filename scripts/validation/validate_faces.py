"""Facial expression transfer on the paper's data: a scanned face mask onto a full head.

    python scripts/validation/validate_faces.py DATA_DIR [--out DIR] [--markers FILE | --auto] [--no-robust]
                                              [--unmatched auto|fill|identity] [--no-hold-regions]

DATA_DIR holds ``sumner-face-poses-rescaled/`` (face-reference.obj and face-01-anger, -03-fury,
-04-grin, -05-laugh: the captured source expressions), ``sumner-head-poses/`` (head-reference.obj and
the paper's own transfers head-NN-*.obj: the ground truth) and ``markers/guyafeng/face_head_40.txt``.
The markers give the correspondence (default settings); with ``--auto`` no marker file is read and
the markers are proposed from the two meshes (:func:`deftransfer.landmarks.correspond_auto`: the face
is found to be a part of the head). The four expressions are transferred (default
settings unless told otherwise) and compared with the paper's heads: RMS and max vertex distance after
removing the best translation ÷ the head's bounding-box diagonal (:func:`geometry.pose_errors`), and the
moving-part error (:func:`geometry.moving_part_error`: 0 perfect, 1 no better than the rest pose), each
with the do-nothing baseline (the head at rest). Writes ``validate_faces.md`` and ``validate_faces.json``
(atomically; ``validate_faces_auto.*`` with ``--auto``) and, with ``--save-poses``, the transferred heads
as ``.npy``.

Data: Sumner & Popović, "Deformation Transfer for Triangle Meshes", SIGGRAPH 2004 (research use).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

from deftransfer import geometry as geo
from deftransfer.correspondence import compute_correspondence
from deftransfer.devtools import EXPRESSIONS, load_faces, write_report
from deftransfer.errors import DeftransferError
from deftransfer.io import atomic_write
from deftransfer.landmarks import correspond_auto
from deftransfer.transfer import UNMATCHED, DeformationTransfer


def correspondence(V_s, F_s, V_t, F_t, M):
    """The correspondence from the markers M, or from proposed ones (M None): (result, proposal)."""
    if M is None:
        auto = correspond_auto(V_s, F_s, V_t, F_t)
        return auto.result, auto.proposal
    return compute_correspondence(V_s, F_s, V_t, F_t, M), None


def scores(Y, G, V_t):
    rms, mx = geo.pose_errors(Y, G)
    return rms, mx, geo.moving_part_error(Y, G, V_t)


def table(label, rep, res, base, replaced) -> list[str]:
    lines = [
        f"# Face → head: the paper's four expressions ({label})",
        "",
        "RMS / max vertex distance after removing the best translation ÷ the head's diagonal; moving-part "
        "error (0 perfect, 1 = the rest pose); do-nothing = the head at rest. Data: Sumner & Popović 2004.",
        "",
        "| expression | RMS | max | moving | do-nothing RMS | do-nothing max | do-nothing moving | replaced |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for k, e in enumerate(EXPRESSIONS):
        cells = [f"{res[j][k]:.4f}" for j in range(2)] + [f"{res[2][k]:.3f}"]
        cells += [f"{base[j][k]:.4f}" for j in range(2)] + [f"{base[2][k]:.3f}", str(int(replaced[k]))]
        lines.append(f"| {e} | " + " | ".join(cells) + " |")
    m = [float(np.mean(r)) for r in res]
    b = [float(np.mean(r)) for r in base]
    lines.append(
        f"| **mean** | **{m[0]:.4f}** | **{m[1]:.4f}** | **{m[2]:.3f}** | {b[0]:.4f} | {b[1]:.4f} | {b[2]:.3f} | |"
    )
    lines += [
        "",
        f"setup: {rep.n_filled_faces} gap triangles filled, {rep.n_identity_faces} held to the identity, "
        f"{rep.n_held_vertices} vertices held at rest; {rep.n_unknowns} unknowns ({rep.backend})",
    ]
    return lines


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("data_dir", type=Path)
    ap.add_argument("--out", type=Path, default=Path("out"))
    group = ap.add_mutually_exclusive_group()
    group.add_argument("--markers", type=Path, help="default: DATA_DIR/markers/guyafeng/face_head_40.txt")
    group.add_argument("--auto", action="store_true", help="no marker file: proposed markers")
    ap.add_argument("--unmatched", choices=UNMATCHED, default="auto")
    ap.add_argument("--no-robust", action="store_true")
    ap.add_argument("--no-hold-regions", action="store_true")
    ap.add_argument("--save-poses", action="store_true", help="also write the transferred heads (.npy)")
    args = ap.parse_args(argv)
    try:
        d = load_faces(args.data_dir, args.markers, with_markers=not args.auto)
        V_s, F_s, V_t, F_t, X, G, M = d.V_src, d.F_src, d.V_tgt, d.F_tgt, d.poses_src, d.poses_tgt, d.markers
        mpath = d.marker_file
        res_c, prop = correspondence(V_s, F_s, V_t, F_t, M)
    except DeftransferError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    t = time.perf_counter()
    dt = DeformationTransfer(
        V_s,
        F_s,
        V_t,
        F_t,
        res_c.pairs,
        unmatched=args.unmatched,
        robust=not args.no_robust,
        hold_regions=not args.no_hold_regions,
    )
    Y = dt.transfer(X)
    transfer_s = time.perf_counter() - t
    res = scores(Y, G, V_t)
    base = scores(np.broadcast_to(V_t, G.shape), G, V_t)
    opts = f"unmatched {args.unmatched}, robust {'off' if args.no_robust else 'on'}"
    opts += ", regions not held" if args.no_hold_regions else ""
    if prop is None:
        label = f"{M.shape[0]} markers ({mpath.name}), {opts}"
    else:
        label = f"{len(prop.markers)} proposed markers (the {prop.part} taken as the part), no marker file, {opts}"
    lines = table(label, dt.report, res, base, dt.last_replaced)
    lines.append(
        f"correspondence {res_c.time_s:.1f} s ({res_c.pairs.shape[0]} pairs; coverage "
        f"{100 * res_c.coverage_source:.1f}% source, {100 * res_c.coverage_target:.1f}% target); "
        f"transfer setup + 4 poses {transfer_s:.2f} s"
    )
    text = "\n".join(lines) + "\n"
    print(text)
    if prop is not None:
        lines = text.rstrip("\n").split("\n")
        lines.append(
            f"proposal {prop.time_s:.1f} s: alignment residual {prop.alignment.residual:.4f} of the part's size, "
            f"ambiguity {prop.alignment.ambiguity:.2f}, confidence median {np.median(prop.confidence):.2f}"
        )
        text = "\n".join(lines) + "\n"
        print(lines[-1])
    name = "validate_faces_auto" if args.auto else "validate_faces"
    args.out.mkdir(parents=True, exist_ok=True)
    if args.save_poses:
        with atomic_write(args.out / f"{name}_heads.npy", "wb") as fh:
            np.save(fh, Y)
    names = ("rms", "max", "moving")
    write_report(
        args.out,
        name,
        text,
        {
            "label": label,
            "expressions": list(EXPRESSIONS),
            **{k: r.tolist() for k, r in zip(names, res)},
            **{f"mean_{k}": float(np.mean(r)) for k, r in zip(names, res)},
            **{f"baseline_{k}": r.tolist() for k, r in zip(names, base)},
            "replaced": dt.last_replaced.tolist(),
            "report": {k: v for k, v in vars(dt.report).items()},
            "n_pairs": int(res_c.pairs.shape[0]),
            "correspondence_s": res_c.time_s,
            "transfer_s": transfer_s,
            "proposal": None if prop is None else {**prop.stats(), "markers": prop.markers.tolist()},
        },
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
