"""How predictable the graph nodes' per-tick accelerations are, on a fold dataset's split:

    PYTHONPATH=. .venv/bin/python docs/results/scripts/acceleration_structure.py DATA \
        [--split test] [--episodes 30]

The one-step error of constant velocity is the node's acceleration (second difference of its
positions, mm/tick^2), so a model's one-step error can only fall below constant velocity's by
the part of the acceleration that G_t and a_t foresee. Over the ticks of one topology, this
prints, for the nodes other than the grasped one:

- the acceleration's rms, held (gripper closed over t-1..t+1) and free;
- its autocorrelation at lags 1-4 ticks (white: 0);
- the share of its variance that is the garment's common mean (a drag or sway of the whole);
- R^2 of that common mean on the gripper's own acceleration (which the model is given);
- the correlation of the accelerations of the two ends of each graph edge;
- a linear predictor of p_{t+1} fitted by least squares on the split itself (so optimistic)
  from the node's last four ticks of motion (v_t and three accelerations) and the gripper's
  steps to t+1 and to t on the grasped node: its one-step RMSE against zero motion and
  constant velocity, over every node of every transition with that much history.
"""
import argparse
from pathlib import Path

import numpy as np

from topofold_dynamics.train import load_episodes


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("data", type=Path)
    p.add_argument("--split", default="test")
    p.add_argument("--episodes", type=int, default=30)
    args = p.parse_args()
    held_acc, free_acc, common, grip = [], [], [], []
    lag = {k: np.zeros(3) for k in range(1, 5)}  # sum xy, sum xx, sum yy
    edge = np.zeros(3)
    feats, targets = [], []
    n_ep = 0
    for ep in load_episodes(args.data, args.split):
        if n_ep >= args.episodes:
            break
        n_ep += 1
        for seg in ep.segments():
            ts = list(seg)
            if len(ts) < 7:
                continue
            g0 = ep.graphs[ts[0]]
            idx = {n.id: i for i, n in enumerate(g0.nodes)}
            P = np.array([[n.p for n in ep.graphs[t].nodes] for t in ts]) * 1e3  # [T, N, 3]
            R = np.array([ep.actions[t].p_robot for t in ts]) * 1e3
            closed = np.array([bool(ep.actions[t].gripper) for t in ts])
            A = P[2:] - 2 * P[1:-1] + P[:-2]  # acceleration at ts[1:-1]
            GA = R[2:] - 2 * R[1:-1] + R[:-2]
            held = closed[2:] & closed[1:-1] & closed[:-2]
            others = np.ones((len(A), P.shape[1]), bool)
            for k, t in enumerate(ts[1:-1]):
                g = ep.actions[t].grasped_node
                if g is not None and g in idx:
                    others[k, idx[g]] = False
            for k in range(len(A)):
                a = A[k][others[k]]
                (held_acc if held[k] else free_acc).append((a ** 2).sum(1))
                if held[k]:
                    common.append((a.mean(0), (a ** 2).sum(1).mean()))
                    grip.append(GA[k])
            for k in lag:
                x, y = A[:-k], A[k:]
                m = (others[:-k] & others[k:])[..., None]
                lag[k] += [(x * y * m).sum(), (x * x * m).sum(), (y * y * m).sum()]
            V = P[1:] - P[:-1]  # V[k] = p[k+1] - p[k]
            for k in range(4, len(ts) - 1):  # predict p[k+1] from p[k-4..k]
                step = np.zeros((P.shape[1], 6))
                g = ep.actions[ts[k]].grasped_node
                if closed[k] and closed[k + 1] and g is not None and g in idx:
                    step[idx[g]] = np.r_[R[k + 1] - R[k], R[k] - R[k - 1]]
                feats.append(np.concatenate([V[k - 1], A[k - 2], A[k - 3], A[k - 4], step,
                                             np.ones((P.shape[1], 1))], 1))
                targets.append(V[k])
            E = np.array([(idx[e.source], idx[e.target]) for e in g0.edges])
            if len(E):
                a, b = A[held][:, E[:, 0]], A[held][:, E[:, 1]]
                edge += [(a * b).sum(), (a * a).sum(), (b * b).sum()]
    held_rms = np.sqrt(np.concatenate(held_acc).mean())
    free_rms = np.sqrt(np.concatenate(free_acc).mean())
    means = np.array([c[0] for c in common])
    per_node = np.array([c[1] for c in common])
    X = np.c_[np.array(grip), np.ones(len(grip))]
    coef, *_ = np.linalg.lstsq(X, means, rcond=None)
    res = means - X @ coef
    r2 = 1 - (res ** 2).sum() / ((means - means.mean(0)) ** 2).sum()
    print(f"{args.data} {args.split}: {n_ep} episodes, {len(common)} held ticks")
    print(f"acceleration rms of the other nodes (mm/tick^2): held {held_rms:.3f}, "
          f"free {free_rms:.3f}")
    print("autocorrelation at lag 1..4 ticks: " + ", ".join(
        f"{s[0] / np.sqrt(s[1] * s[2]):+.3f}" for s in lag.values()))
    print(f"held: share of the variance in the garment's common mean "
          f"{(means ** 2).sum(1).mean() / per_node.mean():.3f}; R^2 of that mean on the "
          f"gripper's acceleration {r2:.3f}")
    print(f"held: correlation of the accelerations at the two ends of an edge "
          f"{edge[0] / np.sqrt(edge[1] * edge[2]):+.3f}")
    F, Y = np.concatenate(feats), np.concatenate(targets)
    W, *_ = np.linalg.lstsq(F, Y, rcond=None)
    rmse = {"zero motion": np.sqrt((Y ** 2).sum(1).mean()),
            "constant velocity": np.sqrt(((Y - F[:, 0:3]) ** 2).sum(1).mean()),
            "linear on 4 ticks + gripper (fit on this split)":
                np.sqrt(((Y - F @ W) ** 2).sum(1).mean())}
    print(f"one step over {len(Y)} node transitions with 4 ticks of history:")
    for name, e in rmse.items():
        print(f"  {name:48s} {e:.3f} mm, ratio to zero motion {rmse['zero motion'] / e:.2f}")


if __name__ == "__main__":
    main()
