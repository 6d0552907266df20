"""Automatic markers on the paper's data: horse → camel against the paper's camels, and face → head.

    python scripts/validation/validate_auto.py DATA_DIR [--out DIR] [--variants] [--repeats N]

DATA_DIR holds ``sumner-horse-poses/``, ``sumner-camel-poses/``, ``sumner-face-poses-rescaled/``,
``sumner-head-poses/`` and ``markers/`` (see its SOURCES.md). No marker file is used to propose or to
correspond; the hand-placed ones only judge the result:

* horse → camel: :func:`deftransfer.landmarks.correspond_auto`, then horse-01..10 transferred and
  compared with camel-01..10 (RMS / max vertex distance after the best translation, ÷ the diagonal
  of each camel-NN); each proposed pair's error is the distance of its target vertex to where the
  correspondence from the 107 hand markers (Golevka/horse_camel.cons) puts its source vertex,
  ÷ the camel's diagonal, set against the pair's confidence;
* horse rest pose → each camel-NN: the proposal when the target is in another pose;
* shapes that share no layout (the face and the camel, the horse and the head, each way round): the
  proposal must refuse them;
* face → head (a partial mask onto a full head: the face is taken as a part of the head), with and
  without the axis hints up = +y, forward = +z (both meshes are Y-up and face +z); the alignment
  against the similarity of the 40 hand markers (guyafeng/face_head_40.txt), and each proposed pair's
  distance to the hand marker nearest its source vertex, ÷ the head's diagonal (the transfer itself:
  ``scripts/validation/validate_faces.py --auto``).

Writes ``validate_auto.md`` and ``validate_auto.json``.
Data: Sumner & Popović, "Deformation Transfer for Triangle Meshes", SIGGRAPH 2004 (research use).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
from scipy.stats import spearmanr

from deftransfer import geometry as geo
from deftransfer.correspondence import compute_correspondence, fit_similarity
from deftransfer.devtools import load_horse_camel, write_report
from deftransfer.errors import DeftransferError
from deftransfer.io import read_mesh
from deftransfer.landmarks import correspond_auto, propose_markers
from deftransfer.markers import read_markers
from deftransfer.transfer import DeformationTransfer


def _angle_deg(R1, R2) -> float:
    return float(np.degrees(np.arccos(np.clip(0.5 * (np.trace(R1.T @ R2) - 1.0), -1.0, 1.0))))


#: Variants of the path points measured with ``--variants``: :func:`propose_markers`' ``fractions`` and
#: ``neighbours`` (the default: 1/4, 1/2, 3/4 between each extremity's 2 nearest).
VARIANTS = {
    "extremities only": {"fractions": ()},
    "1/2, every two extremities": {"fractions": (0.5,), "neighbours": None},
    "1/4, 1/2, 3/4, every two": {"fractions": (0.25, 0.5, 0.75), "neighbours": None},
    "1/2, 2 nearest": {"fractions": (0.5,), "neighbours": 2},
    "1/4, 1/2, 3/4, 3 nearest": {"fractions": (0.25, 0.5, 0.75), "neighbours": 3},
}


def horse_camel(d: Path, variant: dict | None = None, repeats: int = 1) -> dict:
    """The acceptance run: no marker file, transfer horse-01..10, compare with the paper's camels.
    The proposal + correspondence is timed ``repeats`` times (the median is reported)."""
    hc = load_horse_camel(d)
    Vs, Fs, Vt, Ft, X, G = hc.V_src, hc.F_src, hc.V_tgt, hc.F_tgt, hc.poses_src, hc.poses_tgt
    kw = variant or {}
    times = []
    for _ in range(max(repeats, 1)):
        t = time.perf_counter()
        auto = correspond_auto(Vs, Fs, Vt, Ft, **kw)
        times.append(time.perf_counter() - t)
    total_s = float(np.median(times))
    rms, mx = geo.pose_errors(DeformationTransfer(Vs, Fs, Vt, Ft, auto.pairs).transfer(X), G)
    ref = compute_correspondence(Vs, Fs, Vt, Ft, hc.markers)
    p = auto.proposal
    err = np.linalg.norm(ref.V_src_deformed[p.markers[:, 0]] - Vt[p.markers[:, 1]], axis=1)
    err /= geo.bounding_box_diagonal(Vt)
    hi = p.confidence >= np.median(p.confidence)
    posed = _posed_targets(Vs, Fs, G, Ft, ref.V_src_deformed, Vt) if variant is None else []
    return {
        "posed_targets": posed,
        "n_markers": int(len(p.markers)),
        "reliable": p.reliable,
        "reason": p.reason,
        "residual": p.alignment.residual,
        "ambiguity": p.alignment.ambiguity,
        "propose_s": p.time_s,
        "propose_and_correspond_s": total_s,
        "propose_and_correspond_runs_s": times,
        "rms": rms.tolist(),
        "max": mx.tolist(),
        "mean_rms": float(rms.mean()),
        "mean_max": float(mx.mean()),
        "pair_error_median": float(np.median(err)),
        "pair_error_max": float(err.max()),
        "pair_error_median_high_conf": float(np.median(err[hi])),
        "pair_error_median_low_conf": float(np.median(err[~hi])),
        "spearman_confidence_error": float(spearmanr(p.confidence, err).statistic),
    }


def _posed_targets(Vs, Fs, G, Ft, V_ref_def, Vt) -> list[dict]:
    """The horse rest pose against each camel-NN (a target in another pose than the source). A pair's
    error is measured on the camel rest pose (same vertex numbering), as in the main run."""
    rows = []
    diag = geo.bounding_box_diagonal(Vt)
    for k, V_pose in enumerate(G):
        p = propose_markers(Vs, Fs, V_pose, Ft)
        err = np.linalg.norm(V_ref_def[p.markers[:, 0]] - Vt[p.markers[:, 1]], axis=1) / diag
        rows.append(
            {
                "target": f"camel-{k + 1:02d}",
                "reliable": p.reliable,
                "reason": p.reason,
                "n_markers": int(len(p.markers)),
                "residual": p.alignment.residual,
                "ambiguity": p.alignment.ambiguity,
                "pair_error_median": float(np.median(err)) if err.size else float("nan"),
            }
        )
    return rows


def face_head(d: Path) -> list[dict]:
    """The held-out pair, with and without axis hints; judged against the 40 hand markers."""
    Vs, Fs = read_mesh(d / "sumner-face-poses-rescaled" / "face-reference.obj")
    Vt, Ft = read_mesh(d / "sumner-head-poses" / "head-reference.obj")
    hand = read_markers(d / "markers" / "guyafeng" / "face_head_40.txt", n_source=len(Vs), n_target=len(Vt))
    S = fit_similarity(Vs[hand[:, 0]], Vt[hand[:, 1]])
    diag = geo.bounding_box_diagonal(Vt)
    rows = []
    for label, kw in (("no hints", {}), ("up=+y, forward=+z", {"up": (0, 1, 0), "forward": (0, 0, 1)})):
        p = propose_markers(Vs, Fs, Vt, Ft, **kw)
        al = p.alignment.similarity
        # Where the hand markers' source vertices land under the automatic alignment.
        hand_rms = np.sqrt(np.mean(np.sum((al.apply(Vs[hand[:, 0]]) - Vt[hand[:, 1]]) ** 2, axis=1))) / diag
        row = {
            "hints": label,
            "reliable": p.reliable,
            "part": p.part,
            "reason": p.reason,
            "residual": p.alignment.residual,
            "ambiguity": p.alignment.ambiguity,
            "rotation_vs_hand_deg": _angle_deg(al.R, S.R),
            "scale_vs_hand": al.s / S.s,
            "hand_markers_rms_under_alignment": float(hand_rms),
            "n_extremities": [int(len(p.source_features.vertices)), int(len(p.target_features.vertices))],
            "n_markers": int(len(p.markers)),
            "propose_s": p.time_s,
        }
        if len(p.markers):
            k = np.argmin(np.linalg.norm(Vs[p.markers[:, 0]][:, None] - Vs[hand[:, 0]][None], axis=2), axis=1)
            row["distance_to_hand_median"] = float(
                np.median(np.linalg.norm(Vt[p.markers[:, 1]] - Vt[hand[k, 1]], axis=1)) / diag
            )
        rows.append(row)
    return rows


def unrelated(d: Path) -> list[dict]:
    """Shapes that share no layout, each way round: the proposal must refuse them."""
    from deftransfer import datasets

    face = read_mesh(d / "sumner-face-poses-rescaled" / "face-reference.obj")
    head = read_mesh(d / "sumner-head-poses" / "head-reference.obj")
    h, c = datasets.load_horse(), datasets.load_camel()
    horse, camel = (h.V, h.F), (c.V, c.F)
    rows = []
    for label, a, b in (
        ("face → camel", face, camel),
        ("camel → face", camel, face),
        ("horse → head", horse, head),
        ("head → horse", head, horse),
    ):
        p = propose_markers(*a, *b)
        rows.append({"pair": label, "reliable": p.reliable, "part": p.part, "reason": p.reason})
    return rows


def _report(hc: dict, fh: list[dict], variants: dict, un: list[dict]) -> str:
    lines = [
        "# Automatic markers on the paper's data (scripts/validation/validate_auto.py)",
        "",
        "## horse → camel, no marker file",
        "",
        f"{hc['n_markers']} pairs proposed, reliable: {hc['reliable']} {hc['reason']}; alignment residual "
        f"{hc['residual']:.4f}, ambiguity {hc['ambiguity']:.2f}",
        f"mean RMS **{hc['mean_rms']:.4f}**, mean max **{hc['mean_max']:.4f}** against camel-01..10; "
        f"proposal {hc['propose_s']:.2f} s, proposal + correspondence {hc['propose_and_correspond_s']:.2f} s "
        f"(median of {len(hc['propose_and_correspond_runs_s'])})",
        f"pair error against the 107-marker correspondence (÷ diagonal): median {hc['pair_error_median']:.4f}, "
        f"max {hc['pair_error_max']:.4f}; median {hc['pair_error_median_high_conf']:.4f} for the more confident "
        f"half, {hc['pair_error_median_low_conf']:.4f} for the rest; Spearman(confidence, error) "
        f"{hc['spearman_confidence_error']:.2f}",
        "",
        "## face → head (a part onto a whole: the face mask taken as a part of the head)",
        "",
        "| hints | reliable | part | residual | ambiguity | rotation vs hand | scale vs hand | hand-marker RMS | pairs "
        "| pair to hand marker | reason |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in fh:
        lines.append(
            f"| {r['hints']} | {r['reliable']} | {r['part']} | {r['residual']:.4f} | {r['ambiguity']:.2f} | "
            f"{r['rotation_vs_hand_deg']:.1f}° | {r['scale_vs_hand']:.3f} | "
            f"{r['hand_markers_rms_under_alignment']:.4f} | {r['n_markers']} | "
            f"{r.get('distance_to_hand_median', float('nan')):.4f} | {r['reason']} |"
        )
    lines += [
        "",
        "## shapes that share no layout (must be refused)",
        "",
        "| pair | reliable | reason |",
        "|---|---|---|",
    ]
    lines += [f"| {r['pair']} | {r['reliable']} | {r['reason']} |" for r in un]
    lines += [
        "",
        "## horse rest pose → camel-NN (the target in another pose)",
        "",
        "| target | reliable | pairs | residual | ambiguity | pair error median | reason |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in hc["posed_targets"]:
        lines.append(
            f"| {r['target']} | {r['reliable']} | {r['n_markers']} | {r['residual']:.4f} | "
            f"{r['ambiguity']:.2f} | {r['pair_error_median']:.4f} | {r['reason']} |"
        )
    if variants:
        lines += [
            "",
            "## horse → camel: path points (`--variants`)",
            "",
            "| path points at | pairs | mean RMS | mean max | pair error median | proposal + correspondence |",
            "|---|---|---|---|---|---|",
        ]
        for k, r in variants.items():
            lines.append(
                f"| {k} | {r['n_markers']} | {r['mean_rms']:.4f} | {r['mean_max']:.4f} | "
                f"{r['pair_error_median']:.4f} | {r['propose_and_correspond_s']:.2f} s |"
            )
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("data_dir", type=Path)
    ap.add_argument("--out", type=Path, default=Path("out"))
    ap.add_argument("--variants", action="store_true", help="also other path points")
    ap.add_argument("--repeats", type=int, default=1, help="time the main run this many times (median)")
    args = ap.parse_args(argv)
    try:
        hc, fh = horse_camel(args.data_dir, repeats=args.repeats), face_head(args.data_dir)
        un = unrelated(args.data_dir)
        variants = {k: horse_camel(args.data_dir, f) for k, f in VARIANTS.items()} if args.variants else {}
    except DeftransferError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    text = _report(hc, fh, variants, un)
    print(text)
    doc = {"horse_camel": hc, "face_head": fh, "unrelated": un, "variants": variants}
    write_report(args.out, "validate_auto", text, doc)
    return 0


if __name__ == "__main__":
    sys.exit(main())
