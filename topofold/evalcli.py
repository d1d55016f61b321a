"""``topofold eval ...``: measured evaluation of the learned models (tables or --json)."""

from __future__ import annotations

import argparse


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from topofold_dynamics.cli import add_eval_arguments

    add_eval_arguments(parser)


def run(args: argparse.Namespace) -> int:
    from topofold_dynamics.cli import run_eval

    return run_eval(args)
