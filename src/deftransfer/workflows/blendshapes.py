"""``deftransfer blendshapes``: a named blendshape set (a folder of meshes, glTF morph targets, USD
blend shapes) transferred in one batch into the target's set."""

from __future__ import annotations

import os
import time
from pathlib import Path
from typing import Any

import numpy as np

from .. import geometry as geo
from ..errors import InputError
from ..options import OutputOptions, Regions, TransferOptions
from ..utils import peak_rss_mib
from .common import Log, quiet, say_replaced, sequence_meta, solver_for

#: Largest distance (÷ the bounding-box diagonal) between a set's neutral and the correspondence's
#: source rest pose, on top of float32 rounding (glTF and USD store float32).
NEUTRAL_TOL = 1e-6


def _check_neutral(bset, corr, shown: str) -> None:
    """The set's neutral must be the correspondence's source rest pose: counts, faces, positions."""
    n, m = corr.V_src.shape[0], corr.F_src.shape[0]
    ref = "the correspondence's source rest pose"
    if bset.neutral.shape[0] != n:
        raise InputError(f"{shown}: the neutral has {bset.neutral.shape[0]} vertices but {ref} has {n}")
    if bset.F.shape[0] != m:
        raise InputError(f"{shown}: the neutral has {bset.F.shape[0]} faces but {ref} has {m}")
    diff = (bset.F != corr.F_src).any(axis=1)
    if diff.any():
        i = int(np.argmax(diff))
        raise InputError(
            f"{shown}: neutral face {i} is {tuple(bset.F[i].tolist())} but {ref} has {tuple(corr.F_src[i].tolist())}"
        )
    d = np.linalg.norm(bset.neutral - corr.V_src, axis=1)
    diag = geo.bounding_box_diagonal(corr.V_src)
    # float32 storage moves a coordinate by up to 2^-24 of its size, however far from the origin it is
    if d.max() > NEUTRAL_TOL * diag + 4 * 2.0**-24 * np.abs(corr.V_src).max():
        i = int(np.argmax(d))
        m = geo.match_axes(corr.V_src, bset.neutral)
        if m is not None:
            raise InputError(
                f"{shown}: the neutral is {ref} {m.words}, {m.mapping}; pass --axes auto to convert "
                "(the output set is written in the input set's axes)"
            )
        raise InputError(
            f"{shown}: the neutral is not {ref}: vertex {i} is {d[i] / diag:.3g} of the diagonal away "
            f"(more than {NEUTRAL_TOL:g})"
        )


def _axes_rotation(bset, corr, axes: str | None, shown: str) -> tuple[np.ndarray | None, str]:
    """``(R, words)``: the signed permutation with ``V_corr = V_set @ R.T`` that ``axes`` asks for, and
    what it does in words (``(None, "")``: the set is taken as it is).

    ``axes`` is ``"auto"`` (the exchange of axes :func:`deftransfer.geometry.match_axes` finds between
    the correspondence's source rest pose and the set's neutral; refused when none fits) or
    ``"A:B"``, the set's up axis and the correspondence's (``"Y:Z"``: a Y-up set, a Z-up
    correspondence; :func:`deftransfer.geometry.up_axis_rotation`).
    """
    if axes is None:
        return None, ""
    if axes.strip().lower() == "auto":
        if bset.neutral.shape != corr.V_src.shape:
            return None, ""  # _check_neutral names the count
        m = geo.match_axes(corr.V_src, bset.neutral)
        if m is None:
            raise InputError(
                f"{shown}: --axes auto: the neutral is not the correspondence's source rest pose under "
                "any exchange of axes (quarter turns, swaps, mirrors)"
            )
        return m.R.T, f"the neutral was {m.words} ({m.mapping})"
    parts = [p.strip() for p in axes.split(":")]
    if len(parts) != 2:
        raise InputError(
            f"--axes: expected 'auto' or the set's and the correspondence's up axes as A:B, got {axes!r}"
        )
    return geo.up_axis_rotation(*parts), f"from {parts[0].upper()}-up to {parts[1].upper()}-up"


def _in_axes(bset, R: np.ndarray | None):
    """The set with its neutral and shapes turned by ``V @ R.T`` (R orthogonal; None: unchanged)."""
    from ..io.sequences import BlendshapeSet

    if R is None:
        return bset
    return BlendshapeSet(bset.neutral @ R.T, bset.F, bset.deltas @ R.T, bset.names, bset.meta)


def _check_set_output(out: Path, correspondence, source_set, overwrite: bool) -> bool:
    """Check the output set before any work; False when a one-file output exists and is kept."""
    from ..io import check_output_path
    from ..io.sequences import output_kind, set_kind

    if set_kind(out) != "folder":
        check_output_path(out, inputs=(correspondence, source_set), kind=output_kind(out))
        return overwrite or not out.exists()
    if os.path.realpath(out) == os.path.realpath(source_set):
        raise InputError(f"cannot write {out}: it is also the input set; choose another output")
    if out.exists() and not out.is_dir():
        raise InputError(f"cannot write blendshape set {out}: it exists and is not a folder")
    return True


def blendshapes_files(
    correspondence: str | os.PathLike,
    source_set: str | os.PathLike,
    output: str | os.PathLike,
    *,
    options: TransferOptions | None = None,
    regions: Regions | None = None,
    output_options: OutputOptions | None = None,
    neutral: str = "neutral",
    axes: str | None = None,
    stats_path: str | os.PathLike | None = None,
    log: Log | None = None,
) -> dict:
    """``deftransfer blendshapes``: a source blendshape set → the target's set, in one batch.

    Parameters
    ----------
    correspondence : path
        From ``deftransfer correspond``.
    source_set : path
        A folder of meshes, a ``.glb`` / ``.gltf`` or a USD file
        (:func:`deftransfer.io.sequences.read_blendshapes`); its neutral must be the correspondence's
        source rest pose (same vertex count and faces, positions within :data:`NEUTRAL_TOL` × diagonal).
    output : path
        The target set; its extension chooses the format (a folder without one). A one-file output is
        complete or absent and kept if it exists, unless ``overwrite``; a folder's existing files are
        kept unless ``overwrite``.
    options, regions : TransferOptions, Regions, optional
        As for :func:`~deftransfer.workflows.transfer.transfer_pose_files`.
    output_options : OutputOptions, optional
        ``format`` (folder output), ``normals``, ``overwrite``, ``sparse_tol`` (USD output: see
        :func:`deftransfer.io.usd.write_usd_blendshapes`).
    neutral : str
        For a source folder: the neutral's file name or stem.
    axes : str, optional
        A set whose axes differ from the correspondence's (a set exported with another up axis):
        ``"auto"`` converts by the exchange of axes that brings its neutral onto the source rest
        pose, ``"A:B"`` from up axis A (the set's) to B (the correspondence's). The output set is
        written in the input set's axes. Default: the set is taken as it is.
    stats_path : path, optional
    log : callable, optional

    Returns
    -------
    dict
        Timings (``read_s``, ``factor_s``, ``solve_s``, ``write_s``), counts, what was written,
        ``replaced`` (shape name → source gradients replaced by the robust check).

    Notes
    -----
    Shape k of the source, ``V_src + D_k``, is transferred as a pose; the target's shape is
    ``V_tgt + (DT(V_src + D_k) − V_tgt)``, the neutral written is the correspondence's target rest.
    """
    from ..io import check_output_path, load_correspondence, write_json
    from ..io.sequences import DEFAULT_SPARSE_TOL, BlendshapeSet, read_blendshapes, write_blendshapes

    say, out, options = log or quiet, Path(output), options or TransferOptions()
    wo = output_options or OutputOptions()
    if stats_path:
        check_output_path(stats_path, inputs=(correspondence, source_set), kind="json")
    corr = load_correspondence(correspondence)
    stats: dict[str, Any] = {
        "output": str(out),
        "formulation": options.formulation,
        "weighting": options.weighting,
    }
    if not _check_set_output(out, correspondence, source_set, wo.overwrite):
        say(f"{out} exists already: skipping (use --overwrite to replace it)")
        return {**stats, "n_shapes": 0, "n_skipped": 1}
    t = time.perf_counter()
    src = read_blendshapes(source_set, neutral=neutral)
    R, words = _axes_rotation(src, corr, axes, os.fspath(source_set))
    src = _in_axes(src, R)
    _check_neutral(src, corr, os.fspath(source_set))
    if R is not None:
        say(f"{source_set}: converted to the correspondence's axes: {words}; the output keeps the set's axes")
    read_s = time.perf_counter() - t
    dt = solver_for(corr, options, regions, say)
    t = time.perf_counter()
    Y = dt.transfer(corr.V_src + src.deltas)
    solve_s = time.perf_counter() - t
    replaced = {n: say_replaced(say, n, int(r)) for n, r in zip(src.names, dt.last_replaced)}
    if options.robust and not any(replaced.values()):
        say("robust check: no source gradient replaced")
    meta = sequence_meta(corr, [source_set], options)
    tgt = _in_axes(
        BlendshapeSet(corr.V_tgt, corr.F_tgt, Y - corr.V_tgt, src.names, meta), None if R is None else R.T
    )
    t = time.perf_counter()
    tol = DEFAULT_SPARSE_TOL if wo.sparse_tol is None else wo.sparse_tol
    written = write_blendshapes(
        out, tgt, sparse_tol=tol, ext=wo.format, overwrite=wo.overwrite, normals=wo.normals
    )
    stats.update(n_shapes=len(src.names), names=src.names, read_s=read_s, factor_s=dt.report.factor_s)
    stats.update(solve_s=solve_s, write_s=time.perf_counter() - t, backend=dt.report.backend)
    stats.update(written=written, replaced=replaced, peak_rss_mib=peak_rss_mib())
    say(f"transferred {len(src.names)} shapes in one batch ({solve_s:.3f} s); wrote {out}")
    if stats_path:
        write_json(stats_path, stats)
    return stats
