"""f_forward's open-loop rollouts split by fold, and the drag of the jacket in sleeve folds, on a
fold dataset's test split (the rollouts of `eval dynamics`):

    PYTHONPATH=. .venv/bin/python docs/results/scripts/rollout_by_fold.py DATA CKPT... \
        [--episodes 30] [--drag-episodes 20]

Per checkpoint:
- **by fold**: the mean node error (mm) over the rollout and at its end, for sleeve folds (a
  sleeve node grasped) and body folds (a vertex node grasped), with the median distance from
  the gripper to the grasped node at the grasp; and the eight worst folds.
- **sleeve folds, carried sleeve or not** (the first ``--episodes`` test episodes): the final
  error of the carried sleeve's nodes and of the other nodes, against how far they moved in
  the truth.
- **the drag, one step ahead** (the first ``--drag-episodes``): over the held ticks of the
  sleeve folds, R² of the other nodes' mean step for the model's one-step prediction, for
  constant velocity, and for linear fits on the gripper's step (and on it with the nodes'
  velocity).
And once, from the truth: the other nodes' displacement before the grasp, while held and after
the release, and the part of the held one that is a common translation.
About 2 minutes per checkpoint on the 67-episode test split."""
import argparse
from pathlib import Path

import numpy as np
import torch

from topofold_dynamics.graphs import to_tensors
from topofold_dynamics.train import (
    fold_segments,
    load_episodes,
    load_model,
    reached_action,
    rollout,
)

torch.set_num_threads(1)
parser = argparse.ArgumentParser()
parser.add_argument("data", type=Path)
parser.add_argument("checkpoints", type=Path, nargs="+")
parser.add_argument("--episodes", type=int, default=30)
parser.add_argument("--drag-episodes", type=int, default=20)
args = parser.parse_args()
episodes = list(load_episodes(args.data, "test"))


def folds(eps):
    """(episode, segment, node ids, grasped row, held ticks, the carried sleeve's rows or
    None for a body fold) per fold."""
    for ep in eps:
        for seg in fold_segments(ep):
            g0 = ep.graphs[seg[0]]
            held = [t for t in seg if ep.actions[t].gripper]
            ids = [n.id for n in g0.nodes]
            k = ids.index(ep.actions[held[0]].grasped_node)
            sleeve = None
            if g0.nodes[k].type == "sleeve":
                nodes = next(r.nodes for r in g0.regions
                             if ids[k] in r.nodes and r.kind == "sleeve")
                sleeve = [i for i, n in enumerate(ids) if n in nodes]
            yield ep, seg, ids, k, held, sleeve


def r2(y, fit):
    return float(1 - ((y - fit) ** 2).sum() / ((y - y.mean(0)) ** 2).sum())


def by_fold(model) -> None:
    rows = []
    for ep, seg, _ids, k, held, sleeve in folds(episodes):
        pred, true = rollout(ep, seg, model.predict)
        err = np.linalg.norm(pred - true, axis=2) * 1e3
        t0 = list(seg).index(held[0])
        gap = np.linalg.norm(np.subtract(ep.actions[held[0]].p_robot, true[t0, k])) * 1e3
        rows.append((ep.seed, "sleeve" if sleeve else "body", gap, err.mean(), err[-1].mean()))
    for kind in ("sleeve", "body"):
        r = [x for x in rows if x[1] == kind]
        print(f"  {kind} folds {len(r)}: mean {np.mean([x[3] for x in r]):.1f} mm, final "
              f"{np.mean([x[4] for x in r]):.1f} mm; gripper to grasped node at the grasp, "
              f"median {np.median([x[2] for x in r]):.1f} mm")
    print(f"  all {len(rows)} folds: mean {np.mean([x[3] for x in rows]):.2f} mm; worst: "
          + ", ".join(f"{x[0]} {x[1]} {x[3]:.1f}" for x in sorted(rows, key=lambda x: -x[3])[:8]))


def carried(model) -> None:
    err, moved = {"carried sleeve": [], "other": []}, {"carried sleeve": [], "other": []}
    for ep, seg, ids, _k, _held, sleeve in folds(episodes[:args.episodes]):
        if sleeve is None:
            continue
        pred, true = rollout(ep, seg, model.predict)
        e = np.linalg.norm(pred[-1] - true[-1], axis=1) * 1e3
        m = np.linalg.norm(true[-1] - true[0], axis=1) * 1e3
        for i in range(len(ids)):
            key = "carried sleeve" if i in sleeve else "other"
            err[key].append(e[i])
            moved[key].append(m[i])
    for key in err:
        print(f"  {key} ({len(err[key])} node-folds): final error mean {np.mean(err[key]):.1f} "
              f"/ median {np.median(err[key]):.1f} mm; moved in the truth "
              f"{np.mean(moved[key]):.1f} / {np.median(moved[key]):.1f} mm")


def drag(model) -> None:
    step, pred_step, grip, vel = [], [], [], []
    for ep, _seg, _ids, _k, held, sleeve in folds(episodes[:args.drag_episodes]):
        if sleeve is None:
            continue
        other = [i for i in range(len(ep.graphs[held[0]].nodes)) if i not in sleeve]
        for t in held[:-1]:
            if not ep.actions[t + 1].gripper:
                continue
            p0 = np.array([ep.graphs[t].nodes[i].p for i in other])
            p1 = np.array([ep.graphs[t + 1].nodes[i].p for i in other])
            g = to_tensors(ep.graphs[t], reached_action(ep.actions, t), ep.actions[t])
            with torch.no_grad():
                pred = model.predict(g).numpy()[other]
            step.append((p1 - p0).mean(0))
            pred_step.append((pred - p0).mean(0))
            grip.append(np.subtract(ep.actions[t + 1].p_robot, ep.actions[t].p_robot))
            vel.append(np.array([ep.graphs[t].nodes[i].velocity for i in other]).mean(0) / 30)
    step, pred_step, grip, vel = map(np.array, (step, pred_step, grip, vel))
    fits = {}
    for name, x in (("gripper step", grip), ("gripper step + velocity", np.c_[grip, vel])):
        x = np.c_[x, np.ones(len(x))]
        fits[name] = r2(step, x @ np.linalg.lstsq(x, step, rcond=None)[0])
    print(f"  {len(step)} held ticks: R² of the other nodes' mean step: model "
          f"{r2(step, pred_step):.3f}, constant velocity {r2(step, vel):.3f}, "
          + ", ".join(f"linear in the {k} {v:.3f}" for k, v in fits.items()))


def truth_phases() -> None:
    out = {"before the grasp": [], "held": [], "after the release": []}
    common = []
    for ep, seg, _ids, _k, held, sleeve in folds(episodes[:args.episodes]):
        if sleeve is None:
            continue
        ticks = list(seg)
        n = len(ep.graphs[seg[0]].nodes)
        p = np.array([[ep.graphs[t].nodes[i].p for i in range(n) if i not in sleeve]
                      for t in ticks])
        a, b = ticks.index(held[0]), ticks.index(held[-1])
        for key, (u, v) in zip(out, ((0, a), (a, b), (b, -1)), strict=True):
            out[key].append(np.linalg.norm(p[v] - p[u], axis=1).mean() * 1e3)
        common.append(np.linalg.norm((p[b] - p[a]).mean(0)) * 1e3)
    print("truth, sleeve folds, nodes outside the carried sleeve: moved "
          + ", ".join(f"{k} {np.mean(v):.1f} mm" for k, v in out.items())
          + f"; the held motion's common translation {np.mean(common):.1f} mm")


truth_phases()
for path in args.checkpoints:
    model = load_model(path)
    print(path)
    by_fold(model)
    carried(model)
    drag(model)
