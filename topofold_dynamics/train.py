"""Training f_forward on the fold dataset (seeded, progress bar, validation each epoch, early
stopping, loss-curve PNG, a checkpoint loadable with ``torch.load(weights_only=True)``).

A sample is (G_t, a_t) -> G_{t+1} with a_t the grasp position the command of tick t reached
(the action recorded at t+1: where the robot puts the grasped fabric) and the gripper state;
ticks across a fold's bookkeeping (node sets that differ) are skipped. The loss is the MSE of
the normalised displacement p_{t+1} - p_t over all nodes.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from msgs_json import decode
from topofold_dynamics.data import read_episode
from topofold_dynamics.graphs import GraphTensors, batch, to_tensors
from topofold_dynamics.model import ForwardModel, ModelConfig


@dataclass(frozen=True)
class TrainConfig:
    epochs: int = 30
    batch_size: int = 64
    lr: float = 1e-3
    patience: int = 5
    seed: int = 0
    max_samples_per_split: int = 0  # 0 = all


def load_samples(data_dir: Path, split: str, limit: int = 0
                 ) -> list[tuple[GraphTensors, torch.Tensor]]:
    """(G_t tensors with a_t, p_{t+1} [N, 3]) of every usable transition of the split."""
    card = json.loads((data_dir / "card.json").read_text())
    out: list[tuple[GraphTensors, torch.Tensor]] = []
    for seed in card["splits"][split]:
        ticks = read_episode(data_dir / "episodes" / f"ep_{seed:06d}.jsonl.gz")
        graphs = [decode(json.dumps(t["graph"])) for t in ticks]
        actions = [decode(json.dumps(t["action"])) for t in ticks]
        for t in range(len(graphs) - 1):
            g0, g1 = graphs[t], graphs[t + 1]
            if [n.id for n in g0.nodes] != [n.id for n in g1.nodes]:
                continue
            a = actions[t + 1]
            a = type(a)(**{**a.__dict__, "grasped_node": a.grasped_node
                           if a.grasped_node is not None else actions[t].grasped_node})
            out.append((to_tensors(g0, a), torch.tensor([n.p for n in g1.nodes],
                                                        dtype=torch.float32)))
            if limit and len(out) >= limit:
                return out
    return out


def normalisation(samples: list[tuple[GraphTensors, torch.Tensor]]
                  ) -> dict[str, tuple[torch.Tensor, torch.Tensor]]:
    x = torch.cat([g.x for g, _ in samples])
    e = torch.cat([g.edge_attr for g, _ in samples])
    robot = torch.cat([g.robot[g.grasped == 1] for g, _ in samples] or [torch.zeros(1, 3)])
    dp = torch.cat([nxt - g.positions() for g, nxt in samples])
    return {"x": (x.mean(0), x.std(0)), "e": (e.mean(0), e.std(0)),
            "robot": (robot.mean(0), robot.std(0)), "dp": (dp.mean(0), dp.std(0))}


def loss_of(model: ForwardModel, samples: list[tuple[GraphTensors, torch.Tensor]]
            ) -> torch.Tensor:
    g = batch([s[0] for s in samples])
    target = torch.cat([s[1] for s in samples])
    pred = model(g)
    return (((pred - target) / model.dp_scale) ** 2).mean()


def train(data_dir: Path, out: Path, model_cfg: ModelConfig | None = None,
          cfg: TrainConfig | None = None, progress: bool = True) -> dict:
    """Train, keep the best-validation weights, write ``out`` (.pt) and ``out``-curve.png."""
    from tqdm import tqdm

    cfg = cfg or TrainConfig()
    model_cfg = model_cfg or ModelConfig()
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    t0 = time.monotonic()
    train_s = load_samples(data_dir, "train", cfg.max_samples_per_split)
    val_s = load_samples(data_dir, "val", cfg.max_samples_per_split) or train_s[-200:]
    if not train_s:
        raise ValueError(f"no training transitions in {data_dir}: run topofold data folds")
    model = ForwardModel(model_cfg)
    model.set_normalisation(normalisation(train_s))
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    history: list[tuple[float, float]] = []
    best = (float("inf"), None)
    bad = 0
    for _epoch in tqdm(range(cfg.epochs), desc="train f_forward", unit="epoch",
                       disable=not progress):
        model.train()
        order = rng.permutation(len(train_s))
        losses = []
        for k in range(0, len(order), cfg.batch_size):
            chunk = [train_s[i] for i in order[k:k + cfg.batch_size]]
            loss = loss_of(model, chunk)
            opt.zero_grad()
            loss.backward()
            opt.step()
            losses.append(float(loss.detach()))
        model.eval()
        with torch.no_grad():
            val = float(np.mean([float(loss_of(model, val_s[k:k + 256]))
                                 for k in range(0, len(val_s), 256)]))
        history.append((float(np.mean(losses)), val))
        if val < best[0] - 1e-6:
            best = (val, {k: v.clone() for k, v in model.state_dict().items()})
            bad = 0
        else:
            bad += 1
            if bad >= cfg.patience:
                break
    out.parent.mkdir(parents=True, exist_ok=True)
    torch.save({"state_dict": best[1], "model_config": model_cfg.as_dict(),
                "history": history, "train_samples": len(train_s), "val_samples": len(val_s)},
               out)
    _curve(history, out.with_suffix(".curve.png"))
    return {"best_val_mse": best[0], "epochs": len(history), "train_samples": len(train_s),
            "val_samples": len(val_s), "wall_s": time.monotonic() - t0}


def load_model(path: Path) -> ForwardModel:
    ckpt = torch.load(path, weights_only=True)
    model = ForwardModel(ModelConfig(**ckpt["model_config"]))
    model.load_state_dict(ckpt["state_dict"])
    model.eval()
    return model


def _curve(history: list[tuple[float, float]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 3.2))
    ax.plot([h[0] for h in history], label="train")
    ax.plot([h[1] for h in history], label="val")
    ax.set_xlabel("epoch")
    ax.set_ylabel("MSE (normalised displacement)")
    ax.set_yscale("log")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
