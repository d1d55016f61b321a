"""Shared test fixtures: private ROS domains and the repository root."""

from __future__ import annotations

import fcntl
import itertools
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path

import pytest

import topofold  # noqa: F401  (OpenBLAS's kernels pinned before any test loads numpy)

REPO = Path(__file__).resolve().parent.parent
_domain_counter = itertools.count()


# Test runs on one machine claim their domains here (an flock per id), so that two at once
# (two checkouts, a test run beside a fresh-clone check) never share one and hear each other.
_CLAIMS = Path(tempfile.gettempdir()) / "topofold-ros-domains"


def _next_domain_id() -> int:
    # Spread the ids of concurrent runs (xdist workers, two checkouts) over 1..232.
    base = (os.getpid() * 7) % 200
    return 1 + (base + next(_domain_counter)) % 232


def _claim_domain() -> tuple[int, int | None]:
    """(a ROS_DOMAIN_ID no other test process on this machine holds, the fd of its claim,
    held until released; None where claims cannot be made: then the spread id alone)."""
    try:
        _CLAIMS.mkdir(exist_ok=True)
    except OSError:
        return _next_domain_id(), None
    for _ in range(232):
        domain = _next_domain_id()
        try:
            fd = os.open(_CLAIMS / f"{domain}.lock", os.O_CREAT | os.O_RDWR, 0o666)
        except OSError:
            return domain, None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            return domain, fd
        except OSError:  # another run holds it
            os.close(fd)
    return _next_domain_id(), None


@pytest.fixture
def ros_env(monkeypatch: pytest.MonkeyPatch) -> Iterator[dict[str, str]]:
    """Environment for child processes on a private ROS_DOMAIN_ID, discovery on localhost."""
    domain, claim = _claim_domain()
    env = dict(os.environ)
    env["ROS_DOMAIN_ID"] = str(domain)
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    env["PYTHONUNBUFFERED"] = "1"
    monkeypatch.setenv("ROS_DOMAIN_ID", env["ROS_DOMAIN_ID"])
    monkeypatch.setenv("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    try:
        yield env
    finally:
        if claim is not None:
            os.close(claim)  # closing the fd releases the flock


@pytest.fixture(scope="session")
def sim_observation():
    """The sim's first observation of seed 0 (a flung jacket, its truth graph and labels)."""
    from topofold_sim.session import SimSession

    session = SimSession()
    session.reset(0)
    obs = session.observe()
    session.close()
    return obs
