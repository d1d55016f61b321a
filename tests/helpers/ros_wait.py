"""Waiting on DDS in tests: spin until a condition holds (never a fixed sleep)."""

from __future__ import annotations

import time
from collections.abc import Callable


def spin_until(node, predicate: Callable[[], bool], timeout_s: float) -> bool:
    import rclpy

    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        rclpy.spin_once(node, timeout_sec=0.05)
        if predicate():
            return True
    return False
