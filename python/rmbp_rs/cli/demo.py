"""`rmbp demo`: the whole pipeline on a generated RGB-D scene with known truth, or (`--stress`) the
engine alone on stress matches; parsing and printing only, the work is in `rmbp_rs.demo`."""

from __future__ import annotations

import argparse
import json
import math
import os
import time
from dataclasses import asdict
from pathlib import Path
from typing import Any

from rmbp_rs._core import InvalidInputError
from rmbp_rs.cli._outputs import check_output_files, check_output_folder, is_inside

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


# The stress set's true matches (`rmbp_rs.stress.stress_matches`' `num_inliers` default, which
# `run_demo` keeps; a test holds the two equal) and the lowest inlier ratio the command accepts:
# the set has 150 / ratio matches, so 1/10000 caps it at 1,500,000 (the whole command: 33 s and
# 1.1 GiB peak on a shared 2-core machine), where 1e-12 asked for 1.5e14 and 1/100000 for 15M.
STRESS_TRUE_MATCHES = 150
MIN_INLIER_RATIO = 1 / 10000
DEFAULT_PNG = "rmbp-demo.png"


def add_demo_command(subparsers: Any) -> argparse.ArgumentParser:
    """Adds `rmbp demo ...` to an argparse sub-parser collection."""
    demo: argparse.ArgumentParser = subparsers.add_parser(
        "demo",
        help="register two fragments of a generated RGB-D scene with known truth",
        description="Renders a generated room to RGB-D, fuses two fragments and registers them against the truth; "
        "--stress runs the engine alone on stress matches instead. Exit status: 0 registered, 1 not registered, "
        "2 bad input, 141 standard output closed early.",
    )
    # Defaults of None: tells "not given" apart, so that an option of the other mode is refused.
    demo.add_argument(
        "--png", default=None,
        help=f"picture of the result (PNG; the name must end in .png; its folder must exist, or be --workdir; default {DEFAULT_PNG}; '' for none)",
    )  # fmt: skip
    demo.add_argument("--inverse", action="store_true", help="register the first fragment into the second instead (not with --stress)")
    demo.add_argument(
        "--workdir", default=None,
        help="keep the rendered sequence and fragments here, in WORKDIR/sequence and WORKDIR/cache; created if missing "
        "(default: a temporary folder; not with --stress)",
    )  # fmt: skip
    demo.add_argument("--stress", action="store_true", help="the engine alone: RMBP + RANSAC on stress matches")
    demo.add_argument(
        "--inlier-ratio", type=_fraction, default=None,
        help=f"with --stress only: true matches / all matches, in [1/{round(1 / MIN_INLIER_RATIO)}, 1] (the set has "
        f"{STRESS_TRUE_MATCHES} true matches, so at most {round(STRESS_TRUE_MATCHES / MIN_INLIER_RATIO):,} in all; default 1/64)",
    )  # fmt: skip
    demo.add_argument(
        "--descriptor", default=None, choices=("fpfh", "mvdesc", "mvdesc+fpfh"),
        help="descriptor of the registration demo (mvdesc: from the rendered images; default fpfh; not with --stress)",
    )  # fmt: skip
    demo.add_argument("--seed", type=int, default=0, help="seed of the scene and the random draws, an integer >= 0 (default 0)")
    demo.add_argument("--json", action="store_true", help="print the report as JSON")
    demo.set_defaults(handler=_demo)
    return demo


def _check_mode(args: argparse.Namespace) -> None:
    """Refuses the options of the other mode: given, they would be ignored silently."""
    if args.stress:
        inapplicable = [
            ("--descriptor", args.descriptor is not None),
            ("--inverse", args.inverse),
            ("--workdir", args.workdir is not None),
            ("--png", bool(args.png)),
        ]
        for option, given in inapplicable:
            if given:
                raise InvalidInputError(f"{option}: applies to the registration demo, not to --stress (which renders nothing); drop one of them")
    elif args.inlier_ratio is not None:
        raise InvalidInputError(f"--inlier-ratio: applies to --stress only (the registration demo's matches come from its descriptors); got {args.inlier_ratio!r} without --stress")


def _demo(args: argparse.Namespace) -> int:
    _check_mode(args)
    if args.seed < 0:
        raise InvalidInputError(f"--seed: expected an integer >= 0, got {args.seed}")
    if not args.stress:
        return _registration_demo(args)
    from rmbp_rs.demo import run_demo

    inlier_ratio = 1 / 64 if args.inlier_ratio is None else args.inlier_ratio
    if not MIN_INLIER_RATIO <= inlier_ratio <= 1:
        raise InvalidInputError(
            f"--inlier-ratio: expected a number in [1/{round(1 / MIN_INLIER_RATIO)}, 1] (the stress set has {STRESS_TRUE_MATCHES} "
            f"true matches, so at most {round(STRESS_TRUE_MATCHES / MIN_INLIER_RATIO):,} matches in all), got {inlier_ratio!r}"
        )
    report = run_demo(inlier_ratio=inlier_ratio, seed=args.seed)
    # Registered as the field's RE/TE test reads it (15 deg, 0.3 m); the stress set knows its
    # truth. With fewer than 3 matches kept RANSAC does not run and the errors are NaN.
    registered = bool(report.rotation_error_deg < 15.0 and report.translation_error < 0.3)
    status = 0 if registered else 1
    if args.json:
        # NaN is not JSON (strict parsers refuse it): an error that was not measured is null.
        fields = {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in asdict(report).items()}
        print(json.dumps({**fields, "registered": registered}, indent=2))
        return status
    print("rmbp demo: a generated room scanned twice, known transform (35 deg, 0.97 m)")
    print(f"  matches      {report.num_matches} ({report.num_true} true, inlier ratio 1/{report.num_matches / report.num_true:.0f})")
    print(f"  RMBP kept    {report.num_kept} matches, {report.num_kept_true} of them true")
    print(f"               inlier precision {report.inlier_precision:.3f}, inlier recall {report.inlier_recall:.3f}")
    print(f"               {report.rmbp_iterations} iterations, {report.rmbp_seconds * 1e3:.1f} ms")
    if math.isfinite(report.rotation_error_deg):
        print(f"  RANSAC       rotation error {report.rotation_error_deg:.3f} deg, translation error {report.translation_error * 100:.2f} cm, {report.ransac_seconds * 1e3:.1f} ms")
    else:
        print("  RANSAC       not run: RMBP kept fewer than 3 matches")
    if not registered:
        print("  not registered (rotation error < 15 deg and translation error < 0.3 m not met)")
    return status


def _check_workdir(workdir: str | None, png: str | None) -> None:
    """Refuses a work folder the demo cannot render into, and a picture path inside the folders
    it writes (the picture would be a foreign file there, or replace a rendered frame)."""
    if workdir is not None:
        check_output_folder("--workdir", workdir)
        from rmbp_rs.synthetic import _check_output_folder

        try:
            _check_output_folder(Path(workdir) / "sequence")
        except (FileExistsError, NotADirectoryError) as error:
            raise InvalidInputError(f"--workdir: {error}; give another work folder") from None
    # The work folder is made before the picture is written, so the picture may go in it.
    check_output_files([("--png", png)], suffixes={"--png": ".png"}, created_folders=() if workdir is None else (workdir,))
    if workdir is not None and png is not None:
        for written in ("sequence", "cache"):
            if is_inside(png, os.path.join(workdir, written)):
                raise InvalidInputError(f"--png: {png!r} lies inside {os.path.join(workdir, written)!r}, which the demo writes; put the picture elsewhere")


def _registration_demo(args: argparse.Namespace) -> int:
    from rmbp_rs.demo import run_registration_demo

    png = DEFAULT_PNG if args.png is None else args.png or None
    descriptor = "fpfh" if args.descriptor is None else args.descriptor
    # Before the render: the picture is written last, after about 10 s of work.
    _check_workdir(args.workdir, png)
    start = time.perf_counter()
    report = run_registration_demo(args.workdir, png=png, seed=args.seed, inverse=args.inverse, descriptor=descriptor)
    total = time.perf_counter() - start
    if args.json:
        print(json.dumps({**asdict(report), "total_seconds": total}, indent=2))
        return 0 if report.converged else 1
    print(f"rmbp demo: a generated textured room, rendered to RGB-D (100 frames), fused into two fragments; descriptor {descriptor}")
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
