"""Run as a script by tests/test_blender_package.py: install an extension zip into a fresh Blender
session that sees only Python's standard library and what Blender itself provides, use the add-on,
and print (as JSON) which modules it imported from where.

    python -I -S _blender_install.py ZIP PROVIDED_DIR USER_DIR OUT_JSON

``PROVIDED_DIR`` holds Blender's own modules (bpy, numpy and the modules bpy brings); ``USER_DIR`` is
the Blender user folder (``BLENDER_USER_RESOURCES``), where extensions and their wheels go.
"""

import json
import os
import sys

zip_path, provided, user_dir, out_json = sys.argv[1:5]
os.environ["BLENDER_USER_RESOURCES"] = user_dir
sys.path.insert(0, provided)

import bpy  # noqa: E402
import numpy as np  # noqa: E402

stdlib = {os.path.realpath(p) for p in sys.path if p.startswith(sys.base_prefix)}
before = set(sys.modules)
bpy.ops.wm.read_factory_settings(use_empty=True)
result = bpy.ops.extensions.package_install_files(
    filepath=zip_path, repo="user_default", enable_on_install=True
)

# use the add-on: a correspondence and a transfer on two small meshes
t = (1 + 5**0.5) / 2
V = np.array(
    [
        [-1, t, 0],
        [1, t, 0],
        [-1, -t, 0],
        [1, -t, 0],
        [0, -1, t],
        [0, 1, t],
        [0, -1, -t],
        [0, 1, -t],
        [t, 0, -1],
        [t, 0, 1],
        [-t, 0, -1],
        [-t, 0, 1],
    ],
    float,
)
F = [
    [0, 11, 5],
    [0, 5, 1],
    [0, 1, 7],
    [0, 7, 10],
    [0, 10, 11],
    [1, 5, 9],
    [5, 11, 4],
    [11, 10, 2],
    [10, 7, 6],
    [7, 1, 8],
]
F += [
    [3, 9, 4],
    [3, 4, 2],
    [3, 2, 6],
    [3, 6, 8],
    [3, 8, 9],
    [4, 9, 5],
    [2, 4, 11],
    [6, 2, 10],
    [8, 6, 7],
    [9, 8, 1],
]
objects = []
for name, scale in (("Src", (1.0, 0.8, 0.6)), ("Tgt", (1.1, 0.75, 0.6))):
    me = bpy.data.meshes.new(name)
    me.from_pydata((V * scale).tolist(), [], F)
    ob = bpy.data.objects.new(name, me)
    bpy.context.scene.collection.objects.link(ob)
    objects.append(ob)
src, tgt = objects
for i in range(0, 12, 2):
    for ob in objects:
        ob.vertex_groups.new(name=f"mk.{i}").add([i], 1.0, "REPLACE")
src.shape_key_add(name="Basis")
key = src.shape_key_add(name="stretch")
key.data.foreach_set("co", (V * (1.3, 0.8, 0.6)).astype(np.float32).ravel())
corr = os.path.join(user_dir, "c.npz")
ops = [
    bpy.ops.deftransfer.correspond(source="Src", target="Tgt", markers="groups:mk.", correspondence=corr),
    bpy.ops.deftransfer.transfer_shape_keys(source="Src", target="Tgt"),
]

site = [os.path.realpath(p) for p in sys.path if "extensions" in p and p.endswith("site-packages")]
imported = {}
for name, mod in list(sys.modules.items()):
    f = getattr(mod, "__file__", None)
    if name in before or not f:
        continue
    real = os.path.realpath(f)
    if any(real.startswith(s + os.sep) for s in site):
        where = "bundled"
    elif real.startswith(os.path.realpath(provided) + os.sep):
        where = "blender"
    elif any(real.startswith(s + os.sep) for s in stdlib) or "/bpy/" in real:
        where = "python"
    else:
        where = real
    imported[name] = where
with open(out_json, "w") as fh:
    json.dump(
        {
            "install": sorted(result),
            "ops": [sorted(o) for o in ops],
            "site": site,
            "keys": [k.name for k in tgt.data.shape_keys.key_blocks] if tgt.data.shape_keys else [],
            "imported": imported,
            "deftransfer": sys.modules["deftransfer"].__file__,
        },
        fh,
    )
