"""Performance kernels behind :meth:`deftransfer.transfer.DeformationTransfer.transfer`.

Each kernel computes exactly what a plain numpy expression computes, arranged for speed; the plain
expression is given in its docstring and tests/test_kernels.py checks that the two agree. Why each
kernel is kept, with what it saves on the benchmark of record, is in maintainers/design.md.

Layout: a batch of T poses (T, n, 3) is stored *vertex-major*, (n, 3, T), so that the (n, 3T)
matrix the sparse products and the back-substitution work on is a free reshape, with column
``c·T + t`` holding coordinate c of pose t.
"""

from __future__ import annotations

import os

import numpy as np

from .geometry import rescaled_offsets

#: Doubles per work block of the fourth-vertex computation: small enough to stay in cache.
_BLOCK_DOUBLES = 150_000
#: Rows per block of the final transposition (a block of a (n, 3T) array stays in cache).
_TRANSPOSE_ROWS = 256
#: More runs than this and the scatter is one fancy-indexed copy instead of a loop of slice copies.
MAX_RUNS = 64
#: Values per row block of :func:`fourth_vertex_offsets_cm` (faces per block × poses): fewer numpy
#: calls than smaller blocks, the arrays still in cache (maintainers/design.md, `_CM_VALUES`).
_CM_VALUES = 16384
#: |c|² below this (or not finite) and the fourth vertex is recomputed on rescaled edges.
_TINY = 2.0**-900

_POOL = None
_SPAN_POOL = None


def pool():
    """The module's thread pool (created on first use, at most 8 threads)."""
    global _POOL
    if _POOL is None:
        from concurrent.futures import ThreadPoolExecutor

        _POOL = ThreadPoolExecutor(max_workers=max(1, min(8, os.cpu_count() or 1)))
    return _POOL


def usable_cpus() -> int:
    """CPUs this process may run on: its affinity mask where the platform has one (a batch worker
    pinned to one CPU, ``taskset``), else the machine's count."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):  # pragma: no cover - not Linux
        return os.cpu_count() or 1


def span_pool():
    """The threads that run whole chunks of a batch at once (created on first use: one per usable
    CPU, at most 8); apart from :func:`pool`, so that a chunk's own kernels may still use that one."""
    global _SPAN_POOL
    if _SPAN_POOL is None:
        from concurrent.futures import ThreadPoolExecutor

        _SPAN_POOL = ThreadPoolExecutor(
            max_workers=max(1, min(8, usable_cpus())), thread_name_prefix="deftransfer-chunk"
        )
    return _SPAN_POOL


def vertex_major(X: np.ndarray) -> np.ndarray:
    """Poses (T, n, 3) as a C-contiguous (n, 3, T) array: ``np.ascontiguousarray(X.transpose(1, 2, 0))``."""
    return np.ascontiguousarray(X.transpose(1, 2, 0))


def fourth_vertex_offsets_vm(Xm: np.ndarray, F: np.ndarray) -> np.ndarray:
    """:func:`geometry.fourth_vertex_offsets` for poses stored vertex-major, (n, 3, T) → (m, 3, T).

    Equals ``vertex_major(geometry.fourth_vertex_offsets(Xm.transpose(2, 0, 1), F))`` to round-off
    (1e-14 relative; ``|c|²`` is summed by ``einsum`` there), on contiguous length-T rows.

    Notes
    -----
    ``v4 − v1 = c / sqrt(|c|)`` with ``c = (v2 − v1) × (v3 − v1)``. Where ``|c|²`` overflows or
    underflows (coordinates beyond about 1e77 or below 1e-77), the entry is recomputed on edges
    scaled by an exact power of two (``geometry.rescaled_offsets``).
    """
    a = Xm[F[:, 0]]
    e1 = Xm[F[:, 1]] - a
    e2 = Xm[F[:, 2]] - a
    x1, y1, z1 = e1[:, 0], e1[:, 1], e1[:, 2]
    x2, y2, z2 = e2[:, 0], e2[:, 1], e2[:, 2]
    c = a  # reuse the buffer
    np.subtract(y1 * z2, z1 * y2, out=c[:, 0])
    np.subtract(z1 * x2, x1 * z2, out=c[:, 1])
    np.subtract(x1 * y2, y1 * x2, out=c[:, 2])
    with np.errstate(over="ignore", under="ignore"):
        n2 = c[:, 0] * c[:, 0] + c[:, 1] * c[:, 1] + c[:, 2] * c[:, 2]
    norm = np.sqrt(np.sqrt(n2))  # |c|^(1/2)
    scale = np.zeros_like(norm)
    np.divide(1.0, norm, out=scale, where=norm > 0)
    c *= scale[:, None, :]
    if n2.size and not (n2.min() >= _TINY and n2.max() <= 1.0 / _TINY):  # a NaN fails both
        f, t = np.nonzero(~((n2 >= _TINY) & (n2 <= 1.0 / _TINY)))  # out of range, zero or not finite
        c[f, :, t] = rescaled_offsets(e1[f, :, t], e2[f, :, t])
    return c


def fourth_vertex_offsets_blocked(Xm: np.ndarray, F: np.ndarray, out: np.ndarray) -> np.ndarray:
    """:func:`fourth_vertex_offsets_vm` into ``out`` (m, 3, T), over blocks of faces that fit in
    cache, on the module's threads (numpy releases the GIL in its element-wise loops). Bit-identical
    to :func:`fourth_vertex_offsets_vm`: each face's entries do not depend on the others."""
    m, T = F.shape[0], Xm.shape[2]
    B = max(64, _BLOCK_DOUBLES // (3 * T))
    if m <= B:
        out[...] = fourth_vertex_offsets_vm(Xm, F)
        return out

    def job(s):
        out[s : s + B] = fourth_vertex_offsets_vm(Xm, F[s : s + B])

    list(pool().map(job, range(0, m, B)))
    return out


def _offsets_cm_block(Xc: np.ndarray, F: np.ndarray) -> np.ndarray:
    """The offsets of faces F (b, 3) for coordinate-major poses Xc (3, T, n), as (3, T, b): the
    operations of :func:`fourth_vertex_offsets_vm` in the same order, on contiguous (T, b) rows."""
    c = Xc[:, :, F[:, 0]]  # v1, then the cross product
    e1 = Xc[:, :, F[:, 1]]
    e2 = Xc[:, :, F[:, 2]]
    e1 -= c
    e2 -= c
    x1, y1, z1 = e1
    x2, y2, z2 = e2
    t = np.empty_like(x1)
    np.multiply(y1, z2, out=c[0])
    np.multiply(z1, y2, out=t)
    c[0] -= t
    np.multiply(z1, x2, out=c[1])
    np.multiply(x1, z2, out=t)
    c[1] -= t
    np.multiply(x1, y2, out=c[2])
    np.multiply(y1, x2, out=t)
    c[2] -= t
    with np.errstate(over="ignore", under="ignore"):
        n2 = c[0] * c[0]
        n2 += np.multiply(c[1], c[1], out=t)
        n2 += np.multiply(c[2], c[2], out=t)
    norm = np.sqrt(np.sqrt(n2))  # |c|^(1/2)
    scale = np.zeros_like(norm)
    np.divide(1.0, norm, out=scale, where=norm > 0)
    c *= scale
    if n2.size and not (n2.min() >= _TINY and n2.max() <= 1.0 / _TINY):  # a NaN fails both
        tt, f = np.nonzero(~((n2 >= _TINY) & (n2 <= 1.0 / _TINY)))  # out of range, zero or not finite
        c[:, tt, f] = rescaled_offsets(e1[:, tt, f].T, e2[:, tt, f].T).T
    return c


def fourth_vertex_offsets_cm(X: np.ndarray, F: np.ndarray, out: np.ndarray) -> np.ndarray:
    """:func:`fourth_vertex_offsets_vm` of ``vertex_major(X)`` for poses X (T, n, 3), written into
    ``out`` (m, 3, T); bit-identical to it.

    The poses are copied once coordinate-major, (3, T, n), and each block of ``_CM_VALUES / T``
    faces is computed on contiguous rows of that many values (in the vertex-major layout every
    numpy call runs over rows of only T values), on the module's threads, then written transposed
    into its rows of ``out``.
    """
    Xc = np.ascontiguousarray(X.transpose(2, 0, 1))
    B = max(64, _CM_VALUES // max(1, X.shape[0]))

    def job(s):
        out[s : s + B] = _offsets_cm_block(Xc, F[s : s + B]).transpose(2, 0, 1)

    starts = range(0, F.shape[0], B)
    if len(starts) > 1:
        list(pool().map(job, starts))
    elif F.shape[0]:
        job(0)
    return out


def runs(rows: np.ndarray, verts: np.ndarray) -> np.ndarray | None:
    """Maximal runs where both ``rows`` and ``verts`` step by one: (r, 3) int64 of (first row, first
    vertex, length), or None if there are more than :data:`MAX_RUNS`."""
    if rows.size == 0:
        return np.zeros((0, 3), np.int64)
    brk = np.flatnonzero((np.diff(rows) != 1) | (np.diff(verts) != 1)) + 1
    if brk.size >= MAX_RUNS:
        return None
    start = np.r_[0, brk]
    length = np.diff(np.r_[start, rows.size])
    return np.stack([rows[start], verts[start], length], axis=1).astype(np.int64)


def scatter_rows(out: np.ndarray, verts: np.ndarray, Y: np.ndarray, rows: np.ndarray, rn) -> None:
    """``out[verts] = Y[rows]``, by slice copies of the runs ``rn`` of :func:`runs` when it is not
    None (bit-identical: the same values are copied)."""
    if rn is None:
        out[verts] = Y[rows]
        return
    for r0, v0, length in rn:
        out[v0 : v0 + length] = Y[r0 : r0 + length]


def pose_major(Xt: np.ndarray, out: np.ndarray) -> bool:
    """Write (n, 3T) with columns c·T + t into ``out`` (T, n, 3); False if an entry is not finite.

    Equals ``out[...] = Xt.reshape(n, 3, T).transpose(2, 0, 1)`` followed by ``np.isfinite(Xt).all()``
    (bit-identical), block by block so that each block is checked while it is in cache.
    """
    T = out.shape[0]
    for i in range(0, Xt.shape[0], _TRANSPOSE_ROWS):
        blk = Xt[i : i + _TRANSPOSE_ROWS]
        if not np.isfinite(blk).all():
            return False
        out[:, i : i + _TRANSPOSE_ROWS, :] = blk.reshape(-1, 3, T).transpose(2, 0, 1)
    return True


def pose_major_runs(Y: np.ndarray, rn: np.ndarray, shift: np.ndarray, out: np.ndarray) -> bool:
    """Write the rows of Y (N, 3T) given by the runs ``rn`` of :func:`runs`, plus ``shift`` (3T,),
    pose-major into ``out`` (T, n, 3), the vertices outside the runs at ``0 + shift``; False if an
    entry is not finite.

    Equals (bit-identical) ``Xt = np.zeros((n, 3T))``, ``scatter_rows(Xt, ..., rn)``,
    ``Xt += shift``, ``pose_major(Xt, out)``, without the (n, 3T) intermediate: each block of a run
    is shifted, checked and transposed while it is in cache.
    """
    T, n = out.shape[0], out.shape[1]
    covered = np.zeros(n, bool)
    for r0, v0, length in rn:
        covered[v0 : v0 + length] = True
        for i in range(0, length, _TRANSPOSE_ROWS):
            k = min(_TRANSPOSE_ROWS, length - i)
            blk = Y[r0 + i : r0 + i + k] + shift
            if not np.isfinite(blk).all():
                return False
            out[:, v0 + i : v0 + i + k, :] = blk.reshape(k, 3, T).transpose(2, 0, 1)
    rest = np.flatnonzero(~covered)
    if rest.size:
        blk = np.zeros((rest.size, 3 * T)) + shift
        if not np.isfinite(blk).all():
            return False
        out[:, rest, :] = blk.reshape(rest.size, 3, T).transpose(2, 0, 1)
    return True
