"""``topofold data ...``: dataset generation in the sim (progress bars, seeds, dataset cards).

    topofold data folds --episodes 200 --seed 1 --out data/folds   # the dynamics models' data
"""

from __future__ import annotations

import argparse
from pathlib import Path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    verbs = parser.add_subparsers(dest="verb", metavar="DATASET", required=True)
    p = verbs.add_parser("folds", help="simulated pick-and-place folds at the control rate")
    p.add_argument("--episodes", type=int, required=True)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--max-folds", type=int, default=3, help="folds per episode, at most")


def run(args: argparse.Namespace) -> int:
    from topofold_dynamics.data import generate

    if args.episodes < 1:
        raise SystemExit("topofold data folds: --episodes must be at least 1")
    card = generate(args.out, args.episodes, args.seed, args.workers, args.max_folds)
    print(f"{card['episodes']} episodes, {card['transitions']} transitions in "
          f"{card['generation_wall_s']:.0f} s -> {args.out} (card: {args.out / 'CARD.md'})")
    return 0
