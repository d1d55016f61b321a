"""``topofold bench control --ros``: the controller's period through the ROS graph.

Launches the ``control_truth`` profile (sim + controller, in its own ROS domain) and records,
in this process, when each ``/topofold/fold_status`` arrives (wall) and what it is stamped
(sim time): the controller's period and its jitter on both clocks.
"""

from __future__ import annotations

import os
import subprocess
import sys
import time

import rclpy
from rclpy.qos import QoSProfile, ReliabilityPolicy
from std_msgs.msg import String

from msgs_json import decode
from topofold.ros.common import stop_process_group


def _record_statuses(cmd: list[str], env: dict[str, str], domain_id: int, seconds: float,
                     startup_timeout_s: float, not_started: str,
                     setup=lambda node: None) -> list[tuple[float, int]]:
    """Start ``cmd``, call ``setup(node)`` on this process's node (publishers that feed it),
    and record [(wall arrival s, stamp ns)] of the fold statuses over ``seconds`` after the
    first one; ``not_started`` ends the error when none comes."""
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=True)
    samples: list[tuple[float, int]] = []
    rclpy.init(domain_id=domain_id)
    try:
        node = rclpy.create_node("bench_control", start_parameter_services=False)
        setup(node)
        qos = QoSProfile(depth=50, reliability=ReliabilityPolicy.RELIABLE)
        node.create_subscription(
            String, "/topofold/fold_status",
            lambda m: samples.append((time.monotonic(), decode(m.data).stamp_ns)), qos)
        t0 = time.monotonic()
        while not samples and time.monotonic() - t0 < startup_timeout_s:
            rclpy.spin_once(node, timeout_sec=0.05)
        if not samples:
            raise RuntimeError(f"no /topofold/fold_status within {startup_timeout_s} s: "
                               f"{not_started}")
        start = samples[0][0]
        while time.monotonic() - start < seconds:
            rclpy.spin_once(node, timeout_sec=0.05)
        node.destroy_node()
    finally:
        rclpy.try_shutdown()
        stop_process_group(proc)
    return samples


def record_status_times(seconds: float, seed: int, lockstep: bool, domain_id: int,
                        startup_timeout_s: float = 60.0) -> list[tuple[float, int]]:
    """[(wall arrival s, stamp ns)] of fold statuses over ``seconds`` after the first one."""
    env = {**os.environ, "ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST"}
    cmd = [sys.executable, "-m", "topofold.cli", "launch", "control_truth", "--domain-id",
           str(domain_id), "-p", f"sim.seed:={seed}", "-p",
           f"sim.lockstep:={'true' if lockstep else 'false'}"]
    return _record_statuses(cmd, env, domain_id, seconds, startup_timeout_s,
                            "did the control_truth profile start? (try it with topofold "
                            "launch)")


def record_servo_ticks(seconds: float, seed: int, domain_id: int,
                       startup_timeout_s: float = 60.0) -> list[tuple[float, int]]:
    """The controller node alone as a free-running servo on wall time (``tick_timer``,
    ``use_sim_time`` false), fed from this process at the camera's 30 Hz with the sim's first
    ground-truth graph of ``seed`` (restamped now) and the arm's joint states: [(wall arrival
    s, stamp ns)] of its fold statuses over ``seconds``. The stamps are the controller's own
    clock at each tick, so their spacing is its timer's period."""
    from dataclasses import replace

    from sensor_msgs.msg import JointState

    from msgs_json import encode
    from topofold_control.node import FINGER_NAMES
    from topofold_sim import panda
    from topofold_sim.session import SimSession

    session = SimSession()
    try:
        session.reset(seed)
        obs = session.observe(render=False)
    finally:
        session.close()
    env = {**os.environ, "ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST",
           "ROS_DOMAIN_ID": str(domain_id)}
    cmd = [sys.executable, "-m", "topofold_control.node", "--ros-args", "-p",
           "use_sim_time:=false", "-p", "tick_timer:=true", "-p",
           "graph_topic:=/sim/garment_truth"]

    def feed_from(node) -> None:
        graph_pub = node.create_publisher(String, "/sim/garment_truth", QoSProfile(
            depth=2, reliability=ReliabilityPolicy.RELIABLE))
        joint_pub = node.create_publisher(JointState, "/joint_states", 10)
        seq = [0]

        def feed() -> None:
            now = node.get_clock().now()
            seq[0] += 1
            graph_pub.publish(String(data=encode(replace(obs.truth, stamp_ns=now.nanoseconds,
                                                         seq=seq[0]))))
            msg = JointState(name=list(panda.JOINT_NAMES) + list(FINGER_NAMES),
                             position=[float(q) for q in obs.q_rad]
                             + [panda.FINGER_OPEN_M] * len(FINGER_NAMES),
                             velocity=[0.0] * (panda.NUM_JOINTS + len(FINGER_NAMES)))
            msg.header.stamp = now.to_msg()
            joint_pub.publish(msg)

        node.create_timer(1.0 / 30.0, feed)

    return _record_statuses(cmd, env, domain_id, seconds, startup_timeout_s,
                            f"the controller node did not come up (run: {' '.join(cmd)})",
                            setup=feed_from)
