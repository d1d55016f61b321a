"""``topofold topic list | echo | hz``: the ``ros2 topic`` verbs over real DDS.

``echo`` resolves the topic's type from the ROS graph, converts any message by introspection
and, for our JSON payloads (``std_msgs/String`` carrying a msgs_json message), decodes,
validates and pretty-prints them; ``--summary`` gives one line per graph.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections import deque
from typing import Any

import rclpy
import yaml
from rclpy.node import Node
from rclpy.serialization import deserialize_message

from msgs_json import DecodeError, TopoGraph, decode, to_dict
from topofold.measure import Report, add_json_flag
from topofold.ros.common import (
    JSON_TYPE,
    RosToolError,
    matching_qos,
    message_to_plain,
    resolve_msg_type,
    ros_node,
    wait_for_topic_type,
)

# Without a daemon, `list` must discover the graph itself. DDS discovery takes 0.3-2 s here and
# up to one announcement period (~3 s) when the first announcements are missed, so `list`
# answers once another node is known and the topic set has been unchanged for
# DISCOVERY_SETTLE_S (and at least DISCOVERY_MIN_S passed), or after --wait seconds.
DISCOVERY_MIN_S = 1.0
DISCOVERY_SETTLE_S = 0.5
DISCOVERY_MAX_S = 5.0


def add_arguments(parser: argparse.ArgumentParser) -> None:
    verbs = parser.add_subparsers(dest="verb", metavar="VERB", required=True)
    p = verbs.add_parser("list", help="topics on the graph")
    p.add_argument("-t", "--show-types", action="store_true", help="also print each type")
    p.add_argument("--wait", type=float, default=DISCOVERY_MAX_S,
                   help="longest discovery wait, seconds (default %(default)s)")

    p = verbs.add_parser("echo", help="print the messages of a topic")
    p.add_argument("topic")
    p.add_argument("--type", dest="msg_type", help="pkg/msg/Type (default: from the graph)")
    p.add_argument("--once", action="store_true", help="print one message and exit")
    p.add_argument("--count", type=int, default=0, help="exit after N messages (0 = never)")
    p.add_argument("--field", help="print only this field, e.g. nodes.3.p or header.stamp")
    p.add_argument("--summary", action="store_true",
                   help="one line per message (graphs: node counts per type, regions, edges)")
    p.add_argument("--json", action="store_true", help="print JSON payloads as raw JSON")
    p.add_argument("--full-length", action="store_true",
                   help="do not truncate arrays and strings (default cut at 128)")
    p.add_argument("--timeout", type=float, default=10.0,
                   help="seconds to wait for a publisher (default %(default)s)")

    p = verbs.add_parser("hz", help="publishing rate and jitter of a topic")
    p.add_argument("topic")
    p.add_argument("--window", type=int, default=1000, help="samples in the moving window")
    p.add_argument("--duration", type=float, default=0.0,
                   help="measure this many seconds, then print a final report (0 = until ^C)")
    p.add_argument("--timeout", type=float, default=10.0,
                   help="seconds to wait for a publisher (default %(default)s)")
    add_json_flag(p)


def run(args: argparse.Namespace) -> int:
    verb = {"list": _list, "echo": _echo, "hz": _hz}[args.verb]
    with ros_node(f"topofold_topic_{args.verb}_{int(time.time() * 1000) % 100000}") as node:
        try:
            return verb(node, args)
        except KeyboardInterrupt:
            return 0


# --- list ---------------------------------------------------------------------------------


def _list(node: Node, args: argparse.Namespace) -> int:
    start = time.monotonic()
    deadline = start + max(args.wait, 0.0)
    earliest = start + min(DISCOVERY_MIN_S, args.wait)
    last: list[tuple[str, list[str]]] = []
    stable_since = start
    while time.monotonic() < deadline:
        rclpy.spin_once(node, timeout_sec=0.05)
        now = sorted(node.get_topic_names_and_types())
        t = time.monotonic()
        if now != last:
            last, stable_since = now, t
        elif (t >= earliest and t - stable_since >= DISCOVERY_SETTLE_S
              and len(node.get_node_names()) > 1):
            break
    for name, types in last:
        print(f"{name} [{', '.join(types)}]" if args.show_types else name)
    return 0


# --- echo ---------------------------------------------------------------------------------


def lookup_field(value: Any, path: str) -> Any:
    """``value`` at a dotted path of keys and list indices (``nodes.3.p``)."""
    for part in path.split("."):
        try:
            value = value[int(part)] if isinstance(value, list) else value[part]
        except (KeyError, IndexError, ValueError, TypeError) as err:
            raise RosToolError(f"field {path!r}: no {part!r} in the message") from err
    return value


def graph_summary(graph: TopoGraph) -> str:
    """One line: stamp, seq, source, node counts per type, regions, edges, visibility."""
    counts = graph.count_by_type()
    kinds: dict[str, int] = {}
    for r in graph.regions:
        kinds[r.kind] = kinds.get(r.kind, 0) + 1
    visible = sum(n.visible for n in graph.nodes)
    return (f"{graph.SCHEMA.split('/')[-1]} seq={graph.seq} stamp={graph.stamp_ns / 1e9:.3f}s "
            f"source={graph.source} nodes={len(graph.nodes)} "
            f"(vertex={counts['vertex']} crease={counts['crease']} sleeve={counts['sleeve']}) "
            f"regions={len(graph.regions)} "
            f"({' '.join(f'{k}={v}' for k, v in sorted(kinds.items()))}) "
            f"edges={len(graph.edges)} visible={visible}/{len(graph.nodes)}")


def render_message(msg: Any, args: argparse.Namespace) -> str:
    """The text ``echo`` prints for one deserialised message (without the ``---``)."""
    truncate = None if args.full_length else 128
    payload = getattr(msg, "data", None) if hasattr(msg, "data") else None
    if isinstance(payload, str) and payload.startswith("{"):
        try:
            decoded = decode(payload)
        except DecodeError as err:
            return f"# not a valid TopoFold message: {err}\ndata: {payload[:200]!r}"
        if args.summary:
            if isinstance(decoded, TopoGraph):
                return graph_summary(decoded)
            return (f"{decoded.SCHEMA.split('/')[-1]} seq={decoded.seq} "
                    f"stamp={decoded.stamp_ns / 1e9:.3f}s")
        plain: Any = to_dict(decoded)
        if args.field:
            plain = lookup_field(plain, args.field)
        if args.json:
            return json.dumps(plain, indent=2)
        return _yaml(plain)
    plain = message_to_plain(msg, truncate)
    if args.field:
        plain = lookup_field(plain, args.field)
    if args.summary:
        return f"{type(msg).__name__} " + ", ".join(
            f"{k}={v}" for k, v in (plain.items() if isinstance(plain, dict) else [])
            if not isinstance(v, dict | list))
    return _yaml(plain)


class _EchoDumper(yaml.SafeDumper):
    """Block style like ``ros2 topic echo``, but vectors of scalars on one line."""


def _represent_list(dumper: yaml.SafeDumper, data: list) -> yaml.Node:
    flow = all(not isinstance(v, dict | list) for v in data)
    return dumper.represent_sequence("tag:yaml.org,2002:seq", data, flow_style=flow)


_EchoDumper.add_representer(list, _represent_list)


def _yaml(value: Any) -> str:
    if not isinstance(value, dict | list):
        return str(value)
    return yaml.dump(value, Dumper=_EchoDumper, sort_keys=False, default_flow_style=False,
                     width=100).rstrip()


def _echo(node: Node, args: argparse.Namespace) -> int:
    type_name = args.msg_type or wait_for_topic_type(node, args.topic, args.timeout)
    msg_class = resolve_msg_type(type_name)
    limit = 1 if args.once else args.count
    received = 0
    bad = 0

    def on_raw(data: bytes) -> None:
        nonlocal received, bad
        if limit and received >= limit:
            return
        msg = deserialize_message(data, msg_class)
        try:
            text = render_message(msg, args)
        except RosToolError as err:
            bad += 1
            print(f"# {err}", file=sys.stderr)
            return
        received += 1
        print(text if args.summary else f"{text}\n---", flush=True)

    # Subscribe raw so that we control deserialisation; QoS follows the publishers.
    node.create_subscription(msg_class, args.topic, on_raw,
                             matching_qos(node, args.topic), raw=True)
    if type_name != JSON_TYPE and args.json:
        print("# --json applies to JSON payloads only", file=sys.stderr)
    while rclpy.ok() and not (limit and received >= limit):
        rclpy.spin_once(node, timeout_sec=0.1)
    return 0 if received or not bad else 1


# --- hz -----------------------------------------------------------------------------------


class RateMeter:
    """Rate and jitter of arrivals (monotonic wall-clock seconds) over a moving window."""

    def __init__(self, window: int) -> None:
        self._times: deque[float] = deque(maxlen=window + 1)
        self.count = 0

    def tick(self, t_s: float) -> None:
        self._times.append(t_s)
        self.count += 1

    def figures(self) -> dict[str, float]:
        import numpy as np

        times = np.asarray(self._times)
        if times.size < 2:
            return {}
        periods = np.diff(times)
        mean = float(periods.mean())
        return {
            "rate_hz": 1.0 / mean if mean > 0 else float("inf"),
            "period_ms_mean": mean * 1e3,
            "period_ms_min": float(periods.min()) * 1e3,
            "period_ms_max": float(periods.max()) * 1e3,
            "jitter_ms_std": float(periods.std()) * 1e3,
            "jitter_ms_p99": float(np.percentile(np.abs(periods - mean), 99)) * 1e3,
            "window": int(periods.size),
        }


def _hz(node: Node, args: argparse.Namespace) -> int:
    type_name = wait_for_topic_type(node, args.topic, args.timeout)
    msg_class = resolve_msg_type(type_name)
    meter = RateMeter(args.window)
    node.create_subscription(msg_class, args.topic, lambda _data: meter.tick(time.monotonic()),
                             matching_qos(node, args.topic), raw=True)
    start = time.monotonic()
    next_print = start + 1.0
    while rclpy.ok():
        rclpy.spin_once(node, timeout_sec=0.02)
        now = time.monotonic()
        if args.duration and now - start >= args.duration:
            break
        if not args.duration and now >= next_print:
            next_print += 1.0
            f = meter.figures()
            if f:
                print(f"average rate: {f['rate_hz']:.3f}\n\tmin: {f['period_ms_min'] / 1e3:.3f}s"
                      f" max: {f['period_ms_max'] / 1e3:.3f}s std dev: "
                      f"{f['jitter_ms_std'] / 1e3:.5f}s window: {f['window']}", flush=True)
    figures = meter.figures()
    if not figures:
        raise RosToolError(f"fewer than two messages arrived on {args.topic} in "
                           f"{args.duration:g} s")
    report = Report(command=f"topofold topic hz {args.topic}")
    report.figure("messages", meter.count)
    for k, v in figures.items():
        report.figure(k, v)
    report.emit(args.json)
    return 0
