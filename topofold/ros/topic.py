"""``topofold topic list | info | echo | pub | hz``: the ``ros2 topic`` verbs over real DDS.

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
from topofold.ros import topic_pub
from topofold.ros.common import (
    DISCOVERY_MAX_S,
    JSON_TYPE,
    RosToolError,
    matching_qos,
    message_to_plain,
    qualified_name,
    resolve_msg_type,
    ros_node,
    settle,
    tool_node_name,
    wait_for_topic_type,
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    verbs = parser.add_subparsers(dest="verb", metavar="VERB", required=True)
    p = verbs.add_parser("list", help="topics on the graph")
    p.add_argument("-t", "--show-types", action="store_true", help="also print each type")
    p.add_argument("--wait", type=float, default=DISCOVERY_MAX_S,
                   help="longest discovery wait, seconds (default %(default)s)")

    p = verbs.add_parser("info", help="type, publishers and subscribers of a topic",
                         description="The topic's type and its publisher and subscription "
                                     "counts; with -v each endpoint's node, GID and QoS. Pairs "
                                     "of a publisher and a subscription whose QoS cannot match "
                                     "(a best-effort publisher and a reliable subscription, "
                                     "say: that subscription gets nothing) are named.")
    p.add_argument("topic")
    p.add_argument("-v", "--verbose", action="store_true",
                   help="each endpoint's node, GID and QoS profile")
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

    topic_pub.add_arguments(verbs)

    p = verbs.add_parser("hz", help="publishing rate and jitter of a topic")
    p.add_argument("topic")
    p.add_argument("--window", type=int, default=1000, help="samples in the moving window")
    p.add_argument("--duration", type=float, default=0.0,
                   help="measure this many seconds, then print a final report (0 = until ^C)")
    p.add_argument("--timeout", type=float, default=10.0,
                   help="seconds to wait for a publisher (default %(default)s)")
    add_json_flag(p)


def run(args: argparse.Namespace) -> int:
    verb = {"list": _list, "info": _info, "echo": _echo, "pub": topic_pub.run_pub,
            "hz": _hz}[args.verb]
    with ros_node(tool_node_name(f"topic_{args.verb}")) as node:
        try:
            return verb(node, args)
        except KeyboardInterrupt:
            return 0


# --- list ---------------------------------------------------------------------------------


def _list(node: Node, args: argparse.Namespace) -> int:
    topics = settle(node, args.wait, lambda: sorted(node.get_topic_names_and_types()))
    for name, types in topics:
        print(f"{name} [{', '.join(types)}]" if args.show_types else name)
    return 0


# --- info ---------------------------------------------------------------------------------


def _policy(value: Any) -> str:
    return value.name if hasattr(value, "name") else str(value)


def _duration(d: Any) -> str:
    """A QoS duration as ``ros2 topic info -v`` prints it: Infinite, or nanoseconds."""
    ns = int(getattr(d, "nanoseconds", 0))
    return "Infinite" if ns <= 0 or ns >= 0x7FFFFFFFFFFFFFFF else f"{ns} nanoseconds"


def endpoint_text(info: Any) -> str:
    """One endpoint of ``topic info -v`` (a TopicEndpointInfo), in ros2's layout."""
    q = info.qos_profile
    history = _policy(q.history)  # discovery does not carry the history, ros2 prints UNKNOWN
    history += "" if history == "UNKNOWN" else f" ({q.depth})"
    gid = ".".join(f"{b:02x}" for b in info.endpoint_gid)
    return "\n".join([
        f"Node name: {info.node_name}",
        f"Node namespace: {info.node_namespace}",
        f"Topic type: {info.topic_type}",
        f"Endpoint type: {_policy(info.endpoint_type)}",
        f"GID: {gid}",
        "QoS profile:",
        f"  Reliability: {_policy(q.reliability)}",
        f"  History (Depth): {history}",
        f"  Durability: {_policy(q.durability)}",
        f"  Lifespan: {_duration(q.lifespan)}",
        f"  Deadline: {_duration(q.deadline)}",
        f"  Liveliness: {_policy(q.liveliness)}",
        f"  Liveliness lease duration: {_duration(q.liveliness_lease_duration)}",
    ])


def qos_mismatches(publishers: list, subscriptions: list) -> list[str]:
    """One line per (publisher, subscription) pair of TopicEndpointInfos whose QoS cannot
    match (rclpy's ``qos_check_compatible`` says ERROR): that subscription gets nothing from
    that publisher."""
    from rclpy.qos import QoSCompatibility, qos_check_compatible

    lines = []
    for pub in publishers:
        for sub in subscriptions:
            verdict, reason = qos_check_compatible(pub.qos_profile, sub.qos_profile)
            if verdict == QoSCompatibility.ERROR:
                why = reason.removeprefix("ERROR:").strip().rstrip(";")
                lines.append(f"{qualified_name(sub.node_name, sub.node_namespace)} gets "
                             f"nothing from {qualified_name(pub.node_name, pub.node_namespace)}"
                             f": {why}")
    return lines


def _info(node: Node, args: argparse.Namespace) -> int:
    topic = args.topic if args.topic.startswith("/") else f"/{args.topic}"

    def endpoints() -> tuple[list, list]:
        subs = [i for i in node.get_subscriptions_info_by_topic(topic)
                if i.node_name != node.get_name()]
        return node.get_publishers_info_by_topic(topic), subs

    def snapshot() -> tuple:
        pubs, subs = endpoints()
        return (tuple(dict(node.get_topic_names_and_types()).get(topic, [])),
                tuple(sorted((i.node_name, i.node_namespace, bytes(i.endpoint_gid))
                             for i in [*pubs, *subs])))

    types, _ = settle(node, args.wait, snapshot, ready=lambda s: bool(s[0]))
    pubs, subs = endpoints()
    if not types:
        raise RosToolError(f"no topic {topic} appeared within {args.wait:g} s (check the name "
                           f"with `topofold topic list` and ROS_DOMAIN_ID)")
    print(f"Type: {', '.join(types)}\n")
    print(f"Publisher count: {len(pubs)}")
    if args.verbose:
        print()
        for info in pubs:
            print(endpoint_text(info) + "\n")
    print(f"Subscription count: {len(subs)}")
    if args.verbose:
        print()
        for info in subs:
            print(endpoint_text(info) + "\n")
    mismatches = qos_mismatches(pubs, subs)
    if mismatches:
        print("\nQoS that cannot match (`-v` shows the profiles):")
        for line in mismatches:
            print(f"  {line}")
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
