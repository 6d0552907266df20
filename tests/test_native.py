"""The compiled kernels (deftransfer._native) against the numpy and CHOLMOD paths they replace: stack,
right-hand side and finish bit for bit, the back-substitution to round-off and independent of how the
columns are blocked; the transfer with them against the transfer without them; the fallback when
no library passes the loader's checks; each level built runs the kernels' tests."""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest
import scipy.sparse as sp

import deftransfer._assembly as asm
import deftransfer._kernels as kn
import deftransfer._native as nat
import deftransfer._terms as terms
import deftransfer.transfer as tr
from _meshes import bend, icosphere
from deftransfer import linalg
from deftransfer.linalg import CholeskyFactor, available_backends
from deftransfer.transfer import DeformationTransfer

K = nat.kernels()
needs_native = pytest.mark.skipif(
    K is None, reason=f"compiled kernels unavailable: {nat.load_error or nat.ENV + '=0'}"
)


def _poses(rng, T=6, level=2):
    V, F = icosphere(level)
    X = np.stack([bend(V, a) for a in np.linspace(-0.6, 0.6, T)]) + rng.normal(scale=0.01, size=(T, 1, 3))
    return X, F.astype(np.int64)


def _stacked_numpy(X, F):
    n, m, T = X.shape[1], F.shape[0], X.shape[0]
    XE = np.empty((n + m, 3, T))
    XE[:n] = X.transpose(1, 2, 0)
    kn.fourth_vertex_offsets_cm(X, F, out=XE[n:])
    return XE


def _identity_pairs(F):
    return np.stack([np.arange(F.shape[0]), np.arange(F.shape[0])], axis=1)


@needs_native
def test_stack_bit_identical_to_numpy(rng):
    X, F = _poses(rng)
    n, m, T = X.shape[1], F.shape[0], X.shape[0]
    XE = np.full((n + m, 3, T), np.nan)
    assert K.stack(X, F, XE) == 0
    assert np.array_equal(XE, _stacked_numpy(X, F))


@needs_native
def test_stack_counts_what_needs_rescaling_and_the_transfer_redoes_it(rng):
    """A collapsed face (c = 0) is 0 in both paths and is not counted; |c|² beyond 2^±900 (coordinates
    scaled by 1e140 or 1e-100) and NaN are counted, and the transfer's stacking then equals numpy's."""
    X, F = _poses(rng, T=2)
    n, m = X.shape[1], F.shape[0]
    Xc = X.copy()
    Xc[1, F[5, 1]] = Xc[1, F[5, 0]]  # face 5 of pose 1 collapses exactly
    Xc[1, F[5, 2]] = Xc[1, F[5, 0]] + 0.0
    XE = np.empty((n + m, 3, 2))
    assert K.stack(Xc, F, XE) == 0
    assert np.array_equal(XE, _stacked_numpy(Xc, F)) and not XE[n + 5, :, 1].any()
    V, _ = icosphere(2)
    dt = DeformationTransfer(V, F, V, F, _identity_pairs(F), robust=False)
    for s in (1e140, 1e-100):
        assert K.stack(s * X, F, XE) > 0
        assert np.array_equal(dt._stacked(s * X), _stacked_numpy(s * X, F))
    Xn = X.copy()
    Xn[0, 3, 1] = np.nan
    assert K.stack(Xn, F, XE) > 0


@needs_native
def test_spmm_bit_identical_to_scipy(rng):
    M = sp.random(300, 500, density=0.03, random_state=4, format="csr")
    M.sort_indices()
    T = 5
    XE = rng.normal(size=(500, 3 * T))
    b0 = np.where(rng.random((300, 3)) < 0.2, rng.normal(size=(300, 3)), 0.0)
    R = np.full((300, 3 * T), np.nan)
    Bp, Bi = M.indptr.astype(np.int64), M.indices.astype(np.int64)
    K.spmm(Bp, Bi, M.data, XE, b0, R)
    ref = M @ XE
    nz = b0.any(axis=1)
    ref[nz] += np.repeat(b0[nz], T, axis=1)
    assert np.array_equal(R, ref)
    none = np.zeros(0, np.int64)
    ja = asm.NativeArrays(Bp, Bi, M.data, b0, none, None, M, M, None)
    assert np.array_equal(asm.rhs(XE.reshape(500, 3, T), M, b0, ja), ref)


@needs_native
@pytest.mark.skipif(
    "cholmod" not in available_backends(), reason="no CHOLMOD to reach (cvxopt's or cholespy's)"
)
@pytest.mark.parametrize("k", [1, 3, 24, 36, 48, 101])
def test_compiled_solve_agrees_with_cholmod_and_with_itself_blocked(k, rng, monkeypatch):
    """Relative 1e-12 against CHOLMOD's own solve of the same factor (round-off of another order of
    operations), residual below 1e-10; each column's arithmetic does not depend on the others, so
    solving the columns in one block, split over two threads, or one at a time (one to four columns
    and the chunk widths 3 T up to 48 have loops of their own) gives the same bits."""
    V, F = icosphere(3)
    n = V.shape[0]
    E = np.r_[F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]]
    A = sp.csr_matrix((np.ones(len(E)), (E[:, 0], E[:, 1])), shape=(n, n))
    A = ((A + A.T) > 0).astype(float)
    Kt = (sp.diags(np.asarray(A.sum(axis=1)).ravel() + 0.1) - A).tocsc()  # a mesh Laplacian + 0.1 I
    f = CholeskyFactor(Kt, "cholmod")
    assert f._cholmod._simplicial is not None  # a mesh's sparse system: CHOLMOD's simplicial factor
    B = rng.normal(size=(n, k))
    monkeypatch.setattr(linalg, "_SPLIT_ENTRIES", 0)  # split from 8 columns on, whatever the size
    assert len(f._cholmod.spans(k)) == (2 if k >= 8 else 1)
    X = f.solve(B)
    assert np.linalg.norm(Kt @ X - B) / np.linalg.norm(B) < 1e-10
    cols = np.column_stack([f.solve(B[:, j : j + 1]) for j in range(k)])
    assert np.array_equal(f.solve(B, split=False), X) and np.array_equal(cols, X)
    monkeypatch.setattr(f._cholmod, "_simplicial", None)  # CHOLMOD's cholmod_solve2
    ref = f.solve(B)
    assert np.abs(X - ref).max() <= 1e-12 * np.abs(ref).max()


def _grid_laplacian(m: int) -> sp.csc_matrix:
    """The 7-point Laplacian of an m³ grid + 0.01 I: CHOLMOD factors it supernodally, with a tree
    of supernodes that splits into subtrees."""
    one, D = sp.identity(m), sp.diags([-np.ones(m - 1), 2 * np.ones(m), -np.ones(m - 1)], [-1, 0, 1])
    L = sp.kron(sp.kron(D, one), one) + sp.kron(sp.kron(one, D), one) + sp.kron(sp.kron(one, one), D)
    return (L + 0.01 * sp.identity(m**3)).tocsc()


@needs_native
@pytest.mark.skipif(
    "cholmod" not in available_backends(), reason="no CHOLMOD to reach (cvxopt's or cholespy's)"
)
@pytest.mark.parametrize("k", [1, 3, 5, 48])
def test_compiled_supernodal_solve_agrees_with_cholmod_and_with_itself(k, rng, monkeypatch):
    """On a supernodal factor: three columns on a factor this small go to CHOLMOD's solve (where it
    runs on cvxopt's BLAS; else to the kernel), and to the kernel once the factor counts as large; the kernel against CHOLMOD's own supernodal solve to
    1e-12 relative, residual below 1e-10; the same bits with the two groups of subtrees on two
    threads or one after the other, and for the columns solved one at a time (each column's
    operations do not depend on the block)."""
    Kt = _grid_laplacian(12)
    f = CholeskyFactor(Kt, "cholmod")
    B3 = rng.normal(size=(Kt.shape[0], 3))
    narrow_to_cholmod = linalg.CHOLMOD_SOURCE == "cvxopt"  # cholespy's CHOLMOD: the reference BLAS
    X3 = f.solve(B3)  # below _SUPER_MIN_COLUMNS: CHOLMOD's solve (on cvxopt's BLAS)
    monkeypatch.setattr(f._cholmod, "_supernodal", None)
    X3c = f.solve(B3)
    assert (
        np.array_equal(X3c, X3) if narrow_to_cholmod else np.abs(X3c - X3).max() <= 1e-12 * np.abs(X3).max()
    )
    monkeypatch.undo()
    calls, real = [], linalg._super_solve
    monkeypatch.setattr(linalg, "_super_solve", lambda *a: calls.append(1) or real(*a))
    f.solve(B3)
    assert len(calls) == (0 if narrow_to_cholmod else 1)
    monkeypatch.setattr(linalg, "_SUPER_MIN_STORED", 1)  # a "large" factor: the kernel at every width
    assert np.abs(f.solve(B3) - X3).max() <= 1e-12 * np.abs(X3).max() and len(calls) == 2 - narrow_to_cholmod
    views = f._cholmod._supernodal
    assert views is not None and f._cholmod._simplicial is None
    T, G0, G1 = f._cholmod._sweep_plan()[:3]
    assert T.size and G0.size and G1.size  # the parallel path has both groups to run
    B = rng.normal(size=(Kt.shape[0], k))
    X = f.solve(B)
    assert np.linalg.norm(Kt @ X - B) / np.linalg.norm(B) < 1e-10
    assert np.array_equal(f.solve(B, split=False), X)
    monkeypatch.setattr(linalg._kernels, "usable_cpus", lambda: 1)
    assert np.array_equal(f.solve(B), X)
    cols = np.column_stack([f.solve(B[:, j : j + 1]) for j in range(k)])
    assert np.array_equal(cols, X)
    monkeypatch.setattr(f._cholmod, "_supernodal", None)  # CHOLMOD's cholmod_solve2
    ref = f.solve(B)
    assert np.abs(X - ref).max() <= 1e-12 * np.abs(ref).max()


@needs_native
@pytest.mark.skipif(
    "cholmod" not in available_backends(), reason="no CHOLMOD to reach (cvxopt's or cholespy's)"
)
def test_supernodal_solve_follows_a_refactor(rng):
    """The compiled solve reads the factor's current values: after a refactor of 2K with the same
    pattern the solution halves (to round-off), and after a refactor with a new pattern it solves
    the new system."""
    Kt = _grid_laplacian(8)
    f = CholeskyFactor(Kt, "cholmod")
    B = rng.normal(size=(Kt.shape[0], linalg._SUPER_MIN_COLUMNS))
    X = f.solve(B)
    f.refactor(2.0 * Kt)
    assert np.abs(2.0 * f.solve(B) - X).max() <= 1e-12 * np.abs(X).max()
    K2 = (Kt @ Kt).tocsc()  # a denser pattern: a new analysis
    f.refactor(K2)
    assert f._cholmod._supernodal is not None
    X2 = f.solve(B)
    assert np.linalg.norm(K2 @ X2 - B) / np.linalg.norm(B) < 1e-10


@needs_native
@pytest.mark.skipif(
    "cholmod" not in available_backends(), reason="no CHOLMOD to reach (cvxopt's or cholespy's)"
)
@pytest.mark.parametrize("m", [8, 12])
def test_sweep_plan_splits_the_tree_of_supernodes(m):
    """The plan of the two-thread solve: every supernode in exactly one of T, G0, G1; T holds the
    parent of each of its supernodes (its rows are ancestors' only); a group's supernodes have their
    rows below the diagonal block in their own group or in T, and those in T, only those, are moved
    to the group's own rows beyond the factor."""
    f = CholeskyFactor(_grid_laplacian(m), "cholmod")
    sup, pi, _, rows, _, _ = f._cholmod._supernodal
    T, G0, G1, trows, fwd = f._cholmod._sweep_plan()
    ns, n = sup.size - 1, int(sup[-1])
    where = np.full(ns, -1)
    for g, part in enumerate((T, G0, G1)):
        assert np.all(where[part] == -1)
        where[part] = g
    assert np.all(where >= 0)
    col_sn = np.repeat(np.arange(ns), np.diff(sup))
    assert np.array_equal(np.sort(trows), np.flatnonzero(where[col_sn] == 0))
    slot = {int(r): i for i, r in enumerate(trows)}
    for s_ in range(ns):
        nc = sup[s_ + 1] - sup[s_]
        below = rows[pi[s_] + nc : pi[s_ + 1]]
        owners = where[col_sn[below]]
        if where[s_] == 0:
            assert np.all(owners == 0) and np.array_equal(fwd[pi[s_] : pi[s_ + 1]], rows[pi[s_] : pi[s_ + 1]])
            continue
        g = where[s_] - 1
        assert np.all((owners == 0) | (owners == where[s_]))
        want = [n + g * trows.size + slot[int(r)] if owners[i] == 0 else r for i, r in enumerate(below)]
        assert np.array_equal(fwd[pi[s_] + nc : pi[s_ + 1]], want)


def _lower_entries(views):
    """A supernodal factor's values below and on the diagonal (the upper part of each diagonal block
    is storage only), with the (row, column) of each on the factor's ordering."""
    sup, pi, px, rows, x, _ = views
    r, c, v = [], [], []
    for s_ in range(sup.size - 1):
        nc, nr = sup[s_ + 1] - sup[s_], pi[s_ + 1] - pi[s_]
        B = x[px[s_] : px[s_ + 1]].reshape(nc, nr)  # column-major block: B[j, i] = L[rows[i], sup + j]
        j, i = np.nonzero(np.arange(nr)[None, :] >= np.arange(nc)[:, None])
        r.append(rows[pi[s_] + i])
        c.append(sup[s_] + j)
        v.append(B[j, i])
    return np.concatenate(r), np.concatenate(c), np.concatenate(v)


def _cholmod_factorize(f):
    """CHOLMOD's own numeric factorization into f's factor (its analysis kept); L->minor."""
    import ctypes

    c = f._cholmod
    linalg._CHOLMOD.cholmod_factorize(ctypes.byref(c._A), c._L, c._common)
    return ctypes.c_size_t.from_address(c._L.value + linalg._OFF_MINOR).value


@needs_native
@pytest.mark.skipif(
    "cholmod" not in available_backends(), reason="no CHOLMOD to reach (cvxopt's or cholespy's)"
)
@pytest.mark.parametrize("m", [12, 16])
def test_compiled_supernodal_factor_agrees_with_cholmod(m, rng, monkeypatch):
    """The compiled factorization (the default on a supernodal analysis) against CHOLMOD's
    ``cholmod_factorize`` into the same structure: every entry of L to 1e-12 of the largest, and
    ``L Lᵀ = P K Pᵀ`` to 1e-12; the same bits with the groups and the split updates on two threads
    or one after the other; the kernel's own loops for every dense step (no BLAS) agree to 1e-12
    too. The grids give both groups, a top set with a split update, and blocks on both sides of the
    BLAS threshold."""
    Kt = _grid_laplacian(m)
    calls, real = [], linalg._super_factor
    monkeypatch.setattr(linalg, "_super_factor", lambda *a: calls.append(a[-1]) or real(*a))
    f = CholeskyFactor(Kt, "cholmod")
    plan = f._cholmod._fplan
    assert calls == [True] and plan["G0"].size and plan["G1"].size and plan["cut"]
    r, c, ours = _lower_entries(f._cholmod._supernodal)
    n = Kt.shape[0]
    L = sp.csc_matrix((ours, (r, c)), shape=(n, n))
    perm = f._cholmod._supernodal[5]
    PKP = Kt[perm][:, perm]
    assert abs(L @ L.T - PKP).max() <= 1e-12 * abs(PKP).max()
    monkeypatch.setattr(linalg._kernels, "usable_cpus", lambda: 1)
    f.refactor(Kt)
    assert calls[-1] is False and np.array_equal(_lower_entries(f._cholmod._supernodal)[2], ours)
    monkeypatch.setattr(linalg, "_blas_table", lambda: None)
    f.refactor(Kt)
    own = _lower_entries(f._cholmod._supernodal)[2]
    assert not np.array_equal(own, ours) and np.abs(own - ours).max() <= 1e-12 * np.abs(ours).max()
    assert _cholmod_factorize(f) == n
    ref = _lower_entries(f._cholmod._supernodal)[2]
    assert np.abs(ours - ref).max() <= 1e-12 * np.abs(ref).max()
    B = rng.normal(size=(n, 3))
    f.refactor(Kt)
    assert np.linalg.norm(Kt @ f.solve(B) - B) / np.linalg.norm(B) < 1e-10


@needs_native
@pytest.mark.skipif(
    "cholmod" not in available_backends(), reason="no CHOLMOD to reach (cvxopt's or cholespy's)"
)
def test_factor_assembly_places_every_entry_of_the_matrix():
    """The assembly's map (``super_dest``) on its own: the blocks assembled from K and nothing
    factored hold exactly the lower triangle of P K Pᵀ (read back through the structure), and a
    matrix with an entry the structure has no place for is refused."""
    Kt = _grid_laplacian(8)
    f = CholeskyFactor(Kt, "cholmod")
    views, plan = f._cholmod._supernodal, f._cholmod._fplan
    every = np.arange(views[0].size - 1, dtype=np.int32)
    K.super_assemble(
        views[:5], every, plan["aptr"], plan["src"], plan["dest"], f._cholmod._x, plan["tslot"], None, None
    )
    r, c, v = _lower_entries(views)
    n, perm = Kt.shape[0], views[5]
    A = sp.csc_matrix((v, (r, c)), shape=(n, n))
    assert abs(A - sp.tril(Kt[perm][:, perm])).max() == 0.0
    iperm = np.empty(n, np.int32)
    iperm[perm] = np.arange(n, dtype=np.int32)
    far = sp.tril(Kt + sp.csc_matrix(([1.0], ([n - 1], [0])), shape=(n, n))).tocsc()  # a new entry
    sup, pi, px, rows = views[:4]
    with pytest.raises(ValueError, match="no place"):
        K.super_dest(sup, pi, px, rows, iperm, far.indptr.astype(np.int32), far.indices.astype(np.int32))


@needs_native
@pytest.mark.skipif(
    "cholmod" not in available_backends(), reason="no CHOLMOD to reach (cvxopt's or cholespy's)"
)
@pytest.mark.parametrize("where", [0, "last"])
def test_compiled_factor_stops_at_the_pivot_cholmod_stops_at(where):
    """A matrix made indefinite at one diagonal entry (of a leaf's column, or of the root's): the
    compiled factorization raises NotPositiveDefiniteError at the column where ``cholmod_factorize``
    stops (``L->minor``), and the factor works again after a refactor with the SPD matrix."""
    Kt = _grid_laplacian(8)
    f = CholeskyFactor(Kt, "cholmod")
    perm = f._cholmod._supernodal[5]
    n = Kt.shape[0]
    i = int(perm[0 if where == 0 else n - 1])
    bad = (Kt - sp.csc_matrix(([50.0], ([i], [i])), shape=(n, n))).tocsc()
    with pytest.raises(linalg.NotPositiveDefiniteError, match=r"column (\d+)") as err:
        f.refactor(bad)
    col = int(err.value.args[0].split("column ")[1].rstrip(")"))
    assert col == _cholmod_factorize(f) < n
    f.refactor(Kt)
    B = np.ones((n, 1))
    assert np.linalg.norm(Kt @ f.solve(B) - B) < 1e-10 * np.linalg.norm(B)


@needs_native
@pytest.mark.skipif(
    "cholmod" not in available_backends(), reason="no CHOLMOD to reach (cvxopt's or cholespy's)"
)
@pytest.mark.parametrize("where", [0, "middle", "last"])
def test_compiled_factor_refuses_a_nan(where):
    """A NaN on the diagonal (of a leaf's column, a middle one, the root's) is a pivot that is not
    positive somewhere at or after its column: NotPositiveDefiniteError, not a factor of NaNs."""
    Kt = _grid_laplacian(12)
    n = Kt.shape[0]
    f = CholeskyFactor(Kt, "cholmod")
    i = int(f._cholmod._supernodal[5][{0: 0, "middle": n // 2, "last": n - 1}[where]])
    bad = (Kt + sp.csc_matrix(([np.nan], ([i], [i])), shape=(n, n))).tocsc()
    with pytest.raises(linalg.NotPositiveDefiniteError):
        CholeskyFactor(bad, "cholmod")


def _two_components_and_an_isolated_vertex():
    Vh, Fh = icosphere(2)
    Ve, Fe = icosphere(1, (0.2, 0.2, 0.2))
    Vt = np.r_[Vh, Ve + [0.0, 0.0, 1.5], [[3.0, 0.0, 0.0]]]  # the last vertex is on no face
    Ft = np.r_[Fh, Fe + Vh.shape[0]]
    return Vt, Ft


@needs_native
@pytest.mark.parametrize("case", ["one component", "components and isolated", "constraints"])
def test_finish_bit_identical_to_numpy(case, rng, monkeypatch):
    V, F = icosphere(2)
    Vs, Fs = V, F
    Vt, Ft = V.copy(), F
    idx = np.zeros(0, np.int64)
    if case == "components and isolated":
        Vt, Ft = _two_components_and_an_isolated_vertex()
        Vs, Fs = Vt, Ft
    dt = DeformationTransfer(Vs, Fs, Vt, Ft, _identity_pairs(Ft))
    X = np.stack([bend(Vs, a) for a in (0.3, -0.2, 0.5)])
    pos = None
    if case == "constraints":
        idx = np.array([4, 17, 60])
        pos = kn.vertex_major(Vt[idx] + rng.normal(scale=0.02, size=(3, 3, 3))).reshape(3, 9)
    f = dt._factor_for(idx)
    assert f.native is not None and f.native.perm is not None  # the solution on the factor's rows
    XE = dt._stacked(X)
    Rn = asm.rhs(XE, f.B, f.b0, f.native)  # compiled, on the factor's rows
    R = asm.rhs(XE, f.B, f.b0)  # scipy, on the free rows
    if idx.size:
        Rn -= f.native.Kfc @ pos
        R -= f.Kfc @ pos
    assert np.array_equal(Rn, R[f.native.perm])
    Yn = f.fac.solve_ordered(Rn)
    Y = f.fac.solve(R)
    assert np.array_equal(Yn, Y[f.native.perm])  # the same solve, without the two copies
    a = np.full((3, Vt.shape[0], 3), np.nan)
    dt._finish(f, idx, a, (0, 3), (XE, pos), Yn)
    monkeypatch.setattr(nat, "kernels", lambda: None)
    b = np.full_like(a, np.nan)
    dt._finish(f, idx, b, (0, 3), (XE, pos), Y)
    assert np.isfinite(a).all() and np.array_equal(a, b)
    if case == "components and isolated":
        assert dt.report.n_components == 2 and dt.report.n_isolated_vertices == 1


@needs_native
def test_finish_refuses_non_finite(rng):
    V, F = icosphere(1)
    dt = DeformationTransfer(V, F, V, F, _identity_pairs(F))
    f = dt._factor_for(dt._held)
    XE = dt._stacked(V[None])
    Y = f.fac.solve_ordered(asm.rhs(XE, f.B, f.b0, f.native))
    Y[2, 1] = np.inf
    with pytest.raises(FloatingPointError, match="non-finite"):
        dt._finish(f, np.zeros(0, np.int64), np.empty((1, V.shape[0], 3)), (0, 1), (XE, None), Y)


@needs_native
@pytest.mark.parametrize("formulation", ["gradient", "paper"])
def test_transfer_with_and_without_the_kernels(formulation, rng, monkeypatch):
    """The batch on threads (chunks of a few poses) against the numpy / CHOLMOD path: 1e-12 of the
    bounding-box diagonal (the back-substitutions round differently); against itself with other
    chunks: bit for bit; constraints and a single pose the same way."""
    X, F = _poses(rng, T=11)
    V = X.mean(axis=0)
    Vt = V * [1.3, 0.8, 1.0]
    P = _identity_pairs(F)
    diag = np.linalg.norm(Vt.max(0) - Vt.min(0))
    idx = np.array([2, 40])
    pos = Vt[idx] + rng.normal(scale=0.01, size=(11, 2, 3))
    dt = DeformationTransfer(V, F, Vt, F, P, formulation=formulation)
    assert dt.report.kernels == "native"
    got = [dt.transfer(X), dt.transfer(X, constraints=(idx, pos)), dt.transfer(X[4])]
    monkeypatch.setattr(tr, "_NATIVE_POSES", 2)
    assert np.array_equal(dt.transfer(X), got[0])
    monkeypatch.setenv(nat.ENV, "0")
    ref = DeformationTransfer(V, F, Vt, F, P, formulation=formulation)
    assert ref.report.kernels == "numpy"
    want = [ref.transfer(X), ref.transfer(X, constraints=(idx, pos)), ref.transfer(X[4])]
    for g, w in zip(got, want):
        assert np.abs(g - w).max() <= 1e-12 * diag


@needs_native
def test_kernels_check_their_arguments():
    X = np.zeros((2, 4, 3))
    F = np.array([[0, 1, 2]], np.int64)
    with pytest.raises(TypeError, match="F should be C-contiguous int64"):
        K.stack(X, F.astype(np.int32), np.empty((5, 3, 2)))
    with pytest.raises(ValueError, match="shapes"):
        K.stack(X, F, np.empty((4, 3, 2)))
    with pytest.raises(ValueError, match="face index is out of range"):
        K.degenerate_faces(X[0], F + 2, 1e-8)
    with pytest.raises(TypeError, match="Y should be C-contiguous"):
        K.solve(np.arange(3, dtype=np.int32), np.arange(2, dtype=np.int32), np.ones(2), np.ones((3, 2)).T)
    one = np.array([0, 2], np.int32)  # one supernode of two columns
    with pytest.raises(ValueError, match="supernode is out of range"):
        K.super_sweep(
            one,
            one,
            np.array([0, 4], np.int32),
            one,
            np.ones(4),
            np.array([1], np.int32),
            np.ones((2, 1)),
            False,
        )
    fac = (one, one, np.array([0, 4], np.int32), one, np.ones(4))
    with pytest.raises(ValueError, match="supernode is out of range"):
        K.super_panel(fac, 1, None)
    with pytest.raises(ValueError, match="too short"):
        K.super_panel((one, one, np.array([0, 4], np.int32), one, np.ones(3)), 0, None)


@needs_native
def test_area_ratio_of_the_stacking_is_the_robust_checks(rng):
    """The ratio |e|² / da0 that the compiled stacking writes equals the robust check's own einsum bit
    for bit, so the check flags the same faces with the same replacements (a pose with a spike)."""
    V, F = icosphere(3)
    dt = DeformationTransfer(V, F, V, F, _identity_pairs(F))
    X = np.stack([bend(V, a) for a in (0.2, -0.4, 0.1)])
    X[1, 7] *= 40.0  # a spike: its faces stretch far beyond their neighbours
    XE, A = dt._stacked(X, ratio=True)
    E = XE[V.shape[0] :]
    assert A is not None and np.array_equal(A, np.einsum("fct,fct->tf", E, E) / dt._robust.da0)
    f = dt._factor_for(dt._held)
    R0 = asm.rhs(XE, f.B, f.b0, f.native)
    R1 = R0.copy()
    n0 = terms.robust_correction(dt._robust, XE, dt.pairs, f.native.AtW, R0)
    n1 = terms.robust_correction(dt._robust, XE, dt.pairs, f.native.AtW, R1, ratio=A)
    assert n0[1] > 0 and np.array_equal(n0, n1) and np.array_equal(R0, R1)


@needs_native
def test_one_usable_cpu_runs_the_chunks_in_turn(rng, monkeypatch):
    """A process allowed one CPU (a pinned batch worker) runs the chunks one after the other, with the
    same results bit for bit as on threads."""
    from concurrent.futures import ThreadPoolExecutor

    X, F = _poses(rng, T=9)
    V = X.mean(axis=0)
    dt = DeformationTransfer(V, F, V * 1.1, F, _identity_pairs(F))
    threaded = dt.transfer(X)
    one = ThreadPoolExecutor(max_workers=1)
    monkeypatch.setattr(kn, "_SPAN_POOL", one)
    monkeypatch.setattr(one, "map", lambda *a: pytest.fail("a one-thread pool is not used"))
    assert np.array_equal(dt.transfer(X), threaded)


@needs_native
def test_public_rhs_and_solve_are_on_the_free_rows(rng, monkeypatch):
    """``rhs`` and ``solve`` keep the free rows' order whatever the kernels do inside (the transfer
    works on the factor's own ordering): the right-hand side bit for bit the one without the kernels,
    the solution to round-off."""
    V, F = icosphere(2)
    X = np.stack([bend(V, a) for a in (0.3, -0.2)])
    dt = DeformationTransfer(V, F, V * 1.2, F, _identity_pairs(F))
    assert dt._factor_for(dt._held).native.perm is not None
    R = dt.rhs(X)
    Y = dt.solve(R)
    monkeypatch.setenv(nat.ENV, "0")
    ref = DeformationTransfer(V, F, V * 1.2, F, _identity_pairs(F))
    R0 = ref.rhs(X)
    assert np.array_equal(R, R0)  # the same sums, permuted back
    Y0 = ref.solve(R0)
    assert np.abs(Y - Y0).max() <= 1e-12 * np.abs(Y0).max()


@needs_native
def test_inverse_frames_agree_with_numpy(rng, monkeypatch):
    """The compiled inverse rest frames against geometry's numpy adjugate: relative 1e-14 (the same
    operations in the same order: bit for bit with the numpy this project is tested with), on the
    bundled horse and camel, a mesh with degenerate faces (the identity's inverse there) and
    coordinates beyond the squared-area range (handed to the numpy path)."""
    from deftransfer import datasets
    from deftransfer import geometry as geo

    h, c = datasets.load_horse(), datasets.load_camel()
    V, F = icosphere(2)
    Vd = V.copy()
    Vd[F[3, 1]] = Vd[F[3, 0]]  # face 3 and its neighbours at that vertex collapse
    cases = [(h.V, h.F), (c.V, c.F), (Vd, F), (1e70 * V, F), (1e-100 * V, F)]
    got = [geo.inverse_frames(Vc, Fc) for Vc, Fc in cases]
    monkeypatch.setattr(nat, "kernels", lambda: None)
    for (Vc, Fc), g in zip(cases, got):
        want = geo.inverse_frames(Vc, Fc)
        scale = np.abs(want).max(axis=(1, 2), keepdims=True)
        assert np.all(np.abs(g - want) <= 1e-14 * scale)
    deg = geo.degenerate_faces(Vd, F)
    assert deg.any() and np.array_equal(got[2][deg], np.broadcast_to(np.eye(3), (int(deg.sum()), 3, 3)))


@needs_native
def test_degenerate_faces_agree_with_numpy(monkeypatch):
    """The compiled mask of degenerate faces equals geometry's numpy one: the bundled meshes (none),
    collapsed faces, a sliver near the tolerance's side and a face with a NaN vertex."""
    from deftransfer import datasets
    from deftransfer import geometry as geo

    h, c = datasets.load_horse(), datasets.load_camel()
    V, F = icosphere(3)
    Vn = V.copy()
    Vn[F[5, 1]] = Vn[F[5, 0]]
    Vn[F[9, 2]] = np.nan
    Vs = V.copy()
    Vs[F[20, 2]] = Vs[F[20, 0]] + 1e-9 * (Vs[F[20, 1]] - Vs[F[20, 0]])
    cases = [(h.V, h.F), (c.V, c.F), (Vn, F), (Vs, F)]
    got = [geo.degenerate_faces(Vc, Fc) for Vc, Fc in cases]
    monkeypatch.setattr(nat, "kernels", lambda: None)
    for (Vc, Fc), g in zip(cases, got):
        assert np.array_equal(g, geo.degenerate_faces(Vc, Fc))
    assert not got[0].any() and got[2][5] and got[2][9] and got[3][20]


# The loader: the build's record and the checks a library passes before it is loaded.


def _copy_build(folder: Path) -> dict:
    """The build's record and its libraries copied from the package into ``folder``; the record."""
    record = nat.read_record(nat._HERE)
    folder.mkdir(mode=0o755)
    for name in [nat._RECORD] + [e["file"] for e in record["libraries"]]:
        shutil.copy(nat._HERE / name, folder / name)
    return record


@pytest.fixture
def build(tmp_path, monkeypatch):
    """``(folder, record)``: a copy of the package's build, loaded as the package's is (the best level,
    whatever level this process was made to load)."""
    monkeypatch.delenv(nat.LEVEL_ENV, raising=False)
    return tmp_path / "pkg", _copy_build(tmp_path / "pkg")


def _best(record: dict) -> dict:
    return max(record["libraries"], key=lambda e: e["rank"])


def _replace(path: Path, data: bytes) -> None:
    """``path`` replaced by a new file holding ``data`` (a library loaded from it stays mapped whole:
    truncating a mapped file in place would kill this process with SIGBUS when the pages are read)."""
    path.unlink()
    path.write_bytes(data)


def _write_record(folder: Path, record: dict) -> None:
    (folder / nat._RECORD).write_text(json.dumps(record))


def _best_for_this_cpu(folder: Path, record: dict) -> str:
    """The best level of ``record`` that the CPU runs, as the baseline library of ``folder`` says."""
    libs = sorted(record["libraries"], key=lambda e: e["rank"])
    if not libs[0]["rank"]:
        return libs[0]["level"]
    cpu = nat._open(folder, libs[0]).dt_cpu_level()
    return max((e for e in libs if e["rank"] <= cpu), key=lambda e: e["rank"])["level"]


@needs_native
def test_the_loaded_library_is_the_best_level_this_cpu_runs(tmp_path, monkeypatch):
    """A copy of the build loads the best level built that the baseline library says this CPU runs,
    and the library loaded reports that level (it is checked on loading); the kernels work."""
    forced = os.environ.get(nat.LEVEL_ENV)
    monkeypatch.delenv(nat.LEVEL_ENV, raising=False)
    record = _copy_build(tmp_path / "pkg")
    kern, level, skipped = nat._load(tmp_path / "pkg")
    assert level == _best_for_this_cpu(tmp_path / "pkg", record) and not skipped
    if not forced:
        assert nat.level == level  # the package's own load
    X = np.zeros((1, 3, 3))
    assert kern.stack(X, np.array([[0, 1, 2]], np.int64), np.empty((4, 3, 1))) == 0


def _without_library(monkeypatch, folder: Path) -> None:
    """The loader pointed at ``folder`` as if it were the package's, nothing loaded yet."""
    monkeypatch.setenv(nat.ENV, "1")
    monkeypatch.delenv(nat.LEVEL_ENV, raising=False)
    monkeypatch.setattr(nat, "_HERE", folder)
    for name, value in (("_KERNELS", None), ("_FAILED", False), ("load_error", None), ("level", None)):
        monkeypatch.setattr(nat, name, value)


@needs_native
def test_without_a_library_the_numpy_path_runs_and_says_so_once(build, tmp_path, monkeypatch):
    """A build whose libraries are missing: one warning naming the numpy kernels and their cost, the
    reason kept, no second warning, and the transfer as without the kernels."""
    folder, record = build
    for e in record["libraries"]:
        (folder / e["file"]).unlink()
    _without_library(monkeypatch, folder)
    with pytest.warns(
        UserWarning, match=r"not used \(.*cannot be opened.*numpy kernels run, [0-9][-0-9]*x slower per pose"
    ):
        assert nat.kernels() is None
    assert "cannot be opened" in nat.load_error and not nat.enabled()
    V, F = icosphere(1)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # said once: no second warning
        dt = DeformationTransfer(V, F, V, F, _identity_pairs(F))
    assert dt.report.kernels == "numpy"
    assert np.abs(dt.transfer(2.0 * V + 1.0) - (2.0 * V + 1.0)).max() < 1e-10


def test_an_installation_built_without_the_kernels_says_so(tmp_path):
    """A package folder without the build's record (built where no library compiles): refused with
    that reason, nothing loaded."""
    with pytest.raises(nat.RefusedLibraryError, match="none was built with this installation"):
        nat._load(tmp_path)


def test_explicitly_disabled_kernels_say_nothing(monkeypatch):
    monkeypatch.setenv(nat.ENV, "0")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert nat.kernels() is None


@needs_native
def test_a_truncated_or_foreign_library_is_refused_and_a_lower_level_runs(build, tmp_path):
    """The best library truncated (a partial copy), then replaced by another level's library (a whole
    ELF file, not the one built): neither is loaded, the next level is, and why is said; with every
    library truncated, none is loaded."""
    folder, record = build
    if len(record["libraries"]) < 2:
        pytest.skip("one level built")
    best = _best(record)
    lib = folder / best["file"]
    data = lib.read_bytes()
    _replace(lib, data[: len(data) // 2])
    _, level, skipped = nat._load(folder)
    assert level != best["level"] and skipped[0].startswith(best["level"])
    assert re.search(
        rf"has {best['size'] // 2} bytes, not the {best['size']} built \(truncated\?\)", skipped[0]
    )
    other = next(e for e in record["libraries"] if e is not best)
    _replace(lib, (folder / other["file"]).read_bytes().ljust(best["size"], b"\0")[: best["size"]])
    _, level, skipped = nat._load(folder)
    assert level != best["level"] and "SHA-256 differs" in skipped[0]
    for e in record["libraries"]:
        _replace(folder / e["file"], b"\x7fELF" + b"\0" * 60)
    with pytest.raises(nat.RefusedLibraryError, match=r"has 64 bytes, not the \d+ built \(truncated\?\)"):
        nat._load(folder)


@needs_native
def test_a_library_without_the_kernels_is_refused(build, tmp_path):
    """A record that names a foreign library (the C maths library, as if the build had made it):
    loaded, found to lack the kernels' symbols, refused, and the next level runs."""
    maps = Path("/proc/self/maps")
    found = [ln.split()[-1] for ln in maps.read_text().splitlines()] if maps.exists() else []
    path = next((Path(p) for p in found if Path(p).name.startswith("libm.so")), None)  # loaded by numpy
    if path is None:
        pytest.skip("no C maths library file found among the loaded libraries")
    folder, record = build
    best = _best(record)
    data = path.read_bytes()
    _replace(folder / best["file"], data)
    best.update(size=len(data), sha256=nat._sha256(data))
    _write_record(folder, record)
    if len(record["libraries"]) == 1:
        with pytest.raises(nat.RefusedLibraryError, match="lacks dt_build_level"):
            nat._load(folder)
    else:
        _, level, skipped = nat._load(folder)
        assert level != best["level"] and "lacks dt_build_level" in skipped[0]


@needs_native
@pytest.mark.skipif(not hasattr(os, "getuid"), reason="POSIX owners and modes")
def test_a_library_or_record_others_can_write_or_own_is_refused(build, tmp_path):
    """Writable by all, by a group that is not the owner's own (as root; its own group is accepted),
    owned by another user (as root), a symbolic link, a FIFO (not waited on), a folder writable by
    all: refused before loading."""
    folder, record = build
    best = _best(record)
    lib = folder / best["file"]
    checks = [(lambda: lib.chmod(0o646), "can be written by other users")]
    if os.getuid() == 0:  # root's own group is private (named after it, no other member): accepted
        os.chown(lib, 0, 0)
        lib.chmod(0o664)
        assert nat._open(folder, best).dt_build_level() == best["rank"]
        checks += [(lambda: (lib.chmod(0o664), os.chown(lib, -1, 12345)), "can be written by other users"),
                   (lambda: os.chown(lib, 12345, -1), "belongs to another user")]  # fmt: skip
    for change, message in checks:
        change()
        with pytest.raises(nat.RefusedLibraryError, match=message):
            nat._open(folder, best)
        shutil.copy(nat._HERE / best["file"], tmp_path / "fresh")
        lib.unlink()
        shutil.move(tmp_path / "fresh", lib)
    lib.rename(tmp_path / "elsewhere.so")
    lib.symlink_to(tmp_path / "elsewhere.so")
    with pytest.raises(nat.RefusedLibraryError, match="cannot be opened"):
        nat._open(folder, best)
    lib.unlink()
    os.mkfifo(lib)
    with pytest.raises(nat.RefusedLibraryError, match="not a regular file"):
        nat._open(folder, best)
    folder.chmod(0o757)
    with pytest.raises(nat.RefusedLibraryError, match=r"pkg can be written by other users"):
        nat.read_record(folder)


@needs_native
def test_a_record_that_is_not_the_builds_is_refused(build, tmp_path):
    """The record not JSON, naming a file outside the folder, or a size beyond any library; a
    ``_native.c`` beside the libraries that is not the one they were built from (a source checkout
    whose kernels were not rebuilt after an edit)."""
    folder, record = build
    (folder / nat._RECORD).write_text("{")
    with pytest.raises(nat.RefusedLibraryError, match="record .* is not valid"):
        nat._load(folder)
    for key, value in (("file", "../elsewhere.so"), ("size", 1 << 40), ("rank", "3")):
        bad = json.loads(json.dumps(record))
        bad["libraries"][0][key] = value
        _write_record(folder, bad)
        with pytest.raises(nat.RefusedLibraryError, match="is not valid"):
            nat._load(folder)
    _write_record(folder, record)
    (folder / nat._SOURCE).write_text("/* edited */\n")
    with pytest.raises(nat.RefusedLibraryError, match="built from another _native.c: rebuild"):
        nat._load(folder)


@needs_native
@pytest.mark.parametrize("level", ["x86-64-v9", ""])
def test_a_forced_level_must_be_built_and_run_here(level, build, tmp_path, monkeypatch):
    """``DEFTRANSFER_NATIVE_LEVEL`` names a level built that the CPU runs, or nothing is loaded; empty
    means the best."""
    folder, record = build
    monkeypatch.setenv(nat.LEVEL_ENV, level)
    if level:
        with pytest.raises(nat.RefusedLibraryError, match="not a level built"):
            nat._load(folder)
    else:
        assert nat._load(folder)[1] == _best_for_this_cpu(folder, record)


def _levels_built() -> list:
    try:
        return sorted(e["level"] for e in nat.read_record(nat._HERE)["libraries"])
    except nat.RefusedLibraryError:
        return []


@pytest.mark.slow
@needs_native
@pytest.mark.parametrize("level", [lv for lv in _levels_built() if lv != nat.level])
def test_each_level_built_passes_the_kernels_tests(level):
    """The kernels' own tests (this file's, the numpy kernels', the closest points') in a process
    that loads the library of ``level``, for each level built but the one this process runs (the
    suite's own run tests that):
    each level is a separate compilation of the one source, with and without fused multiply-adds."""
    here = Path(__file__).parent
    env = {**os.environ, nat.LEVEL_ENV: level}
    probe = "import deftransfer._native as n; n.load(); print(n.level, n.load_error)"
    ran = subprocess.run([sys.executable, "-c", probe], env=env, capture_output=True, text=True)
    assert ran.stdout.split()[0] == level, ran.stdout + ran.stderr
    tests = [here / f for f in ("test_native.py", "test_kernels.py", "test_closest_points.py")]
    cmd = [
        sys.executable,
        "-m",
        "pytest",
        "-q",
        "-p",
        "no:cacheprovider",
        "-x",
        "-m",
        "not slow",
        *map(str, tests),
    ]
    ran = subprocess.run(cmd, env=env, capture_output=True, text=True, cwd=here.parent, timeout=600)
    assert ran.returncode == 0, ran.stdout[-3000:] + ran.stderr[-2000:]
    assert " passed" in ran.stdout and " skipped" not in ran.stdout.splitlines()[-1], ran.stdout[-500:]
