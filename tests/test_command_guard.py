"""The command guard's core (topofold_control.command_guard): forwarding within the Panda's
limits, rejecting bad commands, and braking to rest when the commands stop."""

from __future__ import annotations

import numpy as np
import pytest

from topofold.errors import TopofoldError
from topofold_control.command_guard import CommandGuard, GuardConfig
from topofold_sim import panda

PERIOD = 1.0 / 30.0


def ramp_up(guard: CommandGuard, target: np.ndarray, t0: float = 0.0, ticks: int = 60
            ) -> float:
    """Command ``target`` at 30 Hz for ``ticks`` (guard ticks in between); the time after."""
    t = t0
    for _ in range(ticks):
        guard.command(target, t)
        for k in range(1, 4):
            assert guard.tick(t + k * 0.01) is None  # commands flowing: no braking
        t += PERIOD
    return t


def test_a_valid_command_within_the_limits_is_forwarded_unchanged() -> None:
    guard = CommandGuard()
    target = np.array([0.3, -0.2, 0.1, 0.0, 0.2, -0.1, 0.05])
    ramp_up(guard, target)
    assert np.allclose(guard.out, target)
    assert guard.counts.forwarded == 60 and guard.counts.rejected == 0
    # the first commands from rest are within one acceleration step of it: not clipped
    assert guard.counts.clipped == 0
    assert guard.counts.longest_gap_s == pytest.approx(PERIOD)


def test_bad_commands_are_rejected_and_a_jump_is_ramped() -> None:
    guard = CommandGuard()
    assert guard.command([0.1] * 6, 0.0) is None
    assert guard.command([0.1, np.nan, 0, 0, 0, 0, 0], 0.0) is None
    assert guard.counts.rejected == 2 and guard.counts.last_reject == "a value not finite"
    out = guard.command([5.0, 0, 0, 0, 0, 0, -5.0], 0.0)  # over the velocity limit, from rest
    step = panda.QDD_MAX_RAD_S2 * PERIOD
    assert out[0] == pytest.approx(step[0]) and out[6] == pytest.approx(-step[6])
    assert guard.counts.clipped == 1 and "joint 1" in guard.counts.last_clip
    for k in range(1, 40):
        out = guard.command([5.0, 0, 0, 0, 0, 0, -5.0], k * PERIOD)
    assert out[0] == pytest.approx(panda.QD_MAX_RAD_S[0])  # the datasheet's limit
    assert out[6] == pytest.approx(-panda.QD_MAX_RAD_S[6])


def test_a_joint_near_its_position_limit_is_slowed_to_what_can_still_stop() -> None:
    guard = CommandGuard()
    q = np.zeros(7)
    q[3] = panda.Q_MAX_RAD[3] - 0.01  # joint 4, 0.01 rad from its upper limit
    target = np.zeros(7)
    target[3] = 1.0
    for k in range(40):
        guard.joint_state(q, k * PERIOD)
        out = guard.command(target, k * PERIOD)
    stop_speed = np.sqrt(2 * panda.QDD_MAX_RAD_S2[3] * 0.01)
    assert out[3] == pytest.approx(stop_speed) and out[3] < 1.0
    # stale joint states are not used: the command passes (the controller brakes on them)
    out = guard.command(target, 40 * PERIOD + 1.0)
    assert out[3] > stop_speed


def test_when_the_commands_stop_the_guard_brakes_to_rest_at_the_limits() -> None:
    cfg = GuardConfig()
    guard = CommandGuard(cfg)
    target = np.array([1.0, -0.5, 0.8, 1.2, -2.0, 1.5, 0.3])
    t = ramp_up(guard, target)
    assert np.allclose(guard.out, target)
    last_command = t - PERIOD
    sent: list[tuple[float, np.ndarray]] = []
    now = last_command
    while now < last_command + 2.0:  # the controller died after its last command
        now += cfg.tick_s
        out = guard.tick(now)
        if out is not None:
            sent.append((now, out))
    times = np.array([s[0] for s in sent])
    vels = np.array([s[1] for s in sent])
    assert times[0] - last_command == pytest.approx(cfg.timeout_s, abs=cfg.tick_s + 1e-9)
    assert guard.counts.timeouts == 1 and np.all(vels[-1] == 0)
    assert not np.any(guard.out)
    # a straight line in joint space: every step a multiple of the last command
    scale = vels / target
    assert np.allclose(scale, scale[:, :1])
    # within the acceleration limits, step to step (and from the last command)
    full = np.vstack([target, vels])
    acc = np.abs(np.diff(full, axis=0)) / cfg.tick_s
    assert np.all(acc <= panda.QDD_MAX_RAD_S2 * (1 + 1e-9))
    # at the limit for the slowest joint to stop: joint 5 from 2 rad/s at 15 rad/s^2
    assert times[-1] - times[0] == pytest.approx(2.0 / 15.0, abs=cfg.tick_s + 1e-9)
    # then silence: the driver holds zero
    assert guard.tick(now + 1.0) is None and guard.counts.timeouts == 1
    # commands again: forwarded, ramped up from rest
    out = guard.command(target, now + 2.0)
    assert np.all(np.abs(out) <= panda.QDD_MAX_RAD_S2 * PERIOD + 1e-12) and np.any(out)


def test_a_controller_at_rest_that_stops_is_not_a_timeout() -> None:
    guard = CommandGuard()
    guard.command(np.zeros(7), 0.0)
    assert guard.tick(1.0) is None and guard.counts.timeouts == 0
    assert guard.tick(0.5) is None  # nothing before any command either
    assert CommandGuard().tick(5.0) is None


def test_brake_now_ramps_from_the_last_command_and_ends_at_zero() -> None:
    guard = CommandGuard()
    target = np.full(7, 0.5)
    ramp_up(guard, target)
    steps = guard.brake_now()
    assert np.all(steps[-1] == 0) and len(steps) > 3
    acc = np.abs(np.diff(np.vstack([target, *steps]), axis=0)) / guard.cfg.tick_s
    assert np.all(acc <= panda.QDD_MAX_RAD_S2 * (1 + 1e-9))
    assert guard.brake_now() == []  # at rest already: nothing to send
    assert CommandGuard().brake_now() == []  # nothing ever sent: nothing either
    assert not np.any(guard.out)


@pytest.mark.parametrize("kwargs", [{"timeout_s": 0.0}, {"tick_s": float("nan")},
                                    {"timeout_s": 0.01}, {"period_s": -1.0}])
def test_a_bad_setting_says_what_to_give(kwargs) -> None:
    with pytest.raises(TopofoldError, match="command guard"):
        GuardConfig(**kwargs)


def test_a_late_command_is_held_to_one_periods_step_as_the_controller_holds_itself() -> None:
    """The controller limits each command against its last one over its fixed period, so
    the guard does the same whatever the gap (a late tick is not a licence to jump)."""
    target = np.zeros(7)
    target[0] = 0.4
    jump = target.copy()
    jump[0] += 15.0 * 0.08  # what joint 1's limit would allow over an 0.08 s gap
    for gap in (PERIOD, 0.08):
        guard = CommandGuard()
        ramp_up(guard, target, ticks=10)
        out = guard.command(jump, 9 * PERIOD + gap)
        assert out[0] == pytest.approx(0.4 + 15.0 * PERIOD) and guard.counts.clipped == 1
        assert guard.counts.longest_gap_s == pytest.approx(gap)
