"""The command guard node over DDS, in front of the mock Panda holding its last command as a
JointGroupVelocityController does: a controller that stops sending (killed, crashed, hung)
leaves the arm braked to rest, not moving; a Ctrl-C of the guard brakes it too."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from tests.helpers.ros_wait import spin_until

pytestmark = pytest.mark.ros

# from home, away from the limits; joint 2 takes 1.0 / 7.5 = 0.13 s to stop at its limit
TARGET = np.array([0.5, 1.0, 0.5, 0.5, -0.5, 0.5, 0.5])
BRAKE_S = 1.0 / 7.5


def test_the_guard_brakes_an_arm_whose_controller_went_silent(ros_env) -> None:
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.node import Node
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Float64MultiArray

    from topofold.ros.common import stop_process_group

    def start(module: str, *params: str) -> subprocess.Popen:
        ros_args = [a for p in params for a in ("-p", p)]
        return subprocess.Popen([sys.executable, "-m", module,
                                 *(["--ros-args", *ros_args] if ros_args else [])],
                                env=ros_env, start_new_session=True,
                                stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)

    arm = start("topofold_control.nodes.mock_arm", "command_timeout_s:=0.0", "rate_hz:=100.0")
    guard = start("topofold_control.nodes.command_guard")
    rclpy.init()
    node = Node("guard_test")
    reliable = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
    pub = node.create_publisher(Float64MultiArray, "/topofold/velocity_commands", reliable)
    joints: list[tuple[float, np.ndarray, np.ndarray]] = []
    sent: list[tuple[float, np.ndarray]] = []
    diag: dict = {}

    def on_diag(m: DiagnosticArray) -> None:
        for s in m.status:
            if s.name == "command_guard":
                diag.update({kv.key: kv.value for kv in s.values})

    node.create_subscription(JointState, "/joint_states", lambda m: joints.append(
        (time.monotonic(), np.array(m.position[:7]), np.array(m.velocity[:7]))), 10)
    node.create_subscription(Float64MultiArray, "/velocity_controller/commands",
                             lambda m: sent.append((time.monotonic(), np.array(m.data))),
                             reliable)
    node.create_subscription(DiagnosticArray, "/diagnostics", on_diag, 10)

    def drive(seconds: float) -> float:
        """The controller: TARGET at 30 Hz for ``seconds``; when it last sent."""
        end, due = time.monotonic() + seconds, 0.0
        last = 0.0
        while time.monotonic() < end:
            now = time.monotonic()
            if now >= due:
                pub.publish(Float64MultiArray(data=[float(x) for x in TARGET]))
                last, due = now, now + 1 / 30
            rclpy.spin_once(node, timeout_sec=0.002)
        return last

    def settle(seconds: float) -> None:
        end = time.monotonic() + seconds
        spin_until(node, lambda: time.monotonic() > end, seconds + 1)

    try:
        assert spin_until(node, lambda: pub.get_subscription_count() >= 1 and joints
                          and node.count_subscribers("/velocity_controller/commands") >= 2,
                          30), "the guard or the mock arm did not come up"
        drive(1.5)
        assert sent and np.allclose(sent[-1][1], TARGET)  # forwarded as it was
        assert np.allclose(joints[-1][2], TARGET)  # the arm moves at it
        settle(1.0)  # the controller went silent
        full = max(i for i, (_, v) in enumerate(sent) if np.allclose(v, TARGET))
        after = sent[full + 1:]  # what the guard sent after the last command it forwarded
        assert after, "the guard sent nothing when the commands stopped"
        assert not np.any(after[-1][1]), "the guard's last command is not zero"
        vels = np.array([TARGET] + [v for _, v in after])
        # one straight ramp down (each step within the accelerations: the core's test, on
        # exact times), as long as the slowest joint needs to stop at its limit
        scale = (vels / TARGET)[:, 1]
        assert np.allclose(vels / TARGET, scale[:, None]) and np.all(np.diff(scale) < 0)
        # (step counts and times as received here move with the machine's load: only bounds
        # that a stuck guard would break)
        assert len(after) >= 3, after
        ramp_s = after[-1][0] - after[0][0]
        assert ramp_s < BRAKE_S + 1.0, ramp_s
        first_brake = after[0][0] - sent[full][0]
        assert first_brake < 1.5, f"braking began {first_brake:.2f} s after the last command"
        rest = joints[-1][1].copy()
        settle(0.5)
        assert np.abs(joints[-1][1] - rest).max() < 1e-9, "the arm moved on without commands"
        assert not np.any(joints[-1][2])
        assert spin_until(node, lambda: diag.get("timeouts") == "1", 5), diag

        # Commands again, then a Ctrl-C of the guard while the arm moves: it brakes, exits 0.
        drive(1.0)
        assert np.allclose(sent[-1][1], TARGET)
        n_before = len(sent)
        os.killpg(guard.pid, signal.SIGINT)
        assert guard.wait(timeout=20) == 0, guard.stdout.read()
        settle(0.5)
        tail = np.array([v for _, v in sent[n_before:]])
        assert len(tail) > 2 and not np.any(tail[-1]), tail
        assert "braked to rest" in guard.stdout.read()
        rest = joints[-1][1].copy()
        settle(0.3)
        assert np.abs(joints[-1][1] - rest).max() < 1e-9
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
        for proc in (guard, arm):
            if proc.poll() is None:
                stop_process_group(proc)


CRASHING_NODE = '''
import sys
from rclpy.node import Node
from topofold.ros.common import run_node

class Crashing(Node):
    def __init__(self):
        super().__init__("crashing")
        self.ticks = 0
        self.create_timer(0.01, self.tick)

    def tick(self):
        self.ticks += 1
        if self.ticks == 3:
            raise RuntimeError("a bug in the tick")

def stop(node):
    print(f"stopped after {node.ticks} ticks", flush=True)

run_node(Crashing, sys.argv[1:], on_interrupt=stop)
'''


def test_a_node_whose_callback_crashes_stops_as_on_ctrl_c_first(ros_env) -> None:
    """run_node's on_interrupt (the controller's and the guard's braking) runs when a
    callback raises, then the traceback exits the process with 1."""
    done = subprocess.run([sys.executable, "-c", CRASHING_NODE], env=ros_env,
                          capture_output=True, text=True, timeout=60)
    assert done.returncode == 1, done
    assert "stopped after 3 ticks" in done.stdout, done
    assert "RuntimeError: a bug in the tick" in done.stderr, done
