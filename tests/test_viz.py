"""Views and their pure helpers (polyscope with the mock backend)."""

from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
import pytest

from _meshes import bend, icosphere
from deftransfer import viz
from deftransfer._checks import InputError
from deftransfer.marker_session import MarkerSession
from deftransfer.markers import read_marker_confidences, read_markers
from deftransfer.transfer import DeformationTransfer


def test_scatter_to_faces():
    vals, faces = np.array([1.0, 3.0, 2.0]), np.array([0, 0, 2])
    assert viz.scatter_to_faces(vals, faces, 4, "max").tolist() == [3.0, 0.0, 2.0, 0.0]
    assert viz.scatter_to_faces(vals, faces, 4, "sum").tolist() == [4.0, 0.0, 2.0, 0.0]
    assert viz.scatter_to_faces(vals, faces, 4, "mean").tolist() == [2.0, 0.0, 2.0, 0.0]
    with pytest.raises(InputError, match="reduce should be"):
        viz.scatter_to_faces(vals, faces, 4, "median")
    with pytest.raises(InputError, match=r"faces should be in 0\.\.1"):
        viz.scatter_to_faces(vals, faces, 3 - 1)
    with pytest.raises(InputError, match="one length"):
        viz.scatter_to_faces(vals, faces[:2], 4)


# ---------------------------------------------------------------------------------------------------
# colours, sampling, layout, camera
# ---------------------------------------------------------------------------------------------------


def test_position_colors_are_smooth_spread_and_far_from_unmatched(sphere):
    V, F = sphere
    C = viz.position_colors(V, F)
    assert C.shape == (len(F), 3) and C.min() >= 0 and C.max() <= 1
    assert np.linalg.norm(C - np.array(viz.UNMATCHED_COLOR), axis=1).min() > 0.2
    # neighbouring faces get close colours, far-apart faces may not: smooth
    from deftransfer.geometry import face_adjacency

    A = face_adjacency(F)
    d_nb = np.linalg.norm(C[A[:, 0]] - C[A[:, 1]], axis=1)
    d_any = np.linalg.norm(C[:, None] - C[None], axis=-1)
    assert np.median(d_nb) < 0.25 * np.median(d_any)
    assert np.ptp(C, axis=0).min() > 0.3  # every channel is used


def test_match_colors_follow_the_source_and_flag_unmatched(sphere):
    V, F = sphere
    m = len(F)
    P = np.c_[np.arange(m - 3), np.arange(m - 3)]  # the last three faces are unmatched on both sides
    P = np.r_[P, [[0, 1]]]  # target face 1 is matched twice
    P_in = P.copy()
    mc = viz.match_colors(V, F, F, P)
    assert np.array_equal(P, P_in)
    C = viz.position_colors(V, F)
    assert np.allclose(mc.target[5], C[5])
    assert np.allclose(mc.target[1], 0.5 * (C[0] + C[1]))
    assert np.allclose(mc.target[-3:], viz.UNMATCHED_COLOR)
    assert np.allclose(mc.source[-3:], viz.UNMATCHED_COLOR)
    assert mc.count_target[1] == 2 and mc.count_target[-1] == 0 and mc.count_source[0] == 2
    with pytest.raises(InputError, match="pairs row 0 refers to target face"):
        viz.match_colors(V, F, F, np.array([[0, m]]))


def test_subsample_is_deterministic_and_bounded():
    a, b = viz.subsample(10_000, 100), viz.subsample(10_000, 100)
    assert np.array_equal(a, b) and len(np.unique(a)) == 100 and np.all(np.diff(a) > 0)
    assert viz.subsample(5, 100).tolist() == [0, 1, 2, 3, 4]


def test_layout_offsets_line_up_without_overlap_on_one_ground(rng):
    boxes = []
    for _ in range(4):
        lo = rng.normal(size=3)
        boxes.append((lo, lo + rng.uniform(0.5, 2, size=3)))
    off = viz.layout_offsets(boxes, axis=2, gap=0.1, up=1)
    assert np.allclose(off[0], 0)
    lo = np.array([b[0] for b in boxes]) + off
    hi = np.array([b[1] for b in boxes]) + off
    assert np.all(lo[1:, 2] > hi[:-1, 2])
    assert np.allclose(lo[:, 1], lo[0, 1])
    mid0 = 0.5 * (lo[:, 0] + hi[:, 0])
    assert np.allclose(mid0, mid0[0])


def _look_at(eye, target, up=(0.0, 1.0, 0.0)):
    f = (target - eye) / np.linalg.norm(target - eye)
    r = np.cross(f, up)
    r /= np.linalg.norm(r)
    u = np.cross(r, f)
    M = np.eye(4)
    M[0, :3], M[1, :3], M[2, :3] = r, u, -f
    M[:3, 3] = -M[:3, :3] @ eye
    return M


@pytest.mark.parametrize("view_dir", [(1.0, 0, 0), (0, 0, -1.0), (1.0, -0.4, 0.3)])
def test_fit_camera_keeps_the_whole_box_in_the_image(view_dir):
    lo, hi = np.array([-0.2, 0.0, -0.6]), np.array([0.2, 0.9, 0.5])
    eye, target = viz.fit_camera(lo, hi, view_dir, fov_deg=45.0, aspect=2.0, margin=1.0)
    assert np.allclose(target, 0.5 * (lo + hi))
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    xy = viz._project(corners, _look_at(eye, target), 45.0, 800.0, 400.0)
    assert np.all(np.isfinite(xy))
    assert np.all((xy[:, 0] >= -1e-6) & (xy[:, 0] <= 800 + 1e-6))
    assert np.all((xy[:, 1] >= -1e-6) & (xy[:, 1] <= 400 + 1e-6))
    # tight: some corner touches the border within a few pixels
    slack = np.min(np.r_[xy[:, 0], 800 - xy[:, 0], xy[:, 1], 400 - xy[:, 1]])
    assert slack < 60
    with pytest.raises(InputError, match="parallel"):
        viz.fit_camera(lo, hi, (0, 1.0, 0))


def test_side_view_puts_the_long_axis_left_to_right():
    lo, hi = np.array([-0.2, 0.0, -1.0]), np.array([0.2, 0.9, 1.0])
    d = viz._side_view_dir(lo, hi)
    assert np.allclose(np.cross(d, [0, 1, 0]), [0, 0, 1])  # right = +z
    assert viz._side_axes(np.array([lo, hi])) == (0, 2)


# ---------------------------------------------------------------------------------------------------
# views, with polyscope's mock backend
# ---------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def ps_dir(tmp_path_factory):
    """Polyscope started once with the mock backend, from an empty folder (to see what it writes)."""
    d = tmp_path_factory.mktemp("polyscope")
    old = os.getcwd()
    os.chdir(d)
    try:
        backend = viz.init("openGL_mock")
    finally:
        os.chdir(old)
    if backend != "openGL_mock":
        pytest.skip(f"polyscope was already started with the {backend} backend in this process")
    return d


@pytest.fixture
def ps(ps_dir):
    import polyscope

    viz.clear()
    yield polyscope
    viz.clear()


def _pair():
    V, F = icosphere(2)
    Vt = V * np.array([1.3, 0.9, 1.1]) + np.array([0.0, 0.0, 3.0])
    P = np.c_[np.arange(len(F)), np.arange(len(F))]
    return V, F, Vt, F, P


def test_show_meshes_registers_meshes_and_markers(ps):
    V, F, Vt, Ft, _ = _pair()
    M = np.array([[0, 0], [5, 5], [40, 40]])
    offs = viz.show_meshes(V, F, Vt, Ft, markers=M, V_src_deformed=Vt)
    for name in (viz.NAME_SOURCE, viz.NAME_TARGET, viz.NAME_DEFORMED):
        assert ps.has_surface_mesh(name)
    for name in (viz.NAME_SOURCE_MARKERS, viz.NAME_TARGET_MARKERS, viz.NAME_DEFORMED_MARKERS):
        assert ps.has_point_cloud(name)
    assert ps.get_point_cloud(viz.NAME_TARGET_MARKERS).n_points() == 3
    assert np.allclose(offs[viz.NAME_SOURCE], 0)
    viz.show(frames=2)  # the label overlay runs
    viz.clear()
    viz.show_meshes(V, F, Vt, Ft)
    assert ps.has_surface_mesh(viz.NAME_TARGET) and not ps.has_point_cloud(viz.NAME_SOURCE_MARKERS)


def test_show_matches_registers_colours_and_counts(ps):
    V, F, Vt, Ft, P = _pair()
    mc = viz.show_matches(V, F, Vt, Ft, P[:-10])
    assert ps.has_surface_mesh(viz.NAME_SOURCE) and ps.has_surface_mesh(viz.NAME_TARGET)
    assert (mc.count_target == 0).sum() == 10
    assert np.allclose(mc.target[-10:], viz.UNMATCHED_COLOR)


def _cap_and_sphere():
    """A unit sphere and its cap facing +z, the cap moved by a similarity: (V_cap, F_cap, V, F, the
    cap's vertices in the sphere)."""
    V, F = icosphere(3, radii=(1.0, 1.0, 1.0))
    keep = V[:, 2] > 0.5
    Fc = F[np.all(keep[F], axis=1)]
    used = np.unique(Fc)
    new = np.full(len(V), -1)
    new[used] = np.arange(len(used))
    a = np.radians(30.0)
    R = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    return 0.2 * V[used] @ R.T + [5.0, -1.0, 2.0], new[Fc], V, F, used


def test_part_frame_brings_a_part_to_the_wholes_scale_and_faces_it():
    Vc, Fc, V, F, used = _cap_and_sphere()
    pf = viz.part_frame(Vc, Fc, V, F, Vc, V[used])
    assert pf.part == "source" and np.allclose(pf.apply(Vc), V[used], atol=1e-9)
    assert np.array_equal(pf.view_dir, [0.0, 0.0, -1.0]) and pf.layout_axis == 0  # seen from the front
    pt = viz.part_frame(V, F, Vc, Fc, V[used], Vc)  # the other way round: the target is the part
    assert pt.part == "target" and np.allclose(pt.apply(Vc), V[used], atol=1e-9)
    assert np.array_equal(pt.view_dir, [0.0, 0.0, -1.0])
    V2, F2, Vt, Ft, _ = _pair()  # two whole shapes: nothing to frame
    assert viz.part_frame(V2, F2, Vt, Ft, V2, Vt) is None


def test_show_meshes_frames_a_part_from_the_front(ps):
    """The sphere and its cap (the cap as the target): the cap is drawn at the sphere's scale beside it,
    both moved along the layout axis only (the cap at its height on the sphere), and the camera looks
    at it; the next scene is seen from the side."""
    Vc, Fc, V, F, used = _cap_and_sphere()
    M = np.c_[used[::7], np.arange(0, len(used), 7)]
    offs = viz.show_meshes(V, F, Vc, Fc, markers=M)
    assert np.allclose(offs[viz.NAME_TARGET][1:], 0.0) and offs[viz.NAME_TARGET][0] != 0
    viz.show(frames=1)
    assert np.allclose(ps.get_view_camera_parameters().get_look_dir(), [0, 0, -1], atol=1e-6)
    viz.clear()
    viz.show_transforms(V, F, bend(V))
    viz.show(frames=1)
    lo, hi = (np.asarray(b) for b in ps.get_bounding_box())
    assert np.allclose(ps.get_view_camera_parameters().get_look_dir(), viz._side_view_dir(lo, hi), atol=1e-6)


def test_show_transforms_with_and_without_a_target(ps):
    V, F, Vt, Ft, P = _pair()
    X = bend(V)
    ft = viz.show_transforms(V, F, X, max_vectors=50)
    assert ps.has_surface_mesh(viz.NAME_SOURCE_POSE) and not ps.has_surface_mesh(viz.NAME_TARGET_POSE)
    assert ft.S.shape == (len(F), 3, 3)
    viz.clear()
    Y = DeformationTransfer(V, F, Vt, Ft, P).transfer(X)
    viz.show_transforms(V, F, X, Vt, Ft, Y, P)
    assert ps.has_surface_mesh(viz.NAME_TARGET_POSE)
    with pytest.raises(InputError, match="give all of V_tgt, F_tgt, V_tgt_def and pairs, or none"):
        viz.show_transforms(V, F, X, Vt, Ft)


def test_play_sequence_moves_the_meshes(ps):
    V, F, Vt, Ft, _ = _pair()
    frames_s = np.stack([V + 0.1 * t for t in range(4)])
    frames_t = np.stack([Vt + 0.2 * t for t in range(4)])
    player = viz.play_sequence(Ft, frames_t, F, frames_s)
    assert player.n_frames == 4
    assert player.set_frame(6) == 2
    viz.show(frames=2)  # the slider runs
    with pytest.raises(InputError, match="frames_src has 3 frames but frames_tgt has 4"):
        viz.play_sequence(Ft, frames_t, F, frames_s[:3])


def test_pick_markers_turns_picks_into_pairs_and_saves(ps, tmp_path):
    V, F, Vt, Ft, _ = _pair()
    path = tmp_path / "picked.txt"
    picker = viz.pick_markers(V, F, Vt, Ft, path)
    assert picker.handle_pick(viz.NAME_SOURCE, "vertex", 7) is None
    assert ps.has_point_cloud("pending pick")
    assert picker.handle_pick(viz.NAME_TARGET, "face", 0, bary=np.array([0.0, 1.0, 0.0])) == (7, F[0, 1])
    assert ps.has_point_cloud(viz.NAME_TARGET_MARKERS) and not ps.has_point_cloud("pending pick")
    # a position on the (shifted) target maps back to the nearest target vertex
    picker.handle_pick(viz.NAME_TARGET, "edge", 0, position=Vt[12] + picker.offset)
    assert picker.session.pending_target == 12
    picker.handle_pick(viz.NAME_SOURCE, "vertex", 7)  # already used: a message, no exception
    assert "already in pair 0" in picker.message
    assert picker.handle_pick("something else", "vertex", 0) is None
    picker.save()
    assert read_markers(path).tolist() == [[7, int(F[0, 1])]]
    viz.show(frames=2)  # the panel runs
    viz.clear()
    again = viz.pick_markers(V, F, Vt, Ft, path)  # continues from the file
    assert again.session.pairs == [(7, int(F[0, 1]))]


def test_picker_reviews_proposals_coloured_by_confidence(ps, tmp_path):
    V, F, Vt, Ft, _ = _pair()
    s = MarkerSession(len(V), len(Vt))
    s.propose([[1, 2], [3, 4], [5, 6]], [0.9, 0.2, np.nan])
    picker = viz.pick_markers(V, F, Vt, Ft, tmp_path / "m.txt", s)
    pc = ps.get_point_cloud(viz.NAME_PROPOSED_TARGET)
    assert pc.n_points() == 3 and ps.has_curve_network(viz.NAME_PROPOSED_LINKS)
    assert ps.get_point_cloud(viz.NAME_CURRENT).n_points() == 2
    c = viz.confidence_colors(np.array([0.9, 0.2, np.nan]))
    assert c[0, 1] > c[0, 0] and c[1, 0] > c[1, 1]  # confident: green; doubtful: red
    assert np.allclose(c[2], viz.NO_CONFIDENCE_COLOR)
    picker.handle_pick(viz.NAME_PROPOSED_SOURCE, "", 2)  # a click on a proposed point reviews it
    assert s.current == 2
    picker.review("next")
    assert s.current == 0
    picker.review("accept")
    assert s.pairs == [(1, 2)] and "accepted 1 ↔ 2" in picker.message
    picker.review("reject")
    assert [q[:2] for q in s.proposals] == [(5, 6)]
    picker.min_confidence = 0.5
    picker.review("accept all")
    assert "accepted 0 proposals" in picker.message  # NaN is not ≥ 0.5
    picker._do("undo")  # the rejection
    assert len(s.proposals) == 2
    picker._do("save")
    assert read_markers(tmp_path / "m.txt").tolist() == [[1, 2]]
    assert read_marker_confidences(tmp_path / "m.txt").tolist() == [0.9]
    s.accept_all()
    picker.refresh()
    assert not ps.has_point_cloud(viz.NAME_PROPOSED_SOURCE) and not ps.has_curve_network(
        viz.NAME_PROPOSED_LINKS
    )
    viz.show(frames=2)  # the panel, the keys and the selection run
    d = np.asarray(ps.get_view_camera_parameters().get_look_dir())
    picker._do("other side")  # the same side camera, from the other side
    assert np.allclose(ps.get_view_camera_parameters().get_look_dir(), -d, atol=1e-6)
    picker._do("other side")
    assert np.allclose(ps.get_view_camera_parameters().get_look_dir(), d, atol=1e-6)


def test_show_uses_the_fixed_side_camera_of_the_screenshots(ps):
    V, F, Vt, Ft, _ = _pair()
    viz.show_meshes(V, F, Vt, Ft)
    viz.show(frames=1)
    lo, hi = (np.asarray(b) for b in ps.get_bounding_box())
    eye, _ = viz.fit_camera(lo, hi, viz._side_view_dir(lo, hi), aspect=16 / 9)
    cam = ps.get_view_camera_parameters()
    assert np.allclose(cam.get_position(), eye, rtol=1e-5, atol=1e-6)
    assert np.allclose(cam.get_up_dir(), [0, 1, 0], atol=1e-6)
    # the view looks across the layout axis: the two meshes are side by side on the screen
    _, lay = viz._side_axes(Vt)
    assert abs(cam.get_look_dir()[lay]) < 1e-6 and tuple(ps.get_window_size()) == viz.WINDOW_SIZE


def test_no_preferences_file_is_written(ps, ps_dir):
    viz.show_meshes(*_pair()[:4])
    viz.show(frames=1)
    assert not (ps_dir / ".polyscope.ini").exists() and not (ps_dir / "imgui.ini").exists()


def test_screenshot_with_the_mock_backend(ps, tmp_path):
    V, F, Vt, Ft, P = _pair()
    viz.show_matches(V, F, Vt, Ft, P)
    out = viz.screenshot(tmp_path / "shot.png", size=(320, 200), ssaa=1)
    if not out.exists():
        pytest.skip("the mock backend does not write screenshots")
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_importing_the_toolkit_does_not_import_polyscope():
    code = (
        "import sys, deftransfer.viz, deftransfer.cli, deftransfer.correspondence, deftransfer.transfer;"
        "sys.exit('polyscope' in sys.modules)"
    )
    assert subprocess.run([sys.executable, "-c", code]).returncode == 0


def test_render_returns_an_image(ps):
    viz.show_meshes(*_pair()[:4])
    img = viz.render(size=(160, 120), ssaa=1)
    assert img.dtype == np.uint8 and img.ndim == 3 and img.shape[2] == 4


def test_screenshot_refuses_a_missing_folder(ps, tmp_path):
    viz.show_meshes(*_pair()[:4])
    with pytest.raises(InputError, match="folder .* does not exist"):
        viz.screenshot(tmp_path / "nope" / "x.png")


# ---------------------------------------------------------------------------------------------------
# the `view` and `pick` subcommands (in this process polyscope runs the mock backend)
# ---------------------------------------------------------------------------------------------------


@pytest.fixture
def files(tmp_path):
    from deftransfer.io import save_correspondence, write_mesh
    from deftransfer.markers import write_markers

    V, F, Vt, Ft, P = _pair()
    write_mesh(tmp_path / "src.obj", V, F)
    write_mesh(tmp_path / "tgt.obj", Vt, Ft)
    write_mesh(tmp_path / "pose.obj", bend(V), F)
    save_correspondence(tmp_path / "c.npz", V, F, Vt, Ft, P, {"method": "test"})
    write_markers(tmp_path / "m.txt", np.array([[0, 0], [10, 10], [40, 40], [100, 100]]))
    return tmp_path


def _cli(*args):
    from deftransfer.cli import main

    return main([str(a) for a in args])


def test_cli_view_screenshots(ps, files, capsys):
    d = files
    assert (
        _cli(
            "view",
            "meshes",
            d / "src.obj",
            d / "tgt.obj",
            "--markers",
            d / "m.txt",
            "--screenshot",
            d / "a.png",
        )
        == 0
    )
    assert ps.has_point_cloud(viz.NAME_TARGET_MARKERS)
    viz.clear()
    assert _cli("view", "matches", d / "c.npz", "--screenshot", d / "b.png", "--size", "320x200") == 0
    assert ps.has_surface_mesh(viz.NAME_TARGET)
    viz.clear()
    assert _cli("view", "transforms", d / "c.npz", d / "pose.obj", "--screenshot", d / "c.png") == 0
    assert ps.has_surface_mesh(viz.NAME_TARGET_POSE)
    viz.clear()
    assert (
        _cli("view", "transforms", d / "c.npz", d / "pose.obj", "--no-transfer", "--screenshot", d / "d.png")
        == 0
    )
    assert not ps.has_surface_mesh(viz.NAME_TARGET_POSE)
    assert "wrote" in capsys.readouterr().err


def test_cli_view_errors(ps, files, capsys):
    d = files
    assert (
        _cli("view", "meshes", d / "src.obj", d / "tgt.obj", "--deformed", "--screenshot", d / "a.png") == 2
    )
    assert "--deformed needs --markers FILE" in capsys.readouterr().err
    assert _cli("view", "matches", d / "c.npz", "--screenshot", d / "no" / "b.png") == 2
    assert "does not exist" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        _cli("view", "matches", d / "c.npz", "--size", "big")
    assert "expected WIDTHxHEIGHT" in capsys.readouterr().err
    # interactive views need a window; polyscope runs headless (mock) here
    assert _cli("view", "play", d / "c.npz", d / "pose.obj") == 2
    assert "no display" in capsys.readouterr().err
    assert _cli("pick", d / "src.obj", d / "tgt.obj", "-o", d / "picked.txt", "--markers", d / "m.txt") == 2
    assert "no display" in capsys.readouterr().err


def test_interactive_views_need_a_display_before_polyscope_starts(monkeypatch):
    code = (
        "import sys; from deftransfer import viz\n"
        "try:\n    viz.init()\nexcept viz.ViewerError as e:\n    print(e); sys.exit(3)\n"
    )
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    if sys.platform in ("darwin", "win32"):
        pytest.skip("a window can always be opened here")
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True)
    assert out.returncode == 3 and "no display" in out.stdout


# ---------------------------------------------------------------------------------------------------
# the picker in a real window: Xvfb, scripted clicks and keys (xdotool)
# ---------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def x_display():
    """A virtual X display (Xvfb) for a real window; skipped without Xvfb and xdotool."""
    import shutil

    if not (shutil.which("Xvfb") and shutil.which("xdotool")):
        pytest.skip("needs Xvfb and xdotool (Debian packages xvfb, xdotool; `make test` installs them)")
    r, w = os.pipe()
    xvfb = subprocess.Popen(
        ["Xvfb", "-displayfd", str(w), "-screen", "0", "1600x1000x24", "-nolisten", "tcp"],
        pass_fds=(w,),
        stderr=subprocess.DEVNULL,
    )
    os.close(w)
    with os.fdopen(r) as f:
        number = f.readline().strip()
    if not number:  # the tools are here, so a display that does not come up is a failure, not a skip
        xvfb.kill()
        pytest.fail("Xvfb is installed but did not start a display")
    yield f":{number}"
    xvfb.terminate()
    xvfb.wait(10)


def _xdotool(display, *args) -> str:
    out = subprocess.run(
        ["xdotool", *map(str, args)], env={**os.environ, "DISPLAY": display}, capture_output=True, text=True
    )
    return out.stdout.strip()


def _screen_points(P, eye, target, size, fov_deg=45.0):
    """Pixel coordinates (x right, y down) and depths of points seen by a pinhole camera at ``eye``
    looking at ``target`` with y up: the projection a window of ``size`` shows."""
    f = (target - eye) / np.linalg.norm(target - eye)
    r = np.cross(f, [0.0, 1.0, 0.0])
    r /= np.linalg.norm(r)
    u = np.cross(r, f)
    rel = P - eye
    depth = rel @ f
    t = np.tan(np.radians(fov_deg) / 2)
    w, h = size
    x = (0.5 + 0.5 * (rel @ r) / (depth * t * w / h)) * w
    y = (0.5 - 0.5 * (rel @ u) / (depth * t)) * h
    return np.c_[x, y], depth


def _vertex_to_click(V, F, eye, target, size, x_range):
    """A vertex of a convex mesh that faces the camera, inside the columns ``x_range`` and the lower
    half of the window (away from the panel), and at least 10 pixels from every other vertex on the
    screen; returns it and its pixel."""
    xy, _ = _screen_points(V, eye, target, size)
    N = np.zeros_like(V)
    n = np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])
    for k in range(3):
        np.add.at(N, F[:, k], n)
    to_eye = eye - V
    facing = np.einsum("ij,ij->i", N, to_eye) / (np.linalg.norm(N, axis=1) * np.linalg.norm(to_eye, axis=1))
    d = np.linalg.norm(xy[:, None] - xy[None], axis=-1)
    np.fill_diagonal(d, np.inf)
    ok = (facing > 0.5) & (xy[:, 0] > x_range[0]) & (xy[:, 0] < x_range[1]) & (xy[:, 1] > 0.5 * size[1])
    ok &= xy[:, 1] < 0.9 * size[1]
    gap = np.where(ok, d.min(axis=1), -1.0)
    v = int(np.argmax(gap))
    assert gap[v] >= 10.0, "no well-separated vertex to click"
    return v, np.round(xy[v]).astype(int)


@pytest.mark.slow
def test_picker_window_picks_the_vertex_under_the_cursor(x_display, tmp_path):
    """``deftransfer pick`` in a real window: a click on each mesh picks the vertex under the cursor
    (found by projecting with the known fixed side camera), keys accept and reject proposals, Ctrl+S
    saves the accepted proposal with its confidence and the clicked pair without one."""
    from deftransfer.io import write_mesh
    from deftransfer.markers import write_markers

    V, F = icosphere(2, (0.45, 0.6, 1.0))  # convex, long along z: side by side along z, seen along x
    V = V + [0.0, 0.6, 0.0]
    Vt, Ft = icosphere(3, (0.5, 0.8, 1.3))
    Vt = Vt + [0.0, 0.8, 0.0]
    write_mesh(tmp_path / "src.obj", V, F)
    write_mesh(tmp_path / "tgt.obj", Vt, Ft)
    write_markers(tmp_path / "proposed.txt", [[0, 0], [5, 7], [10, 40]], [0.9, 0.3, np.nan])
    # the known camera: the layout of the picker and the screenshots' camera for the window size
    _, lay = viz._side_axes(Vt)
    off = viz.layout_offsets([viz._box(V), viz._box(Vt)], lay)[1]
    Vt_shown = Vt + off
    lo, hi = np.minimum(V.min(0), Vt_shown.min(0)), np.maximum(V.max(0), Vt_shown.max(0))
    size = viz.WINDOW_SIZE
    eye, target = viz.fit_camera(lo, hi, viz._side_view_dir(lo, hi), aspect=size[0] / size[1])
    panel_x = size[0] - viz.PICKER_PANEL_WIDTH - 20
    vs, xy_s = _vertex_to_click(V, F, eye, target, size, (20, panel_x))
    vt, xy_t = _vertex_to_click(Vt_shown, Ft, eye, target, size, (xy_s[0] + 50, size[0] - 20))

    out = tmp_path / "picked.txt"
    env = {**os.environ, "DISPLAY": x_display}
    cmd = [sys.executable, "-m", "deftransfer", "pick", tmp_path / "src.obj", tmp_path / "tgt.obj"]
    cmd += ["-o", out, "--markers", tmp_path / "proposed.txt"]
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    log = _LineReader(proc)
    try:
        # the first frame is drawn; a picker that exits before (a crash, no OpenGL under Xvfb) fails here
        first_frame = log.wait_for("pick a vertex on the source or on the target")
        assert first_frame, f"the picker exited before its first frame (exit {proc.wait(20)}): {log.lines}"
        wid = _xdotool(x_display, "search", "--onlyvisible", "--name", "^deftransfer$").split()[0]
        _xdotool(x_display, "windowfocus", "--sync", wid)
        for (x, y), side in ((xy_s, "source"), (xy_t, "target")):
            _xdotool(x_display, "mousemove", "--window", wid, x, y)
            _xdotool(x_display, "click", "1")
            assert log.wait_for(f"picked {side} vertex" if side == "source" else "pair 0:"), log.lines
        assert log.lines[-2:] == [f"picked source vertex {vs}", f"pair 0: {vs} ↔ {vt}"]
        for key, line in (("a", "accepted 0 ↔ 0"), ("r", "rejected 5 ↔ 7"), ("ctrl+s", "saved 2 pairs")):
            _xdotool(x_display, "key", key)
            assert log.wait_for(line), log.lines
    finally:
        proc.terminate()
        proc.wait(20)
    assert read_markers(out).tolist() == [[vs, vt], [0, 0]]
    assert np.array_equal(read_marker_confidences(out), [np.nan, 0.9], equal_nan=True)


class _LineReader:
    """Collects the stderr lines of a process in a thread; :meth:`wait_for` waits for one."""

    def __init__(self, proc):
        import threading

        self.lines: list[str] = []
        self.ended = False
        self._new = threading.Condition()
        threading.Thread(target=self._read, args=(proc.stderr,), daemon=True).start()

    def _read(self, stream):
        for line in stream:
            with self._new:
                self.lines.append(line.rstrip("\n"))
                self._new.notify_all()
        with self._new:
            self.ended = True
            self._new.notify_all()

    def wait_for(self, text: str, timeout: float = 60.0) -> bool:
        """Wait for a line holding ``text``; False if the process ends first. Fails after ``timeout``."""
        with self._new:
            ok = self._new.wait_for(lambda: self.ended or any(text in x for x in self.lines), timeout)
            assert ok, f"no line with {text!r} within {timeout} s; got {self.lines}"
            return any(text in x for x in self.lines)
