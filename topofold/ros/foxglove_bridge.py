"""foxglove_bridge: the live node graph in the Foxglove app (RViz is not on PyPI).

Serves the ROS graph's topics over Foxglove's WebSocket protocol (``topofold.viz``): in
Foxglove, "Open connection", ``ws://localhost:8765``.

- Every topic (or the ``topics`` named, less ``exclude``) is subscribed raw, with a QoS its
  publishers meet, once it has a publisher, and forwarded as it arrived: CDR with the type's
  ``ros2msg`` definition. Images, ``/topofold/markers`` and the joint states show in
  Foxglove's Image, 3D and Plot panels.
- A ``std_msgs/String`` topic whose first message is a msgs_json payload becomes a JSON
  channel of that message's schema, so its fields can be plotted
  (``/topofold/graph.nodes[0].p[0]``); a later payload that does not pass that schema
  (``msgs_json.check``: checked, not built) is dropped and counted, never forwarded as what
  it is not.
- ``/clock`` is the server's time; messages are stamped with the node's clock (sim time
  under ``use_sim_time``, and then nothing is forwarded before the first ``/clock``).
- Which node publishes and subscribes what goes to Foxglove's Topic Graph panel.

Counts go to ``/diagnostics`` every second.
"""

from __future__ import annotations

import sys
import time

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rclpy.node import Node
from rclpy.serialization import deserialize_message
from std_msgs.msg import String

from topofold.bag.msgdefs import message_definition
from topofold.ros.common import (
    JSON_TYPE,
    declare_config,
    matching_qos,
    qualified_name,
    resolve_msg_type,
    run_node,
)
from topofold.viz import FoxgloveBridgeConfig, FoxgloveSink, RateGate, VizError, payload_schema

NODE_NAME = "foxglove_bridge"
CLOCK_TOPIC = "/clock"


class FoxgloveBridge(Node):
    """Thin ROS shell over :class:`~topofold.viz.FoxgloveSink`."""

    def __init__(self) -> None:
        super().__init__(NODE_NAME)
        self.cfg = cfg = declare_config(self, FoxgloveBridgeConfig)
        self.sink = FoxgloveSink(cfg.host, cfg.port)
        self._types: dict[str, str] = {}  # subscribed topic -> type
        self._definitions: dict[str, str] = {}  # topic -> its type's ros2msg definition
        self._kind: dict[str, str] = {}  # topic -> "cdr" | schema name, once decided
        self._gates: dict[str, RateGate] = {}
        self._subs = []
        self._sim_time = bool(self.get_parameter("use_sim_time").value)
        self._counts = {"forwarded": 0, "dropped_invalid": 0, "dropped_rate": 0,
                        "dropped_before_clock": 0, "topics": 0}
        self._last_reason = ""
        self._noted: set[str] = set()
        self._diag_pub = self.create_publisher(DiagnosticArray, "/diagnostics", 10)
        self.create_timer(cfg.discovery_period_s, self._discover)
        self.create_timer(1.0, self._publish_diagnostics)
        self.get_logger().info(f"Foxglove: open ws://{cfg.host}:{self.sink.port} in the app "
                               "(Open connection, Foxglove WebSocket)")

    # --- discovery -----------------------------------------------------------------------

    def _discover(self) -> None:
        publishers: dict[str, list[str]] = {}
        subscribers: dict[str, list[str]] = {}
        for topic, types in self.get_topic_names_and_types():
            pubs = self.get_publishers_info_by_topic(topic)
            subs = [i for i in self.get_subscriptions_info_by_topic(topic)
                    if i.node_name != self.get_name()]
            publishers[topic] = [qualified_name(i.node_name, i.node_namespace) for i in pubs]
            subscribers[topic] = [qualified_name(i.node_name, i.node_namespace) for i in subs]
            if topic in self._types or not pubs or not self.cfg.wants(topic):
                continue
            if len(types) != 1:
                self._note(f"{topic} is published with several types {types}; not forwarded")
                continue
            self._subscribe(topic, types[0])
        self.sink.graph(publishers, subscribers)

    def _subscribe(self, topic: str, msg_type: str) -> None:
        try:
            msg_class = resolve_msg_type(msg_type)
            definition = message_definition(msg_type)
        except Exception as err:  # a type this environment lacks: say so, go on
            self._note(f"{topic}: {err}; not forwarded")
            self._types[topic] = msg_type
            return
        self._types[topic] = msg_type
        self._gates[topic] = RateGate(self.cfg.max_rate_hz)
        if not (msg_type == JSON_TYPE and self.cfg.json_payloads):
            self.sink.open_cdr(topic, msg_type, definition)
            self._kind[topic] = "cdr"
        self._definitions[topic] = definition
        self._subs.append(self.create_subscription(
            msg_class, topic, lambda raw, t=topic: self._on_raw(t, raw),
            matching_qos(self, topic), raw=True))
        self._counts["topics"] += 1

    # --- forwarding ----------------------------------------------------------------------

    def _stamp_ns(self) -> int | None:
        now = self.get_clock().now().nanoseconds
        if self._sim_time:
            return now or None
        return now or time.time_ns()

    def _on_raw(self, topic: str, raw: bytes) -> None:
        if topic == CLOCK_TOPIC and self._types.get(topic) == "rosgraph_msgs/msg/Clock":
            self._on_clock(raw)
        stamp = self._stamp_ns()
        if stamp is None:
            self._counts["dropped_before_clock"] += 1
            if self._counts["dropped_before_clock"] == 100:
                self._note("use_sim_time is set and no /clock has come: nothing is forwarded "
                           "(a graph without the sim: -p foxglove_bridge.use_sim_time:=false)")
            return
        if not self._gates[topic].admit(time.monotonic()):
            self._counts["dropped_rate"] += 1
            return
        payload: bytes | str = raw
        if self._kind.get(topic) != "cdr":  # a String topic of JSON payloads, or undecided
            text = deserialize_message(raw, String).data
            schema = payload_schema(text)
            if topic not in self._kind:
                self._open(topic, schema)
            if self._kind[topic] != "cdr":
                if schema != self._kind[topic]:
                    self._counts["dropped_invalid"] += 1
                    self._note(f"{topic}: a payload that is not a valid {self._kind[topic]}")
                    return
                payload = text
        self.sink.log(topic, payload, stamp)
        self._counts["forwarded"] += 1

    def _open(self, topic: str, schema: str | None) -> None:
        if schema is None:  # not ours: the String as it is
            self.sink.open_cdr(topic, JSON_TYPE, self._definitions[topic])
            self._kind[topic] = "cdr"
        else:
            self.sink.open_json(topic, schema)
            self._kind[topic] = schema

    def _on_clock(self, raw: bytes) -> None:
        from rosgraph_msgs.msg import Clock

        c = deserialize_message(raw, Clock).clock
        self.sink.time(int(c.sec) * 1_000_000_000 + int(c.nanosec))

    # --- reporting -----------------------------------------------------------------------

    def _note(self, reason: str) -> None:
        """Log each distinct reason once (the counts go on in /diagnostics)."""
        self._last_reason = reason
        if reason not in self._noted:
            self._noted.add(reason)
            self.get_logger().warning(reason)

    def _publish_diagnostics(self) -> None:
        status = DiagnosticStatus(name=NODE_NAME, hardware_id="topofold",
                                  level=DiagnosticStatus.OK if not self._last_reason
                                  else DiagnosticStatus.WARN,
                                  message=self._last_reason or "ok")
        status.values = [KeyValue(key=k, value=str(v)) for k, v in self._counts.items()]
        status.values.append(KeyValue(key="port", value=str(self.sink.port)))
        msg = DiagnosticArray(status=[status])
        msg.header.stamp = self.get_clock().now().to_msg()
        self._diag_pub.publish(msg)

    def destroy_node(self) -> None:
        self.sink.close()
        super().destroy_node()


def main(args: list[str] | None = None) -> None:
    try:
        run_node(FoxgloveBridge, args)
    except (VizError, ValueError) as err:  # a port taken, a bad parameter: one line, exit 1
        print(f"[foxglove_bridge] error: {err}", file=sys.stderr, flush=True)
        sys.exit(1)


if __name__ == "__main__":
    main()
