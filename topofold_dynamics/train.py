"""Training f_forward and f_feedback on fold datasets (seeded, progress bar, validation each
epoch, early stopping, learning-rate decay, loss-curve PNG, a checkpoint loadable with
``torch.load(weights_only=True)``).

Episodes are cut into **segments** of constant topology (a fold's bookkeeping changes the node
set after a release; no transition crosses it).

f_forward's sample: (G_t, a_t) -> p_{t+1}, with a_t the grasp position the command of tick t
reached (the action recorded at t+1: where the robot puts the grasped fabric) and the gripper
state; the loss is the MSE of the normalised displacement p_{t+1} - p_t over all nodes.

f_feedback's sample: the observation history up to t (observe.simulate_estimates: visible nodes
with pixel noise on the table plane, seeded per episode) and a_t -> the true p_t, d_ij, p_ij;
the loss is the MSE of the normalised position residual plus that of the normalised edge
outputs (d_ij residual over the longest observed length, p_ij offset from the edge midpoint).
"""

from __future__ import annotations

import copy
import json
import os
import pickle
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from msgs_json import RobotAction, TopoGraph, decode
from topofold_dynamics.data import read_episode
from topofold_dynamics.graphs import (
    GraphTensors,
    ObservedTensors,
    batch,
    batch_observed,
    to_tensors,
    with_positions,
)
from topofold_dynamics.model import FeedbackModel, ForwardModel, ModelConfig
from topofold_dynamics.observe import ObservationHistory, Topology, simulate_estimates

KINDS = ("forward", "feedback")


@dataclass(frozen=True)
class TrainConfig:
    epochs: int = 40
    batch_size: int = 64
    lr: float = 1e-3
    lr_decay: float = 0.93  # per epoch
    patience: int = 6
    seed: int = 0
    max_samples_per_split: int = 0  # 0 = all
    stride: int = 1  # training samples: every stride-th tick (neighbouring ticks are alike)
    # f_forward: random-walk noise on the input positions (previous position sigma, then a
    # step of sigma_step to the current one), so the model learns to correct the velocity of
    # its own errors in a rollout (as graph network simulators are trained); the target keeps
    # the current position's noise: p_{t+1} + n_t. 0 = off. With 0.5 mm, f_forward trained on
    # the dataset regenerated after the self-collision fix diverged in 8 of 39 test-fold
    # rollouts (to 1e13 mm; another seed: 1 fold to 0.3 m); with 1 mm none did.
    noise_m: float = 0.001
    noise_step_m: float = 0.0006
    # f_forward: also train on open-loop rollouts of this many ticks (the model's own
    # predictions fed back, back-propagated through all of them), windows every
    # rollout_every-th tick of a segment, weighted rollout_weight against the one-step loss;
    # validation then counts the rollout loss too. 0 = one-step only.
    rollout_steps: int = 0
    rollout_every: int = 8
    rollout_weight: float = 0.1
    rollout_batch: int = 16
    # which validation figure keeps the best epoch and stops early: "one_step" (the loss
    # above) or "rollout" (f_forward only: the mean error of open-loop rollouts over every
    # fold of the validation episodes, in mm, the figure the goal is set on; a better one-step
    # fit did not make a better rollout, docs/results/dynamics.md).
    select: str = "one_step"
    # an exponential moving average of the weights, updated after every optimiser step with
    # this decay (0 = off); validation, selection and the checkpoint then use the average,
    # which damps the epoch-to-epoch swings of the rollout error (a fold's rollout diverging
    # in one epoch and not the next was seen).
    ema: float = 0.0
    # stop after the epoch that passes this much wall time since train() began, loading the
    # samples included (0 = no limit), keeping the best epoch as ever: a run sized to what is
    # left of a session.
    time_limit_s: float = 0.0


@dataclass
class Episode:
    seed: int
    graphs: list[TopoGraph]
    actions: list[RobotAction]

    def segments(self, whole_topology: bool = False) -> list[range]:
        """Tick ranges of constant node ids (and, with ``whole_topology``, constant edges and
        regions too: a truth region can change its members without a new node)."""
        out, start = [], 0
        ids = [tuple(n.id for n in g.nodes) for g in self.graphs]
        if whole_topology:
            ids = [(i, tuple((e.source, e.target) for e in g.edges),
                    tuple((r.id, r.nodes) for r in g.regions))
                   for i, g in zip(ids, self.graphs, strict=True)]
        for t in range(1, len(ids) + 1):
            if t == len(ids) or ids[t] != ids[start]:
                out.append(range(start, t))
                start = t
        return out


def _split_seeds(data_dirs: list[Path], split: str) -> Iterator[tuple[Path, int]]:
    for d in data_dirs:
        card_path = d / "card.json"
        if not card_path.exists():
            raise FileNotFoundError(f"{card_path} is missing: make the dataset with "
                                    "`topofold data folds --episodes N --seed S --out DIR`")
        for seed in json.loads(card_path.read_text())["splits"][split]:
            yield d, seed


def load_episode(data_dir: Path, seed: int) -> Episode:
    """One episode, decoded and validated; the decoded form is cached next to the dataset
    (``DIR/cache/ep_SEED.pkl``, ours, rebuilt when the episode file is newer): decoding the
    JSON with schema validation is most of the loading time."""
    path = data_dir / "episodes" / f"ep_{seed:06d}.jsonl.gz"
    cache = data_dir / "cache" / f"ep_{seed:06d}.pkl"
    if cache.exists() and cache.stat().st_mtime >= path.stat().st_mtime:
        with cache.open("rb") as f:
            return pickle.load(f)  # noqa: S301 - written by load_episode itself
    ticks = read_episode(path)
    ep = Episode(seed, [decode(json.dumps(t["graph"])) for t in ticks],
                 [decode(json.dumps(t["action"])) for t in ticks])
    cache.parent.mkdir(exist_ok=True)
    tmp = cache.with_suffix(f".{os.getpid()}.tmp")
    with tmp.open("wb") as f:
        pickle.dump(ep, f, protocol=pickle.HIGHEST_PROTOCOL)
    tmp.replace(cache)
    return ep


def load_episodes(data_dirs: Path | list[Path], split: str) -> Iterator[Episode]:
    dirs = [data_dirs] if isinstance(data_dirs, Path) else list(data_dirs)
    for d, seed in _split_seeds(dirs, split):
        yield load_episode(d, seed)


def reached_action(actions: list[RobotAction], t: int) -> RobotAction:
    """a_t for the transition t -> t+1: the grasp position reached at t+1, with the grasped
    node of t when t+1 has none (the release tick)."""
    a = actions[t + 1]
    if a.grasped_node is None and actions[t].grasped_node is not None:
        a = RobotAction(stamp_ns=a.stamp_ns, frame_id=a.frame_id, seq=a.seq, p_robot=a.p_robot,
                        gripper=a.gripper, grasped_node=actions[t].grasped_node)
    return a


ForwardSample = tuple[GraphTensors, torch.Tensor]
FeedbackSample = tuple[ObservedTensors, torch.Tensor, torch.Tensor, torch.Tensor]


def forward_samples(episode: Episode) -> list[ForwardSample]:
    out = []
    for seg in episode.segments():
        for t in list(seg)[:-1]:
            out.append((to_tensors(episode.graphs[t], reached_action(episode.actions, t),
                                   episode.actions[t]),
                        torch.tensor([n.p for n in episode.graphs[t + 1].nodes],
                                     dtype=torch.float32)))
    return out


Window = list[ForwardSample]  # consecutive transitions t, t+1, ... of one topology


def forward_windows(episode: Episode, steps: int, every: int) -> list[Window]:
    """Runs of ``steps`` consecutive transitions inside one segment, starting every
    ``every``-th tick, with the gripper closed at the start (the rollouts that matter)."""
    out = []
    for seg in episode.segments():
        samples = forward_samples(Episode(episode.seed, [episode.graphs[t] for t in seg],
                                          [episode.actions[t] for t in seg]))
        for k in range(0, len(samples) - steps + 1, max(1, every)):
            if int(samples[k][0].grasped.sum()) == 1:
                out.append(samples[k:k + steps])
    return out


def load_windows(data_dirs: Path | list[Path], split: str, steps: int, every: int,
                 limit: int = 0) -> list[Window]:
    out: list[Window] = []
    for ep in load_episodes(data_dirs, split):
        out += forward_windows(ep, steps, every)
        if limit and len(out) >= limit:
            return out[:limit]
    return out


def rollout_loss(model: ForwardModel, windows: list[Window]) -> torch.Tensor:
    """Mean normalised squared error over an open-loop rollout of every window (batched:
    each step's graphs are one disjoint union; the actions come from the data, the positions
    from the model's previous prediction)."""
    steps = min(len(w) for w in windows)
    truth = [batch([w[s][0] for w in windows]) for s in range(steps)]
    targets = [torch.cat([w[s][1] for w in windows]) for s in range(steps)]
    g = truth[0]
    loss = torch.zeros(())
    for s in range(steps):
        pred = model(g)
        loss = loss + (((pred - targets[s]) / model.dp_scale) ** 2).mean()
        if s + 1 < steps:
            g = with_positions(g, pred, g.positions())
            g.grasped, g.robot, g.robot_prev = truth[s + 1].grasped, truth[s + 1].robot, \
                truth[s + 1].robot_prev
    return loss / steps


def rollout(episode: Episode, seg: range, step) -> tuple[np.ndarray, np.ndarray]:
    """(predicted [T, N, 3], true [T, N, 3]) over the segment, open loop; ``step(g) ->
    next positions`` with g carrying a_t."""
    ticks = list(seg)
    true = np.array([[n.p for n in episode.graphs[t].nodes] for t in ticks])
    g = to_tensors(episode.graphs[ticks[0]], None)
    preds = [g.positions().numpy().copy()]
    for t in ticks[:-1]:
        a_g = to_tensors(episode.graphs[t], reached_action(episode.actions, t),
                         episode.actions[t])
        g.grasped, g.robot, g.robot_prev = a_g.grasped, a_g.robot, a_g.robot_prev
        with torch.no_grad():
            nxt = step(g)
        g = with_positions(g, nxt, g.positions())  # d_ij: the running max of the lengths
        preds.append(nxt.numpy().copy())
    return np.array(preds), true


def fold_segments(episode: Episode) -> list[range]:
    """The segments of constant nodes in which the gripper holds the fabric (a whole fold:
    approach, grasp, lift, place, release, settle)."""
    return [s for s in episode.segments()
            if len(s) > 10 and any(episode.actions[t].gripper for t in s)]


def rollout_error_mm(model: ForwardModel, episodes: list[Episode]) -> float:
    """Mean node position error (mm) of ``model``'s open-loop rollouts over every fold of
    ``episodes`` (the mean over folds of each fold's mean, as ``eval dynamics`` reports it);
    a rollout that runs away counts as 1 m (one fold would otherwise outweigh all others)."""
    means = []
    for ep in episodes:
        for seg in fold_segments(ep):
            pred, true = rollout(ep, seg, model.predict)
            err = float((np.linalg.norm(pred - true, axis=2) * 1e3).mean())
            means.append(min(err, 1e3) if np.isfinite(err) else 1e3)
    if not means:
        raise ValueError("no folds to roll out in the validation episodes")
    return float(np.mean(means))


def default_pixel_to_table():
    from topofold_sim.camera import CameraConfig

    return CameraConfig().pixel_to_table


def feedback_samples(episode: Episode, history: int, pixel_to_table=None
                     ) -> list[FeedbackSample]:
    pixel_to_table = pixel_to_table or default_pixel_to_table()
    rng = np.random.default_rng([episode.seed, 11])
    out = []
    for seg in episode.segments(whole_topology=True):
        graphs = [episode.graphs[t] for t in seg]
        hist = ObservationHistory(Topology.of(graphs[0]), history)
        for t, g, (est, vis) in zip(seg, graphs, simulate_estimates(graphs, pixel_to_table,
                                                                     rng), strict=True):
            hist.push(est, vis)
            obs = hist.tensors(episode.actions[t])
            d = torch.tensor([e.d_ij for e in g.edges], dtype=torch.float32).repeat_interleave(2)
            p = torch.tensor([e.p_ij for e in g.edges], dtype=torch.float32).repeat_interleave(
                2, dim=0)
            out.append((obs, torch.tensor([n.p for n in g.nodes], dtype=torch.float32), d, p))
    return out


def load_samples(data_dirs: Path | list[Path], split: str, kind: str = "forward",
                 limit: int = 0, history: int = 4) -> list:
    if kind not in KINDS:
        raise ValueError(f"unknown model kind {kind!r}: use one of {KINDS}")
    out: list = []
    for ep in load_episodes(data_dirs, split):
        out += forward_samples(ep) if kind == "forward" else feedback_samples(ep, history)
        if limit and len(out) >= limit:
            return out[:limit]
    return out


def _stats(t: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    return t.mean(0), t.std(0)


def normalisation(kind: str, samples: list, model: ForwardModel | FeedbackModel | None = None
                  ) -> dict[str, tuple[torch.Tensor, torch.Tensor]]:
    """Means and scales of the inputs and targets over ``samples``; f_forward's node, edge and
    robot inputs as ``model`` sees them (its frame; default: the plain features)."""
    model = model if isinstance(model, ForwardModel) else None
    if kind == "forward":
        gs = [g for g, _ in samples]
        rel = torch.cat([(g.robot - g.positions())[g.grasped == 1] for g in gs])
        dp = torch.cat([nxt - g.positions() for g, nxt in samples])
        step = torch.cat([g.gripper_step()[g.grasped == 1] for g in gs])
        edge_out = None
    else:
        gs = [o.graph for o, *_ in samples]
        rel = torch.cat([(o.graph.robot - o.current_estimate)[o.graph.grasped == 1]
                         for o, *_ in samples])
        dp = torch.cat([p - o.current_estimate for o, p, _, _ in samples])
        edge_out = torch.cat([torch.cat([(d - o.observed_max_length).unsqueeze(1),
                                         pij - o.edge_midpoint], dim=1)
                              for o, _, d, pij in samples])
    robot = torch.cat([g.robot[g.grasped == 1] for g in gs] or [torch.zeros(1, 3)])
    if model is not None:
        robot = model.robot_features(robot)
    stats = {"x": _stats(torch.cat([g.x if model is None else model.node_features(g)
                                    for g in gs])),
             "e": _stats(torch.cat([g.edge_attr if model is None else model.edge_features(g)
                                    for g in gs])),
             "robot": _stats(robot) if len(robot) > 1 else (torch.zeros(3), torch.ones(3)),
             "robot_rel": _stats(rel) if len(rel) > 1 else (torch.zeros(3), torch.ones(3)),
             "dp": _stats(dp)}
    if model is not None and model.cfg.gripper_offsets:
        offs = [model.gripper_offsets(g, g.robot) for g in gs]
        offs = torch.cat([o[f[:, 0] > 0] for o, f in offs] or [torch.zeros(0, 3)])
        stats["robot_all"] = _stats(offs) if len(offs) > 1 else (torch.zeros(3), torch.ones(3))
    if edge_out is not None:
        stats["edge_out"] = _stats(edge_out)
    else:
        stats["robot_step"] = _stats(step) if len(step) > 1 else (torch.zeros(3), torch.ones(3))
    return stats


def forward_loss(model: ForwardModel, samples: list[ForwardSample],
                 noise: tuple[float, float] = (0.0, 0.0),
                 generator: torch.Generator | None = None) -> torch.Tensor:
    g = batch([s[0] for s in samples])
    target = torch.cat([s[1] for s in samples])
    if noise[0] > 0 or noise[1] > 0:
        p = g.positions()
        n_prev = torch.randn(p.shape, generator=generator) * noise[0]
        n_now = n_prev + torch.randn(p.shape, generator=generator) * noise[1]
        g = with_positions(g, p + n_now, p - g.x[:, 3:6] / 30.0 + n_prev)
        target = target + n_now
    return (((model(g) - target) / model.dp_scale) ** 2).mean()


def feedback_loss(model: FeedbackModel, samples: list[FeedbackSample]) -> torch.Tensor:
    o = batch_observed([s[0] for s in samples])
    p_true = torch.cat([s[1] for s in samples])
    d_true = torch.cat([s[2] for s in samples])
    pij_true = torch.cat([s[3] for s in samples])
    p, d, pij = model(o)
    node = (((p - p_true) / model.dp_scale) ** 2).mean()
    scale = model.edge_out_scale
    edge = (((d - d_true) / scale[0]) ** 2).mean() + \
        (((pij - pij_true) / scale[1:]) ** 2).mean()
    return node + edge


def make_model(kind: str, cfg: ModelConfig) -> ForwardModel | FeedbackModel:
    return ForwardModel(cfg) if kind == "forward" else FeedbackModel(cfg)


def train(data_dirs: Path | list[Path], out: Path, model_cfg: ModelConfig | None = None,
          cfg: TrainConfig | None = None, progress: bool = True, kind: str = "forward"
          ) -> dict:
    """Train, keep the best-validation weights, write ``out`` (.pt) and ``out``-curve.png."""
    from tqdm import tqdm

    torch.set_num_threads(1)  # small graphs: one thread is faster than two on a shared CPU
    cfg = cfg or TrainConfig()
    model_cfg = model_cfg or ModelConfig()
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    t0 = time.monotonic()
    load = dict(kind=kind, limit=cfg.max_samples_per_split, history=model_cfg.history)
    train_s = load_samples(data_dirs, "train", **load)[::max(1, cfg.stride)]
    val_s = load_samples(data_dirs, "val", **load) or train_s[-200:]
    if not train_s:
        raise ValueError(f"no training transitions in {data_dirs}: run topofold data folds")
    if cfg.select not in ("one_step", "rollout") or (cfg.select == "rollout"
                                                      and kind != "forward"):
        raise ValueError(f"select={cfg.select!r}: use 'one_step', or 'rollout' for f_forward")
    val_eps = list(load_episodes(data_dirs, "val")) if cfg.select == "rollout" else []
    if cfg.select == "rollout" and not any(fold_segments(ep) for ep in val_eps):
        raise ValueError(f"select='rollout' needs validation episodes with folds in "
                         f"{data_dirs}: its card's val split has none")
    rolls = kind == "forward" and cfg.rollout_steps > 0
    if rolls:
        win = dict(steps=cfg.rollout_steps, every=cfg.rollout_every)
        train_w = load_windows(data_dirs, "train", **win)
        val_w = load_windows(data_dirs, "val", **win) or train_w[-64:]
    model = make_model(kind, model_cfg)
    model.set_normalisation(normalisation(kind, train_s, model))
    loss_of = forward_loss if kind == "forward" else feedback_loss
    gen = torch.Generator().manual_seed(cfg.seed)
    noisy = (lambda m, s: forward_loss(m, s, (cfg.noise_m, cfg.noise_step_m), gen)) \
        if kind == "forward" else feedback_loss
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    if not 0.0 <= cfg.ema < 1.0:
        raise ValueError(f"ema={cfg.ema}: use a decay in [0, 1) (0 = off)")
    judged = copy.deepcopy(model) if cfg.ema > 0 else model  # what is validated and kept
    sched = torch.optim.lr_scheduler.ExponentialLR(opt, gamma=cfg.lr_decay)
    history: list[tuple[float, float]] = []
    val_rollout: list[float] = []  # mm, per epoch, with select="rollout"
    best = (float("inf"), None)
    bad = 0
    stopped = "all epochs"
    bar = tqdm(range(cfg.epochs), desc=f"train f_{kind}", unit="epoch", disable=not progress)
    for _epoch in bar:
        model.train()
        order = rng.permutation(len(train_s))
        w_order = rng.permutation(len(train_w)) if rolls else None
        losses = []
        for b, k in enumerate(range(0, len(order), cfg.batch_size)):
            loss = noisy(model, [train_s[i] for i in order[k:k + cfg.batch_size]])
            if rolls:
                j = (b * cfg.rollout_batch) % max(1, len(train_w) - cfg.rollout_batch + 1)
                loss = loss + cfg.rollout_weight * rollout_loss(
                    model, [train_w[i] for i in w_order[j:j + cfg.rollout_batch]])
            opt.zero_grad()
            loss.backward()
            opt.step()
            if judged is not model:
                with torch.no_grad():
                    for avg, p in zip(judged.parameters(), model.parameters(), strict=True):
                        avg.lerp_(p, 1.0 - cfg.ema)
            losses.append(float(loss.detach()))
        sched.step()
        model.eval()
        judged.eval()
        with torch.no_grad():
            val = float(np.mean([float(loss_of(judged, val_s[k:k + 256]))
                                 for k in range(0, len(val_s), 256)]))
            if rolls:
                val += cfg.rollout_weight * float(np.mean(
                    [float(rollout_loss(judged, val_w[k:k + 64]))
                     for k in range(0, len(val_w), 64)]))
        history.append((float(np.mean(losses)), val))
        score = val
        if cfg.select == "rollout":
            score = rollout_error_mm(judged, val_eps)
            val_rollout.append(score)
        bar.set_postfix(train=f"{history[-1][0]:.4f}", val=f"{val:.4f}",
                        **({"val_rollout_mm": f"{score:.2f}"} if val_rollout else {}))
        if score < best[0] - 1e-6:
            best = (score, {k: v.clone() for k, v in judged.state_dict().items()})
            bad = 0
        else:
            bad += 1
            if bad >= cfg.patience:
                stopped = "early stop"
                break
        if cfg.time_limit_s and time.monotonic() - t0 >= cfg.time_limit_s:
            stopped = "time limit"
            break
    out.parent.mkdir(parents=True, exist_ok=True)
    torch.save({"kind": kind, "state_dict": best[1], "model_config": model_cfg.as_dict(),
                "history": history, "val_rollout_mm": val_rollout,
                "train_samples": len(train_s), "val_samples": len(val_s),
                "data": [str(d) for d in ([data_dirs] if isinstance(data_dirs, Path)
                                          else data_dirs)],
                "train_config": dict(cfg.__dict__)}, out)
    _curve(history, out.with_suffix(".curve.png"), kind, val_rollout)
    return {"best_val": best[0], "select": cfg.select, "epochs": len(history),
            "stopped": stopped,
            "train_samples": len(train_s),
            "rollout_windows": len(train_w) if rolls else 0,
            "val_samples": len(val_s), "wall_s": time.monotonic() - t0}


def load_model(path: Path) -> ForwardModel | FeedbackModel:
    """A checkpoint written by ``train`` (``torch.load(weights_only=True)``)."""
    if not Path(path).exists():
        raise FileNotFoundError(f"no checkpoint at {path}: train one with "
                                "`topofold train dynamics` or use the committed weights")
    ckpt = torch.load(path, weights_only=True)
    model = make_model(ckpt.get("kind", "forward"), ModelConfig(**ckpt["model_config"]))
    model.load_state_dict(ckpt["state_dict"])
    model.eval()
    return model


def load_models(weights_dir: Path | str | None = None, feedback: bool = True
                ) -> tuple[ForwardModel, FeedbackModel | None]:
    """(f_forward, f_feedback) from a weights folder (None or "": the committed weights):
    its ``forward.pt``, and its ``feedback.pt`` where it has one, else the committed f_feedback
    (a folder of f_forward variants, such as ``weights_pin``, needs no copy of it);
    ``feedback=False``: no f_feedback."""
    from topofold_dynamics.cli import WEIGHTS_DIR, weights_folder

    folder = weights_folder(weights_dir)
    forward = load_model(folder / "forward.pt")
    if not isinstance(forward, ForwardModel):
        raise ValueError(f"{folder / 'forward.pt'} holds a {type(forward).__name__}, "
                         "not f_forward")
    if not feedback:
        return forward, None
    fb = folder / "feedback.pt"
    return forward, load_model(fb if fb.exists() else WEIGHTS_DIR / "feedback.pt")


def _curve(history: list[tuple[float, float]], path: Path, kind: str,
           val_rollout: list[float] | None = None) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5.6 if val_rollout else 5, 3.2))
    ax.plot([h[0] for h in history], label="train")
    ax.plot([h[1] for h in history], label="val")
    ax.set_xlabel("epoch")
    ax.set_ylabel("loss (normalised MSE)")
    ax.set_title(f"f_{kind}")
    ax.set_yscale("log")
    handles, labels = ax.get_legend_handles_labels()
    if val_rollout:  # the selection figure, on its own axis
        ax2 = ax.twinx()
        (line,) = ax2.plot(val_rollout, color="tab:red", label="val rollout (mm)")
        kept = int(np.argmin(val_rollout))
        ax2.plot([kept], [val_rollout[kept]], "o", color="tab:red", mfc="none", ms=9)
        ax2.set_ylabel("val rollout error (mm)")
        handles.append(line)
        labels.append(line.get_label())
    ax.legend(handles, labels, fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
