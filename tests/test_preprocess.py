"""Preprocessing (deftransfer.preprocess): cleaning with a vertex map, remeshing, carrying back.

The dirty meshes are made here from clean ones, so that what cleaning should give back is known
exactly: duplicated vertices (a crack through a vertex's fan), zero-area faces, a duplicated face, a
small non-manifold fin and a one-triangle hole.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import igl
import numpy as np
import pytest

from _meshes import bend, icosphere, tetrahedron
from deftransfer import geometry as geo
from deftransfer._checks import InputError
from deftransfer.cli import main
from deftransfer.io import load_correspondence, read_mesh, write_mesh
from deftransfer.preprocess import carry_pairs_back, clean_mesh, remap_markers, remesh
from deftransfer.transfer import DeformationTransfer
from deftransfer.workflows import correspond_preprocessed, correspond_resampled

# ----------------------------------------------------------------------------------------------------
# dirty copies of a clean mesh
# ----------------------------------------------------------------------------------------------------


@dataclass
class Dirty:
    V: np.ndarray
    F: np.ndarray
    src: np.ndarray  # original vertex of each dirty vertex, -1 for the fin's tip
    copy_of: dict  # original vertex -> its duplicate's index
    hole: int | None  # index (in the original F) of the face removed to make a hole
    tip: int  # the fin's tip vertex
    n_null: int  # zero-area faces added
    n_dup_faces: int

    def pose(self, X: np.ndarray) -> np.ndarray:
        """A pose (T, n, 3) of the clean mesh as a pose of the dirty copy (the tip rides on vertex 0)."""
        out = X[..., np.where(self.src >= 0, self.src, 0), :].copy()
        out[..., self.tip, :] = X[..., 0, :] + (self.V[self.tip] - self.V[0])
        return out


def _neighbour(F, v: int) -> int:
    """A vertex sharing an edge with v."""
    f = F[np.flatnonzero((F == v).any(axis=1))[0]]
    return int(f[f != v][0])


def make_dirty(V, F, rng, *, n_dup=10, hole=True, dup_vertices=None) -> Dirty:
    """Dirty copy of a clean closed mesh. Copies are appended after the original vertices, dirt faces
    after the original faces, so the original indices stay valid (as in a real export)."""
    V, F = np.asarray(V, float), np.asarray(F, np.int64)
    n, m = V.shape[0], F.shape[0]
    dup = np.asarray(dup_vertices if dup_vertices is not None else rng.choice(n, n_dup, replace=False))
    Vd, src, Fd = [V, V[dup]], [np.arange(n), dup], F.copy()
    copy_of = {}
    for k, v in enumerate(dup.tolist()):
        copy_of[v] = n + k
        for f in np.flatnonzero((F == v).any(axis=1))[::2]:  # half of its fan uses the copy: a crack
            Fd[f][Fd[f] == v] = n + k
    extra = []
    # Zero-area faces: a repeated corner, and two corners at one position (a vertex and its copy).
    edges = F[rng.choice(m, 3, replace=False)]
    extra += [[a, a, b] for a, b, _ in edges[:2]]
    a0 = int(dup[0])
    extra.append([a0, copy_of[a0], _neighbour(F, a0)])
    # A fin on the edge (a, b) of face f: half the area of the smaller face on that edge.
    f = int(rng.integers(m))
    a, b = int(F[f, 0]), int(F[f, 1])
    on_edge = np.flatnonzero((F == a).any(axis=1) & (F == b).any(axis=1))
    small = 0.5 * geo.double_areas(V, F)[on_edge].min()
    L = np.linalg.norm(V[b] - V[a])
    tip = 0.5 * (V[a] + V[b]) + (small / L) * geo.face_normals(V, F)[f]
    tip_index = n + dup.size
    Vd.append(tip[None])
    src.append(np.array([-1]))
    extra.append([b, a, tip_index])
    # A duplicated face, with the opposite orientation.
    g = int((f + m // 3) % m)
    extra.append(F[g, [0, 2, 1]].tolist())
    h = None
    keep = np.ones(m, bool)
    if hole:  # a face away from the fin's edge (a fin next to the hole would just fill it)
        far = np.flatnonzero(~(F == a).any(axis=1) & ~(F == b).any(axis=1))
        h = int(far[(f + m // 2) % far.size])
        keep[h] = False
    return Dirty(
        V=np.concatenate(Vd),
        F=np.r_[Fd[keep], np.array(extra, np.int64)],
        src=np.concatenate(src),
        copy_of=copy_of,
        hole=h,
        tip=tip_index,
        n_null=3,
        n_dup_faces=1,
    )


def oriented(F) -> set:
    """Faces as a set of oriented triangles (each rotated to start at its smallest index)."""
    F = np.asarray(F)
    r = np.argmin(F, axis=1)
    return {tuple(np.roll(x, -k)) for x, k in zip(F.tolist(), r.tolist())}


@pytest.fixture
def ellipsoid():
    return icosphere(3)


@pytest.fixture
def dirty(ellipsoid):
    return make_dirty(*ellipsoid, np.random.default_rng(3))


# ----------------------------------------------------------------------------------------------------
# pymeshlab stays out of the core
# ----------------------------------------------------------------------------------------------------


def test_core_modules_do_not_load_pymeshlab():
    code = (
        "import sys\n"
        "import deftransfer.cli, deftransfer.correspondence, deftransfer.transfer, deftransfer.preprocess\n"
        "deftransfer.cli.build_parser()\n"
        "print('pymeshlab' in sys.modules)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False", out.stderr


# ----------------------------------------------------------------------------------------------------
# clean_mesh
# ----------------------------------------------------------------------------------------------------


def test_cleaning_a_dirty_copy_gives_back_the_mesh(ellipsoid, dirty):
    V, F = ellipsoid
    c = clean_mesh(dirty.V, dirty.F, close_holes=3)
    # The positions are the original ones, bit for bit, in the original order.
    assert np.array_equal(c.V.view(np.int64), V.view(np.int64))
    assert np.array_equal(c.vertex_map, np.arange(V.shape[0]))
    # Kept faces in their original order and corner order; the closed hole is the removed triangle,
    # appended, with the orientation of its neighbours.
    assert np.array_equal(c.F[:-1], np.delete(F, dirty.hole, axis=0))
    assert oriented(c.F[-1:]) == oriented(F[[dirty.hole]])
    assert c.face_map[-1] == -1
    r = c.report
    assert r["merged_vertices"] == len(dirty.copy_of)
    assert r["removed_vertices"] == 1  # the fin's tip
    assert r["removed_faces"] == dirty.n_null + dirty.n_dup_faces + 1  # + the fin
    assert r["added_faces"] == 1 and r["split_vertices"] == 0 and r["flipped_faces"] == 0
    assert [s["filter"] for s in r["filters"]][:2] == [
        "remove_degenerate_faces",
        "meshing_remove_duplicate_vertices",
    ]
    fin = next(s for s in r["filters"] if s["filter"] == "meshing_repair_non_manifold_edges")
    assert fin["faces_before"] - fin["faces_after"] == 1
    holes = next(s for s in r["filters"] if s["filter"] == "meshing_close_holes")
    assert holes["closed_holes"] == 1 and holes["new_faces"] == 1


def test_pymeshlab_null_face_filter_gives_the_same_mesh(dirty):
    """With degenerate=False the zero-area faces go through pymeshlab's own filters instead."""
    a = clean_mesh(dirty.V, dirty.F, close_holes=3)
    b = clean_mesh(dirty.V, dirty.F, close_holes=3, degenerate=False)
    assert np.array_equal(a.V, b.V) and np.array_equal(a.F, b.F)
    assert np.array_equal(a.vertex_map, b.vertex_map) and np.array_equal(a.face_map, b.face_map)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_vertex_map_points_at_the_same_positions(seed):
    V, F = icosphere(2)
    d = make_dirty(V, F, np.random.default_rng(seed), n_dup=15)
    c = clean_mesh(d.V, d.F, close_holes=3)
    assert c.vertex_map.dtype == np.int64 and c.vertex_map.shape == (c.V.shape[0],)
    assert np.array_equal(c.V.view(np.int64), d.V[c.vertex_map].view(np.int64))
    # Every kept face has its original's vertices (through the map), in the original corner order.
    kept = c.face_map >= 0
    assert np.array_equal(d.V[c.vertex_map[c.F[kept]]], d.V[d.F[c.face_map[kept]]])
    # original_to_clean: each original vertex's stand-in sits where it was; only the tip is gone.
    o2c = c.original_to_clean
    assert np.flatnonzero(o2c < 0).tolist() == [d.tip]
    ok = o2c >= 0
    assert np.array_equal(c.V[o2c[ok]], d.V[ok])


def test_cleaning_is_idempotent(dirty):
    c1 = clean_mesh(dirty.V, dirty.F, close_holes=3)
    c2 = clean_mesh(c1.V, c1.F, close_holes=3)
    # pymeshlab keeps the order of the faces it keeps (we sort by the face map to be sure): a clean
    # mesh comes back identical, not just equal as a set of faces.
    assert not c2.changed
    assert np.array_equal(c2.V, c1.V) and np.array_equal(c2.F, c1.F)
    assert np.array_equal(c2.vertex_map, np.arange(c1.V.shape[0]))
    assert all(s["vertices_before"] == s["vertices_after"] for s in c2.report["filters"])
    assert all(s["faces_before"] == s["faces_after"] for s in c2.report["filters"])


def test_a_clean_mesh_is_left_alone(ellipsoid):
    V, F = ellipsoid
    Vc, Fc = V.copy(), F.copy()
    c = clean_mesh(V, F)
    assert not c.changed and np.array_equal(c.V, V) and np.array_equal(c.F, F)
    assert np.array_equal(V, Vc) and np.array_equal(F, Fc)  # inputs untouched
    assert np.array_equal(c.apply(bend(V)), bend(V))


def test_orientation_follows_the_majority(ellipsoid):
    V, F = ellipsoid
    rng = np.random.default_rng(5)
    few = rng.choice(F.shape[0], 30, replace=False)
    Fx = F.copy()
    Fx[few] = Fx[few][:, ::-1]
    c = clean_mesh(V, Fx)
    assert oriented(c.F) == oriented(F) and c.report["flipped_faces"] == 30
    # Untouched faces are exactly as given; a flipped face [a, b, c] comes back as [a, c, b].
    rest = np.setdiff1d(np.arange(F.shape[0]), few)
    assert np.array_equal(c.F[rest], F[rest]) and np.array_equal(c.F[few], Fx[few][:, [0, 2, 1]])
    # When most faces are reversed, the mesh is reversed: the majority decides, not face 0.
    Fy = F[:, [0, 2, 1]].copy()
    Fy[few] = F[few]
    c = clean_mesh(V, Fy)
    assert oriented(c.F) == oriented(F[:, [0, 2, 1]]) and c.report["flipped_faces"] == 30
    assert np.array_equal(clean_mesh(V, Fx, orient=False).F, Fx)


def test_a_non_orientable_mesh_keeps_its_orientation():
    """A Möbius strip cannot be oriented: the filter would just move the seam, so nothing is flipped."""
    n = 24
    t = 2 * np.pi * np.arange(n) / n
    V = np.concatenate(
        [
            np.c_[(1 + s * np.cos(t / 2)) * np.cos(t), (1 + s * np.cos(t / 2)) * np.sin(t), s * np.sin(t / 2)]
            for s in (-0.3, 0.3)
        ]
    )  # vertex i: inner edge, n + i: outer edge (they swap once round the strip)
    i = np.arange(n)
    j = (i + 1) % n
    lo, hi = np.where(j > 0, j, n + j), np.where(j > 0, n + j, j)
    F = np.r_[np.c_[i, n + i, lo], np.c_[n + i, hi, lo]].astype(np.int64)
    c = clean_mesh(V, F)
    assert c.report["orientable"] is False and c.report["flipped_faces"] == 0
    assert (
        np.array_equal(c.F, F)
        and c.report["orientation_clashes_after"] == c.report["orientation_clashes_before"]
    )


def test_non_manifold_vertex_is_split_with_the_same_position():
    Vt, Ft = tetrahedron()
    V = np.r_[Vt, -Vt[1:]]  # two tetrahedra touching at vertex 0
    F = np.r_[Ft, np.where(Ft == 0, 0, Ft + 3)[:, ::-1]]
    c = clean_mesh(V, F)
    assert c.V.shape[0] == 8 and c.report["split_vertices"] == 1
    assert np.sort(c.vertex_map).tolist() == [0, 0, 1, 2, 3, 4, 5, 6]
    assert np.array_equal(c.V, V[c.vertex_map])
    assert c.original_to_clean[0] == 0  # the first copy stands for it
    assert igl.is_edge_manifold(c.F)[0] and np.all(igl.is_vertex_manifold(c.F))
    X = np.random.default_rng(0).normal(size=(2, 7, 3))
    assert np.array_equal(c.apply(X), X[:, c.vertex_map])


def test_a_fin_larger_than_its_neighbours_costs_a_neighbour(ellipsoid):
    """Documented limitation of meshing_repair_non_manifold_edges ("Remove Faces"): the smallest
    faces on the edge go, whichever they are."""
    V, F = ellipsoid
    a, b = F[0, 0], F[0, 1]
    tip = 0.5 * (V[a] + V[b]) + geo.face_normals(V, F)[0]  # a big fin
    c = clean_mesh(np.r_[V, tip[None]], np.r_[F, [[b, a, V.shape[0]]]])
    lost = np.setdiff1d(np.arange(F.shape[0] + 1), c.face_map)
    assert lost.size == 1 and lost[0] < F.shape[0]  # an original face went, the fin stayed
    assert {int(a), int(b)} <= set(F[lost[0]].tolist())


def test_degenerate_faces_and_small_components_go(ellipsoid):
    V, F = ellipsoid
    n = V.shape[0]
    a, b = F[0, 0], F[0, 1]
    cap = 0.5 * (V[a] + V[b]) + 1e-9 * (V[b] - V[a])  # a needle: almost on the edge
    extra_V = np.r_[cap[None], [[5.0, 0, 0], [5, 1, 0], [5, 0, 1]]]
    V2 = np.r_[V, extra_V]
    F2 = np.r_[F, [[a, b, n]], [[n + 1, n + 2, n + 3]]]
    assert geo.degenerate_faces(V2, F2)[-2]
    c = clean_mesh(V2, F2, min_component_faces=2)
    assert np.array_equal(c.V, V) and np.array_equal(c.F, F)
    # Without the degenerate test the needle is not of zero area; it is also a fin (a third face on
    # the edge a-b), so the non-manifold repair would take it: switch that off too to see it kept.
    c = clean_mesh(V2, F2, degenerate=False, repair_nonmanifold=False, orient=False)
    assert c.F.shape[0] == F2.shape[0]


def test_clean_errors(ellipsoid):
    V, F = ellipsoid
    with pytest.raises(InputError, match="close_holes should be .* integer ≥ 3"):
        clean_mesh(V, F, close_holes=2)
    with pytest.raises(InputError, match="close_holes should be .* integer ≥ 3"):
        clean_mesh(V, F, close_holes="3")
    with pytest.raises(InputError, match="min_component_faces should be a whole number"):
        clean_mesh(V, F, min_component_faces=0.5)
    with pytest.raises(InputError, match=r"mesh V should have shape \(n, 3\)"):
        clean_mesh(V[:, :2], F)
    fin = np.r_[V, [[2.0, 2, 2]]], np.r_[F, [[F[0, 1], F[0, 0], V.shape[0]]]]
    with pytest.raises(InputError, match="cannot orient the faces coherently: the mesh has non-manifold"):
        clean_mesh(*fin, repair_nonmanifold=False)
    with pytest.raises(InputError, match="all its 1 faces are degenerate"):
        clean_mesh(np.zeros((3, 3)) + [[0, 0, 0], [1, 0, 0], [2, 0, 0]], [[0, 1, 2]])
    with pytest.raises(InputError, match=r"V_pose should have shape \(642, 3\)"):
        clean_mesh(V, F).apply(V[:10])


# ----------------------------------------------------------------------------------------------------
# markers
# ----------------------------------------------------------------------------------------------------


def test_markers_on_copies_land_on_the_kept_vertex(dirty):
    c = clean_mesh(dirty.V, dirty.F, close_holes=3)
    dup = sorted(dirty.copy_of)[:3]
    M = np.array([[dirty.copy_of[dup[0]], 1], [dup[1], 2], [dirty.copy_of[dup[2]], 3], [7, 4]])
    out = remap_markers(M, c, None)
    assert out[:, 0].tolist() == [dup[0], dup[1], dup[2], 7]
    assert np.array_equal(c.V[out[:, 0]], dirty.V[M[:, 0]])  # same positions
    assert np.array_equal(out[:, 1], M[:, 1])  # the target was not cleaned
    both = remap_markers(M[:, ::-1], None, c)
    assert np.array_equal(both[:, 1], out[:, 0])


def test_marker_errors(dirty):
    c = clean_mesh(dirty.V, dirty.F)
    with pytest.raises(
        InputError, match=f"marker 1 refers to source vertex {dirty.tip}, which cleaning removed"
    ):
        remap_markers([[0, 0], [dirty.tip, 1], [2, 2]], c)
    v = sorted(dirty.copy_of)[0]
    with pytest.raises(InputError, match="markers 0 and 2 refer to source vertices .* copies of one vertex"):
        remap_markers([[v, 0], [1, 1], [dirty.copy_of[v], 2]], c)
    with pytest.raises(InputError, match="source vertex 100000 is out of range"):
        remap_markers([[100000, 0], [1, 1], [2, 2]], c)


# ----------------------------------------------------------------------------------------------------
# remeshing and carrying back
# ----------------------------------------------------------------------------------------------------


def test_isotropic_remesh_stays_on_the_surface(ellipsoid):
    V, F = ellipsoid
    diag = geo.bounding_box_diagonal(V)
    r = remesh(V, F, edge_length=0.04)
    assert abs(r.mean_edge_length / 0.04 - 1) < 0.25
    d, I, _ = igl.point_mesh_squared_distance(r.V, V, F)
    assert np.sqrt(d.max()) / diag < 1e-12  # vertices are reprojected onto the input
    assert igl.is_edge_manifold(r.F)[0] and not geo.degenerate_faces(r.V, r.F).any()
    # Same orientation as the input: each new face faces like the input face it lies on.
    C = r.V[r.F].mean(axis=1)
    _, I, _ = igl.point_mesh_squared_distance(C, V, F)
    agree = np.einsum("ij,ij->i", geo.face_normals(r.V, r.F), geo.face_normals(V, F)[I]) > 0
    assert agree.mean() > 0.999


def test_decimation_reduces_to_the_edge_length(ellipsoid):
    V, F = ellipsoid
    r = remesh(V, F, edge_length=0.08, method="decimate")
    assert r.F.shape[0] < 0.5 * F.shape[0]
    assert igl.is_edge_manifold(r.F)[0]
    same = remesh(V, F, edge_length=0.001, method="decimate")  # finer than the mesh: left as it is
    assert np.array_equal(same.V, V) and np.array_equal(same.F, F)


def test_remesh_errors(ellipsoid):
    V, F = ellipsoid
    with pytest.raises(InputError, match=r"edge_length should be a fraction .* in \(0, 0.5\]"):
        remesh(V, F, edge_length=0.0)
    with pytest.raises(InputError, match="method should be one of"):
        remesh(V, F, edge_length=0.05, method="loop")
    with pytest.raises(InputError, match="iterations should be a whole number"):
        remesh(V, F, edge_length=0.05, iterations=0)


def test_carry_back_through_identical_copies_is_the_identity(ellipsoid, rng):
    V, F = ellipsoid
    Vt, Ft = bend(icosphere(3, (1.2, 0.7, 0.5))[0]), icosphere(3)[1]
    P = np.unique(np.c_[rng.integers(0, F.shape[0], 3000), rng.integers(0, Ft.shape[0], 3000)], axis=0)
    out, cs, ct = carry_pairs_back(P, V, F, V, F, Vt, Ft, Vt, Ft)
    assert np.array_equal(out, P)
    assert cs == np.unique(P[:, 0]).size / F.shape[0] and ct == np.unique(P[:, 1]).size / Ft.shape[0]
    # Faces listed in another order are the same triangles: the pairs follow the permutation.
    ps, pt = rng.permutation(F.shape[0]), rng.permutation(Ft.shape[0])
    inv_s, inv_t = np.argsort(ps), np.argsort(pt)
    Q = np.c_[inv_s[P[:, 0]], inv_t[P[:, 1]]]  # P in the permuted copies' numbering
    out, _, _ = carry_pairs_back(Q, V, F, V, F[ps], Vt, Ft, Vt, Ft[pt])
    assert np.array_equal(out, P)


@pytest.fixture
def pair():
    """A source ellipsoid and a bent, differently proportioned target, same topology, 12 markers."""
    V_s, F = icosphere(3)
    V_t = bend(icosphere(3, (1.3, 0.7, 0.5))[0], 0.4)
    M = np.c_[np.arange(12), np.arange(12)]
    return V_s, F, V_t, F.copy(), M


def test_correspond_resampled_runs_on_the_original_meshes(pair):
    V_s, F_s, V_t, F_t, M = pair
    for carry in ("pairs", "deformation"):
        rc = correspond_resampled(V_s, F_s, V_t, F_t, M, edge_length=0.05, carry=carry)
        assert rc.pairs.max(axis=0).tolist() < [F_s.shape[0], F_t.shape[0]]
        assert rc.coverage_source > 0.97 and rc.coverage_target > 0.97
        assert rc.source.V.shape[0] != V_s.shape[0]  # the copies really are other meshes
        assert rc.marker_shift_source < 0.05 and rc.marker_shift_target < 0.05
        dt = DeformationTransfer(V_s, F_s, V_t, F_t, rc.pairs)
        assert np.abs(dt.transfer(V_s) - V_t).max() < 1e-9  # the rest pose gives the target rest pose
        out = dt.transfer(bend(V_s, 0.3))
        assert out.shape == V_t.shape and np.isfinite(out).all()


def test_correspond_resampled_errors(pair):
    V_s, F_s, V_t, F_t, M = pair
    with pytest.raises(InputError, match="carry should be one of"):
        correspond_resampled(V_s, F_s, V_t, F_t, M, edge_length=0.05, carry="nearest")
    close = np.array([[0, 0], [1, 1], [2, 2], [_neighbour(F_s, 0), 3]])  # markers 0 and 3 are neighbours
    with pytest.raises(
        InputError, match="markers 0 and 3 .* both land on resampled source vertex .* smaller edge"
    ):
        correspond_resampled(V_s, F_s, V_t, F_t, close, edge_length=0.4)


def test_correspond_preprocessed_stores_the_original_source(pair):
    V_s, F_s, V_t, F_t, M = pair
    rng = np.random.default_rng(11)
    ds = make_dirty(V_s, F_s, rng, hole=False)
    dtg = make_dirty(V_t, F_t, rng, hole=False)
    pre = correspond_preprocessed(ds.V, ds.F, dtg.V, dtg.F, M, clean=True)
    ref = correspond_preprocessed(V_s, F_s, V_t, F_t, M)
    # The stored source is the dirty one as given, the target the cleaned one (= the clean target).
    assert np.array_equal(pre.V_src, ds.V) and np.array_equal(pre.F_src, ds.F)
    assert np.array_equal(pre.V_tgt, V_t) and np.array_equal(pre.F_tgt, F_t)
    # Pairs on the dirty source's faces: the clean source's pairs, renumbered (the same triangles).
    c = pre.clean_source
    assert np.array_equal(
        np.unique(np.c_[np.argsort(c.face_map)[pre.pairs[:, 0]], pre.pairs[:, 1]], axis=0), ref.pairs
    )
    # Poses of the dirty source transfer as they are, to the same result.
    X = bend(V_s, 0.3)[None]
    a = DeformationTransfer(pre.V_src, pre.F_src, pre.V_tgt, pre.F_tgt, pre.pairs).transfer(ds.pose(X))
    b = DeformationTransfer(V_s, F_s, V_t, F_t, ref.pairs).transfer(X)
    assert np.abs(a - b).max() < 1e-9
    assert any("CLEANED target" in line for line in pre.describe())
    with pytest.raises(InputError, match="close_holes is a cleaning option"):
        correspond_preprocessed(V_s, F_s, V_t, F_t, M, close_holes=3)


def test_clean_then_remesh_equals_remeshing_the_clean_meshes(pair):
    """With clean=True and a remesh, the meshes are cleaned once (not again inside the resampling):
    the same pairs as resampling the original clean meshes, which cleans them itself."""
    V_s, F_s, V_t, F_t, M = pair
    rng = np.random.default_rng(5)
    ds = make_dirty(V_s, F_s, rng, hole=False)
    dtg = make_dirty(V_t, F_t, rng, hole=False)
    pre = correspond_preprocessed(ds.V, ds.F, dtg.V, dtg.F, M, clean=True, remesh_edge=0.05)
    ref = correspond_resampled(V_s, F_s, V_t, F_t, M, edge_length=0.05)
    c = pre.clean_source
    assert pre.resampled.source.clean_before is None and pre.resampled.target.clean_before is None
    assert np.array_equal(
        np.unique(np.c_[np.argsort(c.face_map)[pre.pairs[:, 0]], pre.pairs[:, 1]], axis=0), ref.pairs
    )


# ----------------------------------------------------------------------------------------------------
# command line
# ----------------------------------------------------------------------------------------------------


def test_cli_clean_writes_the_mesh_and_the_report(tmp_path, dirty, capsys):
    write_mesh(tmp_path / "dirty.obj", dirty.V, dirty.F)
    code = main(
        ["clean", str(tmp_path / "dirty.obj"), "-o", str(tmp_path / "clean.obj"), "--report",
         str(tmp_path / "r.json"), "--close-holes", "3"]
    )  # fmt: skip
    assert code == 0
    ref = clean_mesh(dirty.V, dirty.F, close_holes=3)
    V, F = read_mesh(tmp_path / "clean.obj")
    assert np.array_equal(V, ref.V) and np.array_equal(F, ref.F)
    rep = json.loads((tmp_path / "r.json").read_text())
    assert rep["vertex_map"] == ref.vertex_map.tolist() and rep["face_map"] == ref.face_map.tolist()
    assert rep["original_to_clean"] == ref.original_to_clean.tolist()
    assert rep["vertices_before"] == dirty.V.shape[0] and rep["faces_after"] == ref.F.shape[0]
    assert "duplicate vertices merged" in capsys.readouterr().err
    # --no-orient keeps the faces' orientation; errors are one line and exit 2.
    assert (
        main(["clean", str(tmp_path / "dirty.obj"), "-o", str(tmp_path / "c2.obj"), "--no-orient", "-q"]) == 0
    )
    assert main(["clean", str(tmp_path / "nope.obj"), "-o", str(tmp_path / "c3.obj")]) == 2
    assert "error: cannot read mesh" in capsys.readouterr().err
    assert (
        main(["clean", str(tmp_path / "dirty.obj"), "-o", str(tmp_path / "c4.obj"), "--close-holes", "1"])
        == 2
    )
    assert "close_holes should be" in capsys.readouterr().err


def test_cli_correspond_remesh_keeps_the_target_topology(tmp_path, pair, capsys):
    V_s, F_s, V_t, F_t, M = pair
    write_mesh(tmp_path / "s.obj", V_s, F_s)
    write_mesh(tmp_path / "t.obj", V_t, F_t)
    write_mesh(tmp_path / "pose.obj", bend(V_s, 0.3), F_s)
    np.savetxt(tmp_path / "m.txt", M, fmt="%d")
    args = [
        "correspond",
        str(tmp_path / "s.obj"),
        str(tmp_path / "t.obj"),
        "--markers",
        str(tmp_path / "m.txt"),
    ]
    assert (
        main([*args, "-o", str(tmp_path / "c.npz"), "--remesh", "0.05", "--stats", str(tmp_path / "s.json")])
        == 0
    )
    err = capsys.readouterr().err
    assert "remeshed (isotropic, edge 0.05" in err and "stored: the original source and target" in err
    c = load_correspondence(tmp_path / "c.npz")
    assert np.array_equal(c.V_tgt, V_t) and np.array_equal(c.F_tgt, F_t) and np.array_equal(c.V_src, V_s)
    assert c.params["remesh"] == 0.05
    stats = json.loads((tmp_path / "s.json").read_text())
    assert stats["remesh"]["remesh_target"]["vertices_before"] == V_t.shape[0]
    assert (
        main(["transfer", str(tmp_path / "c.npz"), str(tmp_path / "pose.obj"), "-o", str(tmp_path / "out")])
        == 0
    )
    V, F = read_mesh(tmp_path / "out" / "pose.obj")
    assert V.shape == V_t.shape and np.array_equal(F, F_t)
    assert main([*args, "-o", str(tmp_path / "c2.npz"), "--remesh", "0"]) == 2
    assert "edge_length should be" in capsys.readouterr().err
    assert main([*args, "-o", str(tmp_path / "c3.npz"), "-q"]) == 0  # and the plain path still works
    assert np.array_equal(load_correspondence(tmp_path / "c3.npz").F_tgt, F_t)
    tp = tmp_path / "tp.txt"
    np.savetxt(tp, [[0, 0], [1, 1]], fmt="%d")
    assert (
        main([*args[:3], "--triangle-pairs", str(tp), "-o", str(tmp_path / "c4.npz"), "--remesh", "0.05"])
        == 2
    )
    assert "--clean and --remesh work with --markers or --auto only" in capsys.readouterr().err


def test_cli_correspond_clean_stores_the_cleaned_target(tmp_path, pair, capsys):
    V_s, F_s, V_t, F_t, M = pair
    rng = np.random.default_rng(2)
    ds, dtg = make_dirty(V_s, F_s, rng), make_dirty(V_t, F_t, rng)
    write_mesh(tmp_path / "s.obj", ds.V, ds.F)
    write_mesh(tmp_path / "t.obj", dtg.V, dtg.F)
    write_mesh(tmp_path / "pose.obj", ds.pose(bend(V_s, 0.3)[None])[0], ds.F)
    marker_src = [ds.copy_of.get(i, i) for i in range(12)]  # given on the copies where there are some
    np.savetxt(tmp_path / "m.txt", np.c_[marker_src, np.arange(12)], fmt="%d")
    args = [
        "correspond",
        str(tmp_path / "s.obj"),
        str(tmp_path / "t.obj"),
        "--markers",
        str(tmp_path / "m.txt"),
    ]
    assert main([*args, "-o", str(tmp_path / "c.npz"), "--clean", "--close-holes", "3"]) == 0
    err = capsys.readouterr().err
    assert "cleaned source:" in err and "CLEANED target" in err
    c = load_correspondence(tmp_path / "c.npz")
    ct = clean_mesh(dtg.V, dtg.F, close_holes=3)
    assert np.array_equal(c.V_src, ds.V) and np.array_equal(c.F_src, ds.F)
    assert np.array_equal(c.V_tgt, ct.V) and np.array_equal(c.F_tgt, ct.F)
    assert c.params["clean"] is True
    assert (
        main(["transfer", str(tmp_path / "c.npz"), str(tmp_path / "pose.obj"), "-o", str(tmp_path / "out")])
        == 0
    )
    V, F = read_mesh(tmp_path / "out" / "pose.obj")
    assert V.shape == ct.V.shape and np.array_equal(F, ct.F)
    assert main([*args, "-o", str(tmp_path / "c2.npz"), "--close-holes", "3"]) == 2
    assert "-close-holes is a cleaning option" in capsys.readouterr().err


# ----------------------------------------------------------------------------------------------------
# acceptance on the paper's horse and camel
# ----------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def paper():
    """The horse → camel reference: markers, correspondence and transfer of horse-01..10 as they are."""
    from deftransfer import datasets
    from deftransfer.correspondence import compute_correspondence
    from deftransfer.markers import read_markers

    horse, camel = datasets.load_horse(), datasets.load_camel()
    M = read_markers(datasets.marker_path("Golevka/horse_camel.cons"))
    res = compute_correspondence(horse.V, horse.F, camel.V, camel.F, M)
    Y = DeformationTransfer(horse.V, horse.F, camel.V, camel.F, res.pairs).transfer(horse.poses)
    return horse, camel, M, res, Y


@pytest.mark.slow
def test_dirty_horse_is_cleaned_back_and_transfers_like_the_horse(paper):
    from deftransfer.correspondence import compute_correspondence

    horse, camel, M, _, Y0 = paper
    rng = np.random.default_rng(0)
    dup = np.unique(np.r_[rng.choice(horse.V.shape[0], 10, replace=False), M[:5, 0]])
    d = make_dirty(horse.V, horse.F, rng, dup_vertices=dup, hole=False)
    M_dirty = M.copy()
    M_dirty[:5, 0] = [d.copy_of[v] for v in M[:5, 0]]  # five markers given on the duplicates
    c = clean_mesh(d.V, d.F)
    # Cleaning undoes the dirt exactly: the horse's own vertices and faces, in its own order.
    assert np.array_equal(c.V.view(np.int64), horse.V.view(np.int64)) and np.array_equal(c.F, horse.F)
    Mc = remap_markers(M_dirty, c)
    assert np.array_equal(c.V[Mc[:, 0]], d.V[M_dirty[:, 0]])  # the markers sit where they were given
    assert np.array_equal(Mc, M)
    res = compute_correspondence(c.V, c.F, camel.V, camel.F, Mc)
    diag = geo.bounding_box_diagonal(camel.V)
    Y = DeformationTransfer(c.V, c.F, camel.V, camel.F, res.pairs).transfer(c.apply(d.pose(horse.poses)))
    assert np.abs(Y - Y0).max() / diag <= 1e-6  # measured 0.0: the solve sees the same mesh
    # The stored-source path of `correspond --clean`: pairs on the dirty horse's own triangles, the
    # dirty horse's poses transferred as they are.
    P = np.unique(np.c_[c.face_map[res.pairs[:, 0]], res.pairs[:, 1]], axis=0)
    Yd = DeformationTransfer(d.V, d.F, camel.V, camel.F, P).transfer(d.pose(horse.poses))
    assert np.abs(Yd - Y0).max() / diag <= 1e-6  # measured 4e-15 (the pairs come in another order)


@pytest.mark.slow
def test_closing_a_hole_also_closes_the_horses_own(paper):
    """Cleaning with close_holes=3 restores the triangle the dirt removed, and also fills the horse's
    own 3-edge hole. The correspondence solve then sees a mesh with one more triangle (more smoothness
    and identity terms there), and the iterative schedule carries the change across the mesh, so the
    result differs from the original horse's (measured up to 2.2e-3 of the diagonal, median 6e-5);
    the order of the faces no longer matters (test_correspondence.py::test_face_order_does_not_matter).
    What must hold is the mesh and the accuracy."""
    from deftransfer.correspondence import compute_correspondence

    horse, camel, M, _, Y0 = paper
    d = make_dirty(horse.V, horse.F, np.random.default_rng(1))
    c = clean_mesh(d.V, d.F, close_holes=3)
    assert np.array_equal(c.V.view(np.int64), horse.V.view(np.int64))
    extra = oriented(c.F) - oriented(horse.F)
    assert oriented(horse.F) <= oriented(c.F) and len(extra) == 1
    loops = [sorted(loop) for loop in igl.boundary_loop_all(np.asarray(horse.F)) if len(loop) == 3]
    assert [sorted(next(iter(extra)))] == loops  # the one extra triangle fills the horse's 3-edge hole
    res = compute_correspondence(c.V, c.F, camel.V, camel.F, remap_markers(M, c))
    Y = DeformationTransfer(c.V, c.F, camel.V, camel.F, res.pairs).transfer(c.apply(d.pose(horse.poses)))
    diag = geo.bounding_box_diagonal(camel.V)
    rms0, mx0 = geo.pose_errors(Y0, camel.poses)
    rms, mx = geo.pose_errors(Y, camel.poses)
    assert (
        abs(rms.mean() - rms0.mean()) < 2e-4 and abs(mx.mean() - mx0.mean()) < 5e-4
    )  # measured ~3e-6, ~2e-5
    assert (
        np.abs(Y - Y0).max() / diag < 5e-3
    )  # measured 2.2e-3 before the damped acceleration, not ≤ 1e-6: see above


@pytest.mark.slow
def test_remeshed_correspondence_reproduces_the_paper(paper):
    horse, camel, M, _, _ = paper
    rc = correspond_resampled(horse.V, horse.F, camel.V, camel.F, M, edge_length=0.01, method="decimate")
    assert rc.coverage_source > 0.99 and rc.coverage_target > 0.99  # measured 0.997, 0.999
    Y = DeformationTransfer(horse.V, horse.F, camel.V, camel.F, rc.pairs).transfer(horse.poses)
    assert Y.shape == camel.poses.shape  # the camel's own topology
    rms, mx = geo.pose_errors(Y, camel.poses)
    # The acceptance bounds of test_paper.py (measured 0.0081 and 0.0237 with the earlier defaults).
    assert rms.mean() <= 0.010 and mx.mean() <= 0.030


@pytest.mark.slow
def test_dirty_horse_with_hole_transfers_like_the_cleaned_horse(paper):
    """The whole acceptance case, hole included: the dirty horse (duplicates, zero-area faces, a fin,
    a duplicated face and a one-triangle hole) cleaned with close_holes=3 is the original horse
    cleaned the same way (which closes the horse's own 3-edge hole too), up to the order of its
    faces and the corner order of the restored triangle; corresponded with the camel and transferred,
    the two agree to 1.3e-4 of the diagonal (measured). Not 1e-6: the correspondence solve's discrete
    decisions (which closest points pass the 90° test) react to the round-off of a re-indexed but
    identical mesh; a random permutation of the faces alone changes it by 6e-13
    (test_correspondence.py::test_face_order_does_not_matter), a rotated triangle by this much."""
    from deftransfer.correspondence import compute_correspondence

    horse, camel, M, _, _ = paper
    d = make_dirty(horse.V, horse.F, np.random.default_rng(1))
    c = clean_mesh(d.V, d.F, close_holes=3)
    ref = clean_mesh(horse.V, horse.F, close_holes=3)
    assert np.array_equal(c.V.view(np.int64), ref.V.view(np.int64))
    assert oriented(c.F) == oriented(ref.F)  # the same triangles; the restored one comes last
    diag = geo.bounding_box_diagonal(camel.V)
    out = []
    for cm, markers, poses in ((c, remap_markers(M, c), c.apply(d.pose(horse.poses))), (ref, M, horse.poses)):
        res = compute_correspondence(cm.V, cm.F, camel.V, camel.F, markers)
        out.append(DeformationTransfer(cm.V, cm.F, camel.V, camel.F, res.pairs).transfer(poses))
    assert np.abs(out[0] - out[1]).max() / diag <= 1e-3  # measured 1.3e-4


def test_remesh_refuses_an_edge_far_below_the_mesh_s_own(ellipsoid):
    """An isotropic edge length below a quarter of the mean edge would multiply the triangles by more
    than 16 (1e-300 would never finish): refused before pymeshlab runs. Decimation never refines, so
    it takes any length."""
    from deftransfer.preprocess import MIN_REFINEMENT_EDGE, _mean_edge

    V, F = ellipsoid
    mean = _mean_edge(V, F) / geo.bounding_box_diagonal(V)
    for e in (1e-300, 0.9 * MIN_REFINEMENT_EDGE * mean):
        with pytest.raises(InputError, match=r"below 0.25 of the mesh's mean edge .* use at least"):
            remesh(V, F, edge_length=e)
    r = remesh(V, F, edge_length=1.1 * MIN_REFINEMENT_EDGE * mean, iterations=1)
    assert r.F.shape[0] > F.shape[0]


@pytest.mark.slow
@pytest.mark.parametrize("sig, code", [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_a_long_remesh_ends_at_once_on_a_signal(tmp_path, sig, code):
    """pymeshlab's remeshing runs in a forked worker process: Ctrl-C or SIGTERM sent while the worker
    runs (a 0.0025 remesh of the horse takes about 20 CPU seconds) end the command with the signal's
    exit code, leave no output and no worker behind, and the worker does next to no work after the
    signal (its CPU time, read from /proc): the remesh is cut short, not waited for."""
    from deftransfer import datasets

    horse, camel = datasets.load_horse(), datasets.load_camel()
    write_mesh(tmp_path / "h.obj", horse.V, horse.F)
    write_mesh(tmp_path / "c.obj", camel.V, camel.F)
    marker_file = datasets.marker_path("Golevka/horse_camel.cons")
    cmd = [
        sys.executable,
        "-m",
        "deftransfer",
        "correspond",
        str(tmp_path / "h.obj"),
        str(tmp_path / "c.obj"),
    ]
    cmd += ["--markers", str(marker_file), "--remesh", "0.0025", "-o", str(tmp_path / "out.npz"), "-q"]
    proc = subprocess.Popen(  # SIGINT's default restored: a background job's children would ignore it
        cmd,
        stderr=subprocess.PIPE,
        text=True,
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )
    worker = started = None
    try:
        worker = _wait_for_worker(proc)  # past start-up and cleaning: inside the remeshing
        started, cpu_at_signal = _cpu_seconds(worker)
        proc.send_signal(sig)
        cpu, deadline = cpu_at_signal, time.monotonic() + 120  # a hang guard
        while time.monotonic() < deadline:  # follow the worker's work until it is gone
            now = _cpu_seconds(worker)
            if now is None or now[0] != started:
                break
            cpu = now[1]
            time.sleep(0.005)  # a polling interval
        _, err = proc.communicate(timeout=120)
        assert proc.returncode == code, err
        assert not _running(worker, started), "the remesh worker was left running"
        # The work done after the signal: the remesh had about 20 CPU seconds to go (16 at 0.003).
        assert cpu - cpu_at_signal < 5.0, f"the remesh worker went on for {cpu - cpu_at_signal} CPU s"
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        if worker is not None and _running(worker, started):
            os.kill(worker, signal.SIGKILL)
    assert not (tmp_path / "out.npz").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["c.obj", "h.obj"]


def _forked_children(pid: int) -> list[int]:
    """The processes whose parent is ``pid`` and that run its own command line (forked copies: the
    resampling worker), read from /proc."""
    try:
        own = Path(f"/proc/{pid}/cmdline").read_bytes()
    except OSError:
        own = None
    found = []
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            ppid = int((d / "stat").read_text().rsplit(")", 1)[1].split()[1])
            if ppid == pid and (own is None or (d / "cmdline").read_bytes() == own):
                found.append(int(d.name))
        except (OSError, ValueError, IndexError):
            continue  # ended meanwhile
    return found


def _cpu_seconds(pid: int) -> tuple[int, float] | None:
    """``(start time, CPU seconds used)`` of the process ``pid`` from /proc (the start time tells it
    from a later process given the same pid), None once it is gone."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return None
    return int(fields[19]), (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _running(pid: int, started: int) -> bool:
    now = _cpu_seconds(pid)
    return now is not None and now[0] == started


def _wait_for_worker(proc, timeout: float = 300.0) -> int:
    """The pid of the command's resampling worker, once it runs; fails if the command ends first."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            pytest.fail(f"the command ended (exit {proc.returncode}) before its remesh worker started")
        workers = _forked_children(proc.pid)
        if workers:
            return workers[0]
        time.sleep(0.05)  # a polling interval
    pytest.fail(f"no remesh worker within {timeout} s")
