"""graph_demo: publishes the synthetic sleeve fold of ``topofold.demo`` on TopoFold's topics.

Publishes ``/topofold/graph`` (TopoGraph JSON) and ``/topofold/fold_status`` (FoldStatus JSON)
at ``rate_hz`` for one fold of ``fold_duration_s`` seconds plus ``hold_s``, then exits 0. With
``wait_for_subscriber_s`` > 0 it first waits (at most that long) until both topics have a
subscriber, so a recorder started beside it sees the whole fold. It exists so the launcher,
topic tools and bags can be run end to end before the sim lands.
"""

from __future__ import annotations

import dataclasses

from rclpy.node import Node
from rclpy.task import Future
from std_msgs.msg import String

from msgs_json import encode
from topofold.demo import DemoConfig, demo_graph, demo_status
from topofold.ros.common import run_node


class GraphDemo(Node):
    """Timer-driven publisher of the synthetic fold; ``finished`` completes at the end."""

    def __init__(self) -> None:
        super().__init__("graph_demo")
        defaults = DemoConfig()
        for field in dataclasses.fields(DemoConfig):
            self.declare_parameter(field.name, getattr(defaults, field.name))
        self.declare_parameter("hold_s", 1.0)
        self.declare_parameter("wait_for_subscriber_s", 0.0)
        self.config = DemoConfig(**{f.name: float(self.get_parameter(f.name).value)
                                    for f in dataclasses.fields(DemoConfig)})
        self._end_s = self.config.fold_duration_s + float(self.get_parameter("hold_s").value)
        self.finished = Future()
        self._seq = 0
        self._wait_until = self.get_clock().now().nanoseconds / 1e9 + float(
            self.get_parameter("wait_for_subscriber_s").value)

        self._graph_pub = self.create_publisher(String, "/topofold/graph", 10)
        self._status_pub = self.create_publisher(String, "/topofold/fold_status", 10)

        self._timer = self.create_timer(1.0 / self.config.rate_hz, self._on_timer)
        self.get_logger().info(f"synthetic sleeve fold at {self.config.rate_hz:g} Hz for "
                               f"{self._end_s:g} s")

    def _on_timer(self) -> None:
        if self._seq == 0 and not self._subscribed():
            return
        t_s = self._seq / self.config.rate_hz
        self._graph_pub.publish(String(data=encode(demo_graph(t_s, self._seq, self.config))))
        self._status_pub.publish(String(data=encode(demo_status(t_s, self._seq, self.config))))
        self._seq += 1
        if t_s >= self._end_s:
            self._timer.cancel()
            self.get_logger().info(f"published {self._seq} graphs; done")
            self.finished.set_result(self._seq)


    def _subscribed(self) -> bool:
        """True once both topics have a subscriber or the wait is over."""
        if self._graph_pub.get_subscription_count() and self._status_pub.get_subscription_count():
            return True
        return self.get_clock().now().nanoseconds / 1e9 >= self._wait_until


def main(args: list[str] | None = None) -> None:
    run_node(GraphDemo, args, finished=lambda node: node.finished)


if __name__ == "__main__":
    main()
