"""The fold dataset: simulated pick-and-place folds recorded at the control rate.

``topofold data folds --episodes N --seed S --out DIR`` flings a seeded jacket per episode and
runs one to three scripted lift-and-place folds with randomised choices: which folds (sleeves,
then the body), the grasp node (cuff or the node before it; the hem centre or a hem corner),
the crease (turned by up to ±15° and moved by up to ±3 cm), the arc's radius (0.8-1.1 of the
grasp's distance to the crease, so both slack and taut carries occur), the carrying speed
(0.08-0.20 m/s), and, in a fifth of the folds, a slip (half the pinched vertices let go
mid-carry). Every control tick records the ground-truth graph G_t (GarmentTruth, with pixels
and visibility from the camera, so the corrective model's inputs can be derived: visible nodes
only, pixel noise, no d_ij / p_ij) and the action a_t (grasp point, gripper, grasped node).
Consecutive lines of an episode are (G_t, a_t) -> G_{t+1}.

Layout of DIR: ``episodes/ep_SEED.jsonl.gz`` (gzip; one JSON object per tick: ``{"tick", "graph",
"action"}``, graphs and actions as msgs_json payloads), ``card.json`` and ``CARD.md``
(episodes, transitions, garment ranges, splits, generation time). Splits are by episode and by
garment: jackets in the widest fifth of the body-width range go to ``test`` only; the others
are split train/val/test by a hash of the episode seed.
"""

from __future__ import annotations

import gzip
import hashlib
import json
import math
import multiprocessing as mp
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from msgs_json import RobotAction, encode
from topofold.repro import digest_files, machine_line, machine_record, warn_if_unpinned
from topofold_sim.garment import JACKET_RANGES
from topofold_sim.scripted import (
    ArmFollower,
    FoldStep,
    ScriptedFoldConfig,
    plan_jacket_folds,
    run_fold,
)
from topofold_sim.session import SimSession

HELD_OUT_WIDTH_FRACTION = 0.2  # the widest fifth of body widths: test only


@dataclass(frozen=True)
class EpisodeSummary:
    seed: int
    ticks: int
    folds: tuple[str, ...]
    slips: int
    body_width_m: float
    split: str
    wall_s: float


def split_of(seed: int, body_width_m: float) -> str:
    lo, hi = JACKET_RANGES["body_width_m"]
    if body_width_m >= hi - HELD_OUT_WIDTH_FRACTION * (hi - lo):
        return "test"
    h = int(hashlib.sha256(str(seed).encode()).hexdigest(), 16) % 10
    return "train" if h < 8 else ("val" if h == 8 else "test")


def _jitter(step: FoldStep, rng: np.random.Generator, session: SimSession,
            kind: str) -> FoldStep:
    """A randomised variant of a planned fold (grasp node, crease angle and offset)."""
    mesh = session.mesh
    kp = mesh.keypoints
    grasp = step.grasp_vertex
    if kind == "sleeve" and rng.random() < 0.3:
        side = "left" if "left" in step.name else "right"
        grasp = kp[f"sleeve_{side}_2"]
    elif kind == "body" and rng.random() < 0.4:
        grasp = kp["hem_left" if rng.random() < 0.5 else "hem_right"]
    th = math.radians(float(rng.uniform(-15, 15)))
    c, s = math.cos(th), math.sin(th)
    d = step.crease_direction
    direction = np.array([c * d[0] - s * d[1], s * d[0] + c * d[1], d[2]])
    normal = np.array([-direction[1], direction[0], 0.0]) / max(np.linalg.norm(direction), 1e-9)
    point = step.crease_point + normal * float(rng.uniform(-0.03, 0.03))
    return FoldStep(step.name, int(grasp), point, direction)


def record_episode(seed: int, out_dir: Path, max_folds: int = 3) -> EpisodeSummary:
    """Fling, fold with randomised choices, and write ``ep_SEED.jsonl``; see the module doc."""
    t0 = time.monotonic()
    rng = np.random.default_rng([seed, 7])
    session = SimSession()
    lines: list[str] = []
    slips = 0
    done: list[str] = []
    try:
        session.reset(seed)
        mesh = session.mesh

        def record() -> None:
            obs = session.observe(render=True)
            grasped = None
            if obs.gripper_closed:
                verts = session.truth.node_vertices()
                pos = session.bench.cloth_positions()
                ids = list(verts)
                d = [np.linalg.norm(pos[verts[i]] - obs.grasp_point_m) for i in ids]
                grasped = int(ids[int(np.argmin(d))])
            action = RobotAction(stamp_ns=obs.stamp_ns, frame_id="table", seq=len(lines),
                                 p_robot=tuple(float(x) for x in obs.grasp_point_m),
                                 gripper=int(obs.gripper_closed), grasped_node=grasped)
            lines.append(json.dumps({"tick": len(lines), "graph": json.loads(encode(obs.truth)),
                                     "action": json.loads(encode(action))},
                                    separators=(",", ":")))
            slip_hook()

        slip_at = {"tick": -1}

        def slip_hook() -> None:
            nonlocal slips
            bench = session.bench
            if len(lines) == slip_at["tick"] and bench.grasp.closed and \
                    len(bench.grasp.pinned) > 1:
                keep = bench.grasp.pinned[: len(bench.grasp.pinned) // 2]
                offsets = bench.grasp._offsets[: len(keep)]
                bench.grasp.pinned, bench.grasp._offsets = keep, offsets
                bench.cloth.solver.pin(keep, bench.cloth.solver.x[keep])
                slips += 1

        cfg = ScriptedFoldConfig(speed_m_s=float(rng.uniform(0.08, 0.20)),
                                 arc_radius_scale=float(rng.uniform(0.8, 1.1)))
        follower = ArmFollower(session, cfg, on_tick=record)
        record()
        plan = plan_jacket_folds(session)
        n_folds = int(rng.integers(1, max_folds + 1))
        for step in plan[:n_folds]:
            kind = "body" if step.name == "body" else "sleeve"
            if kind == "body":
                step = plan_jacket_folds(session)[-1]
            step = _jitter(step, rng, session, kind)
            if rng.random() < 0.2:
                slip_at["tick"] = len(lines) + int(rng.integers(60, 140))
            run_fold(session, follower, step, cfg)
            done.append(step.name)
        width = mesh.params.body_width_m
    finally:
        session.close()
    split = split_of(seed, width)
    path = episode_path(out_dir, seed)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".part")
    with gzip.open(tmp, "wt", compresslevel=6) as f:
        f.write("\n".join(lines) + "\n")
    summary = EpisodeSummary(seed=seed, ticks=len(lines), folds=tuple(done), slips=slips,
                             body_width_m=width, split=split, wall_s=time.monotonic() - t0)
    path.with_suffix("").with_suffix(".json").write_text(json.dumps(asdict(summary)))
    tmp.replace(path)  # the episode counts as recorded only once complete
    return summary


def episode_path(out_dir: Path, seed: int) -> Path:
    return out_dir / "episodes" / f"ep_{seed:06d}.jsonl.gz"


def recorded_summary(out_dir: Path, seed: int) -> EpisodeSummary | None:
    """The summary of an episode already on disk (resuming), or None if not recorded. An
    episode file without its summary sidecar (written before sidecars existed) is summarised
    from its ticks and the seed's garment parameters; its fold names and slips are unknown."""
    path = episode_path(out_dir, seed)
    if not path.exists():
        return None
    side = path.with_suffix("").with_suffix(".json")
    if side.exists():
        d = json.loads(side.read_text())
        return EpisodeSummary(**{**d, "folds": tuple(d["folds"])})
    from topofold_sim.garment import sample_jacket_params

    ticks = read_episode(path)
    closed = [t["action"]["gripper"] for t in ticks]
    grasps = sum(1 for a, b in zip(closed, closed[1:], strict=False) if b and not a)
    width = sample_jacket_params(np.random.default_rng(seed)).body_width_m
    return EpisodeSummary(seed=seed, ticks=len(ticks), folds=("unknown",) * grasps, slips=-1,
                          body_width_m=width, split=split_of(seed, width), wall_s=float("nan"))


def _worker(args: tuple[int, str, int]) -> EpisodeSummary:
    seed, out, max_folds = args
    return record_episode(seed, Path(out), max_folds)


def generate(out_dir: Path, episodes: int, seed: int, workers: int = 2, max_folds: int = 3,
             progress: bool = True) -> dict:
    """Record ``episodes`` episodes (seeds seed*100000 + k) in parallel; write the card.
    Episodes already recorded in ``out_dir`` are kept (an interrupted run resumes)."""
    from tqdm import tqdm

    out_dir.mkdir(parents=True, exist_ok=True)
    warn_if_unpinned("topofold data folds")
    seeds = [seed * 100_000 + k for k in range(episodes)]
    t0 = time.monotonic()
    summaries = [s for s in (recorded_summary(out_dir, seed) for seed in seeds) if s]
    done = {s.seed for s in summaries}
    jobs = [(s, str(out_dir), max_folds) for s in seeds if s not in done]
    ctx = mp.get_context("spawn")  # a fresh interpreter per worker: no shared sim state
    with ctx.Pool(processes=max(1, workers)) as pool:
        for summary in tqdm(pool.imap_unordered(_worker, jobs), total=len(seeds),
                            initial=len(done), desc="fold episodes", unit="ep",
                            disable=not progress):
            summaries.append(summary)
    summaries.sort(key=lambda s: s.seed)
    wall = time.monotonic() - t0
    card = {
        "command": f"topofold data folds --episodes {episodes} --seed {seed} --out {out_dir}",
        "episodes": len(summaries),
        "transitions": sum(max(s.ticks - 1, 0) for s in summaries),
        "control_hz": 30,
        "folds": {k: sum(k in s.folds for s in summaries)
                  for k in ("sleeve_left", "sleeve_right", "body")},
        "slips": sum(s.slips for s in summaries if s.slips >= 0),
        "resumed_without_summary": sum(s.slips < 0 for s in summaries),
        "garment_ranges": {k: list(v) for k, v in JACKET_RANGES.items()},
        "held_out": f"body_width_m in the widest {HELD_OUT_WIDTH_FRACTION:.0%} of its range: "
                    "test only",
        "splits": {sp: [s.seed for s in summaries if s.split == sp]
                   for sp in ("train", "val", "test")},
        "generation_wall_s": wall,
        "episode_wall_s_total": float(np.nansum([s.wall_s for s in summaries])),
        "workers": workers,
        # the episodes' graphs and actions, and the machine and OpenBLAS kernels that drew
        # them (topofold/repro.py)
        "episodes_digest": digest_files([episode_path(out_dir, s.seed) for s in summaries]),
        "machine": machine_record(),
        "episodes_detail": [asdict(s) for s in summaries],
    }
    (out_dir / "card.json").write_text(json.dumps(card, indent=1))
    (out_dir / "CARD.md").write_text(_card_markdown(card))
    return card


def _card_markdown(card: dict) -> str:
    sp = card["splits"]
    return "\n".join([
        "# Fold dataset card", "",
        f"Made by `{card['command']}` in {card['generation_wall_s']:.0f} s "
        f"({card['workers']} workers; {card.get('episode_wall_s_total', float('nan')):.0f} s "
        "of episode time in all, counting resumed runs).", "",
        f"- episodes: {card['episodes']}, transitions (G_t, a_t, G_t+1): "
        f"{card['transitions']} at {card['control_hz']} Hz",
        f"- folds: {card['folds']}; slips: {card['slips']}",
        f"- splits: train {len(sp['train'])}, val {len(sp['val'])}, test {len(sp['test'])} "
        f"episodes; {card['held_out']}",
        "- garment parameter ranges (m, deg): " + ", ".join(
            f"{k} {v[0]}-{v[1]}" for k, v in card["garment_ranges"].items()),
        "- each line of episodes/ep_SEED.jsonl.gz: tick, the GarmentTruth graph (positions,"
        " velocities, h, regions, edges with d_ij/p_ij/r_ij, pixels, visibility) and the"
        " RobotAction",
        f"- episodes digest {card.get('episodes_digest', 'not recorded')} (two draws hold the "
        "same episodes when it agrees)",
        machine_line(card.get("machine")), ""])


def read_episode(path: Path) -> list[dict]:
    """The ticks of one episode file: ``[{"tick", "graph", "action"}]`` (payload dicts)."""
    with gzip.open(path, "rt") as f:
        return [json.loads(line) for line in f if line.strip()]
