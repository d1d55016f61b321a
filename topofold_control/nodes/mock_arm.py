"""A mock Panda for dry runs of a real cell (``topofold launch cell --with mock_arm``): what
ros2_control's mock hardware does for a velocity-controlled arm, in one node.

It integrates the joint velocities of ``/velocity_controller/commands`` (Float64MultiArray, 7
rad/s, as a JointGroupVelocityController takes them) into ``/joint_states`` at ``rate_hz`` on
wall time, within the Panda's datasheet position and velocity limits, and closes or opens its
fingers on ``/gripper/command`` (Bool) at the Franka Hand's 0.1 m/s. It holds nothing: closed
fingers read as holding, as the controller reads a real hand's grasp result. A command older
than ``command_timeout_s`` stops the joints; 0 holds the last command for ever, as a
JointGroupVelocityController does (the cell's dry run: the command guard is then what brakes a
controller that died). It starts at ``q0`` (default the controller's home pose, out of the
camera's view).

Parameters: ``rate_hz`` (30), ``q0`` (7 rad), ``command_timeout_s`` (0.1; 0: hold).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
from rclpy.node import Node
from sensor_msgs.msg import JointState
from std_msgs.msg import Bool, Float64MultiArray

from topofold.errors import TopofoldError
from topofold.ros.common import declare_config, run_node
from topofold_sim import panda

FINGER_SPEED_M_S = 0.1  # the Franka Hand's maximum (per finger: half the width's rate)


@dataclass(frozen=True)
class MockArmConfig:
    rate_hz: float = 30.0
    q0: tuple[float, ...] = panda.HOME_Q_RAD
    command_timeout_s: float = 0.1

    def __post_init__(self) -> None:
        if not self.rate_hz > 0:
            raise TopofoldError(f"mock_arm: rate_hz must be > 0, got {self.rate_hz}")
        if not self.command_timeout_s >= 0:
            raise TopofoldError(f"mock_arm: command_timeout_s must be >= 0 (0: hold the last "
                                f"command), got {self.command_timeout_s}")
        if len(self.q0) != panda.NUM_JOINTS:
            raise TopofoldError(f"mock_arm: q0 needs {panda.NUM_JOINTS} joint angles, got "
                                f"{len(self.q0)}")


class MockArm(Node):
    """See the module docstring."""

    def __init__(self) -> None:
        super().__init__("mock_arm")
        self.cfg = declare_config(self, MockArmConfig)
        self.q = np.clip(np.asarray(self.cfg.q0, dtype=float), panda.Q_MIN_RAD, panda.Q_MAX_RAD)
        self.qd = np.zeros(panda.NUM_JOINTS)
        self.finger = panda.FINGER_OPEN_M
        self._close = False
        self._command_at = -np.inf
        self._last = time.monotonic()
        self._pub = self.create_publisher(JointState, "/joint_states", 10)
        self.create_subscription(Float64MultiArray, "/velocity_controller/commands",
                                 self._on_command, 10)
        self.create_subscription(Bool, "/gripper/command", self._on_gripper, 10)
        self.create_timer(1.0 / float(self.cfg.rate_hz), self._tick)

    def _on_command(self, msg: Float64MultiArray) -> None:
        qd = np.asarray(msg.data, dtype=float)
        if qd.shape != (panda.NUM_JOINTS,) or not np.all(np.isfinite(qd)):
            self.get_logger().warning(f"rejected a velocity command of {qd.size} values (need "
                                      f"{panda.NUM_JOINTS} finite joint velocities in rad/s)",
                                      throttle_duration_sec=1.0)
            return
        self.qd = np.clip(qd, -panda.QD_MAX_RAD_S, panda.QD_MAX_RAD_S)
        self._command_at = time.monotonic()

    def _on_gripper(self, msg: Bool) -> None:
        self._close = bool(msg.data)

    def _tick(self) -> None:
        now = time.monotonic()
        dt, self._last = now - self._last, now
        timeout = float(self.cfg.command_timeout_s)
        if timeout > 0 and now - self._command_at > timeout:
            self.qd = np.zeros(panda.NUM_JOINTS)
        free = self.q + self.qd * dt
        self.q = np.clip(free, panda.Q_MIN_RAD, panda.Q_MAX_RAD)
        self.qd = np.where(self.q != free, 0.0, self.qd)  # stopped at a limit
        goal = 0.0 if self._close else panda.FINGER_OPEN_M
        step = FINGER_SPEED_M_S / 2 * dt
        self.finger += float(np.clip(goal - self.finger, -step, step))
        msg = JointState(name=[*panda.JOINT_NAMES, *panda.FINGER_JOINT_NAMES],
                         position=[*self.q.tolist(), self.finger, self.finger],
                         velocity=[*self.qd.tolist(), 0.0, 0.0])
        msg.header.stamp = self.get_clock().now().to_msg()
        self._pub.publish(msg)


def main(args: list[str] | None = None) -> None:
    run_node(MockArm, args)


if __name__ == "__main__":
    main()
