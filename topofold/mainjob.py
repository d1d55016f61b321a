"""``topofold fold``: the main job (``./run fold``).

Launches the ``sim_fold`` node graph (sim in lockstep, extractor, tracker, dynamics,
controller; ``--mode truth`` swaps extraction + tracking for the sim's ground truth, the
``sim_fold_truth`` profile; ``open_loop`` modes run the controller's open-loop baseline), records
it to a rosbag2 bag, and when the controller is done, reads the bag back and writes the run
folder: ``bag/``, ``report.json``, ``stages.png`` (the paper's Fig. 6 style strip) and
``fold.gif``; a short report is printed.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from datetime import UTC, datetime
from pathlib import Path

from topofold.errors import TopofoldError
from topofold.launch.cli import RECORDER_NODE_NAME

MODES = {  # mode -> (profile, open loop)
    "full": ("sim_fold", False),
    "truth": ("sim_fold_truth", False),
    "open_loop": ("sim_fold", True),
    "open_loop_truth": ("sim_fold_truth", True),
}
# Not recorded: the depth image, the segmentation and the debug overlay (~0.5 MB a frame
# together); the colour image stays, for the strip, the GIF and replaying perception.
RECORD_EXCLUDE = "/camera/depth/.*|/topofold/segmentation|/topofold/debug/image"


class MainJobError(TopofoldError):
    """The main job could not finish."""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--seed", type=int, default=13,
                        help="the jacket's seed (default 13: one the committed weights fold "
                             "through the node graph and in the bench; the rate over 20 seeds "
                             "is in the README)")
    parser.add_argument("--mode", choices=sorted(MODES), default="full",
                        help="full: learned perception + dynamics + control (default); truth: "
                             "the sim's ground-truth graph instead of perception; open_loop*: "
                             "plan once from the first graph, no feedback")
    parser.add_argument("--garment", default="", metavar="JSON",
                        help="the jacket's shape as JSON of JacketParams fields, e.g. "
                             "'{\"sleeve_length_m\": 0.32}' (default: sampled from the seed)")
    parser.add_argument("--max-folds", type=int, default=4)
    parser.add_argument("--render-cues", action="store_true",
                        help="draw the jacket with the sim's render cues (trim, occlusion "
                             "shading), as the cue-trained perception weights expect")
    parser.add_argument("--perception-weights", default="", metavar="DIR",
                        help="a folder with perception.pt for the extractor (default: the "
                             "committed weights; topofold_perception/weights_cues with "
                             "--render-cues)")
    parser.add_argument("--dynamics-weights", default="", metavar="DIR",
                        help="a folder with forward.pt (and feedback.pt, else the committed "
                             "one) for the dynamics node, e.g. topofold_dynamics/weights_pin "
                             "(default: the committed weights)")
    parser.add_argument("--robot-base", default="", metavar="YAML",
                        help="where the arm stands on the table (topofold calibrate robot): "
                             "the controller plans with it and the sim stands its arm there "
                             "(default: the bench's base)")
    parser.add_argument("--sim-robot-base", default="", metavar="YAML",
                        help="stand the sim's arm here instead of at --robot-base: the "
                             "controller then works with a base that is off, as with a wrong "
                             "calibration")
    parser.add_argument("--runs-dir", type=Path, default=Path("runs"),
                        help="where run folders are written (default %(default)s)")
    parser.add_argument("--no-gif", action="store_true", help="skip the animation")
    parser.add_argument("--foxglove", type=int, nargs="?", const=8765, default=None,
                        metavar="PORT",
                        help="also serve the run live to the Foxglove app "
                             "(ws://localhost:PORT, default 8765; the foxglove profile)")
    parser.add_argument("--domain-id", type=int, default=None,
                        help="ROS_DOMAIN_ID for the run (default: $ROS_DOMAIN_ID, else a "
                             "private id derived from the process id)")


def _domain_id(requested: int | None) -> int:
    if requested is not None:
        return requested
    env = os.environ.get("ROS_DOMAIN_ID")
    return int(env) if env else 100 + os.getpid() % 100


def _check_garment(text: str) -> None:
    if not text:
        return
    from topofold_sim.errors import SimError
    from topofold_sim.garment import garment_params

    try:
        garment_params(text)
    except SimError as err:
        raise MainJobError(f"--garment: {err}") from err


def _robot_base_file(text: str, option: str) -> str:
    """The resolved path of a robot_base YAML, checked now rather than in a node."""
    if not text:
        return ""
    from topofold_sim.errors import SimError
    from topofold_sim.panda import load_base_pose

    try:
        load_base_pose(text)
    except SimError as err:
        raise MainJobError(f"{option}: {err}") from err
    return str(Path(text).resolve())


def launch_command(args: argparse.Namespace, bag: Path, domain: int) -> list[str]:
    profile, open_loop = MODES[args.mode]
    cmd = [sys.executable, "-m", "topofold.cli", "launch", profile, "--record", str(bag),
           "--record-exclude", RECORD_EXCLUDE, "--domain-id", str(domain),
           "-p", f"sim.seed:={args.seed}", "-p", f"controller.max_folds:={args.max_folds}",
           # the first tick (and in lockstep the sim) waits for the recorder: the bag then
           # holds the fold from its first tick, however slowly the recorder came up
           "-p", f"controller.wait_for_subscriber:={RECORDER_NODE_NAME}"]
    if open_loop:
        cmd += ["-p", "controller.open_loop:=true"]
    port = getattr(args, "foxglove", None)
    if port is not None:
        _check_port_free(port)
        cmd += ["--with", "foxglove", "-p", f"foxglove_bridge.port:={port}"]
    if args.garment:
        cmd += ["-p", f"sim.garment:={json.dumps(args.garment)}"]
    if args.render_cues:
        cmd += ["-p", "sim.render_cues:=true"]
    weights = args.perception_weights
    if weights:
        if profile != "sim_fold":
            raise MainJobError(f"--perception-weights needs a mode with perception (full or "
                               f"open_loop); mode {args.mode} uses the sim's graph")
        cmd += ["-p", f"extractor.weights:={Path(weights).resolve()}"]
    robot = _robot_base_file(getattr(args, "robot_base", ""), "--robot-base")
    sim_robot = _robot_base_file(getattr(args, "sim_robot_base", ""), "--sim-robot-base")
    if robot:
        cmd += ["-p", f"controller.robot_base:={robot}"]
    if sim_robot or robot:
        cmd += ["-p", f"sim.robot_base:={sim_robot or robot}"]
    dynamics = getattr(args, "dynamics_weights", "")
    if dynamics:
        _check_dynamics_weights(dynamics)
        cmd += ["-p", f"dynamics.weights_dir:={Path(dynamics).resolve()}"]
    return cmd


def _check_port_free(port: int) -> None:
    """MainJobError before the run when --foxglove's port cannot be served here (taken, or
    not a port): the bridge would die at its start and take the launch with it."""
    import socket

    if not 0 < port <= 65535:
        raise MainJobError(f"--foxglove {port}: not a TCP port (1..65535)")
    with socket.socket() as sock:
        # a port left in TIME_WAIT by a bridge that has gone is free to serve again
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            sock.bind(("127.0.0.1", port))
        except OSError as err:
            raise MainJobError(f"--foxglove {port}: the port is in use ({err.strerror}); "
                               f"another bridge? choose another port: --foxglove N") from err


def _check_dynamics_weights(folder: str) -> None:
    from topofold_dynamics.cli import weights_folder

    if folder:
        try:
            weights_folder(folder)
        except FileNotFoundError as err:
            raise MainJobError(f"--dynamics-weights: {err}") from err


def write_run_folder(run_dir: Path, gif: bool = True) -> dict:
    from topofold.foldrun import animation, fold_report, read_fold, stage_strip

    log = read_fold(run_dir / "bag")
    report = fold_report(log)
    stage_strip(log, run_dir / "stages.png")
    if gif:
        animation(log, run_dir / "fold.gif")
    return report


def run(args: argparse.Namespace) -> int:
    _check_garment(args.garment)
    _check_dynamics_weights(args.dynamics_weights)
    stamp = datetime.now(UTC).strftime("%Y%m%dT%H%M%SZ")
    run_dir = args.runs_dir / f"{stamp}-fold-seed{args.seed}-{args.mode}"
    run_dir.mkdir(parents=True, exist_ok=False)
    bag = run_dir / "bag"
    domain = _domain_id(args.domain_id)
    print(f"[fold] TopoFold: seed {args.seed}, mode {args.mode} (profile "
          f"{MODES[args.mode][0]}), ROS_DOMAIN_ID={domain}; run folder {run_dir}", flush=True)
    t0 = time.monotonic()
    rc = subprocess.call(launch_command(args, bag, domain))
    wall_s = time.monotonic() - t0
    if rc != 0:
        raise MainJobError(f"the launch exited {rc}; see the node output above (the bag so "
                           f"far is in {bag})")
    report = {"seed": args.seed, "mode": args.mode, "garment": args.garment or None,
              "render_cues": bool(args.render_cues),
              "perception_weights": args.perception_weights or None,
              "dynamics_weights": args.dynamics_weights or None,
              "robot_base": args.robot_base or None,
              "sim_robot_base": args.sim_robot_base or None,
              "max_folds": args.max_folds, "ros_domain_id": domain,
              **write_run_folder(run_dir, gif=not args.no_gif), "launch_wall_s": wall_s}
    (run_dir / "report.json").write_text(json.dumps(report, indent=2) + "\n")
    latest = args.runs_dir / "latest"
    if latest.is_symlink() or not latest.exists():
        latest.unlink(missing_ok=True)
        latest.symlink_to(run_dir.name)
    _print_report(report, run_dir)
    return 0


def _print_report(r: dict, run_dir: Path) -> None:
    def ms(v) -> str:
        return "-" if v is None else f"{v:.0f} ms"

    verdict = ("VOID (the simulated cloth exploded)" if r.get("cloth_exploded_at_s") is not None
               else "STOPPED by the operator" if r.get("stopped_by_operator")
               else "SUCCESS" if r["success"] else "not folded")
    print(f"[fold] {verdict}: area {r['area_ratio']:.3f} of flat (start "
          f"{r['area_ratio_start']:.3f}; success <= 0.40), {r['folds_used']} fold(s): "
          + ", ".join(f["kind"] for f in r["folds"]) + f"; max diameter "
          f"{r['max_diameter_m'] * 100:.1f} cm; {r['message']}")
    print(f"[fold] {r['sim_time_s']:.1f} s sim in {r['wall_s']:.1f} s wall (RTF "
          f"{r['real_time_factor'] or 0:.2f}); feedback {r['feedback_rate_hz'] or 0:.1f} Hz "
          f"({r['ticks_with_their_frames_graph']}/{r['controller_ticks']} ticks had their "
          f"frame's graph); image->command {ms(r['image_to_command_ms_p50'])} p50, "
          f"{ms(r['image_to_command_ms_p95'])} p95 (wall, lockstep)")
    print(f"[fold] wrote {run_dir}/: bag/ report.json stages.png"
          + ("" if not (run_dir / "fold.gif").exists() else " fold.gif"))
    print(f"[fold] inspect: ./run bag info {run_dir / 'bag'}   |   replay perception: "
          f"./run launch perception --bag {run_dir / 'bag'}")

