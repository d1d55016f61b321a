"""The perception package's verbs for ``topofold data | train | eval`` (see topofold.modelcli).

    topofold data perception --frames 3000 --seed 0 --out data/perception
    topofold train perception --data data/perception --out topofold_perception/weights
    topofold eval perception --data data/perception
"""

from __future__ import annotations

import argparse
from pathlib import Path


def add_data_arguments(verbs: argparse._SubParsersAction) -> None:
    p = verbs.add_parser("perception", help="rendered sim frames with keypoint, layer and "
                                            "graph labels")
    p.add_argument("--frames", type=int, required=True)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--workers", type=int, default=1,
                   help="sim processes (spawned); one per free core")
    p.set_defaults(func=run_data)


def run_data(args: argparse.Namespace) -> int:
    from topofold_perception.data import PerceptionDataError, generate

    try:
        card = generate(args.out, args.frames, args.seed, args.workers)
    except PerceptionDataError as err:
        raise SystemExit(f"topofold data perception: {err}") from err
    print(f"{card['frames']} frames from {card['episodes']} episodes in "
          f"{card['generation_wall_s']:.0f} s -> {args.out} (card: {args.out / 'CARD.md'})")
    return 0
