"""What the workflows and batch jobs share: the progress log, pose files read against a
correspondence, the outputs planned and checked before any work, the factored solver of a stored
correspondence reported in one line, the provenance of one-file outputs."""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from .._checks import check_coordinate_range, check_pose_scale
from ..errors import InputError
from ..io._atomic import check_destination, name_max
from ..options import Regions, TransferOptions

Log = Callable[[str], None]


def quiet(_msg: str) -> None:
    """The default ``log``: say nothing."""


def read_checked_poses(paths, corr) -> np.ndarray:
    """Read pose files against the correspondence's source mesh; check every coordinate's range."""
    from ..io import read_poses

    X = read_poses(paths, corr.V_src, corr.F_src)
    for p, Xi in zip(paths, X):
        check_coordinate_range(Xi, str(p))
    check_pose_scale(X, corr.V_src, [str(p) for p in paths])
    return X


def plan_outputs(
    corr,
    pose_paths: list[Path],
    out_dir: Path,
    ext: str,
    inputs: Sequence = (),
    names: Sequence[str] | None = None,
) -> list[Path]:
    """``out_dir/<name>.<ext>`` for every pose, refusing collisions, non-files, links, devices, names
    too long for the file system and inputs (the poses, the correspondence file and ``inputs``).

    The names are the pose files' stems, or ``names`` (the frames of sequence files)."""
    labels = list(pose_paths) if names is None else list(names)
    outputs = [out_dir / f"{Path(p).stem if names is None else p}.{ext}" for p in labels]
    seen: dict = {}
    for p, o in zip(labels, outputs):
        if o in seen:
            raise InputError(f"{p} and {seen[o]} would both be written to {o}: pose file names must differ")
        seen[o] = p
    if out_dir.exists() and not out_dir.is_dir():
        raise InputError(f"output folder {out_dir} exists and is not a folder")
    for o in outputs:
        if o.is_dir() or (o.exists() and not o.is_file()):
            raise InputError(f"{o} exists and is not a file; refusing to replace it")
    read = read_paths(corr, pose_paths, inputs)
    for o in outputs:
        if os.path.realpath(o) in read:
            raise InputError(
                f"{o} would overwrite the input {read[os.path.realpath(o)]}; choose another output folder"
            )
        check_destination(o)  # no link, device or FIFO, wherever it points
    if outputs:
        limit = name_max(next((a for a in (out_dir, *out_dir.parents) if a.is_dir()), Path(".")))
        too_long = next((o for o in outputs if len(os.fsencode(o.name)) > limit), None)
        if too_long is not None:
            raise InputError(
                f"cannot write {too_long}: its name is {len(os.fsencode(too_long.name))} bytes, "
                f"more than the {limit} the file system allows"
            )
    return outputs


def read_paths(corr, pose_paths: Sequence, inputs: Sequence) -> dict:
    """Every file a transfer reads, by real path: the poses, ``inputs`` and the correspondence."""
    read = {os.path.realpath(p): p for p in [*pose_paths, *inputs] if p is not None}
    if getattr(corr, "path", None):
        read[os.path.realpath(corr.path)] = corr.path
    return read


def check_stats_path(stats_path, out_dir: Path, outputs: Sequence[Path], read: dict | None = None) -> None:
    """The statistics file may be neither the output folder, nor one of the outputs, nor a file read."""
    real = os.path.realpath(stats_path)
    if real == os.path.realpath(out_dir):
        raise InputError(f"cannot write {stats_path}: it is the output folder; choose another name")
    clash = {os.path.realpath(o): o for o in outputs}.get(real)
    if clash is not None:
        raise InputError(
            f"cannot write {stats_path}: a transferred pose is written there ({clash}); choose another name"
        )
    if read and real in read:
        raise InputError(
            f"cannot write {stats_path}: it is also an input ({read[real]}); choose another name"
        )


def say_replaced(say: Log, name: str, n: int) -> int:
    """Report a pose's replaced source gradients (if any); returns n."""
    if n:
        say(f"{name}: {n} implausible source gradients replaced")
    return n


def sequence_meta(corr, pose_paths, options: TransferOptions) -> dict:
    """Provenance written into a one-file output."""
    from .. import __version__

    return {
        "generator": f"deftransfer {__version__}",
        "source": [str(p) for p in pose_paths],
        "correspondence": str(getattr(corr, "path", "") or ""),
        "correspondence_source_hash": corr.hash_src,
        "correspondence_target_hash": corr.hash_tgt,
        "formulation": options.formulation,
        "weighting": options.weighting,
        "options_key": options.key(),
    }


def write_meshes(
    out_dir: Path, outputs: list[Path], Y: np.ndarray, F: np.ndarray, normals: bool = True
) -> None:
    """One mesh file per pose, each atomic, into ``out_dir`` (created if missing); ``normals``: smooth
    vertex normals where the format holds them."""
    from ..io import write_mesh

    make_folder(out_dir)
    for o, Yi in zip(outputs, Y):
        write_mesh(o, Yi, F, normals=normals)


#: The command-line flag of each region input, for messages.
REGION_FLAGS = {
    "weights": "--weights",
    "rest_mask": "--rest-mask",
    "pin": "--pin",
    "stabilize": "--stabilize",
    "rigid_masks": "--rigid-mask",
}


def solver_for(corr, options: TransferOptions | None, regions: Regions | None, log: Log):
    """The factored transfer of a stored correspondence (:class:`~deftransfer.transfer.DeformationTransfer`)
    with its region files read and checked, its set-up reported in one line.

    An error names the correspondence file, and a region file by its path rather than its field.
    """
    from ..io import read_regions
    from ..transfer import DeformationTransfer

    options = options or TransferOptions()
    regions = regions or Regions()
    files = regions.files()
    read = read_regions(regions, corr.V_src.shape[0], corr.V_tgt.shape[0])
    try:
        dt = DeformationTransfer(corr.V_src, corr.F_src, corr.V_tgt, corr.F_tgt, corr.pairs, options, read)
    except InputError as exc:
        msg = str(exc)
        for name, path in files.items():
            field = name.split("[")[0]
            if msg.startswith(f"regions.{name}"):
                raise InputError(f"{path} ({REGION_FLAGS[field]}){msg[len('regions.' + name) :]}") from None
        name = getattr(corr, "path", None) or "the correspondence"
        raise InputError(f"{name}: {msg}") from None
    log(describe_setup(dt.report))
    return dt


def describe_setup(rep) -> str:
    """One line on a transfer's set-up (:class:`~deftransfer.transfer.TransferReport`)."""
    notes = [
        f"{rep.n_filled_faces} unmatched target triangles filled" if rep.n_filled_faces else "",
        f"{rep.n_identity_faces} held to the identity" if rep.n_identity_faces else "",
        f"{rep.n_held_vertices} vertices held at rest" if rep.n_held_vertices else "",
        f"{rep.n_degenerate_source} degenerate source triangles left out" if rep.n_degenerate_source else "",
        f"{rep.n_degenerate_target} degenerate target triangles left out" if rep.n_degenerate_target else "",
    ]
    return (
        f"factored {rep.n_unknowns} unknowns ({rep.formulation} formulation, {rep.backend}) in {rep.factor_s:.3f} s"
        + "".join(f"; {n}" for n in notes if n)
    )


def make_folder(folder: Path) -> None:
    """Create an output folder (and its parents) or say in one line why not."""
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InputError(f"cannot create output folder {folder}: {exc.strerror or exc}") from None
