"""The screenshots of docs/blender.md: the add-on's results rendered headless with Workbench.

    python scripts/figures/fig_blender.py --out docs/figures [--data ../shared/data] [--smoke]

- ``blender_gallop.png``: the bundled horse plays its 48-frame gallop from a point cache (a Mesh Cache
  modifier), ``deftransfer.correspond`` with the Golevka markers and ``deftransfer.transfer_animation``
  over frames 1..48 give the camel its Mesh Cache; six frames of each, side by side.
- ``blender_head.png``: the face's four expressions as shape keys, ``correspond`` with the 40 face →
  head markers and ``transfer_shape_keys`` give the head four keys; the head at rest and with each
  key at 1. Needs the face and head of the shared data (``--data``); skipped without it.

Both data sets are Y-up; the objects are turned upright by their object transform only (the add-on
works in object space, so the transform changes nothing of the result). Needs bpy.
"""

from __future__ import annotations

import argparse
import math
import sys
import tempfile
from pathlib import Path

import numpy as np

from deftransfer.devtools import shared_data

GALLOP_FRAMES = (1, 9, 17, 25, 33, 41)
EXPRESSIONS = ("face-01-anger", "face-03-fury", "face-04-grin", "face-05-laugh")


def _object(bpy, name, V, F):
    me = bpy.data.meshes.new(name)
    me.from_pydata(np.asarray(V).tolist(), [], np.asarray(F).tolist())
    me.update()
    for p in me.polygons:
        p.use_smooth = True
    ob = bpy.data.objects.new(name, me)
    bpy.context.scene.collection.objects.link(ob)
    ob.rotation_euler = (math.pi / 2, 0.0, 0.0)  # Y-up data upright in Blender's Z-up scene
    return ob


def _copies(bpy, ob, offsets, shift, frame_of=None):
    """Linked copies of ``ob`` moved by ``k · shift``; ``frame_of(k)`` moves each copy's Mesh Cache."""
    out = []
    for k, off in enumerate(offsets):
        c = ob.copy() if k else ob
        if k:
            bpy.context.scene.collection.objects.link(c)
        c.location = np.asarray(ob.location) + k * np.asarray(shift)
        if frame_of is not None:
            mod = next(m for m in c.modifiers if m.type == "MESH_CACHE")
            mod.frame_start = 1 - off + 1
        out.append(c)
    return out


def _render(bpy, path: Path, size=(1400, 520), camera_axis="X"):
    """A Workbench render of every mesh through an orthographic camera that frames them."""
    sc = bpy.context.scene
    bpy.context.view_layer.update()
    dg = bpy.context.evaluated_depsgraph_get()
    pts = []
    for ob in sc.objects:
        if ob.type == "MESH":
            me = ob.evaluated_get(dg).data
            co = np.empty(3 * len(me.vertices), np.float32)
            me.vertices.foreach_get("co", co)
            M = np.array(ob.matrix_world)
            pts.append(co.reshape(-1, 3) @ M[:3, :3].T + M[:3, 3])
    P = np.concatenate(pts)
    lo, hi = P.min(0), P.max(0)
    centre, ext = (lo + hi) / 2, hi - lo
    cam_data = bpy.data.cameras.new("cam")
    cam_data.type = "ORTHO"
    aspect = size[0] / size[1]
    horizontal = ext[1] if camera_axis == "X" else ext[0]
    cam_data.ortho_scale = 1.08 * max(horizontal, ext[2] * aspect)
    cam = bpy.data.objects.new("cam", cam_data)
    sc.collection.objects.link(cam)
    if camera_axis == "X":
        cam.location = centre + np.array([3 * ext.max(), 0, 0])
        cam.rotation_euler = (math.pi / 2, 0, math.pi / 2)
    else:
        cam.location = centre - np.array([0, 3 * ext.max(), 0])
        cam.rotation_euler = (math.pi / 2, 0, 0)
    cam_data.clip_end = 10 * ext.max()
    sc.camera = cam
    sc.world = bpy.data.worlds.new("white")
    sc.world.color = (1.0, 1.0, 1.0)
    sc.render.engine = "BLENDER_WORKBENCH"
    sc.display.shading.light = "STUDIO"
    sc.display.shading.color_type = "SINGLE"
    sc.display.shading.single_color = (0.8, 0.62, 0.45)
    sc.render.resolution_x, sc.render.resolution_y = size
    sc.render.resolution_percentage = 100
    sc.render.image_settings.file_format = "PNG"
    sc.render.image_settings.color_mode = "RGB"
    sc.render.image_settings.color_depth = "8"
    sc.render.image_settings.compression = 100
    sc.render.filepath = str(path)
    bpy.ops.render.render(write_still=True)


def gallop(bpy, out: Path, work: Path) -> Path:
    from deftransfer import datasets
    from deftransfer.blender.pointcache import write_pc2

    bpy.ops.wm.read_factory_settings(use_empty=True)
    bpy.ops.wm.save_as_mainfile(filepath=str(work / "gallop.blend"))
    horse, camel = datasets.load_horse(), datasets.load_camel()
    src = _object(bpy, "Horse", horse.V, horse.F)
    tgt = _object(bpy, "Camel", camel.V, camel.F)
    write_pc2(work / "gallop.pc2", horse.gallop, start=1)
    mod = src.modifiers.new("gallop", "MESH_CACHE")  # the source plays a point cache, evaluated per frame
    mod.cache_format, mod.filepath, mod.frame_start = "PC2", str(work / "gallop.pc2"), 1.0
    markers = str(datasets.marker_path("Golevka/horse_camel.cons"))
    bpy.ops.deftransfer.correspond(source="Horse", target="Camel", markers=markers)
    bpy.ops.deftransfer.transfer_animation(source="Horse", target="Camel", frame_start=1, frame_end=48)
    src.location, tgt.location = (0, 0, 1.05), (0, 0, 0)
    _copies(bpy, src, GALLOP_FRAMES, (0, -1.25, 0), frame_of=True)
    _copies(bpy, tgt, GALLOP_FRAMES, (0, -1.25, 0), frame_of=True)
    bpy.context.scene.frame_set(1)
    path = out / "blender_gallop.png"
    _render(bpy, path, size=(1200, 400), camera_axis="X")
    return path


def head(bpy, out: Path, work: Path, data: Path) -> Path:
    from deftransfer.io import read_mesh

    bpy.ops.wm.read_factory_settings(use_empty=True)
    bpy.ops.wm.save_as_mainfile(filepath=str(work / "head.blend"))
    Vf, Ff = read_mesh(data / "sumner-face-poses-rescaled" / "face-reference.obj")
    Vh, Fh = read_mesh(data / "sumner-head-poses" / "head-reference.obj")
    face = _object(bpy, "Face", Vf, Ff)
    face.shape_key_add(name="Basis", from_mix=False)
    for name in EXPRESSIONS:
        V, _ = read_mesh(data / "sumner-face-poses-rescaled" / f"{name}.obj")
        kb = face.shape_key_add(name=name.split("-", 2)[2], from_mix=False)
        kb.data.foreach_set("co", V.astype(np.float32).ravel())
    target = _object(bpy, "Head", Vh, Fh)
    markers = str(data / "markers" / "guyafeng" / "face_head_40.txt")
    bpy.ops.deftransfer.correspond(source="Face", target="Head", markers=markers)
    bpy.ops.deftransfer.transfer_shape_keys(source="Face", target="Head")
    bpy.data.objects.remove(face)
    for k, name in enumerate(["rest", *(e.split("-", 2)[2] for e in EXPRESSIONS)]):
        c = target if k == 0 else target.copy()
        if k:
            c.data = target.data.copy()
            bpy.context.scene.collection.objects.link(c)
            c.data.shape_keys.key_blocks[name].value = 1.0
        c.location = (18.0 * k, 0, 0)
    path = out / "blender_head.png"
    _render(bpy, path, size=(1200, 330), camera_axis="Y")
    return path


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument(
        "--data", type=Path, default=shared_data(), help="default: ../shared/data beside the checkout"
    )
    ap.add_argument("--smoke", action="store_true", help="the gallop only: does it run")
    args = ap.parse_args(argv)
    try:
        import bpy
    except ImportError:
        print("error: the Blender figures need bpy: pip install -e '.[blender]'", file=sys.stderr)
        return 2
    import deftransfer.blender as addon

    addon.register()
    args.out.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as tmp:
        print(gallop(bpy, args.out, Path(tmp)))
        if args.smoke:
            return 0
        if args.data is not None and (args.data / "sumner-head-poses").is_dir():
            print(head(bpy, args.out, Path(tmp), args.data))
        else:
            print(f"no face and head data in {args.data}: blender_head.png not made", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
