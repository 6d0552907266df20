"""Degenerate and awkward meshes: zero-area and near-degenerate triangles, non-manifold edges,
unreferenced vertices, several parts, holes. Each is handled as documented in docs/errors.md or refused
with a pointer to ``deftransfer clean``; no output ever holds NaN or Inf; no libigl routine that could
crash on such input is called without a precondition check (the runs that could crash go to a
subprocess, so that a segfault fails the test instead of killing pytest)."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from _awkward import (
    awkward_target,
    with_degenerate_faces,
    with_fin,
    with_hole,
    with_isolated_vertices,
    with_second_part,
)
from _meshes import bend, icosphere, random_rotation
from deftransfer import geometry as geo
from deftransfer._checks import InputError
from deftransfer.cli import main
from deftransfer.correspondence import compute_correspondence
from deftransfer.io import read_mesh, write_mesh
from deftransfer.transfer import DeformationTransfer

SRC = Path(__file__).resolve().parents[1] / "src" / "deftransfer"


def nearest_centroid_pairs(Vs, Fs, Vt, Ft):
    cs, ct = Vs[Fs].mean(1), Vt[Ft].mean(1)
    near_t = np.argmin(((ct[:, None] - cs[None]) ** 2).sum(-1), axis=1)
    near_s = np.argmin(((cs[:, None] - ct[None]) ** 2).sum(-1), axis=1)
    return np.unique(np.r_[np.c_[near_t, np.arange(len(Ft))], np.c_[np.arange(len(Fs)), near_s]], axis=0)


# ----------------------------------------------------------------------------------------------------
# degenerate triangles: left out of the energy, counted, output finite
# ----------------------------------------------------------------------------------------------------


def test_degenerate_faces_are_classified_as_documented():
    V, F = with_degenerate_faces(*icosphere(2))
    deg = geo.degenerate_faces(V, F)
    n = len(icosphere(2)[1])
    # repeated corner, three collinear points, sliver of relative area 1e-12: out; sliver of 1e-4: in
    assert deg[n:].tolist() == [True, True, True, False] and not deg[:n].any()


def test_degenerate_triangles_through_the_cli(tmp_path, capsys):
    Vs, Fs = with_degenerate_faces(*icosphere(2))
    Vt, Ft = awkward_target()
    pairs = nearest_centroid_pairs(Vs, Fs, Vt, Ft)
    write_mesh(tmp_path / "src.obj", Vs, Fs)
    write_mesh(tmp_path / "tgt.ply", Vt, Ft)
    np.savetxt(tmp_path / "pairs.txt", pairs, fmt="%d")
    P = bend(Vs, 0.5)
    P[Fs[0]] = P[Fs[0, 0]]  # a triangle collapsed to a point in the pose
    write_mesh(tmp_path / "pose.obj", P, Fs)
    argv = [
        "correspond",
        tmp_path / "src.obj",
        tmp_path / "tgt.ply",
        "--triangle-pairs",
        tmp_path / "pairs.txt",
    ]
    assert main([str(a) for a in [*argv, "-o", tmp_path / "c.npz", "-q"]]) == 0
    code = main(
        [
            str(a)
            for a in [
                "transfer",
                tmp_path / "c.npz",
                tmp_path / "pose.obj",
                "-o",
                tmp_path / "out",
                "--stats",
                tmp_path / "t.json",
            ]
        ]
    )
    err = capsys.readouterr().err
    assert code == 0, err
    n_deg_t = int(geo.degenerate_faces(Vt, Ft).sum())
    n_deg_s = int(geo.degenerate_faces(Vs, Fs).sum())
    assert n_deg_t == 6 and n_deg_s == 3
    assert f"; {n_deg_t} degenerate target triangles left out" in err
    report = json.loads((tmp_path / "t.json").read_text())["report"]
    assert report["n_degenerate_source"] == n_deg_s and report["n_degenerate_target"] == n_deg_t
    assert (
        report["n_dropped_pairs"] > 0 and report["n_components"] == 2 and report["n_isolated_vertices"] >= 3
    )
    V, F = read_mesh(tmp_path / "out" / "pose.obj")
    assert V.shape == Vt.shape and np.array_equal(F, Ft) and np.isfinite(V).all()


def test_every_pair_degenerate_is_refused():
    V = np.array([[0.0, 0, 0], [1, 0, 0], [2, 0, 0], [3, 0, 0]])
    F = np.array([[0, 1, 2], [1, 2, 3]])
    with pytest.raises(
        InputError, match="no usable triangle pair: every pair involves a degenerate triangle"
    ):
        DeformationTransfer(V, F, V, F, [[0, 0], [1, 1]])


# ----------------------------------------------------------------------------------------------------
# awkward targets: documented behaviour, invariants still hold
# ----------------------------------------------------------------------------------------------------

TARGETS = {
    "non-manifold edge": lambda: with_fin(*icosphere(2, (1.1, 0.8, 0.6))),
    "unreferenced vertices": lambda: with_isolated_vertices(*icosphere(2, (1.1, 0.8, 0.6))),
    "two parts": lambda: with_second_part(*icosphere(2, (1.1, 0.8, 0.6))),
    "hole": lambda: with_hole(*icosphere(2, (1.1, 0.8, 0.6))),
    "degenerate faces": lambda: with_degenerate_faces(*icosphere(2, (1.1, 0.8, 0.6))),
    "all at once": awkward_target,
}


@pytest.mark.parametrize("formulation", ["gradient", "paper"])
@pytest.mark.parametrize("kind", sorted(TARGETS))
def test_awkward_targets(kind, formulation):
    Vs, Fs = icosphere(2)
    Vt, Ft = TARGETS[kind]()
    dt = DeformationTransfer(Vs, Fs, Vt, Ft, nearest_centroid_pairs(Vs, Fs, Vt, Ft), formulation=formulation)
    diag = geo.bounding_box_diagonal(Vt)
    rep = dt.report
    # A kept near-degenerate sliver (relative area 1e-4) costs conditioning: round-off grows to ~1e-8.
    tol = (1e-7 if "degenerate" in kind or kind == "all at once" else 1e-9) * diag
    # rest pose in, target rest pose out
    assert np.abs(dt.transfer(Vs) - Vt).max() < tol
    # a rigid motion of the source moves the whole target rigidly (parts and isolated vertices too:
    # a translation exactly, a rotation about each part's own matched region)
    rng = np.random.default_rng(7)
    R, t = random_rotation(rng), rng.normal(size=3)
    out = dt.transfer(Vs @ R.T + t)
    assert np.isfinite(out).all()
    used = np.zeros(len(Vt), bool)
    used[Ft[~geo.degenerate_faces(Vt, Ft)].ravel()] = True
    if rep.n_components == 1:
        assert geo.translation_free_errors(out[used], Vt[used] @ R.T).max() < 10 * tol
    iso = ~used
    assert rep.n_isolated_vertices == int(iso.sum())
    shifted = dt.transfer(Vs + t)
    assert np.abs(shifted - (Vt + t)).max() < tol  # isolated vertices follow the mean displacement
    expected_parts = 2 if kind in ("two parts", "all at once") else 1
    assert rep.n_components == expected_parts


def test_awkward_sources_in_the_correspondence():
    """Refused with a pointer to `deftransfer clean` where the solve would be singular, else solved."""
    Vt, Ft = icosphere(2, (1.1, 0.8, 0.6))
    V, F = icosphere(2)
    mk = np.c_[[0, 11, 30, 70, 100], [0, 11, 30, 70, 100]]
    with pytest.raises(InputError, match=r"3 vertices lie on no triangle .*deftransfer clean"):
        compute_correspondence(*with_isolated_vertices(V, F), Vt, Ft, mk)
    with pytest.raises(
        InputError, match=r"1 of its 2 connected components hold no marker.*deftransfer clean"
    ):
        compute_correspondence(*with_second_part(V, F), Vt, Ft, mk)
    # With identity standing in for a degenerate frame, E_I and E_S would pull towards a wrong shape
    # (measured: target coverage 66 % instead of 100 % here), so such sources are refused.
    with pytest.raises(InputError, match=r"3 triangles are degenerate .*first: face 320.*deftransfer clean"):
        compute_correspondence(*with_degenerate_faces(V, F), Vt, Ft, mk)
    Vh, Fh = with_hole(V, F, 3)
    mk_h = np.c_[mk[:, 0] - (mk[:, 0] > 3), mk[:, 1]]
    V2, F2 = with_second_part(V, F)
    Vt2, Ft2 = with_second_part(Vt, Ft)
    mk_2 = np.r_[mk, mk + len(V)]
    cases = [(*with_fin(V, F), Vt, Ft, mk), (Vh, Fh, Vt, Ft, mk_h), (V2, F2, Vt2, Ft2, mk_2)]
    for Vs, Fs, Vt_, Ft_, m in cases:
        res = compute_correspondence(Vs, Fs, Vt_, Ft_, m)
        assert np.isfinite(res.V_src_deformed).all() and res.coverage_target > 0.95
        out = DeformationTransfer(Vs, Fs, Vt_, Ft_, res.pairs).transfer(bend(Vs, 0.3))
        assert np.isfinite(out).all()


# ----------------------------------------------------------------------------------------------------
# libigl: only routines that are safe on any mesh, or guarded
# ----------------------------------------------------------------------------------------------------

#: libigl routines the package may call on any valid (V, F): each is run on random triangle soups
#: (non-manifold, degenerate, repeated corners, unreferenced vertices) in the subprocess test below.
IGL_SAFE = {"AABB", "is_edge_manifold", "point_mesh_squared_distance", "barycentric_coordinates"}
#: Routines that assume an edge-manifold mesh: each call must follow an ``igl.is_edge_manifold`` check.
IGL_NEEDS_EDGE_MANIFOLD = {"triangle_triangle_adjacency"}
#: Routines on matrices, not meshes (the "igl" solver backend): fuzzed below on singular and
#: indefinite matrices; refusals of indefinite ones are tested for every backend in test_transfer.
IGL_MATRIX = {"min_quad_with_fixed_data", "min_quad_with_fixed_precompute", "min_quad_with_fixed_solve"}


def test_no_unguarded_libigl_calls():
    found = []
    for path in sorted(SRC.glob("*.py")):
        text = path.read_text()
        for m in re.finditer(r"\bigl\.([A-Za-z_]\w*)\s*\(", text):
            name = m.group(1)
            found.append(name)
            if name in IGL_NEEDS_EDGE_MANIFOLD:
                func = text[: m.start()].rsplit("\ndef ", 1)[-1]  # the enclosing function up to the call
                assert "igl.is_edge_manifold(" in func, f"{path.name}: igl.{name} without a manifold check"
            else:
                assert name in IGL_SAFE | IGL_MATRIX, (
                    f"{path.name} calls igl.{name}: check it on non-manifold and degenerate input "
                    "(add it to the fuzz below) or guard it"
                )
    assert "AABB" in found and "triangle_triangle_adjacency" in found


LIBIGL_FUZZ = """
import numpy as np, igl
rng = np.random.default_rng(2024)
for it in range(1500):
    n = int(rng.integers(1, 12)); m = int(rng.integers(1, 20))
    F = rng.integers(0, n, size=(m, 3)).astype(np.int64)
    V = rng.normal(size=(n, 3))
    if it % 3 == 0: V[:, 2] = 0.0            # flat: coplanar, many collinear
    if it % 7 == 0: V[:] = V[0]              # every vertex at one point
    if igl.is_edge_manifold(F)[0]:
        TT, TTi = igl.triangle_triangle_adjacency(F)
        assert TT.shape == F.shape
    tree = igl.AABB(); tree.init(V, F)
    P = rng.normal(size=(4, 3))
    d2, I, C = tree.squared_distance(V, F, P)
    assert np.isfinite(d2).all() and ((0 <= I) & (I < m)).all()
    d2, I, C = igl.point_mesh_squared_distance(P, V, F)
    assert np.isfinite(d2).all()
    T = F[I]
    B = igl.barycentric_coordinates(np.ascontiguousarray(C), V[T[:, 0]], V[T[:, 1]], V[T[:, 2]])
    assert B.shape == (4, 3)   # may be NaN on a degenerate triangle, but returns
import scipy.sparse as sp
for K in (sp.csc_matrix((3, 3)), sp.diags([1.0, -1.0, 2.0]).tocsc(), sp.csc_matrix(np.ones((3, 3)))):
    d = igl.min_quad_with_fixed_data()
    try:
        igl.min_quad_with_fixed_precompute(K, np.zeros(0, np.int64), sp.csc_matrix((0, 3)), True, d)
        igl.min_quad_with_fixed_solve(d, np.ones((3, 2)), np.zeros((0, 2)), np.zeros((0, 2)))
    except RuntimeError:
        pass   # refused: CholeskyFactor turns this into NotPositiveDefiniteError
print("ok")
"""


def test_libigl_routines_survive_non_manifold_and_degenerate_soups():
    r = subprocess.run([sys.executable, "-c", LIBIGL_FUZZ], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and r.stdout.strip() == "ok", (r.returncode, r.stderr[-2000:])


def test_non_manifold_end_to_end_in_a_subprocess(tmp_path):
    """correspond and transfer through ``python -m deftransfer.cli`` on non-manifold, degenerate,
    two-part meshes with holes and unreferenced target vertices; a crash would show as a signal."""
    V, F = icosphere(2)
    V1, F1 = with_fin(*with_hole(V, F, 3))
    Vs, Fs = with_second_part(V1, F1)
    Vt, Ft = awkward_target()  # degenerate faces too: a target may have them, a source may not
    n1 = len(V1)
    picks = np.array([0, 11, 30, 70, 100, 150])
    # both lost vertex 3 to a hole; the target's second part starts after its first and its extras
    n1_t = (len(Vt) - 3) // 2
    mk = np.r_[np.c_[picks, picks], np.c_[picks + n1, picks + n1_t]]
    assert np.abs(Vs[picks] * [1.1, 1.0, 1.0] - Vt[picks]).max() < 1e-12  # the markers do match
    write_mesh(tmp_path / "src.off", Vs, Fs)
    write_mesh(tmp_path / "tgt.obj", Vt, Ft)
    np.savetxt(tmp_path / "m.txt", mk, fmt="%d")
    for i, a in enumerate((0.3, -0.4)):
        write_mesh(tmp_path / f"pose-{i}.ply", bend(Vs, a), Fs)
    cli = [sys.executable, "-m", "deftransfer.cli"]
    d = str(tmp_path)
    steps = [
        ["correspond", f"{d}/src.off", f"{d}/tgt.obj", "--markers", f"{d}/m.txt", "-o", f"{d}/c.npz", "-q"],
        [
            "transfer",
            f"{d}/c.npz",
            f"{d}/pose-*.ply",
            "-o",
            f"{d}/out",
            "--format",
            "off",
            "--formulation",
            "paper",
        ],
    ]
    for argv in steps:
        r = subprocess.run([*cli, *argv], capture_output=True, text=True, timeout=300)
        assert r.returncode == 0, (
            f"{argv[0]} exited with {r.returncode} (negative: killed by a signal)\n{r.stderr[-3000:]}"
        )
    for i in range(2):
        Vo, Fo = read_mesh(tmp_path / "out" / f"pose-{i}.off")
        assert Vo.shape == Vt.shape and np.array_equal(Fo, Ft) and np.isfinite(Vo).all()
    assert "degenerate target triangles left out" in r.stderr
