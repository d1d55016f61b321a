"""``topofold param list | get | describe | set | dump``: the ``ros2 param`` verbs, through a
running node's parameter services (``/NODE/list_parameters`` and the others).

TopoFold's nodes read their parameters once, at startup, and declare them read-only
(``topofold.ros.common.declare_config``): ``set`` on one of them is refused with the reason,
and the way to change it is a relaunch with ``-p NODE.NAME:=VALUE``. ``dump`` writes the
standard parameter-file YAML (``/node: {ros__parameters: {...}}``).
"""

from __future__ import annotations

import argparse
import sys
from typing import Any

import rclpy
import yaml
from rcl_interfaces.msg import Parameter, ParameterType, ParameterValue
from rcl_interfaces.srv import DescribeParameters, GetParameters, ListParameters, SetParameters
from rclpy.node import Node
from rclpy.parameter import get_parameter_value, parameter_value_to_python

from topofold.ros.common import (
    DISCOVERY_MAX_S,
    RosToolError,
    find_node,
    qualified_name,
    ros_node,
    tool_node_name,
)

# ParameterType id -> (the word ros2 param get uses, the word describe uses)
TYPE_WORDS = {
    ParameterType.PARAMETER_BOOL: ("Boolean value is", "boolean"),
    ParameterType.PARAMETER_INTEGER: ("Integer value is", "integer"),
    ParameterType.PARAMETER_DOUBLE: ("Double value is", "double"),
    ParameterType.PARAMETER_STRING: ("String value is", "string"),
    ParameterType.PARAMETER_BYTE_ARRAY: ("Byte values are", "byte array"),
    ParameterType.PARAMETER_BOOL_ARRAY: ("Boolean values are", "boolean array"),
    ParameterType.PARAMETER_INTEGER_ARRAY: ("Integer values are", "integer array"),
    ParameterType.PARAMETER_DOUBLE_ARRAY: ("Double values are", "double array"),
    ParameterType.PARAMETER_STRING_ARRAY: ("String values are", "string array"),
}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    verbs = parser.add_subparsers(dest="verb", metavar="VERB", required=True)
    p = verbs.add_parser("list", help="a node's parameter names")
    _node_argument(p)
    p = verbs.add_parser("get", help="a parameter's value")
    _node_argument(p)
    p.add_argument("name")
    p = verbs.add_parser("describe", help="a parameter's type, description and constraints")
    _node_argument(p)
    p.add_argument("name")
    p = verbs.add_parser("set", help="set a parameter (VALUE is YAML, as in -p)",
                         description="Set a parameter of a running node. VALUE is YAML; an "
                                     "integer given for a double parameter is taken as a "
                                     "double. TopoFold's nodes refuse: they read their "
                                     "parameters at startup (relaunch with -p).")
    _node_argument(p)
    p.add_argument("name")
    p.add_argument("value")
    p = verbs.add_parser("dump", help="every parameter as a parameter-file YAML")
    _node_argument(p)


def _node_argument(p: argparse.ArgumentParser) -> None:
    p.add_argument("node", help="/namespace/name, or a name")
    p.add_argument("--timeout", type=float, default=DISCOVERY_MAX_S,
                   help="longest wait for the node and its answer, seconds "
                        "(default %(default)s)")


def run(args: argparse.Namespace) -> int:
    verbs = {"list": _list, "get": _get, "describe": _describe, "set": _set, "dump": _dump}
    with ros_node(tool_node_name(f"param_{args.verb}")) as node:
        try:
            return verbs[args.verb](ParameterClient(node, args.node, args.timeout), args)
        except KeyboardInterrupt:
            return 0


class ParameterClient:
    """Calls to the parameter services of the node ``target``."""

    def __init__(self, node: Node, target: str, timeout_s: float) -> None:
        self.node = node
        self.timeout_s = timeout_s
        self.target = qualified_name(*find_node(node, target, timeout_s))
        self._clients: dict[str, Any] = {}

    def call(self, srv_type: type, service: str, request: Any) -> Any:
        name = f"{self.target}/{service}"
        client = self._clients.get(name) or self.node.create_client(srv_type, name)
        self._clients[name] = client
        if not client.wait_for_service(timeout_sec=self.timeout_s):
            raise RosToolError(f"{self.target} offers no {name} service (a node made with "
                               "start_parameter_services=False, such as a tool's, has none)")
        future = client.call_async(request)
        rclpy.spin_until_future_complete(self.node, future, timeout_sec=self.timeout_s)
        if not future.done():
            raise RosToolError(f"{name} did not answer within {self.timeout_s:g} s")
        return future.result()

    def names(self) -> list[str]:
        return sorted(self.call(ListParameters, "list_parameters",
                                ListParameters.Request()).result.names)

    def values(self, names: list[str]) -> list[ParameterValue]:
        """The values of ``names``; RosToolError for a name the node does not have."""
        values = list(self.call(GetParameters, "get_parameters",
                                GetParameters.Request(names=names)).values)
        # rclpy answers a request with an undeclared name with no values at all; a declared
        # parameter may hold no value (NOT_SET), which is no reason to refuse it
        known = set(self.names()) if len(values) != len(names) or any(
            v.type == ParameterType.PARAMETER_NOT_SET for v in values) else set(names)
        missing = [n for n in names if n not in known]
        if missing:
            raise RosToolError(f"{self.target} has no parameter {', '.join(missing)} "
                               f"(see `topofold param list {self.target}`)")
        return values

    def describe(self, name: str) -> Any:
        self.values([name])  # says so when there is no such parameter
        return self.call(DescribeParameters, "describe_parameters",
                         DescribeParameters.Request(names=[name])).descriptors[0]

    def set(self, name: str, value: ParameterValue) -> tuple[bool, str]:
        request = SetParameters.Request(parameters=[Parameter(name=name, value=value)])
        result = self.call(SetParameters, "set_parameters", request).results[0]
        return bool(result.successful), result.reason


def value_text(value: ParameterValue) -> str:
    """``ros2 param get``'s line for a value."""
    if value.type == ParameterType.PARAMETER_NOT_SET:
        return "Parameter not set."
    words = TYPE_WORDS.get(value.type, ("Value is",))[0]
    return f"{words}: {parameter_value_to_python(value)}"


def parameter_value(text: str, declared: int) -> ParameterValue:
    """The ParameterValue of ``text`` (YAML) for a parameter declared of type ``declared``:
    an integer (or integer list) for a double (array) becomes a double (array); anything
    else keeps the type YAML gives it (the node then checks it)."""
    try:
        value = yaml.safe_load(text)
    except yaml.YAMLError as err:
        raise RosToolError(f"value {text!r} is not YAML: {err}") from err
    number = (int, float)
    if declared == ParameterType.PARAMETER_DOUBLE and isinstance(value, number) \
            and not isinstance(value, bool):
        return ParameterValue(type=declared, double_value=float(value))
    if declared == ParameterType.PARAMETER_STRING and not isinstance(value, list | dict):
        # a string parameter takes the text as given ("5", "true" and "" included)
        return ParameterValue(type=declared, string_value=value if isinstance(value, str)
                              else text)
    arrays = {ParameterType.PARAMETER_BOOL_ARRAY: ("bool_array_value", bool),
              ParameterType.PARAMETER_INTEGER_ARRAY: ("integer_array_value", int),
              ParameterType.PARAMETER_DOUBLE_ARRAY: ("double_array_value", float),
              ParameterType.PARAMETER_STRING_ARRAY: ("string_array_value", str)}
    if isinstance(value, list) and declared in arrays:
        field, kind = arrays[declared]
        if kind is float and all(isinstance(v, number) and not isinstance(v, bool)
                                 for v in value):
            return ParameterValue(type=declared, double_array_value=[float(v) for v in value])
        if all(type(v) is kind for v in value):  # an empty list included
            return ParameterValue(type=declared, **{field: value})
    if isinstance(value, dict):  # no parameter type holds a mapping: the node refuses it
        return ParameterValue(type=ParameterType.PARAMETER_STRING, string_value=text)
    return get_parameter_value(text)  # the type YAML gives it, as ros2 param does


def _list(client: ParameterClient, args: argparse.Namespace) -> int:
    print(f"{client.target}:")
    for name in client.names():
        print(f"  {name}")
    return 0


def _get(client: ParameterClient, args: argparse.Namespace) -> int:
    print(value_text(client.values([args.name])[0]))
    return 0


def _describe(client: ParameterClient, args: argparse.Namespace) -> int:
    d = client.describe(args.name)
    lines = [f"Parameter name: {args.name}",
             f"  Type: {TYPE_WORDS.get(d.type, ('', 'not set'))[1]}"]
    if d.description:
        lines.append(f"  Description: {d.description}")
    lines.append(f"  Read only: {bool(d.read_only)}")
    lines.append(f"  Dynamic typing: {bool(d.dynamic_typing)}")
    if d.additional_constraints:
        lines.append(f"  Additional constraints: {d.additional_constraints}")
    for r in d.floating_point_range:
        lines.append(f"  Min value: {r.from_value}, max value: {r.to_value}, step: {r.step}")
    for r in d.integer_range:
        lines.append(f"  Min value: {r.from_value}, max value: {r.to_value}, step: {r.step}")
    print("\n".join(lines))
    return 0


def _set(client: ParameterClient, args: argparse.Namespace) -> int:
    declared = client.values([args.name])[0].type
    ok, reason = client.set(args.name, parameter_value(args.value, declared))
    if ok:
        print("Set parameter successful")
        return 0
    print(f"Setting parameter failed: {reason or 'the node gave no reason'}", file=sys.stderr)
    return 1


def _plain(value: Any) -> Any:
    """Arrays (rclpy gives array.array for numbers) as lists, for YAML."""
    return value if isinstance(value, bool | int | float | str) else list(value)


def _dump(client: ParameterClient, args: argparse.Namespace) -> int:
    names = client.names()
    values = client.values(names) if names else []
    params = {n: _plain(parameter_value_to_python(v))
              for n, v in zip(names, values, strict=True)}
    print(yaml.safe_dump({client.target: {"ros__parameters": params}}, sort_keys=False,
                         default_flow_style=False).rstrip())
    return 0
