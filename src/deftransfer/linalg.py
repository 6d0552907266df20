"""Sparse symmetric positive definite factorizations, factored once and solved many times.

Backends, each optional but scipy:

* ``"cholmod"``: CHOLMOD called through ctypes (:class:`_CholmodFactor`), the default for
  :class:`CholeskyFactor`: the library that cvxopt links, found through its ``cvxopt.cholmod``
  module, or without cvxopt the copy that cholespy's extension module links and exports
  (:data:`CHOLMOD_SOURCE` says which). CHOLMOD chooses a simplicial
  or a supernodal factorization from the flops per nonzero of L (simplicial for the transfer's
  systems, supernodal for the correspondence's denser one). Its symbolic analysis is kept, so that
  :meth:`CholeskyFactor.refactor` with the same pattern redoes only the numeric factorization; all
  right-hand sides go to one solve, through blocked transpositions into and out of CHOLMOD's
  column-major layout. Where the compiled kernels of :mod:`deftransfer._native` build, they solve
  instead, each step of the two sweeps on a whole row of the C-ordered block: a simplicial factor
  copied once after each factorization (about twice CHOLMOD's own rate on the camel), a supernodal
  one from 18 columns (or 4 M stored entries) on CHOLMOD's own arrays, its tree of supernodes
  shared between two threads (:func:`_super_solve`). The fastest factorization and
  back-substitution measured here.
* ``"cholespy"``: CHOLMOD through cholespy's own interface (simplicial, from scratch on every
  factorization); the default when no CHOLMOD can be reached for ``"cholmod"``.
* ``"igl"``: libigl's ``min_quad_with_fixed`` (Eigen's simplicial Cholesky), precomputed once and
  solved for all right-hand sides at once; libigl is a dependency, so it is always available.
* ``"scipy"``: SuperLU with a symmetric ordering; always available, slowest.

Which one ran is recorded in :attr:`CholeskyFactor.backend`; maintainers/design.md has the
measurements (scripts/benchmarks/bench_solve.py; the roofline in maintainers/benchmarks.md). A matrix that is not positive definite
raises :class:`NotPositiveDefiniteError`, whatever the backend.
"""

from __future__ import annotations

import contextlib
import ctypes
import heapq
import os
import threading
import weakref

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from . import _kernels, _native
from .errors import InputError, NotPositiveDefiniteError, missing_extra

__all__ = [
    "BACKENDS",
    "CholeskyFactor",
    "NotPositiveDefiniteError",
    "available_backends",
    "check_backend",
    "default_backend",
]

try:  # pragma: no cover - which branch runs depends on the machine
    from cholespy import CholeskySolverD, MatrixType

    _HAVE_CHOLESPY = True
except ImportError:  # pragma: no cover
    _HAVE_CHOLESPY = False

#: cholespy solves many right-hand sides fastest in blocks of about this many columns (measured).
_CHOLESPY_BLOCK = 16

# CHOLMOD's C structures, version 3 (the layout of cholmod.h of SuiteSparse 5), read and written
# through ctypes. :func:`_load_cholmod` checks the version and the defaults at these offsets.
_CHOLMOD_MAJOR = 3
_COMMON_BYTES = 1 << 16  # more than sizeof(cholmod_common) (about 2.6 kB), zeroed
_OFF_SUPERNODAL = 48  # int Common->supernodal
_OFF_FINAL_LL = 60  # int Common->final_ll (a simplicial factor as LLᵀ: a pivot <= 0 stops it)
_OFF_PRINT = 144  # int Common->print
_OFF_MINOR = 8  # size_t L->minor (= n unless the factorization stopped at a non-positive pivot)
_OFF_COLCOUNT, _OFF_NSUPER, _OFF_XSIZE = 24, 104, 120  # int *L->ColCount, size_t L->nsuper, L->xsize
_OFF_NZMAX, _OFF_IS_SUPER = 40, 184  # size_t L->nzmax (simplicial entries), int L->is_super
_OFF_PERM, _OFF_P, _OFF_I, _OFF_X, _OFF_NZ, _OFF_IS_LL = 16, 48, 56, 64, 80, 180  # simplicial arrays, is_ll
_OFF_SUPER, _OFF_PI, _OFF_PX, _OFF_S = 144, 152, 160, 168  # int *L->super, *L->pi, *L->px, *L->s
_CHOLMOD_AUTO, _CHOLMOD_INT, _CHOLMOD_REAL, _CHOLMOD_DOUBLE, _CHOLMOD_A = 1, 0, 1, 0, 0
#: Rows per block of the transpositions into and out of CHOLMOD's column-major layout.
_TRANSPOSE_ROWS = 512
#: A solve is split in two halves, solved at once on two threads, from this many columns per half
#: and this many entries (n·k) in all (maintainers/design.md has the measurements).
_SPLIT_MIN_COLUMNS, _SPLIT_ENTRIES = 4, 100_000
_POOL = None
#: A supernodal factor is solved by the compiled kernel from this many columns or from this many
#: stored entries of L (32 MB, more than a last-level cache), by ``cholmod_solve2`` otherwise: on
#: three columns and the horse's factor (1.9 M entries) the kernel is as fast as CHOLMOD's on a quiet
#: machine and up to 1.4× slower on a loaded one, on the 701k-face correspondence's (54 M) 0.73–0.85×;
#: from 24 columns it is as fast on a loaded machine and faster on a quiet one, from 48 1.2–2.2×
#: faster; the 701k-face transfer's chunks are 7 poses, 21 columns (maintainers/design.md).
#: That is against cvxopt's CHOLMOD, on OpenBLAS; cholespy's CHOLMOD runs on the reference BLAS, so
#: with it the kernel solves every block (the horse's correspondence solves took 1.7–2.4× as long
#: with ``cholmod_solve2`` there as with cvxopt's).
_SUPER_MIN_COLUMNS, _SUPER_MIN_STORED = 18, 4_000_000
#: The compiled factorization (:func:`_super_factor`) splits the update of a top supernode with more
#: rows than this below its diagonal block into two column ranges, computed at once on two threads.
_FACTOR_SPLIT_ROWS = 64


class _Sparse(ctypes.Structure):
    """``cholmod_sparse``: a CSC matrix whose arrays are numpy's."""

    _fields_ = [
        ("nrow", ctypes.c_size_t),
        ("ncol", ctypes.c_size_t),
        ("nzmax", ctypes.c_size_t),
        ("p", ctypes.c_void_p),
        ("i", ctypes.c_void_p),
        ("nz", ctypes.c_void_p),
        ("x", ctypes.c_void_p),
        ("z", ctypes.c_void_p),
        ("stype", ctypes.c_int),
        ("itype", ctypes.c_int),
        ("xtype", ctypes.c_int),
        ("dtype", ctypes.c_int),
        ("sorted", ctypes.c_int),
        ("packed", ctypes.c_int),
    ]


class _Dense(ctypes.Structure):
    """``cholmod_dense``: a column-major (nrow, ncol) block with leading dimension d."""

    _fields_ = [
        ("nrow", ctypes.c_size_t),
        ("ncol", ctypes.c_size_t),
        ("nzmax", ctypes.c_size_t),
        ("d", ctypes.c_size_t),
        ("x", ctypes.c_void_p),
        ("z", ctypes.c_void_p),
        ("xtype", ctypes.c_int),
        ("dtype", ctypes.c_int),
    ]


def _factor_array(L: int, off: int, count: int, dtype) -> np.ndarray:
    """The ``count`` entries (int32 or float64) of the array that the pointer at ``L + off`` of a
    ``cholmod_factor`` points to, as a numpy view of CHOLMOD's memory (valid while the factor is)."""
    ctype = ctypes.c_int if np.dtype(dtype) == np.int32 else ctypes.c_double
    addr = ctypes.c_void_p.from_address(L + off).value
    return np.frombuffer((ctype * count).from_address(addr), dtype)


#: Where CHOLMOD is reached, in order: the module of cvxopt that links it (cvxopt's wheel ships
#: CHOLMOD 3.0.6 with its BLAS), then cholespy's extension module, which links CHOLMOD 3 statically and
#: exports its functions (cholespy is a dependency; this is not part of its documented interface).
_CHOLMOD_MODULES = (("cvxopt", "cvxopt.cholmod"), ("cholespy", "cholespy._cholespy_core"))
#: Which of :data:`_CHOLMOD_MODULES` the ``"cholmod"`` backend's CHOLMOD came from (None: none).
CHOLMOD_SOURCE: str | None = None


def _load_cholmod() -> tuple:
    """``(library, source)``: CHOLMOD from the first module of :data:`_CHOLMOD_MODULES` that imports
    and passes :func:`_check_cholmod`, its symbols looked up in that module's own file and its
    dependencies (whatever CHOLMOD's file is called or wherever a wheel or the system keeps it).
    Raises ImportError when none does."""
    import importlib

    why = []
    for source, name in _CHOLMOD_MODULES:
        try:
            module = importlib.import_module(name)
            lib = ctypes.CDLL(module.__file__)
            _check_cholmod(lib)
        except (ImportError, OSError, AttributeError) as exc:
            why.append(f"{source}: {exc}")
            continue
        return lib, source
    raise ImportError("no CHOLMOD this module can use (" + "; ".join(why) + ")")


def _check_cholmod(lib) -> None:
    """Check that ``lib`` is a CHOLMOD whose structures this module lays out (version 3 where it
    says, its defaults at their offsets, and a 2 × 2 factorization read back through the factor's
    offsets), and declare its functions. Raises ImportError (AttributeError if it lacks one)."""
    vp, dp = ctypes.c_void_p, ctypes.POINTER(ctypes.c_void_p)
    lib.cholmod_analyze.restype = vp
    lib.cholmod_analyze.argtypes = [vp, vp]
    lib.cholmod_factorize.argtypes = [vp, vp, vp]
    lib.cholmod_solve2.argtypes = [ctypes.c_int, vp, vp, vp, dp, vp, dp, dp, vp]
    lib.cholmod_free_factor.argtypes = [dp, vp]
    lib.cholmod_change_factor.argtypes = [ctypes.c_int] * 5 + [vp, vp]
    lib.cholmod_free_dense.argtypes = [dp, vp]
    lib.cholmod_start.argtypes = lib.cholmod_finish.argtypes = [vp]
    version = (ctypes.c_int * 3)(_CHOLMOD_MAJOR, -1, -1)
    if hasattr(lib, "cholmod_version"):  # not in every build
        lib.cholmod_version(version)
    common = ctypes.create_string_buffer(_COMMON_BYTES)
    lib.cholmod_start(common)
    try:
        head = np.frombuffer(common, np.float64, 6)  # dbound, grow0, grow1, grow2, maxrank, switch
        ints = tuple(
            int(np.frombuffer(common, np.int32, 1, o)[0])
            for o in (_OFF_SUPERNODAL, _OFF_PRINT, _OFF_FINAL_LL)
        )
        if version[0] != _CHOLMOD_MAJOR or not (
            head[1] == head[2] == 1.2 and head[5] == 40.0 and ints == (1, 3, 0)
        ):
            raise ImportError(f"CHOLMOD {tuple(version)} does not have the layout this module expects")
        ctypes.c_int.from_buffer(common, _OFF_FINAL_LL).value = 1
        ctypes.c_int.from_buffer(common, _OFF_PRINT).value = 0
        p, i, x = np.array([0, 1, 2], np.int32), np.array([0, 1], np.int32), np.array([4.0, 9.0])
        A = _Sparse(2, 2, 2, p.ctypes.data, i.ctypes.data, None, x.ctypes.data, None, -1, 0, 1, 0, 1, 1)
        L = ctypes.c_void_p(lib.cholmod_analyze(ctypes.byref(A), common))
        try:
            ok = bool(L) and lib.cholmod_factorize(ctypes.byref(A), L, common)
            fields = (
                (
                    ctypes.c_size_t.from_address(L.value).value,  # L->n
                    ctypes.c_size_t.from_address(L.value + _OFF_MINOR).value,
                    ctypes.c_int.from_address(L.value + _OFF_IS_SUPER).value,
                    ctypes.c_int.from_address(L.value + _OFF_IS_LL).value,
                )
                if ok
                else ()
            )
            if fields != (2, 2, 0, 1) or _factor_array(L.value, _OFF_X, 2, np.float64).tolist() != [2.0, 3.0]:
                raise ImportError("CHOLMOD's factor does not have the layout this module expects")
        finally:
            lib.cholmod_free_factor(ctypes.byref(L), common)
    finally:
        lib.cholmod_finish(common)


try:  # pragma: no cover - which branch runs depends on the machine
    _CHOLMOD, CHOLMOD_SOURCE = _load_cholmod()
except ImportError:  # pragma: no cover
    _CHOLMOD = None

_BLAS = None
#: Whose BLAS :func:`_blas_table` found: ``"cvxopt"``, ``"scipy"`` or None (not looked up, or none).
BLAS_SOURCE: str | None = None


def _blas_table():
    """The addresses of ``dgemm``, ``dsyrk``, ``dtrsm`` and ``dpotrf`` (Fortran calling convention) for
    the compiled factorization's large dense steps, or None (the kernel's own loops then run every
    step): with the CHOLMOD of cvxopt, the BLAS that cvxopt links, found through its ``cvxopt.base``
    module (in cvxopt's wheel an OpenBLAS built single-threaded, so that each of
    :func:`_super_factor`'s two threads has a core, which hands out its work buffers under a mutex,
    so that two threads may call it at once; cvxopt's ATLAS ran these steps slower than the kernel's
    loops, maintainers/design.md); otherwise scipy's, from the function pointers that
    ``scipy.linalg.cython_blas`` and ``cython_lapack`` publish. Which one: :data:`BLAS_SOURCE`."""
    global _BLAS, BLAS_SOURCE
    if _BLAS is None:
        _BLAS = False
        names = ("dgemm", "dsyrk", "dtrsm", "dpotrf")
        try:
            if CHOLMOD_SOURCE != "cvxopt":
                raise ImportError("not cvxopt's CHOLMOD")
            import cvxopt.base  # the module that links cvxopt's BLAS and LAPACK

            lib = ctypes.CDLL(cvxopt.base.__file__)
            _BLAS = (ctypes.c_void_p * 4)(
                *[ctypes.cast(getattr(lib, f + "_"), ctypes.c_void_p).value for f in names]
            )
            BLAS_SOURCE = "cvxopt"
        except (ImportError, OSError, AttributeError):
            try:
                from scipy.linalg import cython_blas, cython_lapack

                capi = {**cython_blas.__pyx_capi__, **cython_lapack.__pyx_capi__}
                _BLAS = (ctypes.c_void_p * 4)(*[_capsule_address(capi[f]) for f in names])
                BLAS_SOURCE = "scipy"
            except (ImportError, KeyError, ValueError):  # pragma: no cover - scipy publishes them
                pass
    return _BLAS or None


_BLAS_CONTROLLER = None


def _one_blas_thread():
    """A context in which the BLAS libraries loaded run each call on the calling thread only
    (threadpoolctl; its controller made once): scipy's OpenBLAS, called from the factorization's two
    threads at once with its own threads as well, ran the 175k-face transfer's factorization 20–30×
    slower than on one (2.9–4.6 s against 0.13–0.17 s)."""
    global _BLAS_CONTROLLER
    if _BLAS_CONTROLLER is None:
        from threadpoolctl import ThreadpoolController

        _BLAS_CONTROLLER = ThreadpoolController()
    return _BLAS_CONTROLLER.limit(limits=1, user_api="blas")


def _capsule_address(capsule) -> int:
    """The pointer a PyCapsule holds."""
    api = ctypes.pythonapi
    api.PyCapsule_GetName.restype, api.PyCapsule_GetName.argtypes = ctypes.c_char_p, [ctypes.py_object]
    api.PyCapsule_GetPointer.restype = ctypes.c_void_p
    api.PyCapsule_GetPointer.argtypes = [ctypes.py_object, ctypes.c_char_p]
    address = api.PyCapsule_GetPointer(capsule, api.PyCapsule_GetName(capsule))
    if not address:  # pragma: no cover
        raise ValueError("an empty capsule")
    return address


#: Backends this module knows.
BACKENDS = ("cholespy", "cholmod", "igl", "scipy")
_AVAILABLE = {"cholespy": _HAVE_CHOLESPY, "cholmod": _CHOLMOD is not None, "igl": True, "scipy": True}


def available_backends() -> tuple:
    """The backends that can be imported here, in :data:`BACKENDS` order."""
    return tuple(b for b in BACKENDS if _AVAILABLE[b])


def check_backend(backend: str | None) -> str:
    """The backend to use for ``backend`` (None: :func:`default_backend`), or :class:`InputError`
    if it is unknown or cannot be imported here."""
    if backend is None:
        return default_backend()
    if backend not in BACKENDS:
        raise InputError(f"backend should be one of {BACKENDS}, got {backend!r}")
    if not _AVAILABLE[backend]:
        if backend == "cholmod":
            exc = missing_extra("cvxopt", "the cholmod backend")
            raise type(exc)(f"{exc}; available here: {', '.join(available_backends())}")
        raise InputError(
            f"backend {backend!r} is not installed here; available: {', '.join(available_backends())}"
        )
    return backend


def default_backend(prefer: tuple = ("cholmod", "cholespy", "scipy")) -> str:
    """The first importable backend of ``prefer``."""
    return next(b for b in prefer if _AVAILABLE[b])


def _canonical_csc(K: sp.spmatrix) -> sp.csc_matrix:
    """K as CSC with sorted indices and no duplicate entries (a copy only where needed)."""
    K = sp.csc_matrix(K)
    if not K.has_canonical_format:
        K = K.copy()
        K.sum_duplicates()
    return K


def _transposed(A: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
    """``A.T`` copied into ``out`` (a new C-ordered array if None), for a 2-D array, block by block of
    rows so that each block is read and written while it is in cache (bit-identical: the same values
    are copied)."""
    if out is None:
        out = np.empty((A.shape[1], A.shape[0]), dtype=A.dtype)
    for i in range(0, A.shape[0], _TRANSPOSE_ROWS):
        out[:, i : i + _TRANSPOSE_ROWS] = A[i : i + _TRANSPOSE_ROWS].T
    return out


def _tree_split(sup: np.ndarray, pi: np.ndarray, rows: np.ndarray, top: float, weight) -> tuple:
    """The supernodes of a factor shared between two threads: ``(T, G0, G1)``, int32, each in the
    order of the factor.

    The supernodes (CHOLMOD's postorder: a child before its parent, the parent of s the supernode
    of s's first row below its diagonal block) form a tree; a sweep or a factorization of one
    subtree touches only its own rows and its ancestors'. The heaviest subtree (by ``weight`` per
    supernode) is split, its root put in the top set T, until none weighs more than ``top`` of the
    whole; the subtrees left are dealt to two groups, heaviest first to the lighter group.
    """
    ns = sup.size - 1
    nc, nr = np.diff(sup).astype(np.int64), np.diff(pi).astype(np.int64)
    col_sn = np.repeat(np.arange(ns), nc)
    below = nr > nc
    parent = np.full(ns, -1, np.int64)
    parent[below] = col_sn[rows[pi[:-1][below].astype(np.int64) + nc[below]]]
    weight = np.asarray(weight).tolist()
    sub, first, par = list(weight), list(range(ns)), parent.tolist()
    children: list = [[] for _ in range(ns)]
    postorder = True
    for s_ in range(ns):  # postorder: every child is summed before its parent is read
        p = par[s_]
        if p >= 0:
            postorder &= p > s_
            sub[p] += sub[s_]
            first[p] = min(first[p], first[s_])
            children[p].append(s_)
    total = float(sum(weight)) or 1.0
    T, frontier = [], [(-sub[s_], s_) for s_ in range(ns) if par[s_] < 0]
    if not postorder:  # pragma: no cover - CHOLMOD postorders its supernodes; then all in T
        T, frontier = list(range(ns)), []
    heapq.heapify(frontier)
    while frontier and -frontier[0][0] > top * total:
        _, s_ = heapq.heappop(frontier)
        T.append(s_)
        for c in children[s_]:
            heapq.heappush(frontier, (-sub[c], c))
    group = np.full(ns, -1, np.int64)
    load = [0, 0]
    for w, s_ in sorted(frontier):  # heaviest first
        g = int(load[1] < load[0])
        load[g] -= w
        group[first[s_] : s_ + 1] = g
    i32 = np.int32
    return (
        np.sort(np.asarray(T, i32)),
        np.flatnonzero(group == 0).astype(i32),
        np.flatnonzero(group == 1).astype(i32),
    )


def _sweep_plan(sup: np.ndarray, pi: np.ndarray, rows: np.ndarray, top: float = 0.5) -> tuple:
    """How :func:`_super_solve` shares the supernodes of a factor between two threads: the
    :func:`_tree_split` by entries of L, and the rows it moves. Returns ``(T, G0, G1, trows,
    fwd_rows)``: the supernodes of each set, the rows of T's columns, and the row indices with those
    of a group's supernodes that fall in T moved to the rows ``n + g·|trows| + slot`` beyond the
    factor's (so that a group's forward sweep gathers its updates of T apart from the other
    group's)."""
    n = int(sup[-1])
    nc, nr = np.diff(sup).astype(np.int64), np.diff(pi).astype(np.int64)
    T, G0, G1 = _tree_split(sup, pi, rows, top, nc * nr - nc * (nc - 1) // 2)
    group = np.full(sup.size - 1, -1, np.int64)
    group[G0], group[G1] = 0, 1
    trows = np.concatenate([np.arange(sup[t], sup[t + 1]) for t in T]) if T.size else np.zeros(0, np.int64)
    slot = np.full(n, -1, np.int64)
    slot[trows] = np.arange(trows.size)
    g_entry = np.repeat(group, nr)
    fwd = rows.astype(np.int64)
    moved = (g_entry >= 0) & (slot[fwd] >= 0)
    fwd[moved] = n + g_entry[moved] * trows.size + slot[fwd[moved]]
    return T, G0, G1, trows, fwd.astype(np.int32)


def _both(f, a: tuple, b: tuple, at_once: bool) -> tuple:
    """``(f(*a), f(*b))``: b on a thread of :func:`_kernels.pool` while a runs here when
    ``at_once``, else one after the other (the results the same either way)."""
    if not at_once:
        return f(*a), f(*b)
    fut = _kernels.pool().submit(f, *b)
    try:
        first = f(*a)
    finally:
        second = fut.result()
    return first, second


def _super_solve(kern, views: tuple, plan: tuple, B: np.ndarray, both: bool) -> np.ndarray:
    """The solution of ``K X = B``, B (n, k), for ``P K Pᵀ = L Lᵀ`` with L supernodal (``views`` of
    :meth:`_CholmodFactor._supernodal_views`, ``plan`` its :func:`_sweep_plan`): an
    (n + 2·|trows|, k) block whose first n rows are ``X[perm]``, the solution on the factor's
    ordering (``B[perm]`` solved in place).

    Forward: each group's subtrees (:func:`_sweep_plan`), their updates of the top rows gathered
    apart, ``Y_T ← (Y_T + E_0) + E_1``; the top supernodes; back: the top, then each group. The
    groups run at once on two threads when ``both``, else one after the other: the same operations
    either way, so the same bits, and each column's whatever the block's width.
    """
    sup, pi, px, rows, x, perm = views
    n, k = B.shape
    T, G0, G1, trows, fwd = plan
    t = trows.size
    W = np.empty((n + 2 * t, k))
    np.take(B, perm, axis=0, out=W[:n])
    W[n:] = 0.0

    def sweep(order, idx, back):
        kern.super_sweep(sup, pi, px, idx, x, order, W, back)

    def groups(idx, back):
        _both(sweep, (G0, idx, back), (G1, idx, back), both and G0.size and G1.size)

    groups(fwd, False)
    W[trows] += W[n : n + t]
    W[trows] += W[n + t :]
    sweep(T, rows, False)
    sweep(T, rows, True)
    groups(rows, True)
    return W


def _factor_plan(kern, views: tuple, Ap: np.ndarray, Ai: np.ndarray) -> dict:
    """What :func:`_super_factor` needs for a supernodal factor (``views`` of
    :meth:`_CholmodFactor._supernodal_views`) of K (lower triangle ``Ap``, ``Ai``), made once per
    analysis: where K's entries go (:func:`_native._super_dest`), the supernodes shared between two
    groups of subtrees and a top set as for the solve (:func:`_tree_split`, weighed by the
    factorization's multiply-adds, ``nc²(nr − nc) + nc³/3 + nc(nr − nc)²`` per supernode, a top set
    up to 0.3 of them), the top blocks' places in the groups' update buffers, the split point of
    each top update (the column that halves its lower triangle), and the work arrays of two threads.
    Raises ValueError if K's entries do not fit the structure."""
    sup, pi, px, rows, _, perm = views
    n = sup[-1]
    iperm = np.empty(n, np.int32)
    iperm[perm] = np.arange(n, dtype=np.int32)
    aptr, src, dest = kern.super_dest(sup, pi, px, rows, iperm, Ap, Ai)
    nc, nr = np.diff(sup).astype(np.float64), np.diff(pi).astype(np.float64)
    m = nr - nc
    T, G0, G1 = _tree_split(sup, pi, rows, 0.3, nc * nc * m + nc**3 / 3 + nc * m * m)
    tslot = np.full(sup.size - 1, -1, np.int64)
    sizes = (nc[T] * nr[T]).astype(np.int64)
    tslot[T] = np.cumsum(sizes) - sizes
    mmax = int(m.max()) if m.size else 0
    return {
        "aptr": aptr, "src": src, "dest": dest, "T": T, "G0": G0, "G1": G1, "tslot": tslot, "m_max": mmax,
        "cut": {int(t): int(m[t] * (1 - 0.5**0.5)) for t in T if m[t] > _FACTOR_SPLIT_ROWS},
        # the work arrays of the two threads, kept (faulted in once): update buffers, W, rel
        "U": [np.zeros(int(sizes.sum())) for _ in range(2)],
        "W": [np.empty(max(1, mmax * mmax)) for _ in range(2)],
        "rel": [np.empty(max(1, mmax), np.int32) for _ in range(2)],
    }  # fmt: skip


def _super_factor(kern, views: tuple, plan: dict, ax: np.ndarray, both: bool) -> int:
    """The numeric factorization ``P K Pᵀ = L Lᵀ`` into CHOLMOD's supernodal L (``views``; its
    symbolic analysis), K's lower values ``ax``, by the compiled kernels on a :func:`_factor_plan`.

    Each supernode's block is assembled from K, minus the updates ``L2 L2ᵀ`` of its descendants
    (right-looking), then factored: ``L11 L11ᵀ = A11``, ``L2 = A21 L11⁻ᵀ``. The two groups of
    subtrees each update their own blocks and gather their updates of the top set apart (``U_0``,
    ``U_1``); the top blocks are then ``(K + U_0) + U_1``, factored in order, the update of each
    large one in two column ranges. With ``both`` the groups, and the two ranges, run at once on two
    threads, else one after the other: the same operations either way, so the same bits. Returns 0,
    1 + the column of a pivot that is not positive, or −1 (the structure is not this K's).
    """
    fac = views[:5]
    blas = _blas_table()
    with _one_blas_thread() if BLAS_SOURCE == "scipy" else contextlib.nullcontext():
        return _super_factor_groups(kern, fac, plan, ax, both, blas)


def _super_factor_groups(kern, fac: tuple, plan: dict, ax: np.ndarray, both: bool, blas) -> int:
    """:func:`_super_factor`'s work, with the BLAS table ``blas`` (or None)."""
    m, tslot, T, U, W, rel = (plan[key] for key in ("m_max", "tslot", "T", "U", "W", "rel"))
    for u in U:
        u.fill(0.0)
    assembly = (plan["aptr"], plan["src"], plan["dest"], ax, tslot)

    def group(g):
        order = plan["G0" if g == 0 else "G1"]
        return kern.super_factor(fac, order, *assembly, U[g], W[g], rel[g], blas)

    for err in _both(group, (0,), (1,), both):
        if err:
            return err
    kern.super_assemble(fac, T, *assembly, U[0], U[1])
    for t in T.tolist():
        err = kern.super_panel(fac, t, blas)
        if err:
            return err
        c = plan["cut"].get(t)
        if c is None:
            errs = (kern.super_update(fac, t, 0, m, W[0], rel[0], blas),)
        else:
            errs = _both(
                kern.super_update,
                (fac, t, 0, c, W[0], rel[0], blas),
                (fac, t, c, m, W[1], rel[1], blas),
                both,
            )
        if any(errs):
            return -1
    return 0


def _solve_pool():
    """The thread that solves the second half of the columns of a split solve (started on first use)."""
    global _POOL
    if _POOL is None:
        from concurrent.futures import ThreadPoolExecutor

        _POOL = ThreadPoolExecutor(max_workers=1, thread_name_prefix="deftransfer-solve")
    return _POOL


def _new_slot() -> dict:
    """A ``cholmod_common`` with this module's settings and a solve's workspace (X, Y, E), with the
    lock that gives one solve at a time the use of them."""
    common = ctypes.create_string_buffer(_COMMON_BYTES)
    _CHOLMOD.cholmod_start(common)
    ctypes.c_int.from_buffer(common, _OFF_SUPERNODAL).value = _CHOLMOD_AUTO
    ctypes.c_int.from_buffer(common, _OFF_FINAL_LL).value = 1
    ctypes.c_int.from_buffer(common, _OFF_PRINT).value = 0  # errors are raised, not printed
    slot = {k: ctypes.c_void_p() for k in ("X", "Y", "E")}
    slot.update(common=common, lock=threading.Lock())
    return slot


def _free_cholmod(L, slots: list) -> None:
    """Free a factor's CHOLMOD objects and its workspaces (the finalizer of :class:`_CholmodFactor`)."""
    lib = _CHOLMOD
    lib.cholmod_free_factor(ctypes.byref(L), slots[0]["common"])
    for slot in slots:
        for key in ("X", "Y", "E"):
            lib.cholmod_free_dense(ctypes.byref(slot[key]), slot["common"])
        lib.cholmod_finish(slot["common"])


class _CholmodFactor:
    """A CHOLMOD factor ``P K Pᵀ = L Lᵀ`` (simplicial or supernodal) held through ctypes.

    CHOLMOD's symbolic analysis picks the kind (``Common->supernodal = CHOLMOD_AUTO``: supernodal
    when the flops per nonzero of L reach ``supernodal_switch``, 40), and it is redone only when
    the pattern of K changes. A supernodal factor's numeric factorization is the compiled kernels'
    (:func:`_super_factor`, on two threads) where they are, else ``cholmod_factorize``'s.
    :meth:`solve` hands the right-hand sides to the compiled kernels where they are, else to
    ``cholmod_solve2`` (a supernodal factor: one pass over each supernode
    with dense kernels on the whole block of columns; a simplicial one: four columns at a time). A
    large block is split into two halves solved at once, one on the calling thread and one on the
    module's solve thread, each with its own ``cholmod_common`` and workspace (the factor is only
    read); each workspace is reused from one call to the next.
    """

    def __init__(self):
        self._slots = [_new_slot() for _ in range(2 if (os.cpu_count() or 1) > 1 else 1)]
        self._common = self._slots[0]["common"]
        self._L = ctypes.c_void_p()
        self._finalizer = weakref.finalize(self, _free_cholmod, self._L, self._slots)
        self._pattern = None
        self._simplicial = None
        self._supernodal = None
        self._plan = None
        self._fplan = None
        if len(self._slots) > 1:
            _solve_pool().submit(int)  # the solve thread starts now, not in the first solve

    def factor(self, K: sp.csc_matrix) -> None:
        """Factor K (canonical CSC, SPD); raise NotPositiveDefiniteError otherwise. Waits for the
        solves in flight (each holds its workspace's lock)."""
        with contextlib.ExitStack() as held:
            for slot in self._slots:
                held.enter_context(slot["lock"])
            self._factor(K)

    def _factor(self, K: sp.csc_matrix) -> None:
        n = K.shape[0]
        cols = np.repeat(np.arange(n, dtype=np.int32), np.diff(K.indptr))
        low = K.indices >= cols
        same = self._pattern is not None and (
            np.array_equal(K.indptr, self._pattern[0]) and np.array_equal(K.indices, self._pattern[1])
        )
        if same:
            self._x[:] = K.data[self._low]
        else:
            self._pattern = (K.indptr.copy(), K.indices.copy())
            self._plan = self._fplan = None
            self._low = low
            self._p = np.r_[0, np.cumsum(np.bincount(cols[low], minlength=n))].astype(np.int32)
            self._i = np.ascontiguousarray(K.indices[low], dtype=np.int32)
            self._x = np.ascontiguousarray(K.data[low], dtype=np.float64)
            self._A = _Sparse(
                n, n, self._x.size, self._p.ctypes.data, self._i.ctypes.data, None, self._x.ctypes.data,
                None, -1, _CHOLMOD_INT, _CHOLMOD_REAL, _CHOLMOD_DOUBLE, 1, 1,
            )  # fmt: skip
            _CHOLMOD.cholmod_free_factor(ctypes.byref(self._L), self._common)
            self._L.value = _CHOLMOD.cholmod_analyze(ctypes.byref(self._A), self._common)
            if not self._L:
                self._pattern = None
                raise MemoryError("CHOLMOD's symbolic analysis failed (out of memory)")
        self.n = n
        self._simplicial = self._supernodal = None
        ok = self._compiled_factor() or _CHOLMOD.cholmod_factorize(
            ctypes.byref(self._A), self._L, self._common
        )
        minor = ctypes.c_size_t.from_address(self._L.value + _OFF_MINOR).value
        if minor < n:
            raise NotPositiveDefiniteError(f"system matrix is not positive definite (column {minor})")
        if not ok:
            raise MemoryError("CHOLMOD's numeric factorization failed (out of memory)")
        self._simplicial = self._simplicial_copy()
        self._supernodal = self._supernodal_views()

    def _compiled_factor(self) -> bool:
        """Factor a supernodal analysis by the compiled kernels (:func:`_super_factor`) where they
        are; False where ``cholmod_factorize`` is to factor instead (a simplicial analysis, no
        kernels, or a structure the kernels do not fit: it then overwrites whatever was written).
        L's values are allocated by ``cholmod_change_factor`` on the first factorization of an
        analysis; a pivot that is not positive is left in ``L->minor`` as ``cholmod_factorize``
        leaves it."""
        L = self._L.value
        kern = _native.kernels() if self._fplan is not False else None
        if kern is None or not ctypes.c_int.from_address(L + _OFF_IS_SUPER).value:
            return False
        if not ctypes.c_void_p.from_address(L + _OFF_X).value:
            if not _CHOLMOD.cholmod_change_factor(_CHOLMOD_REAL, 1, 1, 1, 1, self._L, self._common):
                raise MemoryError("CHOLMOD could not allocate the factor (out of memory)")
        views = self._supernodal_views()
        if self._fplan is None:
            try:
                self._fplan = _factor_plan(kern, views, self._p, self._i)
            except ValueError:  # pragma: no cover - CHOLMOD's structures always fit
                self._fplan = False
                return False
        err = _super_factor(kern, views, self._fplan, self._x, _kernels.usable_cpus() > 1)
        if err < 0:  # pragma: no cover - as above
            self._fplan = False
            return False
        ctypes.c_size_t.from_address(L + _OFF_MINOR).value = err - 1 if err else self.n
        return True

    def _simplicial_copy(self):
        """``(Lp, Li, Lx, perm)`` of a simplicial LLᵀ factor for the compiled solve: L packed as CSC
        (int32, float64) and the ordering, copied into numpy arrays (so that a solve in flight keeps
        them through a refactor); None for a supernodal factor or without the compiled kernels."""
        L = self._L.value
        if ctypes.c_int.from_address(L + _OFF_IS_SUPER).value or not _native.enabled():
            return None
        if not ctypes.c_int.from_address(L + _OFF_IS_LL).value:  # pragma: no cover - final_ll is set
            return None
        n, nzmax = self.n, ctypes.c_size_t.from_address(L + _OFF_NZMAX).value
        p, nz = _factor_array(L, _OFF_P, n + 1, np.int32), _factor_array(L, _OFF_NZ, n, np.int32)
        Li, Lx = _factor_array(L, _OFF_I, nzmax, np.int32), _factor_array(L, _OFF_X, nzmax, np.float64)
        Lp = np.zeros(n + 1, np.int32)
        np.cumsum(nz, out=Lp[1:])
        if np.array_equal(p[:n], Lp[:n]):  # packed already (columns in order, no gaps)
            Li, Lx = Li[: Lp[n]].copy(), Lx[: Lp[n]].copy()
        else:
            take = np.repeat(p[:n].astype(np.int64) - Lp[:n], nz) + np.arange(Lp[n])
            Li, Lx = Li[take], Lx[take]
        return Lp, Li, Lx, _factor_array(L, _OFF_PERM, n, np.int32).copy()

    def _supernodal_views(self):
        """``(super, pi, px, s, x, perm)`` of a supernodal factor for the compiled solve: CHOLMOD's
        own arrays (int32, x float64), not copied, so read only while a workspace's lock is held (a
        refactor waits for those); None for a simplicial factor or without the compiled kernels."""
        L = self._L.value
        if not ctypes.c_int.from_address(L + _OFF_IS_SUPER).value or not _native.enabled():
            return None
        ns = ctypes.c_size_t.from_address(L + _OFF_NSUPER).value
        sup, pi, px = (_factor_array(L, off, ns + 1, np.int32) for off in (_OFF_SUPER, _OFF_PI, _OFF_PX))
        rows, x = (
            _factor_array(L, _OFF_S, int(pi[ns]), np.int32),
            _factor_array(L, _OFF_X, int(px[ns]), np.float64),
        )
        return sup, pi, px, rows, x, _factor_array(L, _OFF_PERM, self.n, np.int32)

    def _sweep_plan(self):
        """The :func:`_sweep_plan` of the supernodal factor, made on first use and kept until the
        pattern changes (called with a workspace's lock held)."""
        if self._plan is None:
            sup, pi, _, rows = self._supernodal[:4]
            self._plan = _sweep_plan(sup, pi, rows)
        return self._plan

    def structure(self) -> dict:
        """``nnz_L`` (entries of L: the column counts of the analysis), ``supernodal`` (the kind of
        factor), ``n_supernodes`` (0 for a simplicial factor) and ``stored`` (entries held: the
        supernodes' dense blocks with their explicit zeros, or the simplicial columns)."""
        L = self._L.value
        counts = _factor_array(L, _OFF_COLCOUNT, self.n, np.int32)
        supernodal = bool(ctypes.c_int.from_address(L + _OFF_IS_SUPER).value)
        n_super = ctypes.c_size_t.from_address(L + _OFF_NSUPER).value if supernodal else 0
        stored = ctypes.c_size_t.from_address(L + (_OFF_XSIZE if supernodal else _OFF_NZMAX)).value
        return {
            "nnz_L": int(counts.sum()),
            "supernodal": supernodal,
            "n_supernodes": int(n_super),
            "stored": int(stored),
        }

    def spans(self, k: int) -> list:
        """The column ranges a solve of k columns is split into: two (the first a multiple of four
        columns, of eight for the compiled solve) for a simplicial factor when there are two workspaces and at least
        ``_SPLIT_ENTRIES`` entries, else one. A supernodal factor is not split: each half would
        stream the whole factor, and its dense kernels gain from more columns."""
        small = k < 2 * _SPLIT_MIN_COLUMNS or self.n * k < _SPLIT_ENTRIES
        if len(self._slots) < 2 or small or ctypes.c_int.from_address(self._L.value + _OFF_IS_SUPER).value:
            return [(0, k)]
        h = 8 * ((k + 15) // 16) if self._simplicial is not None else 4 * ((k + 7) // 8)
        return [(0, h), (h, k)]

    def solve(self, B: np.ndarray, split: bool = True) -> np.ndarray:
        """X with K X = B, B (n, k) float64; the columns in one or two blocks (:meth:`spans`; one
        block if not ``split``). The compiled kernels (:func:`_native.kernels`) solve the factor
        where they are available, on B's rows as they are (a simplicial factor: ``solve``; a
        supernodal one: ``super_sweep``, from ``_SUPER_MIN_COLUMNS`` columns or
        ``_SUPER_MIN_STORED`` stored entries), else CHOLMOD does; a column's solution does not
        depend on the other columns of the block but with CHOLMOD's supernodal solve (its dense
        kernels block the columns)."""
        n, k = B.shape
        X = np.empty((n, k))
        spans = (self.spans(k) if split else [(0, k)]) if k else []
        simp, sup = self._simplicial, self._supernodal
        narrow = k < _SUPER_MIN_COLUMNS and sup is not None and sup[2][-1] < _SUPER_MIN_STORED
        if narrow and CHOLMOD_SOURCE == "cvxopt":
            sup = None  # a narrow block on a factor that stays in cache: CHOLMOD's solve
        kern = _native.kernels() if simp is not None or sup is not None else None
        if kern is not None and simp is not None:
            Lp, Li, Lx, perm = simp

            def block(i, a, b):  # the permutation as two numpy copies, the solve in place between them
                Y = B[perm, a:b]
                kern.solve(Lp, Li, Lx, Y)
                X[perm, a:b] = Y

        elif kern is not None:
            both = split and _kernels.usable_cpus() > 1

            def block(i, a, b):  # the same on CHOLMOD's supernodes, read under the i-th lock
                with self._slots[i]["lock"]:
                    views = self._supernodal  # the current factor's (a refactor may have run)
                    if views is not None:
                        X[views[5], a:b] = _super_solve(kern, views, self._sweep_plan(), B[:, a:b], both)[:n]
                        return
                self._solve_block(self._slots[i], B, X, a, b)

        else:

            def block(i, a, b):  # CHOLMOD's solve with the i-th workspace
                self._solve_block(self._slots[i], B, X, a, b)

        if len(spans) == 2:
            fut = _solve_pool().submit(block, 1, *spans[1])
            try:
                block(0, *spans[0])
            finally:
                fut.result()
        elif spans:
            block(0, 0, k)
        return X

    def _solve_block(self, slot: dict, B: np.ndarray, X: np.ndarray, a: int, b: int) -> None:
        """``X[:, a:b]`` solved for ``B[:, a:b]`` with the workspace of ``slot``, in one pass."""
        n, k = self.n, b - a
        Bt = _transposed(B[:, a:b])  # (k, n) C order = (n, k) column-major, as CHOLMOD wants it
        D = _Dense(n, k, n * k, n, Bt.ctypes.data, None, _CHOLMOD_REAL, _CHOLMOD_DOUBLE)
        with slot["lock"]:  # ctypes releases the GIL during the call
            ok = _CHOLMOD.cholmod_solve2(
                _CHOLMOD_A, self._L, ctypes.byref(D), None, ctypes.byref(slot["X"]), None,
                ctypes.byref(slot["Y"]), ctypes.byref(slot["E"]), slot["common"],
            )  # fmt: skip
            if not ok:
                raise MemoryError("CHOLMOD's solve failed (out of memory)")
            Xd = _Dense.from_address(slot["X"].value)
            Xt = np.ctypeslib.as_array((ctypes.c_double * (n * k)).from_address(Xd.x)).reshape(k, n)
            _transposed(Xt, X[:, a:b])  # copied out: the workspace changes with the next solve


class CholeskyFactor:
    """Factor a sparse SPD matrix ``K`` once; solve ``K X = B`` for any number of right-hand sides.

    Parameters
    ----------
    K : (n, n) scipy.sparse matrix
        Symmetric positive definite. Only its lower triangle is read by the cholmod and cholespy
        backends.
    backend : {"cholespy", "cholmod", "igl", "scipy"}, optional
        Default: :func:`default_backend`.

    Attributes
    ----------
    backend : str
        The backend that holds the factor.
    n : int
        Size of the system.

    Raises
    ------
    InputError
        If the backend is unknown or not installed (:func:`check_backend`).
    NotPositiveDefiniteError
        If the factorization finds the matrix is not positive definite.

    Examples
    --------
    >>> import scipy.sparse as sp, numpy as np
    >>> f = CholeskyFactor(sp.diags([2.0, 4.0]).tocsc())
    >>> f.solve(np.array([[2.0], [4.0]])).ravel()
    array([1., 1.])
    """

    def __init__(self, K: sp.spmatrix, backend: str | None = None):
        backend = check_backend(backend)
        K = _canonical_csc(K)
        self.n = K.shape[0]
        self.backend = backend
        self._cholmod = _CholmodFactor() if backend == "cholmod" else None
        self._factor(K)

    def _factor(self, K: sp.csc_matrix):
        backend = self.backend
        if backend == "cholmod":
            self._cholmod.factor(K)
        elif backend == "cholespy":
            L = sp.tril(K).tocoo()
            try:
                self._solver = CholeskySolverD(
                    self.n,
                    np.ascontiguousarray(L.row, dtype=np.int32),
                    np.ascontiguousarray(L.col, dtype=np.int32),
                    np.ascontiguousarray(L.data, dtype=np.float64),
                    MatrixType.COO,
                )
            except ValueError as exc:
                raise NotPositiveDefiniteError(f"system matrix is not positive definite ({exc})") from None
        elif backend == "igl":
            import igl

            # min_quad_with_fixed minimises ½ zᵀ K z + zᵀ B, i.e. solves K z = −B; nothing is fixed.
            self._mqwf = igl.min_quad_with_fixed_data()
            try:
                igl.min_quad_with_fixed_precompute(
                    K, np.zeros(0, np.int64), sp.csc_matrix((0, self.n)), True, self._mqwf
                )
            except RuntimeError:
                raise NotPositiveDefiniteError(
                    "system matrix is not positive definite (libigl's Cholesky factorization failed)"
                ) from None
        else:
            # SuperLU with a symmetric fill-reducing ordering; it does not test definiteness, so check
            # the pivots: an SPD matrix factored without pivoting has a positive diagonal in U.
            try:
                self._lu = spla.splu(
                    K, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0, options={"SymmetricMode": True}
                )
            except RuntimeError as exc:
                raise NotPositiveDefiniteError(f"system matrix is singular ({exc})") from None
            d = self._lu.U.diagonal()
            if not np.all(d > 0) or not np.all(np.isfinite(d)):
                raise NotPositiveDefiniteError("system matrix is not positive definite (non-positive pivot)")

    def structure(self) -> dict:
        """The factor's shape, read from CHOLMOD (the ``"cholmod"`` backend only).

        Returns
        -------
        dict
            ``nnz_L`` (entries of L: the column counts of the analysis), ``supernodal`` (the kind
            of factor), ``n_supernodes`` (0 for a simplicial factor) and ``stored`` (entries held:
            the supernodes' dense blocks with their explicit zeros, or the simplicial columns).

        Raises
        ------
        InputError
            If the factor is not CHOLMOD's (the other backends do not expose their factors).
        """
        if self._cholmod is None:
            raise InputError(
                f"the factor's structure is read from CHOLMOD, not from backend {self.backend!r}"
            )
        return self._cholmod.structure()

    def refactor(self, K: sp.spmatrix) -> None:
        """Factor a new matrix with the same sparsity pattern, reusing the symbolic analysis where the
        backend has one (``"cholmod"``); other backends factor from scratch."""
        K = _canonical_csc(K)
        if K.shape != (self.n, self.n):
            raise ValueError(f"matrix should be {self.n}×{self.n}, got {K.shape}")
        self._factor(K)

    def ordering(self) -> np.ndarray | None:
        """The factor's row ordering P (``P K Pᵀ = L Lᵀ``, row j of P K Pᵀ is row ``P[j]`` of K) when
        :meth:`solve_ordered` can solve on it (a simplicial ``"cholmod"`` factor and the compiled
        kernels), else None."""
        simp = self._cholmod._simplicial if self._cholmod is not None else None
        if simp is None or _native.kernels() is None:
            return None
        return simp[3]

    def solve_ordered(self, Y: np.ndarray) -> np.ndarray:
        """Solve ``(P K Pᵀ) Z = Y`` in place and return Y, for Y (n, k) C-ordered float64 whose rows
        are in the order of :meth:`ordering` (``Y = B[P]`` gives ``Z = X[P]``): the compiled
        back-substitution without the two permutation copies of :meth:`solve`."""
        simp = self._cholmod._simplicial if self._cholmod is not None else None
        kern = _native.kernels() if simp is not None else None
        if kern is None:
            raise RuntimeError("solve_ordered needs a simplicial cholmod factor and the compiled kernels")
        kern.solve(*simp[:3], Y)
        return Y

    def solve(self, B: np.ndarray, split: bool = True) -> np.ndarray:
        """Solve ``K X = B``; ``B`` is (n,) or (n, k). Returns a new array of the same shape.

        ``split=False`` keeps the ``"cholmod"`` backend's solve on the calling thread (a caller
        whose other threads keep the cores busy already); the result is the same."""
        B = np.ascontiguousarray(B, dtype=np.float64)
        if B.shape[0] != self.n:
            raise ValueError(f"right-hand side should have {self.n} rows, got {B.shape}")
        if self.backend == "cholespy":
            if B.ndim == 1 or B.shape[1] <= _CHOLESPY_BLOCK:
                X = np.empty_like(B)
                self._solver.solve(B, X)
                return X
            # Blocks of right-hand sides: cholespy is faster on narrow blocks (maintainers/design.md).
            X = np.empty_like(B)
            for j in range(0, B.shape[1], _CHOLESPY_BLOCK):
                Bj = np.ascontiguousarray(B[:, j : j + _CHOLESPY_BLOCK])
                Xj = np.empty_like(Bj)
                self._solver.solve(Bj, Xj)
                X[:, j : j + _CHOLESPY_BLOCK] = Xj
            return X
        if self.backend == "cholmod":
            return self._cholmod.solve(B.reshape(self.n, -1), split).reshape(B.shape)
        if self.backend == "igl":
            import igl

            B2 = B.reshape(self.n, -1)
            empty = np.zeros((0, B2.shape[1]))
            return igl.min_quad_with_fixed_solve(self._mqwf, -B2, empty, empty).reshape(B.shape)
        return self._lu.solve(B)
