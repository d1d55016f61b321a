"""``topofold fold``: the main job (``./run fold``).

Until the closed-loop fold lands (sim → perception → dynamics → control), this runs the most
complete thing the project has: the ``demo`` launch profile (a synthetic, kinematic sleeve fold
published as TopoGraph and FoldStatus at 30 Hz), recorded to a rosbag2 bag, then read back from
the bag to write a run folder with a report. The command keeps its name when the fold lands.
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
from typing import Any

from rosbags.typesys import Stores, get_typestore

from msgs_json import DecodeError, TopoGraph, decode
from topofold.bag.reader import BagReader
from topofold.errors import TopofoldError

PROFILE = "demo"
GRAPH_TOPIC = "/topofold/graph"
STATUS_TOPIC = "/topofold/fold_status"


class MainJobError(TopofoldError):
    """The main job could not finish."""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--runs-dir", type=Path, default=Path("runs"),
                        help="where run folders are written (default %(default)s)")
    parser.add_argument("--domain-id", type=int, default=None,
                        help="ROS_DOMAIN_ID for the run (default: $ROS_DOMAIN_ID, else a "
                             "private id derived from the process id)")


def _domain_id(requested: int | None) -> int:
    if requested is not None:
        return requested
    env = os.environ.get("ROS_DOMAIN_ID")
    return int(env) if env else 100 + os.getpid() % 100


def _graph_line(g: TopoGraph) -> str:
    c = g.count_by_type()
    return (f"seq {g.seq}: {len(g.nodes)} nodes (vertex {c['vertex']}, crease {c['crease']}, "
            f"sleeve {c['sleeve']}), {len(g.edges)} edges, {len(g.regions)} regions")


def summarise_bag(bag: Path) -> dict[str, Any]:
    """Topics, counts and rates of a recorded run, and its first and last graph."""
    reader = BagReader(bag)
    meta = reader.metadata
    duration_s = meta.duration_ns / 1e9
    topics = {t.name: {"type": t.type, "count": t.message_count,
                       "rate_hz": (t.message_count - 1) / duration_s
                       if duration_s > 0 and t.message_count > 1 else None}
              for t in meta.topics}
    store = get_typestore(Stores.ROS2_JAZZY)
    graphs: list[TopoGraph] = []
    bad = 0
    stages: list[str] = []
    for m in reader.messages([GRAPH_TOPIC, STATUS_TOPIC]):
        text = store.deserialize_cdr(m.data, "std_msgs/msg/String").data
        try:
            msg = decode(text)
        except DecodeError:
            bad += 1
            continue
        if isinstance(msg, TopoGraph):
            graphs.append(msg)
        elif not stages or stages[-1] != msg.stage:
            stages.append(msg.stage)
    if not graphs:
        raise MainJobError(f"{bag}: no {GRAPH_TOPIC} messages were recorded")
    return {"bag": str(bag), "clean": reader.clean, "duration_s": duration_s,
            "message_count": meta.message_count, "topics": topics,
            "graphs": len(graphs), "invalid_payloads": bad, "stages": stages,
            "first_graph": _graph_line(graphs[0]), "last_graph": _graph_line(graphs[-1]),
            "max_sleeve_height_m": max(max(n.h for n in g.nodes) for g in graphs)}


def run(args: argparse.Namespace) -> int:
    stamp = datetime.now(UTC).strftime("%Y%m%dT%H%M%SZ")
    run_dir = args.runs_dir / f"{stamp}-{PROFILE}"
    run_dir.mkdir(parents=True, exist_ok=False)
    bag = run_dir / "bag"
    domain = _domain_id(args.domain_id)
    print(f"[fold] TopoFold main job: profile '{PROFILE}' (synthetic kinematic sleeve fold; "
          f"the closed-loop fold is not built yet), ROS_DOMAIN_ID={domain}", flush=True)
    print(f"[fold] run folder {run_dir}", flush=True)
    t0 = time.monotonic()
    cmd = [sys.executable, "-m", "topofold.cli", "launch", PROFILE, "--record", str(bag),
           "--domain-id", str(domain)]
    rc = subprocess.call(cmd)
    wall_s = time.monotonic() - t0
    if rc != 0:
        raise MainJobError(f"the launch exited {rc}; see the node output above")
    summary = summarise_bag(bag)
    report = {"profile": PROFILE, "ros_domain_id": domain, "wall_s": wall_s, **summary}
    (run_dir / "report.json").write_text(json.dumps(report, indent=2) + "\n")
    latest = args.runs_dir / "latest"
    if latest.is_symlink() or not latest.exists():
        latest.unlink(missing_ok=True)
        latest.symlink_to(run_dir.name)
    print(f"[fold] recorded {summary['message_count']} messages in "
          f"{summary['duration_s']:.1f} s of bag time ({wall_s:.1f} s wall)")
    for name, t in sorted(summary["topics"].items()):
        rate = f"{t['rate_hz']:.1f} Hz" if t["rate_hz"] else "-"
        print(f"[fold]   {name:28s} {t['count']:5d} msgs  {rate:>9s}  {t['type']}")
    print(f"[fold] stages: {' -> '.join(summary['stages'])}")
    print(f"[fold] first graph {summary['first_graph']}")
    print(f"[fold] last graph  {summary['last_graph']}")
    print(f"[fold] wrote {run_dir / 'report.json'} and the bag {bag}")
    print(f"[fold] inspect: ./run bag info {bag}   |   ./run bag play {bag} --clock")
    return 0
