"""`rmbp filter MATCH_FILE`: RMBP on a match file.

It reads the authors' match-file format (first line N, then `x1 y1 z1 x2 y2 z2 prior`), runs RMBP
and writes the kept matches in the same format with the belief as last column, as the authors'
program does, so their users can switch with no conversion. It also reads the 8-column files of
`rmbp register --matches` (`... prior belief`): the 7th column is the prior, and the 8th, that
run's belief, is not used.

The command never imports NumPy: the engine parses the file, filters and formats the kept
matches in one call (`_core.filter_match_file`), so start-up and file I/O stay small beside the
filter itself (benchmark `rmbp-filter-cli` of the harness's speed suite). Nor, on a plain command
line, argparse: `fast_arguments` reads the options below exactly as argparse would, and hands
anything else (help, abbreviations, a bad value, a missing argument) to argparse, which then
answers as usual.
"""

from __future__ import annotations

import os
import sys
import time

from rmbp_rs import TYPE_CHECKING, _core
from rmbp_rs._checks import check_float
from rmbp_rs._core import InvalidInputError
from rmbp_rs._files import write_atomically
from rmbp_rs.cli._outputs import STDOUT, check_output_files

if TYPE_CHECKING:
    import argparse
    from typing import Any

__all__ = ["add_filter_command", "fast_arguments"]

# The command's options, for `fast_arguments` (a test checks them against the argparse parser's):
# option string -> (destination, conversion) for options with a value, -> destination for flags.
_VALUED: dict[str, tuple[str, Any]] = {
    "-o": ("output", str),
    "--output": ("output", str),
    "--belief-threshold": ("belief_threshold", float),
    "--rigid-tolerance": ("rigid_tolerance", float),
    "--consensus": ("consensus", float),
    "--preset": ("preset", str),
}
_FLAGS = {"--scale-free": "scale_free", "--ranks-only": "ranks_only", "--json": "json"}
_PRESETS = ("rmbp_rs", "authors")
_DEFAULTS: dict[str, Any] = {
    "output": None,
    "belief_threshold": None,
    "rigid_tolerance": None,
    "consensus": None,
    "preset": "rmbp_rs",
    "scale_free": False,
    "ranks_only": False,
    "json": False,
}


class _Arguments:
    """What argparse's `Namespace` would hold for `rmbp filter ...` (attributes only)."""

    def __init__(self, **values: Any) -> None:
        self.__dict__.update(values)


def fast_arguments(argv: list[str]) -> Any | None:
    """The parsed arguments of `rmbp filter ARGV...` when the command line is plain (one match
    file; the options above, each whole, a value as the next word or after `=`, the last of a
    repeated option winning, as argparse), else `None`, and the caller asks argparse. A word
    that argparse might read otherwise (one starting with '-' where a value or the file is
    expected, `--`, an abbreviation, help) or a value it would refuse is never guessed at."""
    values = dict(_DEFAULTS)
    positional: list[str] = []
    words = iter(argv)
    for word in words:
        if word in _FLAGS:
            values[_FLAGS[word]] = True
            continue
        option, has_value, value = word.partition("=")
        if option in _VALUED and (has_value or word == option) and option.startswith("--" if has_value else "-"):
            if not has_value:
                value = next(words, None)
                if value is None or (value.startswith("-") and value != "-"):
                    return None
            destination, convert = _VALUED[option]
            try:
                values[destination] = convert(value)
            except ValueError:
                return None
            continue
        if word.startswith("-") and word != "-":
            return None
        positional.append(word)
    if len(positional) != 1 or values["preset"] not in _PRESETS:
        return None
    return _Arguments(command="filter", handler=_filter, match_file=positional[0], **values)


def add_filter_command(subparsers: Any) -> argparse.ArgumentParser:
    """Adds `rmbp filter ...` to an argparse sub-parser collection."""
    filt: argparse.ArgumentParser = subparsers.add_parser("filter", help="filter a match file with RMBP")
    filt.add_argument(
        "match_file", help="match file: N, then N lines `x1 y1 z1 x2 y2 z2 prior` (an 8th column, a belief as `register --matches` writes, is not used)"
    )
    filt.add_argument("-o", "--output", default=None, help="where to write the kept matches, in an existing folder ('-' for stdout; default MATCH_FILE's name + '.rmbp.txt')")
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
    filt.add_argument(
        "--scale-free",
        action="store_true",
        help="no unit anywhere (clouds of any scale; RMBPConfig.scale_free()): the graph on ranks only, as the paper, "
        "then the similarity consensus step, whose tolerance comes from the kept matches' own residuals",
    )
    filt.add_argument("--ranks-only", action="store_true", help="ranks only, no rigidity test and no consensus step: the paper's filter (any scale)")
    filt.add_argument(
        "--preset",
        choices=_PRESETS,
        default="rmbp_rs",
        help="'authors': the authors' published algorithm (RMBPConfig.authors(): one round, threshold 0.45, 20 sweeps)",
    )
    filt.add_argument("--json", action="store_true", help="print a JSON summary on stdout")
    filt.set_defaults(handler=_filter)
    return filt


def _filter(args: argparse.Namespace) -> int:
    options = _options(args)
    match_file = str(args.match_file)
    output = args.output if args.output is not None else f"{match_file}.rmbp.txt"
    # The input first, in the engine's words: a missing file says so, not that its default
    # output's folder is missing.
    if not os.path.exists(match_file):
        raise InvalidInputError(f"match_file: no such file {match_file!r}")
    check_output_files([("-o/--output", output)], [("match_file", match_file)], stdout=("-o/--output",))
    start = time.perf_counter()
    kept_text, num_matches, num_kept, iterations, converged, num_compatible, num_incompatible, lambda_, similarity = (
        _core.filter_match_file(str(args.match_file), repr(str(args.match_file)), options)
    )
    seconds = time.perf_counter() - start
    if output == STDOUT:
        sys.stdout.write(kept_text)
    else:
        write_atomically(output, kept_text, protect=(args.match_file,))
    summary = {
        "match_file": str(args.match_file),
        "output": str(output),
        "num_matches": num_matches,
        "num_kept": num_kept,
        "num_compatible": num_compatible,
        "num_incompatible": num_incompatible,
        "iterations": iterations,
        "converged": converged,
        "lambda": lambda_,
        "belief_threshold": options["belief_threshold"],
        "rigid_tolerance": options["rigid_tolerance"],
        "rigid_distance": options["rigid_distance"],
        "consensus_distance": options["consensus_distance"],
        "similarity_consensus": options["similarity_consensus"],
        # The similarity consensus step's T_target_source (scale x rotation in its 3x3 block), or None.
        "similarity": similarity,
        "seconds": seconds,
    }
    if args.json:
        import json  # only here: its import is a few ms of every run's start-up

        if output == "-":
            print(json.dumps(summary), file=sys.stderr)
        else:
            print(json.dumps(summary, indent=2))
    elif output != "-":
        print(f"kept {summary['num_kept']} of {summary['num_matches']} matches -> {output}")
    return 0


def _options(args: argparse.Namespace) -> dict[str, object]:
    """The engine options the flags ask for: `RMBPConfig()`'s (or `RMBPConfig.authors()`'s) with
    the flags' values, each checked as that field is (the messages name the field)."""
    if args.preset == "authors":
        if args.rigid_tolerance is not None or args.scale_free or args.ranks_only:
            raise InvalidInputError("--preset: the authors' algorithm has no rigidity test; drop --rigid-tolerance / --scale-free / --ranks-only")
        if args.consensus is not None:
            raise InvalidInputError("--consensus: the authors' algorithm has no consensus step")
        # Only this preset needs the config class (and the dataclasses import that comes with it).
        from rmbp_rs.config import RMBPConfig

        options = RMBPConfig.authors()._engine_options()
    else:
        # The engine's own defaults, which are RMBPConfig()'s (a test compares them key by key).
        options = _core.default_rmbp_options()
    for flag, given in (("--scale-free", args.scale_free), ("--ranks-only", args.ranks_only)):
        if given and args.rigid_tolerance is not None:
            raise InvalidInputError(f"{flag}: contradicts --rigid-tolerance ({flag} means no rigidity test)")
        if given and args.consensus is not None:
            raise InvalidInputError(f"{flag}: contradicts --consensus (a distance in the file's unit; {flag} has no unit)")
    if args.scale_free and args.ranks_only:
        raise InvalidInputError("--ranks-only: contradicts --scale-free (which adds the similarity consensus step); give one")
    if args.belief_threshold is not None:
        check_float("RMBPConfig", "belief_threshold", args.belief_threshold, low=0.0, high=1.0)
        options["belief_threshold"] = args.belief_threshold
    if args.rigid_tolerance is not None:
        try:
            check_float("RMBPConfig", "rigid_distance", args.rigid_tolerance, low=0.0, low_open=True)
        except InvalidInputError as error:
            raise InvalidInputError(f"--rigid-tolerance (RMBPConfig.rigid_distance): {str(error).split(': ', 1)[-1]}") from None
        # The absolute test replaces the relative one; the options (and --json) say so.
        options.update(rigid_distance=args.rigid_tolerance, rigid_tolerance=None)
    if args.scale_free or args.ranks_only:
        options.update(rigid_tolerance=None, rigid_distance=None, similarity_consensus=args.scale_free)
    if args.consensus is not None:
        check_float("RMBPConfig", "consensus_distance", args.consensus, low=0.0, low_open=True)
        options["consensus_distance"] = args.consensus
    return options
