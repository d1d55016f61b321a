"""``topofold control ...``: the fold controller in the sim, in one process (no ROS).

    topofold control fold --seed 0                  # fold one jacket, per-fold errors
    topofold control fold --seeds 0..9 [--json]     # the table over seeds (2 workers)

Ground-truth graph from the sim, deformation Jacobian from the sim's own finite differences
(``--jacobian sim_fd``, default) or none (``--jacobian none``: the grasp point's path).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from topofold.errors import TopofoldError
from topofold.measure import Report, add_json_flag, seed_range

PLACE_TOLERANCE_M = 0.02


def add_arguments(parser: argparse.ArgumentParser) -> None:
    verbs = parser.add_subparsers(dest="verb", metavar="VERB", required=True)
    p = verbs.add_parser("fold", help="fold seeded jackets under the controller (truth graph)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--seeds", type=seed_range, help="A..B: one process per seed")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--jacobian", choices=["sim_fd", "none"], default="sim_fd")
    p.add_argument("--max-folds", type=int, default=4)
    p.add_argument("--max-sim-s", type=float, default=150.0)
    p.add_argument("--lift-top-deg", type=float, default=90.0,
                   help="where the lift arc ends round the crease (default 90: the L-shape)")
    add_json_flag(p)


def run(args: argparse.Namespace) -> int:
    if args.seeds:
        return _many(args)
    return _one(args)


def _one(args: argparse.Namespace) -> int:
    from topofold.inprocess import run_fold
    from topofold_control.controller import ControllerConfig
    from topofold_control.planner import PlannerConfig

    cfg = ControllerConfig(planner=PlannerConfig(max_folds=args.max_folds),
                           lift_top_deg=args.lift_top_deg)
    r = run_fold(args.seed, jacobian=args.jacobian, max_sim_s=args.max_sim_s,
                 controller_cfg=cfg,
                 log=lambda m: print(f"[control] {m}", file=sys.stderr, flush=True))
    report = Report(command=f"topofold control fold --seed {args.seed} "
                            f"--jacobian {args.jacobian}")
    table = report.table("folds", ["fold", "kind", "features", "placed_error_m",
                                   "settled_error_m", "within_2cm", "jacobian_share", "slips"])
    for k, f in enumerate(r.folds):
        ticks = sum(f.modes.values()) or 1
        table.add(fold=k + 1, kind=f.kind, features=len(f.feature_nodes),
                  placed_error_m=f.placed_error_m, settled_error_m=f.settled_error_m,
                  within_2cm=bool(f.placed_error_m <= PLACE_TOLERANCE_M),
                  jacobian_share=f.modes.get("jacobian", 0) / ticks, slips=f.slips)
    report.figure("seed", args.seed)
    report.figure("folds", len(r.folds))
    report.figure("done", int(r.done))
    report.figure("area_ratio", r.area_ratio)
    report.figure("max_diameter_m", r.max_diameter_m)
    report.figure("success", int(r.area_ratio <= 0.40 and len(r.folds) <= 4))
    report.figure("sim_time_s", r.sim_time_s)
    report.figure("wall_s", r.wall_s)
    report.figure("tick_ms_mean", float(np.mean(r.tick_ms)) if r.tick_ms else float("nan"))
    report.figure("message", r.message)
    report.emit(args.json)
    return 0


def _many(args: argparse.Namespace) -> int:
    report = Report(command=f"topofold control fold --seeds {args.seeds[0]}..{args.seeds[-1]}"
                            f" --jacobian {args.jacobian}")

    def one(seed: int) -> dict:
        cmd = [sys.executable, "-m", "topofold.cli", "control", "fold", "--seed", str(seed),
               "--jacobian", args.jacobian, "--max-folds", str(args.max_folds),
               "--max-sim-s", str(args.max_sim_s), "--lift-top-deg", str(args.lift_top_deg),
               "--json"]
        out = subprocess.run(cmd, capture_output=True, text=True)
        if out.returncode != 0:
            raise TopofoldError(f"seed {seed} failed: {out.stderr.strip().splitlines()[-1:]}")
        res = json.loads(out.stdout.strip().splitlines()[-1])
        print(f"[control] seed {seed}: area {res['figures']['area_ratio']:.3f}",
              file=sys.stderr, flush=True)
        return res

    with ThreadPoolExecutor(max_workers=max(1, args.workers)) as pool:
        results = list(pool.map(one, args.seeds))
    table = report.table("folds per seed", ["seed", "fold", "kind", "placed_error_m",
                                            "settled_error_m", "within_2cm",
                                            "jacobian_share"])
    kinds: dict[str, list[bool]] = {}
    for seed, res in zip(args.seeds, results, strict=True):
        for row in res["tables"]["folds"]:
            table.add(seed=seed, fold=row["fold"], kind=row["kind"],
                      placed_error_m=row["placed_error_m"],
                      settled_error_m=row["settled_error_m"], within_2cm=row["within_2cm"],
                      jacobian_share=row["jacobian_share"])
            kinds.setdefault("sleeve" if row["kind"].startswith("sleeve") else "body",
                             []).append(bool(row["within_2cm"]))
    summary = report.table("per fold kind", ["kind", "folds", "within_2cm", "share"])
    for kind, ok in sorted(kinds.items()):
        summary.add(kind=kind, folds=len(ok), within_2cm=sum(ok), share=sum(ok) / len(ok))
    success = [r["figures"]["success"] for r in results]
    report.figure("seeds", len(args.seeds))
    report.figure("trial_success_rate", float(np.mean(success)))
    report.figure("area_ratio_mean", float(np.mean([r["figures"]["area_ratio"]
                                                    for r in results])))
    report.emit(args.json)
    return 0
