"""Sparse Cholesky backends: residuals, blocks of right-hand sides against single columns, refactoring,
indefinite matrices, and the CHOLMOD factor's structure and clean-up."""

from __future__ import annotations

import gc

import numpy as np
import pytest
import scipy.sparse as sp

from deftransfer.errors import InputError
from deftransfer.linalg import CholeskyFactor, NotPositiveDefiniteError, available_backends

BACKENDS = available_backends()
needs_cholmod = pytest.mark.skipif(
    "cholmod" not in BACKENDS, reason="no CHOLMOD to reach (cvxopt's or cholespy's)"
)


def _spd(n: int, seed: int, density: float = 0.02) -> sp.csc_matrix:
    """A sparse SPD matrix: a random sparse Gram matrix plus the identity."""
    A = sp.random(n, n, density=density, random_state=seed)
    return (A @ A.T + sp.identity(n)).tocsc()


def _rel_residual(K, X, B) -> float:
    return float(np.linalg.norm(K @ X - B) / np.linalg.norm(B))


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("k", [1, 3, 200])
def test_solves_spd_systems_to_small_residual(backend, k, rng):
    K = _spd(400, 3)
    B = rng.normal(size=(400, k))
    X = CholeskyFactor(K, backend).solve(B)
    assert X.shape == B.shape
    assert _rel_residual(K, X, B) < 1e-10


@pytest.mark.parametrize("backend", BACKENDS)
def test_block_of_columns_equals_column_by_column(backend, rng):
    K = _spd(300, 5)
    B = rng.normal(size=(300, 150))
    f = CholeskyFactor(K, backend)
    X = f.solve(B)
    cols = np.stack([f.solve(B[:, j]) for j in range(B.shape[1])], axis=1)
    assert np.abs(X - cols).max() <= 1e-12 * np.abs(X).max()


@pytest.mark.parametrize("backend", BACKENDS)
def test_solve_does_not_modify_its_input_and_accepts_any_layout(backend, rng):
    K = _spd(120, 7)
    B = rng.normal(size=(120, 4))
    keep = B.copy()
    f = CholeskyFactor(K, backend)
    ref = f.solve(B)
    assert np.array_equal(B, keep)
    for rhs in (np.asfortranarray(B), B[:, ::-1][:, ::-1], B.astype(np.float32)):
        assert np.abs(f.solve(rhs) - ref).max() < 1e-6 * np.abs(ref).max()


@needs_cholmod
def test_cholmod_workspace_reused_across_block_sizes(rng):
    """The solve's workspace is kept between calls; changing the number of columns back and forth
    gives the same answers as a fresh factor."""
    K = _spd(250, 11)
    f = CholeskyFactor(K, "cholmod")
    Bs = [rng.normal(size=(250, k)) for k in (3, 144, 1, 3, 0, 144)]
    got = [f.solve(B) for B in Bs]
    for B, X in zip(Bs, got):
        assert X.shape == B.shape
        if B.size:
            assert np.array_equal(X, CholeskyFactor(K, "cholmod").solve(B))


@pytest.mark.parametrize("backend", BACKENDS)
def test_refactor_same_and_new_pattern(backend, rng):
    K = _spd(200, 13)
    B = rng.normal(size=(200, 6))
    f = CholeskyFactor(K, backend)
    D = sp.diags(rng.uniform(1.0, 3.0, 200))
    K1 = (K + D).tocsc()  # same pattern (the diagonal is already full), new values
    f.refactor(K1)
    assert _rel_residual(K1, f.solve(B), B) < 1e-10
    K2 = (K + sp.eye(200, k=7) + sp.eye(200, k=-7) + 2.0 * sp.identity(200)).tocsc()  # new pattern
    f.refactor(K2)
    assert _rel_residual(K2, f.solve(B), B) < 1e-10
    with pytest.raises(ValueError, match=r"matrix should be 200×200, got \(10, 10\)"):
        f.refactor(sp.identity(10).tocsc())


@pytest.mark.parametrize("backend", BACKENDS)
def test_indefinite_matrix_refused(backend):
    with pytest.raises(NotPositiveDefiniteError):
        CholeskyFactor(sp.diags([1.0, -1.0, 2.0]).tocsc(), backend)
    K = _spd(60, 17)
    f = CholeskyFactor(K, backend)
    bad = K.copy()
    bad.data[bad.indices == np.repeat(np.arange(60), np.diff(bad.indptr))] *= -1.0  # negated diagonal
    with pytest.raises(NotPositiveDefiniteError):
        f.refactor(bad)
    f.refactor(K)  # and the factor recovers with an SPD matrix of the same pattern
    B = np.ones((60, 2))
    assert _rel_residual(K, f.solve(B), B) < 1e-10


@needs_cholmod
def test_cholmod_structure_of_dense_and_diagonal_factors(rng):
    """nnz(L) is n(n+1)/2 for a dense SPD matrix whatever the ordering, and n for a diagonal one."""
    n = 40
    A = rng.normal(size=(n, n))
    dense = CholeskyFactor(sp.csc_matrix(A @ A.T + n * np.eye(n)), "cholmod").structure()
    assert dense["nnz_L"] == n * (n + 1) // 2
    assert dense["stored"] >= dense["nnz_L"]
    diag = CholeskyFactor(sp.diags(np.arange(1.0, n + 1)).tocsc(), "cholmod").structure()
    assert diag["nnz_L"] == n
    with pytest.raises(InputError, match="read from CHOLMOD"):
        CholeskyFactor(sp.diags(np.arange(1.0, n + 1)).tocsc(), "scipy").structure()


@needs_cholmod
def test_cholmod_factor_freed_with_its_object():
    f = CholeskyFactor(_spd(50, 19), "cholmod")
    fin = f._cholmod._finalizer
    assert fin.alive
    del f
    gc.collect()
    assert not fin.alive


@pytest.mark.parametrize("backend", BACKENDS)
def test_solves_from_several_threads_agree_with_sequential(backend, rng):
    from concurrent.futures import ThreadPoolExecutor

    K = _spd(300, 23)
    f = CholeskyFactor(K, backend)
    Bs = [rng.normal(size=(300, k)) for k in (1, 3, 16, 48, 3, 1, 16, 48)]
    seq = [f.solve(B) for B in Bs]
    with ThreadPoolExecutor(max_workers=4) as pool:
        par = list(pool.map(f.solve, Bs))
    assert all(np.array_equal(a, b) for a, b in zip(seq, par))


@needs_cholmod
@pytest.mark.parametrize("k", [8, 9, 47])
def test_cholmod_split_solve_equals_one_block_and_spsolve(k, rng, monkeypatch):
    """A block split over two workspaces and threads gives the one-block solve: bit for bit with a
    simplicial factor (four columns at a time either way), to round-off with a supernodal one (its
    BLAS kernels block by the number of columns; only split when asked to here); and scipy's spsolve
    to round-off."""
    import os

    import scipy.sparse.linalg as spla

    from deftransfer import linalg

    if (os.cpu_count() or 1) < 2:
        pytest.skip("one CPU: the solve is never split")
    monkeypatch.setattr(linalg, "_SPLIT_ENTRIES", 1)
    for K in (_spd(400, 13, 0.004), _spd(300, 17, 0.05)):
        f = CholeskyFactor(K, "cholmod")
        supernodal = f._cholmod.structure()["supernodal"]
        assert len(f._cholmod.spans(k)) == (1 if supernodal else 2)
        if supernodal:
            h = 4 * ((k + 7) // 8)
            monkeypatch.setattr(f._cholmod, "spans", lambda k, h=h: [(0, h), (h, k)])
        B = rng.normal(size=(K.shape[0], k))
        X = f.solve(B)
        one = CholeskyFactor(K, "cholmod")
        monkeypatch.setattr(one._cholmod, "spans", lambda k: [(0, k)])
        X1 = one.solve(B)
        assert np.array_equal(f.solve(B, split=False), X1)  # one block on request
        if supernodal:
            assert np.abs(X - X1).max() <= 1e-13 * np.abs(X1).max()
        else:
            assert np.array_equal(X, X1)
        ref = spla.spsolve(K, B)
        assert np.abs(X - ref).max() <= 1e-10 * np.abs(ref).max()


@needs_cholmod
def test_cholmod_chooses_simplicial_for_a_sparse_factor_and_supernodal_for_a_dense_one(rng):
    """CHOLMOD's own choice (flops per nonzero of L): a tridiagonal matrix gets a simplicial factor,
    a dense one a supernodal factor."""
    n = 200
    tri = sp.diags([-np.ones(n - 1), 4.0 * np.ones(n), -np.ones(n - 1)], [-1, 0, 1]).tocsc()
    assert not CholeskyFactor(tri, "cholmod")._cholmod.structure()["supernodal"]
    A = rng.normal(size=(n, n))
    dense = CholeskyFactor(sp.csc_matrix(A @ A.T + n * np.eye(n)), "cholmod")._cholmod.structure()
    assert dense["supernodal"] and dense["n_supernodes"] >= 1


_WITHOUT_CVXOPT = """
import sys
sys.modules["cvxopt"] = None  # as if cvxopt were not installed: importing it raises ImportError
import numpy as np, scipy.sparse as sp, scipy.sparse.linalg as spla
from deftransfer import _native, linalg
assert linalg.CHOLMOD_SOURCE == "cholespy" and "cholmod" in linalg.available_backends(), linalg.CHOLMOD_SOURCE
m = 12  # the 7-point Laplacian of an m^3 grid + 0.01 I: a supernodal factor
one, D = sp.identity(m), sp.diags([-np.ones(m - 1), 2 * np.ones(m), -np.ones(m - 1)], [-1, 0, 1])
K = (sp.kron(sp.kron(D, one), one) + sp.kron(sp.kron(one, D), one) + sp.kron(sp.kron(one, one), D)
     + 0.01 * sp.identity(m**3)).tocsc()
f = linalg.CholeskyFactor(K, "cholmod")
B = np.random.default_rng(3).normal(size=(m**3, 20))
X, ref = f.solve(B), spla.spsolve(K, B)
assert f._cholmod.structure()["supernodal"]
assert np.abs(X - ref).max() <= 1e-10 * np.abs(ref).max()
assert _native.kernels() is None or linalg.BLAS_SOURCE == "scipy", linalg.BLAS_SOURCE
print("ok", linalg.BLAS_SOURCE)
"""


def test_without_cvxopt_cholmod_comes_from_cholespy_and_agrees_with_superlu():
    """In a process where cvxopt cannot be imported, the cholmod backend's CHOLMOD is cholespy's (its
    module exports it), checked by _check_cholmod; a supernodal factor, factored by the compiled
    kernels with scipy's BLAS where they are, solves as SuperLU does (1e-10 relative)."""
    import subprocess
    import sys

    ran = subprocess.run([sys.executable, "-c", _WITHOUT_CVXOPT], capture_output=True, text=True, timeout=300)
    assert ran.returncode == 0 and ran.stdout.startswith("ok"), ran.stdout + ran.stderr[-3000:]


def test_check_cholmod_refuses_a_library_that_is_not_cholmod():
    """A library without CHOLMOD's functions (the C maths library) is refused."""
    import ctypes
    from pathlib import Path

    from deftransfer import linalg

    maps = Path("/proc/self/maps")
    found = [ln.split()[-1] for ln in maps.read_text().splitlines()] if maps.exists() else []
    path = next((p for p in found if Path(p).name.startswith("libm.so")), None)
    if path is None:
        pytest.skip("no C maths library file found among the loaded libraries")
    with pytest.raises(AttributeError, match="cholmod_analyze"):
        linalg._check_cholmod(ctypes.CDLL(path))
