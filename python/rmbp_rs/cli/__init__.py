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
`add_<command>_command` and sets the handler `main` calls. Output paths are checked before any
work (`_outputs.py`). Exit status: the handler's, 2 bad input, 3 an engine failure, 141 standard
output closed early (`EXIT_BROKEN_PIPE`).
"""

from __future__ import annotations

import importlib.util
import os
import sys
from importlib import import_module

from rmbp_rs import TYPE_CHECKING
from rmbp_rs._core import EngineFailure, InvalidInputError
from rmbp_rs.cli.filter import fast_arguments

if TYPE_CHECKING:
    from typing import Any, Callable, Sequence

__all__ = ["main"]

# The exit status after the reader of standard output went away (`rmbp register ... | head`):
# 128 + SIGPIPE, what a shell reports for a command that a closed pipe ended. Not 1, which
# `rmbp register` and `rmbp demo` use for "the evidence was too weak".
EXIT_BROKEN_PIPE = 141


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
        status = int(args.handler(args))
        # Flushed here rather than at exit, so that a reader that has gone raises
        # BrokenPipeError inside this `try` (Python docs, signal module, "Note on SIGPIPE").
        sys.stdout.flush()
        return status
    except BrokenPipeError:
        _discard_stdout()
        return EXIT_BROKEN_PIPE
    except InvalidInputError as exc:
        print(f"rmbp {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except EngineFailure as exc:
        print(f"rmbp {args.command}: {exc}", file=sys.stderr)
        return 3
    except ModuleNotFoundError as exc:
        # An optional dependency a command needs (the wheel needs NumPy only): say which extra
        # installs it, instead of a traceback.
        module = (exc.name or "").split(".")[0]
        extra = _EXTRAS.get(module)
        if args.command == "bench" and extra not in (None, "ray"):
            extra = "bench"  # the harness's extra has every peer
        # Only a module that is not there at all: a broken install, or a missing submodule of
        # one that is, is not a missing extra and keeps its traceback.
        if module not in _EXTRAS or extra is None or importlib.util.find_spec(module) is not None:
            raise
        print(f"rmbp {args.command}: error: this needs {module}, which is not installed: pip install 'rmbp_rs[{extra}]'", file=sys.stderr)
        return 2


# The optional dependencies' top-level modules and the extra (pyproject.toml) that installs each.
_EXTRAS = {"open3d": "registration", "matplotlib": "registration", "torch": "mvdesc", "PIL": "mvdesc", "faiss": "bench", "kiss_matcher": "bench", "ray": "ray"}


def _discard_stdout() -> None:
    """Points standard output's descriptor at /dev/null, so that the flush at interpreter exit
    does not raise a second BrokenPipeError (and a traceback) on the closed pipe."""
    try:
        descriptor = sys.stdout.fileno()
    except (AttributeError, ValueError, OSError):
        return  # not a real file (a test's capture): nothing is flushed to a pipe at exit
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, descriptor)
    finally:
        os.close(devnull)


if __name__ == "__main__":
    sys.exit(main())
