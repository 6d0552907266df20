"""Compiled kernels of the transfer's per-pose work and more (C, through ctypes), built with the package.

``_native.c`` (beside this file) holds the loops: the stacked source poses with their
fourth-vertex offsets (:meth:`DeformationTransfer._stacked`), the right-hand side's sparse product
(:func:`transfer._rhs`), the back-substitution of a simplicial Cholesky factor on a C-ordered block
and the sweeps of a supernodal one over a list of its supernodes (:meth:`linalg.CholeskyFactor.solve`),
the numeric factorization of a supernodal factor on CHOLMOD's analysis, a group of supernodes at a
time (:func:`linalg._super_factor`), the scatter, placement and transposition of the solution
(:meth:`DeformationTransfer._finish`), and for the setup the inverse rest frames and the mask of
degenerate faces (:func:`geometry.inverse_frames`, :func:`geometry.degenerate_faces`); for the
correspondence, a closest-point hierarchy whose queries start from a face given per point
(:class:`correspondence.CorrespondenceSolver`'s re-solves, where each vertex's closest face of the
last solve is a near one). Each computes what the numpy, CHOLMOD or libigl path computes — the
transfer's kernels but the solve bit for bit (the same operations in the same order, no fused
multiply-adds), the solves, the factorization and the closest points to round-off — and releases the GIL, so that two threads can run two chunks of poses at
once. tests/test_native.py checks each against its numpy path; maintainers/design.md has what they
save.

The library is built when the package is built (``setup.py``: once per x86-64 instruction-set level,
or one generic build elsewhere), never at run time. On first use the baseline library tells which
levels the CPU runs (:data:`level` is the one loaded), and the best is loaded after it has been
verified: listed in the build's record ``_native_build.json`` with its size and SHA-256, a regular
file owned by root, by the user or by whoever installed the package, writable by nobody else, in a
folder that is the same (and, in a source checkout, built from the ``_native.c`` beside it). A
library that fails a check is not loaded (a lower level is tried); without one, or with
``DEFTRANSFER_NATIVE=0``, :func:`kernels` returns None and the numpy and CHOLMOD paths run; why is in
:data:`load_error`, and one warning says so (unless ``DEFTRANSFER_NATIVE=0`` asked for it).
"""

from __future__ import annotations

import ctypes
import hashlib
import json
import os
import re
import stat
import threading
import types
import warnings
from functools import partial
from pathlib import Path

import numpy as np

#: Set ``DEFTRANSFER_NATIVE=0`` to run the numpy / CHOLMOD paths even where the kernels are built.
ENV = "DEFTRANSFER_NATIVE"
#: Set to a level of the build (``x86-64``, ``x86-64-v3``; ``generic`` elsewhere) to load that library rather
#: than the best this CPU runs (to test each); a level the CPU cannot run is refused.
LEVEL_ENV = "DEFTRANSFER_NATIVE_LEVEL"
#: What the numpy kernels cost, against the compiled ones, per pose of the gallop (scripts/benchmarks/bench_levels.py,
#: bench_compare.py; maintainers/design.md).
FALLBACK_COST = "2-3x slower per pose"

_HERE = Path(__file__).resolve().parent
_RECORD = "_native_build.json"
_SOURCE = "_native.c"
_MAX_RECORD_BYTES = 1 << 16
_MAX_LIBRARY_BYTES = 1 << 26
_HEX64 = re.compile(r"[0-9a-f]{64}")
_FILE_NAME = re.compile(r"_native_[a-z0-9_]+\.(so|dylib)")
#: The functions every library exports (the kernels of :func:`_wrap` and the level's two).
SYMBOLS = (
    "dt_build_level", "dt_cpu_level", "dt_stack", "dt_spmm", "dt_solve", "dt_super_sweep", "dt_super_dest",
    "dt_super_factor", "dt_super_assemble", "dt_super_panel", "dt_super_update", "dt_inverse_frames",
    "dt_degenerate_faces", "dt_finish", "dt_bvh_build", "dt_closest_valid", "dt_bvh_closest",
)  # fmt: skip

_KERNELS = None
_FAILED = False
_LOCK = threading.Lock()
#: Why the kernels are not available (None if they are, or were not tried yet).
load_error: str | None = None
#: The instruction-set level of the library loaded (``"x86-64-v3"``, ``"generic"``, …), None if none is.
level: str | None = None


class RefusedLibraryError(Exception):
    """A compiled library, or the build's record of them, that fails a check; never loaded."""


def enabled() -> bool:
    """False when ``DEFTRANSFER_NATIVE=0`` or the kernels failed to load in this process."""
    return not _FAILED and os.environ.get(ENV, "1").strip() != "0"


def kernels():
    """The kernels (a namespace: stack, spmm, solve, finish, inverse_frames, degenerate_faces,
    super_sweep, super_dest, super_factor, super_assemble, super_panel, super_update, bvh_build,
    bvh_closest, closest_valid), loaded on first call; None when :func:`enabled` is False or no
    library passes the checks (the numpy paths run then, and one warning says so)."""
    global _KERNELS, _FAILED, load_error, level
    if not enabled():
        return None
    if _KERNELS is None:
        with _LOCK:
            if _KERNELS is None and not _FAILED:
                try:
                    _KERNELS, level, skipped = _load(_HERE)
                except RefusedLibraryError as exc:
                    _FAILED, load_error = True, str(exc)
                    warnings.warn(
                        f"the compiled kernels are not used ({exc}): the numpy kernels run, {FALLBACK_COST}",
                        UserWarning,
                        stacklevel=2,
                    )
                    return None
                if skipped:
                    warnings.warn(
                        f"the compiled kernels of level {level} run ({'; '.join(skipped)})",
                        UserWarning,
                        stacklevel=2,
                    )
    return _KERNELS


def load() -> bool:
    """Load the kernels now; True if they are available."""
    return kernels() is not None


def _load(folder: Path) -> tuple:
    """``(kernels, level, skipped)``: the kernels of the best verified library of the build recorded
    in ``folder`` that this CPU runs, its level, and why the better ones were skipped. Raises
    :class:`RefusedLibraryError` if there is none."""
    record = read_record(folder)
    libs = sorted(record["libraries"], key=lambda e: e["rank"])
    if not libs:
        raise RefusedLibraryError("no compiled library was built for this platform")
    source = folder / _SOURCE
    if source.is_file() and _sha256(source.read_bytes()) != record["source_sha256"]:
        raise RefusedLibraryError(
            f"they were built from another {_SOURCE}: rebuild them (pip install -e . or make)"
        )
    if libs[0]["rank"] == 0:
        runs = libs[:1]  # a generic build
    else:
        cpu = _open(folder, libs[0]).dt_cpu_level()
        runs = [e for e in libs if 1 <= e["rank"] <= cpu]
    forced = os.environ.get(LEVEL_ENV, "").strip()
    if forced:
        runs = [e for e in runs if e["level"] == forced]
        if not runs:
            built = ", ".join(e["level"] for e in libs)
            raise RefusedLibraryError(
                f"{LEVEL_ENV}={forced} is not a level built ({built}) that this CPU runs"
            )
    skipped = []
    for entry in reversed(runs):
        try:
            return _wrap(_open(folder, entry)), entry["level"], skipped
        except RefusedLibraryError as exc:
            skipped.append(f"{entry['level']} skipped: {exc}")
    raise RefusedLibraryError("; ".join(skipped))


def read_record(folder: Path) -> dict:
    """The build's record of its libraries in ``folder`` (``_native_build.json``), checked as the
    libraries are (:func:`_checked_open`) and for its form. Raises :class:`RefusedLibraryError`."""
    if not os.path.lexists(folder / _RECORD):
        raise RefusedLibraryError(f"none was built with this installation (no {folder / _RECORD})")
    fd, st = _checked_open(folder / _RECORD)
    try:
        data = os.read(fd, _MAX_RECORD_BYTES + 1)
    finally:
        os.close(fd)
    try:
        if len(data) > _MAX_RECORD_BYTES:
            raise ValueError("too large")
        record = json.loads(data.decode("utf-8"))
        libs = record["libraries"]
        ok = isinstance(libs, list) and len(libs) <= 16 and _HEX64.fullmatch(str(record["source_sha256"]))
        for e in libs if ok else ():
            ok = ok and isinstance(e, dict) and isinstance(e.get("level"), str)
            ok = ok and type(e.get("rank")) is int and 0 <= e["rank"] <= 4
            ok = ok and _FILE_NAME.fullmatch(str(e.get("file"))) is not None
            ok = ok and type(e.get("size")) is int and 0 < e["size"] <= _MAX_LIBRARY_BYTES
            ok = ok and _HEX64.fullmatch(str(e.get("sha256"))) is not None
        if not ok:
            raise ValueError("unexpected entries")
    except (ValueError, KeyError, TypeError, UnicodeDecodeError) as exc:
        raise RefusedLibraryError(f"the build's record {folder / _RECORD} is not valid ({exc})") from None
    return record


def _open(folder: Path, entry: dict):
    """The library of ``entry`` (of :func:`read_record`) loaded with ctypes, after checking that it
    is the file the build wrote (:func:`_checked_open`, its size and SHA-256), that it exports
    :data:`SYMBOLS` and that it was built for the entry's level. Raises :class:`RefusedLibraryError`."""
    path = folder / entry["file"]
    fd, st = _checked_open(path)
    try:
        if st.st_size != entry["size"]:
            raise RefusedLibraryError(
                f"{path} has {st.st_size} bytes, not the {entry['size']} built (truncated?)"
            )
        chunks, total = [], 0
        while total <= entry["size"]:  # one byte more than built: a file grown since is seen too
            chunk = os.read(fd, entry["size"] + 1 - total)
            if not chunk:
                break
            chunks.append(chunk)
            total += len(chunk)
        data = b"".join(chunks)
        if len(data) != entry["size"] or _sha256(data) != entry["sha256"]:
            raise RefusedLibraryError(f"{path} is not the library that was built (its SHA-256 differs)")
        try:  # by its name, not by /proc/self/fd: the loader takes an fd's name it saw before as loaded
            lib = ctypes.CDLL(str(path))
        except OSError as exc:
            raise RefusedLibraryError(f"{path} does not load ({exc})") from None
    finally:
        os.close(fd)
    missing = [name for name in SYMBOLS if not hasattr(lib, name)]
    if missing:
        raise RefusedLibraryError(f"{path} lacks {', '.join(missing[:3])}")
    lib.dt_build_level.restype = lib.dt_cpu_level.restype = ctypes.c_int64
    lib.dt_build_level.argtypes = lib.dt_cpu_level.argtypes = []
    if lib.dt_build_level() != entry["rank"]:
        raise RefusedLibraryError(f"{path} was built for another level")
    return lib


def _checked_open(path: Path) -> tuple:
    """``(fd, stat)`` of ``path`` opened for reading, without following a symbolic link or waiting on
    a FIFO, after checking that it is a regular file and that it and its folder are trusted
    (:func:`_check_trusted`). Raises :class:`RefusedLibraryError`."""
    try:
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_NONBLOCK", 0))
    except OSError as exc:
        raise RefusedLibraryError(f"{path} cannot be opened ({exc.strerror})") from None
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            raise RefusedLibraryError(f"{path} is not a regular file")
        _check_trusted(path, st)
        _check_trusted(path.parent, os.stat(path.parent))
    except BaseException:
        os.close(fd)
        raise
    return fd, st


def _check_trusted(path: Path, st: os.stat_result) -> None:
    """Raise :class:`RefusedLibraryError` unless ``path`` (its ``st``) is owned by root, by this user or by
    the owner of this module (whoever installed the package: its Python code is trusted as much),
    and nobody else can write to it: not writable by all, nor by a group other than its owner's own
    (the private group of a user whose umask is 002)."""
    if not hasattr(os, "getuid"):  # pragma: no cover - not POSIX
        return
    if st.st_uid not in (0, os.getuid(), os.stat(__file__).st_uid):
        raise RefusedLibraryError(f"{path} belongs to another user (uid {st.st_uid})")
    if st.st_mode & stat.S_IWOTH or (st.st_mode & stat.S_IWGRP and not _private_group(st)):
        raise RefusedLibraryError(f"{path} can be written by other users (mode {stat.S_IMODE(st.st_mode):o})")


def _private_group(st: os.stat_result) -> bool:
    """True if the group of the file ``st`` is its owner's private group (named after the owner, no
    other member)."""
    try:
        import grp
        import pwd

        owner = pwd.getpwuid(st.st_uid).pw_name
        group = grp.getgrgid(st.st_gid)
    except (ImportError, KeyError):  # pragma: no cover - unnamed user or group
        return False
    return group.gr_name == owner and set(group.gr_mem) <= {owner}


def _sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


_F8, _I4 = np.float64, np.int32


def _c(a: np.ndarray, dtype, name: str) -> int:
    """The address of ``a``'s data, after checking that it is C-contiguous of ``dtype``."""
    if a.dtype != dtype or not a.flags.c_contiguous:
        raise TypeError(
            f"{name} should be C-contiguous {np.dtype(dtype)}, got {a.dtype} {a.flags.c_contiguous}"
        )
    return a.ctypes.data


def _stack(lib, X, F, XE, da0=None, ratio=None) -> int:
    """For poses X (T, n, 3) and faces F (m, 3) int64: ``XE[v] = X[:, v, :]ᵀ`` for every vertex
    and ``XE[n + f]`` the fourth-vertex offsets ``c / sqrt(|c|)`` of every face
    (:func:`_kernels.fourth_vertex_offsets_cm`, bit for bit) into XE (n + m, 3, T); with da0
    (m,) and ratio (T, m), also ``ratio[t, f] = |e|² / da0[f]`` (the robust check's area ratio,
    as ``_robust.robust_poses`` computes it). Returns how many (face, pose) need their offsets
    redone on rescaled edges (|c|² out of range)."""
    T, n = X.shape[0], X.shape[1]
    m = F.shape[0]
    if X.shape[2] != 3 or XE.shape != (n + m, 3, T) or F.shape[1:] != (3,):
        raise ValueError("stack: shapes do not agree")
    pd = pr = None
    if ratio is not None:
        if ratio.shape != (T, m) or da0.shape != (m,):
            raise ValueError("stack: ratio should be (T, m) and da0 (m,)")
        pd, pr = _c(da0, _F8, "da0"), _c(ratio, _F8, "ratio")
    return lib.dt_stack(_c(X, _F8, "X"), T, n, _c(F, np.int64, "F"), m, _c(XE, _F8, "XE"), pd, pr)


def _spmm(lib, indptr, indices, data, XE, b0, R) -> None:
    """``R = M XE + b0 ⊗ 1ᵀ_T`` (M in CSR, int64 indices; XE (N, 3T), b0
    (rows, 3)), summed as scipy's CSR product sums them."""
    k = XE.shape[1]
    if R.shape[1] != k or k % 3 or b0.shape != (R.shape[0], 3) or indptr.size != R.shape[0] + 1:
        raise ValueError("spmm: shapes do not agree")
    lib.dt_spmm(
        _c(indptr, np.int64, "indptr"), _c(indices, np.int64, "indices"), _c(data, _F8, "data"),
        _c(XE, _F8, "XE"), k, _c(b0, _F8, "b0"), _c(R, _F8, "R"), R.shape[0],
    )  # fmt: skip


def _solve(lib, Lp, Li, Lx, Y) -> None:
    """``Y ← (L Lᵀ)⁻¹ Y`` in place, Y (n, k), L simplicial in packed CSC (int32 Lp, Li; its
    diagonal first in each column), on the factor's ordering."""
    n, k = Y.shape
    if Lp.size != n + 1 or Li.size < Lp[n] or Lx.size < Lp[n]:
        raise ValueError("solve: the factor and the block do not agree")
    if lib.dt_solve(_c(Lp, _I4, "Lp"), _c(Li, _I4, "Li"), _c(Lx, _F8, "Lx"), n, _c(Y, _F8, "Y"), k):
        raise MemoryError("the back-substitution's work row could not be allocated")


def _super_sweep(lib, sup, pi, px, sidx, Lx, order, Y, back: bool) -> None:
    """One sweep in place on Y (r, k), r ≥ n, over the supernodes ``order`` (int32) of L, supernodal
    in CHOLMOD's layout (int32 ``super``, ``pi``, ``px`` of nsuper + 1 entries, row indices
    ``sidx``, values ``Lx``): forward ``L y = b`` in that order, or back ``Lᵀ z = y`` from its
    last; rows on the factor's ordering (and any rows beyond n that ``sidx`` names)."""
    args = _factor_args(sup, pi, px, sidx, Lx, "super_sweep", order)
    if sup.size > 1 and sup[-1] > Y.shape[0]:
        raise ValueError("super_sweep: the factor and the block do not agree")
    lib.dt_super_sweep(
        *args, _c(Lx, _F8, "Lx"), _c(order, _I4, "order"), order.size, _c(Y, _F8, "Y"), Y.shape[1], int(back)
    )


def _factor_args(sup, pi, px, sidx, Lx, name: str, order=None) -> list:
    """The addresses of a supernodal factor's index arrays (CHOLMOD's layout: int32 ``super``,
    ``pi``, ``px`` of nsuper + 1 entries, row indices ``sidx``), checked against each other, against
    the values Lx (unless None) and against a list of supernodes ``order`` (unless None)."""
    ns = sup.size - 1
    if ns < 0 or pi.size != ns + 1 or px.size != ns + 1:
        raise ValueError(f"{name}: the factor's arrays do not agree")
    if ns and (sidx.size < pi[ns] or (Lx is not None and Lx.size < px[ns])):
        raise ValueError(f"{name}: the factor's arrays are too short")
    if order is not None and order.size and (order.min() < 0 or order.max() >= ns):
        raise ValueError(f"{name}: a supernode is out of range")
    return [_c(sup, _I4, "super"), _c(pi, _I4, "pi"), _c(px, _I4, "px"), _c(sidx, _I4, "sidx")]


def _super_dest(lib, sup, pi, px, sidx, iperm, Ap, Ai) -> tuple:
    """Where K's lower triangle (CSC ``Ap``, ``Ai`` int32, rows ≥ column) goes in a supernodal L of
    ``P K Pᵀ`` (``iperm``: the inverse of its ordering): ``(aptr, src, dest)``, the entries bucketed
    by supernode (those of s: ``src[aptr[s]:aptr[s + 1]]``, indices into K's lower arrays, going to
    ``Lx[dest[...]]``). Raises ValueError if an entry has no place among its supernode's rows."""
    n, ns = iperm.size, sup.size - 1
    if Ap.size != n + 1 or Ai.size < Ap[n] or (ns >= 0 and sup[-1] != n):
        raise ValueError("super_dest: the matrix and the factor do not agree")
    args = _factor_args(sup, pi, px, sidx, None, "super_dest")
    nnz = int(Ap[n])
    aptr, src, dest = np.empty(ns + 1, np.int64), np.empty(nnz, np.int64), np.empty(nnz, np.int64)
    err = lib.dt_super_dest(
        n, ns, *args, _c(iperm, _I4, "iperm"), _c(Ap, _I4, "Ap"), _c(Ai, _I4, "Ai"),
        aptr.ctypes.data, src.ctypes.data, dest.ctypes.data,
    )  # fmt: skip
    if err == -2:
        raise MemoryError("super_dest: the work arrays could not be allocated")
    if err:
        raise ValueError("super_dest: an entry of the matrix has no place in the factor's structure")
    return aptr, src, dest


def _super_factor(lib, fac, order, aptr, src, dest, ax, tslot, U, W, rel, blas) -> int:
    """:func:`dt_super_factor` on the supernodes ``order`` (int32) of ``fac = (super, pi, px, sidx,
    Lx)``: assembled from K's lower values ``ax`` (the buckets of :func:`_super_dest`), factored, their
    updates subtracted (of the supernodes with ``tslot ≥ 0``, into ``U``); W and rel the work arrays
    (at least the largest m² doubles and m ints, m a supernode's rows below its block). Returns 0,
    1 + the column of a pivot that is not positive, or -1 (the structure is not this K's)."""
    args = _factor_args(*fac, "super_factor", order)
    ns = fac[0].size - 1
    if aptr.size != ns + 1 or tslot.size != ns:
        raise ValueError("super_factor: the assembly's arrays do not agree")
    if src.size != dest.size or (src.size and src.max() >= ax.size):
        raise ValueError("super_factor: the assembly's arrays do not agree")
    return lib.dt_super_factor(
        *args, _c(fac[4], _F8, "Lx"), ns, _c(order, _I4, "order"), order.size, _c(aptr, np.int64, "aptr"),
        _c(src, np.int64, "src"), _c(dest, np.int64, "dest"), _c(ax, _F8, "ax"),
        _c(tslot, np.int64, "tslot"), _c(U, _F8, "U"), _c(W, _F8, "W"), _c(rel, _I4, "rel"), blas,
    )  # fmt: skip


def _super_assemble(lib, fac, order, aptr, src, dest, ax, tslot, U0, U1) -> None:
    """:func:`dt_super_assemble`: the blocks of the supernodes ``order`` zeroed, K's values put in, and
    for those with ``tslot ≥ 0`` the groups' updates added, ``(K + U0) + U1`` (unless U0 is None)."""
    if (U0 is None) != (U1 is None):
        raise ValueError("super_assemble: give both update buffers or neither")
    args = _factor_args(*fac, "super_assemble", order)
    if aptr.size != fac[0].size or tslot.size != fac[0].size - 1:
        raise ValueError("super_assemble: the assembly's arrays do not agree")
    lib.dt_super_assemble(
        *args[:3], _c(fac[4], _F8, "Lx"), _c(order, _I4, "order"), order.size, _c(aptr, np.int64, "aptr"),
        _c(src, np.int64, "src"), _c(dest, np.int64, "dest"), _c(ax, _F8, "ax"),
        _c(tslot, np.int64, "tslot"), None if U0 is None else _c(U0, _F8, "U0"),
        None if U1 is None else _c(U1, _F8, "U1"),
    )  # fmt: skip


def _super_panel(lib, fac, s: int, blas) -> int:
    """:func:`dt_super_panel`: supernode s's diagonal block factored and the rows below it solved.
    Returns 0, or 1 + the column of a pivot that is not positive."""
    args = _factor_args(*fac, "super_panel")
    if not 0 <= s < fac[0].size - 1:
        raise ValueError("super_panel: a supernode is out of range")
    return lib.dt_super_panel(*args[:3], _c(fac[4], _F8, "Lx"), s, blas)


def _super_update(lib, fac, s: int, ca: int, cb: int, W, rel, blas) -> int:
    """:func:`dt_super_update`: columns ca..cb - 1 of supernode s's update subtracted from the
    factor (work arrays W, rel as for :func:`_super_factor`). Returns 0, or -1 (a row not found)."""
    args = _factor_args(*fac, "super_update")
    ns = fac[0].size - 1
    if not 0 <= s < ns:
        raise ValueError("super_update: a supernode is out of range")
    m = int(fac[1][s + 1] - fac[1][s]) - int(fac[0][s + 1] - fac[0][s])
    if W.size < m * m or rel.size < m:
        raise ValueError("super_update: the work arrays are too small")
    return lib.dt_super_update(
        *args, _c(fac[4], _F8, "Lx"), ns, s, ca, cb, None, None, _c(W, _F8, "W"), _c(rel, _I4, "rel"), blas
    )


def _finish(lib, Y, vrow, P, prow, comp, shift, out) -> bool:
    """``out[t, v, c] = y + shift[comp[v], c·T + t]`` for out (T, n, 3) and the vertices with
    ``comp[v] ≥ 0``, y the solution row ``vrow[v]`` of Y, else the constrained row ``prow[v]``
    of P, else 0; False if an entry written is not finite."""
    T, n = out.shape[0], out.shape[1]
    k = 3 * T
    if out.shape[2] != 3 or Y.shape[1] != k or P.shape[1] != k or shift.shape[1] != k:
        raise ValueError("finish: shapes do not agree")
    if vrow.size != n or prow.size != n or comp.size != n:
        raise ValueError("finish: per-vertex maps do not agree with out")
    if n and (vrow.max() >= Y.shape[0] or prow.max() >= P.shape[0] or comp.max() >= shift.shape[0]):
        raise ValueError("finish: a row index is out of range")
    return bool(
        lib.dt_finish(
            _c(Y, _F8, "Y"), _c(vrow, np.int64, "vrow"), _c(P, _F8, "P"), _c(prow, np.int64, "prow"),
            _c(comp, np.int64, "comp"), _c(shift, _F8, "shift"), _c(out, _F8, "out"), T, n,
        )
    )  # fmt: skip


def _mesh(V, F, name: str) -> tuple[int, int, int]:
    """The addresses of V (n, 3) float64 and F (m, 3) int64 and m, after checking their shapes and
    that every face index is a vertex of V."""
    m = F.shape[0]
    if V.ndim != 2 or V.shape[1] != 3 or F.shape[1:] != (3,):
        raise ValueError(f"{name}: shapes do not agree")
    if m and (F.min() < 0 or F.max() >= V.shape[0]):
        raise ValueError(f"{name}: a face index is out of range")
    return _c(V, _F8, "V"), _c(F, np.int64, "F"), m


def _inverse_frames(lib, V, F, degenerate, out) -> int:
    """Inverses of the rest frames of faces F (m, 3) int64 of V (n, 3) into out (m, 3, 3), the
    identity where ``degenerate`` (m,) bool: :func:`geometry.inverse_frames`, bit for bit;
    returns how many faces need the numpy path (|c|² out of range)."""
    pv, pf, m = _mesh(V, F, "inverse_frames")
    if out.shape != (m, 3, 3):
        raise ValueError("inverse_frames: shapes do not agree")
    if degenerate.shape != (m,) or degenerate.dtype != np.bool_ or not degenerate.flags.c_contiguous:
        raise TypeError("inverse_frames: degenerate should be a C-contiguous (m,) bool array")
    return lib.dt_inverse_frames(pv, pf, m, degenerate.ctypes.data, _c(out, _F8, "out"))


def _degenerate_faces(lib, V, F, tol: float) -> np.ndarray:
    """:func:`geometry.degenerate_faces` of faces F (m, 3) int64 of V (n, 3), bit for bit: the (m,)
    bool mask of ``|e1 × e2| <= tol · max_edge²`` (NaN counts as degenerate)."""
    pv, pf, m = _mesh(V, F, "degenerate_faces")
    out = np.empty(m, np.bool_)
    lib.dt_degenerate_faces(pv, pf, m, float(tol), out.ctypes.data)
    return out


class ClosestPointTree:
    """The closest-point hierarchy of a triangle mesh (``dt_bvh_build``): inner nodes of 64 bytes
    holding their children's boxes, median splits down to ``leaf`` faces, the leaves' corners
    contiguous. Built by :func:`_bvh_build`; queried by :func:`_bvh_closest`."""

    __slots__ = ("V", "F", "node", "idx", "tri", "cen", "nodes", "_buf")

    def __init__(self, V, F, buf, node, idx, tri, cen, nodes):
        self.V, self.F, self._buf, self.node, self.nodes = V, F, buf, node, nodes
        self.idx, self.tri, self.cen = idx, tri, cen


def _bvh_build(lib, V, F, leaf: int = 4) -> ClosestPointTree:
    """The hierarchy of faces F (m, 3) int64 of V (n, 3) float64, 1 ≤ m < 2³¹ (V and F are kept,
    not copied: they must not change while the tree is used)."""
    pv, pf, m = _mesh(V, F, "bvh_build")
    if not 1 <= m < 2**31:
        raise ValueError(f"bvh_build: needs 1 to 2^31 - 1 faces, got {m}")
    buf = np.empty(64 * (m + 2), np.uint8)  # m inner nodes at most, aligned to a cache line
    off = -buf.ctypes.data % 64
    node = buf[off : off + 64 * (m + 1)]
    idx, tri, cen = np.empty(m, np.int64), np.empty((m, 9)), np.empty((m, 3))
    nodes = lib.dt_bvh_build(
        pv, pf, m, int(leaf), idx.ctypes.data, node.ctypes.data, tri.ctypes.data, cen.ctypes.data
    )
    if nodes < 0:
        raise MemoryError("the closest-point hierarchy's work array could not be allocated")
    return ClosestPointTree(V, F, buf, node, idx, tri, cen, nodes)


def _query_args(tree: ClosestPointTree, hint, k: int, first: int, step: int, block: int, name: str):
    """Check a query's starting faces (k,) int64 or None and its blocks; the address of hint or None."""
    if first < 0 or step < 1 or block < 1:
        raise ValueError(f"{name}: first ≥ 0, step ≥ 1 and block ≥ 1")
    if hint is None:
        return None
    if hint.shape != (k,) or (k and (hint.max() >= tree.F.shape[0] or hint.min() < -1)):
        raise ValueError(f"{name}: a hint is not a face")
    return _c(hint, np.int64, "hint")


def _bvh_closest(lib, tree: ClosestPointTree, P, hint, d2, face, C, first=0, step=1, block=256) -> None:
    """For the points P (k, 3) of the blocks ``first, first + step, …`` (``block`` rows each): the
    squared distance d2 (k,), the face (k,) int64 and the closest point C (k, 3) on the tree's
    mesh, the search started from the faces ``hint`` (k,) int64 (−1: none) if given. Points with a
    coordinate that is not finite get NaN, −1, NaN."""
    k = P.shape[0]
    if P.shape != (k, 3) or d2.shape != (k,) or face.shape != (k,) or C.shape != (k, 3):
        raise ValueError("bvh_closest: shapes do not agree")
    ph = _query_args(tree, hint, k, first, step, block, "bvh_closest")
    lib.dt_bvh_closest(
        tree.node.ctypes.data, tree.idx.ctypes.data, tree.tri.ctypes.data, tree.V.ctypes.data,
        tree.F.ctypes.data, ph, _c(P, _F8, "P"), k, first, step, block, _c(d2, _F8, "d2"),
        _c(face, np.int64, "face"), _c(C, _F8, "C"),
    )  # fmt: skip


def _closest_valid(
    lib, tree: ClosestPointTree, target, query, stages, out, first=0, step=1, block=256
) -> None:
    """:func:`correspondence.closest_valid_points` for the points of ``query = (P, N, hint)``, P (k, 3)
    with unit normals N, of the blocks ``first, first + step, …``: the closest face I and point C of
    the tree's mesh (the search started from ``hint`` (k,) int64 if given, −1: none); where the face's
    unit normal fails ``fn · n > 0`` (``target = (fn, inc_ptr, inc_idx)``: the face normals (m, 3) and
    the vertex-face incidence, int64 CSR), the closest passing face among the ``cap`` faces around each
    corner of the closest one and the ``k0`` nearest by centroid, then among the ``k1`` nearest (none
    if ``k1 ≤ k0``; ``stages = (k0, k1, cap)``). ``out = (I, C, face, valid)``: face (k,) int64 the valid
    face or −1, valid (k,) bool, C the valid point where there is one."""
    (fn, inc_ptr, inc_idx), (P, N, hint), (k0, k1, cap), (I, C, face, valid) = target, query, stages, out
    k, m = P.shape[0], tree.F.shape[0]
    if P.shape != (k, 3) or N.shape != (k, 3) or C.shape != (k, 3):
        raise ValueError("closest_valid: shapes do not agree")
    if I.shape != (k,) or face.shape != (k,) or valid.shape != (k,) or valid.dtype != np.bool_:
        raise ValueError("closest_valid: I, face and valid should be (k,), valid bool")
    if fn.shape != (m, 3):
        raise ValueError("closest_valid: the normals do not fit the mesh")
    if not valid.flags.c_contiguous:
        raise TypeError("closest_valid: valid should be C-contiguous")
    if (
        inc_ptr.size != tree.V.shape[0] + 1
        or inc_idx.size < inc_ptr[-1]
        or np.any(np.diff(inc_ptr) < 0)
        or (inc_idx.size and (inc_idx.min() < 0 or inc_idx.max() >= m))
    ):
        raise ValueError("closest_valid: the incidence does not fit the mesh")
    if k0 < 0 or cap < 0:
        raise ValueError("closest_valid: k0 and cap ≥ 0")
    ph = _query_args(tree, hint, k, first, step, block, "closest_valid")
    err = lib.dt_closest_valid(
        tree.node.ctypes.data, tree.idx.ctypes.data, tree.tri.ctypes.data, tree.cen.ctypes.data,
        tree.V.ctypes.data, tree.F.ctypes.data, _c(fn, _F8, "fn"), _c(inc_ptr, np.int64, "inc_ptr"),
        _c(inc_idx, np.int64, "inc_idx"), ph, _c(P, _F8, "P"), _c(N, _F8, "N"), k, int(min(k0, m)),
        int(min(k1, m)), int(cap), first, step, block, _c(I, np.int64, "I"), _c(C, _F8, "C"),
        _c(face, np.int64, "face"), valid.ctypes.data,
    )  # fmt: skip
    if err:
        raise MemoryError("the closest-valid-point query's buffers could not be allocated")


def _wrap(lib):
    """The kernels of the loaded library ``lib``, each checking its arguments (a namespace)."""
    i64, vp = ctypes.c_int64, ctypes.c_void_p
    lib.dt_stack.restype = i64
    lib.dt_stack.argtypes = [vp, i64, i64, vp, i64, vp, vp, vp]
    lib.dt_spmm.restype = None
    lib.dt_spmm.argtypes = [vp, vp, vp, vp, i64, vp, vp, i64]
    lib.dt_solve.restype = ctypes.c_int
    lib.dt_solve.argtypes = [vp, vp, vp, i64, vp, i64]
    lib.dt_super_sweep.restype = None
    lib.dt_super_sweep.argtypes = [vp] * 6 + [i64, vp, i64, ctypes.c_int]
    lib.dt_super_dest.restype = i64
    lib.dt_super_dest.argtypes = [i64, i64] + [vp] * 10
    lib.dt_super_factor.restype = i64
    lib.dt_super_factor.argtypes = [vp] * 5 + [i64, vp, i64] + [vp] * 9
    lib.dt_super_assemble.restype = None
    lib.dt_super_assemble.argtypes = [vp] * 5 + [i64] + [vp] * 7
    lib.dt_super_panel.restype = i64
    lib.dt_super_panel.argtypes = [vp] * 4 + [i64, vp]
    lib.dt_super_update.restype = i64
    lib.dt_super_update.argtypes = [vp] * 5 + [i64] * 4 + [vp] * 5
    lib.dt_inverse_frames.restype = i64
    lib.dt_inverse_frames.argtypes = [vp, vp, i64, vp, vp]
    lib.dt_degenerate_faces.restype = None
    lib.dt_degenerate_faces.argtypes = [vp, vp, i64, ctypes.c_double, vp]
    lib.dt_finish.restype = ctypes.c_int
    lib.dt_finish.argtypes = [vp, vp, vp, vp, vp, vp, vp, i64, i64]
    lib.dt_bvh_build.restype = i64
    lib.dt_bvh_build.argtypes = [vp, vp, i64, i64, vp, vp, vp, vp]
    lib.dt_closest_valid.restype = ctypes.c_int
    lib.dt_closest_valid.argtypes = [vp] * 12 + [i64] * 7 + [vp] * 4
    lib.dt_bvh_closest.restype = None
    lib.dt_bvh_closest.argtypes = [vp, vp, vp, vp, vp, vp, vp, i64, i64, i64, i64, vp, vp, vp]

    return types.SimpleNamespace(
        stack=partial(_stack, lib),
        spmm=partial(_spmm, lib),
        solve=partial(_solve, lib),
        super_sweep=partial(_super_sweep, lib),
        super_dest=partial(_super_dest, lib),
        super_factor=partial(_super_factor, lib),
        super_assemble=partial(_super_assemble, lib),
        super_panel=partial(_super_panel, lib),
        super_update=partial(_super_update, lib),
        finish=partial(_finish, lib),
        inverse_frames=partial(_inverse_frames, lib),
        degenerate_faces=partial(_degenerate_faces, lib),
        bvh_build=partial(_bvh_build, lib),
        bvh_closest=partial(_bvh_closest, lib),
        closest_valid=partial(_closest_valid, lib),
    )
