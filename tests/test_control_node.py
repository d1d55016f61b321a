"""The controller node over DDS with the sim in lockstep: it holds its first tick until the
awaited subscriber (as a run's bag recorder) has subscribed, answers every frame, reaches the
lift of its first fold from the ground-truth graph, every command it sends keeps the Panda's
limits, malformed graphs and Jacobians are dropped and counted, and Ctrl-C brakes the arm to
rest within its limits."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from tests.helpers.ros_wait import spin_until

pytestmark = pytest.mark.ros


def test_controller_folds_from_truth_in_lockstep(ros_env) -> None:
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.node import Node
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Bool, Float64MultiArray, String
    from visualization_msgs.msg import MarkerArray

    from msgs_json import decode
    from topofold_sim import panda

    launch = subprocess.Popen(
        [sys.executable, "-m", "topofold.cli", "launch", "control_truth", "-p", "sim.seed:=1",
         "-p", "sim.arrange:=false", "-p", "sim.lockstep_timeout_s:=60.0",
         "-p", "sim.publish_depth:=false",
         "-p", "controller.wait_for_subscriber:=control_node_test",
         "-p", "controller.subscriber_wait_s:=120.0"], env=ros_env, start_new_session=True)
    rclpy.init()
    node = Node("control_node_test")
    reliable = QoSProfile(depth=50, reliability=ReliabilityPolicy.RELIABLE)
    stages: list[str] = []
    status_stamps: list[int] = []
    commands: list[np.ndarray] = []
    joints: list[tuple[int, np.ndarray]] = []
    diags: list[dict[str, str]] = []

    def on_status(m: String) -> None:
        status = decode(m.data)
        stages.append(status.stage)
        status_stamps.append(status.stamp_ns)

    node.create_subscription(String, "/topofold/fold_status", on_status, reliable)
    node.create_subscription(Float64MultiArray, "/velocity_controller/commands",
                             lambda m: commands.append(np.array(m.data)), 50)
    node.create_subscription(
        JointState, "/joint_states",
        lambda m: joints.append((m.header.stamp.sec * 10**9 + m.header.stamp.nanosec,
                                 np.array(m.position[:7]))), 50)
    node.create_subscription(
        DiagnosticArray, "/diagnostics",
        lambda m: [diags.append({kv.key: kv.value for kv in s.values})
                   for s in m.status if s.name == "controller"], 10)
    bad_graph = node.create_publisher(String, "/sim/garment_truth", reliable)
    bad_jac = node.create_publisher(String, "/topofold/jacobian", reliable)
    try:
        # The sim's first frame is out and waits (republished with its stamp), the controller
        # is up, and it does not tick: this node has not subscribed to all its topics yet.
        assert spin_until(node, lambda: node.count_publishers("/topofold/fold_status") > 0
                          and len(joints) >= 2, 120), "no sim frame or no controller"
        seen = len(joints)
        assert spin_until(node, lambda: len(joints) >= seen + 2, 30), "the sim stopped"
        assert len({s for s, _ in joints}) == 1 and not commands
        first_frame_ns = joints[0][0]
        # the rest of the controller's outputs: it still waits, for this node to subscribe to
        # its inputs too (a recorder of the graph and the Jacobian)
        node.create_subscription(String, "/topofold/action", lambda m: None, reliable)
        node.create_subscription(MarkerArray, "/topofold/markers", lambda m: None, 2)
        node.create_subscription(Bool, "/gripper/command", lambda m: None, 10)
        seen = len(joints)
        assert spin_until(node, lambda: len(joints) >= seen + 2, 30), "the sim stopped"
        assert len({s for s, _ in joints}) == 1 and not commands
        # its inputs: that releases its first tick
        inputs = [node.create_subscription(String, t, lambda m: None, reliable)
                  for t in ("/sim/garment_truth", "/topofold/jacobian")]
        assert spin_until(node, lambda: "approach" in stages, 120), \
            f"the controller did not start a fold: stages {sorted(set(stages))}"
        assert status_stamps[0] == first_frame_ns  # the first tick answered the first frame
        for sub in inputs:  # not needed past the first tick
            node.destroy_subscription(sub)
        for k in range(10):  # malformed inputs while it works (paced: the queues are short)
            bad_graph.publish(String(data='{"schema": "topofold/TopoGraph", "version": 1}'))
            bad_jac.publish(String(data="not json" if k % 2 else '{"nodes": []}'))
            rclpy.spin_once(node, timeout_sec=0.05)
        assert spin_until(node, lambda: "lift" in stages, 120), \
            f"no lift: stages {sorted(set(stages))}"
        # Counted as dropped (the subscriptions keep the last two, so a busy controller may
        # never see some of a burst: at least a few of each must have arrived and been dropped).
        assert spin_until(node, lambda: diags and int(diags[-1]["dropped_graphs"]) >= 3
                           and int(diags[-1]["dropped_jacobians"]) >= 3, 15), diags[-1:]
        # Lockstep: one command per frame; every command inside the limits.
        assert len(commands) > 30
        for qd in commands:
            assert qd.shape == (7,) and np.all(np.isfinite(qd))
            assert np.all(np.abs(qd) <= panda.QD_MAX_RAD_S)
        stamps = [s for s, _ in joints]  # a waiting frame may go out again (republish_s)
        assert np.all(np.diff(stamps) >= 0) and len(set(stamps)) > 30
        for _, q in joints:
            assert np.all(q >= panda.Q_MIN_RAD - 1e-9) and np.all(q <= panda.Q_MAX_RAD + 1e-9)
        assert launch.poll() is None, "a node died"
        # Ctrl-C in the lift, the arm moving: the controller brakes it to rest within the
        # acceleration limits before it exits (a velocity controller holds its last command).
        import os
        import signal

        moving = len(commands)
        assert np.abs(commands[-1]).max() > 1e-3, "the arm was not moving"
        os.killpg(launch.pid, signal.SIGINT)
        assert spin_until(node, lambda: len(commands) > moving
                          and np.abs(commands[-1]).max() == 0.0, 20), \
            "no command to rest after Ctrl-C"
        steps = np.abs(np.diff(np.array(commands[moving - 1:]), axis=0))
        assert np.all(steps <= panda.QDD_MAX_RAD_S2 / 30 + 1e-9), steps.max(axis=0)
        assert launch.wait(timeout=30) is not None
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
        from topofold.ros.common import stop_process_group

        if launch.poll() is None:
            stop_process_group(launch, timeout_s=20)


def test_the_servo_timer_ticks_at_30_hz_of_wall_time_with_the_latest_inputs(ros_env) -> None:
    """tick_timer: the node ticks on its own clock (wall time here), fed at 30 Hz, without
    waiting for the frame of the instant (record_servo_ticks, what bench control times)."""
    import os
    import time

    from topofold.ros.bench_control import record_servo_ticks

    samples = record_servo_ticks(2.0, 1, int(os.environ["ROS_DOMAIN_ID"]))
    stamps = np.array([s[1] for s in samples], dtype=np.int64)
    periods = np.diff(stamps) * 1e-9
    assert len(periods) >= 30 and np.all(periods > 0)  # ticks in order, none twice
    assert abs(float(np.median(periods)) - 1 / 30) < 0.1 / 30  # the timer's period
    assert abs(stamps[-1] * 1e-9 - time.time()) < 60  # stamped in wall time
