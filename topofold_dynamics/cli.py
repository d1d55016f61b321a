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


WEIGHTS_DIR = Path(__file__).parent / "weights"


def weights_folder(weights_dir: Path | str | None) -> Path:
    """A dynamics weights folder (None or "": the committed one), checked to hold forward.pt
    (it may hold feedback.pt; ``train.load_models``); FileNotFoundError names what is missing.
    Light (no torch), so ``fold`` and ``bench fold`` check their argument before a run."""
    folder = Path(weights_dir) if weights_dir else WEIGHTS_DIR
    if not (folder / "forward.pt").exists():
        raise FileNotFoundError(f"{folder}: no forward.pt there (a dynamics weights folder "
                                "needs forward.pt, and may have feedback.pt)")
    return folder
# name -> (model kind, region step on): the models one training run writes
MODELS = {"forward": ("forward", True), "forward_no_regions": ("forward", False),
          "feedback": ("feedback", True)}


def add_train_arguments(verbs: argparse._SubParsersAction) -> None:
    p = verbs.add_parser("dynamics", help="f_forward, its no-region ablation and f_feedback")
    p.add_argument("--data", type=Path, action="append", required=True,
                   help="a fold dataset folder (repeatable)")
    p.add_argument("--out-dir", type=Path, default=Path("runs/train"),
                   help=f"where NAME.pt goes (the committed ones: {WEIGHTS_DIR})")
    p.add_argument("--only", choices=list(MODELS), action="append",
                   help="train only these (repeatable; default all)")
    p.add_argument("--epochs", type=int, default=40)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--steps", type=int, default=3, help="message-passing steps K")
    p.add_argument("--latent", type=int, default=32)
    p.add_argument("--hidden", type=int, default=32, help="MLP hidden width")
    p.add_argument("--history", type=int, default=4, help="f_feedback's history length l")
    p.add_argument("--max-samples", type=int, default=0, help="per split, 0 = all")
    p.add_argument("--stride", type=int, default=1,
                   help="train on every N-th transition (validation uses all)")
    p.add_argument("--batch-size", type=int, default=64)
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--lr-decay", type=float, default=0.93, help="per epoch")
    p.add_argument("--noise-mm", type=float, default=1.0,
                   help="f_forward's training noise on input positions (0 = off)")
    p.add_argument("--rollout-steps", type=int, default=0,
                   help="f_forward: also train on open-loop rollouts of this many ticks (0 = off)")
    p.add_argument("--rollout-weight", type=float, default=0.1)
    p.add_argument("--relative", action="store_true",
                   help="f_forward (and its ablation) in no fixed frame on the table: no "
                   "absolute x, y; region centres as offsets; p_j - p_i on every edge")
    p.add_argument("--gripper-offsets", action="store_true",
                   help="f_forward (and its ablation): every node of a held graph gets its "
                   "offset to the gripper, not just the grasped node")
    p.add_argument("--ema", type=float, default=0.0,
                   help="validate and keep an exponential moving average of the weights with "
                   "this decay per step (e.g. 0.999; 0 = off)")
    p.add_argument("--garment-shift", action="store_true",
                   help="f_forward: a second decoder gives each garment one shift, from its mean "
                   "latent, added to every node's displacement")
    p.add_argument("--no-velocity", action="store_true",
                   help="f_forward: do not see the nodes' velocities")
    p.add_argument("--global-region", action="store_true",
                   help="f_forward: the region step also sums the whole garment as one region")
    p.add_argument("--patience", type=int, default=6,
                   help="stop after this many epochs without a better validation figure")
    p.add_argument("--select", choices=["one_step", "rollout"], default="one_step",
                   help="f_forward: keep the epoch with the best one-step validation loss, "
                   "or with the lowest open-loop rollout error over the validation folds")
    p.add_argument("--time-limit-min", type=float, default=0.0,
                   help="per model: stop after the epoch that passes this many minutes "
                   "(loading its samples included), "
                   "keeping the best epoch so far (0 = no limit)")
    p.add_argument("--pin-mm", type=float, default=0.0,
                   help="f_forward (and its ablation): a grasped node this close to the gripper "
                   "moves with it (0 = off; for trained weights set model_config's pin_m)")
    p.set_defaults(func=run_train)


def run_train(args: argparse.Namespace) -> int:
    from topofold_dynamics.model import ModelConfig
    from topofold_dynamics.train import TrainConfig, train

    for name in args.only or list(MODELS):
        kind, regions = MODELS[name]
        out = args.out_dir / f"{name}.pt"
        result = train(args.data, out, ModelConfig(steps=args.steps, latent=args.latent,
                                                   hidden=args.hidden, regions=regions,
                                                   history=args.history,
                                                   relative=args.relative and kind == "forward",
                                                   gripper_offsets=args.gripper_offsets
                                                   and kind == "forward",
                                                   pin_m=args.pin_mm * 1e-3
                                                   if kind == "forward" else 0.0,
                                                   global_region=args.global_region
                                                   and kind == "forward" and regions,
                                                   garment_shift=args.garment_shift
                                                   and kind == "forward",
                                                   velocity=not (args.no_velocity
                                                                 and kind == "forward")),
                       TrainConfig(epochs=args.epochs, seed=args.seed, lr=args.lr,
                                   lr_decay=args.lr_decay,
                                   batch_size=args.batch_size, stride=args.stride,
                                   noise_m=args.noise_mm * 1e-3,
                                   noise_step_m=0.6 * args.noise_mm * 1e-3,
                                   rollout_steps=args.rollout_steps,
                                   rollout_weight=args.rollout_weight,
                                   max_samples_per_split=args.max_samples,
                                   select=args.select if kind == "forward" else "one_step",
                                   ema=args.ema, patience=args.patience,
                                   time_limit_s=args.time_limit_min * 60.0),
                       kind=kind)
        what = ("val rollout error (mm)" if result["select"] == "rollout"
                else "val loss (normalised)")
        print(f"{name}: best {what} {result['best_val']:.4f} after "
              f"{result['epochs']} epochs ({result['stopped']}) on "
              f"{result['train_samples']} samples, "
              f"{result['wall_s']:.0f} s -> {out} and {out.with_suffix('.curve.png')}",
              flush=True)
    return 0


def add_eval_arguments(verbs: argparse._SubParsersAction) -> None:
    from topofold.measure import add_json_flag, seed_range

    p = verbs.add_parser("dynamics", help="f_forward, its ablation and f_feedback against "
                         "baselines: one-step, rollouts, correction, Jacobian")
    p.add_argument("--data", type=Path, action="append", required=True,
                   help="a fold dataset folder (repeatable)")
    p.add_argument("--model", action="append", default=[], metavar="NAME=PATH",
                   help="a checkpoint to evaluate (repeatable; default: the committed "
                        f"{', '.join(MODELS)} in {WEIGHTS_DIR})")
    p.add_argument("--split", default="test", choices=["train", "val", "test"])
    p.add_argument("--max-episodes", type=int, default=0)
    p.add_argument("--sim-seeds", type=seed_range, default=None,
                   help="seeds A..B of fresh sim folds for the Jacobian check against the "
                        "simulator (default 900..901)")
    p.add_argument("--no-sim-jacobian", action="store_true",
                   help="skip the Jacobian check against the simulator")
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
    if not models:
        models = {name: WEIGHTS_DIR / f"{name}.pt" for name in MODELS}
        missing = [str(p) for p in models.values() if not p.exists()]
        if missing:
            raise SystemExit(f"committed weights missing: {missing}; train them with "
                             f"`topofold train dynamics --data DIR --out-dir {WEIGHTS_DIR}`")
    seeds = () if args.no_sim_jacobian else tuple(args.sim_seeds or (900, 901))
    evaluate(args.data, models, args.split, args.max_episodes, seeds,
             progress=not args.json).emit(args.json)
    return 0
