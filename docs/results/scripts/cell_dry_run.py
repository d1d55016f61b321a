"""The cell's dry run, measured: `topofold launch cell --with mock_arm` on footage of one sim
frame (seed SEED's fling, looped by the camera bridge), watched for SECONDS of wall time.

    PYTHONPATH=. .venv/bin/python docs/results/scripts/cell_dry_run.py --seconds 90 \
        [--pause-at lift] [--domain 77]

Prints: the stages the controller went through (ticks in each), the corrected graph's age
when it reached this watcher (stamp against the wall clock: p50 / p99 / max, and the longest
gap between two), and the dynamics node's counters from /diagnostics (frames, held_tracks:
tracks that came before their graph, held_tracks_taken: those whose graph then came,
dropped_inputs). With --pause-at STAGE it pauses the
controller (`topofold control pause`) when it first enters STAGE, for 3 s, and prints how
fast the mock arm came to rest and that it moved on after resume.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np


def footage(folder: Path, seed: int) -> Path:
    from topofold_perception.bridge import calibration_yaml
    from topofold_perception.types import CameraModel
    from topofold_sim.camera import CameraConfig
    from topofold_sim.session import SimSession

    session = SimSession()
    session.reset(seed)
    obs = session.observe()
    session.close()
    (folder / "footage").mkdir(parents=True)
    cv2.imwrite(str(folder / "footage" / "000.png"), cv2.cvtColor(obs.frame.rgb,
                                                                   cv2.COLOR_RGB2BGR))
    calib = folder / "camera.yaml"
    calib.write_text(calibration_yaml(CameraModel.from_sim(CameraConfig())))
    return calib


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=90.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--domain", type=int, default=77)
    ap.add_argument("--pause-at", default="", help="a stage to pause the controller in, 3 s")
    ap.add_argument("--log", type=Path, default=None, help="the launcher's output, to this file")
    args = ap.parse_args()
    env = {**os.environ, "ROS_DOMAIN_ID": str(args.domain),
           "ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST"}
    os.environ.update(env)
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.node import Node
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import JointState
    from std_msgs.msg import String

    from msgs_json import decode
    from topofold.ros.common import stop_process_group

    tmp = Path(tempfile.mkdtemp(prefix="cell_dry_run_"))
    calib = footage(tmp, args.seed)
    launch = subprocess.Popen(
        [sys.executable, "-m", "topofold.cli", "launch", "cell", "--with", "mock_arm",
         "-p", f"camera_bridge.source:={tmp / 'footage'}", "-p", f"*.calibration:={calib}",
         "-p", "camera_bridge.loop:=true"], env=env, start_new_session=True,
        stdout=args.log.open("w") if args.log else subprocess.DEVNULL, stderr=subprocess.STDOUT)
    rclpy.init()
    node = Node("cell_dry_run")
    reliable = QoSProfile(depth=20, reliability=ReliabilityPolicy.RELIABLE)
    ticks: dict[str, int] = {}
    order: list[str] = []
    ages: list[float] = []
    arrivals: list[float] = []
    dyn: dict[str, str] = {}
    joints: list[tuple[float, np.ndarray]] = []

    def on_status(m: String) -> None:
        s = decode(m.data)
        ticks[s.stage] = ticks.get(s.stage, 0) + 1
        if not order or order[-1] != s.stage:
            order.append(s.stage)

    def on_graph(m: String) -> None:
        g = decode(m.data)
        now = time.time()
        ages.append(now - g.stamp_ns * 1e-9)
        arrivals.append(now)

    node.create_subscription(String, "/topofold/fold_status", on_status, reliable)
    node.create_subscription(String, "/topofold/graph", on_graph, reliable)
    node.create_subscription(
        DiagnosticArray, "/diagnostics",
        lambda m: [dyn.update({kv.key: kv.value for kv in s.values})
                   for s in m.status if s.name == "dynamics"], 10)
    node.create_subscription(JointState, "/joint_states",
                             lambda m: joints.append((time.monotonic(),
                                                      np.array(m.position[:7]))), 50)
    paused_report = ""
    end = time.monotonic() + args.seconds
    try:
        while time.monotonic() < end and launch.poll() is None:
            rclpy.spin_once(node, timeout_sec=0.05)
            if args.pause_at and not paused_report and order and order[-1] == args.pause_at:
                t0 = time.monotonic()
                subprocess.run([sys.executable, "-m", "topofold.cli", "control", "pause"],
                               env=env, capture_output=True, timeout=60)
                t_called = time.monotonic()
                while time.monotonic() < t_called + 3.0:
                    rclpy.spin_once(node, timeout_sec=0.05)
                still = [t for (t, q), (_, q2) in zip(joints, joints[1:], strict=False)
                         if t > t_called and np.abs(q2 - q).max() < 1e-9]
                rest_s = (still[0] - t_called) if still else float("nan")
                at_rest = joints[-1][1]
                subprocess.run([sys.executable, "-m", "topofold.cli", "control", "resume"],
                               env=env, capture_output=True, timeout=60)
                t_resumed = time.monotonic()
                moved = None
                while time.monotonic() < t_resumed + 10 and moved is None:
                    rclpy.spin_once(node, timeout_sec=0.05)
                    if np.abs(joints[-1][1] - at_rest).max() > 1e-3:
                        moved = time.monotonic() - t_resumed
                paused_report = (f"paused in {args.pause_at}: the pause call took "
                                 f"{t_called - t0:.2f} s (a CLI process: import + discovery); "
                                 f"the arm at rest {rest_s:.2f} s after it returned; moving "
                                 f"again {moved if moved is None else round(moved, 2)} s "
                                 f"after resume returned")
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
        if launch.poll() is None:
            stop_process_group(launch)
    print(f"cell dry run, seed {args.seed}'s fling as footage, {args.seconds:.0f} s")
    print("stages in order: " + " -> ".join(order))
    print("ticks per stage: " + ", ".join(f"{k} {v}" for k, v in ticks.items()))
    if ages:
        a = np.array(ages) * 1e3
        gaps = np.diff(arrivals) if len(arrivals) > 1 else np.zeros(1)
        print(f"corrected graphs {len(a)}: age p50 {np.percentile(a, 50):.0f} ms, p99 "
              f"{np.percentile(a, 99):.0f} ms, max {a.max():.0f} ms; longest gap "
              f"{gaps.max():.2f} s")
    print("dynamics node: " + ", ".join(f"{k} {dyn.get(k, '?')}" for k in
                                        ("frames", "held_tracks", "held_tracks_taken",
                                         "dropped_inputs",
                                         "dropped_outputs")))
    if paused_report:
        print(paused_report)
    return 0


if __name__ == "__main__":
    sys.exit(main())
