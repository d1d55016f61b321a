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


def record_status_times(seconds: float, seed: int, lockstep: bool, domain_id: int,
                        startup_timeout_s: float = 60.0) -> list[tuple[float, int]]:
    """[(wall arrival s, stamp ns)] of fold statuses over ``seconds`` after the first one."""
    env = {**os.environ, "ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST"}
    cmd = [sys.executable, "-m", "topofold.cli", "launch", "control_truth", "--domain-id",
           str(domain_id), "-p", f"sim.seed:={seed}", "-p",
           f"sim.lockstep:={'true' if lockstep else 'false'}"]
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=True)
    samples: list[tuple[float, int]] = []
    rclpy.init(domain_id=domain_id)
    try:
        node = rclpy.create_node("bench_control", start_parameter_services=False)
        qos = QoSProfile(depth=50, reliability=ReliabilityPolicy.RELIABLE)
        node.create_subscription(
            String, "/topofold/fold_status",
            lambda m: samples.append((time.monotonic(), decode(m.data).stamp_ns)), qos)
        t0 = time.monotonic()
        while not samples and time.monotonic() - t0 < startup_timeout_s:
            rclpy.spin_once(node, timeout_sec=0.1)
        if not samples:
            raise RuntimeError(f"no /topofold/fold_status within {startup_timeout_s} s: did "
                               "the control_truth profile start? (try it with topofold launch)")
        start = samples[0][0]
        while time.monotonic() - start < seconds:
            rclpy.spin_once(node, timeout_sec=0.05)
        node.destroy_node()
    finally:
        rclpy.try_shutdown()
        stop_process_group(proc)
    return samples
