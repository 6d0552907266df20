"""The project's mesh and set outputs imported by Blender's own importers (OBJ, glTF), headless in
Blender as a Python module: with normals they come in smooth, carrying the normals written (each
corner's normal the vertex's smooth normal, in Blender's axes); without, flat."""

from __future__ import annotations

import numpy as np
import pytest

bpy = pytest.importorskip(
    "bpy",
    reason="Blender as a Python module (bpy) is not installed: pip install -e '.[blender]' (Python 3.11)",
)

from _meshes import bend, icosphere  # noqa: E402
from deftransfer import geometry as geo  # noqa: E402
from deftransfer.io import write_mesh  # noqa: E402
from deftransfer.io.sequences import BlendshapeSet, write_blendshapes  # noqa: E402


def _import(path):
    """The one mesh object Blender's importer makes of ``path``, in an empty scene."""
    bpy.ops.wm.read_factory_settings(use_empty=True)
    if path.suffix == ".obj":
        bpy.ops.wm.obj_import(filepath=str(path))
    else:
        bpy.ops.import_scene.gltf(filepath=str(path))
    (ob,) = [o for o in bpy.context.scene.objects if o.type == "MESH"]
    return ob


def _mesh():
    V, F = icosphere(2, (1.0, 0.8, 0.6))
    return bend(V, 0.4) + [0.2, -0.1, 0.3], F


@pytest.mark.parametrize("ext", ["obj", "glb"])
def test_outputs_import_smooth_with_the_normals_written(tmp_path, ext):
    V, F = _mesh()
    shape = bend(V, -0.3)
    for normals in (True, False):
        p = tmp_path / f"m-{normals}.{ext}"
        if ext == "obj":
            write_mesh(p, V, F, normals=normals)
        else:
            write_blendshapes(p, BlendshapeSet.from_shapes(V, F, shape[None], ["bend"]), normals=normals)
        me = _import(p).data
        P = np.array([v.co[:] for v in me.vertices])
        m = geo.match_axes(V, P, tol=1e-6)  # the importer's exchange of axes (Y-up to Z-up), if any
        assert m is not None and len(me.polygons) == len(F)
        smooth = np.array([pl.use_smooth for pl in me.polygons])
        assert smooth.all() if normals else not smooth.any(), (ext, normals)
        if not normals:
            continue
        assert me.has_custom_normals
        N = geo.vertex_normals(V, F) @ m.R.T
        corner_vertex = np.array([c.vertex_index for c in me.loops])
        corner_normal = np.array([c.vector[:] for c in me.corner_normals])
        assert np.abs(corner_normal - N[corner_vertex]).max() < 1e-4  # float32, Blender's renormalizing
        if ext == "glb":
            keys = me.shape_keys.key_blocks
            assert [k.name for k in keys] == ["Basis", "bend"]
            S = np.array([v.co[:] for v in keys["bend"].data])
            assert np.abs(S - shape @ m.R.T).max() < 1e-5 * geo.bounding_box_diagonal(V)
