"""``topofold data | train | eval``: each package adds its own verbs (DATASET / MODEL).

A package's ``cli`` module may define ``add_data_arguments(verbs)``,
``add_train_arguments(verbs)`` and ``add_eval_arguments(verbs)``: each adds its subparsers to
``verbs`` and sets ``func`` (``run(args) -> int``) on them with ``set_defaults``. The packages
are listed in ``PACKAGES``; this module only dispatches.

    topofold data folds --episodes 200 --seed 1 --out data/folds
    topofold train dynamics --data data/folds
    topofold eval dynamics --data data/folds
"""

from __future__ import annotations

import argparse
import importlib

PACKAGES = ("topofold_dynamics.cli", "topofold_perception.cli")
METAVAR = {"data": "DATASET", "train": "MODEL", "eval": "MODEL"}


def _add(parser: argparse.ArgumentParser, kind: str) -> None:
    verbs = parser.add_subparsers(dest="verb", metavar=METAVAR[kind], required=True)
    for name in PACKAGES:
        hook = getattr(importlib.import_module(name), f"add_{kind}_arguments", None)
        if hook is not None:
            hook(verbs)


def _run(args: argparse.Namespace) -> int:
    return int(args.func(args))


class _Command:
    """``add_arguments`` / ``run`` for one of data, train, eval (the top-level CLI's shape)."""

    def __init__(self, kind: str) -> None:
        self.kind = kind

    def add_arguments(self, parser: argparse.ArgumentParser) -> None:
        _add(parser, self.kind)

    def run(self, args: argparse.Namespace) -> int:
        return _run(args)


data = _Command("data")
train = _Command("train")
eval = _Command("eval")  # noqa: A001 - the command's name
