"""``topofold topic pub``: publish a message from the command line, like ``ros2 topic pub``.

A message is given as its type and a YAML mapping of its fields (``std_msgs/msg/Bool
"{data: true}"``), or as a msgs_json file (``--file graph.json``): that one is decoded and
validated against its schema first, and travels as ``std_msgs/String`` as every TopoFold
payload does. QoS is reliable by default, as TopoFold's topics are.
"""

from __future__ import annotations

import argparse
import re
import time
from pathlib import Path
from typing import Any

import rclpy
import yaml
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from msgs_json import DecodeError, decode, encode
from topofold.ros.common import JSON_TYPE, RosToolError, resolve_msg_type, type_name_of

FLOAT_TYPES = ("double", "float")


def add_arguments(verbs: Any) -> None:
    p = verbs.add_parser("pub", help="publish a message (YAML fields, or a msgs_json file)",
                         description=__doc__.splitlines()[0])
    p.add_argument("topic")
    p.add_argument("msg_type", nargs="?", metavar="TYPE",
                   help=f"pkg/msg/Type (default with --file: {JSON_TYPE})")
    p.add_argument("values", nargs="?", default="{}", metavar="VALUES",
                   help="the fields as a YAML mapping, e.g. \"{data: [0, 0, 0.1]}\"")
    p.add_argument("--file", type=Path, help="a msgs_json message (.json) to publish")
    p.add_argument("-1", "--once", action="store_true", help="publish once and exit")
    p.add_argument("-t", "--times", type=int, default=0, help="publish N times and exit")
    p.add_argument("-r", "--rate", type=float, default=1.0, help="Hz (default %(default)s)")
    p.add_argument("-w", "--wait-matching-subscriptions", type=int, default=None, metavar="N",
                   help="wait for N matched subscriptions first (default 1 with --once or "
                        "--times, else 0)")
    p.add_argument("--timeout", type=float, default=10.0,
                   help="longest wait for them, seconds (default %(default)s)")
    p.add_argument("--qos-reliability", choices=("reliable", "best_effort"), default="reliable")
    p.add_argument("--qos-durability", choices=("volatile", "transient_local"),
                   default="volatile")
    p.add_argument("--qos-depth", type=int, default=10)


def _element_class(field_type: str) -> type | None:
    """The message class of a sequence or array field's elements (None for primitives)."""
    m = re.fullmatch(r"sequence<([^,>]+)(?:, *\d+)?>|([^\[]+)\[\d*\]", field_type)
    inner = (m.group(1) or m.group(2)) if m else None
    return resolve_msg_type(inner) if inner and "/" in inner else None


def checked(msg_class: type) -> Any:
    """A new message whose setters check each value's type and range. Jazzy's generated
    classes check only when asked (``check_fields``, else $ROS_PYTHON_CHECK_FIELDS), and
    serialising an unchecked one writes whatever was set: a string in a float64 goes out as
    a number nobody sent."""
    try:
        return msg_class(check_fields=True)
    except (TypeError, AssertionError):  # a class generated before the option
        return msg_class()


def fill_message(msg: Any, values: Any, path: str = "") -> Any:
    """``msg`` with the fields of the mapping ``values`` set (nested mappings into nested
    messages, lists of mappings into sequences of messages, integers into float fields);
    RosToolError naming the field that does not fit."""
    if not isinstance(values, dict):
        raise RosToolError(f"{path or 'the message'}: expected a mapping of fields, got "
                           f"{values!r}")
    fields = msg.get_fields_and_field_types()
    for key, value in values.items():
        where = f"{path}{key}"
        if key not in fields:
            raise RosToolError(f"{type_name_of(type(msg))} has no field {where} (its fields: "
                               f"{', '.join(fields)})")
        kind = fields[key]
        current = getattr(msg, key)
        try:
            if hasattr(current, "get_fields_and_field_types"):
                value = fill_message(checked(type(current)), value, f"{where}.")
            elif isinstance(value, list) and (element := _element_class(kind)) is not None:
                value = [fill_message(checked(element), v, f"{where}.{i}.")
                         for i, v in enumerate(value)]
            elif kind in FLOAT_TYPES and isinstance(value, int) and not isinstance(value, bool):
                value = float(value)
            elif isinstance(value, list) and any(t in kind for t in FLOAT_TYPES):
                value = [float(v) if isinstance(v, int) and not isinstance(v, bool) else v
                         for v in value]
            setattr(msg, key, value)
        except (AssertionError, TypeError, ValueError) as err:
            raise RosToolError(f"field {where} ({kind}): {value!r} does not fit ({err})") \
                from err
    return msg


def build_message(args: argparse.Namespace) -> tuple[type, Any, str]:
    """(message class, message, a one-line description) from the command line."""
    if args.file is not None:
        if args.msg_type not in (None, JSON_TYPE):
            raise RosToolError(f"--file publishes {JSON_TYPE}, not {args.msg_type}")
        try:
            payload = decode(args.file.read_text())
        except OSError as err:
            raise RosToolError(f"cannot read {args.file}: {err}") from err
        except DecodeError as err:
            raise RosToolError(f"{args.file} is not a valid TopoFold message: {err}") from err
        msg_class = resolve_msg_type(JSON_TYPE)
        return msg_class, msg_class(data=encode(payload)), \
            f"{payload.SCHEMA} seq={payload.seq} from {args.file}"
    if not args.msg_type:
        raise RosToolError("give the message TYPE (e.g. std_msgs/msg/Bool) or --file")
    msg_class = resolve_msg_type(args.msg_type)
    try:
        values = yaml.safe_load(args.values)
    except yaml.YAMLError as err:
        raise RosToolError(f"VALUES is not YAML: {err}") from err
    msg = fill_message(checked(msg_class), values or {})
    return msg_class, msg, f"{type_name_of(msg_class)} {values or {}}"


def run_pub(node: Node, args: argparse.Namespace) -> int:
    if args.times < 0:
        raise RosToolError(f"--times must be >= 0 (0: until Ctrl-C), got {args.times}")
    if not args.rate > 0:
        raise RosToolError(f"--rate must be > 0, got {args.rate:g}")
    msg_class, msg, what = build_message(args)
    times = 1 if args.once else args.times
    qos = QoSProfile(
        history=HistoryPolicy.KEEP_LAST, depth=args.qos_depth,
        reliability=ReliabilityPolicy[args.qos_reliability.upper()],
        durability=DurabilityPolicy[args.qos_durability.upper()])
    pub = node.create_publisher(msg_class, args.topic, qos)
    need = args.wait_matching_subscriptions
    need = (1 if times else 0) if need is None else need
    deadline = time.monotonic() + args.timeout
    while pub.get_subscription_count() < need:
        if time.monotonic() >= deadline:
            raise RosToolError(f"{pub.get_subscription_count()} of {need} subscriptions of "
                               f"{args.topic} matched within {args.timeout:g} s (is the "
                               "subscriber running, with a QoS this one meets? "
                               "`topofold topic info -v` shows both)")
        rclpy.spin_once(node, timeout_sec=0.05)
    print(f"publisher: beginning loop ({what})", flush=True)
    sent = 0
    period = 1.0 / args.rate
    next_t = time.monotonic()
    while rclpy.ok() and (not times or sent < times):
        pub.publish(msg)
        sent += 1
        print(f"publishing #{sent}", flush=True)
        if times and sent >= times:
            break
        next_t += period
        while time.monotonic() < next_t:
            rclpy.spin_once(node, timeout_sec=max(0.0, next_t - time.monotonic()))
    # a reliable message is delivered before the publisher goes
    if qos.reliability == ReliabilityPolicy.RELIABLE and pub.get_subscription_count() and \
            not pub.wait_for_all_acked(rclpy.duration.Duration(seconds=args.timeout)):
        raise RosToolError(f"the subscriptions of {args.topic} did not acknowledge every "
                           f"message within {args.timeout:g} s; some may be lost")
    return 0
