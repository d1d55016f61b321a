"""The dynamics package's verbs for ``topofold data | train | eval`` (see topofold.modelcli).

    topofold data folds --episodes 200 --seed 1 --out data/folds
    topofold train dynamics --data data/folds --out topofold_dynamics/weights/forward.pt
    topofold eval dynamics --data data/folds
"""

from __future__ import annotations

import argparse
from pathlib import Path


def add_data_arguments(verbs: argparse._SubParsersAction) -> None:
    p = verbs.add_parser("folds", help="simulated pick-and-place folds at the control rate")
    p.add_argument("--episodes", type=int, required=True)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--max-folds", type=int, default=3, help="folds per episode, at most")
    p.set_defaults(func=run_data)


def run_data(args: argparse.Namespace) -> int:
    from topofold_dynamics.data import generate

    if args.episodes < 1:
        raise SystemExit("topofold data folds: --episodes must be at least 1")
    card = generate(args.out, args.episodes, args.seed, args.workers, args.max_folds)
    print(f"{card['episodes']} episodes, {card['transitions']} transitions in "
          f"{card['generation_wall_s']:.0f} s -> {args.out} (card: {args.out / 'CARD.md'})")
    return 0


def add_train_arguments(verbs: argparse._SubParsersAction) -> None:
    p = verbs.add_parser("dynamics", help="the predictive GNN f_forward")
    p.add_argument("--data", type=Path, required=True)
    p.add_argument("--out", type=Path, default=Path("runs/train/forward.pt"))
    p.add_argument("--epochs", type=int, default=30)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--steps", type=int, default=3, help="message-passing steps K")
    p.add_argument("--no-regions", action="store_true", help="the ablation without f_R")
    p.add_argument("--max-samples", type=int, default=0, help="per split, 0 = all")
    p.set_defaults(func=run_train)


def run_train(args: argparse.Namespace) -> int:
    from topofold_dynamics.model import ModelConfig
    from topofold_dynamics.train import TrainConfig, train

    result = train(args.data, args.out, ModelConfig(steps=args.steps,
                                                    regions=not args.no_regions),
                   TrainConfig(epochs=args.epochs, seed=args.seed,
                               max_samples_per_split=args.max_samples))
    print(f"best val MSE {result['best_val_mse']:.4f} (normalised displacement) after "
          f"{result['epochs']} epochs on {result['train_samples']} transitions, "
          f"{result['wall_s']:.0f} s -> {args.out} and {args.out.with_suffix('.curve.png')}")
    return 0


def add_eval_arguments(verbs: argparse._SubParsersAction) -> None:
    from topofold.measure import add_json_flag

    p = verbs.add_parser("dynamics", help="one-step error of f_forward against baselines")
    p.add_argument("--data", type=Path, required=True)
    p.add_argument("--model", action="append", default=[], metavar="NAME=PATH",
                   help="a checkpoint to evaluate (repeatable)")
    p.add_argument("--split", default="test", choices=["train", "val", "test"])
    p.add_argument("--max-samples", type=int, default=0)
    add_json_flag(p)
    p.set_defaults(func=run_eval)


def run_eval(args: argparse.Namespace) -> int:
    from topofold_dynamics.evaluate import evaluate

    models = {}
    for item in args.model:
        name, _, path = item.partition("=")
        if not path:
            raise SystemExit(f"--model {item!r}: use NAME=PATH")
        models[name] = Path(path)
    evaluate(args.data, models, args.split, args.max_samples).emit(args.json)
    return 0
