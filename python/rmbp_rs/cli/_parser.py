"""The `rmbp` command's argparse parser (every command, or the one asked for).

Its own module so that `rmbp filter`, whose plain command lines `rmbp_rs.cli.filter.fast_arguments`
reads without argparse, never imports it: argparse, with the `re`, `enum` and `gettext` it brings,
was about 20 ms of that command's start-up (benches/RESULTS.md).
"""

from __future__ import annotations

import argparse
import os
import sys

from rmbp_rs import TYPE_CHECKING
from rmbp_rs.cli import _COMMANDS

if TYPE_CHECKING:
    from typing import Any

__all__ = ["parser"]


class _HelpFormatter(argparse.HelpFormatter):
    """argparse's formatter, sized to the terminal without `shutil`: argparse makes a formatter
    for every argument it adds, and the one it defaults to imports shutil (with bz2, lzma and
    zlib, about 4 ms of a command's start-up) for the terminal width alone."""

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


def parser(only: str | None = None) -> argparse.ArgumentParser:
    """The `rmbp` parser with every command, or with `only` that one (same arguments and help)."""
    top = _ArgumentParser(prog="rmbp", description="Point-cloud matching with RMBP (Zhou et al. 2018).")
    # `prog` given: argparse would otherwise make a formatter to work it out (it is "rmbp").
    commands = top.add_subparsers(dest="command", required=True, prog="rmbp", parser_class=_ArgumentParser)
    for name, add in _COMMANDS.items():
        if only is None or name == only:
            add(commands)
    return top
