"""Command line: ``deftransfer correspond | transfer | blendshapes | batch | clean | demo | view | pick``.

This module only parses arguments and calls the workflow layer (:mod:`deftransfer.pipeline`), which
does the work and reports through a ``log`` callable. Every error the toolkit raises on purpose
(:class:`~deftransfer.errors.DeftransferError`) and every OS error becomes one line ``error: …`` on
stderr and exit code 2; any other exception is a bug and is reported as an internal error (exit
code 70); ``--debug`` shows the traceback instead.
"""

from __future__ import annotations

import argparse
import math
import signal
import sys
import threading
import warnings
from pathlib import Path

from . import __version__
from .errors import DeftransferError, InputError

EXIT_USAGE = 2
EXIT_INTERNAL = 70  # EX_SOFTWARE: a bug
EXIT_INTERRUPTED = 130  # 128 + SIGINT
EXIT_TERMINATED = 143  # 128 + SIGTERM


def _say(msg: str, quiet: bool = False) -> None:
    if not quiet:
        print(msg, file=sys.stderr, flush=True)


def _format_iteration(s) -> str:
    valid = "   -   " if s.level == 0 else f"{100 * s.valid_fraction:6.2f}%"
    return (
        f"  level {s.level} w_C={s.w_C:<7g} solve {s.resolve + 1:>2}: E_S={s.E_S:10.4g} E_I={s.E_I:10.4g} "
        f"E_C={s.E_C:10.4g} valid {valid} {1000 * s.time_s:6.1f} ms"
    )


# --------------------------------------------------------------------------------------------------
def cmd_correspond(args) -> int:
    from ._progress import correspondence_progress
    from .correspondence import CorrespondenceParams
    from .options import CorrespondOptions
    from .workflows.correspond import correspond_files

    options = CorrespondOptions(
        markers=args.markers,
        triangle_pairs=args.triangle_pairs,
        auto=args.auto,
        one_based=args.one_based,
        up=args.up,
        forward=args.forward,
        force=args.force,
        clean=args.clean,
        close_holes=args.close_holes,
        remesh_edge=args.remesh,
    )
    shown = correspondence_progress(_format_iteration, args.quiet)
    try:
        correspond_files(
            args.source,
            args.target,
            args.output,
            options,
            params=CorrespondenceParams(markers="hard") if args.hard_markers else None,
            stats_path=args.stats,
            log=None if args.quiet else shown.write,
            progress=None if args.quiet else shown,
        )
    finally:
        shown.close()
    return 0


def cmd_propose_markers(args) -> int:
    from .workflows.correspond import propose_marker_files

    propose_marker_files(
        args.source,
        args.target,
        args.output,
        up=args.up,
        forward=args.forward,
        force=args.force,
        stats_path=args.stats,
        log=None if args.quiet else _say,
    )
    return 0


_AXES = {"x": (1.0, 0.0, 0.0), "y": (0.0, 1.0, 0.0), "z": (0.0, 0.0, 1.0)}


def _axis(text: str) -> tuple[float, float, float]:
    """An axis hint: ``x``, ``-y``, ``+z`` or three numbers ``0,1,0``."""
    t = text.strip().lower()
    sign = -1.0 if t.startswith("-") else 1.0
    if t.lstrip("+-") in _AXES:
        return tuple(sign * c for c in _AXES[t.lstrip("+-")])
    try:
        v = tuple(float(c) for c in t.split(","))
    except ValueError:
        v = ()
    if len(v) != 3 or not all(math.isfinite(c) for c in v) or not any(v):
        raise argparse.ArgumentTypeError(f"expected an axis such as x, -y, +z or 0,1,0, got {text!r}")
    return v


def _add_auto_options(p) -> None:
    """The automatic markers' hints, for ``propose-markers`` and ``correspond --auto``."""
    p.add_argument("--up", type=_axis, help="up axis hint for the automatic alignment (x, -y, +z or 0,1,0)")
    p.add_argument("--forward", type=_axis, help="forward axis hint for the automatic alignment")
    p.add_argument(
        "--force",
        action="store_true",
        help="go on with markers (automatic or from a file) or a correspondence that the checks flag as unreliable",
    )


def _transfer_options(args):
    """The :class:`~deftransfer.options.TransferOptions` of ``transfer`` / ``blendshapes``."""
    from .options import TransferOptions

    return TransferOptions(
        formulation=args.formulation,
        weighting=args.weighting,
        backend=args.backend,
        unmatched=args.unmatched,
        region_depth=args.region_depth,
        hold_regions=not args.no_hold_regions,
        robust=not args.no_robust,
    )


def _regions(args):
    """The :class:`~deftransfer.options.Regions` of the region flags (files, read by the workflow)."""
    from .options import Regions

    return Regions(
        weights=args.weights,
        rest_mask=args.rest_mask,
        rigid_masks=tuple(args.rigid_mask or ()),
        pin=args.pin,
        stabilize=args.stabilize,
    )


def _output_options(args):
    """The :class:`~deftransfer.options.OutputOptions` of the output flags."""
    from .options import OutputOptions

    return OutputOptions(
        format=args.format,
        normals=not args.no_normals,
        overwrite=args.overwrite,
        fps=getattr(args, "fps", None),
        start_frame=getattr(args, "start_frame", 1.0),
        sparse_tol=getattr(args, "sparse_tol", None),
    )


def cmd_transfer(args) -> int:
    from ._progress import transfer_log
    from .workflows.transfer import transfer_files

    options, regions, output_options = _transfer_options(args), _regions(args), _output_options(args)
    log = transfer_log(args.quiet)
    try:
        transfer_files(
            args.correspondence,
            args.poses,
            args.output,
            options=options,
            regions=regions,
            output_options=output_options,
            source=args.source,
            target=args.target,
            stats_path=args.stats,
            log=None if args.quiet else log,
        )
    finally:
        log.close()
    return 0


def cmd_batch(args) -> int:
    """``deftransfer batch``: a jobs file on local or Dask workers; exit 1 if some job failed."""
    from ._progress import Progress
    from .batch import run_batch

    bar = Progress(None, "poses", quiet=args.quiet)

    def progress(done: int, total: int, jobs_done: int, n_jobs: int) -> None:
        bar.set_total(total)
        bar.update(done - bar.n, note=f"jobs {jobs_done}/{n_jobs}")

    try:
        res = run_batch(
            args.jobs,
            args.output,
            workers=args.workers,
            scheduler=args.scheduler,
            chunk_size=args.chunk,
            overwrite=args.overwrite,
            log=bar.write,
            progress=progress,
        )
    finally:
        bar.close()
    if res.ok:
        return 0
    failed = sum(j.status == "failed" for j in res.jobs)
    print(
        f"error: {failed} of {len(res.jobs)} jobs failed; see {args.output}/batch-summary.json",
        file=sys.stderr,
    )
    return 1


def cmd_blendshapes(args) -> int:
    from .workflows.blendshapes import blendshapes_files

    blendshapes_files(
        args.correspondence,
        args.source_set,
        args.output,
        options=_transfer_options(args),
        regions=_regions(args),
        output_options=_output_options(args),
        neutral=args.neutral,
        axes=args.axes,
        stats_path=args.stats,
        log=None if args.quiet else _say,
    )
    return 0


_TRANSFER_OUTPUT_HELP = (
    "folder for the transferred poses, or one file: .usd/.usda/.usdc (time-sampled mesh) or .npz"
)


def _add_sequence_options(t) -> None:
    """``transfer``'s timing options for one-file output."""
    t.add_argument(
        "--fps", type=float, default=None, help="one-file output: frame rate (default the input's, else 24)"
    )
    t.add_argument("--start-frame", type=float, default=1.0, help="one-file output: first frame number (1)")


def _add_blendshapes_parser(sub) -> None:
    """The ``blendshapes`` subcommand."""
    b = sub.add_parser("blendshapes", help="transfer a named blendshape set (folder, glTF, USD) in one batch")
    b.add_argument("correspondence", type=Path, help="correspondence file from 'deftransfer correspond'")
    b.add_argument(
        "source_set", type=Path, help="source set: folder of meshes, .glb/.gltf or .usd/.usda/.usdc"
    )
    b.add_argument(
        "-o",
        "--output",
        type=Path,
        required=True,
        help="target set: .glb/.gltf, .usd/.usda/.usdc or a folder",
    )
    b.add_argument(
        "--neutral", default="neutral", help="folder set: the neutral's file name or stem (neutral)"
    )
    b.add_argument(
        "--sparse-tol",
        type=float,
        default=None,
        metavar="TOL",
        help="USD output: leave out offsets shorter than TOL x the bounding-box diagonal (default 1e-6)",
    )
    b.add_argument(
        "--axes",
        metavar="auto|A:B",
        default=None,
        help="a set in other axes than the correspondence (e.g. exported Y-up): 'auto' finds the exchange "
        "of axes, 'Y:Z' converts a Y-up set to a Z-up correspondence; the output keeps the set's axes",
    )
    _add_solver_options(b)
    _add_region_options(b)
    _add_output_options(b, "replace an existing output")
    b.add_argument("--stats", type=Path, help="write timings as JSON")
    b.add_argument("-q", "--quiet", action="store_true")
    b.set_defaults(func=cmd_blendshapes)


def cmd_clean(args) -> int:
    from .workflows.clean import clean_file

    clean_file(
        args.input,
        args.output,
        report=args.report,
        log=None if args.quiet else _say,
        close_holes=args.close_holes,
        orient=not args.no_orient,
        min_component_faces=args.min_component_faces,
    )
    return 0


def cmd_demo(args) -> int:
    from .workflows.demo import run_demo

    run_demo(args.output, log=None if args.quiet else _say)
    return 0


def cmd_view(args) -> int:
    """``deftransfer view meshes|matches|transforms|play``: polyscope views (see deftransfer.viz)."""
    from . import viz
    from .io import expand_pose_args, load_correspondence, read_mesh, read_poses

    shot = getattr(args, "screenshot", None)
    if args.view == "play" and not viz.have_display():
        raise InputError(
            "view play opens an interactive window, and there is no display (DISPLAY is not set); to look at "
            "a transferred pose without one, render it: deftransfer view transforms CORR POSE --screenshot FILE.png"
        )
    if shot is not None:
        from .io import check_output_path

        if Path(shot).suffix.lower() != ".png":
            raise InputError(f"cannot write screenshot {shot}: a screenshot is a PNG image; name it NAME.png")
        check_output_path(shot, kind="png")
    viz.init("openGL3_egl" if shot is not None else None)
    if args.view == "meshes":
        from .markers import read_markers

        V_s, F_s = read_mesh(args.source)
        V_t, F_t = read_mesh(args.target)
        M = deformed = None
        if args.markers is not None:
            M = read_markers(args.markers, one_based=args.one_based, n_source=len(V_s), n_target=len(V_t))
        if args.deformed:
            from .correspondence import compute_correspondence

            if M is None:
                raise InputError("--deformed needs --markers FILE (the correspondence is solved from them)")
            deformed = compute_correspondence(V_s, F_s, V_t, F_t, M).V_src_deformed
        viz.show_meshes(V_s, F_s, V_t, F_t, M, deformed)
    else:
        c = load_correspondence(args.correspondence)
        if args.view == "matches":
            viz.show_matches(c.V_src, c.F_src, c.V_tgt, c.F_tgt, c.pairs)
        else:
            from .transfer import DeformationTransfer

            paths = [args.pose] if args.view == "transforms" else expand_pose_args(args.poses)
            X = read_poses(paths, c.V_src, c.F_src)
            Y = (
                None
                if getattr(args, "no_transfer", False)
                else DeformationTransfer(c.V_src, c.F_src, c.V_tgt, c.F_tgt, c.pairs).transfer(X)
            )
            if args.view == "play":
                viz.play_sequence(c.F_tgt, Y, c.F_src, X)
            elif Y is None:
                viz.show_transforms(c.V_src, c.F_src, X[0])
            else:
                viz.show_transforms(c.V_src, c.F_src, X[0], c.V_tgt, c.F_tgt, Y[0], c.pairs)
    if shot is not None:
        viz.screenshot(shot, size=args.size)
        _say(f"wrote {shot}")
    else:
        viz.show()
    return 0


def cmd_pick(args) -> int:
    """``deftransfer pick``: the interactive marker picker (see deftransfer.viz.pick_markers)."""
    from . import viz
    from .io import check_output_path, read_mesh
    from .marker_session import MarkerSession

    if not viz.have_display():
        raise InputError(
            "pick opens an interactive window, and there is no display (DISPLAY is not set); propose markers "
            "without one with deftransfer propose-markers SOURCE TARGET -o MARKERS, or render the meshes "
            "with deftransfer view meshes SOURCE TARGET --markers MARKERS --screenshot FILE.png"
        )
    check_output_path(args.output, inputs=(args.source, args.target))
    V_s, F_s = read_mesh(args.source)
    V_t, F_t = read_mesh(args.target)
    session = MarkerSession(len(V_s), len(V_t))
    if args.output.is_file():
        session.load(args.output)
    if args.markers is not None:
        n = session.load_proposals(args.markers, one_based=args.one_based)
        _say(f"{args.markers}: {n} proposed pairs to review")
    viz.init()
    viz.pick_markers(V_s, F_s, V_t, F_t, args.output, session, log=_say)
    viz.show()
    if session.dirty:
        _say(f"warning: {len(session)} pairs were not saved (use the 'save' button or Ctrl+S)")
    return 0


def _size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(x) for x in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected WIDTHxHEIGHT, e.g. 1280x720, got {text!r}") from None
    if not (16 <= w <= 8192 and 16 <= h <= 8192):
        raise argparse.ArgumentTypeError(f"image size should be 16..8192 pixels each way, got {text!r}")
    return w, h


def _add_view_parsers(sub) -> None:
    """The ``view`` and ``pick`` subcommands."""
    v = sub.add_parser("view", help="look at meshes, markers, correspondences and transforms (polyscope)")
    vs = v.add_subparsers(dest="view", required=True)

    def shot(p):
        p.add_argument(
            "--screenshot", type=Path, help="write this PNG headless (EGL) instead of opening a window"
        )
        p.add_argument(
            "--size", type=_size, default=(1280, 720), help="screenshot size WxH (default 1280x720)"
        )
        p.set_defaults(func=cmd_view)

    m = vs.add_parser("meshes", help="source and target side by side, with markers")
    m.add_argument("source", type=Path, help="source rest mesh")
    m.add_argument("target", type=Path, help="target rest mesh")
    m.add_argument("--markers", type=Path, help="marker file to draw")
    m.add_argument("--one-based", action="store_true", help="marker indices start at 1")
    m.add_argument(
        "--deformed", action="store_true", help="solve the correspondence, show the deformed source"
    )
    shot(m)
    a = vs.add_parser("matches", help="matched triangles in matching colours, unmatched ones dark")
    a.add_argument("correspondence", type=Path, help="correspondence file (.npz)")
    shot(a)
    t = vs.add_parser("transforms", help="rotation and stretch of a source pose, transfer residual ‖S − T‖_F")
    t.add_argument("correspondence", type=Path, help="correspondence file (.npz)")
    t.add_argument("pose", type=Path, help="a source pose")
    t.add_argument("--no-transfer", action="store_true", help="only the source side (no residual)")
    shot(t)
    p = vs.add_parser("play", help="transfer poses and play them with a frame slider (interactive)")
    p.add_argument("correspondence", type=Path, help="correspondence file (.npz)")
    p.add_argument("poses", nargs="+", help="source pose files (globs are expanded)")
    p.set_defaults(func=cmd_view)

    k = sub.add_parser("pick", help="pick marker pairs by clicking vertices (interactive)")
    k.add_argument("source", type=Path, help="source rest mesh")
    k.add_argument("target", type=Path, help="target rest mesh")
    k.add_argument(
        "-o", "--output", type=Path, required=True, help="marker file to save (continued if it exists)"
    )
    k.add_argument(
        "--markers", type=Path, help="proposed pairs to review (accept/reject), e.g. with confidences"
    )
    k.add_argument("--one-based", action="store_true", help="--markers indices start at 1")
    k.set_defaults(func=cmd_pick)


# --------------------------------------------------------------------------------------------------
def _add_correspond_parsers(sub) -> None:
    """The ``correspond`` and ``propose-markers`` subcommands."""
    c = sub.add_parser("correspond", help="triangle correspondence between a source and a target rest mesh")
    c.add_argument("source", type=Path, help="source rest mesh (.obj, .ply, .off)")
    c.add_argument("target", type=Path, help="target rest mesh")
    g = c.add_mutually_exclusive_group()
    g.add_argument("--markers", type=Path, help="marker file: source vertex ↔ target vertex pairs")
    g.add_argument("--triangle-pairs", type=Path, help="precomputed 'srcTri tgtTri' pairs, 0-based")
    g.add_argument(
        "--auto",
        action="store_true",
        help="propose the markers automatically (see 'deftransfer propose-markers')",
    )
    c.add_argument("--one-based", action="store_true", help="marker indices start at 1")
    c.add_argument("--hard-markers", action="store_true", help="markers as hard constraints (the paper)")
    c.add_argument("-o", "--output", type=Path, required=True, help="correspondence file to write (.npz)")
    c.add_argument("--stats", type=Path, help="write timings, per-iteration figures and coverage as JSON")
    c.add_argument(
        "--clean",
        action="store_true",
        help="clean both meshes first ('deftransfer clean'); stores the cleaned target",
    )
    c.add_argument(
        "--close-holes", type=int, metavar="N", help="with --clean: close holes of at most N edges"
    )
    c.add_argument(
        "--remesh",
        type=float,
        metavar="EDGE",
        help="correspond on remeshed copies (edge ÷ bounding-box diagonal, e.g. 0.01), carried back to the meshes",
    )
    c.add_argument("-q", "--quiet", action="store_true")
    _add_auto_options(c)
    c.set_defaults(func=cmd_correspond)

    pm = sub.add_parser(
        "propose-markers", help="propose marker pairs between two meshes automatically, with confidences"
    )
    pm.add_argument("source", type=Path, help="source rest mesh")
    pm.add_argument("target", type=Path, help="target rest mesh")
    pm.add_argument("-o", "--output", type=Path, required=True, help="marker file to write")
    pm.add_argument("--stats", type=Path, help="write the proposal's statistics as JSON")
    _add_auto_options(pm)
    pm.add_argument("-q", "--quiet", action="store_true")
    pm.set_defaults(func=cmd_propose_markers)


def _add_solver_options(t: argparse.ArgumentParser) -> None:
    """The fields of :class:`~deftransfer.options.TransferOptions` as flags."""
    from ._choices import BACKENDS, FORMULATIONS, REGION_DEPTH, UNMATCHED, WEIGHTINGS

    t.add_argument("--formulation", choices=FORMULATIONS, default="gradient")
    t.add_argument("--weighting", choices=WEIGHTINGS, default="uniform")
    t.add_argument("--backend", choices=BACKENDS, default=None, help="sparse Cholesky backend")
    t.add_argument(
        "--unmatched",
        choices=UNMATCHED,
        default="auto",
        help="unmatched target triangles: small gaps take their neighbours' deformation and large "
        "regions stay at rest (auto), all take their neighbours' (fill), all stay at rest (identity), "
        "none get a term (none)",
    )
    t.add_argument(
        "--region-depth",
        type=float,
        default=REGION_DEPTH,
        metavar="D",
        help=f"--unmatched auto: an unmatched set deeper than D x sqrt(target area) stays at rest ({REGION_DEPTH:g})",
    )
    t.add_argument(
        "--no-robust",
        action="store_true",
        help="transfer every source gradient as it is (no check for broken source triangles)",
    )
    t.add_argument(
        "--no-hold-regions",
        action="store_true",
        help="do not hold the vertices inside unmatched regions at their rest position",
    )


def _add_region_options(t: argparse.ArgumentParser) -> None:
    """The fields of :class:`~deftransfer.options.Regions` as flags (files)."""
    t.add_argument(
        "--stabilize",
        nargs="?",
        const="all",
        metavar="all|FILE",
        help="remove each source pose's rigid motion, fitted on all source vertices (all) or on the "
        "vertices listed in FILE (off by default)",
    )
    t.add_argument(
        "--weights", type=Path, metavar="FILE", help="per-vertex weights of the target (.txt or .npy)"
    )
    t.add_argument(
        "--rest-mask",
        type=Path,
        metavar="FILE",
        help="target vertices held at rest, their triangles too (.txt/.npy)",
    )
    t.add_argument(
        "--rigid-mask",
        type=Path,
        metavar="FILE",
        action="append",
        help="target vertices that move as one rigid body (.txt/.npy); may repeat, one part per file",
    )
    t.add_argument(
        "--pin", type=Path, metavar="FILE", help="target vertices held at their rest position (.txt/.npy)"
    )


def _add_output_options(t: argparse.ArgumentParser, overwrite_help: str) -> None:
    """The fields of :class:`~deftransfer.options.OutputOptions` that every writing command has."""
    from ._choices import MESH_FORMATS

    t.add_argument("--format", choices=MESH_FORMATS, default="obj", help="folder output: mesh format")
    t.add_argument("--no-normals", action="store_true", help="write no vertex normals (OBJ vn, glTF NORMAL)")
    t.add_argument("--overwrite", action="store_true", help=overwrite_help)


def _add_batch_parser(sub) -> None:
    """The ``batch`` subcommand."""
    b = sub.add_parser(
        "batch", help="many pose sets onto many targets from a jobs file, on local or Dask workers, resumable"
    )
    b.add_argument("jobs", type=Path, help="jobs file (.yaml, .yml, .json): see docs/batch.md")
    b.add_argument(
        "-o",
        "--output",
        type=Path,
        required=True,
        help="output folder (each job writes a sub-folder or one sequence file in it)",
    )
    w = b.add_mutually_exclusive_group()
    w.add_argument(
        "--workers",
        type=int,
        metavar="N",
        help="local worker processes; 0 runs serially, without Dask (default: serially unless a cluster of one worker per core pays off)",
    )
    w.add_argument("--scheduler", metavar="ADDRESS", help="run on this Dask scheduler (tcp://host:8786)")
    b.add_argument("--chunk", type=int, default=64, metavar="K", help="poses per task (default 64)")
    b.add_argument("--overwrite", action="store_true", help="replace poses already in the output folders")
    b.add_argument("-q", "--quiet", action="store_true", help="no progress, no log lines")
    b.set_defaults(func=cmd_batch)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="deftransfer",
        description="Deformation transfer for triangle meshes (Sumner & Popović 2004).",
    )
    p.add_argument("--version", action="version", version=f"deftransfer {__version__}")
    p.add_argument("--debug", action="store_true", help="show tracebacks instead of one-line errors")
    sub = p.add_subparsers(dest="command", required=True)

    _add_correspond_parsers(sub)

    t = sub.add_parser("transfer", help="transfer source poses onto the target")
    t.add_argument("correspondence", type=Path, help="correspondence file from 'deftransfer correspond'")
    t.add_argument(
        "poses",
        nargs="+",
        help="source pose files (globs are expanded, a folder gives its meshes) or sequences (.npz, .usd*)",
    )
    t.add_argument("-o", "--output", type=Path, required=True, help=_TRANSFER_OUTPUT_HELP)
    t.add_argument("--source", type=Path, help="check that this is the correspondence's source mesh")
    t.add_argument("--target", type=Path, help="check that this is the correspondence's target mesh")
    _add_solver_options(t)
    _add_region_options(t)
    _add_output_options(t, "replace poses already in the output folder")
    t.add_argument("--stats", type=Path, help="write timings and per-pose replacement counts as JSON")
    _add_sequence_options(t)
    t.add_argument("-q", "--quiet", action="store_true")
    t.set_defaults(func=cmd_transfer)
    _add_blendshapes_parser(sub)
    _add_batch_parser(sub)

    d = sub.add_parser("demo", help="the bundled horse gallop transferred onto the camel")
    d.add_argument("-o", "--output", type=Path, default=Path("demo-out"))
    d.add_argument("-q", "--quiet", action="store_true")
    d.set_defaults(func=cmd_demo)

    k = sub.add_parser(
        "clean", help="clean a mesh (duplicates, zero-area and non-manifold faces), with a vertex map"
    )
    k.add_argument("input", type=Path, help="mesh to clean (.obj, .ply, .off)")
    k.add_argument("-o", "--output", type=Path, required=True, help="cleaned mesh to write")
    k.add_argument(
        "--report", type=Path, help="write the per-filter counts and the vertex / face maps as JSON"
    )
    k.add_argument("--close-holes", type=int, metavar="N", help="close holes of at most N boundary edges")
    k.add_argument("--no-orient", action="store_true", help="leave the faces' orientation as it is")
    k.add_argument(
        "--min-component-faces", type=int, metavar="K", help="remove connected parts of fewer than K faces"
    )
    k.add_argument("-q", "--quiet", action="store_true")
    k.set_defaults(func=cmd_clean)
    _add_view_parsers(sub)
    return p


class _Terminated(KeyboardInterrupt):
    """SIGTERM, raised like Ctrl-C so that every ``finally`` runs and no temporary file is left."""


def _on_sigterm(signum, frame):
    raise _Terminated


def _show_warning(message, category, filename, lineno, file=None, line=None):
    """Warnings (e.g. polygons split into triangles) as one line ``warning: …``, without source lines."""
    print(f"warning: {' '.join(str(message).split())}", file=sys.stderr, flush=True)


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    in_main_thread = threading.current_thread() is threading.main_thread()
    previous = signal.signal(signal.SIGTERM, _on_sigterm) if in_main_thread else None
    try:
        with warnings.catch_warnings():
            if not args.debug:
                warnings.showwarning = _show_warning
            return args.func(args)
    except KeyboardInterrupt as exc:
        if args.debug:
            raise
        what = "terminated" if isinstance(exc, _Terminated) else "interrupted"
        if args.command in ("transfer", "batch"):
            what += "; the poses written so far are complete: run the same command again to resume"
        print(f"error: {what}", file=sys.stderr)
        return EXIT_TERMINATED if isinstance(exc, _Terminated) else EXIT_INTERRUPTED
    except (DeftransferError, OSError, FloatingPointError) as exc:
        if args.debug:
            raise
        msg = " ".join(str(exc).split()) or type(exc).__name__
        print(f"error: {msg}", file=sys.stderr)
        return EXIT_USAGE
    except Exception as exc:  # a bug, not bad input: say so, and how to see where
        if args.debug:
            raise
        msg = " ".join(str(exc).split())
        print(
            f"error: internal error ({type(exc).__name__}: {msg}); this is a bug in deftransfer, "
            "not a problem with the input: run again with --debug for the traceback and report it",
            file=sys.stderr,
        )
        return EXIT_INTERNAL
    finally:
        if in_main_thread:
            signal.signal(signal.SIGTERM, previous if previous is not None else signal.SIG_DFL)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
