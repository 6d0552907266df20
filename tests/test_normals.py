"""Smooth vertex normals: the angle-weighted normals of geometry.vertex_normals (their mathematics
against a per-corner loop, libigl, the sphere, rigid motions, degenerate faces), and the normals
the writers store, read back by the project's reader and by independent ones (a hand parser of
OBJ ``vn`` lines and of the PLY header, pygltflib, pxr)."""

from __future__ import annotations

import math
import re

import igl
import numpy as np
import pytest

from _awkward import awkward_target, with_degenerate_faces, with_isolated_vertices
from _meshes import bend, icosphere, random_rotation
from _validators import gltf_reports
from deftransfer import geometry as geo
from deftransfer.io import read_mesh, write_mesh
from deftransfer.io.gltf import read_gltf_blendshapes, write_gltf_blendshapes
from deftransfer.io.sequences import BlendshapeSet, write_blendshapes

F32 = 2.0**-24


def _loop_normals(V, F):
    """The definition, corner by corner: Σ θ n̂ over the faces of each vertex, normalised."""
    N = np.zeros_like(V)
    for f in F:
        p = V[f]
        c = np.cross(p[1] - p[0], p[2] - p[0])
        longest = max(np.sum((p[i] - p[j]) ** 2) for i, j in ((0, 1), (1, 2), (2, 0)))
        if not np.linalg.norm(c) > geo.DEGENERATE_TOL * longest:  # a degenerate face: no normal
            continue
        for k in range(3):
            a, b = p[(k + 1) % 3] - p[k], p[(k + 2) % 3] - p[k]
            theta = math.atan2(np.linalg.norm(np.cross(a, b)), float(a @ b))
            N[f[k]] += theta * c / np.linalg.norm(c)
    length = np.linalg.norm(N, axis=1)
    out = np.tile(geo.FALLBACK_NORMAL, (len(V), 1))
    out[length > 1e-12] = N[length > 1e-12] / length[length > 1e-12, None]
    return out


def test_vectorised_normals_equal_the_per_corner_definition(rng):
    V, F = icosphere(2, (1.2, 0.7, 0.5))
    V = bend(V, 0.7) + 0.01 * rng.normal(size=V.shape)
    assert np.abs(geo.vertex_normals(V, F) - _loop_normals(V, F)).max() < 1e-12
    Va, Fa = awkward_target(1)
    assert np.abs(geo.vertex_normals(Va, Fa) - _loop_normals(Va, Fa)).max() < 1e-12


def test_normals_agree_with_libigl_angle_weighting_on_a_clean_mesh(rng):
    V, F = icosphere(3, (1.0, 0.6, 0.3))
    V = bend(V, 0.5)
    ref = igl.per_vertex_normals(V, F, igl.PER_VERTEX_NORMALS_WEIGHTING_TYPE_ANGLE)
    assert np.abs(geo.vertex_normals(V, F) - ref).max() < 1e-12


def test_sphere_normals_converge_to_the_radius():
    """Exact on the icosahedron (by symmetry) and once subdivided; then the error of the unit sphere's
    normals at least halves with each subdivision (first order: the subdivided triangles are not all
    alike around a vertex)."""
    errors = []
    for level in range(1, 5):
        V, F = icosphere(level, (1, 1, 1))
        errors.append(np.linalg.norm(geo.vertex_normals(V, F) - V, axis=1).max())
    assert errors[0] < 1e-15 and errors[1] < 0.011
    assert all(a / b > 1.9 for a, b in zip(errors[1:], errors[2:])), errors


def test_normals_turn_with_a_rigid_motion_and_ignore_scale(rng):
    V, F = icosphere(2, (1.1, 0.8, 0.6))
    V = bend(V, 0.4)
    N = geo.vertex_normals(V, F)
    R = random_rotation(rng)
    t = rng.normal(size=3) * 10
    assert np.abs(geo.vertex_normals(V @ R.T + t, F) - N @ R.T).max() < 1e-12
    assert np.abs(geo.vertex_normals(3.7 * V, F) - N).max() < 1e-12
    for s in (1e-150, 1e150):  # no product over- or underflows
        assert np.abs(geo.vertex_normals(s * V, F) - N).max() < 1e-12
    X = np.stack([V, V @ R.T])
    assert np.array_equal(geo.vertex_normals(X, F), np.stack([N, geo.vertex_normals(V @ R.T, F)]))


def test_degenerate_faces_change_nothing_and_isolated_vertices_get_the_fallback():
    V, F = icosphere(2)
    Vd, Fd = with_degenerate_faces(V, F)
    Vi, Fi = with_isolated_vertices(Vd, Fd)
    N = geo.vertex_normals(Vi, Fi)
    assert np.isfinite(N).all() and np.allclose(np.linalg.norm(N, axis=1), 1)
    bad = geo.degenerate_faces(Vi, Fi)
    assert bad.sum() == 3  # a repeated corner, three collinear points, a sliver of height 1e-12
    np.testing.assert_allclose(N, geo.vertex_normals(Vi, Fi[~bad]), atol=1e-12)
    assert np.array_equal(N[-3:], np.tile(geo.FALLBACK_NORMAL, (3, 1)))  # isolated
    on_degenerate_only = [len(V), len(V) + 1]  # the collinear face's middle, the flat sliver's apex
    assert np.array_equal(N[on_degenerate_only], np.tile(geo.FALLBACK_NORMAL, (2, 1)))
    assert np.abs(N[: len(V)] - geo.vertex_normals(V, F)).max() < 1e-2  # slivers tilt their corners little


# ----------------------------------------------------------------------------------------------------
# what the writers store
# ----------------------------------------------------------------------------------------------------


def _obj_normals(path):
    """``vn`` lines and the faces' corners of an OBJ file, parsed here (not by the project)."""
    lines = path.read_text().splitlines()
    vn = np.array([[float(x) for x in ln.split()[1:]] for ln in lines if ln.startswith("vn ")])
    corners = [ln.split()[1:] for ln in lines if ln.startswith("f ")]
    return vn, corners


def test_obj_output_carries_one_normal_per_vertex(tmp_path, rng):
    V, F = icosphere(2)
    V = bend(V, 0.6) @ random_rotation(rng).T
    write_mesh(tmp_path / "m.obj", V, F)
    V2, F2 = read_mesh(tmp_path / "m.obj")
    assert np.array_equal(V2, V) and np.array_equal(F2, F)  # positions still exact
    vn, corners = _obj_normals(tmp_path / "m.obj")
    assert vn.shape == V.shape and np.abs(vn - geo.vertex_normals(V2, F2)).max() < 1e-8
    assert all(c == [f"{i + 1}//{i + 1}" for i in f] for c, f in zip(corners, F2.tolist()))
    write_mesh(tmp_path / "plain.obj", V, F, normals=False)
    vn, corners = _obj_normals(tmp_path / "plain.obj")
    assert vn.size == 0 and corners[0] == [str(i + 1) for i in F[0]]


def _ply_vertices(path):
    """The vertex element of a binary PLY, its dtype built from the header (not by the project)."""
    data = path.read_bytes()
    head, body = data.split(b"end_header\n", 1)
    props, n = [], None
    for line in head.decode().splitlines():
        if line.startswith("element vertex"):
            n = int(line.split()[2])
        elif line.startswith("element"):
            n_done = True
            break
        elif line.startswith("property") and n is not None:
            _, typ, name = line.split()
            props.append((name, {"double": "<f8", "float": "<f4"}[typ]))
    assert n_done
    return np.frombuffer(body, np.dtype(props), count=n)


def test_ply_output_carries_nx_ny_nz(tmp_path, rng):
    V, F = icosphere(2)
    V = bend(V, -0.5)
    write_mesh(tmp_path / "m.ply", V, F)
    V2, F2 = read_mesh(tmp_path / "m.ply")
    assert np.array_equal(V2, V) and np.array_equal(F2, F)
    rec = _ply_vertices(tmp_path / "m.ply")
    N = np.stack([rec["nx"], rec["ny"], rec["nz"]], axis=1).astype(np.float64)
    assert np.abs(N - geo.vertex_normals(V, F)).max() < 2 * F32
    assert np.array_equal(np.stack([rec["x"], rec["y"], rec["z"]], axis=1), V)
    write_mesh(tmp_path / "plain.ply", V, F, normals=False)
    assert "nx" not in _ply_vertices(tmp_path / "plain.ply").dtype.names


def test_off_output_has_no_normals(tmp_path):
    V, F = icosphere(1)
    write_mesh(tmp_path / "m.off", V, F)
    assert (tmp_path / "m.off").read_text().startswith("OFF\n")


def _rotating_set(rng):
    """A neutral and three shapes: a bend, a rigid rotation of the whole neutral, a local bump."""
    V, F = icosphere(2, (1.0, 0.8, 0.6))
    R = random_rotation(rng)
    bump = V * (1 + 0.2 * np.exp(-20 * np.sum((V - V[0]) ** 2, axis=1)))[:, None]
    shapes = np.stack([bend(V, 0.5), V @ R.T, bump])
    return V, F, shapes, R


def _pygltflib_normals(path):
    """NORMAL of the primitive and of each target, through pygltflib's own accessors."""
    import pygltflib

    g = pygltflib.GLTF2().load(str(path))
    blob = g.binary_blob()

    def read(i):
        a, v = g.accessors[i], g.bufferViews[g.accessors[i].bufferView]
        start = (v.byteOffset or 0) + (a.byteOffset or 0)
        return np.frombuffer(blob, "<f4", a.count * 3, start).reshape(-1, 3).astype(np.float64)

    prim = g.meshes[0].primitives[0]
    targets = [t if isinstance(t, dict) else vars(t) for t in prim.targets]
    return (
        read(prim.attributes.POSITION),
        read(prim.attributes.NORMAL),
        [(read(t["POSITION"]), read(t["NORMAL"])) for t in targets],
    )


def test_gltf_normals_and_morph_target_normal_deltas(tmp_path, rng):
    V, F, shapes, R = _rotating_set(rng)
    p = tmp_path / "s.glb"
    write_gltf_blendshapes(p, V, F, shapes - V, ["bend", "turn", "bump"])
    N0, F2, D, names, info = read_gltf_blendshapes(p)
    P, Nf, targets = _pygltflib_normals(p)
    assert np.array_equal(P, N0) and np.array_equal(Nf, info["normals"])
    assert np.abs(info["normals"] - geo.vertex_normals(N0, F2)).max() < 4 * F32
    for k, (dP, dN) in enumerate(targets):
        assert np.array_equal(dP, D[k]) and np.array_equal(dN, info["normal_deltas"][k])
        shape_normals = geo.vertex_normals(N0 + D[k], F2)  # the normals of the stored shape
        assert np.abs(Nf + dN - shape_normals).max() < 8 * F32, names[k]
    turned = info["normals"] + info["normal_deltas"][1]  # the rigidly turned shape's normals turn with it
    assert np.abs(turned - info["normals"] @ R.T).max() < 1e-5
    assert np.abs(info["normal_deltas"][2][np.linalg.norm(V - V[0], axis=1) > 1.2]).max() < 1e-6


def test_gltf_without_normals_when_asked(tmp_path, rng):
    V, F, shapes, _ = _rotating_set(rng)
    for ext in ("glb", "gltf"):
        write_blendshapes(
            tmp_path / f"s.{ext}", BlendshapeSet.from_shapes(V, F, shapes, "abc"), normals=False
        )
        info = read_gltf_blendshapes(tmp_path / f"s.{ext}")[4]
        assert info["normals"] is None and info["normal_deltas"] is None
        assert '"NORMAL"' not in (tmp_path / f"s.{ext}").read_bytes().decode("latin-1")


def test_gltf_normals_of_an_awkward_mesh_are_unit(tmp_path):
    V, F = awkward_target(1)
    D = np.stack([bend(V, 0.3) - V])
    write_gltf_blendshapes(tmp_path / "a.gltf", V, F, D, ["bend"])
    info = read_gltf_blendshapes(tmp_path / "a.gltf")[4]
    assert np.isfinite(info["normal_deltas"]).all()
    assert np.allclose(np.linalg.norm(info["normals"], axis=1), 1, atol=1e-6)


def test_gltf_files_with_normals_pass_the_khronos_validator(tmp_path, rng):
    """The files of the two tests above, made the same way, in one run of node (only this test needs
    it): no errors, and no warnings on the set's."""
    V, F, shapes, _ = _rotating_set(rng)
    write_gltf_blendshapes(tmp_path / "s.glb", V, F, shapes - V, ["bend", "turn", "bump"])
    Va, Fa = awkward_target(1)
    write_gltf_blendshapes(tmp_path / "a.gltf", Va, Fa, np.stack([bend(Va, 0.3) - Va]), ["bend"])
    s, a = gltf_reports(tmp_path / "s.glb", tmp_path / "a.gltf")
    assert s["numErrors"] == 0 and s["numWarnings"] == 0, s["messages"]
    assert a["numErrors"] == 0, a["messages"]


def test_folder_sets_carry_normals_per_shape(tmp_path, rng):
    V, F, shapes, _ = _rotating_set(rng)
    write_blendshapes(tmp_path / "set", BlendshapeSet.from_shapes(V, F, shapes, ["a", "b", "c"]))
    for name, X in zip(["neutral", "a", "b", "c"], [V, *shapes]):
        vn, _ = _obj_normals(tmp_path / "set" / f"{name}.obj")
        assert np.abs(vn - geo.vertex_normals(X, F)).max() < 1e-8


def test_usd_outputs_author_no_normals(tmp_path, rng):
    """USD keeps its convention: subdivisionScheme "none" and no authored normals, which USD's
    renderers and importers shade with smooth normals of the points (see write_blendshapes)."""
    pytest.importorskip("pxr")
    from pxr import Usd, UsdGeom

    V, F, shapes, _ = _rotating_set(rng)
    write_blendshapes(tmp_path / "s.usda", BlendshapeSet.from_shapes(V, F, shapes, ["a", "b", "c"]))
    stage = Usd.Stage.Open(str(tmp_path / "s.usda"))
    mesh = next(UsdGeom.Mesh(p) for p in stage.Traverse() if p.IsA(UsdGeom.Mesh))
    assert not mesh.GetNormalsAttr().HasAuthoredValue()
    assert mesh.GetSubdivisionSchemeAttr().Get() == "none"
    assert re.search(r"normalOffsets", (tmp_path / "s.usda").read_text()) is None


# ----------------------------------------------------------------------------------------------------
# the commands pass the choice on
# ----------------------------------------------------------------------------------------------------


def test_commands_write_normals_unless_told_not_to(tmp_path, rng):
    """transfer (one batch and several), blendshapes and batch write OBJ ``vn`` / glTF ``NORMAL`` of
    the pose they write, and none with ``--no-normals`` / ``normals: false``."""
    from deftransfer.cli import main

    V, F = icosphere(2, (1.0, 0.8, 0.6))
    write_mesh(tmp_path / "src.obj", V, F, normals=False)
    write_mesh(tmp_path / "tgt.obj", V * [1.2, 0.9, 1.0], F, normals=False)
    (tmp_path / "pairs.txt").write_text("".join(f"{i} {i}\n" for i in range(len(F))))
    c = tmp_path / "c.npz"
    argv = [
        "correspond",
        tmp_path / "src.obj",
        tmp_path / "tgt.obj",
        "--triangle-pairs",
        tmp_path / "pairs.txt",
    ]
    assert main([str(a) for a in [*argv, "-o", c, "-q"]]) == 0
    (tmp_path / "poses").mkdir()
    for k in range(3):
        write_mesh(tmp_path / "poses" / f"p{k}.obj", bend(V, 0.2 * (k + 1)), F, normals=False)
    poses = sorted((tmp_path / "poses").glob("*.obj"))

    def has_normals(path):
        vn, _ = _obj_normals(path)
        if vn.size:
            Y, F2 = read_mesh(path)
            assert np.abs(vn - geo.vertex_normals(Y, F2)).max() < 1e-8, path
        return bool(vn.size)

    for extra, want in (([], True), (["--no-normals"], False)):
        out = tmp_path / f"t{want}"
        assert main([str(a) for a in ["transfer", c, *poses, "-o", out, "-q", *extra]]) == 0
        assert [has_normals(out / p.name) for p in poses] == [want] * 3, extra
        from deftransfer.io.sequences import write_sequence  # a sequence in, a folder of meshes out

        write_sequence(tmp_path / "seq.npz", np.stack([read_mesh(p)[0] for p in poses]), F)
        out = tmp_path / f"s{want}"
        assert main([str(a) for a in ["transfer", c, tmp_path / "seq.npz", "-o", out, "-q", *extra]]) == 0
        assert [has_normals(p) for p in sorted(out.glob("*.obj"))] == [want] * 3, extra
    write_blendshapes(tmp_path / "set.glb", BlendshapeSet.from_shapes(V, F, bend(V, 0.3)[None], ["b"]))
    for extra, want in (([], True), (["--no-normals"], False)):
        out = tmp_path / f"set-{want}.glb"
        assert main([str(a) for a in ["blendshapes", c, tmp_path / "set.glb", "-o", out, "-q", *extra]]) == 0
        info = read_gltf_blendshapes(out)[4]
        assert (info.get("normals") is not None) == want
    for flag, want in (("", True), ("    normals: false\n", False)):
        jobs = tmp_path / f"jobs{want}.yaml"
        jobs.write_text(
            f"jobs:\n  - correspondence: {c}\n    poses: {tmp_path / 'poses'}\n    output: w\n{flag}"
        )
        out = tmp_path / f"b{want}"
        assert main([str(a) for a in ["batch", jobs, "-o", out, "--workers", "0", "-q"]]) == 0
        assert [has_normals(out / "w" / p.name) for p in poses] == [want] * 3
