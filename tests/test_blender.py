"""The add-on's operators, run headless in Blender as a Python module, against the Python API.

Meshes are made with ``from_pydata``; every operator's result is compared with what
:func:`deftransfer.workflows.correspond.correspond_meshes` and
:class:`deftransfer.transfer.DeformationTransfer` give on the same arrays (Blender keeps float32, so
positions agree to 1e-5 of the diagonal, pairs exactly). Bad input must be one error and leave the
objects as they were.
"""

from __future__ import annotations

import numpy as np
import pytest

bpy = pytest.importorskip(
    "bpy",
    reason="Blender as a Python module (bpy) is not installed: pip install -e '.[blender]' (Python 3.11)",
)

from _blender import (  # noqa: E402
    add_shape_keys,
    animate_keys,
    diagonal,
    evaluated,
    fresh_scene,
    key_positions,
    make_object,
    mesh_positions,
)
from _meshes import bend, icosphere  # noqa: E402
from deftransfer.blender import operators  # noqa: E402
from deftransfer.blender.pointcache import read_pc2  # noqa: E402
from deftransfer.io import load_correspondence  # noqa: E402
from deftransfer.options import CorrespondOptions, TransferOptions  # noqa: E402
from deftransfer.transfer import DeformationTransfer  # noqa: E402
from deftransfer.workflows.correspond import correspond_meshes  # noqa: E402

TOL = 1e-5  # of the bounding-box diagonal: float32 positions
MARKERS = np.arange(0, 162, 17)


def _f32(V):
    return np.asarray(V, np.float32).astype(np.float64)


def _poses(Vs):
    return np.stack([bend(Vs, 0.4), bend(Vs, -0.3), Vs * [1.0, 1.2, 0.9]])


@pytest.fixture
def scene(tmp_path):
    fresh_scene()
    yield bpy.context.scene


@pytest.fixture
def pair(scene):
    """Source and target ellipsoids with marker vertex groups and three source shape keys."""
    Vs, Fs = icosphere(2, (1.0, 0.8, 0.6))
    Vt, Ft = icosphere(2, (1.1, 0.75, 0.6))
    src = make_object("Src", Vs, Fs, select=True)
    tgt = make_object("Tgt", Vt, Ft, select=True, active=True)
    for i in MARKERS:
        for ob in (src, tgt):
            ob.vertex_groups.new(name=f"mk.{i}").add([int(i)], 1.0, "REPLACE")
    add_shape_keys(src, ["bend", "unbend", "squash"], _poses(Vs))
    return src, tgt, (Vs, Fs, Vt, Ft)


def _api_transfer(corr_path, X, options=None):
    c = load_correspondence(corr_path)
    return DeformationTransfer(
        c.V_src, c.F_src, c.V_tgt, c.F_tgt, c.pairs, options or TransferOptions()
    ).transfer(X)


def _snapshot(ob):
    keys = ob.data.shape_keys
    return (
        mesh_positions(ob).tobytes(),
        None if keys is None else [(k.name, key_positions(ob, k.name).tobytes()) for k in keys.key_blocks],
        [m.name for m in ob.modifiers],
        dict(ob.items()) if hasattr(ob, "items") else {},
    )


def test_correspond_writes_the_api_pairs_and_remembers_the_file(pair, tmp_path):
    src, tgt, (Vs, Fs, Vt, Ft) = pair
    path = tmp_path / "c.npz"
    assert bpy.ops.deftransfer.correspond(markers="groups:mk.", correspondence=str(path)) == {"FINISHED"}
    assert tgt[operators.CORRESPONDENCE_PROPERTY] == str(path)
    c = load_correspondence(path)
    meshes = (_f32(Vs), Fs, _f32(Vt), Ft)
    assert all(np.array_equal(a, b) for a, b in zip((c.V_src, c.F_src, c.V_tgt, c.F_tgt), meshes))
    api = correspond_meshes(meshes, CorrespondOptions(markers=np.c_[MARKERS, MARKERS]))
    assert np.array_equal(c.pairs, api.pairs)


def test_transfer_shape_keys_matches_the_api(pair, tmp_path):
    src, tgt, (Vs, Fs, Vt, Ft) = pair
    bpy.ops.deftransfer.correspond(
        source="Src", target="Tgt", markers="groups:mk.", correspondence=str(tmp_path / "c.npz")
    )
    assert bpy.ops.deftransfer.transfer_shape_keys(source="Src", target="Tgt") == {"FINISHED"}
    keys = tgt.data.shape_keys
    assert [k.name for k in keys.key_blocks] == ["Basis", "bend", "unbend", "squash"]
    assert np.array_equal(key_positions(tgt, "Basis"), _f32(Vt))
    Y = _api_transfer(tmp_path / "c.npz", _f32(_poses(Vs)))
    for k, name in enumerate(("bend", "unbend", "squash")):
        assert keys.key_blocks[name].relative_key == keys.reference_key and keys.key_blocks[name].value == 0
        err = np.abs(key_positions(tgt, name) - Y[k]).max() / diagonal(Vt)
        assert err < TOL, (name, err)
    assert np.abs(Y[0] - Vt).max() / diagonal(Vt) > 0.05  # the keys do move
    assert np.array_equal(evaluated(tgt), _f32(Vt))  # ... once dialled in: the new keys are at 0


def test_existing_keys_are_replaced_and_others_kept(pair, tmp_path):
    src, tgt, (Vs, Fs, Vt, Ft) = pair
    add_shape_keys(tgt, ["squash", "mine"], np.stack([Vt * 3, Vt * 2]))
    tgt.data.shape_keys.key_blocks["squash"].value = 0.5
    bpy.ops.deftransfer.correspond(markers="groups:mk.", correspondence=str(tmp_path / "c.npz"))
    bpy.ops.deftransfer.transfer_shape_keys()
    names = [k.name for k in tgt.data.shape_keys.key_blocks]
    assert names == ["Basis", "squash", "mine", "bend", "unbend"]
    assert tgt.data.shape_keys.key_blocks["squash"].value == 0.5
    assert np.array_equal(key_positions(tgt, "mine"), _f32(Vt * 2))
    Y = _api_transfer(tmp_path / "c.npz", _f32(_poses(Vs)))
    assert np.abs(key_positions(tgt, "squash") - Y[2]).max() / diagonal(Vt) < TOL


def test_selection_is_the_default_source_and_target(pair, tmp_path):
    src, tgt, _ = pair
    bpy.ops.deftransfer.correspond(markers="groups:mk.", correspondence=str(tmp_path / "c.npz"))
    assert load_correspondence(tmp_path / "c.npz").V_src.shape[0] == len(src.data.vertices)
    make_object("Other", *icosphere(1), select=True)
    with pytest.raises(RuntimeError, match=r"no source: give source=NAME .*\(2 other objects are selected\)"):
        bpy.ops.deftransfer.transfer_shape_keys()


def _cylinder(n=12, rings=6, radius=1.0, height=2.0):
    """Quads around, an n-gon cap at each end."""
    a = 2 * np.pi * np.arange(n) / n
    V = np.concatenate(
        [np.c_[radius * np.cos(a), radius * np.sin(a), np.full(n, z)] for z in np.linspace(0, height, rings)]
    )
    faces = [
        [r * n + i, r * n + (i + 1) % n, (r + 1) * n + (i + 1) % n, (r + 1) * n + i]
        for r in range(rings - 1)
        for i in range(n)
    ]
    faces += [list(range(n))[::-1], list(range((rings - 1) * n, rings * n))]
    return V, faces


def test_ngon_target_keeps_its_faces(scene, tmp_path):
    Vs, Fq = _cylinder()
    Vt = Vs * [1.3, 0.8, 1.1]
    src = make_object("Src", Vs, Fq)
    tgt = make_object("Tgt", Vt, Fq)
    idx = [0, 3, 6, 9, 30, 33, 36, 39, 60, 64, 68]
    for i in idx:
        for ob in (src, tgt):
            ob.vertex_groups.new(name=f"mk.{i}").add([i], 1.0, "REPLACE")
    X = np.stack([bend(Vs * 0.5, 0.8) * 2, Vs + [0, 0, 0.3] * (Vs[:, 2:] / 2)])
    add_shape_keys(src, ["a", "b"], X)
    c = str(tmp_path / "c.npz")
    bpy.ops.deftransfer.correspond(source="Src", target="Tgt", markers="groups:mk.", correspondence=c)
    bpy.ops.deftransfer.transfer_shape_keys(source="Src", target="Tgt")
    assert len(tgt.data.polygons) == len(Fq) and max(len(p.vertices) for p in tgt.data.polygons) == 12
    stored = load_correspondence(c)
    assert stored.F_tgt.shape[0] == 2 * 12 * 5 + 2 * 10  # the quads and the caps as triangles
    Y = _api_transfer(c, _f32(X))
    for k, name in enumerate("ab"):
        assert np.abs(key_positions(tgt, name) - Y[k]).max() / diagonal(Vt) < TOL


@pytest.fixture
def corresponded(pair, tmp_path):
    src, tgt, meshes = pair
    c = str(tmp_path / "c.npz")
    bpy.ops.deftransfer.correspond(markers="groups:mk.", correspondence=c)
    return src, tgt, meshes, c


def _replace_target(tgt, V, F):
    me = bpy.data.meshes.new("edited")
    me.from_pydata(np.asarray(V).tolist(), [], np.asarray(F).tolist())
    tgt.data = me


@pytest.mark.parametrize(
    "spoil, message",
    [
        (
            lambda tgt, c, m: _replace_target(tgt, *icosphere(1)),
            "it has 42 vertices, the correspondence's target 162",
        ),
        (lambda tgt, c, m: _replace_target(tgt, m[2], np.zeros((0, 3), int)), "'Tgt' has no faces"),
        (lambda tgt, c, m: tgt.__setitem__(operators.CORRESPONDENCE_PROPERTY, c + ".gone"), "no such file"),
        (
            lambda tgt, c, m: tgt.data.vertices[7].co.__setitem__(2, 0.9),
            r"vertex 7\); the mesh was edited since",
        ),
        (
            lambda tgt, c, m: _replace_target(tgt, m[2][:, [0, 2, 1]] * [1, -1, 1], m[3]),
            r"target 'Tgt' is the target mesh .* turned from Y-up to Z-up .*scene.deftransfer.axes = 'Y_UP'",
        ),
    ],
    ids=["vertex count", "no faces", "missing file", "edited", "y-up"],
)
def test_bad_input_is_one_error_and_changes_nothing(corresponded, spoil, message):
    src, tgt, meshes, c = corresponded
    spoil(tgt, c, meshes)
    before = (_snapshot(src), _snapshot(tgt))
    for op in (bpy.ops.deftransfer.transfer_shape_keys, bpy.ops.deftransfer.transfer_animation):
        with pytest.raises(RuntimeError, match=message) as info:
            op(
                source="Src",
                target="Tgt",
                **({"frame_start": 1, "frame_end": 2} if "animation" in str(op) else {}),
            )
        assert len(str(info.value).strip().splitlines()) == 1
    assert (_snapshot(src), _snapshot(tgt)) == before


def _y_up_import(V):
    """What Blender's importers make of a Y-up file's positions: (x, y, z) → (x, −z, y)."""
    return np.c_[V[..., 0], -V[..., 2], V[..., 1]].reshape(np.shape(V))


def test_y_up_meshes_named_and_converted(corresponded, tmp_path):
    src, tgt, (Vs, Fs, Vt, Ft), c = corresponded
    for ob in (src, tgt):
        bpy.data.objects.remove(ob)
    src = make_object("Src", _y_up_import(Vs), Fs)  # both meshes as imported from Y-up files
    add_shape_keys(src, ["bend", "unbend", "squash"], np.stack([_y_up_import(P) for P in _poses(Vs)]))
    tgt = make_object("Tgt", _y_up_import(Vt), Ft)
    before = _snapshot(tgt)
    with pytest.raises(RuntimeError, match=r"source 'Src' is .* turned from Y-up to Z-up .*axes = 'Y_UP'"):
        bpy.ops.deftransfer.transfer_shape_keys(source="Src", target="Tgt", correspondence=c)
    assert _snapshot(tgt) == before
    bpy.context.scene.deftransfer.axes = "Y_UP"
    bpy.ops.deftransfer.transfer_shape_keys(source="Src", target="Tgt", correspondence=c)
    Y = _api_transfer(c, _f32(_poses(Vs)))
    for k, name in enumerate(("bend", "unbend", "squash")):
        assert np.abs(key_positions(tgt, name) - _y_up_import(Y[k])).max() / diagonal(Vt) < TOL


def test_transfer_animation_plays_the_api_transfer_and_survives_reload(corresponded, tmp_path):
    src, tgt, (Vs, Fs, Vt, Ft), c = corresponded
    bpy.ops.wm.save_as_mainfile(filepath=str(tmp_path / "scene.blend"))
    src, tgt = bpy.data.objects["Src"], bpy.data.objects["Tgt"]
    animate_keys(src, ["bend", "unbend", "squash"], first_frame=2)
    twist = src.modifiers.new("twist", "SIMPLE_DEFORM")  # a modifier on top of the keys
    twist.deform_method, twist.angle = "TWIST", 0.5
    sources = {f: evaluated(src, f) for f in (2, 3, 4)}
    assert bpy.ops.deftransfer.transfer_animation(source="Src", target="Tgt", frame_start=2, frame_end=4) == {
        "FINISHED"
    }
    mod = tgt.modifiers[0]
    assert (mod.type, mod.cache_format, mod.filepath) == ("MESH_CACHE", "PC2", "//Tgt.deftransfer.pc2")
    assert read_pc2(tmp_path / "Tgt.deftransfer.pc2").frames.shape == (3, 162, 3)
    Y = _api_transfer(c, np.stack(list(sources.values())))
    bpy.ops.wm.save_mainfile()
    bpy.ops.wm.read_factory_settings(use_empty=True)
    bpy.ops.wm.open_mainfile(filepath=str(tmp_path / "scene.blend"))
    tgt = bpy.data.objects["Tgt"]
    for k, f in enumerate(sources):
        err = np.abs(evaluated(tgt, f) - Y[k]).max() / diagonal(Vt)
        assert err < TOL, (f, err)
    assert np.abs(Y[1] - Vt).max() / diagonal(Vt) > 0.05


def test_a_topology_changing_modifier_is_refused(corresponded):
    src, tgt, _, _ = corresponded
    src.modifiers.new("subd", "SUBSURF")
    with pytest.raises(
        RuntimeError,
        match=r"evaluated at frame 1 has \d+ vertices, its mesh 162: a modifier changes its topology",
    ):
        bpy.ops.deftransfer.transfer_animation(source="Src", target="Tgt", frame_start=1, frame_end=1)
    assert len(tgt.modifiers) == 0


def test_regions_from_the_panel_reach_the_solve(corresponded):
    src, tgt, (Vs, Fs, Vt, Ft), c = corresponded
    held = np.arange(0, 40)
    tgt.vertex_groups.new(name="hold").add(held.tolist(), 1.0, "REPLACE")
    bpy.context.scene.deftransfer.pin = "hold"
    bpy.ops.deftransfer.transfer_shape_keys(source="Src", target="Tgt")
    assert np.abs(key_positions(tgt, "bend")[held] - _f32(Vt)[held]).max() < 1e-6
    from deftransfer.options import Regions

    stored = load_correspondence(c)
    Y = DeformationTransfer(
        stored.V_src, stored.F_src, stored.V_tgt, stored.F_tgt, stored.pairs, None, Regions(pin=held)
    ).transfer(_f32(_poses(Vs)))
    assert np.abs(key_positions(tgt, "bend") - Y[0]).max() / diagonal(Vt) < TOL


def test_progress_reaches_its_end(corresponded, monkeypatch):
    steps = []

    class Recording(operators._Progress):
        def __init__(self, context, total):
            super().__init__(context, total)
            steps.append(("begin", self.total))

        def step(self, k=1.0):
            super().step(k)
            steps.append(("step", self.done))

        def __exit__(self, *exc):
            steps.append(("end", self.done))
            return super().__exit__(*exc)

    monkeypatch.setattr(operators, "_Progress", Recording)
    bpy.ops.deftransfer.transfer_animation(source="Src", target="Tgt", frame_start=1, frame_end=3)
    done = [s[1] for s in steps if s[0] == "step"]
    assert steps[0] == ("begin", 6.0) and steps[-1] == ("end", 6.0) and done == sorted(done)


def test_register_and_unregister(scene):
    import deftransfer.blender as addon

    addon.unregister()
    try:
        assert not hasattr(bpy.types.Scene, "deftransfer")
        assert not hasattr(bpy.types, "DEFTRANSFER_OT_correspond")
    finally:
        addon.register()
    assert hasattr(bpy.types, "DEFTRANSFER_PT_panel") and hasattr(
        bpy.types, "DEFTRANSFER_OT_transfer_animation"
    )
    s = bpy.context.scene.deftransfer
    panel_options = {k: operators._panel_value(getattr(s, k)) for k in operators._TRANSFER_FIELDS}
    from deftransfer.blender.convert import transfer_options

    assert transfer_options(panel_options) == TransferOptions()  # the panel's defaults are the API's


class _Layout:
    """A stand-in for Blender's UI layout that records what the panel draws."""

    def __init__(self, log):
        self.log, self.use_property_split = log, False

    def column(self, **_):
        return self

    box = column

    def prop(self, data, name, **_):
        self.log.append(("prop", name))

    def prop_search(self, data, name, *_a, **_k):
        self.log.append(("prop_search", name))

    def label(self, **_):
        pass

    def operator(self, idname, **_):
        op = type("Op", (), {})()
        self.log.append(("operator", idname, op))
        return op


def test_panel_buttons_carry_the_panel_settings(pair):
    import types

    from deftransfer.blender.panel import DEFTRANSFER_PT_panel as Panel

    src, tgt, _ = pair
    s = bpy.context.scene.deftransfer
    s.source, s.target, s.marker_mode, s.marker_prefix = src, tgt, "GROUPS", "mk."
    log = []
    fake = types.SimpleNamespace(
        layout=_Layout(log),
        **{n: getattr(Panel, n) for n in ("_draw_markers", "_draw_options", "_draw_regions")},
    )
    Panel.draw(fake, bpy.context)
    ops = {entry[1]: entry[2] for entry in log if entry[0] == "operator"}
    assert set(ops) == {
        "deftransfer.correspond",
        "deftransfer.transfer_shape_keys",
        "deftransfer.transfer_animation",
    }
    assert (ops["deftransfer.correspond"].markers, ops["deftransfer.correspond"].source) == (
        "groups:mk.",
        "Src",
    )
    assert all(op.target == "Tgt" for op in ops.values())
    drawn = {entry[1] for entry in log if entry[0] in ("prop", "prop_search")}
    assert set(operators._TRANSFER_FIELDS) | {"weights", "rest_mask", "pin", "rigid_prefix", "axes"} <= drawn
