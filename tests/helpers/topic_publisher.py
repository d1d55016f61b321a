"""Test helper: publish the example TopoGraph (JSON in std_msgs/String) or a std_msgs/Float64
at a fixed rate until killed, reliable (default) or best effort.
Usage: topic_publisher.py TOPIC RATE_HZ {graph,float,text} [best_effort] (text: "hello N")."""

from __future__ import annotations

import dataclasses
import sys

import rclpy
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.qos import QoSProfile, ReliabilityPolicy
from std_msgs.msg import Float64, String

from msgs_json import encode
from msgs_json.examples import flat_jacket_graph


class TopicPublisher(Node):
    def __init__(self, topic: str, rate_hz: float, kind: str, best_effort: bool = False) -> None:
        super().__init__("topic_publisher")
        self._kind = kind
        self._seq = 0
        self._graph = flat_jacket_graph()
        msg_type = Float64 if kind == "float" else String
        qos = QoSProfile(depth=10, reliability=ReliabilityPolicy.BEST_EFFORT if best_effort
                         else ReliabilityPolicy.RELIABLE)
        self._pub = self.create_publisher(msg_type, topic, qos)
        self._timer = self.create_timer(1.0 / rate_hz, self._tick)

    def _tick(self) -> None:
        if self._kind == "graph":
            g = dataclasses.replace(self._graph, seq=self._seq)
            self._pub.publish(String(data=encode(g)))
        elif self._kind == "text":
            self._pub.publish(String(data=f"hello {self._seq}"))
        else:
            self._pub.publish(Float64(data=float(self._seq)))
        self._seq += 1


def main() -> None:
    topic, rate, kind = sys.argv[1], float(sys.argv[2]), sys.argv[3]
    best_effort = sys.argv[4:] == ["best_effort"]
    rclpy.init()
    node = TopicPublisher(topic, rate, kind, best_effort)
    try:
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        node.destroy_node()
        rclpy.try_shutdown()


if __name__ == "__main__":
    main()
