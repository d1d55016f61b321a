"""``topofold eval perception-geometry``: the geometric half of perception measured on frames
made in-process by the simulator, with ground-truth keypoints and segmentation (optionally
corrupted), so it runs before any network is trained.

    topofold eval perception-geometry --seeds 0..9
    topofold eval perception-geometry --seeds 0..9 --keypoint-noise-px 1.5 --dropout 0.05
    topofold eval perception-geometry --seeds 0..4 --no-tracking --json

Hooked into ``topofold eval`` by ``add_eval_arguments_geometry(verbs)`` (called from
``topofold_perception.cli.add_eval_arguments``).
"""

from __future__ import annotations

import argparse
import sys

import numpy as np

from topofold.measure import Report, add_json_flag, seed_range


def add_eval_arguments_geometry(verbs) -> None:
    p = verbs.add_parser("perception-geometry",
                         help="graph extraction (assembly vs template) and tracking on sim "
                              "frames with ground-truth keypoints/segmentation")
    p.add_argument("--seeds", type=seed_range, default=list(range(10)),
                   help="fling seeds, A..B (default 0..9)")
    p.add_argument("--keypoint-noise-px", type=float, default=0.0,
                   help="std of Gaussian pixel noise added to the truth keypoints")
    p.add_argument("--dropout", type=float, default=0.0,
                   help="probability of dropping each truth keypoint")
    p.add_argument("--border-flip", type=float, default=0.0,
                   help="probability of a label pixel on a class border taking a neighbour's")
    p.add_argument("--no-tracking", action="store_true",
                   help="skip the tracking table (it renders every control tick)")
    add_json_flag(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from topofold_perception.evaluate_graph import (
        TruthNoise,
        extraction_table,
        sim_frames,
        tracking_table,
        truth_output,
    )
    from topofold_perception.types import CameraModel
    from topofold_sim.session import SimSession

    try:
        noise = TruthNoise(args.keypoint_noise_px, args.dropout, args.border_flip)
    except ValueError as err:
        print(f"topofold eval perception-geometry: {err}", file=sys.stderr)
        return 2
    seeds = args.seeds
    session = SimSession()
    camera = CameraModel.from_sim(session.cfg.sim.camera)
    frames: list = []
    report = Report(command="topofold eval perception-geometry --seeds "
                            f"{seeds[0]}..{seeds[-1]} --keypoint-noise-px "
                            f"{args.keypoint_noise_px} --dropout {args.dropout} "
                            f"--border-flip {args.border_flip}"
                            + (" --no-tracking" if args.no_tracking else ""))

    def episodes():
        """One seed at a time (a fold's ticks are ~200 MB of images): frames kept, ticks
        handed to the tracking table and dropped."""
        for seed in seeds:
            ticks: list = []
            made = sim_frames(seed, session,
                              on_tick=None if args.no_tracking else ticks.append)
            frames.extend(made)
            print(f"seed {seed}: {len(made)} frames, {len(ticks)} tracked ticks",
                  file=sys.stderr)
            if ticks:
                yield f"seed {seed}", ticks, camera

    try:
        if args.no_tracking:
            for _ in episodes():
                pass
        else:
            tracking_table(report, episodes())
    finally:
        session.close()
    rng = np.random.default_rng(seeds[0])
    extraction_table(report, frames, lambda f: truth_output(f, noise, rng),
                     title="graph extraction on truth keypoints/segmentation")
    report.tables = report.tables[-1:] + report.tables[:-1]  # extraction first
    report.figure("frames", len(frames))
    report.emit(args.json)
    return 0
