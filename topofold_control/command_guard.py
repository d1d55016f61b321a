"""The command guard: a deadman between the fold controller and a velocity-controlled arm.

ros2_control's JointGroupVelocityController (and so franka_ros2's velocity interface) holds the
last command it was given (ros-controls/ros2_controllers#95, open): a controller that crashes,
is SIGKILLed or hangs leaves the arm moving at its last joint velocities. The guard sits on the
command topic between the two and

- forwards every valid command at once (7 finite joint velocities), within the Panda's
  datasheet velocity limits, an acceleration step of at most ``qdd_max * period_s`` from what
  it sent before (the controller's own limit, over its fixed period, is 90 % of that), and,
  while the joint states are fresh, the speed from which each joint can still stop before
  its position limit (``sqrt(2 * qdd_max * room)``);
- rejects anything else (a NaN, the wrong length) and counts it;
- when no valid command has come for ``timeout_s``, brakes the arm from the last velocity it
  sent to rest along a straight line in joint space, every joint reaching zero together at
  the Panda's acceleration limits (the slowest joint sets the time), then sends zero once and
  stays silent until commands come again (they then ramp up from rest within the same
  acceleration step).

The controller's own limits are tighter (90 % of the accelerations, the workspace, singularity
damping), so in a healthy run the guard clips nothing; its counters say so. The guard cannot
help when its own process dies with the controller's (a SIGKILL of both, the computer losing
power): a real arm still needs its driver's own command timeout or the robot's stop button.

Its bounds are its own, not the controller's ``DiffIK.bounds``: an independent second layer on
the datasheet's limits (no margins or fractions), where a joint already too fast to stop
before its limit brakes at the acceleration limit rather than jumping (the controller's
choice, position first, is its own to make).

Pure numpy, no ROS: the node (``topofold_control.nodes.command_guard``) is a thin shell.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from topofold.errors import TopofoldError
from topofold_sim import panda

NUM_JOINTS = panda.NUM_JOINTS


@dataclass(frozen=True)
class GuardConfig:
    # no valid command for this long (s): brake to rest. 7.5 of the controller's periods: in
    # the cell's dry run on this 2-core machine, with the whole node graph on it, the
    # controller's commands were up to 0.18 s apart, and 0.1 s braked a healthy fold 1-3 times
    # in 90 s (session 39)
    timeout_s: float = 0.25
    # the guard's own check and braking period (s): how often it looks for a timeout
    tick_s: float = 0.01
    # the controller's period (s): each command may change the velocity by qdd_max * period_s
    period_s: float = 1.0 / 30.0
    # joint states older than this (s) are not used for the position limits
    max_state_age_s: float = 0.2

    def __post_init__(self) -> None:
        for name in ("timeout_s", "tick_s", "period_s", "max_state_age_s"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise TopofoldError(f"command guard: {name} must be a number > 0, got "
                                    f"{value!r}")
        if self.timeout_s < self.period_s:
            raise TopofoldError(f"command guard: timeout_s ({self.timeout_s} s) is shorter "
                                f"than the controller's period ({self.period_s:.4f} s): every "
                                f"command would time out; give timeout_s >= period_s "
                                f"(the default, 0.25 s, is 7.5 periods)")


@dataclass
class GuardCounts:
    forwarded: int = 0   # commands passed on (clipped or not)
    clipped: int = 0     # of those, changed by a limit
    rejected: int = 0    # not 7 finite numbers
    timeouts: int = 0    # times the commands stopped while the arm moved: braked
    brake_steps: int = 0  # braking commands sent
    longest_gap_s: float = 0.0  # between two valid commands
    last_reject: str = ""
    last_clip: str = ""


@dataclass
class _Brake:
    start_s: float
    v0: np.ndarray
    duration_s: float


@dataclass
class CommandGuard:
    """See the module docstring. Times are seconds of one monotonic clock."""

    cfg: GuardConfig = field(default_factory=GuardConfig)

    def __post_init__(self) -> None:
        self.qd_max = np.asarray(panda.QD_MAX_RAD_S, dtype=float)
        self.qdd_max = np.asarray(panda.QDD_MAX_RAD_S2, dtype=float)
        self.q_lo = np.asarray(panda.Q_MIN_RAD, dtype=float)
        self.q_hi = np.asarray(panda.Q_MAX_RAD, dtype=float)
        self.out = np.zeros(NUM_JOINTS)  # the last velocity sent to the arm
        self.counts = GuardCounts()
        self._in_at: float | None = None  # when the last valid command came
        self._q: np.ndarray | None = None
        self._q_at = -math.inf
        self._brake: _Brake | None = None
        self._silent = True  # timed out and at rest: nothing more to send
        self.last_brake_s = 0.0  # how long the last timeout's braking takes

    # --- inputs ---------------------------------------------------------------------------
    def joint_state(self, q, now_s: float) -> None:
        q = np.asarray(q, dtype=float)
        if q.shape == (NUM_JOINTS,) and np.all(np.isfinite(q)):
            self._q, self._q_at = q.copy(), float(now_s)

    def command(self, qd, now_s: float) -> np.ndarray | None:
        """The velocity to send for this command, or None (rejected: why in ``counts``)."""
        qd = np.asarray(qd, dtype=float).reshape(-1)
        if qd.shape != (NUM_JOINTS,) or not np.all(np.isfinite(qd)):
            self.counts.rejected += 1
            self.counts.last_reject = (f"{qd.size} values" if qd.shape != (NUM_JOINTS,)
                                       else "a value not finite")
            return None
        if self._in_at is not None:
            self.counts.longest_gap_s = max(self.counts.longest_gap_s, now_s - self._in_at)
        self._in_at = float(now_s)
        self._brake, self._silent = None, False
        # One period's step whatever the gap: the controller limits each command against its
        # last one over its own fixed period, so a late tick changes no more than an early one.
        lo, hi = self.bounds(now_s)
        out = np.clip(qd, lo, hi)
        if np.any(out != qd):
            self.counts.clipped += 1
            j = int(np.argmax(np.abs(out - qd)))
            self.counts.last_clip = (f"joint {j + 1} {qd[j]:+.3f} -> {out[j]:+.3f} rad/s")
        self.counts.forwarded += 1
        return self._send(out)

    def tick(self, now_s: float) -> np.ndarray | None:
        """Called every ``tick_s``: the braking velocity to send now, or None."""
        if self._silent or (self._in_at is not None and now_s - self._in_at <= self.cfg.timeout_s):
            return None
        if self._brake is None:
            if not np.any(self.out):  # the arm was told to rest: it holds that
                self._silent = True
                return None
            self.counts.timeouts += 1
            # its first step already one tick down the ramp
            self._brake = _Brake(float(now_s) - self.cfg.tick_s, self.out.copy(),
                                 self.brake_duration(self.out))
            self.last_brake_s = self._brake.duration_s
        v = self.braking_velocity(self._brake.v0, now_s - self._brake.start_s,
                                  self._brake.duration_s)
        self.counts.brake_steps += 1
        if not np.any(v):
            self._brake, self._silent = None, True
        return self._send(v)

    def brake_now(self) -> list[np.ndarray]:
        """The whole braking ramp from the last velocity sent, one per ``tick_s``, ending
        with zero (a shutdown: the node publishes it on wall time before it exits). Nothing
        when the last velocity sent was zero (or none was sent): the arm holds that."""
        if not np.any(self.out):
            return []
        v0, dur = self.out.copy(), self.brake_duration(self.out)
        steps = [self.braking_velocity(v0, k * self.cfg.tick_s, dur)
                 for k in range(1, int(math.ceil(dur / self.cfg.tick_s)) + 1)]
        if np.any(steps[-1]):
            steps.append(np.zeros(NUM_JOINTS))
        for v in steps:
            self._send(v)
        self._brake, self._silent = None, True
        return steps

    # --- the limits -----------------------------------------------------------------------
    def bounds(self, now_s: float) -> tuple[np.ndarray, np.ndarray]:
        """Per joint [lo, hi] of the velocity a command may have now."""
        step = self.qdd_max * self.cfg.period_s
        hi = np.minimum(self.qd_max, self.out + step)
        lo = np.maximum(-self.qd_max, self.out - step)
        if self._q is not None and now_s - self._q_at <= self.cfg.max_state_age_s:
            hi = np.minimum(hi, np.sqrt(2 * self.qdd_max * np.maximum(self.q_hi - self._q, 0)))
            lo = np.maximum(lo, -np.sqrt(2 * self.qdd_max * np.maximum(self._q - self.q_lo, 0)))
            # a joint already too fast to stop before its limit slows at the acceleration
            # limit: a sudden stop is no safer for the arm than braking as hard as it may
            hi = np.maximum(hi, self.out - step)
            lo = np.minimum(lo, self.out + step)
        return lo, hi

    def brake_duration(self, v0: np.ndarray) -> float:
        """Seconds to rest with every joint at or under its acceleration limit, together."""
        return float(np.max(np.abs(v0) / self.qdd_max)) if np.any(v0) else 0.0

    @staticmethod
    def braking_velocity(v0: np.ndarray, t_s: float, duration_s: float) -> np.ndarray:
        """The straight-line ramp from ``v0`` at t = 0 to rest at ``duration_s``."""
        if duration_s <= 0 or t_s >= duration_s:
            return np.zeros_like(v0)
        return v0 * (1.0 - t_s / duration_s)

    def _send(self, v: np.ndarray) -> np.ndarray:
        self.out = np.asarray(v, dtype=float).copy()
        return self.out.copy()
