"""Command line: ``deftransfer correspond | transfer | demo``.

This module only parses arguments, calls the library and prints. Every error the toolkit raises on
purpose (:class:`~deftransfer._checks.DeftransferError`) and every OS error becomes one line
``error: …`` on stderr and exit code 2; ``--debug`` shows the traceback instead.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from . import __version__
from ._checks import DeftransferError, InputError

EXIT_USAGE = 2


def _say(msg: str, quiet: bool = False) -> None:
    if not quiet:
        print(msg, file=sys.stderr, flush=True)


def _peak_rss_mib() -> float:
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _write_json(path, obj) -> None:
    from .io import atomic_write

    with atomic_write(path) as f:
        json.dump(obj, f, indent=2, default=_json_default)
        f.write("\n")


def _json_default(o):
    if isinstance(o, np.integer):
        return int(o)
    if isinstance(o, np.floating):
        return float(o)
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, tuple):
        return list(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def _format_iteration(s) -> str:
    valid = "   -   " if s.level == 0 else f"{100 * s.valid_fraction:6.2f}%"
    return (
        f"  level {s.level} w_C={s.w_C:<7g} solve {s.resolve + 1:>2}: E_S={s.E_S:10.4g} E_I={s.E_I:10.4g} "
        f"E_C={s.E_C:10.4g} valid {valid} {1000 * s.time_s:6.1f} ms"
    )


# --------------------------------------------------------------------------------------------------
def cmd_correspond(args) -> int:
    from .correspondence import CorrespondenceParams, compute_correspondence
    from .io import read_mesh, read_triangle_pairs, save_correspondence
    from .markers import read_markers

    if (args.markers is None) == (args.triangle_pairs is None):
        raise InputError("give exactly one of --markers FILE or --triangle-pairs FILE")
    t0 = time.perf_counter()
    V_src, F_src = read_mesh(args.source)
    V_tgt, F_tgt = read_mesh(args.target)
    _say(f"source {args.source}: {V_src.shape[0]} vertices, {F_src.shape[0]} triangles", args.quiet)
    _say(f"target {args.target}: {V_tgt.shape[0]} vertices, {F_tgt.shape[0]} triangles", args.quiet)
    stats: dict = {}
    if args.triangle_pairs is not None:
        from ._checks import as_index_pairs

        pairs = read_triangle_pairs(args.triangle_pairs)
        pairs = as_index_pairs(
            pairs,
            F_src.shape[0],
            F_tgt.shape[0],
            str(args.triangle_pairs),
            ("source triangle", "target triangle"),
        )
        pairs = np.unique(pairs, axis=0)
        params = {"method": "triangle-pairs", "triangle_pairs_file": str(args.triangle_pairs)}
        stats.update(
            coverage_source=float(np.unique(pairs[:, 0]).size / F_src.shape[0]),
            coverage_target=float(np.unique(pairs[:, 1]).size / F_tgt.shape[0]),
        )
    else:
        markers = read_markers(
            args.markers, one_based=args.one_based, n_source=V_src.shape[0], n_target=V_tgt.shape[0]
        )
        _say(f"markers {args.markers}: {markers.shape[0]} pairs", args.quiet)
        kw = {}
        if args.hard_markers:
            kw["markers"] = "hard"
        p = CorrespondenceParams(**kw)
        res = compute_correspondence(
            V_src,
            F_src,
            V_tgt,
            F_tgt,
            markers,
            p,
            progress=None if args.quiet else lambda s: _say(_format_iteration(s)),
        )
        pairs = res.pairs
        stats.update(res.stats())
        params = {"method": "markers", "markers_file": str(args.markers), **stats["params"]}
        _say(
            f"marker RMS ÷ diagonal: {res.marker_rms_before:.4g} before alignment, {res.marker_rms_after:.4g} after, "
            f"{res.marker_rms_deformed:.4g} on the deformed source",
            args.quiet,
        )
    save_correspondence(args.output, V_src, F_src, V_tgt, F_tgt, pairs, params)
    stats["time_s"] = stats.get("time_s", time.perf_counter() - t0)
    stats["total_s"] = time.perf_counter() - t0
    stats["peak_rss_mib"] = _peak_rss_mib()
    stats["n_pairs"] = int(pairs.shape[0])
    _say(
        f"{pairs.shape[0]} triangle pairs; coverage {100 * stats['coverage_source']:.2f}% of source, "
        f"{100 * stats['coverage_target']:.2f}% of target triangles; correspondence {stats['time_s']:.2f} s, "
        f"peak memory {stats['peak_rss_mib']:.0f} MiB; wrote {args.output}",
        args.quiet,
    )
    if args.stats:
        _write_json(args.stats, stats)
    return 0


def cmd_transfer(args) -> int:
    from .io import check_mesh_matches, expand_pose_args, load_correspondence
    from .transfer import transfer_pose_files

    corr = load_correspondence(args.correspondence)
    if args.target is not None:
        from .io import read_mesh

        check_mesh_matches(corr, *read_mesh(args.target), "target", args.target)
    paths = expand_pose_args(args.poses)
    stats = transfer_pose_files(
        corr,
        paths,
        args.output,
        formulation=args.formulation,
        weighting=args.weighting,
        backend=args.backend,
        ext=args.format,
        overwrite=args.overwrite,
        log=None if args.quiet else _say,
    )
    stats["peak_rss_mib"] = _peak_rss_mib()
    if args.stats:
        _write_json(args.stats, stats)
    return 0


def cmd_demo(args) -> int:
    from .demo import run_demo

    run_demo(args.output, log=None if args.quiet else _say)
    return 0


# --------------------------------------------------------------------------------------------------
def build_parser() -> argparse.ArgumentParser:
    from .linalg import BACKENDS
    from .transfer import FORMULATIONS, WEIGHTINGS

    p = argparse.ArgumentParser(
        prog="deftransfer",
        description="Deformation transfer for triangle meshes (Sumner & Popović 2004).",
    )
    p.add_argument("--version", action="version", version=f"deftransfer {__version__}")
    p.add_argument("--debug", action="store_true", help="show tracebacks instead of one-line errors")
    sub = p.add_subparsers(dest="command", required=True)

    c = sub.add_parser("correspond", help="triangle correspondence between a source and a target rest mesh")
    c.add_argument("source", type=Path, help="source rest mesh (.obj, .ply, .off)")
    c.add_argument("target", type=Path, help="target rest mesh")
    g = c.add_mutually_exclusive_group()
    g.add_argument("--markers", type=Path, help="marker file: source vertex ↔ target vertex pairs")
    g.add_argument("--triangle-pairs", type=Path, help="precomputed 'srcTri tgtTri' pairs, 0-based")
    c.add_argument("--one-based", action="store_true", help="marker indices start at 1")
    c.add_argument("--hard-markers", action="store_true", help="markers as hard constraints (the paper)")
    c.add_argument("-o", "--output", type=Path, required=True, help="correspondence file to write (.npz)")
    c.add_argument("--stats", type=Path, help="write timings, per-iteration figures and coverage as JSON")
    c.add_argument("-q", "--quiet", action="store_true")
    c.set_defaults(func=cmd_correspond)

    t = sub.add_parser("transfer", help="transfer source poses onto the target")
    t.add_argument("correspondence", type=Path, help="correspondence file from 'deftransfer correspond'")
    t.add_argument("poses", nargs="+", help="source pose files (globs are expanded)")
    t.add_argument("-o", "--output", type=Path, required=True, help="folder for the transferred poses")
    t.add_argument("--target", type=Path, help="check that this is the correspondence's target mesh")
    t.add_argument("--formulation", choices=FORMULATIONS, default="gradient")
    t.add_argument("--weighting", choices=WEIGHTINGS, default="uniform")
    t.add_argument("--backend", choices=BACKENDS, default=None, help="sparse Cholesky backend")
    t.add_argument("--format", choices=("obj", "ply", "off"), default="obj", help="output format")
    t.add_argument("--overwrite", action="store_true", help="replace poses already in the output folder")
    t.add_argument("--stats", type=Path, help="write timings as JSON")
    t.add_argument("-q", "--quiet", action="store_true")
    t.set_defaults(func=cmd_transfer)

    d = sub.add_parser("demo", help="the bundled horse gallop transferred onto the camel")
    d.add_argument("-o", "--output", type=Path, default=Path("demo-out"))
    d.add_argument("-q", "--quiet", action="store_true")
    d.set_defaults(func=cmd_demo)
    return p


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return args.func(args)
    except KeyboardInterrupt:
        if args.debug:
            raise
        print("error: interrupted", file=sys.stderr)
        return 130
    except (DeftransferError, OSError, ValueError, FloatingPointError, np.linalg.LinAlgError) as exc:
        if args.debug:
            raise
        msg = " ".join(str(exc).split()) or type(exc).__name__
        print(f"error: {msg}", file=sys.stderr)
        return EXIT_USAGE


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
