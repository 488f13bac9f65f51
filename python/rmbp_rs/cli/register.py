"""`rmbp register SOURCE TARGET ...`: parses the arguments, runs `rmbp_rs.pipeline.register` and
prints or writes the result."""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path
from typing import Any

import numpy as np

from rmbp_rs._core import InvalidInputError
from rmbp_rs.cli._outputs import STDOUT, check_output_files
from rmbp_rs.formats import format_belief_match_file
from rmbp_rs.io import write_atomically
from rmbp_rs.pipeline.clouds import load_cloud
from rmbp_rs.pipeline.config import (
    DescriptorConfig,
    DownsampleConfig,
    FilterConfig,
    KeypointConfig,
    RefineConfig,
    RegistrationConfig,
    SolveConfig,
)
from rmbp_rs.pipeline.registration import register
from rmbp_rs.pipeline.results import inlier_mask

__all__ = ["add_register_command", "run_register"]

# The default of the options that only some inputs or descriptors use: tells "not given" apart
# from any value given (argparse converts a string default with `type`, so not a string), so that
# a given option that cannot have an effect is refused rather than ignored.
_NOT_GIVEN: Any = object()

# The options that write, and those of them that take '-' for standard output.
_OUTPUT_OPTIONS = ("--json", "--matches", "--png", "--ply")
_STDOUT_OPTIONS = ("--json", "--matches")


def _frames(text: str) -> tuple[int, int]:
    try:
        first, last = (int(v) for v in text.split(":"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected frames as A:B (integers), got {text!r}") from None
    if first < 0 or last <= first:
        raise argparse.ArgumentTypeError(f"expected 0 <= A < B, got {text!r}")
    return first, last


def _optional_number(text: str) -> float | None:
    """A number, or `none` (the test off); the config validates the range and names the field."""
    if text.lower() == "none":
        return None
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number or 'none', got {text!r}") from None


def add_register_command(subparsers: Any) -> argparse.ArgumentParser:
    """Adds `rmbp register SOURCE TARGET ...` to an argparse sub-parser collection."""
    parser: argparse.ArgumentParser = subparsers.add_parser(
        "register",
        help="register SOURCE into TARGET's frame (FPFH + RMBP + RANSAC by default)",
        description="Registers SOURCE into TARGET's frame and prints T_target_source. Exit status: "
        "0 registered, 1 the evidence was too weak (converged=false), 2 bad input, 141 standard output closed early "
        "(e.g. piped into head).",
    )
    defaults = RegistrationConfig()
    parser.add_argument("source", help="point cloud (.ply/.pcd/.xyz/.pts) or an RGB-D sequence folder (with --source-frames)")
    parser.add_argument("target", help="point cloud (.ply/.pcd/.xyz/.pts) or an RGB-D sequence folder (with --target-frames)")
    parser.add_argument(
        "--descriptor", default=defaults.descriptors.kind,
        help="descriptor kind: fpfh (default), mvdesc (from the RGB-D frames of sequence-folder inputs), mvdesc+fpfh "
        "(both descriptors' matches united), or any kind registered with register_descriptor",
    )  # fmt: skip
    parser.add_argument(
        "--mvdesc-weights", default=_NOT_GIVEN,
        help=f"MVDesc model: a shipped name or a weights file from `rmbp train-mvdesc` (default {defaults.descriptors.mvdesc_weights}; "
        "only with an mvdesc descriptor)",
    )  # fmt: skip
    parser.add_argument("--voxel-size", type=float, default=defaults.downsample.voxel_size, help="voxel size in the clouds' unit (default 0.05)")
    parser.add_argument("--keypoints", choices=("voxel", "iss"), default=defaults.keypoints.method, help="keypoint detector (default voxel)")
    parser.add_argument("--max-keypoints", type=int, default=defaults.keypoints.max_count, help="keypoints per cloud (default 5000)")
    parser.add_argument("--filter", choices=("rmbp", "mutual", "none"), default=defaults.filter.method, help="match filter (default rmbp)")
    parser.add_argument("--solver", choices=("ransac", "fgr"), default=defaults.solve.method, help="transform solver (default ransac)")
    parser.add_argument("--icp", action="store_true", help="refine with point-to-plane ICP")
    parser.add_argument(
        "--min-margin", type=_optional_number, default=defaults.solve.min_margin, metavar="M|none",
        help=f"the verdict's margin test: the pose must fit the keypoints this fraction better than the best pose of "
        f"another basin (default {defaults.solve.min_margin:g}; none: off)",
    )  # fmt: skip
    parser.add_argument(
        "--min-thickness", type=_optional_number, default=defaults.solve.min_thickness_factor, metavar="F|none",
        help=f"the verdict's planarity test: the supporting matches must extend F voxels out of one plane "
        f"(default {defaults.solve.min_thickness_factor:g}; none: off, e.g. for a scene that is one plane)",
    )  # fmt: skip
    parser.add_argument(
        "--max-free-space", type=_optional_number, default=_NOT_GIVEN, metavar="F|none",
        help=f"the verdict's free-space test (two RGB-D sequence folders only; a number is refused for point-cloud files, "
        f"which have no depth frames): at most this fraction of each cloud's "
        f"projections into the other's depth frames may lie in space the camera saw empty "
        f"(default {defaults.solve.max_free_space:g}; none: off)",
    )  # fmt: skip
    parser.add_argument("--source-frames", type=_frames, default=None, metavar="A:B", help="frames A..B-1 of a SOURCE sequence folder (B exclusive; fused by rmbp_rs.fragments.build_fragment)")
    parser.add_argument("--target-frames", type=_frames, default=None, metavar="A:B", help="frames A..B-1 of a TARGET sequence folder (B exclusive)")
    parser.add_argument(
        "--frames", type=_frames, nargs="+", default=None, metavar="A:B",
        help="frame ranges for sequence folders: one for every folder input, or one for SOURCE then one for TARGET "
        "(two folders); not with --source-frames / --target-frames",
    )  # fmt: skip
    # Every output must be a new or replaceable file in an existing folder, outside the inputs, and
    # no two outputs may share a path (checked before any work, `_check_outputs`).
    parser.add_argument("--json", default=None, metavar="OUT.json", help="write the result (transform, counts, timings, parameters); '-' for stdout")
    parser.add_argument(
        "--matches", default=None, metavar="OUT.txt",
        help="write the putative matches: N, then `x1 y1 z1 x2 y2 z2 prior belief`; '-' for stdout",
    )  # fmt: skip
    parser.add_argument("--png", default=None, metavar="OUT.png", help="write a picture of the alignment and the matches (PNG; the name must end in .png)")
    parser.add_argument("--ply", default=None, metavar="OUT.ply", help="write both clouds aligned, in two colours (binary PLY; the name must end in .ply)")
    parser.add_argument("--quiet", action="store_true", help="print nothing on success (a failure's reason goes to standard error)")
    parser.set_defaults(handler=run_register)
    return parser


def _cli_input(spec: str, frames: tuple[int, int] | None, name: str) -> Any:
    path = Path(spec)
    if path.is_dir():
        if frames is None:
            raise InvalidInputError(f"{name}: {spec!r} is a sequence folder; give its frames with --{name}-frames A:B")
        # Imported here: fragment building pulls in RGB-D fusion, which plain registration never needs.
        from rmbp_rs.fragments import build_fragment  # type: ignore[import-not-found,unused-ignore]

        return build_fragment(path, frames)
    if frames is not None:
        raise InvalidInputError(f"--{name}-frames: {spec!r} is not a sequence folder")
    return path


def _apply_frames(args: argparse.Namespace, source_is_folder: bool, target_is_folder: bool) -> None:
    """Turns `--frames` into `source_frames` / `target_frames`, refusing a range that would be
    ignored: one that no input is a folder for, or `--frames` beside the per-side options."""
    if args.frames is None:
        return
    given = " ".join(f"{a}:{b}" for a, b in args.frames)
    if len(args.frames) > 2:
        raise InvalidInputError(f"--frames: expected one or two ranges A:B, got {len(args.frames)} ({given})")
    for option, value in (("--source-frames", args.source_frames), ("--target-frames", args.target_frames)):
        if value is not None:
            raise InvalidInputError(
                f"--frames: contradicts {option} {value[0]}:{value[1]} (--frames {given} sets both sides' ranges); "
                "give --frames alone, or --source-frames and --target-frames"
            )
    if not (source_is_folder or target_is_folder):
        raise InvalidInputError(
            f"--frames: neither source {args.source!r} nor target {args.target!r} is a sequence folder; "
            "frame ranges apply to sequence folders only"
        )
    if len(args.frames) == 2 and not (source_is_folder and target_is_folder):
        file_name, file_spec = ("source", args.source) if not source_is_folder else ("target", args.target)
        raise InvalidInputError(
            f"--frames: two ranges ({given}) are one for each sequence folder, but {file_name} {file_spec!r} is not a "
            "sequence folder; give one range"
        )
    if source_is_folder:
        args.source_frames = args.frames[0]
    if target_is_folder:
        args.target_frames = args.frames[-1]


def _check_inapplicable(args: argparse.Namespace, config: RegistrationConfig, source_is_folder: bool, target_is_folder: bool) -> None:
    """Refuses the options given that these inputs and this descriptor cannot use (they would be
    ignored silently)."""
    if args.mvdesc_weights is not _NOT_GIVEN and set(config.descriptors.kinds) <= {"fpfh"}:
        raise InvalidInputError(
            f"--mvdesc-weights: only an MVDesc descriptor uses a model, and --descriptor is {args.descriptor!r}; "
            "give --descriptor mvdesc or mvdesc+fpfh, or drop --mvdesc-weights"
        )
    # `none` is allowed: the test is off either way for files, and scripts may turn it off always.
    if args.max_free_space not in (_NOT_GIVEN, None) and not (source_is_folder and target_is_folder):
        name, spec = ("source", args.source) if not source_is_folder else ("target", args.target)
        raise InvalidInputError(
            f"--max-free-space: the free-space test reads the depth frames of two RGB-D sequence folders, and {name} "
            f"{spec!r} is not one; drop --max-free-space {args.max_free_space:g}"
        )


def _check_outputs(args: argparse.Namespace, weights: str) -> tuple[Path, ...]:
    """Refuses bad output paths before any work (`rmbp_rs.cli._outputs.check_output_files`);
    returns the input files, which the writers protect once more when they write."""
    inputs = [("source", args.source), ("target", args.target)]
    if os.path.isfile(weights):
        inputs.append(("--mvdesc-weights", weights))
    check_output_files(
        [(option, getattr(args, option[2:])) for option in _OUTPUT_OPTIONS],
        inputs,
        stdout=_STDOUT_OPTIONS,
        suffixes={"--png": ".png", "--ply": ".ply"},
    )
    return tuple(Path(p) for _, p in inputs if os.path.isfile(p))


def run_register(args: argparse.Namespace) -> int:
    """Runs `rmbp register`; returns 0 when registered, 1 when the evidence was too weak.
    Bad input raises `InvalidInputError` (the caller maps it to exit status 2)."""
    from rmbp_rs.render import render_registration_png, write_aligned_ply

    defaults = RegistrationConfig()
    weights = defaults.descriptors.mvdesc_weights if args.mvdesc_weights is _NOT_GIVEN else args.mvdesc_weights
    max_free_space = defaults.solve.max_free_space if args.max_free_space is _NOT_GIVEN else args.max_free_space
    config = RegistrationConfig(
        downsample=DownsampleConfig(voxel_size=args.voxel_size),
        keypoints=KeypointConfig(method=args.keypoints, max_count=args.max_keypoints),
        descriptors=DescriptorConfig(kind=args.descriptor, mvdesc_weights=weights),
        filter=FilterConfig(method=args.filter),
        solve=SolveConfig(
            method=args.solver,
            min_margin=args.min_margin,
            min_thickness_factor=args.min_thickness,
            max_free_space=max_free_space,
        ),
        refine=RefineConfig(icp=bool(args.icp)),
    )
    source_is_folder, target_is_folder = Path(args.source).is_dir(), Path(args.target).is_dir()
    _apply_frames(args, source_is_folder, target_is_folder)
    _check_inapplicable(args, config, source_is_folder, target_is_folder)
    # Before the inputs are read: building a fragment from a sequence folder takes seconds.
    inputs = _check_outputs(args, weights)
    source = _cli_input(args.source, args.source_frames, "source")
    target = _cli_input(args.target, args.target_frames, "target")

    result = register(source, target, config=config)
    summary = result.to_dict()
    summary["source"], summary["target"] = str(args.source), str(args.target)

    if args.json == STDOUT:
        print(json.dumps(summary, indent=2))
    elif args.json is not None:
        write_atomically(args.json, json.dumps(summary, indent=2) + "\n", protect=inputs)
    if args.matches is not None:
        pairs = result.putative_matches
        # Baseline filters have no belief: their hard keep/reject decision stands in (1 or 0).
        belief = result.belief if result.belief is not None else result.kept.astype(np.float64)
        text = format_belief_match_file(
            result.keypoints_source[pairs[:, 0]], result.keypoints_target[pairs[:, 1]], result.prior, belief
        )
        if args.matches == STDOUT:
            sys.stdout.write(text)
        else:
            write_atomically(args.matches, text, protect=inputs)
    if args.png is not None or args.ply is not None:
        points_source = np.asarray(load_cloud(source, name="source").points)
        points_target = np.asarray(load_cloud(target, name="target").points)
        if args.png is not None:
            title = f"{Path(args.source).name} -> {Path(args.target).name}: " + (
                f"{result.num_kept} kept, {result.num_inliers} in the consensus, fitness {result.fitness:.2f}" if result.converged else f"FAILED ({result.reason})"
            )
            render_registration_png(
                args.png,
                points_source,
                points_target,
                result.T_target_source,
                keypoints_source=result.keypoints_source,
                keypoints_target=result.keypoints_target,
                correspondence_set_kept=result.correspondence_set[result.inliers],
                correspondence_set_rejected=result.putative_matches[~inlier_mask(result)],
                title=title,
                protect=inputs,
            )
        if args.ply is not None:
            write_aligned_ply(args.ply, points_source, points_target, result.T_target_source, protect=inputs)

    # Standard output carries one machine-readable text when asked to; the summary then stays out of it.
    if not args.quiet and STDOUT not in (args.json, args.matches):
        T = result.T_target_source
        status = "registered" if result.converged else f"FAILED: {result.reason}"
        print(f"rmbp register: {status}")
        print(
            f"  matches {result.num_putative} putative, {result.num_kept} kept, {int(inlier_mask(result).sum())} kept and agreeing, "
            f"{result.num_inliers} in the consensus; "
            f"fitness {result.fitness:.3f}, inlier_rmse {result.inlier_rmse:.4f}"
        )
        print("  T_target_source =")
        for row in T:
            print("    " + " ".join(f"{v: .6f}" for v in row))
        for side in ("source", "target"):
            views = result.parameters.get(f"descriptor_views_{side}")
            if views and (views.get("2", 0) or views.get("1", 0) or views.get("0", 0)):
                print(
                    f"  MVDesc {side}: {views['3']} keypoints seen in 3 frames, {views['2']} in 2 and {views['1']} in 1 "
                    f"(views repeated), {views['0']} in none (left out of the matching)"
                )
        print("  seconds " + ", ".join(f"{k} {v:.2f}" for k, v in result.timings.items()))
    elif not result.converged:
        # --quiet (or the JSON on standard output) prints nothing on success; a failure still says why.
        print(f"rmbp register: FAILED: {result.reason}", file=sys.stderr)
    return 0 if result.converged else 1


if __name__ == "__main__":  # pragma: no cover - convenience for development
    root = argparse.ArgumentParser(prog="rmbp")
    add_register_command(root.add_subparsers(dest="command", required=True))
    parsed = root.parse_args()
    sys.exit(parsed.handler(parsed))
