"""The `rmbp` command.

    rmbp demo [--inlier-ratio R] [--seed S] [--json]
    rmbp filter MATCH_FILE [-o OUT] [--belief-threshold T] [--json]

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

    demo = commands.add_parser("demo", help="run the engine on a generated scene with known truth")
    demo.add_argument("--inlier-ratio", type=_fraction, default=1 / 64, help="true matches / all matches (default 1/64)")
    demo.add_argument("--seed", type=int, default=0)
    demo.add_argument("--json", action="store_true", help="print the report as JSON")

    filt = commands.add_parser("filter", help="filter a match file with RMBP")
    filt.add_argument("match_file", type=Path, help="match file: N, then N lines `x1 y1 z1 x2 y2 z2 prior`")
    filt.add_argument("-o", "--output", default=None, help="where to write the kept matches ('-' for stdout; default MATCH_FILE's name + '.rmbp.txt')")
    filt.add_argument("--belief-threshold", type=float, default=None, help="keep matches with belief >= T (default 0.5)")
    filt.add_argument("--json", action="store_true", help="print a JSON summary on stdout")
    return parser


def _demo(args: argparse.Namespace) -> int:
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


def _filter(args: argparse.Namespace) -> int:
    config = RMBPConfig()
    if args.belief_threshold is not None:
        config = replace(config, belief_threshold=args.belief_threshold)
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
    args = _parser().parse_args(argv)
    try:
        if args.command == "demo":
            return _demo(args)
        return _filter(args)
    except InvalidInputError as exc:
        print(f"rmbp {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except EngineFailure as exc:
        print(f"rmbp {args.command}: {exc}", file=sys.stderr)
        return 3


if __name__ == "__main__":
    sys.exit(main())
