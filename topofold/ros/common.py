"""rclpy helpers shared by topic, bag and launch tools: type lookup, QoS matching, introspection.

Message types are named as in ``ros2 topic`` (``sensor_msgs/msg/Image``).
"""

from __future__ import annotations

import gc
import importlib
import os
import signal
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

# Without a daemon, the tools discover the graph themselves. DDS discovery takes 0.3-2 s here
# and up to one announcement period (~3 s) when the first announcements are missed, so a
# listing answers once another node is known and what it lists has been unchanged for
# DISCOVERY_SETTLE_S (and at least DISCOVERY_MIN_S passed), or after its --wait seconds.
DISCOVERY_MIN_S = 1.0
DISCOVERY_SETTLE_S = 0.5
DISCOVERY_MAX_S = 5.0
# Nodes whose names start with this are hidden from listings (rclpy's and ros2cli's rule);
# the tools' own nodes carry it.
HIDDEN_PREFIX = "_"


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


def tool_node_name(command: str) -> str:
    """A name for a tool's own node: hidden (``HIDDEN_PREFIX``), and unique enough for two
    tools started at once."""
    return f"{HIDDEN_PREFIX}topofold_{command}_{os.getpid()}_{int(time.time() * 1000) % 100000}"


def qualified_name(name: str, namespace: str) -> str:
    """``/ns/name`` (``/name`` in the root namespace)."""
    return f"{namespace.rstrip('/')}/{name}"


def is_hidden(qualified: str) -> bool:
    return qualified.rsplit("/", 1)[-1].startswith(HIDDEN_PREFIX)


# A node seen this long without any endpoint is taken to have none (a bag recorder before its
# first subscription: no /rosout, no parameter services)
ENDPOINT_GRACE_S = 2.0


def nodes_without_endpoints(node: Node) -> set[tuple[str, str]]:
    """The (name, namespace) of the nodes ``node`` knows but none of whose publishers and
    subscriptions discovery has brought yet: a node's name comes before its endpoints (every
    rclpy node has some, /rosout at least, unless it turns them off), and a listing made in
    between would miss them."""
    me = (node.get_name(), node.get_namespace())
    waiting = set()
    for name, ns in node.get_node_names_and_namespaces():
        if (name, ns) == me:
            continue
        try:
            if not (node.get_publisher_names_and_types_by_node(name, ns)
                    or node.get_subscriber_names_and_types_by_node(name, ns)):
                waiting.add((name, ns))
        except Exception:  # gone between the two queries
            waiting.add((name, ns))
    return waiting


def settle(node: Node, wait_s: float, snapshot: Callable[[], Any],
           ready: Callable[[Any], bool] = lambda _: True) -> Any:
    """Spin ``node`` until ``snapshot()`` has been unchanged for DISCOVERY_SETTLE_S, at least
    DISCOVERY_MIN_S (at most ``wait_s``) passed, another node is known, every node known has
    shown an endpoint or been seen without one for ENDPOINT_GRACE_S
    (:func:`nodes_without_endpoints`), and ``ready`` holds for it; what it last returned
    (also when ``wait_s`` runs out)."""
    start = time.monotonic()
    deadline = start + max(wait_s, 0.0)
    earliest = start + min(DISCOVERY_MIN_S, wait_s)
    last = snapshot()
    stable_since = start
    bare_since: dict[tuple[str, str], float] = {}
    while time.monotonic() < deadline:
        rclpy.spin_once(node, timeout_sec=0.05)
        now = snapshot()
        t = time.monotonic()
        bare = nodes_without_endpoints(node)
        bare_since = {n: bare_since.get(n, t) for n in bare}
        if now != last:
            last, stable_since = now, t
        elif (t >= earliest and t - stable_since >= DISCOVERY_SETTLE_S
              and len(node.get_node_names()) > 1 and ready(now)
              and all(t - since >= ENDPOINT_GRACE_S for since in bare_since.values())):
            break
    return last


def find_node(node: Node, target: str, timeout_s: float) -> tuple[str, str]:
    """(name, namespace) of the node ``target`` (``/ns/name``, or ``name`` in any namespace)
    once discovery shows it; RosToolError naming the nodes it did find on timeout."""
    want = target if target.startswith("/") else None
    deadline = time.monotonic() + timeout_s
    while True:
        known = node.get_node_names_and_namespaces()
        hits = [(n, ns) for n, ns in known
                if (qualified_name(n, ns) == want if want else n == target)]
        if len(hits) > 1:
            raise RosToolError(f"several nodes are called {target}: "
                               f"{', '.join(sorted(qualified_name(*h) for h in hits))}; "
                               "name one with its namespace")
        if hits:
            return hits[0]
        if time.monotonic() >= deadline:
            seen = sorted(qualified_name(n, ns) for n, ns in known
                          if not n.startswith(HIDDEN_PREFIX))
            raise RosToolError(f"no node {target} appeared within {timeout_s:g} s (nodes seen: "
                               f"{', '.join(seen) or 'none'}; check ROS_DOMAIN_ID)")
        rclpy.spin_once(node, timeout_sec=0.05)


# The exit status of a tool stopped by SIGTERM (`timeout`, a supervisor): 128 + 15, as a
# process killed by it would report.
SIGTERM_EXIT = 143


@contextmanager
def ros_node(name: str, args: list[str] | None = None) -> Iterator[Node]:
    """An initialised context and one node, shut down on exit (Jazzy idiom).

    A signal stops the command quietly. rclpy's handlers shut the context down at once (which
    wakes its waits) and chain to the handler installed before: ours for SIGTERM, which only
    notes it. Whatever the shutdown then raises where the command was (a spin's
    ExternalShutdownException, an RCLError making a timer, pybind's TypeError around a
    callback) ends the command with ``SIGTERM_EXIT`` after SIGTERM, and as Ctrl-C
    (KeyboardInterrupt) after SIGINT; a command whose loop saw the context end returns, and
    after SIGTERM exits with ``SIGTERM_EXIT`` too."""
    terminated: list[int] = []
    previous = signal.signal(signal.SIGTERM, lambda signum, frame: terminated.append(signum))
    try:
        rclpy.init(args=args)
        sys.unraisablehook = _quiet_half_built_futures
        node = None
        try:
            node = Node(name, start_parameter_services=False)
            yield node
            if terminated:
                raise SystemExit(SIGTERM_EXIT)
        except Exception:
            if terminated:
                raise SystemExit(SIGTERM_EXIT) from None
            if not rclpy.ok():  # SIGINT's shutdown
                raise KeyboardInterrupt from None
            raise
        finally:
            if node is not None:
                node.destroy_node()
            rclpy.try_shutdown()
    finally:
        signal.signal(signal.SIGTERM, previous)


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
        return {field: (getattr(msg, field)[0] if kind in ("octet", "byte", "uint8") and
                        isinstance(getattr(msg, field), bytes | bytearray) and
                        len(getattr(msg, field)) == 1  # one byte: a number, not a list
                        else message_to_plain(getattr(msg, field), truncate))
                for field, kind in msg.get_fields_and_field_types().items()}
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
    return the instance built from the parameters' values.

    The node reads them once, at startup, so they are declared read-only: a ``topofold param
    set`` on a running node is refused with the reason, rather than accepted and ignored."""
    from dataclasses import fields

    from rcl_interfaces.msg import ParameterDescriptor
    from rclpy.exceptions import InvalidParameterTypeException

    defaults = config_type()
    name = node.get_name()
    for f in fields(config_type):
        try:
            node.declare_parameter(f.name, getattr(defaults, f.name), ParameterDescriptor(
                description=(f"{config_type.__name__}.{f.name}, read at startup: relaunch "
                             f"with -p {name}.{f.name}:=VALUE to change it"),
                read_only=True))
        except InvalidParameterTypeException as err:
            default = getattr(defaults, f.name)
            raise TopofoldError(
                f"parameter {name}.{f.name}: {err.args[0] if err.args else err}; give it as "
                f"its default is written ({default!r}: a float with a decimal point, as 30.0, "
                f"and a list of floats as [0.0, -0.3, 0.0])") from None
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


def _interrupt(signum, frame) -> None:
    raise KeyboardInterrupt


def _run_on_interrupt(on_interrupt: Callable[[Node], None] | None, node: Node | None) -> None:
    if on_interrupt is None or node is None or not rclpy.ok():
        return
    try:
        on_interrupt(node)
    except KeyboardInterrupt:  # a second Ctrl-C: stop now
        pass
    except Exception as err:  # noqa: BLE001 - the first error is the one to report
        print(f"{node.get_name()}: stopping after an error, and that failed too: {err!r}",
              file=sys.stderr, flush=True)


def run_node(make_node: Callable[[], Node], args: list[str] | None = None,
             finished: Callable[[Node], Future] | None = None,
             on_interrupt: Callable[[Node], None] | None = None) -> None:
    """The Jazzy ``main()`` idiom, once: init, build the node, spin (until ``finished(node)``
    completes when given), stop quietly on Ctrl-C or an external shutdown, destroy the node
    and ``rclpy.try_shutdown()``. A TopofoldError (a parameter the node cannot take) exits 2
    with its message.

    ``on_interrupt(node)`` runs on Ctrl-C or SIGTERM while the node can still publish (the
    controller brakes the arm to rest): rclpy's own signal handlers, which shut the context
    down at once, are then not installed, and both signals raise KeyboardInterrupt. It also
    runs when a callback raises (a bug in a tick must not leave the arm at its last command),
    before the exception goes on to exit the process with its traceback."""
    from rclpy.signals import SignalHandlerOptions

    if on_interrupt is None:
        rclpy.init(args=args)
    else:
        rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
        signal.signal(signal.SIGINT, _interrupt)
        signal.signal(signal.SIGTERM, _interrupt)
    sys.unraisablehook = _quiet_half_built_futures
    node = None
    try:
        node = make_node()
        # What the node built (modules, models, the kinematics) is never garbage: freezing it
        # keeps the collector's full passes from walking it mid-spin (a 70-126 ms pause of the
        # controller's servo in session 39's dry run of the cell).
        gc.freeze()
        if finished is None:
            rclpy.spin(node)
        else:
            rclpy.spin_until_future_complete(node, finished(node))
    except KeyboardInterrupt:
        _run_on_interrupt(on_interrupt, node)
    except ExternalShutdownException:
        pass
    except TopofoldError as err:  # a setting the node cannot take: said, without a traceback
        _run_on_interrupt(on_interrupt, node)  # (raised mid-spin: the node stops as on Ctrl-C)
        print(f"{getattr(make_node, '__name__', 'node')}: error: {err}", file=sys.stderr,
              flush=True)
        raise SystemExit(2) from None
    except Exception:  # a callback crashed: stop as on Ctrl-C (the arm braked), then the trace
        _run_on_interrupt(on_interrupt, node)
        raise
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
