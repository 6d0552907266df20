"""The add-on's three operators, for the panel and for scripts.

- ``bpy.ops.deftransfer.correspond(source="", target="", markers="", correspondence="")``
- ``bpy.ops.deftransfer.transfer_shape_keys(source="", target="", correspondence="")``
- ``bpy.ops.deftransfer.transfer_animation(source="", target="", correspondence="", frame_start=…, frame_end=…)``

An empty ``source`` / ``target`` is the selected object other than the active one / the active object.
The options that are not the operators' own (how the transfer is solved, the regions' vertex groups,
the axis conversion) are the scene's panel settings, ``scene.deftransfer``
(:mod:`deftransfer.blender.properties`), so a script sets them where the panel shows them.

Each operator reads Blender's data into arrays, does all its checks and its solve, and only then
changes anything; bad input is reported as one error line (``RuntimeError`` for a script) and
leaves every object as it was. The operators are undoable.
"""

import functools
import os
import tempfile
import time
from dataclasses import dataclass

import bpy
import numpy as np
from bpy.props import IntProperty, StringProperty

from ..errors import DeftransferError, InputError
from . import convert, scene
from .pointcache import write_pc2

__all__ = ["CORRESPONDENCE_PROPERTY", "CLASSES", "default_output"]

#: The custom property of the target object that remembers its correspondence file.
CORRESPONDENCE_PROPERTY = "deftransfer_correspondence"
_TRANSFER_FIELDS = (
    "formulation",
    "weighting",
    "backend",
    "unmatched",
    "region_depth",
    "hold_regions",
    "robust",
)


def _reported(work):
    """``execute`` for an operator whose work raises :class:`DeftransferError` or ``OSError`` on bad
    input: the error becomes one ``ERROR`` report and ``CANCELLED``; the work's lines are reported."""

    @functools.wraps(work)
    def execute(self, context):
        try:
            lines = work(self, context)
        except (DeftransferError, OSError) as exc:
            text = str(exc)
            if isinstance(exc, OSError) and exc.filename:
                text = f"{exc.filename}: {exc.strerror or exc}"
            self.report({"ERROR"}, text.splitlines()[0] if text else type(exc).__name__)
            return {"CANCELLED"}
        for line in lines:
            self.report({"INFO"}, line)
        return {"FINISHED"}

    return execute


class _Progress:
    """Blender's progress indicator over ``total`` steps (``wm.progress_begin/update/end``)."""

    def __init__(self, context, total: float):
        self.wm, self.total, self.done = context.window_manager, max(float(total), 1.0), 0.0
        self.wm.progress_begin(0.0, self.total)

    def step(self, k: float = 1.0) -> None:
        self.done = min(self.done + k, self.total)
        self.wm.progress_update(self.done)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.wm.progress_end()


def _objects(context, source: str, target: str):
    """(source, target) objects: by name, or the selected and the active object."""
    active = context.view_layer.objects.active
    if not target:
        if active is None:
            raise InputError("no target: give target=NAME or make the target the active object")
        target = active.name
    if not source:
        others = [ob for ob in context.selected_objects if ob.name != target]
        if len(others) != 1:
            raise InputError(
                f"no source: give source=NAME or select the source with the target active "
                f"({len(others)} other objects are selected)"
            )
        source = others[0].name
    src, tgt = scene.mesh_object(source, "source"), scene.mesh_object(target, "target")
    if src == tgt:
        raise InputError(f"source and target are the same object '{src.name}'")
    return src, tgt


def default_output(name: str) -> str:
    """Where an output goes by default: beside the saved .blend, else in a temporary folder."""
    if bpy.data.filepath:
        return os.path.join(os.path.dirname(bpy.path.abspath(bpy.data.filepath)), name)
    folder = os.path.join(tempfile.gettempdir(), "deftransfer")
    os.makedirs(folder, exist_ok=True)
    return os.path.join(folder, name)


def _safe(name: str) -> str:
    return "".join(c if c.isalnum() or c in "-_." else "_" for c in name)


def _settings(context):
    return context.scene.deftransfer


def _correspond_options(op, src, tgt):
    """The :class:`~deftransfer.options.CorrespondOptions` of the ``markers`` property."""
    from ..options import CorrespondOptions

    kind, value = convert.parse_markers_property(op.markers)
    if kind == "auto":
        return CorrespondOptions(auto=True), "automatic markers"
    if kind == "groups":
        M, used = convert.marker_pairs_from_groups(
            scene.vertex_groups_members(src), scene.vertex_groups_members(tgt), value, (src.name, tgt.name)
        )
        return CorrespondOptions(markers=M), f"{len(used)} marker vertex groups"
    path = bpy.path.abspath(value)
    if not os.path.isfile(path):
        raise InputError(f"markers: no such file {value}")
    return CorrespondOptions(markers=path), f"markers {value}"


def _correspond(op, context) -> list[str]:
    from ..correspondence import CorrespondenceParams
    from ..io import save_correspondence
    from ..workflows.correspond import correspond_meshes

    src, tgt = _objects(context, op.source, op.target)
    V_src, F_src = scene.rest_mesh(src)
    V_tgt, F_tgt = scene.rest_mesh(tgt)
    options, said = _correspond_options(op, src, tgt)
    path = (
        bpy.path.abspath(op.correspondence)
        if op.correspondence
        else default_output(f"{_safe(src.name)}_{_safe(tgt.name)}.corr.npz")
    )
    params = CorrespondenceParams()
    lines: list[str] = []
    t0 = time.perf_counter()
    with _Progress(context, 2 + sum(params.resolves)) as progress:
        progress.step()
        res = correspond_meshes(
            (V_src, F_src, V_tgt, F_tgt),
            options,
            params=params,
            names=(src.name, tgt.name),
            log=lines.append,
            progress=lambda _stats: progress.step(),
        )
        save_correspondence(path, V_src, F_src, res.V_tgt, res.F_tgt, res.pairs, res.params)
        progress.step(progress.total)
    tgt[CORRESPONDENCE_PROPERTY] = scene.blend_relative(path)
    cov = (100 * res.stats.get("coverage_source", 0.0), 100 * res.stats.get("coverage_target", 0.0))
    lines.append(
        f"correspondence '{src.name}' → '{tgt.name}' from {said}: {res.pairs.shape[0]} triangle pairs, "
        f"coverage {cov[0]:.1f}% / {cov[1]:.1f}%, {time.perf_counter() - t0:.1f} s; wrote {path}"
    )
    return lines


@dataclass(frozen=True, eq=False)
class _Setup:
    """What both transfer operators start from: the objects, the checked correspondence and the
    rest meshes in the correspondence's frame."""

    src: object
    tgt: object
    path: str
    axes: str
    V_src: np.ndarray
    F_src: np.ndarray
    V_tgt: np.ndarray
    F_tgt: np.ndarray
    pairs: np.ndarray


def _setup(op, context) -> _Setup:
    from ..io import load_correspondence

    src, tgt = _objects(context, op.source, op.target)
    given = op.correspondence or tgt.get(CORRESPONDENCE_PROPERTY, "")
    if not given:
        raise InputError(
            f"target '{tgt.name}' has no correspondence yet: run Correspond first, or give correspondence=FILE"
        )
    path = bpy.path.abspath(str(given))
    corr = load_correspondence(path)
    axes = _settings(context).axes
    V_src, F_src = scene.rest_mesh(src)
    V_tgt, F_tgt = scene.rest_mesh(tgt)
    for role, ob, V, F, V_ref, F_ref in (
        ("source", src, V_src, F_src, corr.V_src, corr.F_src),
        ("target", tgt, V_tgt, F_tgt, corr.V_tgt, corr.F_tgt),
    ):
        convert.match_mesh(V, F, V_ref, F_ref, axes=axes, name=ob.name, role=role, where=given)
    return _Setup(
        src,
        tgt,
        path,
        axes,
        convert.to_file(V_src, axes),
        F_src,
        convert.to_file(V_tgt, axes),
        F_tgt,
        corr.pairs,
    )


def _panel_value(v):
    """A panel setting as the option value: a float property (single precision) as the shortest
    decimal that rounds to it, so that 0.05 on the panel is the option 0.05."""
    return float(np.format_float_positional(np.float32(v))) if isinstance(v, float) else v


def _solver(s: _Setup, context):
    """The factored transfer of the panel's options and the target's region groups."""
    from ..transfer import DeformationTransfer

    settings = _settings(context)
    options = convert.transfer_options({k: _panel_value(getattr(settings, k)) for k in _TRANSFER_FIELDS})
    named = {k: getattr(settings, k) for k in ("weights", "rest_mask", "pin", "rigid_prefix", "stabilize")}
    groups = (
        scene.vertex_groups(s.tgt) if any(named.values()) else {}
    )  # a loop over the vertices: only if asked
    regions = convert.regions_from_groups(groups, s.V_tgt.shape[0], named, s.tgt.name)
    return DeformationTransfer(s.V_src, s.F_src, s.V_tgt, s.F_tgt, s.pairs, options, regions)


def _replaced_note(dt) -> str:
    n = int(np.sum(dt.last_replaced))
    return f"; {n} implausible source gradients replaced" if n else ""


def _transfer_shape_keys(op, context) -> list[str]:
    t0 = time.perf_counter()
    with _Progress(context, 4) as progress:
        s = _setup(op, context)
        names, X = scene.shape_key_poses(s.src)
        progress.step()
        dt = _solver(s, context)
        progress.step()
        Y = convert.from_file(dt.transfer(convert.to_file(X, s.axes)), s.axes)
        progress.step()
        added, replaced = scene.write_shape_keys(s.tgt, names, Y)
        progress.step()
    return [
        f"transferred {len(names)} shape keys from '{s.src.name}' to '{s.tgt.name}' ({added} added, "
        f"{replaced} replaced) in {time.perf_counter() - t0:.2f} s{_replaced_note(dt)}"
    ]


def _frames(op, context) -> range:
    sc = context.scene
    start = op.frame_start if op.properties.is_property_set("frame_start") else sc.frame_start
    end = op.frame_end if op.properties.is_property_set("frame_end") else sc.frame_end
    if end < start:
        raise InputError(f"frame_end {end} is before frame_start {start}")
    return range(start, end + 1)


def _evaluated_source(context, s: _Setup, frames: range, progress: _Progress) -> np.ndarray:
    """The source's evaluated vertices at each frame (T, n_s, 3), in the correspondence's frame."""
    sc = context.scene
    current = (sc.frame_current, sc.frame_subframe)
    X = np.empty((len(frames), s.V_src.shape[0], 3))
    try:
        for k, f in enumerate(frames):
            sc.frame_set(f)
            P = scene.evaluated_positions(s.src, context.evaluated_depsgraph_get())
            if P.shape[0] != s.V_src.shape[0]:
                raise InputError(
                    f"source '{s.src.name}' evaluated at frame {f} has {P.shape[0]} vertices, its mesh "
                    f"{s.V_src.shape[0]}: a modifier changes its topology (move it after the animation's "
                    "deforming modifiers or disable it)"
                )
            X[k] = convert.to_file(P, s.axes)
            progress.step()
    finally:
        sc.frame_set(current[0], subframe=current[1])
    return X


def _transfer_animation(op, context) -> list[str]:
    frames = _frames(op, context)
    t0 = time.perf_counter()
    with _Progress(context, len(frames) + 3) as progress:
        s = _setup(op, context)
        X = _evaluated_source(context, s, frames, progress)
        dt = _solver(s, context)
        progress.step()
        Y = convert.from_file(dt.transfer(X), s.axes)
        progress.step()
        path = default_output(f"{_safe(s.tgt.name)}.deftransfer.pc2")
        write_pc2(path, Y, start=frames.start)
        scene.set_mesh_cache(s.tgt, scene.blend_relative(path), frames.start)
        progress.step()
    return [
        f"transferred frames {frames.start}..{frames.stop - 1} of '{s.src.name}' to '{s.tgt.name}' in "
        f"{time.perf_counter() - t0:.2f} s{_replaced_note(dt)}; the Mesh Cache modifier "
        f"'{scene.CACHE_MODIFIER}' plays {path}"
    ]


def _object_props(cls):
    """The ``source`` / ``target`` / ``correspondence`` properties every operator has."""
    cls.__annotations__ = {
        "source": StringProperty(
            name="Source",
            description="The source mesh object (empty: the selected object that is not the active one)",
        ),
        "target": StringProperty(
            name="Target", description="The target mesh object (empty: the active object)"
        ),
        "correspondence": StringProperty(
            name="Correspondence",
            description="The correspondence file (.npz); empty: the one remembered on the target, or for "
            "Correspond a file beside the .blend (a temporary folder for an unsaved file)",
            subtype="FILE_PATH",
        ),
        **cls.__annotations__,
    }
    return cls


class _ObjectModeOperator:
    bl_options = {"REGISTER", "UNDO"}

    @classmethod
    def poll(cls, context):
        return context.mode == "OBJECT"


@_object_props
class DEFTRANSFER_OT_correspond(_ObjectModeOperator, bpy.types.Operator):  # noqa: N801 (Blender's naming)
    """Compute the triangle correspondence of the source and the target from markers and store it"""

    bl_idname = "deftransfer.correspond"
    bl_label = "Correspond"
    markers: StringProperty(
        name="Markers",
        description="Marker pairs: empty for an automatic proposal, a marker file, or 'groups:PREFIX' for "
        "vertex groups named alike on both meshes holding one vertex each",
    )
    execute = _reported(_correspond)


@_object_props
class DEFTRANSFER_OT_transfer_shape_keys(_ObjectModeOperator, bpy.types.Operator):  # noqa: N801 (Blender's naming)
    """Transfer every shape key of the source onto the target as a shape key of the same name"""

    bl_idname = "deftransfer.transfer_shape_keys"
    bl_label = "Transfer Shape Keys"
    execute = _reported(_transfer_shape_keys)


@_object_props
class DEFTRANSFER_OT_transfer_animation(_ObjectModeOperator, bpy.types.Operator):  # noqa: N801 (Blender's naming)
    """Transfer the source's evaluated animation onto the target as a point cache a Mesh Cache modifier plays"""

    bl_idname = "deftransfer.transfer_animation"
    bl_label = "Transfer Animation"
    frame_start: IntProperty(name="Start Frame", description="First frame (default: the scene's start)")
    frame_end: IntProperty(name="End Frame", description="Last frame (default: the scene's end)")
    execute = _reported(_transfer_animation)


CLASSES = (DEFTRANSFER_OT_correspond, DEFTRANSFER_OT_transfer_shape_keys, DEFTRANSFER_OT_transfer_animation)
