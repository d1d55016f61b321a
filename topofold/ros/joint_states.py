"""Read an arm's ``sensor_msgs/JointState`` on demand (for ``topofold calibrate touch``): the
ROS part of a command whose method is elsewhere, kept here by DESIGN.md section 2's rule."""

from __future__ import annotations

import time
from collections.abc import Iterator
from contextlib import contextmanager

import rclpy
from sensor_msgs.msg import JointState

from topofold.ros.common import ros_node


class JointStateReader:
    """The next joint states of one topic, read when asked (nothing is kept in between)."""

    def __init__(self, node, topic: str) -> None:
        self._node = node
        self.topic = topic

    def read(self, count: int, timeout_s: float) -> list[tuple[list[str], list[float]]]:
        """Up to ``count`` (names, positions) that arrive from now on, within ``timeout_s``."""
        got: list[tuple[list[str], list[float]]] = []
        sub = self._node.create_subscription(
            JointState, self.topic,
            lambda msg: got.append((list(msg.name), [float(v) for v in msg.position])), 10)
        try:
            deadline = time.monotonic() + timeout_s
            while len(got) < count and time.monotonic() < deadline and rclpy.ok():
                rclpy.spin_once(self._node, timeout_sec=0.05)
        finally:
            self._node.destroy_subscription(sub)
        return got[:count]


@contextmanager
def joint_state_reader(topic: str, name: str = "topofold_joint_reader"
                       ) -> Iterator[JointStateReader]:
    with ros_node(name) as node:
        yield JointStateReader(node, topic)
