"""Re-placing a hem's corners after the single-pinch body fold, one pick-and-place at a time:

    PYTHONPATH=. .venv/bin/python docs/results/scripts/hem_touch_up.py SEEDS [ROUNDS] [--png P]

SEEDS: comma-separated controller seeds (session 22: 0..9, split over two processes). Each
seed's first hem fold is captured and replayed with one pinch as `topofold control hem-study`
does (case ``one``, the cloth settled 2 s after the release). Then, up to ROUNDS times (8),
the feature node farthest from its target (in the plane) is pinched where it lies (the sim
gripper's patch: the top of the stack within 3 cm), lifted 3 cm, carried in a straight line
at 0.12 m/s to its target, lowered, let go, and the cloth settles 1.5 s. It stops once every
feature node is within 2 cm. Prints one JSON line per seed: the worst node after each round
and each round's node with its error as released and once settled (cm); then a summary. No
arm: the held patch moves exactly, so this is what re-placing could do at best. About 30 s of
sim per seed after its capture (the capture runs the controller up to the fold: ~1 min)."""
import json
import sys

import numpy as np

from topofold_control.hem_study import HemCase, capture, draw_panels, node_errors, replay
from topofold_sim.scene import Grasp, GraspConfig

LIFT_M, SPEED_M_S, SETTLE_S, WITHIN_M = 0.03, 0.12, 1.5, 0.02


def touch_up(case: HemCase, x0: np.ndarray, rounds: int) -> tuple[list[float], list, np.ndarray]:
    cloth = case.cloth.fork()
    cloth.x, cloth.v = x0.copy(), np.zeros_like(x0)
    dt = case.dt_s
    targets = dict(zip(case.plan.feature_nodes, np.asarray(case.plan.targets), strict=True))
    worst, log = [max(node_errors(case, cloth.x).values())], []
    for r in range(rounds):
        if worst[-1] <= WITHIN_M:
            break
        planar = {i: float(np.linalg.norm(cloth.x[case.node_vertex[i]][:2] - t[:2]))
                  for i, t in targets.items()}
        node = max(planar, key=planar.get)
        v = case.node_vertex[node]
        p0 = cloth.x[v].copy()
        patch = Grasp(GraspConfig()).select(cloth.x, p0)
        patch = patch if len(patch) else np.array([v])
        offsets = cloth.x[patch] - p0
        goal = targets[node].copy()
        goal[2] = max(goal[2], p0[2])
        up, over = p0 + [0, 0, LIFT_M], goal + [0, 0, LIFT_M]
        path = []
        for a, b in ((p0, up), (up, over), (over, goal)):
            n = max(1, int(np.linalg.norm(b - a) / SPEED_M_S / dt))
            path += [a + (b - a) * k / n for k in range(1, n + 1)]
        for p in path:
            cloth.pin(patch, p + offsets)
            cloth.step(dt)
        released = float(np.linalg.norm(cloth.x[v] - targets[node]))
        cloth.unpin()
        for _ in range(round(SETTLE_S / dt)):
            cloth.step(dt)
        now = node_errors(case, cloth.x)
        log.append((r + 1, int(node), round(released * 100, 1), round(now[node] * 100, 1)))
        worst.append(max(now.values()))
    return worst, log, cloth.x.copy()


def main() -> None:
    args = sys.argv[1:]
    png = None
    if "--png" in args:
        k = args.index("--png")
        png, args = args[k + 1], args[:k] + args[k + 2:]
    seeds = [int(s) for s in args[0].split(",")]
    rounds = int(args[1]) if len(args) > 1 else 8
    finals, moved = [], []
    for seed in seeds:
        case = capture(seed, "hem")
        if case is None:
            print(json.dumps({"seed": seed, "hem_fold": None}), flush=True)
            continue
        one = replay(case, "one")
        worst, log, x = touch_up(case, one.final_positions, rounds)
        finals.append(worst[-1])
        moved.append(float(np.linalg.norm((x - one.final_positions).mean(axis=0)[:2])))
        print(json.dumps({"seed": seed, "worst_cm_after_each_round":
                          [round(w * 100, 1) for w in worst],
                          "rounds_node_released_settled_cm": log,
                          "final_cm": {i: round(e * 100, 1)
                                       for i, e in node_errors(case, x).items()},
                          "garment_moved_cm": round(moved[-1] * 100, 1)}), flush=True)
        if png and seed == seeds[0]:
            draw_panels(case, [("one pinch, settled", one.final_positions),
                               (f"after {len(log)} re-placings", x)],
                        f"seed {seed}: one-pinch hem fold, then corners re-placed\n"
                        "green: feature nodes, red: targets (colour: height 0-4 cm)", png,
                        same_limits=True)
    f = np.array(finals)
    print(f"folds {len(f)}, within 2 cm after re-placing {int(np.sum(f <= WITHIN_M))}, "
          f"worst node median {np.median(f) * 100:.1f} cm, max {f.max() * 100:.1f} cm; the "
          f"garment's centre moved by the re-placing: median {np.median(moved) * 100:.1f} cm")


if __name__ == "__main__":
    main()
