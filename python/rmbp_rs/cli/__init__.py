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

import sys
from importlib import import_module

from rmbp_rs import TYPE_CHECKING
from rmbp_rs._core import EngineFailure, InvalidInputError
from rmbp_rs.cli.filter import fast_arguments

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


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the `rmbp` console script; returns the exit status."""
    argv = list(sys.argv[1:] if argv is None else argv)
    args = fast_arguments(argv[1:]) if argv and argv[0] == "filter" else None
    if args is None:
        from rmbp_rs.cli._parser import parser

        args = parser(argv[0] if argv and argv[0] in _COMMANDS else None).parse_args(argv)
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
