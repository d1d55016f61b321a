"""The real cell's node graph (`topofold launch cell`) in a dry run: footage of a sim frame
through the camera bridge, the learned perception and dynamics, the controller as a
free-running servo on wall time, and the mock Panda (`--with mock_arm`) in place of the arm's
driver. The fold must get as far as a grasp closed on the mock hand, every command within the
Panda's limits; the operator then pauses it (the arm comes to rest, holding the cloth),
resumes it (the arm moves on) and stops it (done, not a success, and the cell ends), with
`topofold control`. A controller killed while the arm moves leaves it braked to rest by the
command guard (the mock arm, as a real JointGroupVelocityController, holds its last command)."""

from __future__ import annotations

import subprocess
import sys
import time

import cv2
import numpy as np
import pytest

from tests.helpers.ros_wait import spin_until

pytestmark = pytest.mark.ros


@pytest.fixture
def footage(sim_observation, tmp_path):
    """A folder with one frame of the sim (seed 0's fling) and the sim camera's calibration."""
    from topofold_perception.bridge import calibration_yaml
    from topofold_perception.types import CameraModel
    from topofold_sim.camera import CameraConfig

    folder = tmp_path / "footage"
    folder.mkdir()
    cv2.imwrite(str(folder / "000.png"), cv2.cvtColor(sim_observation.frame.rgb,
                                                      cv2.COLOR_RGB2BGR))
    calib = tmp_path / "camera.yaml"
    calib.write_text(calibration_yaml(CameraModel.from_sim(CameraConfig())))
    return folder, calib


def launch_cell(ros_env, footage, *extra: str) -> subprocess.Popen:
    """``topofold launch cell`` on the looped footage, in its own process group."""
    folder, calib = footage
    return subprocess.Popen(
        [sys.executable, "-m", "topofold.cli", "launch", "cell", *extra,
         "-p", f"camera_bridge.source:={folder}", "-p", f"*.calibration:={calib}",
         "-p", "camera_bridge.loop:=true"], env=ros_env, start_new_session=True)


def test_the_cell_profile_folds_on_footage_with_a_mock_arm(ros_env, footage) -> None:
    import rclpy
    from rclpy.node import Node
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Float64MultiArray, String

    from msgs_json import decode
    from topofold.ros.common import stop_process_group
    from topofold_sim import panda

    def operator(verb: str, timeout_s: float = 30.0) -> subprocess.CompletedProcess:
        return subprocess.run([sys.executable, "-m", "topofold.cli", "control", verb,
                               "--timeout-s", str(timeout_s)], env=ros_env,
                              capture_output=True, text=True, timeout=120)

    alone = operator("pause", 0.5)  # no controller yet: a clear error, not a hang
    assert alone.returncode == 1 and "no service /controller/pause" in alone.stderr, alone
    launch = launch_cell(ros_env, footage, "--with", "mock_arm")
    rclpy.init()
    node = Node("cell_test")
    reliable = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
    stages: list[str] = []
    last: dict = {}
    messages: list[str] = []
    joints: list[np.ndarray] = []
    commands: list[np.ndarray] = []
    def on_status(m: String) -> None:
        status = decode(m.data)
        stages.append(status.stage)
        last["status"] = status
        if not messages or messages[-1] != status.message:
            messages.append(status.message)

    node.create_subscription(String, "/topofold/fold_status", on_status, reliable)
    node.create_subscription(JointState, "/joint_states",
                             lambda m: joints.append(np.array(m.position[:7])), 10)
    node.create_subscription(Float64MultiArray, "/velocity_controller/commands",
                             lambda m: commands.append(np.array(m.data)), 10)
    try:
        assert spin_until(node, lambda: "lift" in stages, 180), \
            (f"no grasp closed; stages seen {sorted(set(stages))}, {len(joints)} joint states, "
             f"the controller's messages {messages}")
        assert launch.poll() is None, "a node of the cell died"
        assert np.abs(joints[-1] - np.asarray(panda.HOME_Q_RAD)).max() > 0.1  # it moved
        sent = np.array(commands)
        assert len(sent) > 30 and np.all(np.isfinite(sent))
        assert np.all(np.abs(sent) <= panda.QD_MAX_RAD_S + 1e-9)

        def settle(seconds: float) -> None:
            end = time.monotonic() + seconds
            spin_until(node, lambda: time.monotonic() > end, seconds + 1)

        paused = operator("pause")
        assert paused.returncode == 0 and "paused at stage" in paused.stdout, paused
        assert spin_until(node, lambda: last["status"].message.startswith(
            "paused by the operator"), 10), last["status"]
        settle(1.5)  # braking takes a fraction of a second at the Panda's limits
        at_rest = joints[-1].copy()
        settle(1.0)
        assert np.abs(joints[-1] - at_rest).max() < 1e-9, "the arm moved while paused"
        assert last["status"].control_mode == "hold" and not last["status"].done
        resumed = operator("resume")
        assert resumed.returncode == 0 and "resumed at stage" in resumed.stdout, resumed
        assert spin_until(node, lambda: np.abs(joints[-1] - at_rest).max() > 1e-3
                          or last["status"].stage in ("leave", "extract"), 20), \
            "the arm did not move on after resume"
        stopped = operator("stop")
        assert stopped.returncode == 0 and "stopped at stage" in stopped.stdout, stopped
        assert spin_until(node, lambda: last["status"].done, 10), last["status"]
        assert last["status"].success is False and last["status"].stage == "done"
        assert last["status"].message.startswith("stopped by the operator")
        # The cell's controller exits when done, and the launcher ends the cell with it.
        assert launch.wait(timeout=30) == 0
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
        if launch.poll() is None:
            stop_process_group(launch)


def _child(parent: int, *words: str) -> int:
    """The pid of ``parent``'s child process whose command line has all of ``words``."""
    from pathlib import Path

    for proc in Path("/proc").iterdir():
        if not proc.name.isdigit():
            continue
        try:
            ppid = int((proc / "stat").read_text().rsplit(")", 1)[1].split()[1])
            cmd = (proc / "cmdline").read_bytes().decode(errors="replace").split("\0")
        except (OSError, IndexError, ValueError):
            continue
        if ppid == parent and all(w in cmd for w in words):
            return int(proc.name)
    raise AssertionError(f"no child of {parent} runs {' '.join(words)}")


def test_a_killed_controller_leaves_the_arm_braked_by_the_command_guard(ros_env,
                                                                       footage) -> None:
    """The arm's driver runs outside the launch, as a real one does; the controller is
    SIGKILLed in the lift, where the arm moves: no braking of its own."""
    import os
    import signal

    import rclpy
    from rclpy.node import Node
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import JointState
    from std_msgs.msg import String

    from msgs_json import decode
    from topofold.ros.common import stop_process_group

    arm = subprocess.Popen([sys.executable, "-m", "topofold_control.nodes.mock_arm",
                            "--ros-args", "-p", "command_timeout_s:=0.0"], env=ros_env,
                           start_new_session=True)
    launch = launch_cell(ros_env, footage)
    rclpy.init()
    node = Node("cell_kill_test")
    reliable = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
    stages: list[str] = []
    joints: list[tuple[float, np.ndarray, np.ndarray]] = []
    node.create_subscription(String, "/topofold/fold_status",
                             lambda m: stages.append(decode(m.data).stage), reliable)
    node.create_subscription(JointState, "/joint_states", lambda m: joints.append(
        (time.monotonic(), np.array(m.position[:7]), np.array(m.velocity[:7]))), 10)
    try:
        assert spin_until(node, lambda: "lift" in stages and joints
                          and np.abs(joints[-1][2]).max() > 0.05, 180), \
            f"the arm never moved in the lift; stages seen {sorted(set(stages))}"
        os.kill(_child(launch.pid, "topofold_control.node"), signal.SIGKILL)
        killed = time.monotonic()
        assert spin_until(node, lambda: not np.any(joints[-1][2]), 10), \
            f"the arm still moves at {joints[-1][2]} rad/s after the controller was killed"
        rest_after_s = joints[-1][0] - killed
        assert rest_after_s < 2.0, rest_after_s  # 0.1 s measured; the load moves it
        rest = joints[-1][1].copy()
        end = time.monotonic() + 1.0
        spin_until(node, lambda: time.monotonic() > end, 2)
        assert np.abs(joints[-1][1] - rest).max() < 1e-9, "the arm moved on"
        assert launch.wait(timeout=30) == 1  # a node died: the launcher stops the cell
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
        for proc in (launch, arm):
            if proc.poll() is None:
                stop_process_group(proc)
