"""`rmbp demo`: the whole pipeline on a generated RGB-D scene with known truth, or (`--stress`) the
engine alone on stress matches; parsing and printing only, the work is in `rmbp_rs.demo`."""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import asdict
from typing import Any

from rmbp_rs._core import InvalidInputError

__all__ = ["add_demo_command"]


def _fraction(text: str) -> float:
    """Accepts `0.0156` or `1/64`."""
    try:
        if "/" in text:
            numerator, denominator = text.split("/", 1)
            return float(numerator) / float(denominator)
        return float(text)
    except (ValueError, ZeroDivisionError):
        raise argparse.ArgumentTypeError(f"expected a number or a fraction like 1/64, got {text!r}") from None


def add_demo_command(subparsers: Any) -> argparse.ArgumentParser:
    """Adds `rmbp demo ...` to an argparse sub-parser collection."""
    demo: argparse.ArgumentParser = subparsers.add_parser("demo", help="register two fragments of a generated RGB-D scene with known truth")
    demo.add_argument("--png", default="rmbp-demo.png", help="picture of the result (default rmbp-demo.png; '' for none)")
    demo.add_argument("--inverse", action="store_true", help="register the first fragment into the second instead")
    demo.add_argument("--workdir", default=None, help="keep the rendered sequence and fragments here (default: a temporary folder)")
    demo.add_argument("--stress", action="store_true", help="the engine alone: RMBP + RANSAC on stress matches")
    demo.add_argument("--inlier-ratio", type=_fraction, default=1 / 64, help="with --stress: true matches / all matches (default 1/64)")
    demo.add_argument(
        "--descriptor", default="fpfh", choices=("fpfh", "mvdesc", "mvdesc+fpfh"),
        help="descriptor of the registration demo (mvdesc: from the rendered images; default fpfh)",
    )  # fmt: skip
    demo.add_argument("--seed", type=int, default=0)
    demo.add_argument("--json", action="store_true", help="print the report as JSON")
    demo.set_defaults(handler=_demo)
    return demo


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
    report = run_registration_demo(
        args.workdir, png=args.png or None, seed=args.seed, inverse=args.inverse, descriptor=args.descriptor
    )
    total = time.perf_counter() - start
    if args.json:
        print(json.dumps({**asdict(report), "total_seconds": total}, indent=2))
        return 0 if report.converged else 1
    print(f"rmbp demo: a generated textured room, rendered to RGB-D (100 frames), fused into two fragments; descriptor {args.descriptor}")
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
