"""`rmbp fragments SEQUENCE_DIR OUT_DIR`: fuses an RGB-D sequence into fragments; the work is in
`rmbp_rs.fragments`."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from rmbp_rs._core import InvalidInputError
from rmbp_rs.cli._outputs import check_output_folder

__all__ = ["add_fragments_command"]


def add_fragments_command(subparsers: Any) -> argparse.ArgumentParser:
    """Adds `rmbp fragments ...` to an argparse sub-parser collection."""
    frag: argparse.ArgumentParser = subparsers.add_parser("fragments", help="fuse an RGB-D sequence into fragments (TSDF)")
    frag.add_argument("sequence_dir", type=Path, help="folder in the 3DMatch / 7-Scenes layout")
    frag.add_argument(
        "out_dir",  # a str: Path('') would read as '.', the current folder
        help="where fragment_000.ply/.json, ... are written (a folder, created with its parents if missing; not inside sequence_dir)",
    )  # fmt: skip
    frag.add_argument("--frames-per-fragment", type=int, default=50, help="consecutive frames per fragment (default 50)")
    frag.add_argument("--start", type=int, default=None, help="first frame id (default: the sequence's first)")
    frag.add_argument("--stop", type=int, default=None, help="frame id to stop before (default: after the last)")
    frag.add_argument("--voxel-size", type=float, default=0.01, help="TSDF voxel size in metres (default 0.01)")
    frag.add_argument("--depth-max", type=float, default=3.0, help="ignore depth beyond this, metres (default 3)")
    frag.add_argument("--color", action="store_true", help="fuse colour too (about 60%% slower)")
    frag.add_argument("--no-cache", action="store_true", help="rebuild even when a cached fragment exists")
    frag.add_argument("--quiet", action="store_true", help="no progress bar")
    frag.set_defaults(handler=_fragments)
    return frag


def _fragments(args: argparse.Namespace) -> int:
    from rmbp_rs.fragments import build_fragments

    if args.frames_per_fragment < 1:
        raise InvalidInputError(f"--frames-per-fragment: expected an int >= 1, got {args.frames_per_fragment}")
    # Before any frame is fused: the fragments must not land among the user's frames.
    check_output_folder("out_dir", str(args.out_dir), [("sequence_dir", str(args.sequence_dir))])
    paths = build_fragments(
        args.sequence_dir,
        Path(args.out_dir),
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
