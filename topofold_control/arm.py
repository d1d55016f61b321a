"""The Panda for the controller: pinocchio kinematics of the sim's URDF, differential IK of the
grasp point, and the guards that keep every joint command inside the real arm's limits.

Frames: the table frame of DESIGN.md (z up, metres); the arm's base stands at a
``topofold_sim.panda.BasePose`` (by default the bench's: ``BASE_XYZ_M`` turned by
``BASE_YAW_RAD``; a real cell's from ``topofold calibrate robot``). The controlled point is the
URDF's ``panda_grasptarget`` (between the fingertips).

| call | in | out |
| --- | --- | --- |
| ``PandaModel.grasp_pose(q)`` | 7 joint angles rad | (position [3] m, rotation [3, 3]) |
| ``PandaModel.jacobian(q)`` | 7 rad | [6, 7] (linear; angular), table frame |
| ``DiffIK.command(q, qd_prev, v, dt)`` | rad, rad/s, grasp velocity m/s, s | IKCommand |

The guards, in order: the workspace box (no velocity that leaves it), the singularity scale
(MoveIt Servo's: full speed below a condition number of 17, slowing linearly to a stop at 30),
damped least squares on the grasp point's position and the gripper axis pointing down (yaw
free), with a posture task in the null space (a joint on a position limit that the solution
would push further is locked and the task solved again with the others),
then per joint the intersection of the velocity limit, the acceleration limit from the previous
command and the speed from which the joint can still stop before its position limit. Every
command that leaves :meth:`DiffIK.command` satisfies all of them (checked, not assumed).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import pinocchio as pin

from topofold.errors import TopofoldError
from topofold_sim import panda

GRASP_FRAME = "panda_grasptarget"
# A posture over the table that the null-space task pulls towards (elbow up, wrist down).
POSTURE_Q_RAD = (0.0, 0.2, 0.0, -2.0, 0.0, 2.2, math.pi / 4)
LIMIT_CONTACT_RAD = 1e-3  # a joint this close to a position limit (margin included) is on it


@dataclass(frozen=True)
class Workspace:
    """The box the grasp point must stay in (table frame, m): above the table, within reach."""

    lo: tuple[float, float, float] = (-0.55, -0.35, 0.0)
    hi: tuple[float, float, float] = (0.55, 0.45, 0.45)

    def __post_init__(self) -> None:
        lo, hi = np.asarray(self.lo, dtype=float), np.asarray(self.hi, dtype=float)
        if lo.shape != (3,) or hi.shape != (3,) or not np.isfinite([*lo, *hi]).all() \
                or not np.all(lo < hi):
            raise TopofoldError(
                f"workspace lo {tuple(self.lo)} / hi {tuple(self.hi)}: give three finite "
                f"numbers each (x, y, z in m, table frame), every lo below its hi")
        object.__setattr__(self, "lo", tuple(float(v) for v in lo))
        object.__setattr__(self, "hi", tuple(float(v) for v in hi))

    def describe(self) -> str:
        return " x ".join(f"[{a:+.3f}, {b:+.3f}]" for a, b in zip(self.lo, self.hi,
                                                                    strict=True)) + " m"

    def contains(self, p: np.ndarray, tol: float = 1e-9) -> bool:
        return bool(np.all(p >= np.asarray(self.lo) - tol) and np.all(p <= np.asarray(self.hi)
                                                                         + tol))


@dataclass(frozen=True)
class IKConfig:
    damping: float = 0.02
    orientation_gain_per_s: float = 4.0
    posture_gain_per_s: float = 0.5
    singular_slow_down: float = 17.0  # MoveIt Servo: lower_singularity_threshold
    singular_stop: float = 30.0  # MoveIt Servo: hard_stop_singularity_threshold
    position_margin_rad: float = 0.02  # the joints stop this far inside their limits
    velocity_fraction: float = 0.9  # of the datasheet's joint speed limits
    acceleration_fraction: float = 0.9
    workspace: Workspace = field(default_factory=Workspace)


@dataclass(frozen=True)
class IKCommand:
    """Joint velocities (rad/s) and what shaped them."""

    qd: np.ndarray
    condition_number: float
    singularity_scale: float
    limited_joints: tuple[int, ...]
    workspace_clipped: bool


class PandaModel:
    """pinocchio model of the URDF the sim loads, its base at ``base`` in the table frame."""

    def __init__(self, base: panda.BasePose | None = None) -> None:
        self.model = pin.buildModelFromUrdf(str(panda.urdf_path()))
        self.data = self.model.createData()
        self.frame = self.model.getFrameId(GRASP_FRAME)
        self.base_pose = base or panda.BasePose()
        self.base = pin.SE3(self.base_pose.rotation(), self.base_pose.translation)
        self._fingers = np.full(self.model.nq - panda.NUM_JOINTS, panda.FINGER_OPEN_M)

    def _q(self, q7: np.ndarray) -> np.ndarray:
        return np.concatenate([np.asarray(q7, dtype=float), self._fingers])

    def grasp_pose(self, q7: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        pin.framesForwardKinematics(self.model, self.data, self._q(q7))
        pose = self.base * self.data.oMf[self.frame]
        return pose.translation.copy(), pose.rotation.copy()

    def grasp_position(self, q7: np.ndarray) -> np.ndarray:
        return self.grasp_pose(q7)[0]

    def skeleton(self, q7: np.ndarray) -> np.ndarray:
        """[9, 3] the arm as a chain of points in the table frame: the base, the seven joints'
        origins and the grasp point (for drawing the arm over a camera image)."""
        pin.framesForwardKinematics(self.model, self.data, self._q(q7))
        points = [self.base.translation.copy()]
        points += [(self.base * self.data.oMi[j]).translation.copy()
                   for j in range(1, panda.NUM_JOINTS + 1)]
        points.append((self.base * self.data.oMf[self.frame]).translation.copy())
        return np.asarray(points)

    def jacobian(self, q7: np.ndarray) -> np.ndarray:
        """[6, 7] Jacobian of the grasp point (linear rows first) in the table frame."""
        q = self._q(q7)
        pin.computeJointJacobians(self.model, self.data, q)
        pin.framesForwardKinematics(self.model, self.data, q)
        j = pin.getFrameJacobian(self.model, self.data, self.frame,
                                 pin.ReferenceFrame.LOCAL_WORLD_ALIGNED)[:, :panda.NUM_JOINTS]
        r = self.base.rotation
        return np.vstack([r @ j[:3], r @ j[3:]])


class DiffIK:
    """Grasp-point velocity -> joint velocities that respect every limit; see the module doc."""

    def __init__(self, model: PandaModel | None = None, cfg: IKConfig | None = None) -> None:
        self.model = model or PandaModel()
        self.cfg = cfg or IKConfig()
        self.q_lo = panda.Q_MIN_RAD + self.cfg.position_margin_rad
        self.q_hi = panda.Q_MAX_RAD - self.cfg.position_margin_rad
        self.qd_max = panda.QD_MAX_RAD_S * self.cfg.velocity_fraction
        self.qdd_max = panda.QDD_MAX_RAD_S2 * self.cfg.acceleration_fraction

    def command(self, q: np.ndarray, qd_prev: np.ndarray, v_grasp: np.ndarray,
                dt: float) -> IKCommand:
        q = np.asarray(q, dtype=float)
        v = np.array(v_grasp, dtype=float)
        if not (np.all(np.isfinite(v)) and np.all(np.isfinite(q))):
            v = np.zeros(3)
        pos, rot = self.model.grasp_pose(q)
        v, clipped = self._keep_in_workspace(pos, v, dt)
        jac = self.model.jacobian(q)
        cond = float(np.linalg.cond(jac[:3]))
        scale = self._singularity_scale(cond)
        # The gripper's axis points down; its yaw about the vertical is left free (a fixed yaw
        # drove the last wrist joint into its limit reaching across the table: seen).
        rot_err = np.cross(rot[:, 2], np.array([0.0, 0.0, -1.0]))  # table frame
        task = jac[:5]  # linear x, y, z; angular x, y
        twist = np.concatenate([v * scale, self.cfg.orientation_gain_per_s * rot_err[:2]])
        posture = self.cfg.posture_gain_per_s * (np.asarray(POSTURE_Q_RAD) - q)
        lo, hi = self.bounds(q, qd_prev, dt)
        # A joint at a position limit whose solution would push it further is locked there and
        # the task solved again with the others (the saturation step of Flacco et al.'s SNS):
        # scaling the whole command down instead stopped the arm dead with the elbow on its
        # limit and the other six joints free (seed 31, a lift from the arm's inner reach).
        at_lo = q - self.q_lo <= LIMIT_CONTACT_RAD
        at_hi = self.q_hi - q <= LIMIT_CONTACT_RAD
        free = np.ones(panda.NUM_JOINTS, dtype=bool)
        locked = np.zeros(panda.NUM_JOINTS)
        while True:
            qd = locked.copy()
            qd[free] = self._solve(task[:, free], twist - task[:, ~free] @ locked[~free],
                                   posture[free])
            blocked = free & (((qd < lo) & at_lo) | ((qd > hi) & at_hi))
            if not blocked.any() or free.sum() - blocked.sum() < len(twist):
                break
            locked[blocked] = np.clip(0.0, lo[blocked], hi[blocked])
            free &= ~blocked
        qd, limited = self.limit(q, qd_prev, qd, dt, (lo, hi))
        limited = tuple(sorted(set(limited) | {int(i) for i in np.nonzero(~free)[0]}))
        return IKCommand(qd=qd, condition_number=cond, singularity_scale=scale,
                         limited_joints=limited, workspace_clipped=clipped)

    def _solve(self, task: np.ndarray, twist: np.ndarray, posture: np.ndarray) -> np.ndarray:
        """Damped least squares of the task, the posture velocity in its null space."""
        rows = task.shape[0]
        jpinv = task.T @ np.linalg.solve(task @ task.T + self.cfg.damping ** 2 * np.eye(rows),
                                         np.eye(rows))
        return jpinv @ twist + (np.eye(task.shape[1]) - jpinv @ task) @ posture

    def joint_command(self, q: np.ndarray, qd_prev: np.ndarray, qd_wanted: np.ndarray,
                      dt: float) -> np.ndarray:
        """A joint-space move (e.g. to home), through the same limits."""
        return self.limit(np.asarray(q, float), qd_prev, np.asarray(qd_wanted, float), dt)[0]

    def brake_to_rest(self, q: np.ndarray, qd: np.ndarray, dt: float, max_ticks: int
                      ) -> list[np.ndarray]:
        """The joint velocities, one per tick of ``dt``, that bring the arm from ``qd`` to
        rest within its limits (at most ``max_ticks`` of them), then zeros."""
        q, qd = np.asarray(q, dtype=float).copy(), np.asarray(qd, dtype=float)
        out: list[np.ndarray] = []
        while np.abs(qd).max() > 0.0 and len(out) < max_ticks:
            qd = self.joint_command(q, qd, np.zeros(panda.NUM_JOINTS), dt)
            q = q + qd * dt  # the state it will be in
            out.append(qd)
        out.append(np.zeros(panda.NUM_JOINTS))
        return out

    def _singularity_scale(self, cond: float) -> float:
        lo, hi = self.cfg.singular_slow_down, self.cfg.singular_stop
        if not math.isfinite(cond) or cond >= hi:
            return 0.0
        return 1.0 if cond <= lo else (hi - cond) / (hi - lo)

    def _keep_in_workspace(self, pos: np.ndarray, v: np.ndarray, dt: float
                           ) -> tuple[np.ndarray, bool]:
        lo, hi = np.asarray(self.cfg.workspace.lo), np.asarray(self.cfg.workspace.hi)
        nxt = pos + v * dt
        out = v.copy()
        # Moving further out of (or out through) a face: that component is cut to reach it.
        over = (nxt > hi) & (v > 0)
        under = (nxt < lo) & (v < 0)
        out[over] = np.maximum(hi[over] - pos[over], 0.0) / dt
        out[under] = np.minimum(lo[under] - pos[under], 0.0) / dt
        return out, bool(over.any() or under.any())

    def bounds(self, q: np.ndarray, qd_prev: np.ndarray, dt: float
               ) -> tuple[np.ndarray, np.ndarray]:
        """Per joint [lo, hi] of the admissible velocity now."""
        a = self.qdd_max
        # Speed from which a joint can still stop (at a_max) before its limit, and which does
        # not cross it within this period.
        room_hi = np.maximum(self.q_hi - q, 0.0)
        room_lo = np.maximum(q - self.q_lo, 0.0)
        hi = np.minimum.reduce([self.qd_max, np.sqrt(2 * a * room_hi), room_hi / dt])
        lo = -np.minimum.reduce([self.qd_max, np.sqrt(2 * a * room_lo), room_lo / dt])
        prev = np.asarray(qd_prev, dtype=float)
        acc_lo, acc_hi = prev - a * dt, prev + a * dt
        lo2, hi2 = np.maximum(lo, acc_lo), np.minimum(hi, acc_hi)
        # Where the acceleration bound and the stopping bound disagree (a previous command
        # from elsewhere), braking wins: the position limit is the one that must hold.
        empty = lo2 > hi2
        lo2[empty] = np.minimum(hi[empty], np.maximum(lo[empty], 0.0))
        hi2[empty] = lo2[empty]
        return lo2, hi2

    def limit(self, q: np.ndarray, qd_prev: np.ndarray, qd: np.ndarray, dt: float,
              box: tuple[np.ndarray, np.ndarray] | None = None
              ) -> tuple[np.ndarray, tuple[int, ...]]:
        """Clip ``qd`` into the admissible box (``bounds``, unless given); keep the direction
        where a uniform scale does (a Cartesian motion stays straight), clip per joint
        otherwise."""
        lo, hi = self.bounds(q, qd_prev, dt) if box is None else box
        qd = np.where(np.isfinite(qd), qd, 0.0)
        if np.all(qd >= lo) and np.all(qd <= hi):
            return qd, ()
        # Largest s in [0, 1] with s * qd inside the box (the box contains 0 unless braking).
        s = 1.0
        for i in range(len(qd)):
            if qd[i] > hi[i]:
                s = min(s, hi[i] / qd[i]) if qd[i] > 0 and hi[i] >= 0 else 0.0
            elif qd[i] < lo[i]:
                s = min(s, lo[i] / qd[i]) if qd[i] < 0 and lo[i] <= 0 else 0.0
        out = np.clip(qd * max(s, 0.0), lo, hi)
        limited = tuple(int(i) for i in np.nonzero((qd > hi) | (qd < lo))[0])
        return out, limited

    def admissible(self, q: np.ndarray, qd_prev: np.ndarray, qd: np.ndarray, dt: float,
                   tol: float = 1e-9) -> bool:
        """Whether ``qd`` keeps every limit (used by tests and the controller's last check)."""
        lo, hi = self.bounds(q, qd_prev, dt)
        return bool(np.all(qd >= lo - tol) and np.all(qd <= hi + tol)
                    and np.all(np.abs(qd) <= panda.QD_MAX_RAD_S + tol))
