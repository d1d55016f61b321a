"""End to end through the launcher: the main job folds one short seed (ground-truth
perception, one fold) through the node graph, records it, writes the run folder; the same seed
in process (topofold.system, the bench's default) gives the same run tick for tick."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from rosbags.highlevel import AnyReader
from rosbags.typesys import Stores, get_typestore

from topofold.foldrun import read_fold
from topofold.mainjob import MODES, MainJobError, launch_command

pytestmark = pytest.mark.ros

SEED = 7  # a right sleeve first: one fold of ~8 s of sim time


def test_launch_command_picks_the_profile_and_the_mode() -> None:
    import argparse

    args = argparse.Namespace(mode="open_loop", seed=3, max_folds=2, garment='{"a": 1}',
                              render_cues=False, perception_weights="")
    cmd = launch_command(args, Path("b"), 5)
    assert cmd[cmd.index("launch") + 1] == "sim_fold" == MODES["open_loop"][0]
    assert {"sim.seed:=3", "controller.max_folds:=2", "controller.open_loop:=true"} <= set(cmd)
    assert any(c.startswith("sim.garment:=") for c in cmd)
    assert "/camera/depth/.*" in cmd[cmd.index("--record-exclude") + 1]
    assert not any(c.startswith("sim.render_cues") for c in cmd)
    from topofold.ros.bag_record import NODE_NAME  # the controller waits for the recorder

    assert f"controller.wait_for_subscriber:={NODE_NAME}" in cmd
    cued = launch_command(argparse.Namespace(**{**vars(args), "render_cues": True}),
                           Path("b"), 5)
    assert "sim.render_cues:=true" in cued
    weighted = launch_command(argparse.Namespace(**{**vars(args), "perception_weights": "w"}),
                              Path("b"), 5)
    assert f"extractor.weights:={Path('w').resolve()}" in weighted
    with pytest.raises(MainJobError, match="needs a mode with perception"):
        launch_command(argparse.Namespace(**{**vars(args), "mode": "truth",
                                             "perception_weights": "w"}), Path("b"), 5)
    pin = Path(__file__).parents[1] / "topofold_dynamics" / "weights_pin"
    dyn = launch_command(argparse.Namespace(**{**vars(args), "dynamics_weights": str(pin)}),
                         Path("b"), 5)
    assert f"dynamics.weights_dir:={pin.resolve()}" in dyn
    assert not any(c.startswith("dynamics.") for c in cmd)
    with pytest.raises(MainJobError, match="no forward.pt there"):
        launch_command(argparse.Namespace(**{**vars(args), "dynamics_weights": "nowhere"}),
                       Path("b"), 5)


def test_main_job_folds_through_the_node_graph_as_in_process(tmp_path: Path, ros_env) -> None:
    text = _fold(tmp_path, ros_env, "truth")
    assert "exception" not in text.lower(), text[-3000:]
    runs = [p for p in tmp_path.iterdir() if p.name != "latest"]
    assert len(runs) == 1 and (tmp_path / "latest").resolve() == runs[0].resolve()
    run = runs[0]
    assert (run / "stages.png").stat().st_size > 10_000
    report = json.loads((run / "report.json").read_text())
    assert report["done"] and report["folds_used"] == 1
    assert report["folds"][0]["kind"] == "sleeve_right"
    assert report["area_ratio"] < report["area_ratio_start"] - 0.05  # the sleeve went over
    # 30 Hz feedback: every tick had its frame's graph (the tick-for-tick equality below says
    # so too); the bag may lack the first graphs, sent before the recorder found the topic
    assert report["ticks_with_their_frames_graph"] >= report["controller_ticks"] - 3
    assert report["control_modes"].get("jacobian", 0) > 50  # the learned J_f drove the fold

    with AnyReader([run / "bag"]) as reader:  # readable by rosbags, every topic flowed
        counts = {c.topic: c.msgcount for c in reader.connections}
    for topic in ("/clock", "/camera/color/image_raw", "/joint_states", "/sim/garment_truth",
                  "/topofold/graph", "/topofold/graph/predicted", "/topofold/jacobian",
                  "/topofold/action", "/topofold/fold_status", "/topofold/markers",
                  "/velocity_controller/commands", "/gripper/command"):
        assert counts.get(topic, 0) > 0, f"{topic} was not recorded: {sorted(counts)}"
    assert "/camera/depth/image_raw" not in counts  # excluded from the run's bag

    from topofold.system import run_system

    ticks: list[tuple[int, str, str]] = []

    def record(session, ctrl) -> None:
        ticks.append((int(round(session.sim_time_s * 1e9)), ctrl.stage, ctrl.mode))

    result, _ = run_system(SEED, "truth", max_folds=1, on_tick=record)
    assert result.done and result.folds_used == 1
    ros = [(s.stamp_ns, s.stage, s.control_mode) for s in read_fold(run / "bag").statuses]
    assert len(ros) > len(ticks) > 300
    assert ros[:len(ticks)] == ticks  # the node graph and the in-process run agree


def test_main_job_with_full_perception_is_the_in_process_run(tmp_path: Path, ros_env) -> None:
    """The learned perception through the node graph (extractor, tracker in the extractor's
    order, the network on one torch thread) gives the in-process run's graphs and actions to
    the bit, frame for frame, over a whole sleeve fold with its extractions; the run's bag
    replayed frame by frame gives its graphs again."""
    text = _fold(tmp_path, ros_env, "full")
    assert "timed out" not in text.lower(), text[-3000:]
    run = next(p for p in tmp_path.iterdir() if p.name != "latest")
    log = read_fold(run / "bag")

    from topofold.system import run_system

    result, source = run_system(SEED, "full", max_folds=1, trace=True)
    assert result.done and result.folds_used == 1 and source.counts["extractions"] >= 2
    graphs, actions = source.trace_graphs, source.trace_actions
    fed = sorted(graphs)
    assert len(actions) > 300 and len(fed) > 300
    # every command and every corrected graph, to the bit (the bag may lack the first graphs,
    # sent before the recorder's subscription matched the dynamics node)
    assert len([s for s in fed if s not in log.graphs]) <= 3
    differ = [s for s in sorted(actions) if log.actions.get(s) != actions[s]]
    differ += [s for s in fed if s in log.graphs and log.graphs[s].nodes != graphs[s].nodes]
    assert not differ, (f"{len(set(differ))} of {len(actions)} frames differ, the first at "
                        f"{min(differ) * 1e-9:.3f} s of sim time (in process "
                        f"{source.counts}); the node graph's log: {text[-2000:]}")

    # The run's bag replayed frame by frame (the replay profile) gives the run's graphs again
    replayed = tmp_path / "replayed"
    out = subprocess.run([sys.executable, "-m", "topofold.cli", "launch", "replay", "--bag",
                          str(run / "bag"), "--record", str(replayed), "--domain-id",
                          ros_env["ROS_DOMAIN_ID"]],
                         env=ros_env, capture_output=True, text=True, timeout=300)
    text = out.stdout + out.stderr
    assert out.returncode == 0, text[-3000:]
    assert "0 waits timed out" in text, text[-3000:]
    again = _graphs(replayed)
    assert len(again) >= len(log.graphs) - 3, (len(again), len(log.graphs))
    assert all(log.graphs[s].nodes == g.nodes for s, g in again.items() if s in log.graphs)


def _fold(runs: Path, ros_env, mode: str) -> str:
    """``topofold fold`` of SEED, one fold, in ``mode``; its output (it exited 0, no
    traceback)."""
    out = subprocess.run([sys.executable, "-m", "topofold.cli", "fold", "--seed", str(SEED),
                          "--mode", mode, "--max-folds", "1", "--no-gif", "--runs-dir",
                          str(runs), "--domain-id", ros_env["ROS_DOMAIN_ID"]],
                         env=ros_env, capture_output=True, text=True, timeout=600)
    text = out.stdout + out.stderr
    assert out.returncode == 0, text[-3000:]
    assert "Traceback" not in text, text[-3000:]
    return text


def _graphs(bag: Path) -> dict:
    """The corrected graphs of a bag by stamp."""
    from msgs_json import decode
    from topofold.bag.reader import BagReader

    store = get_typestore(Stores.ROS2_JAZZY)
    return {g.stamp_ns: g for g in (
        decode(store.deserialize_cdr(m.data, "std_msgs/msg/String").data)
        for m in BagReader(bag).messages(["/topofold/graph"]))}
