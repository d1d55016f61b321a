"""The sim node over DDS: lockstep answers commands, image stamps follow /clock, and a burst of
malformed commands is rejected without reaching the physics."""

from __future__ import annotations

import subprocess
import sys

import pytest

from tests.helpers.ros_wait import spin_until

pytestmark = pytest.mark.ros

PERIOD_NS = 33_333_333  # 1/30 s, rounded as the sim rounds


def test_sim_node_lockstep(ros_env) -> None:
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.node import Node
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from rosgraph_msgs.msg import Clock
    from sensor_msgs.msg import Image
    from std_msgs.msg import Float64MultiArray, String

    proc = subprocess.Popen(
        [sys.executable, "-m", "topofold_sim.node", "--ros-args", "-p", "seed:=2",
         "-p", "arrange:=false", "-p", "lockstep_timeout_s:=20.0", "-p", "publish_depth:=false"],
        env=ros_env)
    rclpy.init()
    node = Node("sim_node_test")
    clocks: list[int] = []
    images: list[int] = []
    truths: list[str] = []
    diags: list[dict[str, str]] = []
    reliable = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
    node.create_subscription(Clock, "/clock",
                             lambda m: clocks.append(m.clock.sec * 10**9 + m.clock.nanosec), 10)
    node.create_subscription(
        Image, "/camera/color/image_raw",
        lambda m: images.append(m.header.stamp.sec * 10**9 + m.header.stamp.nanosec), reliable)
    node.create_subscription(String, "/sim/garment_truth", lambda m: truths.append(m.data),
                             reliable)
    node.create_subscription(
        DiagnosticArray, "/diagnostics",
        lambda m: diags.append({kv.key: kv.value for kv in m.status[0].values}), 10)
    cmd = node.create_publisher(Float64MultiArray, "/velocity_controller/commands", 10)
    try:
        # The frame after the reset goes out, and again every republish_s while the sim waits;
        # a subscriber matched after it sees a repeat: ticks count from there.
        assert spin_until(node, lambda: cmd.get_subscription_count() > 0 and images, 120), \
            "the sim node did not come up"
        n_diag = len(diags)
        assert spin_until(node, lambda: len(diags) > n_diag, 10), "no diagnostics"
        start_image, start_ticks, n_images = images[-1], int(diags[-1]["ticks"]), len(images)
        # A burst of malformed commands: none may advance the sim. Bursts of five, each once
        # the sim has counted the last, so the sim's queue (depth 10) never overflows while
        # its node is busy (unpaced, 26 of 30 arrived on some runs: lost in the queue, not
        # accepted; the frame check below would catch an accepted one).
        for k in range(30):
            bad = [float("nan")] * 7 if k % 2 else [0.1] * (k % 7)
            cmd.publish(Float64MultiArray(data=bad))
            if k % 5 == 4:
                spin_until(node, lambda sent=k + 1: bool(diags) and int(
                    diags[-1]["rejected_commands"]) >= sent, 5)
        assert spin_until(node, lambda: diags and int(diags[-1]["rejected_commands"]) >= 30,
                           10), diags[-1:] if diags else "no diagnostics"
        # the waiting frame may go out again (republish_s), never a new one
        assert set(images[n_images - 1:]) == {start_image}
        assert int(diags[-1]["ticks"]) == start_ticks
        # Five valid commands: five ticks of exactly one control period each.
        for k in range(1, 6):
            last = images[-1]
            cmd.publish(Float64MultiArray(data=[0.0] * 7))
            assert spin_until(node, lambda last=last: images[-1] > last, 30), \
                f"no frame for tick {k}"
            assert images[-1] - start_image == pytest.approx(k * PERIOD_NS, abs=2)
            assert images[-1] in clocks  # the image is stamped with the sim clock
        assert proc.poll() is None, "the sim node died"
        assert '"schema":"topofold/GarmentTruth"' in truths[-1]
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
        proc.terminate()
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()


def test_sim_node_reports_a_cloth_that_exploded(ros_env, monkeypatch) -> None:
    """In process: once the session's sanity check fails, the node's /diagnostics status turns
    ERROR with the sim time of the blow-up and a message saying what to do, and the cloth is
    frozen (the arm and the clock go on)."""
    import numpy as np
    import rclpy
    from diagnostic_msgs.msg import DiagnosticStatus
    from std_msgs.msg import Float64MultiArray

    import topofold_sim.session as session_module
    from topofold_sim.node import SimNode
    from topofold_sim.session import EXPLODED_KEY

    monkeypatch.setattr(session_module, "cloth_is_sane", lambda positions, mesh=None: False)
    rclpy.init()
    node = SimNode()
    sent = []
    monkeypatch.setattr(node._diag_pub, "publish", sent.append)
    try:
        node._publish_diagnostics()
        assert sent[-1].status[0].level == DiagnosticStatus.OK
        start = node.session.sim_time_s
        for _ in range(3):  # lockstep: each command steps one period
            node._on_command(Float64MultiArray(data=[0.0] * 7))
        status = sent[-1].status[0]
        assert status.level == DiagnosticStatus.ERROR and "exploded" in status.message
        values = {kv.key: kv.value for kv in status.values}
        assert float(values[EXPLODED_KEY]) == pytest.approx(start + 0.1, abs=1e-3)
        frozen = node.session.bench.cloth_positions()
        node._on_command(Float64MultiArray(data=[0.0] * 7))
        assert np.array_equal(node.session.bench.cloth_positions(), frozen)
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
