"""Demo listener: logs every ``std_msgs/String`` heard on ``chatter`` (like demo_nodes_py).

Parameter ``exit_after`` (int): messages to hear before exiting 0; 0 = forever.
"""

from __future__ import annotations

from rcl_interfaces.msg import ParameterDescriptor
from rclpy.node import Node
from rclpy.task import Future
from std_msgs.msg import String

from topofold.ros.common import run_node


class Listener(Node):
    """Logs ``heard: TEXT`` per message; ``finished`` completes after ``exit_after``."""

    def __init__(self, node_name: str = "listener") -> None:
        super().__init__(node_name)
        self.declare_parameter("exit_after", 0, ParameterDescriptor(
            description="messages to hear before exiting; 0 = forever"))
        self.exit_after = int(self.get_parameter("exit_after").value)
        if self.exit_after < 0:
            raise ValueError(f"exit_after must be >= 0, got {self.exit_after}")
        self.finished = Future()
        self._heard = 0

        self._subscription = self.create_subscription(String, "chatter", self._on_message, 10)

    def _on_message(self, msg: String) -> None:
        self._heard += 1
        self.get_logger().info(f"heard: {msg.data}")
        if self.exit_after and self._heard >= self.exit_after and not self.finished.done():
            self.finished.set_result(self._heard)


def main(args: list[str] | None = None) -> None:
    """Run the listener until ``exit_after`` messages, Ctrl-C or an external shutdown."""
    run_node(Listener, args, finished=lambda node: node.finished)


if __name__ == "__main__":
    main()
