"""Shared test fixtures: private ROS domains and the repository root."""

from __future__ import annotations

import itertools
import os
from pathlib import Path

import pytest

import topofold  # noqa: F401  (OpenBLAS's kernels pinned before any test loads numpy)

REPO = Path(__file__).resolve().parent.parent
_domain_counter = itertools.count()


def _next_domain_id() -> int:
    # Spread the ids of concurrent runs (xdist workers, two checkouts) over 1..232.
    base = (os.getpid() * 7) % 200
    return 1 + (base + next(_domain_counter)) % 232


@pytest.fixture
def ros_env(monkeypatch: pytest.MonkeyPatch) -> dict[str, str]:
    """Environment for child processes on a private ROS_DOMAIN_ID, discovery on localhost."""
    env = dict(os.environ)
    env["ROS_DOMAIN_ID"] = str(_next_domain_id())
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    env["PYTHONUNBUFFERED"] = "1"
    monkeypatch.setenv("ROS_DOMAIN_ID", env["ROS_DOMAIN_ID"])
    monkeypatch.setenv("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    return env
