"""One-step evaluation of f_forward on a split, against the baselines, in one run.

Rows: the trained model(s); **zero motion** (p_{t+1} = p_t); **kinematic** (the grasped node
and the nodes of its regions move rigidly with the gripper's last displacement, the rest stay;
a body grasp moves the whole body region, which is why this baseline is poor on body folds).
Figures: MSE of the displacement normalised by the model's training statistics (the paper's
0.017 was on its own normalisation, which its text does not give: compare the rows here, not
the number with the paper's), and node position RMSE in millimetres.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from topofold.measure import Report
from topofold_dynamics.graphs import GraphTensors, batch
from topofold_dynamics.train import load_model, load_samples


def _kinematic(g: GraphTensors, dt: float = 1.0 / 30.0) -> torch.Tensor:
    """The grasped node's regions move rigidly by the gripper's last displacement (the
    grasped node's velocity over one period); everything else stays."""
    pred = g.positions().clone()
    rows = torch.nonzero(g.grasped).flatten()
    if rows.numel() != 1:
        return pred
    k = int(rows[0])
    shift = g.x[k, 3:6] * dt
    regions = set(g.member_region[g.member_node == k].tolist())
    moving = {int(n) for n, r in zip(g.member_node.tolist(), g.member_region.tolist(),
                                     strict=True) if r in regions}
    for n in moving:
        pred[n] = pred[n] + shift
    return pred


def evaluate(data_dir: Path, models: dict[str, Path], split: str = "test",
             limit: int = 0) -> Report:
    samples = load_samples(data_dir, split, limit)
    if not samples:
        raise ValueError(f"no {split} transitions in {data_dir}")
    report = Report(command=f"topofold eval dynamics --data {data_dir} --split {split}")
    table = report.table(f"one-step prediction on {split} ({len(samples)} transitions)",
                         ["model", "mse_normalised", "rmse_mm", "grasped_rmse_mm"])
    loaded = {name: load_model(path) for name, path in models.items()}
    scale = next(iter(loaded.values())).dp_scale if loaded else torch.ones(3)
    target = torch.cat([s[1] for s in samples])
    current = torch.cat([s[0].positions() for s in samples])
    grasped = torch.cat([s[0].grasped for s in samples]) == 1

    def row(name: str, pred: torch.Tensor) -> None:
        err = pred - target
        table.add(model=name, mse_normalised=float(((err / scale) ** 2).mean()),
                  rmse_mm=float(err.pow(2).sum(1).mean().sqrt() * 1e3),
                  grasped_rmse_mm=float(err[grasped].pow(2).sum(1).mean().sqrt() * 1e3)
                  if grasped.any() else float("nan"))

    with torch.no_grad():
        for name, model in loaded.items():
            preds = [model(batch([s[0] for s in samples[k:k + 512]]))
                     for k in range(0, len(samples), 512)]
            row(name, torch.cat(preds))
    row("zero motion", current)
    kin = [_kinematic(s[0]) for s in samples]
    row("kinematic (grasped regions rigid)", torch.cat(kin))
    report.figure("transitions", len(samples))
    report.figure("grasped_fraction", float(np.mean([bool(s[0].grasped.any())
                                                     for s in samples])))
    return report
