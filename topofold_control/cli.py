"""``topofold control ...``: the fold controller in the sim, in one process (no ROS), and the
operator's pause, resume and stop of a running controller node.

    topofold control fold --seed 0                  # fold one jacket, per-fold errors
    topofold control fold --seeds 0..9 [--json]     # the table over seeds (2 workers)
    topofold control hem-study --seeds 0..9         # a hem fold replayed: one pinch vs two
    topofold control pause | resume | stop          # a running controller node (ROS)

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
OPERATOR_HELP = {
    "pause": "a running controller node: brake and hold (the gripper keeps what it holds)",
    "resume": "a running controller node: go on where the paused fold was",
    "stop": "a running controller node: end the run (brake and stay; done, not a success)",
}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    verbs = parser.add_subparsers(dest="verb", metavar="VERB", required=True)
    p = verbs.add_parser("fold", help="fold seeded jackets under the controller (truth graph)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--seeds", type=seed_range, help="A..B: one process per seed")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--jacobian", choices=["sim_fd", "learned", "none"], default="sim_fd",
                   help="J_f from the simulator's finite differences, the committed f_forward, "
                        "or none (the grasp point's own path)")
    p.add_argument("--max-folds", type=int, default=4)
    p.add_argument("--max-sim-s", type=float, default=150.0)
    p.add_argument("--lift-top-deg", type=float, default=90.0,
                   help="where the lift arc ends round the crease (default 90: the L-shape)")
    p.add_argument("--place-path", choices=["arc", "line"], default="arc",
                   help="place stage: the nodes' circles about the crease (default) or the "
                        "paper's straight lines")
    p.add_argument("--hem-fold", choices=["corners", "between"], default="between",
                   help="a hem's body fold: one grasp between the corners (default) or one "
                        "pick-and-place per corner")
    p.add_argument("--place-drag-m", type=float, default=None,
                   help="drag on past the targets before release (default: the config's)")
    p.add_argument("--fold-speed-m-s", type=float, default=None,
                   help="m/s of the farthest feature node along its path (default: the "
                        "config's, 0.12)")
    p.add_argument("--place-dwell-s", type=float, default=None,
                   help="hold still before release (default: the config's)")
    add_json_flag(p)
    _add_hem_study(verbs)
    for verb, text in OPERATOR_HELP.items():
        o = verbs.add_parser(verb, help=text, description=text)
        o.add_argument("--node", default="/controller",
                       help="the controller node's name (default /controller)")
        o.add_argument("--timeout-s", type=float, default=10.0,
                       help="how long to look for the controller's service")


def _operator(args: argparse.Namespace) -> int:
    from topofold.ros.operator import call_operator

    ok, answer = call_operator(args.verb, args.node, args.timeout_s)
    print(f"{args.node}: {answer}")
    return 0 if ok else 1


def _add_hem_study(verbs) -> None:
    p = verbs.add_parser("hem-study", help="a body fold's hem replayed without the arm: one "
                                           "pinch between the corners, one per corner, the "
                                           "whole hem (topofold_control.hem_study)")
    p.add_argument("--seeds", type=seed_range, default=seed_range("0..9"))
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--cases", default="one,two,hem,one@bend=0.2,two@bend=0",
                   help="comma-separated: one|two|hem|all, each optionally with @bend=B "
                        "(bending stiffness per sweep; the sim's is 0.02) and/or @plastic=R "
                        "(bending plasticity per second; the sim's is 0), e.g. "
                        "one@bend=1@plastic=5")
    p.add_argument("--fold", choices=["hem", "sleeve"], default="hem",
                   help="replay each seed's first body fold of a hem, or first sleeve fold "
                        "(cases one, all)")
    p.add_argument("--png", default=None, help="the first seed's picture, PNG")
    add_json_flag(p)


def run(args: argparse.Namespace) -> int:
    if args.verb in OPERATOR_HELP:
        return _operator(args)
    if args.verb == "hem-study":
        return _hem_study(args)
    if args.seeds:
        return _many(args)
    return _one(args)


def _one(args: argparse.Namespace) -> int:
    from topofold.inprocess import run_fold
    from topofold_control.controller import ControllerConfig
    from topofold_control.planner import PlannerConfig

    cfg = ControllerConfig(planner=PlannerConfig(max_folds=args.max_folds,
                                                 split_hem_fold=args.hem_fold == "corners"),
                           lift_top_deg=args.lift_top_deg, place_path=args.place_path,
                           **_finish_overrides(args))
    r = run_fold(args.seed, jacobian=args.jacobian, max_sim_s=args.max_sim_s,
                 controller_cfg=cfg,
                 log=lambda m: print(f"[control] {m}", file=sys.stderr, flush=True))
    report = Report(command=f"topofold control fold --seed {args.seed} "
                            f"--jacobian {args.jacobian}")
    table = report.table("folds", ["fold", "kind", "part", "features", "placed_error_m",
                                   "placed_unmeasured", "settled_error_m", "within_2cm",
                                   "placed_within_2cm",
                                   "settled_node_errors_cm", "jacobian_share", "slips"])
    for k, f in enumerate(r.folds):
        ticks = sum(f.modes.values()) or 1
        table.add(fold=k + 1, kind=f.kind, part=f.note, features=len(f.feature_nodes),
                  placed_error_m=f.placed_error_m, settled_error_m=f.settled_error_m,
                  within_2cm=bool(f.settled_error_m <= PLACE_TOLERANCE_M),
                  placed_unmeasured=f.placed_unmeasured,
                  placed_within_2cm=bool(f.placed_error_m <= PLACE_TOLERANCE_M
                                         and f.placed_unmeasured == 0),
                  settled_node_errors_cm=_node_errors_cm(f.feature_nodes, f.settled_errors_m),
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


def _hem_study_seed(seed: int, cases: tuple[str, ...], fold: str, png: str | None):
    from topofold_control.hem_study import draw, study_seed

    results, case = study_seed(seed, cases, fold)
    if png and case is not None:
        draw(case, results, png)
    return [(r.case, r.held_vertices, r.node_errors_m, r.released_errors_m, r.past_target_m)
            for r in results]


def _hem_study(args: argparse.Namespace) -> int:
    from concurrent.futures import ProcessPoolExecutor

    from topofold_control.hem_study import parse_case

    cases = tuple(args.cases.split(","))
    for spec in cases:
        parse_case(spec)  # a bad case fails here, before any seed runs
    report = Report(command=f"topofold control hem-study --seeds {args.seeds[0]}.."
                            f"{args.seeds[-1]} --fold {args.fold} --cases {args.cases}")
    pngs = [args.png if k == 0 else None for k in range(len(args.seeds))]
    with ProcessPoolExecutor(max_workers=max(1, args.workers)) as pool:
        futures = [pool.submit(_hem_study_seed, s, cases, args.fold, p)
                   for s, p in zip(args.seeds, pngs, strict=True)]
        per_seed = []
        for seed, fut in zip(args.seeds, futures, strict=True):
            per_seed.append(fut.result())
            print(f"[hem-study] seed {seed}: " + (", ".join(
                f"{c} {max(e.values()) * 100:.1f} cm" for c, _, e, _, _ in per_seed[-1])
                or f"no {args.fold} fold"), file=sys.stderr, flush=True)
    table = report.table("per seed and case (errors of the fold's feature nodes, cm)",
                         ["seed", "case", "held_vertices", "released_worst_cm",
                          "settled_worst_cm", "settled_node_errors_cm", "past_target_cm"])
    by_case: dict[str, list[float]] = {}
    for seed, rows in zip(args.seeds, per_seed, strict=True):
        for case, held, settled, released, past in rows:
            table.add(seed=seed, case=case, held_vertices=held,
                      released_worst_cm=round(max(released.values()) * 100, 1),
                      settled_worst_cm=round(max(settled.values()) * 100, 1),
                      settled_node_errors_cm=" ".join(f"{i}:{e * 100:.1f}"
                                                      for i, e in settled.items()),
                      past_target_cm=" ".join(f"{i}:{e * 100:+.1f}" for i, e in past.items()))
            by_case.setdefault(case, []).append(max(settled.values()))
    summary = report.table("per case (worst feature node once settled)",
                           ["case", "folds", "within_2cm", "median_cm", "max_cm"])
    for case, worst in by_case.items():
        summary.add(case=case, folds=len(worst), within_2cm=int(np.sum(np.array(worst) <= 0.02)),
                    median_cm=round(float(np.median(worst)) * 100, 1),
                    max_cm=round(float(np.max(worst)) * 100, 1))
    if args.png:
        report.figure("picture", args.png)
    report.emit(args.json)
    return 0


def _summary_kind(kind: str, part: str) -> str:
    """The summary's row: sleeve, body, or the first part of a two-part body fold (its
    second part is judged on all the fold's feature nodes, so it stands for the whole fold)."""
    if kind.startswith("sleeve"):
        return "sleeve"
    return "body (first corner)" if part.startswith("hem corner 1") else "body"


def _node_errors_cm(nodes: tuple[int, ...], errors_m: tuple[float, ...]) -> str:
    """``node:cm`` per feature node, e.g. ``10:1.2 11:0.8``."""
    return " ".join(f"{n}:{100 * e:.1f}" for n, e in zip(nodes, errors_m, strict=False))


def _finish_overrides(args: argparse.Namespace) -> dict[str, float]:
    """The place-finish options given on the command line (others keep the config's)."""
    names = ("place_drag_m", "place_dwell_s", "fold_speed_m_s")
    return {n: getattr(args, n) for n in names if getattr(args, n) is not None}


def _many(args: argparse.Namespace) -> int:
    report = Report(command=f"topofold control fold --seeds {args.seeds[0]}..{args.seeds[-1]}"
                            f" --jacobian {args.jacobian}")

    def one(seed: int) -> dict:
        cmd = [sys.executable, "-m", "topofold.cli", "control", "fold", "--seed", str(seed),
               "--jacobian", args.jacobian, "--max-folds", str(args.max_folds),
               "--max-sim-s", str(args.max_sim_s), "--lift-top-deg", str(args.lift_top_deg),
               "--place-path", args.place_path, "--hem-fold", args.hem_fold, "--json"]
        for name, value in _finish_overrides(args).items():
            cmd += [f"--{name.replace('_', '-')}", str(value)]
        out = subprocess.run(cmd, capture_output=True, text=True)
        if out.returncode != 0:
            raise TopofoldError(f"seed {seed} failed: {out.stderr.strip().splitlines()[-1:]}")
        res = json.loads(out.stdout.strip().splitlines()[-1])
        print(f"[control] seed {seed}: area {res['figures']['area_ratio']:.3f}",
              file=sys.stderr, flush=True)
        return res

    with ThreadPoolExecutor(max_workers=max(1, args.workers)) as pool:
        results = list(pool.map(one, args.seeds))
    table = report.table("folds per seed", ["seed", "fold", "kind", "part", "placed_error_m",
                                            "settled_error_m", "within_2cm",
                                            "settled_node_errors_cm", "jacobian_share"])
    kinds: dict[str, list[tuple[bool, bool]]] = {}
    for seed, res in zip(args.seeds, results, strict=True):
        for row in res["tables"]["folds"]:
            table.add(seed=seed, fold=row["fold"], kind=row["kind"], part=row["part"],
                      placed_error_m=row["placed_error_m"],
                      settled_error_m=row["settled_error_m"], within_2cm=row["within_2cm"],
                      settled_node_errors_cm=row["settled_node_errors_cm"],
                      jacobian_share=row["jacobian_share"])
            kinds.setdefault(_summary_kind(row["kind"], row["part"]), []).append(
                (bool(row["within_2cm"]), bool(row["placed_within_2cm"])))
    summary = report.table("per fold kind (within 2 cm: every feature node, once settled; "
                           "placed: at release)",
                           ["kind", "folds", "within_2cm", "share", "placed_within_2cm"])
    for kind, ok in sorted(kinds.items()):
        settled = sum(o[0] for o in ok)
        summary.add(kind=kind, folds=len(ok), within_2cm=settled, share=settled / len(ok),
                    placed_within_2cm=sum(o[1] for o in ok))
    trials = report.table("per seed", ["seed", "folds", "area_ratio", "max_diameter_m",
                                       "success", "message"])
    for seed, res in zip(args.seeds, results, strict=True):
        fig = res["figures"]
        trials.add(seed=seed, folds=fig["folds"], area_ratio=fig["area_ratio"],
                   max_diameter_m=fig["max_diameter_m"], success=fig["success"],
                   message=fig["message"])
    success = [r["figures"]["success"] for r in results]
    report.figure("seeds", len(args.seeds))
    report.figure("trial_success_rate", float(np.mean(success)))
    report.figure("area_ratio_mean", float(np.mean([r["figures"]["area_ratio"]
                                                    for r in results])))
    report.figure("folds_mean", float(np.mean([r["figures"]["folds"] for r in results])))
    report.emit(args.json)
    return 0
