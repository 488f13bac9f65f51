"""The `rmbp` command.

    rmbp demo [--png OUT.png] [--inverse] [--seed S] [--json]
    rmbp demo --stress [--inlier-ratio R] [--seed S] [--json]
    rmbp filter MATCH_FILE [-o OUT] [--belief-threshold T] [--json]
    rmbp register SOURCE TARGET [...]            (see `rmbp register --help`)
    rmbp fragments SEQUENCE_DIR OUT_DIR [--frames-per-fragment 50]
    rmbp bench SUITE [--data DIR ...] [--out DIR] ...  (see `rmbp bench --help`)
    rmbp bench report DIR

`filter` reads the authors' match-file format (first line N, then `x1 y1 z1 x2 y2 z2 prior`),
runs RMBP and writes the kept matches in the same format with the belief as last column, as the
authors' program does, so their users can switch with no conversion.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import asdict, replace
from pathlib import Path
from typing import Sequence

import numpy as np

from rmbp_rs._core import EngineFailure, InvalidInputError
from rmbp_rs._engine import rmbp
from rmbp_rs.config import RMBPConfig
from rmbp_rs.io import format_match_file, read_match_file, write_match_file

__all__ = ["main"]


def _fraction(text: str) -> float:
    """Accepts `0.0156` or `1/64`."""
    try:
        if "/" in text:
            numerator, denominator = text.split("/", 1)
            return float(numerator) / float(denominator)
        return float(text)
    except (ValueError, ZeroDivisionError):
        raise argparse.ArgumentTypeError(f"expected a number or a fraction like 1/64, got {text!r}") from None


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="rmbp", description="Point-cloud matching with RMBP (Zhou et al. 2018).")
    commands = parser.add_subparsers(dest="command", required=True)

    demo = commands.add_parser("demo", help="register two fragments of a generated RGB-D scene with known truth")
    demo.add_argument("--png", default="rmbp-demo.png", help="picture of the result (default rmbp-demo.png; '' for none)")
    demo.add_argument("--inverse", action="store_true", help="register the first fragment into the second instead")
    demo.add_argument("--workdir", default=None, help="keep the rendered sequence and fragments here (default: a temporary folder)")
    demo.add_argument("--stress", action="store_true", help="the engine alone: RMBP + RANSAC on stress matches")
    demo.add_argument("--inlier-ratio", type=_fraction, default=1 / 64, help="with --stress: true matches / all matches (default 1/64)")
    demo.add_argument("--seed", type=int, default=0)
    demo.add_argument("--json", action="store_true", help="print the report as JSON")

    filt = commands.add_parser("filter", help="filter a match file with RMBP")
    filt.add_argument("match_file", type=Path, help="match file: N, then N lines `x1 y1 z1 x2 y2 z2 prior`")
    filt.add_argument("-o", "--output", default=None, help="where to write the kept matches ('-' for stdout; default MATCH_FILE's name + '.rmbp.txt')")
    filt.add_argument("--belief-threshold", type=float, default=None, help="keep matches with belief >= T (default 0.52)")
    filt.add_argument(
        "--rigid-tolerance",
        type=float,
        default=None,
        metavar="DIST",
        help="two matches are compatible only when their point distances in the two clouds differ by at most DIST "
        "(the file's unit; RMBPConfig.rigid_distance). Default: the engine's relative test (20%%)",
    )
    filt.add_argument(
        "--consensus",
        type=float,
        default=None,
        metavar="DIST",
        help="keep the matches within DIST of the rigid pose RANSAC finds from RMBP's kept matches (RMBPConfig.consensus_distance)",
    )
    filt.add_argument("--scale-free", action="store_true", help="no rigidity test at all: ranks only, as the paper (any scale)")
    filt.add_argument(
        "--preset",
        choices=("rmbp_rs", "authors"),
        default="rmbp_rs",
        help="'authors': the authors' published algorithm (RMBPConfig.authors(): one round, threshold 0.45, 20 sweeps)",
    )
    filt.add_argument("--json", action="store_true", help="print a JSON summary on stdout")

    from rmbp_rs.pipeline import add_register_command

    add_register_command(commands)

    from rmbp_rs.bench.cli import add_bench_command

    add_bench_command(commands)

    frag = commands.add_parser("fragments", help="fuse an RGB-D sequence into fragments (TSDF)")
    frag.add_argument("sequence_dir", type=Path, help="folder in the 3DMatch / 7-Scenes layout")
    frag.add_argument("out_dir", type=Path, help="where fragment_000.ply/.json, ... are written")
    frag.add_argument("--frames-per-fragment", type=int, default=50, help="consecutive frames per fragment (default 50)")
    frag.add_argument("--start", type=int, default=None, help="first frame id (default: the sequence's first)")
    frag.add_argument("--stop", type=int, default=None, help="frame id to stop before (default: after the last)")
    frag.add_argument("--voxel-size", type=float, default=0.01, help="TSDF voxel size in metres (default 0.01)")
    frag.add_argument("--depth-max", type=float, default=3.0, help="ignore depth beyond this, metres (default 3)")
    frag.add_argument("--color", action="store_true", help="fuse colour too (about 60%% slower)")
    frag.add_argument("--no-cache", action="store_true", help="rebuild even when a cached fragment exists")
    frag.add_argument("--quiet", action="store_true", help="no progress bar")
    return parser


def _fragments(args: argparse.Namespace) -> int:
    from rmbp_rs.fragments import build_fragments

    if args.frames_per_fragment < 1:
        raise InvalidInputError(f"--frames-per-fragment: expected an int >= 1, got {args.frames_per_fragment}")
    paths = build_fragments(
        args.sequence_dir,
        args.out_dir,
        frames_per_fragment=args.frames_per_fragment,
        start=args.start,
        stop=args.stop,
        voxel_size=args.voxel_size,
        depth_max=args.depth_max,
        integrate_color=args.color,
        cache=not args.no_cache,
        progress=not args.quiet,
    )
    if not args.quiet:
        print(f"wrote {len(paths)} fragments to {args.out_dir}")
    return 0


def _demo(args: argparse.Namespace) -> int:
    if not args.stress:
        return _registration_demo(args)
    from rmbp_rs.demo import run_demo

    if not 0 < args.inlier_ratio <= 1:
        raise InvalidInputError(f"--inlier-ratio: expected a number in (0, 1], got {args.inlier_ratio!r}")
    report = run_demo(inlier_ratio=args.inlier_ratio, seed=args.seed)
    if args.json:
        print(json.dumps(asdict(report), indent=2))
        return 0
    print("rmbp demo: a generated room scanned twice, known transform (35 deg, 0.97 m)")
    print(f"  matches      {report.num_matches} ({report.num_true} true, inlier ratio 1/{report.num_matches / report.num_true:.0f})")
    print(f"  RMBP kept    {report.num_kept} matches, {report.num_kept_true} of them true")
    print(f"               inlier precision {report.inlier_precision:.3f}, inlier recall {report.inlier_recall:.3f}")
    print(f"               {report.rmbp_iterations} iterations, {report.rmbp_seconds * 1e3:.1f} ms")
    print(f"  RANSAC       rotation error {report.rotation_error_deg:.3f} deg, translation error {report.translation_error * 100:.2f} cm, {report.ransac_seconds * 1e3:.1f} ms")
    return 0


def _registration_demo(args: argparse.Namespace) -> int:
    from rmbp_rs.demo import run_registration_demo

    start = time.perf_counter()
    report = run_registration_demo(args.workdir, png=args.png or None, seed=args.seed, inverse=args.inverse)
    total = time.perf_counter() - start
    if args.json:
        print(json.dumps({**asdict(report), "total_seconds": total}, indent=2))
        return 0 if report.converged else 1
    print("rmbp demo: a generated textured room, rendered to RGB-D (100 frames), fused into two fragments")
    print(f"  fragments overlap {report.overlap:.0%}; registering the {'first into the second' if args.inverse else 'second into the first'}")
    status = "registered" if report.converged else f"FAILED: {report.reason}"
    print(
        f"  {status}: {report.num_putative} putative matches, {report.num_kept} kept by RMBP, "
        f"{report.num_kept_agreeing} kept and agreeing with the pose (green in the picture), "
        f"{report.num_inliers} in the consensus (nearest-descriptor matches within the inlier distance)"
    )
    print(f"  error against the truth: rotation {report.rotation_error_deg:.3f} deg, translation {report.translation_error * 100:.2f} cm")
    print("  seconds: " + ", ".join(f"{k} {v:.2f}" for k, v in report.seconds.items()) + f"; all {total:.1f}")
    if report.png:
        print(f"  picture: {report.png}")
    return 0 if report.converged else 1


def _filter(args: argparse.Namespace) -> int:
    config = RMBPConfig.authors() if args.preset == "authors" else RMBPConfig()
    if args.preset == "authors" and (args.rigid_tolerance is not None or args.scale_free):
        raise InvalidInputError("--preset: the authors' algorithm has no rigidity test; drop --rigid-tolerance / --scale-free")
    if args.belief_threshold is not None:
        config = replace(config, belief_threshold=args.belief_threshold)
    if args.scale_free and args.rigid_tolerance is not None:
        raise InvalidInputError("--scale-free: contradicts --rigid-tolerance (scale-free means no rigidity test)")
    if args.rigid_tolerance is not None:
        config = replace(config, rigid_distance=args.rigid_tolerance)
    if args.scale_free:
        config = replace(config, rigid_tolerance=None, rigid_distance=None)
    if args.consensus is not None:
        if args.preset == "authors":
            raise InvalidInputError("--consensus: the authors' algorithm has no consensus step")
        config = replace(config, consensus_distance=args.consensus)
    matches = read_match_file(args.match_file)
    start = time.perf_counter()
    result = rmbp(matches.points_source, matches.points_target, matches.values, config=config)
    seconds = time.perf_counter() - start
    kept = result.inliers
    if args.output == "-":
        sys.stdout.write(format_match_file(matches.points_source[kept], matches.points_target[kept], result.belief[kept]))
        output = "-"
    else:
        output = args.output if args.output is not None else f"{args.match_file}.rmbp.txt"
        write_match_file(
            output,
            matches.points_source[kept],
            matches.points_target[kept],
            result.belief[kept],
            protect=(args.match_file,),
        )
    summary = {
        "match_file": str(args.match_file),
        "output": str(output),
        "num_matches": int(len(kept)),
        "num_kept": int(np.count_nonzero(kept)),
        "num_compatible": result.num_compatible,
        "num_incompatible": result.num_incompatible,
        "iterations": result.iterations,
        "converged": result.converged,
        "lambda": result.lambda_,
        "belief_threshold": config.belief_threshold,
        "rigid_tolerance": config.rigid_tolerance,
        "rigid_distance": config.rigid_distance,
        "consensus_distance": config.consensus_distance,
        "seconds": seconds,
    }
    if args.json:
        if output == "-":
            print(json.dumps(summary), file=sys.stderr)
        else:
            print(json.dumps(summary, indent=2))
    elif output != "-":
        print(f"kept {summary['num_kept']} of {summary['num_matches']} matches -> {output}")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the `rmbp` console script; returns the exit status."""
    argv = list(sys.argv[1:] if argv is None else argv)
    args = _parser().parse_args(argv)
    args.argv = argv
    try:
        if args.command == "demo":
            return _demo(args)
        if args.command == "fragments":
            return _fragments(args)
        if args.command in ("register", "bench"):
            return int(args.handler(args))
        return _filter(args)
    except InvalidInputError as exc:
        print(f"rmbp {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except EngineFailure as exc:
        print(f"rmbp {args.command}: {exc}", file=sys.stderr)
        return 3


if __name__ == "__main__":
    sys.exit(main())
