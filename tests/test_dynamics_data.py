"""The fold dataset generator on one short seeded episode."""

from __future__ import annotations

import json

import numpy as np

from msgs_json import GarmentTruth, RobotAction, decode
from topofold_dynamics.data import generate, read_episode, split_of


def test_one_episode_records_graphs_and_actions_at_the_control_rate(tmp_path) -> None:
    card = generate(tmp_path, episodes=1, seed=3, workers=1, max_folds=1, progress=False)
    assert card["episodes"] == 1 and card["transitions"] > 100
    files = sorted((tmp_path / "episodes").glob("*.jsonl.gz"))
    assert len(files) == 1
    ticks = read_episode(files[0])
    assert len(ticks) == card["transitions"] + 1
    graphs = [decode(json.dumps(t["graph"])) for t in ticks]
    actions = [decode(json.dumps(t["action"])) for t in ticks]
    assert all(isinstance(g, GarmentTruth) for g in graphs)
    assert all(isinstance(a, RobotAction) for a in actions)
    stamps = np.array([g.stamp_ns for g in graphs])
    assert np.allclose(np.diff(stamps), 1e9 / 30, atol=2)  # every control tick
    closed = [a for a in actions if a.gripper == 1]
    assert closed and all(a.grasped_node is not None for a in closed)
    # The grasped node moves with the gripper while it is held.
    g0 = {n.id: n for n in graphs[0].nodes}
    moved = [np.linalg.norm(np.subtract({n.id: n for n in g.nodes}[a.grasped_node].p,
                                        g0[a.grasped_node].p))
             for g, a in zip(graphs, actions, strict=True) if a.gripper]
    assert max(moved) > 0.05
    assert (tmp_path / "CARD.md").read_text().startswith("# Fold dataset card")


def test_wide_jackets_are_held_out_for_test() -> None:
    assert split_of(1, 0.339) == "test"
    splits = {split_of(s, 0.28) for s in range(200)}
    assert splits == {"train", "val", "test"}
