"""`python -m mvdesc --data DIR --frames 0:600 --out weights.pt`: train MVDesc (as `rmbp train-mvdesc`)."""

import argparse
import sys

from mvdesc.cli import add_train_arguments, run_train

parser = add_train_arguments(argparse.ArgumentParser(prog="python -m mvdesc", description="Train MVDesc on a posed RGB-D sequence."))
sys.exit(run_train(parser.parse_args()))
