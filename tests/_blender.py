"""Helpers of the Blender tests: a fresh scene with the add-on registered, objects made with
``from_pydata``, positions read back (through the depsgraph where asked).

Import only after ``pytest.importorskip("bpy")``.
"""

from __future__ import annotations

import bpy
import numpy as np

import deftransfer.blender as addon


def fresh_scene() -> None:
    """An empty scene, the add-on registered once per process."""
    bpy.ops.wm.read_factory_settings(use_empty=True)
    if not hasattr(bpy.types.Scene, "deftransfer"):
        addon.register()


def make_object(name: str, V, faces, *, select: bool = False, active: bool = False) -> bpy.types.Object:
    """A mesh object from vertices (n, 3) and faces (a list of vertex-index lists: n-gons allowed)."""
    me = bpy.data.meshes.new(name)
    me.from_pydata(np.asarray(V, dtype=float).tolist(), [], [list(map(int, f)) for f in faces])
    me.update()
    ob = bpy.data.objects.new(name, me)
    bpy.context.scene.collection.objects.link(ob)
    ob.select_set(select)
    if active:
        bpy.context.view_layer.objects.active = ob
    return ob


def add_shape_keys(ob, names, X) -> None:
    """Shape keys ``names`` with the positions ``X`` (T, n, 3), after a Basis from the mesh."""
    if ob.data.shape_keys is None:
        ob.shape_key_add(name="Basis", from_mix=False)
    for name, P in zip(names, X):
        kb = ob.shape_key_add(name=name, from_mix=False)
        kb.data.foreach_set("co", np.asarray(P, dtype=np.float32).ravel())


def key_positions(ob, name: str) -> np.ndarray:
    kb = ob.data.shape_keys.key_blocks[name]
    co = np.empty(3 * len(kb.data), dtype=np.float32)
    kb.data.foreach_get("co", co)
    return co.reshape(-1, 3).astype(np.float64)


def mesh_positions(ob) -> np.ndarray:
    co = np.empty(3 * len(ob.data.vertices), dtype=np.float32)
    ob.data.vertices.foreach_get("co", co)
    return co.reshape(-1, 3).astype(np.float64)


def evaluated(ob, frame: int | None = None) -> np.ndarray:
    """The object's evaluated vertices (modifiers, keys, animation) at ``frame``."""
    if frame is not None:
        bpy.context.scene.frame_set(frame)
    ev = ob.evaluated_get(bpy.context.evaluated_depsgraph_get())
    me = ev.to_mesh()
    co = np.empty(3 * len(me.vertices), dtype=np.float32)
    me.vertices.foreach_get("co", co)
    ev.to_mesh_clear()
    return co.reshape(-1, 3).astype(np.float64)


def animate_keys(ob, names, first_frame: int = 1) -> None:
    """Key the shape-key values so that frame ``first_frame + k`` shows key ``names[k]`` alone (exactly:
    a curve passes through its keys)."""
    blocks = ob.data.shape_keys.key_blocks
    for k in range(len(names)):
        frame = first_frame + k
        for j, name in enumerate(names):
            blocks[name].value = 1.0 if j == k else 0.0
            blocks[name].keyframe_insert("value", frame=frame)


def diagonal(V) -> float:
    return float(np.linalg.norm(np.ptp(V, axis=0)))
