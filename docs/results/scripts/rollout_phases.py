"""Where f_forward's open-loop rollout error builds up over a fold, on a fold dataset's test split
(the rollouts of `eval dynamics`: from each fold segment's first tick, fed its own predictions
and the recorded actions):

    PYTHONPATH=. .venv/bin/python docs/results/scripts/rollout_phases.py DATA CKPT... [--png P]

Per checkpoint: the mean node position error (mm) over the ticks before the first grasp, while
the gripper holds the fabric, and after the last release; the error at the last held tick and
at the segment's end; the same held error split into the grasped node's own error and the
others' error relative to the grasped node (the hanging shape); and, from the truth, how far
the grasped node is from the gripper while held (mean over folds, and its range within a fold).
``--png P``: the first checkpoint's rollouts of the first four test folds, the four nodes
furthest off at the release, truth solid and model dashed, from the side (x-z) and from above.
About a minute per checkpoint on the 67-episode test split."""
import argparse
from pathlib import Path

import numpy as np
import torch

from topofold_dynamics.train import fold_segments, load_episodes, load_model, rollout

torch.set_num_threads(1)
parser = argparse.ArgumentParser()
parser.add_argument("data", type=Path)
parser.add_argument("checkpoints", type=Path, nargs="+")
parser.add_argument("--png", type=Path, default=None)
args = parser.parse_args()
episodes = list(load_episodes(args.data, "test"))
segments = [(ep, seg) for ep in episodes for seg in fold_segments(ep)]


def picture(model, out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 4, figsize=(18, 8.5))
    for c, (ep, seg) in enumerate(segments[:4]):
        pred, true = rollout(ep, seg, model.predict)
        ticks = list(seg)
        closed = np.array([ep.actions[t].gripper for t in ticks])
        last = len(closed) - 1 - int(np.argmax(closed[::-1]))
        worst = np.argsort(-np.linalg.norm(pred[last] - true[last], axis=1))[:4]
        robot = np.array([ep.actions[t].p_robot for t in ticks])[closed == 1]
        for row, (a, b) in enumerate(((0, 2), (0, 1))):
            ax = axes[row, c]
            for k, n in enumerate(worst):
                ax.plot(true[:, n, a], true[:, n, b], f"C{k}", label=f"node {n}")
                ax.plot(pred[:, n, a], pred[:, n, b], f"C{k}--")
            ax.plot(robot[:, a], robot[:, b], "k:", label="gripper")
            ax.set_aspect("equal")
            ax.set_xlabel("x (m)")
            ax.set_ylabel("z (m)" if b == 2 else "y (m)")
            ax.set_title(f"episode {ep.seed}, ticks {seg.start}-{seg.stop - 1}: "
                         + ("side" if b == 2 else "above"), fontsize=9)
        axes[0, c].legend(fontsize=7)
    fig.suptitle("open-loop rollout of f_forward (dashed) against the sim (solid)")
    fig.tight_layout()
    fig.savefig(out, dpi=70)
    plt.close(fig)


for index, path in enumerate(args.checkpoints):
    model = load_model(path)
    phase = {"before": [], "held": [], "after": []}
    at_release, final, grasped, shape, gap, gap_range = [], [], [], [], [], []
    for ep, seg in segments:
        pred, true = rollout(ep, seg, model.predict)
        ticks = list(seg)
        err = np.linalg.norm(pred - true, axis=2).mean(1) * 1e3
        closed = np.array([ep.actions[t].gripper for t in ticks])
        first, last = int(np.argmax(closed)), len(closed) - 1 - int(np.argmax(closed[::-1]))
        phase["before"] += list(err[:first])
        phase["held"] += list(err[first:last + 1])
        phase["after"] += list(err[last + 1:])
        at_release.append(err[last])
        final.append(err[-1])
        ids = [n.id for n in ep.graphs[ticks[0]].nodes]
        held = [k for k, t in enumerate(ticks)
                if ep.actions[t].gripper and ep.actions[t].grasped_node in ids]
        if not held:
            continue
        row = ids.index(ep.actions[ticks[held[0]]].grasped_node)
        others = [j for j in range(len(ids)) if j != row]
        grasped.append(np.linalg.norm(pred[held, row] - true[held, row], axis=1).mean() * 1e3)
        rel_p = pred[held][:, others] - pred[held, row][:, None]
        rel_t = true[held][:, others] - true[held, row][:, None]
        shape.append(np.linalg.norm(rel_p - rel_t, axis=2).mean() * 1e3)
        robot = np.array([ep.actions[ticks[k]].p_robot for k in held])
        d = np.linalg.norm(true[held, row] - robot, axis=1) * 1e3
        gap.append(d.mean())
        gap_range.append(d.max() - d.min())
    print(f"{path}: {len(segments)} folds")
    for name, values in phase.items():
        print(f"  {name:6s} {len(values):6d} ticks  mean error {np.mean(values):6.2f} mm")
    print(f"  at the last held tick {np.mean(at_release):.2f} mm, "
          f"at the end {np.mean(final):.2f} mm")
    print(f"  held: grasped node {np.mean(grasped):.1f} mm, the others relative to it "
          f"{np.mean(shape):.1f} mm")
    print(f"  truth: grasped node to gripper {np.mean(gap):.1f} mm (range within a fold "
          f"{np.mean(gap_range):.1f} mm)", flush=True)
    if args.png is not None and index == 0:
        picture(model, args.png)
        print(f"  picture -> {args.png}")
