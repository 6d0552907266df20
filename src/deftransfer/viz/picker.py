"""The interactive marker picker (``deftransfer pick``): both meshes side by side, pairs picked by
clicking, proposals reviewed; its state is a :class:`~deftransfer.marker_session.MarkerSession`."""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path

import numpy as np

from .._checks import as_mesh
from ..errors import InputError
from ..marker_session import MarkerSession, vertex_from_pick
from . import (
    NAME_CURRENT,
    NAME_PENDING,
    NAME_PROPOSED_LINKS,
    NAME_PROPOSED_SOURCE,
    NAME_PROPOSED_TARGET,
    NAME_SOURCE,
    NAME_SOURCE_MARKERS,
    NAME_TARGET,
    NAME_TARGET_MARKERS,
    PICKER_KEYS,
    PICKER_PANEL_WIDTH,
    SOURCE_COLOR,
    TARGET_COLOR,
    _box,
    _callbacks,
    _ps,
    _register_markers,
    _register_mesh,
    _side_axes,
    _side_view_dir,
    confidence_colors,
    fit_camera,
    init,
    layout_offsets,
)


class MarkerPicker:
    """The clicking layer of the marker picker: turns polyscope picks and keys into
    :class:`~deftransfer.marker_session.MarkerSession` calls.

    Made by :func:`pick_markers`. Click a vertex on the source, then its partner on the target (or the
    other way round); the panel lists the pairs with a delete button each, and has undo, save and load.
    Proposed pairs (``session.proposals``) are drawn as points and links coloured by confidence
    (:func:`confidence_colors`); the one under review is circled in magenta, and is accepted or
    rejected with the panel's buttons or the keys (:data:`PICKER_KEYS`). Clicking a proposed point
    puts that proposal under review.
    """

    def __init__(
        self,
        session: MarkerSession,
        V_src,
        F_src,
        V_tgt,
        F_tgt,
        offset: np.ndarray,
        path: str,
        log: Callable[[str], None] | None = None,
    ):
        self.session = session
        self.V_src, self.F_src, self.V_tgt, self.F_tgt = V_src, F_src, V_tgt, F_tgt
        self.offset = offset
        self.path = path
        self.message = ""
        self.log = log  # receives every message and pick as one line (the command line's stderr)
        self.radius = 0.004  # relative to the scene's length scale, as polyscope's radii are
        self.min_confidence = 0.5
        self.side = 1.0  # +1: the side camera of show(); -1: the same camera from the other side
        self._started = False
        self.refresh()

    def _tell(self, message: str) -> None:
        """Show ``message`` in the panel and pass it to :attr:`log`."""
        self.message = message
        if message and self.log is not None:
            self.log(message)

    def handle_pick(self, structure: str, element_type: str, index: int, bary=None, position=None):
        """Apply one pick; returns the completed pair or None. Errors go to :attr:`message`."""
        if structure in (NAME_PROPOSED_SOURCE, NAME_PROPOSED_TARGET):
            self.session.select(index)
            s, t, _ = self.session.proposals[self.session.current]
            self._tell(f"reviewing proposal {self.session.current + 1}: {s} ↔ {t}")
            self.refresh()
            return None
        try:
            if structure == NAME_SOURCE:
                v = vertex_from_pick(self.F_src, self.V_src, element_type, index, bary, position)
                pair = None if v is None else self.session.add_source(v)
            elif structure == NAME_TARGET:
                pos = None if position is None else np.asarray(position) - self.offset
                v = vertex_from_pick(self.F_tgt, self.V_tgt, element_type, index, bary, pos)
                pair = None if v is None else self.session.add_target(v)
            else:
                return None
        except InputError as exc:
            self._tell(str(exc))
            return None
        if pair is None:
            side = "source" if structure == NAME_SOURCE else "target"
            self._tell(f"picked {side} vertex {v}")
        else:
            self._tell(f"pair {len(self.session) - 1}: {pair[0]} ↔ {pair[1]}")
        self.refresh()
        return pair

    def review(self, action: str) -> None:
        """``"accept"``, ``"reject"``, ``"next"``, ``"previous"`` (the proposal under review) or
        ``"accept all"`` (every proposal with a confidence ≥ :attr:`min_confidence`); errors go to
        :attr:`message`."""
        s = self.session
        try:
            if action == "accept":
                a, b = s.accept()
                self._tell(f"accepted {a} ↔ {b}")
            elif action == "reject":
                a, b = s.reject()
                self._tell(f"rejected {a} ↔ {b}")
            elif action == "accept all":
                n = s.accept_all(self.min_confidence)
                self._tell(f"accepted {n} proposals with confidence ≥ {self.min_confidence:.2f}")
            elif s.proposals:
                s.select(s.current + (1 if action == "next" else -1))
        except InputError as exc:
            self._tell(str(exc))
        self.refresh()

    def refresh(self) -> None:
        """Redraw the marker points, the proposals and the pending pick."""
        ps = _ps()
        M = self.session.markers
        for name, V, col, off in (
            (NAME_SOURCE_MARKERS, self.V_src, 0, 0.0),
            (NAME_TARGET_MARKERS, self.V_tgt, 1, self.offset),
        ):
            if len(M):
                _register_markers(name, V[M[:, col]] + off, len(M), self.radius)
            elif ps.has_point_cloud(name):
                ps.remove_point_cloud(name)
        self._draw_proposals()
        pend = []
        if self.session.pending_source is not None:
            pend.append(self.V_src[self.session.pending_source])
        if self.session.pending_target is not None:
            pend.append(self.V_tgt[self.session.pending_target] + self.offset)
        _set_points(NAME_PENDING, np.array(pend).reshape(-1, 3), 1.6 * self.radius, (1.0, 0.0, 0.0))

    def _draw_proposals(self) -> None:
        ps = _ps()
        props = self.session.proposals
        if not props:
            for name in (NAME_PROPOSED_SOURCE, NAME_PROPOSED_TARGET, NAME_CURRENT):
                _set_points(name, np.zeros((0, 3)), 0.0, (0, 0, 0))
            if ps.has_curve_network(NAME_PROPOSED_LINKS):
                ps.remove_curve_network(NAME_PROPOSED_LINKS)
            return
        P = np.array(props, dtype=np.float64)
        Ps = self.V_src[P[:, 0].astype(np.int64)]
        Pt = self.V_tgt[P[:, 1].astype(np.int64)] + self.offset
        colors = confidence_colors(P[:, 2])
        for name, X in ((NAME_PROPOSED_SOURCE, Ps), (NAME_PROPOSED_TARGET, Pt)):
            pc = ps.register_point_cloud(name, X, radius=1.5 * self.radius)
            pc.add_color_quantity("confidence", colors, enabled=True)
        k = len(props)
        links = ps.register_curve_network(
            NAME_PROPOSED_LINKS, np.vstack([Ps, Pt]), np.c_[np.arange(k), np.arange(k) + k], radius=0.0008
        )
        links.add_color_quantity("confidence", colors, defined_on="edges", enabled=True)
        i = self.session.current
        _set_points(NAME_CURRENT, np.array([Ps[i], Pt[i]]), 2.6 * self.radius, (1.0, 0.0, 1.0))
        ps.get_point_cloud(NAME_CURRENT).set_transparency(0.45)

    def save(self) -> None:
        try:
            p = self.session.save(self.path)
            self._tell(f"saved {len(self.session)} pairs to {p}")
        except InputError as exc:
            self._tell(str(exc))

    def load(self) -> None:
        try:
            n = self.session.load(self.path)
            self._tell(f"loaded {n} pairs from {self.path}")
        except InputError as exc:
            self._tell(str(exc))
        self.refresh()

    def _take_selection(self) -> None:
        ps = _ps()
        if not ps.have_selection():
            return
        sel = ps.get_selection()
        if sel.is_hit:
            d = sel.structure_data
            self.handle_pick(
                sel.structure_name,
                d.get("element_type", ""),
                int(d.get("index", sel.local_index)),
                d.get("bary_coords"),
                sel.position,
            )
        ps.reset_selection()

    def _take_keys(self) -> None:
        psim = _ps().imgui
        io = psim.GetIO()
        if io.WantTextInput:  # typing a file name
            return
        for key, action in PICKER_KEYS.items():
            ctrl = key.startswith("ctrl+")
            if ctrl != bool(io.KeyCtrl):
                continue
            if psim.IsKeyPressed(getattr(psim, f"ImGuiKey_{key[-1].upper()}"), False):
                self._do(action)

    def look_from_other_side(self) -> None:
        """Turn the fixed side camera to the other side of the scene (markers there become visible)."""
        ps = _ps()
        self.side = -self.side
        lo, hi = (np.asarray(b, float) for b in ps.get_bounding_box())
        w, h = ps.get_window_size()
        d = self.side * _side_view_dir(lo, hi)
        eye, target = fit_camera(lo, hi, d, (0.0, 1.0, 0.0), 45.0, w / max(h, 1))
        ps.look_at(tuple(eye), tuple(target))

    def _do(self, action: str) -> None:
        if action == "save":
            self.save()
        elif action == "other side":
            self.look_from_other_side()
        elif action == "undo":
            self.session.undo()
            self.refresh()
        else:
            self.review(action)

    def _review_panel(self) -> None:
        psim = _ps().imgui
        props = self.session.proposals
        if not props:
            return
        psim.Separator()
        s, t, c = props[self.session.current]
        conf = "no confidence" if np.isnan(c) else f"confidence {c:.3f}"
        psim.TextWrapped(f"proposal {self.session.current + 1} of {len(props)}: {s} ↔ {t}, {conf}")
        for label, action in (("accept (A)", "accept"), ("reject (R)", "reject"), ("next (N)", "next")):
            if psim.Button(label):
                self._do(action)
            psim.SameLine()
        if psim.Button("previous (P)"):
            self._do("previous")
        _, self.min_confidence = psim.SliderFloat("min confidence", self.min_confidence, 0.0, 1.0)
        if psim.Button("accept all with confidence >= min"):
            self._do("accept all")

    def __call__(self) -> None:
        psim = _ps().imgui
        if not self._started:  # the first frame: the window is up
            self._started = True
            if self.log is not None:
                self.log(self.session.status())
        self._take_selection()
        self._take_keys()
        psim.TextWrapped(self.session.status())
        if self.message:
            psim.TextWrapped(self.message)
        if psim.Button("undo (Ctrl+Z)"):
            self._do("undo")
        psim.SameLine()
        if psim.Button("forget pick"):
            self.session.clear_pending()
            self.refresh()
        psim.SameLine()
        if psim.Button("other side (V)"):
            self._do("other side")
        _, self.path = psim.InputText("file", self.path)
        if psim.Button("save (Ctrl+S)"):
            self.save()
        psim.SameLine()
        if psim.Button("load"):
            self.load()
        if self.session.dirty:
            psim.SameLine()
            psim.TextUnformatted("(unsaved changes)")
        self._review_panel()
        psim.Separator()
        for i, (s, t) in enumerate(self.session.pairs):
            if psim.SmallButton(f"x##del{i}"):
                self.session.delete(i)
                self.refresh()
                break
            psim.SameLine()
            psim.TextUnformatted(f"{i}: {s} ↔ {t}")


def _set_points(name: str, P: np.ndarray, radius: float, color) -> None:
    """Register the point cloud ``name`` with a single colour, or remove it when ``P`` is empty."""
    ps = _ps()
    if len(P):
        ps.register_point_cloud(name, P, radius=radius, color=tuple(color))
    elif ps.has_point_cloud(name):
        ps.remove_point_cloud(name)


def pick_markers(
    V_src: np.ndarray,
    F_src: np.ndarray,
    V_tgt: np.ndarray,
    F_tgt: np.ndarray,
    path: str | os.PathLike = "markers.txt",
    session: MarkerSession | None = None,
    log: Callable[[str], None] | None = None,
) -> MarkerPicker:
    """Interactive marker picker: registers both meshes side by side and the picking panel.

    Call :func:`show` afterwards (it opens the window with the fixed side camera of
    :func:`screenshot`, the source on the left, the target on the right). Saving writes ``path`` in
    the canonical marker format (:func:`deftransfer.markers.write_markers`, with the confidences of
    accepted proposals); if ``path`` exists and no ``session`` is given, its pairs are loaded so that
    picking continues where it stopped. Proposals to review are put into the session
    (:meth:`~deftransfer.marker_session.MarkerSession.load_proposals`). ``log``, if given, receives
    every message of the panel and every pick as a line of text.

    Returns
    -------
    MarkerPicker
    """
    init()
    V_src, F_src = as_mesh(V_src, F_src, "source")
    V_tgt, F_tgt = as_mesh(V_tgt, F_tgt, "target")
    if session is None:
        session = MarkerSession(V_src.shape[0], V_tgt.shape[0])
        if Path(path).is_file():
            session.load(path)
    _, lay = _side_axes(V_tgt)
    offs = layout_offsets([_box(V_src), _box(V_tgt)], lay)
    for name, V, F, col in (
        (NAME_SOURCE, V_src, F_src, SOURCE_COLOR),
        (NAME_TARGET, V_tgt + offs[1], F_tgt, TARGET_COLOR),
    ):
        m = _register_mesh(name, V, F, color=col)
        m.set_selection_mode("vertices_only")  # a click picks the vertex nearest to the cursor
    picker = MarkerPicker(session, V_src, F_src, V_tgt, F_tgt, offs[1], os.fspath(path), log)
    _callbacks.append(picker)
    # Only the picker's panel (top right): polyscope's own panels would cover the source, and its
    # "Reset View" would replace the side camera by the front view, in which the meshes hide each other.
    ps = _ps()
    ps.set_build_default_gui_panels(False)
    ps.set_right_gui_pane_width(PICKER_PANEL_WIDTH)
    return picker
