"""The cell's dry run, measured: `topofold launch cell --with mock_arm` on footage of one sim
frame (seed SEED's fling, looped by the camera bridge), watched for SECONDS of wall time.

    PYTHONPATH=. .venv/bin/python docs/results/scripts/cell_dry_run.py --seconds 90 \
        [--pause-at lift | --kill-controller-at lift [--no-guard]] [--domain 77]

Prints: the stages the controller went through (ticks in each), the corrected graph's age
when it reached this watcher (stamp against the wall clock: p50 / p99 / max, and the longest
gap between two), and the dynamics node's counters from /diagnostics (frames, held_tracks:
tracks that came before their graph, held_tracks_taken: those whose graph then came,
dropped_inputs). With --pause-at STAGE it pauses the
controller (`topofold control pause`) when it first enters STAGE, for 3 s, and prints how
fast the mock arm came to rest and that it moved on after resume. It also prints the gaps
between the controller's joint velocity commands (its servo's 30 Hz as the arm's side sees
it), the controller's longest tick and plan, and the command guard's counters (timeouts: the
commands stopped while the arm moved; clipped, rejected).

With --kill-controller-at STAGE the mock arm runs outside the launch, as a real arm's driver
does, holding its last command as a JointGroupVelocityController does, and the controller is
SIGKILLed once it is in STAGE with the arm moving (--signal STOP: frozen, a hung controller
that the launcher cannot see die): it prints how fast the arm was moving, how long it took to
come to rest and how far its joints went after the signal. --no-guard sends the
controller's commands straight to the arm (the command guard then hears nothing): the
baseline, an arm left at its last command.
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
    ap.add_argument("--kill-controller-at", default="",
                    help="a stage to SIGKILL the controller in, with the arm moving")
    ap.add_argument("--signal", choices=("KILL", "STOP"), default="KILL",
                    help="with --kill-controller-at: SIGKILL, or SIGSTOP (a hang)")
    ap.add_argument("--no-guard", action="store_true",
                    help="the controller commands the arm directly (no command guard)")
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
    from std_msgs.msg import Float64MultiArray, String

    from msgs_json import decode
    from topofold.ros.common import stop_process_group

    tmp = Path(tempfile.mkdtemp(prefix="cell_dry_run_"))
    calib = footage(tmp, args.seed)
    kill = args.kill_controller_at
    arm = subprocess.Popen([sys.executable, "-m", "topofold_control.nodes.mock_arm",
                            "--ros-args", "-p", "command_timeout_s:=0.0"], env=env,
                           start_new_session=True) if kill else None
    launch = subprocess.Popen(
        [sys.executable, "-m", "topofold.cli", "launch", "cell",
         *([] if kill else ["--with", "mock_arm"]),
         "-p", f"camera_bridge.source:={tmp / 'footage'}", "-p", f"*.calibration:={calib}",
         "-p", "camera_bridge.loop:=true",
         *(["-p", "controller.command_topic:=/velocity_controller/commands"]
           if args.no_guard else [])], env=env, start_new_session=True,
        stdout=args.log.open("w") if args.log else subprocess.DEVNULL, stderr=subprocess.STDOUT)
    rclpy.init()
    node = Node("cell_dry_run")
    reliable = QoSProfile(depth=20, reliability=ReliabilityPolicy.RELIABLE)
    ticks: dict[str, int] = {}
    order: list[str] = []
    ages: list[float] = []
    arrivals: list[float] = []
    dyn: dict[str, str] = {}
    guard: dict[str, str] = {}
    ctl: dict[str, str] = {}
    command_at: list[float] = []
    joints: list[tuple[float, np.ndarray]] = []
    speeds: list[float] = []  # the joint states' largest |velocity|, rad/s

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
    def on_diagnostics(m: DiagnosticArray) -> None:
        for s in m.status:
            into = {"dynamics": dyn, "command_guard": guard, "controller": ctl}.get(s.name)
            if into is not None:
                into.update({kv.key: kv.value for kv in s.values})

    def on_joints(m: JointState) -> None:
        joints.append((time.monotonic(), np.array(m.position[:7])))
        speeds.append(float(np.abs(m.velocity[:7]).max()) if len(m.velocity) >= 7 else 0.0)

    node.create_subscription(DiagnosticArray, "/diagnostics", on_diagnostics, 10)
    node.create_subscription(  # the controller's own commands, before the guard
        Float64MultiArray, "/velocity_controller/commands" if args.no_guard
        else "/topofold/velocity_commands", lambda m: command_at.append(time.monotonic()),
        reliable)
    node.create_subscription(JointState, "/joint_states", on_joints, 50)
    paused_report = kill_report = ""
    end = time.monotonic() + args.seconds
    try:
        while time.monotonic() < end and launch.poll() is None:
            rclpy.spin_once(node, timeout_sec=0.05)
            if kill and order and order[-1] == kill and speeds and speeds[-1] > 0.05:
                kill_report = kill_controller(launch.pid, node, joints, speeds, args.signal)
                break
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
        for proc in (launch, arm):
            if proc is not None and proc.poll() is None:
                stop_process_group(proc)
    print(f"cell dry run, seed {args.seed}'s fling as footage, {args.seconds:.0f} s"
          + (", no command guard" if args.no_guard else ""))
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
    if len(command_at) > 1:
        gaps = np.diff(command_at)
        print(f"controller's commands {len(command_at)}: gap p50 {np.median(gaps) * 1e3:.0f} "
              f"ms, p99 {np.percentile(gaps, 99) * 1e3:.0f} ms, max {gaps.max() * 1e3:.0f} ms; "
              f"over 0.1 s {int((gaps > 0.1).sum())}, over 0.25 s {int((gaps > 0.25).sum())}")
    print("controller: " + ", ".join(f"{k} {ctl.get(k, '?')}" for k in
                                     ("tick_ms_p99", "tick_ms_max", "command_ms_p50",
                                      "command_ms_p99", "plan_ms_max")))
    print("command guard: " + ", ".join(f"{k} {guard.get(k, '?')}" for k in
                                        ("forwarded", "clipped", "rejected", "timeouts",
                                         "brake_steps", "longest_gap_s")))
    for report in (paused_report, kill_report):
        if report:
            print(report)
    return 0


def kill_controller(launcher: int, node, joints: list, speeds: list, sig: str) -> str:
    """SIGKILL (SIGSTOP) the launcher's controller; watch the arm for 3 s; what it did."""
    import signal

    import rclpy

    pid = next(int(p.name) for p in Path("/proc").iterdir() if p.name.isdigit()
               and _ppid(p) == launcher and b"topofold_control.node" in _cmdline(p).split(b"\0"))
    speed, n0 = speeds[-1], len(joints)
    os.kill(pid, signal.Signals[f"SIG{sig}"])
    killed = time.monotonic()
    while time.monotonic() < killed + 3.0:
        rclpy.spin_once(node, timeout_sec=0.02)
    after = joints[n0:]
    moving = [t for (t, _), v in zip(after, speeds[n0:], strict=True) if v > 0]
    rest_s = (moving[-1] - killed) if moving else 0.0
    travel = np.abs(after[-1][1] - joints[n0 - 1][1]).max() if after else float("nan")
    still = speeds[-1] > 0
    if sig == "STOP":
        os.kill(pid, signal.SIGKILL)  # a frozen process would hold the launch up
    return (f"controller SIG{sig} with the arm at {speed:.2f} rad/s (its fastest joint): "
            + (f"still moving at {speeds[-1]:.2f} rad/s 3 s later" if still else
               f"at rest {rest_s:.2f} s after the signal")
            + f"; the joints went {travel:.3f} rad (the most of one) after the signal")


def _ppid(proc: Path) -> int:
    try:
        return int((proc / "stat").read_text().rsplit(")", 1)[1].split()[1])
    except (OSError, IndexError, ValueError):
        return -1


def _cmdline(proc: Path) -> bytes:
    try:
        return (proc / "cmdline").read_bytes()
    except OSError:
        return b""


if __name__ == "__main__":
    sys.exit(main())
