"""``topofold launch PROFILE``: start a node graph profile from ``ros_ws/launch`` (ros2 launch).

Examples::

    topofold launch --list
    topofold launch talk_listen
    topofold launch talk_listen -p talker.rate_hz:=20 --domain-id 7 --record runs/demo_bag
    topofold launch talk_listen --show        # print the resolved commands, run nothing
"""

from __future__ import annotations

import argparse
import os
import shlex
import sys
from collections.abc import Mapping
from pathlib import Path
from types import MappingProxyType

import topofold
from topofold.launch.errors import LaunchError
from topofold.launch.profile import (
    LaunchProfile,
    default_ros_ws,
    list_profile_files,
    load_profile,
    node_command,
    with_overrides,
    with_profiles,
)
from topofold.launch.supervisor import ProcessSpec, Supervisor, SupervisorConfig

RECORDER_NAME = "recorder"
RECORDER_NODE_NAME = "topofold_bag_recorder"  # topofold.ros.bag_record.NODE_NAME, without rclpy
PLAYER_NAME = "player"
# What a replay plays into the profile: the camera, and the controller's actions and fold
# status (the dynamics node's inputs besides perception's).
REPLAY_TOPICS = ("/camera/color/image_raw", "/camera/color/camera_info", "/topofold/action",
                 "/topofold/fold_status")
MAX_DOMAIN_ID = 232  # the largest ROS_DOMAIN_ID whose ports are valid on Linux
DEFAULT_DISCOVERY_RANGE = "LOCALHOST"
# The directory holding the `topofold` package, so children import it from any cwd.
_IMPORT_ROOT = str(Path(topofold.__file__).resolve().parent.parent)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``topofold launch``."""
    parser.add_argument("profile", nargs="?", metavar="PROFILE",
                        help="profile name in ros_ws/launch (e.g. talk_listen) or a .yaml path")
    parser.add_argument("-p", "--param", dest="overrides", action="append", default=[],
                        metavar="NODE.PARAM:=VALUE",
                        help="override a node's parameter (VALUE is YAML); repeatable")
    parser.add_argument("--with", dest="with_profiles", action="append", default=[],
                        metavar="PROFILE",
                        help="also start the nodes of PROFILE (e.g. foxglove: watch the run "
                             "live); repeatable, -p overrides reach its nodes too")
    parser.add_argument("--record", metavar="BAG",
                        help="also record all topics to the bag folder BAG (stopped last)")
    parser.add_argument("--record-exclude", default="", metavar="REGEX",
                        help="with --record: leave out topics whose name matches REGEX")
    parser.add_argument("--bag", metavar="BAG",
                        help="replay a recorded run into the profile: its nodes marked "
                             "replaced_by_bag (the camera bridge) are left out and the bag's "
                             f"{', '.join(REPLAY_TOPICS)} are played (the launch ends with it)")
    parser.add_argument("--domain-id", type=int, metavar="N",
                        help=f"ROS_DOMAIN_ID for every node (0..{MAX_DOMAIN_ID})")
    parser.add_argument("--list", action="store_true",
                        help="list the profiles of ros_ws/launch with their descriptions")
    parser.add_argument("--show", action="store_true",
                        help="print the resolved command lines and environment, run nothing")


def run(args: argparse.Namespace) -> int:
    """Run ``topofold launch``; LaunchError for anything the user can fix."""
    ros_ws = default_ros_ws()
    if args.list:
        return _list_profiles(ros_ws)
    if args.profile is None:
        raise LaunchError("name a PROFILE (see `topofold launch --list`)")
    profile = with_profiles(load_profile(args.profile, ros_ws),
                            [load_profile(p, ros_ws) for p in args.with_profiles])
    profile = with_overrides(profile, args.overrides)
    env = launch_env(os.environ, args.domain_id)
    specs = process_specs(profile, args.record, args.record_exclude, args.bag)
    if args.show:
        _show(profile, specs, env)
        return 0
    if args.record is not None and Path(args.record).exists():
        raise LaunchError(f"--record: the output {args.record} already exists; "
                          f"choose a new bag folder")
    return Supervisor(specs, SupervisorConfig(), base_env=env).run()


def launch_env(environ: Mapping[str, str], domain_id: int | None) -> dict[str, str]:
    """The environment every child starts from (before its node's own ``env``)."""
    env = dict(environ)
    if domain_id is not None:
        if not 0 <= domain_id <= MAX_DOMAIN_ID:
            raise LaunchError(f"--domain-id must be in 0..{MAX_DOMAIN_ID}, got {domain_id}")
        env["ROS_DOMAIN_ID"] = str(domain_id)
    env.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", DEFAULT_DISCOVERY_RANGE)
    env["PYTHONUNBUFFERED"] = "1"  # children's lines reach the launcher as they are written
    env.setdefault("RCUTILS_LOGGING_BUFFERED_STREAM", "1")  # line-buffered ROS log output
    path = [p for p in env.get("PYTHONPATH", "").split(os.pathsep) if p]
    if _IMPORT_ROOT not in path:
        env["PYTHONPATH"] = os.pathsep.join([_IMPORT_ROOT, *path])
    return env


def process_specs(profile: LaunchProfile, record: str | None,
                  record_exclude: str = "", bag: str | None = None) -> list[ProcessSpec]:
    """One supervised process per node, plus the recorder with ``--record BAG`` and the
    player with ``--bag BAG`` (which replaces the nodes marked ``replaced_by_bag``)."""
    if profile.replay_lockstep_on and bag is None:
        raise LaunchError(f"profile {profile.name} replays a recorded run: give it one with "
                          f"--bag BAG (e.g. --bag runs/latest/bag)")
    nodes = [n for n in profile.nodes if bag is None or not n.replaced_by_bag]
    specs = [ProcessSpec(name=node.name, argv=node_command(node), env=node.env,
                         respawn=node.respawn, respawn_delay_s=node.respawn_delay_s,
                         exit_shuts_down=node.exit_shuts_down)
             for node in nodes]
    if bag is not None:
        if not (Path(bag) / "metadata.yaml").is_file():
            raise LaunchError(f"--bag {bag}: not a bag folder (no metadata.yaml); give a run "
                              f"folder's bag/, e.g. runs/latest/bag")
        argv = (sys.executable, "-m", "topofold.cli", "bag", "play", str(bag), "--topics",
                *REPLAY_TOPICS, "--wait-for-subscribers", "1", "--wait-timeout", "60")
        if profile.replay_lockstep_on:  # frame by frame, once every node (and recorder) is up
            waited = [n.name for n in nodes] + ([RECORDER_NODE_NAME] if record else [])
            argv += ("--lockstep", profile.replay_lockstep_on, "--wait-for-nodes",
                     ",".join(waited))
        specs.append(ProcessSpec(name=PLAYER_NAME, argv=argv, env=MappingProxyType({}),
                                 exit_shuts_down=True))
    if record is not None:
        if any(node.name == RECORDER_NAME for node in profile.nodes):
            raise LaunchError(f"--record: profile {profile.name} ({profile.path}) already has "
                              f"a node named {RECORDER_NAME!r}")
        argv = (sys.executable, "-m", "topofold.cli", "bag", "record", "-a", "-o", record,
                *(("--exclude", record_exclude) if record_exclude else ()))
        specs.append(ProcessSpec(name=RECORDER_NAME, argv=argv, env=MappingProxyType({}),
                                 stop_last=True))
    return specs


def _list_profiles(ros_ws: Path) -> int:
    files = list_profile_files(ros_ws)
    if not files:
        print(f"no profiles in {ros_ws / 'launch'}")
        return 0
    width = max(len(f.stem) for f in files)
    for path in files:
        try:
            description = load_profile(str(path), ros_ws).description
        except LaunchError as err:
            description = f"(invalid: {err})"
        print(f"{path.stem:<{width}}  {description}")
    return 0


def _show(profile: LaunchProfile, specs: list[ProcessSpec], env: Mapping[str, str]) -> None:
    print(f"# profile {profile.name} ({profile.path}): {profile.description}")
    shown = ("ROS_DOMAIN_ID", "ROS_AUTOMATIC_DISCOVERY_RANGE", "PYTHONPATH")
    print("# environment: " + " ".join(f"{k}={shlex.quote(env[k])}" for k in shown if k in env))
    for spec in specs:
        assignments = [f"{k}={shlex.quote(v)}" for k, v in spec.env.items()]
        flags = [flag for flag, on in ((f"respawn after {spec.respawn_delay_s:g} s", spec.respawn),
                                       ("exit_shuts_down", spec.exit_shuts_down),
                                       ("stopped last", spec.stop_last)) if on]
        note = f"  # {', '.join(flags)}" if flags else ""
        print(f"{spec.name}: {' '.join([*assignments, shlex.join(spec.argv)])}{note}")
