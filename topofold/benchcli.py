"""``topofold bench ...``: measured benchmarks (tables, or one JSON object with --json)."""

from __future__ import annotations

import argparse
from pathlib import Path

from topofold.measure import add_json_flag, seed_range


def add_arguments(parser: argparse.ArgumentParser) -> None:
    verbs = parser.add_subparsers(dest="verb", metavar="BENCH", required=True)
    p = verbs.add_parser("sim", help="real-time factor of the simulated bench and its parts")
    p.add_argument("--ticks", type=int, default=60, help="control periods to time")
    p.add_argument("--seed", type=int, default=0)
    add_json_flag(p)
    p = verbs.add_parser("control", help="controller tick time; --ros: period jitter via ROS")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--sim-s", type=float, default=20.0, help="sim seconds of folding to time")
    p.add_argument("--ros", type=float, default=0.0, metavar="SECONDS",
                   help="also measure the period through the ROS graph for this long (wall)")
    p.add_argument("--domain-id", type=int, default=91)
    add_json_flag(p)
    p = verbs.add_parser("fold", help="success rate of the fold over seeded jackets, per mode")
    p.add_argument("--seeds", type=seed_range, default=seed_range("0..19"), metavar="A..B")
    p.add_argument("--mode", default="full,open_loop",
                   help="comma-separated modes: full, truth, open_loop, open_loop_truth "
                        "(default %(default)s)")
    p.add_argument("--garment", default="", metavar="JSON",
                   help="fix the jacket's shape (JSON of JacketParams fields) for every seed")
    p.add_argument("--max-folds", type=int, default=4)
    p.add_argument("--disturb", default="none", choices=("none", "nudge"),
                   help="nudge: once the arm lets go of its first pick-and-place, the garment "
                        "is slid 6-10 cm and turned 10-20 deg (seeded; in process only)")
    p.add_argument("--hem-fold", choices=("between", "corners"), default="between",
                   help="a hem's body fold: one grasp between its corners (default) or one "
                        "pick-and-place per corner (in process only)")
    p.add_argument("--jacobian", choices=("learned", "none"), default="learned",
                   help="none: the controller never uses J_f, the grasp point follows its own "
                        "planned path (the ablation of the learned Jacobian, as `control fold "
                        "--jacobian none`; in process only)")
    p.add_argument("--ros", action="store_true",
                   help="run every trial through the ROS node graph (topofold fold's launch)")
    p.add_argument("--workers", type=int, default=1, help="trials in parallel")
    p.add_argument("--out", type=Path, default=Path("runs/bench_fold"),
                   help="per-trial results, reused by a rerun (default %(default)s)")
    p.add_argument("--domain-id", type=int, default=120, help="first ROS_DOMAIN_ID (--ros)")
    p.add_argument("--perception-weights", default="", metavar="DIR",
                   help="a folder with perception.pt (default: the committed weights)")
    p.add_argument("--dynamics-weights", default="", metavar="DIR",
                   help="a folder with forward.pt (and feedback.pt, else the committed one), "
                        "e.g. topofold_dynamics/weights_pin (default: the committed weights)")
    p.add_argument("--render-cues", action="store_true",
                   help="draw the jackets with the sim's render cues (trim, occlusion shading), "
                        "as the weights in topofold_perception/weights_cues were trained")
    add_json_flag(p)
    p = verbs.add_parser("system", help="the sim_fold node graph through ROS: feedback rate, "
                                        "jitter, image-to-command latency, RTF, CPU per node")
    p.add_argument("--seed", type=int, default=7)
    p.add_argument("--mode", default="full", help="a topofold fold mode (default %(default)s)")
    p.add_argument("--max-folds", type=int, default=1)
    p.add_argument("--domain-id", type=int, default=93)
    add_json_flag(p)
    p = verbs.add_parser("dynamics", help="time per frame of correct + predict + Jacobian")
    p.add_argument("--frames", type=int, default=200, help="frames timed per graph size")
    p.add_argument("--threads", type=int, default=1, help="torch threads")
    add_json_flag(p)
    p = verbs.add_parser("perception", help="time per frame of extraction (network, peaks, "
                                            "assembly) and of the tracker, 256x256")
    p.add_argument("--frames", type=int, default=50,
                   help="timed extractions and tracked frames (each after one warm-up)")
    p.add_argument("--seed", type=int, default=0, help="first sim seed")
    p.add_argument("--states", type=int, default=3,
                   help="sim flings (seeds SEED..) the extractions cycle over, without --data")
    p.add_argument("--data", type=Path, default=None,
                   help="time extraction on this perception dataset's frames instead")
    p.add_argument("--split", default="test", choices=["train", "val", "test"])
    p.add_argument("--weights", type=Path, default=None,
                   help="folder with perception.pt (default: the committed weights)")
    p.add_argument("--threads", type=int, default=1, help="torch threads")
    add_json_flag(p)


def run(args: argparse.Namespace) -> int:
    if args.verb == "sim":
        from topofold_sim.bench import bench_sim

        bench_sim(args.ticks, args.seed).emit(args.json)
    elif args.verb == "control":
        from topofold_control.bench import bench_control

        bench_control(args.seed, args.sim_s, args.ros, args.domain_id).emit(args.json)
    elif args.verb == "fold":
        from topofold.benchfold import bench_fold

        bench_fold(args.seeds, [m for m in args.mode.split(",") if m], args.max_folds,
                   args.garment, args.ros, args.workers, args.out,
                   args.domain_id, args.perception_weights, args.disturb,
                   args.hem_fold, args.render_cues,
                   args.dynamics_weights, args.jacobian).emit(args.json)
    elif args.verb == "system":
        from topofold.benchsystem import bench_system

        bench_system(args.seed, args.mode, args.max_folds, args.domain_id).emit(args.json)
    elif args.verb == "dynamics":
        from topofold_dynamics.bench import bench_dynamics

        bench_dynamics(args.frames, threads=args.threads).emit(args.json)
    elif args.verb == "perception":
        from topofold_perception.bench import BenchInputError, bench_perception
        from topofold_perception.data import PerceptionDataError

        try:
            report = bench_perception(args.frames, args.weights, args.data, args.split,
                                      args.seed, args.states, args.threads)
        except (BenchInputError, PerceptionDataError, FileNotFoundError) as err:
            raise SystemExit(f"topofold bench perception: {err}") from err
        report.emit(args.json)
    return 0
