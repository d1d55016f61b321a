"""rclpy helpers shared by topic, bag and launch tools: type lookup, QoS matching, introspection.

Message types are named as in ``ros2 topic`` (``sensor_msgs/msg/Image``).
"""

from __future__ import annotations

import importlib
import sys
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any

import rclpy
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.task import Future

from topofold.errors import TopofoldError


class RosToolError(TopofoldError):
    """A topic or type the user named cannot be used."""


# JSON payloads of our own messages travel in std_msgs/String on these topic prefixes.
JSON_TYPE = "std_msgs/msg/String"


def resolve_msg_type(type_name: str) -> type:
    """The Python class of ``pkg/msg/Type`` (``pkg/Type`` also accepted)."""
    parts = type_name.split("/")
    if len(parts) == 2:
        parts = [parts[0], "msg", parts[1]]
    if len(parts) != 3 or not all(parts):
        raise RosToolError(f"message type {type_name!r} is not of the form pkg/msg/Type")
    pkg, kind, name = parts
    try:
        module = importlib.import_module(f"{pkg}.{kind}")
        return getattr(module, name)
    except (ImportError, AttributeError) as err:
        raise RosToolError(f"message type {type_name} is not installed in this environment "
                           f"({err}); install its interface package") from err


def type_name_of(msg_class: type) -> str:
    """``pkg/msg/Type`` of a message class."""
    module = msg_class.__module__.split(".")
    return f"{module[0]}/{module[1]}/{msg_class.__name__}"


@contextmanager
def ros_node(name: str, args: list[str] | None = None) -> Iterator[Node]:
    """An initialised context and one node, shut down on exit (Jazzy idiom)."""
    rclpy.init(args=args)
    node = Node(name, start_parameter_services=False)
    try:
        yield node
    finally:
        node.destroy_node()
        rclpy.try_shutdown()


def wait_for_topic_type(node: Node, topic: str, timeout_s: float) -> str:
    """The type of ``topic`` once discovery shows a publisher of it; RosToolError on timeout."""
    deadline = time.monotonic() + timeout_s
    while True:
        types = dict(node.get_topic_names_and_types())
        if topic in types and node.count_publishers(topic) > 0:
            found = types[topic]
            if len(found) > 1:
                raise RosToolError(f"topic {topic} is published with several types {found}")
            return found[0]
        if time.monotonic() >= deadline:
            raise RosToolError(f"no publisher of {topic} appeared within {timeout_s:g} s "
                               f"(check the name with `topofold topic list` and ROS_DOMAIN_ID)")
        rclpy.spin_once(node, timeout_sec=0.05)


def matching_qos(node: Node, topic: str, depth: int = 10) -> QoSProfile:
    """A subscription QoS compatible with every current publisher of ``topic``.

    Reliable only if all publishers are reliable, transient-local only if all are (what
    ``ros2 topic echo`` and ``ros2 bag record`` do).
    """
    infos = node.get_publishers_info_by_topic(topic)
    reliable = bool(infos) and all(
        i.qos_profile.reliability == ReliabilityPolicy.RELIABLE for i in infos)
    latched = bool(infos) and all(
        i.qos_profile.durability == DurabilityPolicy.TRANSIENT_LOCAL for i in infos)
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST, depth=depth,
        reliability=ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT,
        durability=DurabilityPolicy.TRANSIENT_LOCAL if latched else DurabilityPolicy.VOLATILE)


def message_to_plain(msg: Any, truncate: int | None = 128) -> Any:
    """A ROS message as plain Python values (dicts in field order), by introspection.

    Arrays and strings longer than ``truncate`` are cut, as ``ros2 topic echo`` does.
    """
    if hasattr(msg, "get_fields_and_field_types"):
        return {field: message_to_plain(getattr(msg, field), truncate)
                for field in msg.get_fields_and_field_types()}
    if isinstance(msg, bytes | bytearray):
        msg = list(msg)
    if isinstance(msg, str):
        return msg if truncate is None or len(msg) <= truncate else msg[:truncate] + "..."
    if hasattr(msg, "tolist"):
        msg = msg.tolist()
    if isinstance(msg, list | tuple):
        items = [message_to_plain(v, truncate) for v in msg]
        if truncate is not None and len(items) > truncate:
            return [*items[:truncate], "..."]
        return items
    return msg


def declare_config(node: Node, config_type: type) -> Any:
    """Declare one ROS parameter per field of the dataclass ``config_type`` (its defaults) and
    return the instance built from the parameters' values."""
    from dataclasses import fields

    defaults = config_type()
    for f in fields(config_type):
        node.declare_parameter(f.name, getattr(defaults, f.name))
    return config_type(**{f.name: node.get_parameter(f.name).value
                          for f in fields(config_type)})


def stop_process_group(proc, timeout_s: float = 15.0) -> None:
    """SIGINT a child started with ``start_new_session=True`` and its children (what Ctrl-C
    does to ``topofold launch``); SIGKILL them if they do not exit in time."""
    import os
    import signal
    import subprocess

    os.killpg(proc.pid, signal.SIGINT)
    try:
        proc.wait(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(timeout=timeout_s)


class BoundedWait:
    """A node's wait (wall clock, at most ``limit_s``) until nothing it needs is missing;
    when it gives up, it logs once what was still missing."""

    def __init__(self, limit_s: float) -> None:
        self.limit_s = float(limit_s)
        self._since: float | None = None

    def done(self, missing: list[str], logger, give_up: str) -> bool:
        """True once ``missing`` is empty or the wait has run out (``give_up`` is logged, its
        ``{missing}`` and ``{limit}`` filled in)."""
        if not missing:
            return True
        if self._since is None:
            self._since = time.monotonic()
        if time.monotonic() - self._since < self.limit_s:
            return False
        logger.warning(give_up.format(missing=", ".join(missing), limit=f"{self.limit_s:g}"),
                       once=True)
        return True


def _quiet_half_built_futures(unraisable) -> None:
    """``sys.unraisablehook`` for nodes: a Ctrl-C landing inside rclpy's ``Future.__init__``
    (an executor making a task for a callback) leaves a future without ``_exception``, whose
    ``__del__`` then raises AttributeError at exit and prints a traceback for nothing. That
    one is dropped; anything else goes to the default hook."""
    obj = getattr(unraisable, "object", None)
    if isinstance(unraisable.exc_value, AttributeError) and \
            getattr(obj, "__qualname__", "") == "Future.__del__" and \
            getattr(obj, "__module__", "") == "rclpy.task":
        return
    sys.__unraisablehook__(unraisable)


def run_node(make_node: Callable[[], Node], args: list[str] | None = None,
             finished: Callable[[Node], Future] | None = None) -> None:
    """The Jazzy ``main()`` idiom, once: init, build the node, spin (until ``finished(node)``
    completes when given), stop quietly on Ctrl-C or an external shutdown, destroy the node
    and ``rclpy.try_shutdown()``."""
    rclpy.init(args=args)
    sys.unraisablehook = _quiet_half_built_futures
    node = None
    try:
        node = make_node()
        if finished is None:
            rclpy.spin(node)
        else:
            rclpy.spin_until_future_complete(node, finished(node))
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
