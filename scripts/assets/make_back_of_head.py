"""The rest mask of the face → head recipe: the head's vertices that the face mask cannot reach.

    python scripts/assets/make_back_of_head.py DATA_DIR [--out DIR] [--correspondence FILE] [--check]

DATA_DIR holds ``sumner-face-poses-rescaled/``, ``sumner-head-poses/`` and
``markers/guyafeng/face_head_40.txt`` (Sumner & Popović 2004, research use: cite the paper). The face
is a captured mask of the front of the head; the head also has a skull, ears and a neck, which
nothing on the face corresponds to. The mask is chosen geometrically, from the correspondence:

1. *covered* head vertices: the corners of every head triangle the correspondence matches (the 40
   markers, default settings; or ``--correspondence FILE``, one made by ``deftransfer correspond``);
2. the plane fitted to them by least squares: through their centroid ``c``, its normal ``n`` the
   direction of least variance, turned to point from the head's centroid towards the face;
3. the mask is every vertex behind the rearmost covered vertex along ``n``:
   ``(v − c)·n < min over covered u of (u − c)·n``.

No covered vertex is in the mask, so every triangle it holds at rest (the triangles touching a mask
vertex) is one the correspondence left unmatched. Writes ``DIR/back_of_head.txt``: a comment header,
then the 0-based indices in increasing order, 16 to a line (``deftransfer transfer --rest-mask``
reads it). The same data and correspondence give the same file.

``--check`` then transfers the four expressions with ``python -m deftransfer transfer`` with and
without ``--rest-mask`` (defaults, ``--no-hold-regions``, ``--unmatched fill``) and compares them
with the paper's heads as ``scripts/validation/validate_faces.py`` does (RMS and max ÷ diagonal after the best
translation, moving-part error); writes ``back_of_head_check.md`` and ``.json``.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

from deftransfer.devtools import write_report

EXPRESSIONS = ("01-anger", "03-fury", "04-grin", "05-laugh")
PER_LINE = 16


def _paths(data: Path) -> dict:
    face, head = data / "sumner-face-poses-rescaled", data / "sumner-head-poses"
    return {
        "face": face / "face-reference.obj",
        "head": head / "head-reference.obj",
        "markers": data / "markers" / "guyafeng" / "face_head_40.txt",
        "poses": [face / f"face-{e}.obj" for e in EXPRESSIONS],
        "truth": [head / f"head-{e}.obj" for e in EXPRESSIONS],
    }


def back_of_head(V: np.ndarray, F: np.ndarray, pairs: np.ndarray) -> np.ndarray:
    """The vertices of ``V`` behind every vertex of a triangle matched in ``pairs`` (k, 2), along the
    normal of the plane fitted to those vertices. Returns sorted (k,) int64."""
    covered = np.zeros(V.shape[0], bool)
    covered[F[np.unique(pairs[:, 1])].ravel()] = True
    P = V[covered]
    c = P.mean(axis=0)
    n = np.linalg.svd(P - c, full_matrices=False)[2][2]
    if (c - V.mean(axis=0)) @ n < 0:
        n = -n
    d = (V - c) @ n
    return np.flatnonzero(d < d[covered].min())


def mask_text(idx: np.ndarray, n_vertices: int) -> str:
    head = [
        f"# deftransfer rest mask: {idx.size} of the {n_vertices} vertices of head-reference.obj, 0-based:",
        "# the skull, ears and neck behind every vertex the face mask covers (scripts/assets/make_back_of_head.py).",
        "# Data: R. W. Sumner and J. Popović, Deformation Transfer for Triangle Meshes, SIGGRAPH 2004;",
        "# research use, cite the paper.",
    ]
    rows = [" ".join(map(str, idx[i : i + PER_LINE])) for i in range(0, idx.size, PER_LINE)]
    return "\n".join(head + rows) + "\n"


def _transfer(corr: Path, poses: list[Path], out: Path, extra: list[str]) -> None:
    cmd = [sys.executable, "-m", "deftransfer", "transfer", str(corr), *map(str, poses), "-o", str(out), "-q"]
    subprocess.run(cmd + extra, check=True)


def check(p: dict, corr: Path, mask: Path, work: Path) -> tuple[str, dict]:
    """validate_faces.py's metrics with and without the mask, in three settings."""
    from deftransfer import geometry as geo
    from deftransfer.io import load_correspondence, read_poses

    c = load_correspondence(corr)
    G = read_poses(p["truth"], c.V_tgt, c.F_tgt)
    doc = []
    settings = (
        ("defaults", []),
        ("--no-hold-regions", ["--no-hold-regions"]),
        ("--unmatched fill", ["--unmatched", "fill"]),
    )
    for label, extra in settings:
        for masked in (False, True):
            out = work / f"{len(doc)}"
            _transfer(corr, p["poses"], out, extra + (["--rest-mask", str(mask)] if masked else []))
            Y = read_poses([out / f"face-{e}.obj" for e in EXPRESSIONS], c.V_tgt, c.F_tgt)
            rms, mx = geo.pose_errors(Y, G)
            moving = geo.moving_part_error(Y, G, c.V_tgt)
            doc.append(
                {"settings": label, "rest_mask": masked, "Y": Y, "rms": rms, "max": mx, "moving": moving}
            )
    diag = geo.bounding_box_diagonal(c.V_tgt)
    lines = [
        "| settings | --rest-mask | mean RMS | mean max | mean moving | largest change ÷ diagonal |",
        "|---|---|---|---|---|---|",
    ]
    for k, r in enumerate(doc):
        change = float(np.abs(r["Y"] - doc[k - k % 2]["Y"]).max() / diag)
        r["change"] = change
        lines.append(
            f"| {r['settings']} | {'yes' if r['rest_mask'] else 'no'} | {r['rms'].mean():.4f} | "
            f"{r['max'].mean():.4f} | {r['moving'].mean():.3f} | {'–' if k % 2 == 0 else f'{change:.1e}'} |"
        )
    for r in doc:
        del r["Y"]
    return "\n".join(lines) + "\n", {"runs": doc}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("data_dir", type=Path)
    ap.add_argument("--out", type=Path, default=Path("out"))
    ap.add_argument("--correspondence", type=Path, help="face → head correspondence file to use")
    ap.add_argument("--check", action="store_true", help="also measure what the mask changes")
    args = ap.parse_args(argv)
    import deftransfer as dt
    from deftransfer.io import atomic_write

    p = _paths(args.data_dir)
    try:
        with tempfile.TemporaryDirectory() as tmp:
            work = Path(tmp)
            corr = args.correspondence
            if corr is None:
                V_s, F_s = dt.read_mesh(p["face"])
                V_t, F_t = dt.read_mesh(p["head"])
                M = dt.read_markers(p["markers"], n_source=V_s.shape[0], n_target=V_t.shape[0])
                res = dt.compute_correspondence(V_s, F_s, V_t, F_t, M)
                corr = work / "face_head.npz"
                dt.save_correspondence(corr, V_s, F_s, V_t, F_t, res.pairs, {})
            c = dt.load_correspondence(corr)
            idx = back_of_head(c.V_tgt, c.F_tgt, c.pairs)
            args.out.mkdir(parents=True, exist_ok=True)
            mask = args.out / "back_of_head.txt"
            with atomic_write(mask) as fh:
                fh.write(mask_text(idx, c.V_tgt.shape[0]))
            print(f"{idx.size} of {c.V_tgt.shape[0]} head vertices; wrote {mask}")
            if args.check:
                text, doc = check(p, corr, mask, work)
                print(text)
                write_report(args.out, "back_of_head_check", text, {"n_mask": int(idx.size), **doc})
    except dt.DeftransferError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
