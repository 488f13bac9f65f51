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
import sys
from typing import Sequence

from rmbp_rs._core import EngineFailure, InvalidInputError
from rmbp_rs.cli.demo import add_demo_command
from rmbp_rs.cli.filter import add_filter_command
from rmbp_rs.cli.fragments import add_fragments_command
from rmbp_rs.cli.register import add_register_command
from rmbp_rs.cli.train import add_train_command

__all__ = ["main"]


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="rmbp", description="Point-cloud matching with RMBP (Zhou et al. 2018).")
    commands = parser.add_subparsers(dest="command", required=True)
    add_demo_command(commands)
    add_filter_command(commands)
    add_register_command(commands)

    from rmbp_rs.bench.cli import add_bench_command

    add_bench_command(commands)
    add_fragments_command(commands)
    add_train_command(commands)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the `rmbp` console script; returns the exit status."""
    argv = list(sys.argv[1:] if argv is None else argv)
    args = _parser().parse_args(argv)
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
