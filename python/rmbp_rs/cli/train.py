"""`rmbp train-mvdesc --data DIR --frames 0:600 --out weights.pt ...`: trains MVDesc (`mvdesc.training`).

The arguments are `mvdesc.cli`'s, shared with `python -m mvdesc`; torch is imported only when the
command runs.
"""

from __future__ import annotations

import argparse
from typing import Any

__all__ = ["add_train_command"]


def add_train_command(subparsers: Any) -> argparse.ArgumentParser:
    """Adds `rmbp train-mvdesc ...` to an argparse sub-parser collection."""
    from mvdesc.cli import add_train_arguments

    parser: argparse.ArgumentParser = subparsers.add_parser(
        "train-mvdesc",
        help="train the MVDesc descriptor on a posed RGB-D sequence",
        description="Trains MVDesc (double-margin contrastive loss, pairs made on the fly) and writes OUT (weights), "
        "OUT.ckpt (resumable checkpoint: w.pt.ckpt for --out w.pt), the curve of loss and accuracy (w.curve.png) and the training record (w.json). "
        "Defaults are the paper's optimiser (SGD 1e-4, momentum 0.9, weight decay 5e-4, batch 256).",
    )
    add_train_arguments(parser)
    parser.set_defaults(handler=_run)
    return parser


def _run(args: argparse.Namespace) -> int:
    from mvdesc.cli import run_train

    return run_train(args)
