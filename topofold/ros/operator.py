"""The operator's calls to a running controller node (``topofold control pause|resume|stop``):
the ROS part of the command, kept here by DESIGN.md section 2's rule. The controller's
services are std_srvs/Trigger ``<node>/pause``, ``<node>/resume`` and ``<node>/stop``
(``topofold_control.node``)."""

from __future__ import annotations

import time

import rclpy
from std_srvs.srv import Trigger

from topofold.errors import TopofoldError
from topofold.ros.common import ros_node


def call_operator(verb: str, node: str = "/controller", timeout_s: float = 10.0
                  ) -> tuple[bool, str]:
    """Call ``node``'s ``verb`` service; (success, the controller's answer). Raises a
    TopofoldError naming what to check when no such service answers within ``timeout_s``."""
    name = f"{node.rstrip('/')}/{verb}"
    with ros_node("topofold_operator") as ros:
        client = ros.create_client(Trigger, name)
        deadline = time.monotonic() + timeout_s
        while not client.service_is_ready():
            if time.monotonic() > deadline or not rclpy.ok():
                raise TopofoldError(
                    f"no service {name} after {timeout_s:g} s: is the controller running "
                    f"(topofold launch cell | sim_fold, or topofold fold), on this "
                    f"ROS_DOMAIN_ID, and named {node}? (topofold node list)")
            rclpy.spin_once(ros, timeout_sec=0.05)
        future = client.call_async(Trigger.Request())
        while not future.done():
            if time.monotonic() > deadline or not rclpy.ok():
                raise TopofoldError(f"{name} did not answer within {timeout_s:g} s")
            rclpy.spin_once(ros, timeout_sec=0.05)
        answer = future.result()
        return bool(answer.success), str(answer.message)
