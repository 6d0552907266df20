"""The transfer's kernels equal the plain computations they replace; the lean assembly equals the
product form; the fourth vertex survives coordinates near the documented range."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp

import deftransfer._kernels as kn
from _meshes import bend, icosphere
from deftransfer import geometry as geo
from deftransfer.transfer import DeformationTransfer


def _poses(rng, T=5):
    V, F = icosphere(2)
    X = np.stack([bend(V, a) for a in np.linspace(-0.5, 0.5, T)]) + rng.normal(scale=0.01, size=(T, 1, 3))
    return X, F


def _plain_offsets(X, F):
    """The fourth-vertex offsets by the formula alone, without any rescaling."""
    e1, e2 = X[..., F[:, 1], :] - X[..., F[:, 0], :], X[..., F[:, 2], :] - X[..., F[:, 0], :]
    c = np.cross(e1, e2)
    with np.errstate(over="ignore", under="ignore"):
        n = np.sqrt(np.linalg.norm(c, axis=-1, keepdims=True))
    return np.divide(c, n, out=np.zeros_like(c), where=n > 0)


def test_vertex_major_offsets_equal_geometry(rng):
    """Relative 1e-14: the same formula, |c|² summed in the same order up to einsum's arrangement."""
    X, F = _poses(rng)
    ref = geo.fourth_vertex_offsets(X, F)  # (T, m, 3)
    got = kn.fourth_vertex_offsets_vm(kn.vertex_major(X), F).transpose(2, 0, 1)
    assert np.abs(got - ref).max() <= 1e-14 * np.abs(ref).max()


def test_blocked_offsets_bit_identical(rng, monkeypatch):
    X, F = _poses(rng)
    Xm = kn.vertex_major(X)
    whole = kn.fourth_vertex_offsets_vm(Xm, F)
    monkeypatch.setattr(kn, "_BLOCK_DOUBLES", 64 * 3 * X.shape[0])  # blocks of 64 faces, on threads
    out = np.empty_like(whole)
    kn.fourth_vertex_offsets_blocked(Xm, F, out)
    assert F.shape[0] > 64 and np.array_equal(out, whole)


def test_offsets_homogeneous_at_extreme_coordinates(rng):
    """Coordinates scaled by up to 1e140 (beyond the ~1e77 where |c|² overflows) or down to 1e-100:
    offsets scale with them, relative 1e-13 (the scaled inputs round differently)."""
    X, F = _poses(rng, 2)
    ref = geo.fourth_vertex_offsets(X, F)
    for s in (1e100, 1e-100, 1e140):
        for got in (
            geo.fourth_vertex_offsets(s * X, F),
            kn.fourth_vertex_offsets_vm(kn.vertex_major(s * X), F).transpose(2, 0, 1),
        ):
            assert np.isfinite(got).all()
            assert np.abs(got / s - ref).max() <= 1e-13 * np.abs(ref).max()
    # Without rescaling, |c|² overflows (or underflows) there and the offset collapses to zero.
    assert np.abs(_plain_offsets(1e100 * X, F)).max() == 0.0


def test_geometry_offsets_identical_to_the_formula_on_normal_input(rng):
    """The range check leaves ordinary coordinates on the formula's own path: bit-identical."""
    X, F = _poses(rng, 3)
    e1, e2 = X[..., F[:, 1], :] - X[..., F[:, 0], :], X[..., F[:, 2], :] - X[..., F[:, 0], :]
    c = geo.cross_rows(e1, e2)
    norm = np.sqrt(np.einsum("...i,...i->...", c, c))
    ref = c * (1.0 / np.sqrt(norm))[..., None]
    assert np.array_equal(geo.fourth_vertex_offsets(X, F), ref)


def test_scatter_by_runs_bit_identical(rng):
    n, N = 200, 150
    rows = np.sort(rng.choice(N, 120, replace=False))
    verts = np.sort(rng.choice(n, 120, replace=False))
    rows[:60], verts[:60] = np.arange(60), np.arange(10, 70)  # one long run, then short ones
    Y = rng.normal(size=(N, 6))
    ref = np.zeros((n, 6))
    ref[verts] = Y[rows]
    for rn in (kn.runs(rows, verts), None):
        out = np.zeros((n, 6))
        kn.scatter_rows(out, verts, Y, rows, rn)
        assert np.array_equal(out, ref)
    assert kn.runs(np.arange(5), np.arange(3, 8)).tolist() == [[0, 3, 5]]


def test_pose_major_bit_identical_and_refuses_non_finite(rng, monkeypatch):
    n, T = 1000, 7
    Xt = rng.normal(size=(n, 3 * T))
    out = np.empty((T, n, 3))
    assert kn.pose_major(Xt, out)
    assert np.array_equal(out, Xt.reshape(n, 3, T).transpose(2, 0, 1))
    Xt[n - 1, 5] = np.nan
    assert not kn.pose_major(Xt, np.empty((T, n, 3)))


def test_pose_major_runs_equals_scatter_shift_transpose(rng):
    """The fused pass equals zeros, scatter by runs, shift and transposition, bit for bit (runs
    longer than a block, vertices outside every run), and refuses a non-finite entry."""
    n, T = 700, 5
    rows = np.r_[np.arange(0, 300), np.arange(310, 500)]  # rows 300-309 are not vertices
    verts = np.r_[np.arange(2, 302), np.arange(305, 495)]  # vertices 0, 1, 302-304, 495- in no run
    Y = rng.normal(size=(520, 3 * T))
    shift = rng.normal(size=3 * T)
    rn = kn.runs(rows, verts)
    Xt = np.zeros((n, 3 * T))
    kn.scatter_rows(Xt, verts, Y, rows, rn)
    Xt += shift
    want = np.empty((T, n, 3))
    assert kn.pose_major(Xt, want)
    got = np.full((T, n, 3), np.nan)
    assert kn.pose_major_runs(Y, rn, shift, got)
    assert np.array_equal(got, want)
    Y[rows[-1], 2] = np.inf
    assert not kn.pose_major_runs(Y, rn, shift, got)
    shift[0] = np.nan
    assert not kn.pose_major_runs(Y[:0], np.zeros((0, 3), np.int64), shift, got)


def _product_form(dt):
    """The normal matrix and right-hand-side operators as chains of sparse products of the energy's
    operators (geometry.gradient_operator / frame_operator): the reference for the lean assembly."""
    Vs, Fs, Vt, Ft = dt.V_src, dt.F_src, dt.V_tgt, dt.F_tgt
    ps, pt = dt.pairs[:, 0], dt.pairs[:, 1]
    k, m_s = len(ps), Fs.shape[0]
    deg_t, deg_s = geo.degenerate_faces(Vt, Ft), geo.degenerate_faces(Vs, Fs)
    Vinv_t, Vinv_s = geo.inverse_frames(Vt, Ft, deg_t), geo.inverse_frames(Vs, Fs, deg_s)
    if dt.weighting == "area":
        da = geo.double_areas(Vt, Ft)
        w = da[pt] / da[pt].mean()
    else:
        w = np.ones(k)
    sw = np.repeat(np.sqrt(w), 3)
    if dt.formulation == "gradient":
        A = geo.gradient_operator(Vt, Ft, pt, Vinv_t)
    else:
        A = geo.frame_operator(Vt, Ft, pt, Vinv_t)
    A = sp.diags(sw) @ A[:, dt.system.unknowns]
    real = ps < m_s
    pr = np.where(real, ps, 0)
    Gs = geo.gradient_operator(Vs, Fs, pr, Vinv_s)
    We = sp.csr_matrix((Vinv_s[pr, 2, :].ravel(), (np.arange(3 * k), np.repeat(pr, 3))), shape=(3 * k, m_s))
    B = A.T @ sp.diags(sw * np.repeat(real, 3)) @ sp.hstack([Gs, We])
    c0 = np.zeros((3 * k, 3))
    for i in np.flatnonzero(~real):
        c0[3 * i : 3 * i + 3] = np.eye(3)
    return A.T @ A, B, A.T @ sp.diags(sw) @ c0


@pytest.mark.parametrize("formulation", ["gradient", "paper"])
@pytest.mark.parametrize("weighting", ["uniform", "area"])
def test_lean_assembly_equals_product_form(formulation, weighting, rng):
    """On a target with a part no pair reaches (its faces are held to the identity) and a third of
    its faces unmatched (filled): K, B and b0 agree to 1e-12 of their largest entry."""
    Vs, Fs = icosphere(1, (1.0, 0.8, 0.6))
    Vh, Fh = icosphere(2, (1.1, 0.7, 0.65))
    Ve, Fe = icosphere(1, (0.2, 0.2, 0.2))
    Vt, Ft = np.r_[Vh, Ve + [0, 0, 1.5]], np.r_[Fh, Fe + Vh.shape[0]]
    pt = rng.choice(Fh.shape[0], 200, replace=False)
    P = np.c_[rng.integers(0, Fs.shape[0], pt.size), pt]
    dt = DeformationTransfer(
        Vs, Fs, Vt, Ft, P, formulation=formulation, weighting=weighting, unmatched="fill"
    )
    assert dt.report.n_identity_faces == Fe.shape[0] and dt.report.n_filled_faces > 0
    K, B, b0 = _product_form(dt)
    for lean, ref in ((dt.system.K, K), (dt.system.B, B), (dt.system.b0, b0)):
        ref = ref.toarray() if sp.issparse(ref) else ref
        lean = lean.toarray() if sp.issparse(lean) else lean
        assert np.abs(lean - ref).max() <= 1e-12 * np.abs(ref).max()
    assert np.abs(b0).max() > 0


@pytest.mark.parametrize("s", [1e100, 1e-100])
def test_scaled_pose_solves_to_the_scaled_solution(s, rng):
    """The system's solution is linear in the pose: a pose scaled by s (where |c|² of its triangles
    overflows or underflows) solves to s times the unscaled solution, relative 1e-12."""
    Vs, Fs = icosphere(2, (1.0, 0.8, 0.6))
    Vt, Ft = icosphere(2, (1.2, 0.7, 0.5))
    P = np.c_[np.arange(Fs.shape[0]), np.arange(Fs.shape[0])]
    dt = DeformationTransfer(Vs, Fs, Vt, Ft, P)
    W = np.stack([bend(Vs, 0.4), bend(Vs, -0.3)])
    ref = dt.solve(dt.rhs(W))
    got = dt.solve(dt.rhs(s * W))
    assert np.abs(got / s - ref).max() <= 1e-12 * np.abs(ref).max()


@pytest.mark.parametrize("s", [1e100, 1e-100])
def test_scaled_pose_transfers_to_the_scaled_result(s, rng):
    """The transfer of s·W is s times the transfer of W up to a translation, relative 1e-12 of the
    bounding-box diagonal. At 1e-100 the rest placement terms would swamp the result unless they
    cancel exactly, so that case is a self-transfer (where the fourth vertices drop out of the
    vertices' solution: :func:`test_scaled_pose_solves_to_the_scaled_solution` covers them)."""
    Vs, Fs = icosphere(2, (1.0, 0.8, 0.6))
    Vt, Ft = icosphere(2, (1.2, 0.7, 0.5)) if s > 1 else (Vs, Fs)
    P = np.c_[np.arange(Fs.shape[0]), np.arange(Fs.shape[0])]
    dt = DeformationTransfer(Vs, Fs, Vt, Ft, P)
    W = np.stack([bend(Vs, 0.4), bend(Vs, -0.3)])
    got = dt.transfer(s * W)
    assert np.isfinite(got).all()
    err = geo.translation_free_errors(got / s, dt.transfer(W))
    assert err.max() <= 1e-12 * geo.bounding_box_diagonal(Vt)


@pytest.mark.parametrize("scale", [1.0, 1e100, 1e-100, 1e140])
def test_coordinate_major_offsets_bit_identical_to_vertex_major(rng, monkeypatch, scale):
    """The coordinate-major kernel gives the vertex-major one's offsets bit for bit, over several
    blocks on threads, at ordinary and at extreme coordinates (where both rescale the edges), and
    with a degenerate face and a NaN vertex (NaN where the vertex-major kernel has NaN)."""
    X, F = _poses(rng)
    X = scale * X
    X[0, F[1]] = X[0, F[1, 0]]  # face 1 collapsed to a point in pose 0: offset 0
    X[1, F[2, 0], 0] = np.nan
    ref = kn.fourth_vertex_offsets_vm(kn.vertex_major(X), F)
    monkeypatch.setattr(kn, "_CM_VALUES", 1)  # blocks of 64 faces, the least
    out = np.full_like(ref, 7.0)
    kn.fourth_vertex_offsets_cm(X, F, out)
    assert F.shape[0] > 64 and np.array_equal(out, ref, equal_nan=True)
    assert np.isnan(ref).any() and (ref[1, :, 0] == 0.0).all()
