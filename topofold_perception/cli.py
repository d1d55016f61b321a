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
    p.add_argument("--split", choices=("train", "val", "test"), default=None,
                   help="only this split's episodes, the same ones (and frames) the full "
                        "dataset of this seed holds, until --frames (e.g. --frames 183 "
                        "--split test: the committed card's test split in ~3 min)")
    p.add_argument("--render-cues", action="store_true",
                   help="draw the jacket's trim (hem, cuff, collar bands, seams) and the "
                        "occlusion shading at layer edges (off: the sim's default look, which "
                        "the committed weights were trained on)")
    p.set_defaults(func=run_data)


def run_data(args: argparse.Namespace) -> int:
    from topofold_perception.data import PerceptionDataError, generate

    try:
        card = generate(args.out, args.frames, args.seed, args.workers, split=args.split,
                        cues=args.render_cues)
    except PerceptionDataError as err:
        raise SystemExit(f"topofold data perception: {err}") from err
    print(f"{card['frames']} frames from {card['episodes']} episodes in "
          f"{card['generation_wall_s']:.0f} s -> {args.out} (card: {args.out / 'CARD.md'})")
    return 0


def add_train_arguments(verbs: argparse._SubParsersAction) -> None:
    from topofold_perception.models import ModelConfig
    from topofold_perception.train import HEATMAP_LOSSES, TrainConfig

    d = TrainConfig()
    p = verbs.add_parser("perception", help="the shared keypoint + segmentation network")
    p.add_argument("--data", type=Path, nargs="+", required=True,
                   help="perception dataset(s): their train splits train, val splits validate")
    p.add_argument("--out", type=Path, default=Path("runs/perception/weights"),
                   help="folder for perception.pt, train.json and the curves (the committed "
                        "weights live in topofold_perception/weights)")
    p.add_argument("--steps", type=int, default=d.steps)
    p.add_argument("--batch", type=int, default=d.batch)
    p.add_argument("--lr", type=float, default=d.lr)
    p.add_argument("--seed", type=int, default=d.seed)
    p.add_argument("--threads", type=int, default=d.threads,
                   help="torch threads (1 leaves the other core to the rest of the machine)")
    p.add_argument("--max-train-frames", type=int, default=0, help="0 = all")
    p.add_argument("--sigma", type=float, default=d.heatmap_sigma_px,
                   help="heatmap target sigma in heatmap pixels (4 image pixels each at 256)")
    p.add_argument("--heatmap-loss", choices=HEATMAP_LOSSES, default=d.heatmap_loss,
                   help="bce: weighted binary cross-entropy; focal: CenterNet's focal loss, "
                        "normalised per node type")
    p.add_argument("--heatmap-stride", type=int, choices=(2, 4), default=None,
                   help="image pixels per heatmap pixel (default: the --init checkpoint's, "
                        "else 4); 2 adds a deconvolution to S/2 (warm-starts from a stride-4 "
                        "checkpoint)")
    p.add_argument("--depth", type=int, default=None,
                   help="transformer blocks (default: the --init checkpoint's, else "
                        f"{ModelConfig().depth}); more than --init's: the new ones start as "
                        "the identity")
    p.add_argument("--head-blocks", type=int, default=None,
                   help="residual 3x3 blocks before each head (default: the --init "
                        "checkpoint's, else 0); new ones start as the identity")
    p.add_argument("--time-limit-min", type=float, default=0.0,
                   help="stop early after this many minutes of training (0: none); the "
                        "steps done are recorded")
    p.add_argument("--rotate-deg", type=float, default=d.rotate_deg,
                   help="augmentation: rotate by up to +-DEG (0: none)")
    p.add_argument("--scale-jitter", type=float, default=d.scale_jitter,
                   help="augmentation: zoom by a factor in [1 - S, 1 + S] (0: none)")
    p.add_argument("--seg-weight-power", type=float, default=d.seg_weight_power,
                   help="layer class weights = pixel frequency ** -POWER")
    p.add_argument("--crop", action="store_true",
                   help="top-down: train on the garment's box resampled to the input (the "
                        "weights then run in two passes, frame then box)")
    p.add_argument("--crop-prob", type=float, default=d.crop_prob,
                   help="with --crop: the fraction of training frames cropped (the rest "
                        "whole, for the first pass)")
    p.add_argument("--crease-frame-weight", type=float, default=d.crease_frame_weight,
                   help="draw training frames that show a crease node this many times as "
                        "often as the others (1: uniform)")
    p.add_argument("--work-dir", type=Path, default=Path("runs/perception/train"),
                   help="where the resumable checkpoint is kept")
    p.add_argument("--init", type=Path, default=None,
                   help="start from this perception.pt (a second stage, warm restart)")
    p.add_argument("--tune-decoder-only", action="store_true",
                   help="no training: choose the peak decoder of --init again on the val "
                        "split(s) (--val-frames of them, 0 = all) and write it to --out")
    p.add_argument("--decoder-objective", choices=("f1", "extraction"), default="f1",
                   help="with --tune-decoder-only: f1 (each type's best F1@8px) or "
                        "extraction (from there, the most val frames, arm out of view, that "
                        "assemble into the truth's graph structure)")
    p.add_argument("--tta", choices=("none", "flip", "flip4"), default=None,
                   help="with --tune-decoder-only: test-time augmentation to tune the decoder "
                        "for and store with the weights (outputs averaged over the image and "
                        "its mirror: flip; also upside down: flip4; default: --init's own)")
    p.add_argument("--val-frames", type=int, default=0,
                   help="with --tune-decoder-only: val frames to tune on (0 = all)")
    p.add_argument("--resume", action="store_true",
                   help="continue from WORK_DIR/last.pt (same data and settings)")
    p.set_defaults(func=run_train)


def run_train(args: argparse.Namespace) -> int:
    from dataclasses import replace

    import torch

    from topofold_perception.data import PerceptionDataError
    from topofold_perception.models import ModelConfig
    from topofold_perception.train import TrainConfig, retune_decoder, train

    if not args.tune_decoder_only and (args.tta is not None
                                       or args.decoder_objective != "f1"):
        raise SystemExit("topofold train perception: --tta and --decoder-objective choose the "
                         "decoder of existing weights: add --tune-decoder-only (and --init)")
    if args.tune_decoder_only:
        if args.init is None:
            raise SystemExit("topofold train perception: --tune-decoder-only needs --init")
        try:
            decoder = retune_decoder(args.init, args.data, args.out, args.val_frames,
                                     args.threads, args.decoder_objective, args.tta)
        except (PerceptionDataError, ValueError, FileNotFoundError) as err:
            raise SystemExit(f"topofold train perception: {err}") from err
        found = (f", extraction successes {decoder['extraction_successes_start']} -> "
                 f"{decoder['extraction_successes']} of {decoder['extraction_frames']} "
                 f"(arm out of view)" if "extraction_successes" in decoder else "")
        print(f"decoder tuned on {decoder['val_frames']} val frames: mean F1@8px "
              f"{decoder['val_mean_f1_8px']:.3f}{found}, {decoder['peaks_by_type']} -> "
              f"{args.out / 'perception.pt'}")
        return 0
    try:
        cfg = TrainConfig(steps=args.steps, batch=args.batch, lr=args.lr, seed=args.seed,
                          threads=args.threads, max_train_frames=args.max_train_frames,
                          heatmap_sigma_px=args.sigma, heatmap_loss=args.heatmap_loss,
                          seg_weight_power=args.seg_weight_power, rotate_deg=args.rotate_deg,
                          scale_jitter=args.scale_jitter, crop=args.crop,
                          crop_prob=args.crop_prob,
                          crease_frame_weight=args.crease_frame_weight,
                          time_limit_s=args.time_limit_min * 60.0)
        changes = {k: v for k, v in (("heatmap_stride", args.heatmap_stride),
                                     ("depth", args.depth),
                                     ("head_blocks", args.head_blocks)) if v is not None}
        model_cfg = None
        if changes:
            base = ModelConfig()
            if args.init is not None:
                ckpt = torch.load(args.init, map_location="cpu", weights_only=True)
                base = ModelConfig.from_dict(ckpt["config"])
            model_cfg = replace(base, **changes)
        result = train(args.data, args.out, model_cfg=model_cfg, cfg=cfg,
                       work_dir=args.work_dir, resume=args.resume, init=args.init)
    except (PerceptionDataError, ValueError, FileNotFoundError) as err:
        raise SystemExit(f"topofold train perception: {err}") from err
    print(f"{result['parameters']} parameters, {result['train_frames']} training frames, "
          f"{result['train_wall_s'] / 60:.1f} min; val mean F1@8px "
          f"{result['val_mean_f1_8px']:.3f}, mean IoU {result['val_mean_iou']:.3f}; decoder "
          f"{result['peaks']} -> {args.out / 'perception.pt'}")
    return 0


def add_eval_arguments(verbs: argparse._SubParsersAction) -> None:
    from topofold.measure import add_json_flag, seed_range
    from topofold_perception.evaluate import TRACK_SEEDS
    from topofold_perception.geometry_cli import add_eval_arguments_geometry

    p = verbs.add_parser("perception",
                         help="the learned perception on a split: keypoint P/R/F1, layer IoU, "
                              "graph extraction (assembly vs template), tracking over folds")
    p.add_argument("--data", type=Path, required=True)
    p.add_argument("--weights", type=Path, default=None,
                   help="folder with perception.pt (default: the committed weights)")
    p.add_argument("--split", default="test", choices=["train", "val", "test"])
    p.add_argument("--limit", type=int, default=0, help="frames, 0 = all")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--track-seeds", type=seed_range,
                   default=list(TRACK_SEEDS),
                   help="fling seeds whose scripted folds the tracker runs over, A..B "
                        f"(default {TRACK_SEEDS[0]}..{TRACK_SEEDS[-1]}: ~1 min each)")
    p.add_argument("--no-tracking", action="store_true", help="skip the tracking table")
    p.add_argument("--figure", type=Path, default=None,
                   help="also write an overlay strip of predictions vs truth (PNG)")
    p.add_argument("--graph-figure", type=Path, default=None,
                   help="also write the assembled vs the template graph on one frame of each "
                        "kind, from the network's output (PNG)")
    add_json_flag(p)
    p.set_defaults(func=run_eval)
    add_eval_arguments_geometry(verbs)


def run_eval(args: argparse.Namespace) -> int:
    import sys

    from topofold_perception.data import PerceptionDataError
    from topofold_perception.evaluate import evaluate, overlay_strip

    if args.limit < 0:
        raise SystemExit(f"topofold eval perception: --limit {args.limit}: use 0 (all) or a "
                         "positive frame count")
    try:
        report = evaluate(args.data, args.weights, args.split, args.limit, args.threads,
                          track_seeds=() if args.no_tracking else tuple(args.track_seeds),
                          progress=sys.stderr.isatty() or not args.json,
                          graph_figure=args.graph_figure)
        if args.figure is not None:
            overlay_strip(args.data, args.figure, args.weights, args.split)
    except (PerceptionDataError, FileNotFoundError, ValueError) as err:
        raise SystemExit(f"topofold eval perception: {err}") from err
    report.emit(args.json)
    return 0
