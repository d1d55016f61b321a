"""command_guard node: the deadman between the controller and the arm's velocity controller
(``topofold_control.command_guard``; the cell profile puts it there).

Subscribes ``input_topic`` (``/topofold/velocity_commands``, the controller's joint velocities)
and ``/joint_states``; publishes ``output_topic`` (``/velocity_controller/commands``, what a
JointGroupVelocityController takes) and ``/diagnostics``. A valid command is forwarded at once,
within the Panda's limits; with no command for ``timeout_s`` (a controller that crashed, was
killed or hangs) it brakes the arm to rest at the Panda's acceleration limits, on a timer of
``tick_s``. On Ctrl-C or SIGTERM it brakes from the last command before it exits.

Parameters: ``input_topic``, ``output_topic``, ``timeout_s`` (0.25), ``tick_s`` (0.01),
``period_s`` (1/30, the controller's period), ``max_state_age_s`` (0.2).
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, fields

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rclpy.node import Node
from rclpy.qos import QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray

from topofold.errors import TopofoldError
from topofold.ros.common import declare_config, run_node
from topofold_control.command_guard import CommandGuard, GuardConfig
from topofold_sim import panda


@dataclass(frozen=True)
class CommandGuardNodeConfig:
    input_topic: str = "/topofold/velocity_commands"
    output_topic: str = "/velocity_controller/commands"
    timeout_s: float = GuardConfig.timeout_s
    tick_s: float = GuardConfig.tick_s
    period_s: float = GuardConfig.period_s
    max_state_age_s: float = GuardConfig.max_state_age_s


class CommandGuardNode(Node):
    """Thin ROS shell over :class:`~topofold_control.command_guard.CommandGuard`."""

    def __init__(self) -> None:
        super().__init__("command_guard")
        self.cfg = cfg = declare_config(self, CommandGuardNodeConfig)
        if cfg.input_topic == cfg.output_topic:
            raise TopofoldError(f"command_guard: input_topic and output_topic are both "
                                f"{cfg.input_topic}: the guard would read its own output; give "
                                f"the controller another command topic (the cell profile: "
                                f"controller.command_topic:=/topofold/velocity_commands)")
        self.core = CommandGuard(GuardConfig(**{f.name: getattr(cfg, f.name)
                                                for f in fields(GuardConfig)}))
        reliable = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
        self._pub = self.create_publisher(Float64MultiArray, cfg.output_topic, reliable)
        self._diag_pub = self.create_publisher(DiagnosticArray, "/diagnostics", 10)
        self.create_subscription(Float64MultiArray, cfg.input_topic, self._on_command, reliable)
        self.create_subscription(JointState, "/joint_states", self._on_joints, 10)
        self.create_timer(float(cfg.tick_s), self._tick)
        self.create_timer(1.0, self._publish_diagnostics)
        self._reported = (0, 0, 0)  # timeouts, clips, rejects already logged
        self.get_logger().info(f"guarding {cfg.output_topic} from {cfg.input_topic}: brakes "
                               f"after {cfg.timeout_s:.3f} s without a command")

    @staticmethod
    def _now() -> float:
        return time.monotonic()

    def _on_joints(self, msg: JointState) -> None:
        index = {n: i for i, n in enumerate(msg.name)}
        if all(n in index for n in panda.JOINT_NAMES):
            self.core.joint_state([msg.position[index[n]] for n in panda.JOINT_NAMES],
                                  self._now())

    def _on_command(self, msg: Float64MultiArray) -> None:
        out = self.core.command(msg.data, self._now())
        if out is not None:
            self._publish(out)
        self._log_events()

    def _tick(self) -> None:
        out = self.core.tick(self._now())
        if out is not None:
            self._publish(out)
        self._log_events()

    def _publish(self, qd) -> None:
        self._pub.publish(Float64MultiArray(data=[float(x) for x in qd]))

    def _log_events(self) -> None:
        c = self.core.counts
        timeouts, clips, rejects = self._reported
        if c.timeouts > timeouts:
            self.get_logger().warning(
                f"no command on {self.cfg.input_topic} for {self.cfg.timeout_s:.3f} s: braking "
                f"the arm to rest in {self.core.last_brake_s:.2f} s (is the controller alive?)")
        if c.clipped > clips:
            self.get_logger().warning(f"a command over the Panda's limits was clipped "
                                      f"({c.last_clip})", throttle_duration_sec=1.0)
        if c.rejected > rejects:
            self.get_logger().warning(f"rejected a command of {c.last_reject} (need "
                                      f"{panda.NUM_JOINTS} finite joint velocities, rad/s)",
                                      throttle_duration_sec=1.0)
        self._reported = (c.timeouts, c.clipped, c.rejected)

    def _publish_diagnostics(self) -> None:
        c = self.core.counts
        level = DiagnosticStatus.WARN if (c.timeouts or c.clipped or c.rejected) else \
            DiagnosticStatus.OK
        status = DiagnosticStatus(name="command_guard", hardware_id="topofold", level=level,
                                  message="ok" if level == DiagnosticStatus.OK else
                                  f"{c.timeouts} timeouts, {c.clipped} clipped, "
                                  f"{c.rejected} rejected")
        status.values = [KeyValue(key=k, value=f"{v:.3f}" if isinstance(v, float) else str(v))
                         for k, v in asdict(c).items()]
        msg = DiagnosticArray(status=[status])
        msg.header.stamp = self.get_clock().now().to_msg()
        self._diag_pub.publish(msg)

    def brake_to_rest(self) -> int:
        """Interrupted: publish the braking ramp from the last command on wall time (nothing
        when the arm was told to rest)."""
        steps = self.core.brake_now()
        if not steps:
            return 0
        for k, qd in enumerate(steps):
            if k:
                time.sleep(float(self.cfg.tick_s))
            self._publish(qd)
        self.get_logger().info(f"interrupted: the arm braked to rest in {len(steps) - 1} steps")
        return len(steps) - 1


def main(args: list[str] | None = None) -> None:
    run_node(CommandGuardNode, args, on_interrupt=lambda node: node.brake_to_rest())


if __name__ == "__main__":
    main()
