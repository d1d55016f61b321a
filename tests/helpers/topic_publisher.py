"""Test helper: publish the example TopoGraph (JSON in std_msgs/String), a std_msgs/Float64 or
the Panda's JointState at a fixed rate until killed, reliable (default) or best effort.
Usage: topic_publisher.py TOPIC RATE_HZ {graph,float,text,joints} [best_effort] (text: "hello
N"; joints: JOINT_Q below, its names in reverse order, the fingers among them)."""

from __future__ import annotations

import dataclasses
import sys

import rclpy
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.qos import QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64, String

from msgs_json import encode
from msgs_json.examples import flat_jacket_graph

JOINT_Q = (0.11, 0.22, -0.33, -2.04, 0.05, 2.16, 0.77)  # panda_joint1..7


class TopicPublisher(Node):
    def __init__(self, topic: str, rate_hz: float, kind: str, best_effort: bool = False) -> None:
        super().__init__("topic_publisher")
        self._kind = kind
        self._seq = 0
        self._graph = flat_jacket_graph()
        msg_type = {"float": Float64, "joints": JointState}.get(kind, String)
        qos = QoSProfile(depth=10, reliability=ReliabilityPolicy.BEST_EFFORT if best_effort
                         else ReliabilityPolicy.RELIABLE)
        self._pub = self.create_publisher(msg_type, topic, qos)
        self._timer = self.create_timer(1.0 / rate_hz, self._tick)

    def _tick(self) -> None:
        if self._kind == "graph":
            g = dataclasses.replace(self._graph, seq=self._seq)
            self._pub.publish(String(data=encode(g)))
        elif self._kind == "joints":
            names = [f"panda_joint{i}" for i in range(7, 0, -1)]
            self._pub.publish(JointState(
                name=["panda_finger_joint1", *names, "panda_finger_joint2"],
                position=[0.04, *JOINT_Q[::-1], 0.04]))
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
