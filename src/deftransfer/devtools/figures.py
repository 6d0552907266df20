"""What the figure scripts (``scripts/figures/``) share: their data, rendering, PNG output.

Data: the bundled horse and camel (:mod:`deftransfer.datasets`) by default, or the full data folder
(``--data DIR``: ``sumner-horse-poses/``, ``sumner-camel-poses/``, ``sumner-horse-gallop/``,
``markers/``). Both are Sumner & Popović's (SIGGRAPH 2004) data, for research use; cite the paper.
"""

from __future__ import annotations

import argparse
import io
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..viz import SOURCE_COLOR, TARGET_COLOR
from . import load_horse_camel, say

__all__ = [
    "Data",
    "parser",
    "load",
    "correspondence",
    "start_renderer",
    "render_mesh",
    "union_box",
    "crop_rows",
    "crop_common",
    "save_png",
    "save_figure",
    "describe",
    "say",
]

#: Colours of the meshes: the views' source and target colours.
HORSE_COLOR, CAMEL_COLOR = SOURCE_COLOR, TARGET_COLOR
#: PNGs are kept below this size (bytes) so that they can be committed.
MAX_PNG_BYTES = 300_000


@dataclass(frozen=True)
class Data:
    """Horse and camel rest meshes, their poses, the horse gallop and the markers."""

    V_src: np.ndarray
    F_src: np.ndarray
    V_tgt: np.ndarray
    F_tgt: np.ndarray
    poses_src: np.ndarray  # (10, n_s, 3): horse-01..10
    poses_tgt: np.ndarray  # (10, n_t, 3): camel-01..10, the paper's transfers of horse-01..10
    gallop: np.ndarray  # (48, n_s, 3)
    markers: np.ndarray
    origin: str


def parser(doc: str) -> argparse.ArgumentParser:
    """The common arguments: ``--data DIR``, ``--out DIR`` and ``--smoke`` (small images and a short
    correspondence schedule: the test suite's run, which checks that the script runs)."""
    ap = argparse.ArgumentParser(description=doc.split("\n\n")[0])
    ap.add_argument("--data", type=Path, help="full data folder (default: the bundled assets)")
    ap.add_argument("--out", type=Path, required=True, help="folder for the figure")
    ap.add_argument("--smoke", action="store_true", help="small images, a short schedule: does it run")
    return ap


def load(data_dir: Path | None) -> Data:
    """The bundled data, or the same read from the full data folder (:func:`load_horse_camel`, and
    the gallop)."""
    hc = load_horse_camel(data_dir)
    if data_dir is None:
        from .. import datasets

        G, origin = datasets.load_horse().gallop, "bundled assets"
    else:
        from ..io import read_poses

        d = Path(data_dir)
        frames = [d / "sumner-horse-gallop" / f"horse-gallop-{i:02d}.obj" for i in range(1, 49)]
        G, origin = read_poses(frames, hc.V_src, hc.F_src), str(d)
    return Data(hc.V_src, hc.F_src, hc.V_tgt, hc.F_tgt, hc.poses_src, hc.poses_tgt, G, hc.markers, origin)


def correspondence(data: Data, log=None, smoke: bool = False):
    """The correspondence of the figures: :func:`compute_correspondence` from the markers (defaults;
    with ``smoke``, two closest-point weights and one solve each)."""
    from ..correspondence import CorrespondenceParams, compute_correspondence

    params = CorrespondenceParams(w_C=(1.0, 1000.0), resolves=1) if smoke else None
    res = compute_correspondence(data.V_src, data.F_src, data.V_tgt, data.F_tgt, data.markers, params)
    if log:
        log(
            f"correspondence: {len(res.pairs)} triangle pairs in {res.time_s:.1f} s "
            f"(coverage {100 * res.coverage_source:.1f}% source, {100 * res.coverage_target:.1f}% target)"
        )
    return res


def start_renderer() -> None:
    """Polyscope, headless (EGL)."""
    from .. import viz

    viz.init("openGL3_egl")


def render_mesh(name, V, F, size, bbox, view_dir=(1.0, 0.0, 0.0), ssaa=2, **colors):
    """Render one mesh alone (everything else removed) with a fixed camera; (h, w, 3) uint8.

    ``colors``: ``color=``, ``face_colors=`` or ``vertex_colors=`` of :func:`deftransfer.viz.add_mesh`.
    """
    from .. import viz

    viz.clear()
    viz.add_mesh(name, V, F, **colors)
    return viz.render(size=size, view_dir=view_dir, ssaa=ssaa, bbox=bbox)[..., :3].copy()


def union_box(*arrays) -> tuple[np.ndarray, np.ndarray]:
    """Bounding box of several point sets (each (n, 3) or (T, n, 3))."""
    P = np.concatenate([np.asarray(a).reshape(-1, 3) for a in arrays])
    return P.min(axis=0), P.max(axis=0)


def crop_rows(img: np.ndarray, pad: int = 6) -> np.ndarray:
    """Drop white rows above and below the content of an RGB image (keeps ``pad`` rows)."""
    ink = np.any(img < 250, axis=(1, 2))
    if not ink.any():
        raise RuntimeError("the rendered image is blank")
    r = np.flatnonzero(ink)
    return img[max(r[0] - pad, 0) : r[-1] + pad + 1]


def crop_common(tiles: list[np.ndarray], pad: int = 6) -> list[np.ndarray]:
    """Crop images of one size to the union of their non-white content (one crop for all)."""
    ink = np.any(np.stack(tiles) < 250, axis=(0, 3))
    if not ink.any():
        raise RuntimeError("the rendered images are blank")
    r, c = np.flatnonzero(ink.any(axis=1)), np.flatnonzero(ink.any(axis=0))
    r0, r1 = max(r[0] - pad, 0), r[-1] + pad + 1
    c0, c1 = max(c[0] - pad, 0), c[-1] + pad + 1
    return [t[r0:r1, c0:c1] for t in tiles]


def save_png(img: np.ndarray, path: Path, max_bytes: int = MAX_PNG_BYTES) -> Path:
    """Write an RGB uint8 image as PNG below ``max_bytes``: full colour, downscaled by up to 30 % if
    need be; failing that, a 256-colour palette (which bands smooth gradients), downscaled further."""
    from PIL import Image

    im = Image.fromarray(np.ascontiguousarray(img[..., :3]))

    def encode(x):
        buf = io.BytesIO()
        x.save(buf, format="PNG", optimize=True)
        return buf.getvalue()

    def scaled(f):
        if f == 1.0:
            return im
        return im.resize((round(im.width * f), round(im.height * f)), Image.Resampling.LANCZOS)

    def candidates():
        for f in (1.0, 0.9, 0.8, 0.7):
            yield encode(scaled(f))
        f = 1.0
        while True:
            yield encode(scaled(f).quantize(colors=256, method=Image.Quantize.MAXCOVERAGE))
            f *= 0.85

    data = next(d for d in candidates() if len(d) <= max_bytes)
    from ..io import atomic_write

    with atomic_write(path, "wb") as fh:
        fh.write(data)
    return path


def save_figure(f, path: Path, dpi: int = 100) -> Path:
    """Save a matplotlib figure as a PNG through :func:`save_png` (and close it); say so."""
    import matplotlib.pyplot as plt
    from PIL import Image

    buf = io.BytesIO()
    f.savefig(buf, format="png", dpi=dpi, facecolor="white")
    plt.close(f)
    buf.seek(0)
    p = save_png(np.asarray(Image.open(buf).convert("RGB")), path)
    say(f"wrote {p} ({describe(p)})")
    return p


def describe(path: Path) -> str:
    """``"NNN KB, W×H px"`` of a PNG written by :func:`save_png`."""
    from PIL import Image

    with Image.open(path) as im:
        return f"{path.stat().st_size // 1024} KB, {im.width}×{im.height} px"
