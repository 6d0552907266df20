"""Blender's data as arrays and back: rest meshes, shape keys, evaluated positions, vertex groups,
the target's new shape keys and its Mesh Cache modifier.

Everything is in object space: positions are read as Blender holds them (``Mesh.vertices`` /
``ShapeKey.data``, float32), widened to float64 for the solve, and written back as float32; the
object transforms never enter. Faces are Blender's triangulation of each polygon
(``Mesh.loop_triangles``): a triangle keeps its corners' order, an n-gon is split as Blender splits
it for display. The triangles share the mesh's vertices, so a per-vertex result is a result for the
mesh with its own faces.
"""

from __future__ import annotations

import os

import bpy
import numpy as np

from ..errors import InputError

__all__ = [
    "mesh_object",
    "rest_mesh",
    "shape_key_poses",
    "evaluated_positions",
    "vertex_groups",
    "write_shape_keys",
    "set_mesh_cache",
    "CACHE_MODIFIER",
]

#: The name of the Mesh Cache modifier that plays a transferred animation.
CACHE_MODIFIER = "DeformationTransfer"


def mesh_object(name: str, role: str) -> bpy.types.Object:
    """The mesh object of that name, or an :class:`InputError` naming what is wrong."""
    ob = bpy.data.objects.get(name)
    if ob is None:
        raise InputError(f"{role}: there is no object named '{name}'")
    if ob.type != "MESH":
        raise InputError(f"{role} '{name}' is a {ob.type.lower()} object, not a mesh")
    return ob


def _positions(collection, n: int) -> np.ndarray:
    co = np.empty(3 * n, dtype=np.float32)
    collection.foreach_get("co", co)
    return co.reshape(n, 3).astype(np.float64)


def rest_mesh(ob: bpy.types.Object) -> tuple[np.ndarray, np.ndarray]:
    """The object's rest mesh in object space: (V (n, 3) float64, F (m, 3) int64).

    The rest is the reference shape key (the Basis) when the mesh has shape keys, else its vertices.
    The faces are Blender's triangles of its polygons; a mesh without faces is refused.
    """
    me = ob.data
    n = len(me.vertices)
    keys = me.shape_keys
    V = _positions(keys.reference_key.data if keys else me.vertices, n)
    me.calc_loop_triangles()
    tris = np.empty(3 * len(me.loop_triangles), dtype=np.int32)
    me.loop_triangles.foreach_get("vertices", tris)
    F = tris.reshape(-1, 3).astype(np.int64)
    if F.shape[0] == 0:
        raise InputError(
            f"'{ob.name}' has no faces ({n} vertices, {len(me.edges)} edges): it needs triangles"
        )
    return V, F


def shape_key_poses(ob: bpy.types.Object) -> tuple[list[str], np.ndarray]:
    """Every shape key but the reference one: (names, positions (T, n, 3) float64, object space)."""
    keys = ob.data.shape_keys
    blocks = [] if keys is None else [k for k in keys.key_blocks if k != keys.reference_key]
    if not blocks:
        raise InputError(f"source '{ob.name}' has no shape keys to transfer (besides its Basis)")
    n = len(ob.data.vertices)
    return [k.name for k in blocks], np.stack([_positions(k.data, n) for k in blocks])


def evaluated_positions(ob: bpy.types.Object, depsgraph) -> np.ndarray:
    """The object's vertices after its modifiers, shape keys and animation (object space)."""
    ev = ob.evaluated_get(depsgraph)
    me = ev.to_mesh()
    try:
        return _positions(me.vertices, len(me.vertices))
    finally:
        ev.to_mesh_clear()


def vertex_groups(ob: bpy.types.Object) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """The object's vertex groups: name → (vertices, weights) of the vertices assigned to it."""
    names = {g.index: g.name for g in ob.vertex_groups}
    idx: dict[int, list[int]] = {i: [] for i in names}
    wts: dict[int, list[float]] = {i: [] for i in names}
    for v in ob.data.vertices:
        for g in v.groups:
            if g.group in idx:
                idx[g.group].append(v.index)
                wts[g.group].append(g.weight)
    return {names[i]: (np.array(idx[i], dtype=np.int64), np.array(wts[i], dtype=np.float64)) for i in names}


def vertex_groups_members(ob: bpy.types.Object) -> dict[str, np.ndarray]:
    """The object's vertex groups as the vertices of positive weight: name → (k,) int64."""
    return {name: idx[w > 0] for name, (idx, w) in vertex_groups(ob).items()}


def write_shape_keys(ob: bpy.types.Object, names: list[str], X: np.ndarray) -> tuple[int, int]:
    """Set the shape keys ``names`` of ``ob`` to the positions ``X`` (T, n, 3), relative to its Basis.

    A mesh without shape keys gets a Basis from its vertices first; a key of the same name is
    replaced (its value, range and driver kept), others are added at value 0.

    Returns
    -------
    (added, replaced) : (int, int)
    """
    if ob.data.shape_keys is None:
        ob.shape_key_add(name="Basis", from_mix=False)
    keys = ob.data.shape_keys
    basis = keys.reference_key
    added = replaced = 0
    for name, P in zip(names, X):
        kb = keys.key_blocks.get(name)
        if kb is None or kb == basis:
            kb = ob.shape_key_add(name=name, from_mix=False)
            kb.value = 0.0  # a new key does not change how the mesh looks until it is dialled in
            added += 1
        else:
            replaced += 1
        kb.relative_key = basis
        kb.data.foreach_set("co", np.ascontiguousarray(P, dtype=np.float32).ravel())
    ob.data.update()
    return added, replaced


def set_mesh_cache(ob: bpy.types.Object, path: str, frame_start: int) -> bpy.types.Modifier:
    """Give ``ob`` a Mesh Cache modifier (the first of its stack) playing the PC2 file ``path``
    from ``frame_start`` on; an existing one of the add-on's name is reused."""
    mod = ob.modifiers.get(CACHE_MODIFIER)
    if mod is None or mod.type != "MESH_CACHE":
        mod = ob.modifiers.new(CACHE_MODIFIER, "MESH_CACHE")
    mod.cache_format = "PC2"
    mod.filepath = path
    mod.deform_mode = "OVERWRITE"
    mod.time_mode = "FRAME"
    mod.play_mode = "SCENE"
    mod.frame_start = float(frame_start)
    mod.frame_scale = 1.0
    mod.interpolation = "LINEAR"
    mod.forward_axis, mod.up_axis = "POS_Y", "POS_Z"  # no axis change: the cache is in object space
    mod.flip_axis = (False, False, False)
    mod.factor = 1.0
    index = list(ob.modifiers).index(mod)
    if index:
        ob.modifiers.move(index, 0)
    return mod


def blend_relative(path: str) -> str:
    """``path`` as Blender stores a path beside the saved .blend (``//name``), else absolute."""
    if bpy.data.filepath:
        try:
            return bpy.path.relpath(path)
        except ValueError:  # another drive (Windows)
            return os.path.abspath(path)
    return os.path.abspath(path)
