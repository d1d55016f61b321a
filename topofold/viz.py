"""Live visualisation in the Foxglove app: the core of ``topofold.ros.foxglove_bridge``.

``FoxgloveSink`` holds a Foxglove WebSocket server (``foxglove-sdk``) and one channel per
topic, and knows nothing of ROS: CDR channels carry a ROS type's ``ros2msg`` definition (as
Foxglove reads ROS 2 bags), JSON channels a msgs_json message's JSON Schema, bundled into one
document (``msgs_json.bundled_schema``) so that Foxglove can offer its fields.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass

from msgs_json import DecodeError, bundled_schema, check
from topofold.errors import TopofoldError


class VizError(TopofoldError):
    """The Foxglove server cannot start; the message says why and what to do."""


@dataclass(frozen=True)
class FoxgloveBridgeConfig:
    host: str = "127.0.0.1"  # 0.0.0.0 to let other machines connect
    port: int = 8765  # 0: any free port (logged)
    topics: str = ""  # comma-separated; empty: every topic the graph shows
    exclude: str = ""  # a regex of whole topic names to leave out
    json_payloads: bool = True  # msgs_json payloads as JSON channels (False: raw String)
    discovery_period_s: float = 1.0
    max_rate_hz: float = 0.0  # the most messages per second forwarded per topic (0: all)

    def __post_init__(self) -> None:
        if not 0 <= self.port <= 65535:
            raise ValueError(f"port {self.port} is not a TCP port (0..65535)")
        if not self.discovery_period_s > 0:
            raise ValueError(f"discovery_period_s must be > 0, got {self.discovery_period_s}")
        if self.max_rate_hz < 0:
            raise ValueError(f"max_rate_hz must be >= 0, got {self.max_rate_hz}")
        try:
            re.compile(self.exclude)
        except re.error as err:
            raise ValueError(f"exclude {self.exclude!r} is not a regex: {err}") from err

    def wants(self, topic: str) -> bool:
        """Whether ``topic`` is forwarded: named (or no names given) and not excluded."""
        named = [t.strip() for t in self.topics.split(",") if t.strip()]
        if named and topic not in named:
            return False
        return not (self.exclude and re.fullmatch(self.exclude, topic))


def payload_schema(text: str) -> str | None:
    """The msgs_json schema ``text`` validates against (``topofold/TopoGraph``), else None.
    The bridge forwards payloads, so they are checked, not built (``msgs_json.check``)."""
    try:
        return check(text).SCHEMA
    except DecodeError:
        return None


class RateGate:
    """At most ``hz`` messages per second (0: every one), by the times given."""

    def __init__(self, hz: float) -> None:
        self.period_s = 1.0 / hz if hz > 0 else 0.0
        self._next = float("-inf")

    def admit(self, t_s: float) -> bool:
        if t_s < self._next:
            return False
        self._next = t_s + self.period_s
        return True


class FoxgloveSink:
    """A Foxglove WebSocket server and one channel per topic."""

    def __init__(self, host: str = "127.0.0.1", port: int = 8765,
                 name: str = "topofold") -> None:
        import foxglove

        self._fg = foxglove
        try:
            self.server = foxglove.start_server(
                name=name, host=host, port=port,
                capabilities=[foxglove.Capability.Time, foxglove.Capability.ConnectionGraph])
        except RuntimeError as err:  # the port is taken, or the host is not this machine's
            raise VizError(f"cannot serve Foxglove on {host}:{port}: {err} (another bridge "
                           f"on that port? choose another: -p foxglove_bridge.port:=N, or "
                           f"fold --foxglove N)") from err
        self.channels: dict[str, object] = {}

    @property
    def port(self) -> int:
        return int(self.server.port)

    def open_cdr(self, topic: str, msg_type: str, definition: str) -> None:
        """A channel of CDR messages of ``msg_type`` (``pkg/msg/Type``) whose ``ros2msg``
        definition (with its dependencies) is ``definition``."""
        schema = self._fg.Schema(name=msg_type, encoding="ros2msg", data=definition.encode())
        self.channels[topic] = self._fg.Channel(topic, schema=schema, message_encoding="cdr")

    def open_json(self, topic: str, schema_name: str) -> None:
        """A channel of JSON messages of the msgs_json message ``schema_name``."""
        schema = self._fg.Schema(name=schema_name, encoding="jsonschema",
                                 data=json.dumps(bundled_schema(schema_name)).encode())
        self.channels[topic] = self._fg.Channel(topic, schema=schema, message_encoding="json")

    def log(self, topic: str, payload: bytes | str, log_time_ns: int) -> None:
        self.channels[topic].log(payload, log_time=log_time_ns)

    def time(self, ns: int) -> None:
        self.server.broadcast_time(ns)

    def graph(self, publishers: dict[str, list[str]], subscribers: dict[str, list[str]]
              ) -> None:
        """Which nodes publish and subscribe each topic, for Foxglove's Topic Graph."""
        g = self._fg.ConnectionGraph()
        for topic, ids in publishers.items():
            g.set_published_topic(topic, sorted(ids))
        for topic, ids in subscribers.items():
            g.set_subscribed_topic(topic, sorted(ids))
        self.server.publish_connection_graph(g)

    def close(self) -> None:
        for ch in self.channels.values():
            ch.close()
        self.server.stop()
