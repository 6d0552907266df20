"""Seeing it: polyscope debug views of meshes, markers, correspondences and per-triangle transforms.

This package is the only room that imports polyscope, and it does so lazily, inside the functions
that draw, so that the rest of the toolkit (and the pure functions here) runs without a GL context.
The marker picker is :mod:`deftransfer.viz.picker`.

Two layers:

- **Pure functions** (numpy only, tested without any GL): :func:`scatter_to_faces`,
  :func:`position_colors`, :func:`match_colors`, :func:`subsample`, :func:`confidence_colors`,
  :func:`layout_offsets` and :func:`fit_camera`. The per-triangle transforms the views draw (``S = R U``, the transfer
  residuals) are computed in :mod:`deftransfer.geometry`; the marker picker's state is a
  :class:`deftransfer.marker_session.MarkerSession`.
- **Views** that register polyscope structures: :func:`show_meshes`, :func:`show_matches`,
  :func:`show_transforms`, :func:`play_sequence`, :func:`pick_markers`. Each registers its structures
  (names in the ``NAME_*`` constants) and returns; :func:`show` opens the interactive window and
  :func:`screenshot` writes a PNG, both with the same fixed, deterministic side camera.

Backends: :func:`init` uses polyscope's default (an interactive window) unless told otherwise;
``init("openGL3_egl")`` renders headless (screenshots), ``init("openGL_mock")`` draws nothing (tests).
Polyscope's preference file (``.polyscope.ini``) is never written.

References
----------
.. [1] R. W. Sumner and J. Popović, "Deformation Transfer for Triangle Meshes", ACM Transactions on
   Graphics 23(3) (SIGGRAPH 2004).
"""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .. import geometry as geo
from .._checks import as_faces, as_mesh, as_poses, as_vertices
from ..errors import InputError, ViewerError, missing_extra
from ..geometry import FaceTransforms, face_transforms, transfer_residuals

__all__ = [
    "ViewerError",
    "scatter_to_faces",
    "position_colors",
    "MatchColors",
    "match_colors",
    "subsample",
    "confidence_colors",
    "layout_offsets",
    "fit_camera",
    "init",
    "clear",
    "show",
    "screenshot",
    "render",
    "add_mesh",
    "show_meshes",
    "show_matches",
    "show_transforms",
    "play_sequence",
    "pick_markers",
    "SequencePlayer",
    "MarkerPicker",
]

#: Structure names registered by the views (tests and scripts look them up by these names).
NAME_SOURCE = "source"
NAME_TARGET = "target"
NAME_DEFORMED = "deformed source"
NAME_SOURCE_MARKERS = "source markers"
NAME_TARGET_MARKERS = "target markers"
NAME_DEFORMED_MARKERS = "deformed source markers"
NAME_SOURCE_POSE = "source pose"
NAME_TARGET_POSE = "target pose"
NAME_PROPOSED_SOURCE = "proposed source markers"
NAME_PROPOSED_TARGET = "proposed target markers"
NAME_PROPOSED_LINKS = "proposed pairs"
NAME_CURRENT = "proposal under review"
NAME_PENDING = "pending pick"

#: Width in pixels of the marker picker's panel (top right of the window).
PICKER_PANEL_WIDTH = 420
#: Keys of the marker picker (when no text field has the focus) and what they do.
PICKER_KEYS = {
    "a": "accept",
    "r": "reject",
    "n": "next",
    "p": "previous",
    "ctrl+s": "save",
    "v": "other side",
    "ctrl+z": "undo",
}

#: Colour of triangles that are in no pair of the correspondence (a dark grey: the position colours
#: of :func:`position_colors` keep every channel ≥ 0.2, so the two never meet).
UNMATCHED_COLOR = (0.08, 0.08, 0.08)
#: Colours of the source (and deformed source) and of the target meshes.
SOURCE_COLOR = (0.85, 0.62, 0.38)
TARGET_COLOR = (0.55, 0.65, 0.85)

#: Gap between side-by-side meshes, as a fraction of the largest mesh extent along the layout axis.
LAYOUT_GAP = 0.15

#: Size (width, height) of the interactive window, and of screenshots unless told otherwise.
WINDOW_SIZE = (1280, 720)
#: Colour of a proposed marker pair without a confidence.
NO_CONFIDENCE_COLOR = (0.6, 0.6, 0.6)


# ==================================================================================================
# Pure functions: per-face values
# ==================================================================================================


def scatter_to_faces(values: np.ndarray, faces: np.ndarray, m: int, reduce: str = "max") -> np.ndarray:
    """Gather per-pair values onto the faces they belong to.

    Parameters
    ----------
    values : (k,) float64
        One value per pair (e.g. :func:`transfer_residuals`).
    faces : (k,) int64
        The face of each pair (a column of the correspondence).
    m : int
        Number of faces.
    reduce : {"max", "mean", "sum"}
        How values of pairs on the same face combine.

    Returns
    -------
    (m,) float64
        Combined value per face, 0 on faces in no pair.

    Examples
    --------
    >>> scatter_to_faces(np.array([1.0, 3.0, 2.0]), np.array([0, 0, 2]), 4, "mean").tolist()
    [2.0, 0.0, 2.0, 0.0]
    """
    values = np.asarray(values, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64)
    if values.shape != faces.shape or values.ndim != 1:
        raise InputError(
            f"values and faces should be (k,) arrays of one length, got {values.shape}, {faces.shape}"
        )
    if faces.size and (faces.min() < 0 or faces.max() >= m):
        raise InputError(f"faces should be in 0..{m - 1}")
    out = np.zeros(m)
    if reduce == "max":
        np.maximum.at(out, faces, values)
        return out
    s = np.bincount(faces, weights=values, minlength=m)
    if reduce == "sum":
        return s
    if reduce == "mean":
        c = np.bincount(faces, minlength=m)
        np.divide(s, c, out=out, where=c > 0)
        return out
    raise InputError(f"reduce should be 'max', 'mean' or 'sum', got {reduce!r}")


# ==================================================================================================
# Pure functions: colours, sampling, layout, camera
# ==================================================================================================


def _hsv_to_rgb(h: np.ndarray, s: np.ndarray, v: np.ndarray) -> np.ndarray:
    """HSV (each in [0, 1]) to RGB in [0, 1], vectorised."""
    h6 = (np.asarray(h) % 1.0) * 6.0
    k = np.stack([(5.0 + h6) % 6.0, (3.0 + h6) % 6.0, (1.0 + h6) % 6.0], axis=-1)
    ramp = np.clip(np.minimum(k, 4.0 - k), 0.0, 1.0)
    return v[..., None] - (v * s)[..., None] * ramp


def position_colors(V: np.ndarray, F: np.ndarray) -> np.ndarray:
    """A smooth, well-spread colouring of the faces by position.

    Parameters
    ----------
    V : (n, 3) float64
    F : (m, 3) int64

    Returns
    -------
    (m, 3) float64
        RGB in [0, 1]; every channel of every colour is at least 0.2, well away from the dark
        :data:`UNMATCHED_COLOR`.

    Notes
    -----
    Each coordinate of the face centroids is replaced by its rank ÷ (m − 1), ``t ∈ [0, 1]³``: the map
    is monotone, hence as smooth as the mesh, and spreads every channel evenly over its range whatever
    the shape's proportions. Then, in HSV: the hue runs over 80 % of the colour circle with ``t_z``
    (shifted by ±0.04 with ``t_x``), the value rises from 0.6 to 1 with ``t_y``, the saturation is
    0.55 to 0.75 with ``t_x``. For a y-up animal that is long along z: head, body and tail in
    different hues, legs darker than the back, left and right sides in slightly different tones.
    """
    V, F = as_mesh(V, F)
    C = V[F].mean(axis=1)
    m = C.shape[0]
    t = np.empty_like(C)
    for k in range(3):
        order = np.argsort(C[:, k], kind="stable")
        t[order, k] = np.arange(m) / max(m - 1, 1)
    h = 0.8 * t[:, 2] + 0.08 * (t[:, 0] - 0.5)
    return _hsv_to_rgb(h, 0.55 + 0.2 * t[:, 0], 0.6 + 0.4 * t[:, 1])


@dataclass(frozen=True)
class MatchColors:
    """Colours and counts of a triangle correspondence (see :func:`match_colors`).

    Attributes
    ----------
    source, target : (m_s, 3), (m_t, 3) float64
        RGB per face.
    count_source, count_target : (m_s,), (m_t,) int64
        Number of pairs each face is in.
    """

    source: np.ndarray
    target: np.ndarray
    count_source: np.ndarray
    count_target: np.ndarray


def match_colors(
    V_src: np.ndarray, F_src: np.ndarray, F_tgt: np.ndarray, pairs: np.ndarray, n_target: int | None = None
) -> MatchColors:
    """Colour the source by position and each target triangle like the source triangles it matches.

    Parameters
    ----------
    V_src, F_src : (n_s, 3) float64, (m_s, 3) int64
        Source rest mesh; its colours come from :func:`position_colors`.
    F_tgt : (m_t, 3) int64
        Target faces.
    pairs : (k, 2) int64
        (source face, target face).
    n_target : int, optional
        Target vertex count (for the range check of ``F_tgt``; default ``F_tgt.max() + 1``).

    Returns
    -------
    MatchColors
        A target triangle in several pairs gets the mean colour of its source partners; triangles in
        no pair (on either side) get :data:`UNMATCHED_COLOR`.
    """
    from .._checks import as_index_pairs

    V_src, F_src = as_mesh(V_src, F_src, "source")
    F_tgt = np.asarray(F_tgt)
    F_tgt = as_faces(F_tgt, int(n_target if n_target is not None else F_tgt.max() + 1), "target F")
    m_s, m_t = F_src.shape[0], F_tgt.shape[0]
    pairs = as_index_pairs(pairs, m_s, m_t, "pairs", ("source face", "target face"))
    cs = position_colors(V_src, F_src)
    cnt_s = np.bincount(pairs[:, 0], minlength=m_s)
    cnt_t = np.bincount(pairs[:, 1], minlength=m_t)
    ct = np.stack([scatter_to_faces(cs[pairs[:, 0], k], pairs[:, 1], m_t, "mean") for k in range(3)], axis=1)
    ct[cnt_t == 0] = UNMATCHED_COLOR
    cs = cs.copy()
    cs[cnt_s == 0] = UNMATCHED_COLOR
    return MatchColors(source=cs, target=ct, count_source=cnt_s, count_target=cnt_t)


def subsample(m: int, max_count: int, seed: int = 0, weights: np.ndarray | None = None) -> np.ndarray:
    """A deterministic random subset of ``range(m)`` of at most ``max_count`` indices, sorted.

    Parameters
    ----------
    m : int
    max_count : int
    seed : int
        Seed of the generator: the same arguments give the same subset.
    weights : (m,) float, optional
        Relative chance of each index (e.g. triangle areas, so that arrows spread evenly over a
        surface instead of crowding where the mesh is dense).

    Examples
    --------
    >>> subsample(5, 10).tolist()
    [0, 1, 2, 3, 4]
    >>> len(subsample(1000, 10))
    10
    """
    if m <= max_count:
        return np.arange(m, dtype=np.int64)
    p = None
    if weights is not None:
        w = np.clip(np.asarray(weights, float), 0.0, None)
        if w.shape != (m,) or not np.isfinite(w).all():
            raise InputError(f"weights should be {m} finite numbers, got shape {w.shape}")
        nz = int(np.count_nonzero(w))
        if nz < max_count:  # every weighted index, then the rest uniformly
            w = w + (w.sum() or 1.0) * 1e-9
        p = w / w.sum()
    rng = np.random.default_rng(seed)
    return np.sort(rng.choice(m, size=int(max_count), replace=False, p=p)).astype(np.int64)


def confidence_colors(confidence: np.ndarray) -> np.ndarray:
    """Traffic-light colours of confidences: red for 0, yellow for 0.5, green for 1.

    Parameters
    ----------
    confidence : (k,) float
        Values in [0, 1] (clipped); NaN for none.

    Returns
    -------
    (k, 3) float64
        RGB in [0, 1]; :data:`NO_CONFIDENCE_COLOR` where the confidence is NaN.

    Notes
    -----
    ``rgb = (min(1, 2 − 2c), min(1, 2c), 0)`` scaled by 0.85, a linear ramp through yellow, so that a
    reviewer sees the doubtful proposals at a glance.

    Examples
    --------
    >>> confidence_colors(np.array([0.0, 0.5, 1.0, np.nan])).round(2).tolist()
    [[0.85, 0.0, 0.0], [0.85, 0.85, 0.0], [0.0, 0.85, 0.0], [0.6, 0.6, 0.6]]
    """
    c = np.clip(np.asarray(confidence, dtype=np.float64), 0.0, 1.0)
    out = 0.85 * np.stack([np.minimum(1.0, 2.0 - 2.0 * c), np.minimum(1.0, 2.0 * c), np.zeros_like(c)], -1)
    out[np.isnan(c)] = NO_CONFIDENCE_COLOR
    return out


def layout_offsets(
    boxes: Sequence[tuple[np.ndarray, np.ndarray]], axis: int, gap: float = LAYOUT_GAP, up: int | None = 1
) -> np.ndarray:
    """Translations that put bounding boxes side by side along an axis, standing on the same ground.

    Parameters
    ----------
    boxes : sequence of (lo (3,), hi (3,))
        Bounding boxes, in layout order.
    axis : int
        0, 1 or 2: the axis along which they are lined up.
    gap : float
        Space between neighbours, as a fraction of the largest extent along ``axis``.
    up : int or None
        The up axis: along it the boxes' lower faces are aligned (so meshes stand on one ground
        plane); along the remaining axis they are centred on the first. ``None``: centre on both.

    Returns
    -------
    (len(boxes), 3) float64
        Translation of each box; the first box keeps its position.

    Examples
    --------
    >>> b = (np.zeros(3), np.ones(3))
    >>> layout_offsets([b, b], axis=0, gap=0.5).tolist()
    [[0.0, 0.0, 0.0], [1.5, 0.0, 0.0]]
    """
    lo = np.array([b[0] for b in boxes], dtype=np.float64)
    hi = np.array([b[1] for b in boxes], dtype=np.float64)
    ext = hi - lo
    spacing = gap * float(ext[:, axis].max())
    mid = 0.5 * (lo + hi)
    out = mid[0] - mid  # centre every box on the first one ...
    if up is not None:
        out[:, up] = lo[0, up] - lo[:, up]  # ... standing on the same ground ...
    cursor = hi[0, axis] + spacing
    for i in range(1, len(boxes)):  # ... then line them up along the axis
        out[i, axis] = cursor - lo[i, axis]
        cursor += ext[i, axis] + spacing
    out[0] = 0.0
    return out


def fit_camera(
    lo: np.ndarray,
    hi: np.ndarray,
    view_dir: Sequence[float],
    up: Sequence[float] = (0.0, 1.0, 0.0),
    fov_deg: float = 45.0,
    aspect: float = 16 / 9,
    margin: float = 1.04,
) -> tuple[np.ndarray, np.ndarray]:
    """Camera position and look-at point that frame a bounding box, for a given viewing direction.

    Parameters
    ----------
    lo, hi : (3,) float64
        The box to frame.
    view_dir : (3,) float
        Direction the camera looks in (from the camera to the scene).
    up : (3,) float
        The scene's up direction.
    fov_deg : float
        Vertical field of view.
    aspect : float
        Width ÷ height of the image.
    margin : float
        Extra room around the box (1 = touching the image border).

    Returns
    -------
    eye, target : (3,) float64

    Notes
    -----
    The box's eight corners are projected onto the camera's right and up axes; the distance is the
    smallest at which every corner is inside the vertical and horizontal fields of view (measured
    from the box's front face, so that near corners do not escape). The result depends only on the
    arguments: the same scene gives the same picture.
    """
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    d = np.asarray(view_dir, float)
    d = d / np.linalg.norm(d)
    u = np.asarray(up, float)
    right = np.cross(d, u)
    if np.linalg.norm(right) < 1e-9:
        raise InputError("view_dir should not be parallel to up")
    right /= np.linalg.norm(right)
    upc = np.cross(right, d)
    centre = 0.5 * (lo + hi)
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    rel = corners - centre
    half_w = np.abs(rel @ right).max() * margin
    half_h = np.abs(rel @ upc).max() * margin
    depth = np.abs(rel @ d).max()
    t = np.tan(np.radians(fov_deg) / 2)
    dist = max(half_h / t, half_w / (t * aspect)) + depth
    return centre - dist * d, centre


def _project(points: np.ndarray, view: np.ndarray, fov_deg: float, width: float, height: float) -> np.ndarray:
    """Screen coordinates (pixels, y down) of points for an OpenGL view matrix; NaN behind the camera."""
    P = np.c_[points, np.ones(len(points))] @ view.T
    z = -P[:, 2]
    t = np.tan(np.radians(fov_deg) / 2)
    out = np.full((len(points), 2), np.nan)
    ok = z > 1e-9
    x = P[ok, 0] / (z[ok] * t * (width / height))
    y = P[ok, 1] / (z[ok] * t)
    out[ok, 0] = 0.5 * (x + 1.0) * width
    out[ok, 1] = 0.5 * (1.0 - y) * height
    return out


def _robust_range(x: np.ndarray, q: float = 99.0) -> tuple[float, float]:
    """(0, q-th percentile) of non-negative values, so that a few outliers do not wash out the map."""
    hi = float(np.percentile(x, q)) if x.size else 1.0
    return 0.0, hi if hi > 0 else 1.0


def _side_view_dir(lo: np.ndarray, hi: np.ndarray, up: int = 1) -> np.ndarray:
    """Viewing direction ``d = up × e_long`` for which the longest horizontal axis points to the right
    of the image (right = d × up)."""
    a, b = (k for k in range(3) if k != up)
    long = b if hi[b] - lo[b] >= hi[a] - lo[a] else a
    return np.cross(np.eye(3)[up], np.eye(3)[long])


def _box(V: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Bounding box (lo, hi) of points (n, 3) or of frames (T, n, 3)."""
    V = np.asarray(V).reshape(-1, 3)
    return V.min(axis=0), V.max(axis=0)


def _side_axes(V: np.ndarray, up: int = 1) -> tuple[int, int]:
    """(viewing axis, layout axis) for a side view: look along the thinnest horizontal axis and line
    meshes up along the other one (for the horse and the camel, y up: view along x, layout along z)."""
    lo, hi = _box(V)
    a, b = (k for k in range(3) if k != up)
    return (a, b) if hi[a] - lo[a] <= hi[b] - lo[b] else (b, a)


#: A mesh is shown as a part of the other when, aligned onto it, its bounding-box diagonal is below this
#: share of the other's (a face mask beside a full head).
PART_SIZE = 0.8


@dataclass(frozen=True)
class PartFrame:
    """How a view shows one mesh as a part of the other (:func:`part_frame`).

    Attributes
    ----------
    part : {"source", "target"}
        The smaller mesh, shown aligned into the other's coordinates.
    R, s, t : (3, 3), float, (3,)
        The similarity ``x ↦ s R x + t`` applied to the part before it is laid out.
    view_dir : (3,) float64 or None
        A horizontal axis direction facing the part (the camera looks against the part's mean normal),
        or None where that normal is nearly vertical (then the usual side view).
    layout_axis : int
        The axis along which the part and the whole are laid out: across the view.
    """

    part: str
    R: np.ndarray
    s: float
    t: np.ndarray
    view_dir: np.ndarray | None
    layout_axis: int

    def apply(self, V: np.ndarray) -> np.ndarray:
        return self.s * V @ self.R.T + self.t


def part_frame(V_src, F_src, V_tgt, F_tgt, P_src: np.ndarray, P_tgt: np.ndarray, up: int = 1):
    """Whether one mesh is a part of the other, judged on corresponding points, and how to show it.

    Parameters
    ----------
    V_src, F_src, V_tgt, F_tgt
        The two meshes.
    P_src, P_tgt : (k, 3) float64, k ≥ 3
        Corresponding points (marker vertices, or the centroids of matched triangles).
    up : int
        The up axis.

    Returns
    -------
    PartFrame or None
        None when, aligned by the similarity that best maps ``P_src`` onto ``P_tgt``
        (:func:`deftransfer.correspondence.fit_similarity`), neither mesh's bounding-box diagonal is
        below :data:`PART_SIZE` of the other's: two whole shapes, shown as they are.

    Notes
    -----
    The part is mapped into the whole's coordinates (by the similarity, or its inverse when the part
    is the target), so both are seen at one scale and in one orientation; the view looks along
    ``−n̄``, n̄ the part's area-weighted mean normal in those coordinates, snapped to the nearest
    horizontal axis, so that a mask is seen from the front rather than edge-on.
    """
    from ..correspondence import fit_similarity

    S = fit_similarity(np.asarray(P_src, float), np.asarray(P_tgt, float))
    d_src = geo.bounding_box_diagonal(S.apply(V_src))
    d_tgt = geo.bounding_box_diagonal(V_tgt)
    if d_src < PART_SIZE * d_tgt:
        part, R, s, t, V, F = "source", S.R, S.s, S.t, S.apply(V_src), F_src
    elif d_tgt < PART_SIZE * d_src:
        R, s = S.R.T, 1.0 / S.s
        part, t, V, F = "target", -(R @ S.t) * s, s * V_tgt @ R.T - (R @ S.t) * s, F_tgt
    else:
        return None
    n = np.sum(geo.cross_rows(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]]), axis=0)
    h = n.copy()
    h[up] = 0.0
    view = None
    if np.linalg.norm(h) > 0.3 * np.linalg.norm(n) > 0:
        k = int(np.argmax(np.abs(h)))
        view = np.zeros(3)
        view[k] = -np.sign(h[k])
    right = np.cross(view if view is not None else _side_view_dir(*_box(V)), np.eye(3)[up])
    return PartFrame(part, R, float(s), t, view, int(np.argmax(np.abs(right))))


# ==================================================================================================
# Polyscope layer
# ==================================================================================================

_callbacks: list[Callable[[], None]] = []
#: The viewing direction the current scene asks for (a part seen from the front), used by
#: :func:`show`, :func:`screenshot` and :func:`render` when they are given none.
_scene: dict = {"view_dir": None}


def _ps():
    """Import polyscope (lazily); a clear error if it is missing."""
    try:
        import polyscope as ps
    except ImportError:
        raise missing_extra("polyscope", "the viewer") from None
    return ps


def init(backend: str | None = None) -> str:
    """Start polyscope once (later calls do nothing) and set the scene defaults of these views.

    Parameters
    ----------
    backend : str, optional
        Polyscope backend: ``None`` for ``"auto"`` (an interactive window where there is a display,
        else headless EGL), ``"openGL3_glfw"`` for a window or an error, ``"openGL3_egl"`` to
        render headless (screenshots on a machine without a display), ``"openGL_mock"`` for tests.

    Returns
    -------
    str
        The backend in use.

    Raises
    ------
    ViewerError
        If polyscope cannot start (no display for a window, no EGL for headless rendering).
    """
    ps = _ps()
    if not ps.is_initialized():
        if backend in (None, "auto", "openGL3_glfw") and not have_display():
            # Checked here: polyscope would print several lines and fail again at exit.
            raise ViewerError(
                "there is no display for an interactive window (DISPLAY is not set); "
                "render a picture headless instead (deftransfer view meshes|matches|transforms --screenshot FILE)"
            )
        ps.set_use_prefs_file(False)  # never write .polyscope.ini
        ps.set_program_name("deftransfer")
        ps.set_errors_throw_exceptions(True)
        try:
            ps.init(backend or "auto")
        except Exception as exc:  # polyscope raises RuntimeError with the GL/EGL reason
            raise ViewerError(f"polyscope could not start ({backend or 'auto'} backend): {exc}") from None
        ps.set_up_dir("y_up")
        ps.set_front_dir("z_front")
        ps.set_ground_plane_mode("shadow_only")
        ps.set_background_color((1.0, 1.0, 1.0))
        ps.set_automatically_compute_scene_extents(True)
        ps.set_user_callback(_dispatch)
    return ps.get_render_engine_backend_name()


def have_display() -> bool:
    """Whether a window can be opened: always on macOS and Windows, with X11 or Wayland elsewhere."""
    import sys

    if sys.platform in ("darwin", "win32"):
        return True
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def _dispatch() -> None:
    for cb in list(_callbacks):
        cb()


def clear() -> None:
    """Remove every structure and every view callback (start a new view in the same window)."""
    ps = _ps()
    _callbacks.clear()
    _scene["view_dir"] = None
    if ps.is_initialized():
        ps.remove_all_structures()
        ps.set_build_default_gui_panels(True)


def show(
    frames: int | None = None,
    size: tuple[int, int] = WINDOW_SIZE,
    view_dir: Sequence[float] | None = None,
    margin: float = 1.04,
) -> None:
    """Open the interactive window (returns when it is closed), or run ``frames`` frames and return.

    The window opens with the fixed camera of :func:`screenshot` (same ``size``, ``view_dir`` and
    ``margin``): a side view of the scene's bounding box, across its longest horizontal axis, so
    that meshes laid out side by side (:func:`layout_offsets`) stand next to each other, left to
    right, and none hides another.

    Raises
    ------
    ViewerError
        If polyscope runs headless (no display): there is no window to open; use :func:`screenshot`.
    """
    ps = _ps()
    init()
    if frames is None and ps.is_headless():
        raise ViewerError(
            f"polyscope runs headless ({ps.get_render_engine_backend_name()}, no display): there is no window "
            "to open; render a picture instead (deftransfer view meshes|matches|transforms --screenshot FILE)"
        )
    _set_camera(size, view_dir, 1, None, margin)
    ps.show(frames)


def _set_camera(size, view_dir, ssaa, bbox, margin) -> None:
    """Window size, supersampling, ground plane and a camera that frames ``bbox`` (see :func:`screenshot`)."""
    ps = _ps()
    init()
    w, h = int(size[0]), int(size[1])
    ps.set_window_size(w, h)
    ps.set_SSAA_factor(int(ssaa))
    if bbox is None:
        lo, hi = (np.asarray(b, float) for b in ps.get_bounding_box())
        ps.set_ground_plane_height_mode("automatic")
    else:
        lo, hi = (np.asarray(b, float) for b in bbox)
        # A fixed box fixes the ground too: frames of an animation then share one floor.
        ps.set_ground_plane_height_mode("manual")
        ps.set_ground_plane_height(float(lo[1]))
    if view_dir is None:
        view_dir = _scene["view_dir"] if _scene["view_dir"] is not None else _side_view_dir(lo, hi)
    ps.set_vertical_fov_degrees(45.0)
    eye, target = fit_camera(lo, hi, view_dir, (0.0, 1.0, 0.0), 45.0, w / h, margin)
    ps.look_at(tuple(eye), tuple(target))


def screenshot(
    path: str | os.PathLike,
    size: tuple[int, int] = WINDOW_SIZE,
    view_dir: Sequence[float] | None = None,
    ssaa: int = 2,
    bbox: tuple[np.ndarray, np.ndarray] | None = None,
    margin: float = 1.04,
) -> Path:
    """Write a PNG of the registered structures, with a fixed camera (the same scene, the same image).

    Parameters
    ----------
    path : path
        Output ``.png``.
    size : (width, height)
        Image size in pixels.
    view_dir : (3,) float, optional
        Direction the camera looks in; default: a side view across the scene's longest horizontal
        axis, which then runs left to right on the image (``(1, 0, 0)`` for the horse and the camel
        side by side along z; see :func:`layout_offsets`).
    ssaa : int
        Supersampling factor (anti-aliasing).
    bbox : (lo, hi), optional
        The box to frame, and whose bottom (y) is the ground; default: polyscope's bounding box of
        the scene. Give the same box to frames of an animation so that they share a camera.
    margin : float
        Room around the box, see :func:`fit_camera`.

    Returns
    -------
    pathlib.Path

    Raises
    ------
    InputError
        If the folder of ``path`` does not exist.
    ViewerError
        If polyscope wrote no file.

    Notes
    -----
    The camera depends only on the box, the direction and the size (:func:`fit_camera`), so the same
    scene gives the same picture. Use the ``"openGL3_egl"`` backend (:func:`init`) to render without a
    display.
    """
    ps = _ps()
    path = Path(path)
    if not path.parent.is_dir():
        raise InputError(f"cannot write screenshot {path}: folder {path.parent} does not exist")
    _set_camera(size, view_dir, ssaa, bbox, margin)
    ps.screenshot(str(path), transparent_bg=False)
    if not path.is_file() and ps.get_render_engine_backend_name() != "openGL_mock":
        raise ViewerError(f"polyscope did not write the screenshot {path}")
    return path


def render(
    size: tuple[int, int] = WINDOW_SIZE,
    view_dir: Sequence[float] | None = None,
    ssaa: int = 2,
    bbox: tuple[np.ndarray, np.ndarray] | None = None,
    margin: float = 1.04,
) -> np.ndarray:
    """Like :func:`screenshot`, but return the picture as an (height, width, 4) uint8 RGBA array."""
    _set_camera(size, view_dir, ssaa, bbox, margin)
    return np.asarray(_ps().screenshot_to_buffer(transparent_bg=False))


def _register_mesh(name: str, V: np.ndarray, F: np.ndarray, **kw):
    ps = _ps()
    kw.setdefault("smooth_shade", True)
    kw.setdefault("edge_width", 0.0)
    return ps.register_surface_mesh(name, V, F, **kw)


def add_mesh(
    name: str,
    V: np.ndarray,
    F: np.ndarray,
    color: Sequence[float] | None = None,
    face_colors: np.ndarray | None = None,
    vertex_colors: np.ndarray | None = None,
):
    """Register a smooth-shaded mesh, optionally coloured per face or per vertex (RGB in [0, 1]).

    The building block of the figure scripts; returns the polyscope ``SurfaceMesh``.
    """
    init()
    V, F = as_mesh(V, F, name)
    m = _register_mesh(name, V, F, **({} if color is None else {"color": tuple(color)}))
    if face_colors is not None:
        m.add_color_quantity("colour", np.asarray(face_colors, float), defined_on="faces", enabled=True)
    if vertex_colors is not None:
        m.add_color_quantity("colour", np.asarray(vertex_colors, float), defined_on="vertices", enabled=True)
    return m


def _register_markers(name: str, P: np.ndarray, n_markers: int, radius: float):
    """Marker points coloured by marker index (the same index, the same colour on every mesh)."""
    ps = _ps()
    pc = ps.register_point_cloud(name, P, radius=radius)
    pc.add_scalar_quantity(
        "marker index",
        np.arange(len(P), dtype=float),
        cmap="rainbow",
        vminmax=(0.0, max(n_markers - 1, 1)),
        enabled=True,
    )
    return pc


class _LabelOverlay:
    """Draws text labels next to 3D points in the interactive window (imgui foreground draw list)."""

    def __init__(self):
        self.enabled = True
        self.groups: list[tuple[np.ndarray, list[str]]] = []

    def __call__(self) -> None:
        ps = _ps()
        psim = ps.imgui
        _, self.enabled = psim.Checkbox("marker labels", self.enabled)
        if not self.enabled or not self.groups:
            return
        cam = ps.get_view_camera_parameters()
        w, h = ps.get_window_size()
        dl = psim.GetForegroundDrawList()
        col = psim.GetColorU32((0.0, 0.0, 0.0, 1.0))
        for P, labels in self.groups:
            xy = _project(P, np.asarray(cam.get_view_mat()), cam.get_fov_vertical_deg(), w, h)
            for (x, y), text in zip(xy, labels):
                if np.isfinite(x):
                    dl.AddText((float(x) + 4.0, float(y) - 6.0), col, text)


def _shown(pf: PartFrame | None, name: str, V: np.ndarray) -> np.ndarray:
    """The positions a view draws mesh ``name`` at: the part mapped into the whole's coordinates (the
    deformed source lies on the target, so it goes with the target)."""
    if pf is None:
        return V
    return pf.apply(V) if name in _part_names(pf) else V


def _part_offsets(pf: PartFrame | None, boxes, axis: int) -> np.ndarray:
    """:func:`layout_offsets`; with a part (:class:`PartFrame`) every mesh then moves along the layout
    axis only, so that the part stays at the height and depth it has on the whole (a mask beside the
    head's face), and the whole too."""
    offs = layout_offsets(boxes, axis)
    if pf is not None:
        keep = offs[:, axis].copy()
        offs[:] = 0.0
        offs[:, axis] = keep
    return offs


def _part_names(pf: PartFrame) -> tuple:
    """The structures drawn as the part."""
    return (NAME_SOURCE,) if pf.part == "source" else (NAME_TARGET, NAME_DEFORMED)


def show_meshes(
    V_src: np.ndarray,
    F_src: np.ndarray,
    V_tgt: np.ndarray,
    F_tgt: np.ndarray,
    markers: np.ndarray | None = None,
    V_src_deformed: np.ndarray | None = None,
    labels: bool = True,
) -> dict:
    """Source and target side by side (and the deformed source of the correspondence), with markers.

    When the markers show one mesh to be a part of the other (:func:`part_frame`: a face mask and a
    full head), the part is drawn aligned into the whole's coordinates, at its scale, and the camera of
    :func:`show` / :func:`screenshot` faces it.

    Parameters
    ----------
    V_src, F_src : source rest mesh.
    V_tgt, F_tgt : target rest mesh.
    markers : (l, 2) int64, optional
        Marker pairs, drawn as points coloured by marker index (the same colour on both meshes), with
        their index as a text label in the interactive window.
    V_src_deformed : (n_s, 3) float64, optional
        :attr:`deftransfer.correspondence.CorrespondenceResult.V_src_deformed`, the source deformed
        onto the target; drawn to the right of the target, and also over the target as a
        translucent overlay (``"deformed source (over target)"``, disabled by default).
    labels : bool
        Draw marker labels (interactive window only).

    Returns
    -------
    dict
        Structure name → the offset (3,) it was translated by (after the part's alignment, if any).
    """
    init()
    V_src, F_src = as_mesh(V_src, F_src, "source")
    V_tgt, F_tgt = as_mesh(V_tgt, F_tgt, "target")
    M = None
    if markers is not None:
        from ..markers import validate_markers

        M = validate_markers(markers, V_src.shape[0], V_tgt.shape[0])
    pf = (
        None
        if M is None or len(M) < 3
        else part_frame(V_src, F_src, V_tgt, F_tgt, V_src[M[:, 0]], V_tgt[M[:, 1]])
    )
    meshes = [(NAME_SOURCE, V_src, F_src), (NAME_TARGET, V_tgt, F_tgt)]
    if V_src_deformed is not None:
        meshes.append((NAME_DEFORMED, as_vertices(V_src_deformed, "V_src_deformed", n=V_src.shape[0]), F_src))
    meshes = [(name, _shown(pf, name, V), F) for name, V, F in meshes]
    lay = _side_axes(V_tgt)[1] if pf is None else pf.layout_axis
    _scene["view_dir"] = None if pf is None else pf.view_dir
    offs = _part_offsets(pf, [_box(V) for _, V, _ in meshes], lay)
    colors = {NAME_SOURCE: SOURCE_COLOR, NAME_TARGET: TARGET_COLOR, NAME_DEFORMED: SOURCE_COLOR}
    out = {}
    for (name, V, F), o in zip(meshes, offs):
        _register_mesh(name, V + o, F, color=colors[name])
        out[name] = o
    if V_src_deformed is not None:
        ov = _register_mesh(
            NAME_DEFORMED + " (over target)", meshes[2][1] + offs[1], F_src, color=colors[NAME_DEFORMED]
        )
        ov.set_transparency(0.5)
        ov.set_enabled(False)
    if M is not None:
        r = 0.004
        overlay = _LabelOverlay()
        text = [str(i) for i in range(len(M))]
        for name, mname, col in (
            (NAME_SOURCE, NAME_SOURCE_MARKERS, 0),
            (NAME_TARGET, NAME_TARGET_MARKERS, 1),
            (NAME_DEFORMED, NAME_DEFORMED_MARKERS, 0),
        ):
            if name not in out:
                continue
            V = dict((n, v) for n, v, _ in meshes)[name]
            P = V[M[:, col]] + out[name]
            _register_markers(mname, P, len(M), r)
            overlay.groups.append((P, text))
        if labels:
            overlay.enabled = True
            _callbacks.append(overlay)
    return out


def show_matches(
    V_src: np.ndarray, F_src: np.ndarray, V_tgt: np.ndarray, F_tgt: np.ndarray, pairs: np.ndarray
) -> MatchColors:
    """Matched triangles: the source coloured by position, each target triangle like its partners.

    Registers the source and the target side by side, each with a face colour quantity
    ``"matched colour"`` (unmatched triangles in :data:`UNMATCHED_COLOR`) and a face scalar
    ``"match count"`` (pairs per triangle). When the matched triangles show one mesh to be a part of
    the other (:func:`part_frame` on their centroids), the part is drawn aligned into the whole's
    coordinates and the camera faces it.

    Returns
    -------
    MatchColors
    """
    init()
    V_src, F_src = as_mesh(V_src, F_src, "source")
    V_tgt, F_tgt = as_mesh(V_tgt, F_tgt, "target")
    mc = match_colors(V_src, F_src, F_tgt, pairs, V_tgt.shape[0])
    P = np.asarray(pairs, np.int64).reshape(-1, 2)[:: max(1, len(pairs) // 20000)]
    pf = None
    if len(P) >= 3:
        c_s, c_t = V_src[F_src[P[:, 0]]].mean(axis=1), V_tgt[F_tgt[P[:, 1]]].mean(axis=1)
        pf = part_frame(V_src, F_src, V_tgt, F_tgt, c_s, c_t)
    Vs, Vt = _shown(pf, NAME_SOURCE, V_src), _shown(pf, NAME_TARGET, V_tgt)
    lay = _side_axes(V_tgt)[1] if pf is None else pf.layout_axis
    _scene["view_dir"] = None if pf is None else pf.view_dir
    offs = _part_offsets(pf, [_box(Vs), _box(Vt)], lay)
    for (name, V, F, col, cnt), o in zip(
        (
            (NAME_SOURCE, Vs, F_src, mc.source, mc.count_source),
            (NAME_TARGET, Vt, F_tgt, mc.target, mc.count_target),
        ),
        offs,
    ):
        m = _register_mesh(name, V + o, F)
        m.add_color_quantity("matched colour", col, defined_on="faces", enabled=True)
        m.add_scalar_quantity(
            "match count",
            cnt.astype(float),
            defined_on="faces",
            cmap="viridis",
            vminmax=(0.0, max(float(cnt.max()), 1.0)),
        )
    return mc


def show_transforms(
    V_src: np.ndarray,
    F_src: np.ndarray,
    V_src_def: np.ndarray,
    V_tgt: np.ndarray | None = None,
    F_tgt: np.ndarray | None = None,
    V_tgt_def: np.ndarray | None = None,
    pairs: np.ndarray | None = None,
    max_vectors: int = 3000,
) -> FaceTransforms:
    """Per-triangle transforms of a source pose, and the transfer residual on the target result.

    On the source pose (``"source pose"``): the rotation of each ``S = R U`` as axis × angle
    (face vector ``"rotation (axis × angle)"``, shown on at most ``max_vectors`` faces, a fixed random
    subset drawn with probability proportional to the rest area, zero elsewhere), the angle in degrees (``"rotation angle (deg)"``) and the principal
    stretches (``"stretch σ1"``, ``"σ2"``, ``"σ3"``: singular values of S). With a target result
    (``"target pose"``, placed beside it): ``"residual ‖S − T‖_F"`` per target triangle (the largest
    over its pairs; 0 on unmatched triangles) and ``"matched"`` (0/1).

    Parameters
    ----------
    V_src, F_src, V_src_def : source rest mesh and pose.
    V_tgt, F_tgt, V_tgt_def, pairs : optional
        Target rest mesh, the transferred pose and the correspondence; all four or none.
    max_vectors : int
        Most rotation arrows drawn (dense meshes get a subset).

    Returns
    -------
    FaceTransforms
        Of the source pose.
    """
    init()
    ft = face_transforms(V_src, V_src_def, F_src)
    V_src_def = np.asarray(V_src_def, float)
    F_src = np.asarray(F_src, np.int64)
    have_tgt = [x is not None for x in (V_tgt, F_tgt, V_tgt_def, pairs)]
    if any(have_tgt) and not all(have_tgt):
        raise InputError("give all of V_tgt, F_tgt, V_tgt_def and pairs, or none")
    boxes = [_box(V_src_def)]
    if all(have_tgt):
        boxes.append(_box(V_tgt_def))
    _, lay = _side_axes(V_src_def)
    offs = layout_offsets(boxes, lay)
    m = _register_mesh(NAME_SOURCE_POSE, V_src_def + offs[0], F_src, color=SOURCE_COLOR)
    vec = np.zeros_like(ft.rotation)
    keep = subsample(F_src.shape[0], max_vectors, weights=geo.double_areas(np.asarray(V_src, float), F_src))
    vec[keep] = ft.rotation[keep]
    m.add_vector_quantity(
        "rotation (axis × angle)",
        vec,
        defined_on="faces",
        vectortype="standard",
        enabled=True,
        color=(0.05, 0.1, 0.6),
        length=0.06,  # of the scene's length scale, for the longest arrow (a half turn)
        radius=0.0015,
    )
    deg = np.degrees(ft.angle)
    m.add_scalar_quantity(
        "rotation angle (deg)",
        deg,
        defined_on="faces",
        cmap="viridis",
        enabled=True,
        vminmax=_robust_range(deg),
    )
    for k in range(3):
        m.add_scalar_quantity(f"stretch σ{k + 1}", ft.stretch[:, k], defined_on="faces", cmap="coolwarm")
    if all(have_tgt):
        _show_residuals(V_src, F_src, V_src_def, V_tgt, F_tgt, V_tgt_def, pairs, offs[1])
    return ft


def _show_residuals(V_src, F_src, V_src_def, V_tgt, F_tgt, V_tgt_def, pairs, offset) -> None:
    """The target pose beside the source with ``‖S − T‖_F`` (largest over each triangle's pairs)
    and ``matched`` per triangle (:func:`show_transforms`)."""
    V_tgt, F_tgt = as_mesh(V_tgt, F_tgt, "target")
    res = transfer_residuals(V_src, F_src, V_src_def, V_tgt, F_tgt, V_tgt_def, pairs)
    P = np.asarray(pairs, np.int64)
    per_face = scatter_to_faces(res, P[:, 1], F_tgt.shape[0], "max")
    matched = np.bincount(P[:, 1], minlength=F_tgt.shape[0]) > 0
    t = _register_mesh(NAME_TARGET_POSE, np.asarray(V_tgt_def, float) + offset, F_tgt, color=TARGET_COLOR)
    t.add_scalar_quantity(
        "residual ‖S − T‖_F",
        per_face,
        defined_on="faces",
        cmap="reds",
        enabled=True,
        vminmax=_robust_range(per_face),
    )
    t.add_scalar_quantity("matched", matched.astype(float), defined_on="faces", cmap="blues")


class SequencePlayer:
    """A frame slider (and a play button) for meshes that move through a sequence of poses.

    Made by :func:`play_sequence`; :meth:`set_frame` moves every mesh to a frame, :meth:`__call__`
    draws the controls (it is the polyscope user callback).
    """

    def __init__(self, meshes: list[tuple[str, np.ndarray, np.ndarray]], fps: float = 24.0):
        self.meshes = meshes  # (structure name, frames (T, n, 3), offset (3,))
        self.n_frames = meshes[0][1].shape[0]
        self.frame = 0
        self.playing = False
        self.fps = float(fps)
        self._t_last = None

    def set_frame(self, i: int) -> int:
        """Show frame ``i`` (wrapped into range); returns the frame shown."""
        ps = _ps()
        self.frame = int(i) % self.n_frames
        for name, frames, off in self.meshes:
            ps.get_surface_mesh(name).update_vertex_positions(frames[self.frame] + off)
        return self.frame

    def __call__(self) -> None:
        import time

        psim = _ps().imgui
        changed, i = psim.SliderInt("frame", self.frame, 0, self.n_frames - 1)
        if changed:
            self.set_frame(i)
        _, self.playing = psim.Checkbox("play", self.playing)
        if self.playing:
            now = time.perf_counter()
            if self._t_last is None or now - self._t_last >= 1.0 / self.fps:
                self._t_last = now
                self.set_frame(self.frame + 1)


def play_sequence(
    F_tgt: np.ndarray,
    frames_tgt: np.ndarray,
    F_src: np.ndarray | None = None,
    frames_src: np.ndarray | None = None,
    fps: float = 24.0,
) -> SequencePlayer:
    """Play a transferred sequence with a frame slider (interactive; call :func:`show` after it).

    Parameters
    ----------
    F_tgt : (m_t, 3) int64
        Target faces.
    frames_tgt : (T, n_t, 3) float64
        The transferred poses.
    F_src, frames_src : optional
        The source poses they came from, played alongside.
    fps : float
        Playback speed of the play button.

    Returns
    -------
    SequencePlayer
    """
    init()
    Xt = np.asarray(frames_tgt, float)
    Xt, _ = as_poses(Xt, Xt.shape[-2], "frames_tgt")
    F_tgt = as_faces(F_tgt, Xt.shape[1], "F_tgt")
    items = []
    if frames_src is not None:
        Xs = np.asarray(frames_src, float)
        Xs, _ = as_poses(Xs, Xs.shape[-2], "frames_src")
        if Xs.shape[0] != Xt.shape[0]:
            raise InputError(f"frames_src has {Xs.shape[0]} frames but frames_tgt has {Xt.shape[0]}")
        items.append((NAME_SOURCE_POSE, Xs, as_faces(F_src, Xs.shape[1], "F_src"), SOURCE_COLOR))
    items.append((NAME_TARGET_POSE, Xt, F_tgt, TARGET_COLOR))
    _, lay = _side_axes(Xt[0])
    offs = layout_offsets([_box(X) for _, X, _, _ in items], lay)
    meshes = []
    for (name, X, F, col), o in zip(items, offs):
        _register_mesh(name, X[0] + o, F, color=col)
        meshes.append((name, X, o))
    player = SequencePlayer(meshes, fps)
    _callbacks.append(player)
    return player


from .picker import MarkerPicker, pick_markers  # noqa: E402 - it draws with the helpers above
