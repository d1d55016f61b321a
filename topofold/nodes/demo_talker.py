"""Demo talker: publishes ``std_msgs/String`` on ``chatter`` at ``rate_hz`` (like demo_nodes_py).

Parameters: ``rate_hz`` (float, Hz, > 0; an integer such as ``20`` is accepted) and ``count``
(messages to publish before exiting 0; 0 = forever). Used by ``ros_ws/launch/talk_listen.yaml``.
"""

from __future__ import annotations

from dataclasses import dataclass

from rcl_interfaces.msg import ParameterDescriptor
from rclpy.node import Node
from rclpy.task import Future
from std_msgs.msg import String

from topofold.ros.common import run_node


@dataclass(frozen=True)
class TalkerConfig:
    """What the talker publishes and how often."""

    rate_hz: float = 2.0
    count: int = 0  # messages before exiting; 0 = forever

    def __post_init__(self) -> None:
        if not self.rate_hz > 0.0:
            raise ValueError(f"rate_hz must be > 0, got {self.rate_hz}")
        if self.count < 0:
            raise ValueError(f"count must be >= 0, got {self.count}")


class Talker(Node):
    """Publishes ``hello world: N`` on ``chatter``; ``finished`` completes after ``count``."""

    def __init__(self, node_name: str = "talker") -> None:
        super().__init__(node_name)
        defaults = TalkerConfig()
        # dynamic typing so that `-p talker.rate_hz:=20` (an integer literal) is accepted
        self.declare_parameter("rate_hz", defaults.rate_hz, ParameterDescriptor(
            description="publishing rate in Hz", dynamic_typing=True))
        self.declare_parameter("count", defaults.count, ParameterDescriptor(
            description="messages to publish before exiting; 0 = forever"))
        self.config = TalkerConfig(
            rate_hz=float(self.get_parameter("rate_hz").value),
            count=int(self.get_parameter("count").value))
        self.finished = Future()
        self._sent = 0

        self._publisher = self.create_publisher(String, "chatter", 10)

        self._timer = self.create_timer(1.0 / self.config.rate_hz, self._on_timer)
        self.get_logger().info(
            f"publishing on {self._publisher.topic_name} at rate_hz={self.config.rate_hz:g} "
            f"(count={self.config.count})")

    def _on_timer(self) -> None:
        self._sent += 1
        msg = String(data=f"hello world: {self._sent}")
        self._publisher.publish(msg)
        self.get_logger().info(f"publishing: {msg.data}")
        if self.config.count and self._sent >= self.config.count:
            self._timer.cancel()
            self.finished.set_result(self._sent)


def main(args: list[str] | None = None) -> None:
    """Run the talker until ``count`` messages are sent, Ctrl-C or an external shutdown."""
    run_node(Talker, args, finished=lambda node: node.finished)


if __name__ == "__main__":
    main()
