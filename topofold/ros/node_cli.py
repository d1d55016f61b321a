"""``topofold node list | info``: the ``ros2 node`` verbs over real DDS.

``list`` prints every node on the graph (the tools' own nodes are hidden, as ros2's are;
``-a`` shows them); ``info`` a node's publishers, subscribers, service servers and clients,
with their types.
"""

from __future__ import annotations

import argparse

from rclpy.node import Node

from topofold.ros.common import (
    DISCOVERY_MAX_S,
    find_node,
    is_hidden,
    qualified_name,
    ros_node,
    settle,
    tool_node_name,
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    verbs = parser.add_subparsers(dest="verb", metavar="VERB", required=True)
    p = verbs.add_parser("list", help="nodes on the graph")
    p.add_argument("-a", "--all", action="store_true",
                   help="also hidden nodes (names starting with _, such as the tools' own)")
    p.add_argument("-c", "--count-nodes", action="store_true", help="print the count only")
    p.add_argument("--wait", type=float, default=DISCOVERY_MAX_S,
                   help="longest discovery wait, seconds (default %(default)s)")

    p = verbs.add_parser("info", help="a node's publishers, subscribers and services")
    p.add_argument("node", help="/namespace/name, or a name")
    p.add_argument("--wait", type=float, default=DISCOVERY_MAX_S,
                   help="longest wait for the node and its endpoints, seconds "
                        "(default %(default)s)")


def run(args: argparse.Namespace) -> int:
    verb = {"list": _list, "info": _info}[args.verb]
    with ros_node(tool_node_name(f"node_{args.verb}")) as node:
        try:
            return verb(node, args)
        except KeyboardInterrupt:
            return 0


def node_names(node: Node, include_hidden: bool) -> list[str]:
    """The fully qualified names of the nodes ``node`` knows, sorted, itself left out."""
    me = node.get_fully_qualified_name()
    names = {qualified_name(n, ns) for n, ns in node.get_node_names_and_namespaces()}
    return sorted(n for n in names - {me} if include_hidden or not is_hidden(n))


def _list(node: Node, args: argparse.Namespace) -> int:
    names = settle(node, args.wait, lambda: node_names(node, args.all))
    if args.count_nodes:
        print(len(names))
    else:
        for name in names:
            print(name)
    return 0


SECTIONS = (
    ("Subscribers", "get_subscriber_names_and_types_by_node"),
    ("Publishers", "get_publisher_names_and_types_by_node"),
    ("Service Servers", "get_service_names_and_types_by_node"),
    ("Service Clients", "get_client_names_and_types_by_node"),
)


def node_endpoints(node: Node, name: str, namespace: str) -> dict[str, list[tuple[str, str]]]:
    """Section title -> sorted (endpoint name, types) of the node ``namespace``/``name``."""
    out = {}
    for title, method in SECTIONS:
        try:
            found = getattr(node, method)(name, namespace)
        except Exception:  # the node left the graph between two queries
            found = []
        out[title] = sorted((topic, ", ".join(types)) for topic, types in found)
    return out


def info_text(qualified: str, endpoints: dict[str, list[tuple[str, str]]]) -> str:
    """``ros2 node info``'s layout."""
    lines = [qualified]
    for title, items in endpoints.items():
        lines.append(f"  {title}:")
        lines.extend(f"    {topic}: {types}" for topic, types in items)
    return "\n".join(lines)


def _info(node: Node, args: argparse.Namespace) -> int:
    name, namespace = find_node(node, args.node, args.wait)
    # The node's name is discovered before all of its endpoints: wait until they settle.
    endpoints = settle(node, args.wait, lambda: node_endpoints(node, name, namespace))
    print(info_text(qualified_name(name, namespace), endpoints))
    return 0
