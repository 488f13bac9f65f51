"""The `rmbp` command.

    rmbp demo [--png OUT.png] [--inverse] [--seed S] [--json]
    rmbp demo --stress [--inlier-ratio R] [--seed S] [--json]
    rmbp filter MATCH_FILE [-o OUT] [--belief-threshold T] [--json]
    rmbp register SOURCE TARGET [...]            (see `rmbp register --help`)
    rmbp fragments SEQUENCE_DIR OUT_DIR [--frames-per-fragment 50]
    rmbp train-mvdesc --data DIR --frames 0:600 --out weights.pt [...]  (see `rmbp train-mvdesc --help`)
    rmbp bench SUITE [--data DIR ...] [--out DIR] ...  (see `rmbp bench --help`)
    rmbp bench report DIR

One module per command, parsing and printing only: `demo.py`, `filter.py`, `register.py`,
`fragments.py`, `train.py` here, `rmbp bench` in `rmbp_rs.bench.cli`. Each adds its sub-parser with
`add_<command>_command` and sets the handler `main` calls.
"""

from __future__ import annotations

import argparse
import os
import sys
from importlib import import_module

from rmbp_rs import TYPE_CHECKING
from rmbp_rs._core import EngineFailure, InvalidInputError

if TYPE_CHECKING:
    from typing import Any, Callable, Sequence

__all__ = ["main"]


def _adder(module: str, function: str) -> Callable[[Any], Any]:
    def add(subparsers: Any) -> Any:
        return getattr(import_module(module), function)(subparsers)

    return add


# Each command's module is imported only when its sub-parser is built, and `main` builds only
# the command asked for: `rmbp filter FILE` never imports the harness, torch or Open3D.
_COMMANDS: dict[str, Callable[[Any], Any]] = {
    "demo": _adder("rmbp_rs.cli.demo", "add_demo_command"),
    "filter": _adder("rmbp_rs.cli.filter", "add_filter_command"),
    "register": _adder("rmbp_rs.cli.register", "add_register_command"),
    "bench": _adder("rmbp_rs.bench.cli", "add_bench_command"),
    "fragments": _adder("rmbp_rs.cli.fragments", "add_fragments_command"),
    "train-mvdesc": _adder("rmbp_rs.cli.train", "add_train_command"),
}


class _HelpFormatter(argparse.HelpFormatter):
    """argparse's formatter, sized to the terminal without `shutil`: argparse makes a formatter
    for every argument it adds, and the one it defaults to imports shutil (with bz2, lzma and
    zlib, about 4 ms of `rmbp filter`'s start-up) for the terminal width alone."""

    def __init__(self, prog: str, indent_increment: int = 2, max_help_position: int = 24, width: int | None = None):
        super().__init__(prog, indent_increment, max_help_position, _terminal_columns() if width is None else width)


def _terminal_columns() -> int:
    """The terminal's width as `shutil.get_terminal_size` gives it: `$COLUMNS`, else the width of
    standard output's terminal, else 80."""
    try:
        columns = int(os.environ.get("COLUMNS", "0"))
    except ValueError:
        columns = 0
    if columns <= 0:
        try:
            columns = os.get_terminal_size(sys.__stdout__.fileno()).columns if sys.__stdout__ is not None else 0
        except (AttributeError, ValueError, OSError):
            columns = 0
    return columns if columns > 0 else 80


class _ArgumentParser(argparse.ArgumentParser):
    """An ArgumentParser whose help formatter is `_HelpFormatter` unless told otherwise (for the
    command's own parser and each sub-command's)."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        kwargs.setdefault("formatter_class", _HelpFormatter)
        super().__init__(*args, **kwargs)


def _parser(only: str | None = None) -> argparse.ArgumentParser:
    """The `rmbp` parser with every command, or with `only` that one (same arguments and help)."""
    parser = _ArgumentParser(prog="rmbp", description="Point-cloud matching with RMBP (Zhou et al. 2018).")
    # `prog` given: argparse would otherwise make a formatter to work it out (it is "rmbp").
    commands = parser.add_subparsers(dest="command", required=True, prog="rmbp", parser_class=_ArgumentParser)
    for name, add in _COMMANDS.items():
        if only is None or name == only:
            add(commands)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the `rmbp` console script; returns the exit status."""
    argv = list(sys.argv[1:] if argv is None else argv)
    args = _parser(argv[0] if argv and argv[0] in _COMMANDS else None).parse_args(argv)
    args.argv = argv
    try:
        return int(args.handler(args))
    except InvalidInputError as exc:
        print(f"rmbp {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except EngineFailure as exc:
        print(f"rmbp {args.command}: {exc}", file=sys.stderr)
        return 3


if __name__ == "__main__":
    sys.exit(main())
