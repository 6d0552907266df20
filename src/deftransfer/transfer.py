"""Deformation transfer: make the target perform the source's deformations (paper §4).

The system matrix depends only on the target rest mesh and the triangle correspondence, so
:class:`DeformationTransfer` assembles and factors it once; each batch of poses then costs one
sparse product for the right-hand side and one back-substitution. :func:`deformation_transfer`
wraps it for the one-call case. How it is solved is one :class:`~deftransfer.options.TransferOptions`
value, the per-region inputs one :class:`~deftransfer.options.Regions` value.

The set-up's steps live in :mod:`deftransfer._assembly` (the energy's pairs, the normal matrix, the
placement, the factor) and :mod:`deftransfer._terms` (weights, rest masks, rigid parts,
stabilisation, constraints, robust source gradients); the loops that make a batch fast
(vertex-major layout, threaded fourth vertices, chunks on threads, run-length scatter, blocked
transposition) in :mod:`deftransfer._kernels` and the compiled :mod:`deftransfer._native`.

References
----------
.. [1] R. W. Sumner and J. Popović, "Deformation Transfer for Triangle Meshes", ACM Transactions on
   Graphics 23(3) (SIGGRAPH 2004), §4, eq. 5-10.
.. [2] M. Botsch, R. Sumner, M. Pauly and M. Gross, "Deformation Transfer for Detail-Preserving
   Surface Editing", VMV 2006.
"""

from __future__ import annotations

import dataclasses
import time
from collections import OrderedDict
from dataclasses import dataclass, replace
from functools import partial

import numpy as np

from . import _assembly as asm
from . import _kernels as kn
from . import _native
from . import _terms as terms
from . import geometry as geo
from ._assembly import TransferSystem
from ._checks import InputError, as_index_pairs, as_mesh, as_poses, check_coordinate_range
from .linalg import check_backend
from .options import FORMULATIONS, UNMATCHED, WEIGHTINGS, Regions, RobustParams, TransferOptions

__all__ = [
    "FORMULATIONS",
    "WEIGHTINGS",
    "UNMATCHED",
    "RobustParams",
    "TransferOptions",
    "Regions",
    "TransferReport",
    "TransferSystem",
    "CallTimings",
    "DeformationTransfer",
    "deformation_transfer",
]

_FACTOR_CACHE_SIZE = 4
#: Bytes of right-hand sides per chunk of poses in :meth:`DeformationTransfer.transfer`.
_CHUNK_BYTES = 64 * 2**20
#: Chunks on threads only on systems up to this many unknowns (maintainers/design.md).
_PIPELINE_MAX_UNKNOWNS = 50_000
#: One pass for the scatter, placement shift and transposition of a batch where that applies.
_FUSED_FINISH = True
#: With the compiled kernels (:mod:`deftransfer._native`), on systems up to ``_PIPELINE_MAX_UNKNOWNS``
#: unknowns, a batch is cut into chunks of at most this many poses, as many chunks as a multiple of
#: the threads of :func:`_kernels.span_pool`, and each chunk runs its whole pipeline (right-hand
#: side, back-substitution, finish) on one of them (maintainers/design.md, `transfer._NATIVE_POSES`).
_NATIVE_POSES = 16


@dataclass(frozen=True)
class TransferReport:
    """What :class:`DeformationTransfer` found and did while setting up.

    Attributes
    ----------
    formulation, weighting, backend : str
        The choices in force (``backend``: the sparse Cholesky that holds the factor).
    n_pairs : int
        Triangle pairs given.
    n_energy_terms : int
        Pairs in the energy, after dropping degenerate faces and adding filled ones.
    n_degenerate_source, n_degenerate_target : int
        Zero-area or near-degenerate triangles (see :func:`geometry.degenerate_faces`), left out.
    n_dropped_pairs : int
        Given pairs left out because one of their triangles is degenerate.
    n_filled_faces : int
        Target triangles without a partner that take the partner of the nearest matched triangle.
    n_identity_faces : int
        Target triangles held to the identity: in a part of the mesh with no matched triangle at
        all, in a region without a counterpart (``unmatched``), or touching a rest mask.
    n_held_vertices : int
        Target vertices held at their rest position (inside regions, on rest masks, pinned).
    n_components : int
        Connected components of the target (through shared vertices) in the energy; each has its
        own translation, fixed as described in :class:`DeformationTransfer`.
    n_isolated_vertices : int
        Target vertices on no non-degenerate face: moved by the mean source displacement.
    n_unknowns : int
        Size of the assembled system (before anchoring).
    factor_s : float
        Setup time in seconds: assembly plus factorization.
    assembly_s : float
        The part of ``factor_s`` before the factorization (checks, fill, assembly, placement).
    kernels : str
        ``"native"`` when the per-pose work runs in the compiled kernels (:mod:`deftransfer._native`),
        ``"numpy"`` when it runs in numpy and the backend's own solve.
    """

    formulation: str
    weighting: str
    backend: str
    n_pairs: int
    n_energy_terms: int
    n_degenerate_source: int
    n_degenerate_target: int
    n_dropped_pairs: int
    n_filled_faces: int
    n_identity_faces: int
    n_components: int
    n_held_vertices: int
    n_isolated_vertices: int
    n_unknowns: int
    factor_s: float
    assembly_s: float = 0.0
    kernels: str = "numpy"


@dataclass(frozen=True)
class CallTimings:
    """Where the time of one :meth:`DeformationTransfer.transfer` call went.

    ``total_s`` is the call's wall time; the parts are summed over the call's chunks of poses, which
    may run on several threads at once, so on a batch they can add up to more than ``total_s``.

    Attributes
    ----------
    n_poses : int
    total_s : float
    stack_s : float
        The stacked source poses and their fourth-vertex offsets.
    rhs_s : float
        The right-hand sides (with the robust and rigid corrections), after the stacking.
    solve_s : float
        The back-substitutions.
    finish_s : float
        The scatter to the target's vertices, the placement of each component, the output.
    """

    n_poses: int = 0
    total_s: float = 0.0
    stack_s: float = 0.0
    rhs_s: float = 0.0
    solve_s: float = 0.0
    finish_s: float = 0.0


def _split_changes(options, regions, changes: dict) -> tuple[TransferOptions, Regions]:
    """``options`` and ``regions`` with the fields named in ``changes`` replaced."""
    opts = TransferOptions() if options is None else options
    regs = Regions() if regions is None else regions
    if not isinstance(opts, TransferOptions):
        raise InputError(f"options should be a TransferOptions, got {type(opts).__name__}")
    if not isinstance(regs, Regions):
        raise InputError(f"regions should be a Regions, got {type(regs).__name__}")
    names = {f.name for f in dataclasses.fields(TransferOptions)}
    region_names = {f.name for f in dataclasses.fields(Regions)}
    unknown = sorted(set(changes) - names - region_names)
    if unknown:
        raise InputError(
            f"unknown option(s) {', '.join(unknown)}: TransferOptions has {', '.join(sorted(names))}; "
            f"Regions has {', '.join(sorted(region_names))}"
        )
    o = {k: v for k, v in changes.items() if k in names}
    r = {k: v for k, v in changes.items() if k in region_names}
    return (replace(opts, **o) if o else opts), (replace(regs, **r) if r else regs)


class DeformationTransfer:
    """Factor-once deformation transfer from a source mesh to a target mesh.

    Parameters
    ----------
    V_src : (n_s, 3) float64
        Source rest pose.
    F_src : (m_s, 3) int64
        Source triangles (every source pose shares them).
    V_tgt : (n_t, 3) float64
        Target rest pose.
    F_tgt : (m_t, 3) int64
        Target triangles.
    pairs : (k, 2) int64
        Triangle correspondence: rows (source face, target face). A face may appear in many pairs.
    options : TransferOptions, optional
        How to solve (formulation, weighting, backend, unmatched triangles, robust gradients).
    regions : Regions, optional
        Weights, rest mask, rigid parts, pins, stabilisation set, as arrays (files are read by
        :func:`deftransfer.io.read_regions`).
    **changes
        Fields of :class:`TransferOptions` or :class:`Regions` that replace those of ``options`` and
        ``regions``: ``DeformationTransfer(..., formulation="paper")``.

    Attributes
    ----------
    options : TransferOptions
    regions : Regions
    report : TransferReport
        What was found and done during setup (degenerate faces, filled faces, components, timings).
    system : TransferSystem
        The assembled normal matrix, right-hand-side operator and unknowns.
    pairs : (k, 2) int64
        The energy's terms: (source face, or m_s for the identity, target face).
    last_replaced : (T,) int64
        Per pose of the last :meth:`transfer` call: source gradients replaced as implausible.
    last_timings : CallTimings
        Where the time of the last :meth:`transfer` call went.

    Notes
    -----
    For each pair (s, t) the source deformation gradient is ``S_s = Ṽ_s V_s⁻¹`` with the frame
    ``V = [v2 − v1, v3 − v1, v4 − v1]`` and ``v4 = v1 + (v2−v1)×(v3−v1)/sqrt(|(v2−v1)×(v3−v1)|)``.
    The target's deformed vertices minimise (Sumner & Popović 2004, eq. 9)

    .. math:: E(x) = \\sum_{(s,t)} w_{st} \\lVert S_s - T_t(x) \\rVert_F^2,

    with ``T_t = T̃_t V_t⁻¹`` linear in the unknowns. The normal equations ``AᵀA x = Aᵀ c`` share one
    matrix for x, y and z, so it is factored once (sparse Cholesky) and every pose, or a batch of
    poses, costs one back-substitution with 3·T right-hand sides. The *paper* formulation's unknowns
    are the target vertices and one fourth vertex per matched target triangle; the *gradient*
    formulation (Botsch et al. 2006) eliminates the fourth vertex (at the optimum ``T_t n = S_s n``),
    leaving the in-plane gradient of the piecewise-linear target against ``S_s``: with equal weights
    the same vertices to round-off, with ``n_t`` instead of ``n_t + m_t`` unknowns. The right-hand
    side is linear in the source pose: ``Aᵀ c = B_x X + B_e E + b_0`` (:func:`_assembly.assemble`).

    **Global position.** The energy fixes each connected component of the target only up to a
    translation. Each component is solved with its lowest-index vertex anchored, then translated so
    that the mean displacement of the centroids of its matched target triangles equals the mean
    displacement of the centroids of the source triangles they are matched to. The rest pose
    therefore returns the target rest pose exactly, and self-transfer returns the source pose. A
    component with a positional constraint (a pin, a held vertex) is placed by it instead.

    Examples
    --------
    >>> import numpy as np
    >>> V = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]])
    >>> F = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])
    >>> pairs = np.stack([np.arange(4), np.arange(4)], axis=1)
    >>> dt = DeformationTransfer(V, F, V, F, pairs, formulation="paper")
    >>> np.allclose(dt.transfer(2.0 * V + 1.0), 2.0 * V + 1.0)
    True
    """

    def __init__(self, V_src, F_src, V_tgt, F_tgt, pairs, options=None, regions=None, **changes):
        t0 = time.perf_counter()
        self.options, self.regions = _split_changes(options, regions, changes)
        given = self._set_meshes(V_src, F_src, V_tgt, F_tgt, pairs)
        P, deg_s, deg_t, n_dropped = asm.usable_pairs(self.V_src, self.F_src, self.V_tgt, self.F_tgt, given)
        extra = self._set_up_regions(P, deg_t)
        Vinv_src = geo.inverse_frames(self.V_src, self.F_src, deg_s)  # for the assembly and the robust check
        self._assemble(Vinv_src, deg_t)
        self._set_up_source_terms(deg_s, Vinv_src)
        t1 = time.perf_counter()
        base = self._factor_for(self._held)  # the factor of a plain transfer, now
        _native.load()
        self._system = replace(self._system, free=base.free_rows)
        self.report = _make_report(self, given, extra, deg_s, deg_t, n_dropped, base, t0, t1)

    # -- set-up, step by step ---------------------------------------------------------------------
    def _set_meshes(self, V_src, F_src, V_tgt, F_tgt, pairs) -> np.ndarray:
        """Check and keep the meshes; the given pairs, checked, (k, 2) int64."""
        V_src, F_src = as_mesh(V_src, F_src, "source")
        V_tgt, F_tgt = as_mesh(V_tgt, F_tgt, "target")
        check_coordinate_range(V_src, "source")
        check_coordinate_range(V_tgt, "target")
        check_backend(self.options.backend)  # before the assembly: a missing backend fails at once
        self._terms = terms.region_terms(self.regions, F_tgt, V_src.shape[0], V_tgt.shape[0])
        given = as_index_pairs(pairs, F_src.shape[0], F_tgt.shape[0], "pairs", ("source face", "target face"))
        self.V_src, self.F_src, self.V_tgt, self.F_tgt = V_src, F_src, V_tgt, F_tgt
        self._F64 = np.array(F_src, dtype=np.int64)  # writable: the compiled kernels' one type
        return given

    def _set_up_regions(self, P, deg_t) -> np.ndarray:
        """The energy's pairs (unmatched triangles and the rest mask by their policy), the target's
        components and the vertices held at rest; the pairs added for unmatched triangles."""
        opts, rt, m_s, n_t = self.options, self._terms, self.F_src.shape[0], self.V_tgt.shape[0]
        pairs, extra = asm.energy_pairs(
            self.V_tgt, self.F_tgt, P, deg_t, m_s, opts.unmatched, opts.region_depth
        )
        if rt.rest_vertices is not None:
            pairs = asm.rest_faces(pairs, self.F_tgt, rt.rest_vertices, deg_t, m_s)
        self.pairs = pairs
        self._n_comp, label = asm.components(self.F_tgt, n_t, pairs, deg_t, opts.unmatched)
        self._label = np.ascontiguousarray(label, dtype=np.int64)
        terms.check_in_energy(rt.rest_vertices, self._label, "regions.rest_mask")
        terms.check_in_energy(rt.pins, self._label, "regions.pin")
        held = asm.held_vertices(self.F_tgt, pairs, m_s, self._label, rt.rest_vertices, opts.hold_regions)
        self._held = np.union1d(held, rt.pins).astype(np.int64)
        return extra

    def _assemble(self, Vinv_src, deg_t) -> None:
        """The normal matrix and right-hand-side operator, the placement, the anchors."""
        opts = self.options
        args = (self.V_src, self.F_src, self.V_tgt, self.F_tgt, self.pairs, self._label, Vinv_src, deg_t)
        self._system = asm.assemble(*args, opts.formulation, opts.weighting, self._terms.face_weights)
        pl = asm.placement(
            self.V_src, self.F_src, self.V_tgt, self.F_tgt, self.pairs, self._label, self._n_comp
        )
        self._verts = np.flatnonzero(self._label >= 0)  # target vertices that are unknowns
        self._isolated = np.flatnonzero(self._label < 0)  # target vertices on no usable triangle
        self._layout = asm.Layout(
            self.V_tgt, self.V_src.shape[0], self._label, self._n_comp, self._verts, self._isolated, pl
        )
        self._anchors = asm.anchors(self._label, self._system.unknowns)
        self._factors = OrderedDict()

    def _set_up_source_terms(self, deg_s, Vinv_src) -> None:
        """The robust source gradients, the stabilisation and the rigid parts."""
        opts, rt = self.options, self._terms
        self._robust = None
        if opts.robust:
            self._robust = terms.robust_setup(self.V_src, self.F_src, deg_s, Vinv_src, opts.robust_params)
            kn.pool().submit(self._robust.nb)  # the ring table, built beside the rest of the set-up
        self._stabilize = rt.stabilize
        self._rigid = terms.rigid_setup(self.V_src, self.F_src, Vinv_src, self.pairs, rt.rigid_faces)
        self.last_replaced = np.zeros(0, np.int64)
        self.last_timings = CallTimings()

    @property
    def system(self) -> TransferSystem:
        """The assembled system (see :class:`TransferSystem`)."""
        return self._system

    @property
    def formulation(self) -> str:
        return self.options.formulation

    @property
    def weighting(self) -> str:
        return self.options.weighting

    @property
    def backend(self) -> str:
        """The sparse Cholesky backend in use."""
        return self.report.backend

    def _factor_for(self, fixed_verts: np.ndarray) -> asm.Factor:
        """The factor with the anchors and the given constrained vertices eliminated (cached)."""
        key = fixed_verts.tobytes()
        if key in self._factors:
            self._factors.move_to_end(key)
            return self._factors[key]
        args = (self._system, self._label, self._n_comp, self._anchors, fixed_verts, self.options.backend)
        entry = asm.factor(*args)
        pl = self._layout.placement
        entry = entry._replace(Mtgt_y=asm.on_rows(pl.Mtgt, entry.y_verts, entry.y_rows, entry.B))
        if _native.enabled():
            perm = entry.fac.ordering()  # the compiled solve works in place on the factor's rows
            entry = entry._replace(native=asm.native_arrays(entry, self._system, self.V_tgt.shape[0], perm))
        self._factors[key] = entry
        if len(self._factors) > _FACTOR_CACHE_SIZE:
            self._factors.popitem(last=False)
        return entry

    # -- per batch -------------------------------------------------------------------------------
    def rhs(self, X: np.ndarray) -> np.ndarray:
        """Right-hand sides of the anchored system for source poses X (T, n_s, 3).

        Returns
        -------
        (N_f, 3T) float64
            ``B [X; E] + b_0`` on the :attr:`TransferSystem.free` unknowns; column ``c·T + t`` is
            coordinate c of pose t. :meth:`solve` solves it.
        """
        X, _ = as_poses(X, self.V_src.shape[0], "X")
        f = self._factor_for(self._held)
        nat = asm.live_native(f)
        R = asm.rhs(self._stacked(X), f.B, f.b0, nat)
        if nat is not None and nat.perm is not None:
            R[nat.perm] = R.copy()  # computed on the factor's rows: back to the free rows' order
        if self._held.size:  # held vertices are known: their coupling moves to the right-hand side
            R -= f.Kfc @ np.tile(self.V_tgt[self._held], (1, X.shape[0]))
        return R

    def solve(self, R: np.ndarray) -> np.ndarray:
        """The anchored system's solution for right-hand sides R (N_f, k) from :meth:`rhs`."""
        return self._factor_for(self._held).fac.solve(R)

    def transfer(self, V_src_def, constraints=None) -> np.ndarray:
        """Transfer one source pose (n_s, 3) or a batch (T, n_s, 3) onto the target.

        Parameters
        ----------
        V_src_def : (n_s, 3) or (T, n_s, 3) float64
            Deformed source pose(s), with the source rest pose's faces.
        constraints : tuple (idx, pos), optional
            Hard positional constraints: target vertex indices idx (c,) and their positions pos,
            (c, 3) for every pose or (T, c, 3) per pose. The factor is cached per set of indices.

        Returns
        -------
        (n_t, 3) or (T, n_t, 3) float64
            The deformed target, with the target's faces.

        Raises
        ------
        InputError
            Bad shapes, NaN input, bad constraints.

        Notes
        -----
        Per chunk of poses: the stacked source ``[X; E]``, one sparse product ``R = B [X; E] + b_0``
        (minus the constrained vertices' coupling ``K_fc P``), one back-substitution ``K_ff Y = R``,
        then the scatter to the target's vertices and the placement of each component. Chunks keep
        the right-hand sides within ~64 MB. On small systems, with the compiled kernels, the batch is
        cut into chunks of at most 16 poses, as many as a multiple of the usable CPUs, each chunk's
        whole pipeline on one thread; otherwise the chunks run one after the other. With a
        simplicial factor a pose's result does not depend on its chunk, bit for bit.
        """
        t0 = time.perf_counter()
        X, single = as_poses(V_src_def, self.V_src.shape[0], "V_src_def")
        check_coordinate_range(X, "V_src_def")
        if self._stabilize is not None:
            X = terms.stabilized(X, self.V_src, self._stabilize)
        T = X.shape[0]
        idx, pos = np.zeros(0, np.int64), None
        if constraints is not None:
            idx, pos = terms.check_constraints(constraints, T, self.V_tgt.shape[0], self._label)
        idx, pos = terms.with_held(self._held, self.V_tgt, idx, pos, T)
        f = self._factor_for(idx)
        self.last_replaced = np.zeros(T, np.int64)
        out = np.empty((T, self.V_tgt.shape[0], 3))
        parts: list = []  # (stage, seconds) of every chunk
        prepare, finish = partial(self._prepare, X, f, idx, pos, parts), partial(self._finish, f, idx, out)
        _run_chunks(T, self.V_tgt.shape[0], self._system.n_unknowns, prepare, f, finish, parts)
        sums = {k: sum(s for n, s in parts if n == k) for k in ("stack", "rhs", "solve", "finish")}
        self.last_timings = CallTimings(T, time.perf_counter() - t0, *sums.values())
        return out[0] if single else out

    def _prepare(self, X, f, idx, pos, parts, span):
        """The right-hand sides of the poses ``X[a:b]``: ``((XE, P), R)`` with the stacked source XE
        and the constrained positions P (vertex-major, (c, 3T)), both needed by :meth:`_finish`."""
        a, b = span
        t0 = time.perf_counter()
        XE, A = self._stacked(X[a:b], ratio=True)
        t1 = time.perf_counter()
        nat = asm.live_native(f)
        R = asm.rhs(XE, f.B, f.b0, nat)  # on the rows of the solution order (see NativeArrays)
        AtW, Kfc = (nat.AtW, nat.Kfc) if nat is not None else (f.AtW, f.Kfc)
        if self._robust is not None:
            skip = None if self._rigid is None else self._rigid.in_part
            self.last_replaced[a:b] = terms.robust_correction(self._robust, XE, self.pairs, AtW, R, skip, A)
        if self._rigid is not None:
            terms.rigid_correction(self._rigid, XE, AtW(), R)
        P = None
        if idx.size:
            P = kn.vertex_major(pos[a:b]).reshape(idx.size, 3 * (b - a))
            R -= Kfc @ P
        parts += [("stack", t1 - t0), ("rhs", time.perf_counter() - t1)]
        return (XE, P), R

    def _finish(self, f, idx, out, span, state, Y) -> None:
        """Write the target poses of ``span`` into ``out`` (:func:`_assembly.finish`)."""
        asm.finish(self._layout, f, idx, out, span, state, Y, _FUSED_FINISH)

    def _stacked(self, X: np.ndarray, ratio: bool = False):
        """``[X; E]`` for poses X (T, n_s, 3) (:func:`_stacked`)."""
        return _stacked(X, self.F_src, self._F64, self._robust, ratio)


def _make_report(
    dt: DeformationTransfer, given, extra, deg_s, deg_t, n_dropped, base, t0, t1
) -> TransferReport:
    """The set-up's :class:`TransferReport`."""
    m_s = dt.F_src.shape[0]
    return TransferReport(
        formulation=dt.options.formulation,
        weighting=dt.options.weighting,
        backend=base.fac.backend,
        n_pairs=int(given.shape[0]),
        n_energy_terms=int(dt.pairs.shape[0]),
        n_degenerate_source=int(deg_s.sum()),
        n_degenerate_target=int(deg_t.sum()),
        n_dropped_pairs=n_dropped,
        n_filled_faces=int(np.sum(extra[:, 0] < m_s)),
        n_identity_faces=int(np.sum(dt.pairs[:, 0] == m_s)),
        n_components=int(dt._n_comp),
        n_held_vertices=int(dt._held.size),
        n_isolated_vertices=int(dt.V_tgt.shape[0] - dt._verts.size),
        n_unknowns=dt._system.n_unknowns,
        factor_s=time.perf_counter() - t0,
        assembly_s=t1 - t0,
        kernels="native" if base.native is not None and _native.kernels() is not None else "numpy",
    )


def _run_chunks(T: int, n_t: int, n_unknowns: int, prepare, f, finish, parts: list) -> None:
    """Cut the batch into chunks and run each one's right-hand side, solve and finish."""
    chunk = _chunk_poses(n_t, n_unknowns)
    spans = [(s, min(s + chunk, T)) for s in range(0, T, chunk)]
    workers = kn.span_pool()._max_workers
    small = n_unknowns <= _PIPELINE_MAX_UNKNOWNS
    nat = asm.live_native(f)
    if nat is not None and nat.perm is not None:
        solve1 = solve = f.fac.solve_ordered  # the right-hand sides are on the factor's rows
    else:
        solve, solve1 = f.fac.solve, partial(f.fac.solve, split=False)
    solve, solve1 = _timed(solve, "solve", parts), _timed(solve1, "solve", parts)
    finish = _timed(finish, "finish", parts)
    if nat is not None and T > 1 and small:
        # Each chunk's whole pipeline on one thread, as many chunks at once as there are threads
        # (one after the other where the process may use one CPU only).
        n_spans = workers * -(-T // (workers * _NATIVE_POSES))
        step = -(-T // n_spans)
        spans = [(s, min(s + step, T)) for s in range(0, T, step)]

        def run(span):
            state, R = prepare(span)
            finish(span, state, solve1(R))

        if workers > 1:
            list(kn.span_pool().map(run, spans))
        else:
            for span in spans:
                run(span)
    else:
        for span in spans:
            state, R = prepare(span)
            finish(span, state, solve(R))


def _stacked(X: np.ndarray, F_src: np.ndarray, F64: np.ndarray, robust, ratio: bool = False):
    """``[X; E]`` for poses X (T, n_s, 3): the vertices and the fourth-vertex offsets of the
    source triangles, vertex-major, in one (n_s + m_s, 3, T) array (columns c·T + t). With
    ``ratio``, ``(XE, A)`` where A (T, m_s) is the robust check's area ratio ``|e|² / da0``
    when the compiled kernel computed it on the way, else None."""
    n_s, m_s, T = X.shape[1], F_src.shape[0], X.shape[0]
    XE = np.empty((n_s + m_s, 3, T))
    kern = _native.kernels()
    if kern is not None:
        A = np.empty((T, m_s)) if ratio and robust is not None else None
        da0 = None if A is None else robust.da0
        # Bit-identical to the numpy path, which redoes the offsets if any (face, pose) needs
        # edges rescaled (|c|² out of range, or not finite).
        if not kern.stack(np.ascontiguousarray(X), F64, XE, da0, A):
            return (XE, A) if ratio else XE
    else:
        XE[:n_s] = X.transpose(1, 2, 0)
    kn.fourth_vertex_offsets_cm(X, F_src, out=XE[n_s:])
    return (XE, None) if ratio else XE


def _timed(fn, stage: str, parts: list):
    """``fn`` with its wall time appended to ``parts`` as ``(stage, seconds)``."""

    def run(*args):
        t = time.perf_counter()
        try:
            return fn(*args)
        finally:
            parts.append((stage, time.perf_counter() - t))

    return run


def _chunk_poses(n_t: int, n_unknowns: int) -> int:
    """Poses per chunk that keep a chunk's right-hand sides within ``_CHUNK_BYTES`` (at least one)."""
    return max(1, _CHUNK_BYTES // (24 * max(n_t, n_unknowns)))


def deformation_transfer(V_src, F_src, V_tgt, F_tgt, pairs, V_src_def, options=None, regions=None, **changes):
    """One call: set up a :class:`DeformationTransfer` and transfer ``V_src_def`` (one pose or a batch).

    ``options``, ``regions`` and ``**changes`` as for :class:`DeformationTransfer`; a
    ``constraints`` keyword goes to :meth:`DeformationTransfer.transfer`.

    Examples
    --------
    >>> import numpy as np
    >>> V = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]])
    >>> F = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])
    >>> P = np.c_[np.arange(4), np.arange(4)]
    >>> np.allclose(deformation_transfer(V, F, V, F, P, V + 5.0), V + 5.0)
    True
    """
    constraints = changes.pop("constraints", None)
    dt = DeformationTransfer(V_src, F_src, V_tgt, F_tgt, pairs, options, regions, **changes)
    return dt.transfer(V_src_def, constraints)
