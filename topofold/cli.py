"""The one entry point: ``topofold COMMAND ...`` (see README).

Each command lives in its own module with ``add_arguments(parser)`` and ``run(args) -> int``;
modules are imported only for the command that runs, so ``topofold bag info`` never loads rclpy.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from topofold import __version__
from topofold.errors import TopofoldError

# command -> (module or module:attribute with add_arguments/run, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "fold": ("topofold.mainjob", "the main job: run the node graph, write a run folder"),
    "launch": ("topofold.launch.cli", "start a node graph profile from ros_ws/launch"),
    "topic": ("topofold.ros.topic", "list, inspect, echo and measure topics (like ros2 topic)"),
    "node": ("topofold.ros.node_cli", "list nodes and show their topics (like ros2 node)"),
    "param": ("topofold.ros.param_cli", "list, get, set and dump parameters (like ros2 param)"),
    "bag": ("topofold.bag.cli", "record, play and inspect rosbag2 MCAP bags (like ros2 bag)"),
    "sim": ("topofold_sim.cli", "the simulated bench: seeded flings and the scripted fold"),
    "data": ("topofold.modelcli:data", "generate datasets in the sim (progress, seeds, cards)"),
    "train": ("topofold.modelcli:train", "train the learned models (seeded, progress, curves)"),
    "eval": ("topofold.modelcli:eval", "evaluate the learned models against baselines"),
    "calibrate": ("topofold_perception.calibrate_cli",
                  "calibrate a real cell: the camera's lens, where the table is, where the "
                  "arm stands"),
    "control": ("topofold_control.cli", "the fold controller in the sim, in one process; "
                "pause, resume or stop a running one"),
    "bench": ("topofold.benchcli", "measured benchmarks (--json for one JSON object)"),
    "doctor": ("topofold.ros.doctor", "check this machine can run TopoFold; say what to fix"),
}


def _load(spec: str):
    module, _, attribute = spec.partition(":")
    loaded = importlib.import_module(module)
    return getattr(loaded, attribute) if attribute else loaded


def _parser(command: str | None) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="topofold", description=__doc__.splitlines()[0])
    parser.add_argument("--version", action="version", version=f"topofold {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (module, help_text) in COMMANDS.items():
        sp = sub.add_parser(name, help=help_text, description=help_text)
        if name == command:
            _load(module).add_arguments(sp)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    command = next((a for a in argv if not a.startswith("-")), None)
    parser = _parser(command if command in COMMANDS else None)
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 2
    module = _load(COMMANDS[args.command][0])
    try:
        code = int(module.run(args))
        sys.stdout.flush()  # a closed pipe shows here, not at exit after main returned
        return code
    except TopofoldError as err:
        print(f"topofold {args.command}: error: {err}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        return 130
    except BrokenPipeError:
        # the reader went away (`topofold topic echo ... | head`): stop quietly, as a pipe
        # stage should; Python would print a traceback at exit flushing stdout otherwise
        import os

        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0


if __name__ == "__main__":
    sys.exit(main())
