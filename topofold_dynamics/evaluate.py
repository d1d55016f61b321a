"""``topofold eval dynamics``: the learned models on a held-out split, against baselines, in
one run and one report.

Tables:
1. **One-step prediction**: f_forward, f_forward without the region step, **zero motion**
   (p_{t+1} = p_t), **constant velocity** (p_{t+1} = p_t + v_t dt) and **kinematic** (the
   grasped node's regions move rigidly by the gripper's
   displacement over the step, the rest stay). MSE of the displacement normalised by the full
   model's training statistics (the paper's 0.017 was on its own normalisation, which its text
   does not give: compare rows here, not the number with the paper's), node position RMSE in mm
   (all nodes, and the nodes that moved more than 1 mm in the step).
2. **Open-loop rollout over whole folds**: from the first tick of each fold segment (constant
   topology: approach, grasp, lift, place, release, settle), every model is fed its own
   predictions and the recorded actions; node features are rebuilt from the predicted positions
   (velocity, h, region centres, edge lengths and stretch against the running d_ij, p_ij
   carried with the edge midpoint). Mean and final position error (mm).
3. **Corrective model**: on the same split's simulated camera inputs (observe.py), position
   error of occluded nodes, of visible nodes, and of h, and d_ij error, before correction (the
   tracker's estimates: occluded nodes keep their last estimate; d_ij = the longest length
   observed) and after f_feedback.
4. **Deformation Jacobian**: the batched-tangent J_f against autograd and against central
   finite differences of the model (max abs difference), and against the simulator's own
   finite-difference response to a small gripper displacement on fresh sim folds (cosine
   similarity of the columns, relative error, and gain: the model's norm over the sim's, on
   feature nodes that move with the grasp).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from topofold.measure import Report
from topofold_dynamics.graphs import (
    GraphTensors,
    batch,
    batch_observed,
    to_tensors,
)
from topofold_dynamics.model import FeedbackModel, ForwardModel, deformation_jacobian
from topofold_dynamics.train import (
    Episode,
    feedback_samples,
    fold_segments,
    forward_samples,
    load_episodes,
    load_model,
    rollout,
)

MOVED_MM = 1.0


def kinematic_step(g: GraphTensors, shift: torch.Tensor | None) -> torch.Tensor:
    """The grasped node's regions move rigidly by the gripper's displacement over the step
    (``shift``); everything else stays."""
    pred = g.positions().clone()
    rows = torch.nonzero(g.grasped).flatten()
    if rows.numel() != 1 or shift is None:
        return pred
    k = int(rows[0])
    regions = set(g.member_region[g.member_node == k].tolist())
    moving = sorted({int(n) for n, r in zip(g.member_node.tolist(), g.member_region.tolist(),
                                            strict=True) if r in regions})
    pred[moving] = pred[moving] + shift
    return pred


def _shift(episode: Episode, t: int) -> torch.Tensor | None:
    """The gripper's displacement from t to t+1 while it holds the fabric at both."""
    a0, a1 = episode.actions[t], episode.actions[t + 1]
    if not (a0.gripper and a1.gripper):
        return None
    return torch.tensor(np.subtract(a1.p_robot, a0.p_robot), dtype=torch.float32)


def _gripper_shifts(episode: Episode) -> list[torch.Tensor | None]:
    """``_shift`` for every transition ``forward_samples`` makes, in its order."""
    return [_shift(episode, t) for seg in episode.segments() for t in list(seg)[:-1]]


def evaluate(data_dirs: Path | list[Path], models: dict[str, Path], split: str = "test",
             limit_episodes: int = 0, sim_seeds: tuple[int, ...] = (),
             progress: bool = True) -> Report:
    from tqdm import tqdm

    dirs = [data_dirs] if isinstance(data_dirs, Path) else list(data_dirs)
    episodes = list(load_episodes(dirs, split))
    if limit_episodes:
        episodes = episodes[:limit_episodes]
    if not episodes:
        raise ValueError(f"no {split} episodes in {dirs}")
    loaded = {name: load_model(path) for name, path in models.items()}
    forwards = {k: m for k, m in loaded.items() if isinstance(m, ForwardModel)}
    feedbacks = {k: m for k, m in loaded.items() if isinstance(m, FeedbackModel)}
    report = Report(command="topofold eval dynamics --data " + " --data ".join(map(str, dirs))
                    + f" --split {split}")
    report.figure("episodes", len(episodes))
    _one_step(report, episodes, forwards, split)
    _rollouts(report, episodes, forwards, progress)
    for name, model in feedbacks.items():
        _feedback(report, episodes, name, model)
    if forwards:
        name, model = next(iter(forwards.items()))
        _jacobian_model(report, episodes, name, model)
        if sim_seeds:
            _jacobian_sim(report, forwards, sim_seeds, tqdm if progress else None)
    return report


def _one_step(report: Report, episodes: list[Episode], models: dict[str, ForwardModel],
              split: str) -> None:
    samples = [s for ep in episodes for s in forward_samples(ep)]
    table = report.table(f"one-step prediction on {split} ({len(samples)} transitions)",
                         ["model", "mse_normalised", "rmse_mm", "moving_rmse_mm",
                          "ratio_to_zero_motion"])
    scale = next(iter(models.values())).dp_scale if models else torch.ones(3)
    target = torch.cat([s[1] for s in samples])
    current = torch.cat([s[0].positions() for s in samples])
    moving = (target - current).norm(dim=1) * 1e3 > MOVED_MM
    zero_rmse = float((current - target).pow(2).sum(1).mean().sqrt() * 1e3)

    def row(name: str, pred: torch.Tensor) -> None:
        err = pred - target
        rmse = float(err.pow(2).sum(1).mean().sqrt() * 1e3)
        table.add(model=name, mse_normalised=float(((err / scale) ** 2).mean()), rmse_mm=rmse,
                  moving_rmse_mm=float(err[moving].pow(2).sum(1).mean().sqrt() * 1e3),
                  ratio_to_zero_motion=zero_rmse / max(rmse, 1e-12))

    with torch.no_grad():
        for name, model in models.items():
            row(name, torch.cat([model(batch([s[0] for s in samples[k:k + 512]]))
                                 for k in range(0, len(samples), 512)]))
    row("zero motion", current)
    row("constant velocity", current + torch.cat([g.x[:, 3:6] for g, _ in samples]) / 30.0)
    row("kinematic (grasped regions rigid)",
        torch.cat([kinematic_step(g, shift) for (g, _), shift in
                   zip(samples, [s for ep in episodes for s in _gripper_shifts(ep)],
                       strict=True)]))
    report.figure("moving_node_fraction", float(moving.float().mean()))


def _rollouts(report: Report, episodes: list[Episode], models: dict[str, ForwardModel],
              progress: bool) -> None:
    steps = {name: model for name, model in models.items()}
    steps_fn = {name: (lambda g, m=m: m.predict(g)) for name, m in steps.items()}
    steps_fn["zero motion"] = lambda g: g.positions().clone()
    steps_fn["constant velocity"] = lambda g: g.positions() + g.x[:, 3:6] / 30.0
    segs = [(ep, s) for ep in episodes for s in fold_segments(ep)]
    table = report.table(f"open-loop rollout over whole folds ({len(segs)} folds, "
                         f"{sum(len(s) for _, s in segs)} ticks)",
                         ["model", "mean_error_mm", "final_error_mm", "worst_fold_mean_mm",
                          "grasped_final_mm", "folds_past_0_2m"])
    steps_fn["kinematic (grasped regions rigid)"] = None
    for name, fn in steps_fn.items():
        means, finals, grasped_final = [], [], []
        for ep, seg in segs:
            if fn is None:  # the kinematic rollout: the gripper's recorded displacements
                shifts = iter([_shift(ep, t) for t in list(seg)[:-1]])
                pred, true = rollout(ep, seg, lambda g, it=shifts: kinematic_step(g, next(it)))
            else:
                pred, true = rollout(ep, seg, fn)
            err = np.linalg.norm(pred - true, axis=2) * 1e3
            means.append(float(err.mean()))
            finals.append(float(err[-1].mean()))
            ids = [n.id for n in ep.graphs[seg[0]].nodes]
            held = {ep.actions[t].grasped_node for t in seg if ep.actions[t].grasped_node}
            rows = [ids.index(h) for h in held if h in ids]
            if rows:
                grasped_final.append(float(err[-1, rows].mean()))
        table.add(model=name, mean_error_mm=float(np.mean(means)),
                  final_error_mm=float(np.mean(finals)), worst_fold_mean_mm=float(np.max(means)),
                  grasped_final_mm=float(np.mean(grasped_final)) if grasped_final else None,
                  # a rollout that ran away (mean error past 0.2 m or not finite)
                  folds_past_0_2m=int(sum(not m <= 200.0 for m in means)))


def _feedback(report: Report, episodes: list[Episode], name: str, model: FeedbackModel
              ) -> None:
    samples = [s for ep in episodes for s in feedback_samples(ep, model.cfg.history)]
    before_p, after_p, true_p, vis, before_d, after_d, true_d = [], [], [], [], [], [], []
    with torch.no_grad():
        for k in range(0, len(samples), 256):
            chunk = samples[k:k + 256]
            o = batch_observed([s[0] for s in chunk])
            p, d, _ = model.infer(o)
            before_p.append(o.current_estimate)
            after_p.append(p)
            true_p.append(torch.cat([s[1] for s in chunk]))
            vis.append(o.graph.x[:, 6] > 0.5)
            before_d.append(o.observed_max_length[::2])
            after_d.append(d[::2])
            true_d.append(torch.cat([s[2] for s in chunk])[::2])
    bp, ap, tp, v = (torch.cat(x) for x in (before_p, after_p, true_p, vis))
    bd, ad, td = (torch.cat(x) for x in (before_d, after_d, true_d))

    def rmse(a: torch.Tensor, b: torch.Tensor) -> float:
        return float((a - b).pow(2).sum(-1).mean().sqrt() * 1e3) if len(a) else float("nan")

    table = report.table(f"corrective model {name} ({len(samples)} frames; occluded nodes: "
                         f"{int((~v).sum())} of {len(v)})",
                         ["quantity", "before_mm", "after_mm"])
    table.add(quantity="occluded node position", before_mm=rmse(bp[~v], tp[~v]),
              after_mm=rmse(ap[~v], tp[~v]))
    table.add(quantity="visible node position", before_mm=rmse(bp[v], tp[v]),
              after_mm=rmse(ap[v], tp[v]))
    table.add(quantity="h (height)", before_mm=rmse(bp[:, 2:3], tp[:, 2:3]),
              after_mm=rmse(ap[:, 2:3], tp[:, 2:3]))
    table.add(quantity="d_ij", before_mm=rmse(bd.unsqueeze(1), td.unsqueeze(1)),
              after_mm=rmse(ad.unsqueeze(1), td.unsqueeze(1)))


def _grasped_samples(episodes: list[Episode], count: int) -> list[GraphTensors]:
    gs = [g for ep in episodes for g, _ in forward_samples(ep) if int(g.grasped.sum()) == 1]
    idx = np.linspace(0, len(gs) - 1, min(count, len(gs))).astype(int) if gs else []
    return [gs[i] for i in idx]


def _jacobian_model(report: Report, episodes: list[Episode], name: str,
                    model: ForwardModel) -> None:
    table = report.table(f"Jacobian of {name}: batched tangents vs autograd and vs model "
                         "finite differences (float64)", ["graphs", "max_abs_vs_autograd",
                                                          "max_abs_vs_finite_diff"])
    m64 = ForwardModel(model.cfg).double()
    m64.load_state_dict(model.state_dict())
    worst_a = worst_f = 0.0
    graphs = _grasped_samples(episodes, 20)
    for g in graphs:
        g = _double(g)
        rows = list(range(g.num_nodes))
        _, jac = m64.predict_with_jacobian(g, rows)
        auto = deformation_jacobian(m64, g, rows)
        k = int(torch.nonzero(g.grasped)[0])
        num = torch.zeros_like(jac)
        with torch.no_grad():
            for axis in range(3):
                for sign in (1.0, -1.0):
                    robot = g.robot.clone()
                    robot[k, axis] += sign * 1e-6
                    num[:, axis] += sign * m64(g, robot)[rows].reshape(-1) / 2e-6
        worst_a = max(worst_a, float((jac - auto).abs().max()))
        worst_f = max(worst_f, float((jac - num).abs().max()))
    table.add(graphs=len(graphs), max_abs_vs_autograd=worst_a, max_abs_vs_finite_diff=worst_f)


def _double(g: GraphTensors) -> GraphTensors:
    return GraphTensors(x=g.x.double(), node_type=g.node_type, grasped=g.grasped,
                        robot=g.robot.double(), edge_index=g.edge_index,
                        edge_attr=g.edge_attr.double(), member_node=g.member_node,
                        member_region=g.member_region, num_regions=g.num_regions,
                        node_ids=g.node_ids, graph_of_node=g.graph_of_node,
                        robot_prev=None if g.robot_prev is None else g.robot_prev.double())


def column_agreement(model_j: np.ndarray, sim_j: np.ndarray, moving_norm: float = 0.05
                     ) -> dict | None:
    """One probe: J_f [3N, 3] of a model against the simulator's [3N, 3], over the nodes whose
    sim rows move with the grasp (Frobenius norm of their 3x3 block > ``moving_norm``):
    ``nodes``, the cosine of each column (``cos_x``, ``cos_y``, ``cos_z``), ``rel_error``
    (Frobenius, relative to the sim's) and ``gain`` (the model's norm over the sim's). None if
    no node moves."""
    sj = np.asarray(sim_j).reshape(-1, 3, 3)
    moving = np.linalg.norm(sj, axis=(1, 2)) > moving_norm
    if not moving.any():
        return None
    a = np.asarray(model_j).reshape(-1, 3, 3)[moving].reshape(-1, 3)
    b = sj[moving].reshape(-1, 3)
    cos = [float(a[:, c] @ b[:, c] / max(np.linalg.norm(a[:, c]) * np.linalg.norm(b[:, c]),
                                         1e-12)) for c in range(3)]
    norm_b = max(float(np.linalg.norm(b)), 1e-12)
    return {"nodes": int(moving.sum()), "cos_x": cos[0], "cos_y": cos[1], "cos_z": cos[2],
            "rel_error": float(np.linalg.norm(a - b)) / norm_b,
            "gain": float(np.linalg.norm(a)) / norm_b}


def jacobian_agreement(models: dict[str, ForwardModel], seed: int, every: int = 10,
                       progress=None) -> list[dict]:
    """On a fresh scripted fold of ``seed`` in the sim: at every ``every``-th tick with a grasp,
    each model's J_f on the truth graph vs the simulator's central-difference response (one
    sim probe for all the models). Rows per probe and model (``model``: its name), as
    ``column_agreement`` (a gain above 1: the model expects the nodes to move more with the
    grasp than they do)."""
    from msgs_json import RobotAction
    from topofold_sim.probe import finite_difference_jacobian
    from topofold_sim.scripted import ArmFollower, ScriptedFoldConfig, plan_jacket_folds, run_fold
    from topofold_sim.session import SimSession

    session = SimSession()
    out: list[dict] = []
    tick = {"n": 0}
    try:
        session.reset(seed)

        def probe() -> None:
            tick["n"] += 1
            bench = session.bench
            if tick["n"] % every or not bench.grasp.closed:
                return
            obs = session.observe(render=False)
            truth = obs.truth
            verts = session.truth.node_vertices()
            ids = [n.id for n in truth.nodes]
            pos = bench.cloth_positions()
            grasped = ids[int(np.argmin([np.linalg.norm(pos[verts[i]] - obs.grasp_point_m)
                                         for i in ids]))]
            sim_j = finite_difference_jacobian(bench, np.array([verts[i] for i in ids]),
                                               central=True)
            if sim_j is None:
                return
            action = RobotAction(stamp_ns=0, frame_id="table", seq=0,
                                 p_robot=tuple(float(v) for v in obs.grasp_point_m),
                                 gripper=1, grasped_node=grasped)
            graph = to_tensors(truth, action)
            for name, model in models.items():
                _, model_j = model.predict_with_jacobian(graph, list(range(len(ids))))
                row = column_agreement(model_j.numpy(), sim_j)
                if row is None:  # nothing moves with the grasp: no probe
                    return
                out.append({"model": name, "seed": seed, "tick": tick["n"], **row})

        cfg = ScriptedFoldConfig()
        follower = ArmFollower(session, cfg, on_tick=probe)
        for step in plan_jacket_folds(session):
            if step.name == "body":
                step = plan_jacket_folds(session)[-1]
            run_fold(session, follower, step, cfg)
    finally:
        session.close()
    return out


def _jacobian_sim(report: Report, models: dict[str, ForwardModel], seeds: tuple[int, ...],
                  progress) -> None:
    rows: list[dict] = []
    it = progress(seeds, desc="sim Jacobian probes", unit="seed") if progress else seeds
    for seed in it:
        rows += jacobian_agreement(models, seed)
    probes = len(rows) // max(1, len(models))
    table = report.table(f"J_f vs the simulator's finite differences (seeds {list(seeds)}, "
                         f"{probes} probes during folds, the same probes for every model)",
                         ["model", "statistic", "cos_x", "cos_y", "cos_z", "rel_error",
                          "gain"])
    for name in models:
        mine = [r for r in rows if r["model"] == name]
        if not mine:
            continue
        for stat, fn in (("median", np.median), ("p10", lambda v: np.percentile(v, 10)),
                         ("p90", lambda v: np.percentile(v, 90)), ("mean", np.mean)):
            table.add(model=name, statistic=stat,
                      **{k: float(fn([r[k] for r in mine]))
                         for k in ("cos_x", "cos_y", "cos_z", "rel_error", "gain")})
