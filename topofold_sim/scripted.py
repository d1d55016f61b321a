"""The scripted fold: both sleeves, then the body, from ground-truth keypoints and hand-written
trajectories (no perception, no learned model, no Jacobian). It proves the bench can fold a
jacket and gives the reference the learned controller is measured against.

Each fold is a lift-and-place: approach above the grasp point, descend, close, carry the grasp
point on a half circle about the fold line (the lifted part hangs from it: the paper's L-shape
seen from the side), lower it just above its mirror image, open, rise, and return home. The arm
follows the path by resolved-rate control on PyBullet's Jacobian under the Panda's limits.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import pybullet as p

from topofold_sim import panda
from topofold_sim.errors import SimError
from topofold_sim.scenarios import cloth_is_sane
from topofold_sim.session import SimSession


@dataclass(frozen=True)
class ScriptedFoldConfig:
    """Speeds in m/s, heights in m."""

    speed_m_s: float = 0.15  # carrying cloth
    transit_speed_m_s: float = 0.3  # gripper open
    max_speed_m_s: float = 0.4
    approach_height_m: float = 0.06
    grasp_depth_m: float = 0.004  # below the top of the cloth at the grasp point
    place_clearance_m: float = 0.01
    place_drag_m: float = 0.03
    arc_radius_scale: float = 1.0  # the grasp point turns about the fold line
    arc_steps_per_m: float = 200.0
    position_gain_per_s: float = 8.0
    orientation_gain_per_s: float = 4.0
    posture_gain_per_s: float = 0.5
    joint_gain_per_s: float = 3.0
    damping: float = 0.05
    settle_ticks: int = 4
    settle_s: float = 0.6
    max_track_error_m: float = 0.03


@dataclass(frozen=True)
class FoldStep:
    """One lift-and-place: grasp this vertex, fold about the line (point, unit direction)."""

    name: str
    grasp_vertex: int
    crease_point: np.ndarray
    crease_direction: np.ndarray


@dataclass
class FoldDemoResult:
    """Area ratios after each fold (1 = flat), max diameter, and what went wrong if anything."""

    seed: int
    area_ratios: list[float] = field(default_factory=list)
    max_diameter_m: float = math.nan
    max_vertex_speed_m_s: float = 0.0
    on_table: bool = True
    exploded: bool = False
    unreachable: list[str] = field(default_factory=list)
    snapshots: list[np.ndarray] = field(default_factory=list)
    sim_time_s: float = 0.0


class ArmFollower:
    """Moves the grasp point of the session's arm along Cartesian waypoints by resolved-rate
    control: damped least squares on PyBullet's Jacobian of the grasp point, gripper pointing
    down, a posture term in the null space. Continuous by construction, where position IK can
    jump between solutions and jerk the cloth it holds."""

    def __init__(self, session: SimSession, cfg: ScriptedFoldConfig,
                 on_tick: Callable[[], None] | None = None) -> None:
        self.s = session
        self.cfg = cfg
        self._down = p.getQuaternionFromEuler([math.pi, 0.0, 0.0])
        self._on_tick = on_tick
        self.max_error_m = 0.0

    def _qd_towards(self, target: np.ndarray, feedforward: np.ndarray) -> np.ndarray:
        arm = self.s.bench.arm
        fingers = [panda.FINGER_OPEN_M if arm.fingers_open else 0.0] * 2
        q_all = [*arm.q.tolist(), *fingers]
        zeros = [0.0] * len(q_all)
        cid = arm.client
        lin, ang = p.calculateJacobian(arm.body, panda.GRASP_LINK, [0.0, 0.0, 0.0], q_all,
                                       zeros, zeros, physicsClientId=cid)
        # PyBullet gives the Jacobian in the base frame (checked against finite differences
        # of the forward kinematics); the base is turned by BASE_YAW_RAD, so rotate it.
        _, base_orn = p.getBasePositionAndOrientation(arm.body, physicsClientId=cid)
        r_base = np.asarray(p.getMatrixFromQuaternion(base_orn)).reshape(3, 3)
        jac = np.vstack([r_base @ np.asarray(lin)[:, :panda.NUM_JOINTS],
                         r_base @ np.asarray(ang)[:, :panda.NUM_JOINTS]])  # world, [6, 7]
        state = p.getLinkState(arm.body, panda.GRASP_LINK, computeForwardKinematics=True,
                               physicsClientId=cid)
        pos, orn = np.asarray(state[4]), state[5]
        # Orientation error in the world frame (the angular Jacobian's frame):
        # e = 1/2 sum_i r_i x r_i_desired over the columns of the rotation matrices.
        r_now = np.asarray(p.getMatrixFromQuaternion(orn)).reshape(3, 3)
        r_want = np.asarray(p.getMatrixFromQuaternion(self._down)).reshape(3, 3)
        rot_err = 0.5 * np.cross(r_now.T, r_want.T).sum(axis=0)
        v_lin = feedforward + self.cfg.position_gain_per_s * (target - pos)
        speed = float(np.linalg.norm(v_lin))
        if speed > self.cfg.max_speed_m_s:
            v_lin *= self.cfg.max_speed_m_s / speed
        twist = np.concatenate([v_lin, self.cfg.orientation_gain_per_s * rot_err])
        damp = self.cfg.damping ** 2 * np.eye(6)
        jpinv = jac.T @ np.linalg.inv(jac @ jac.T + damp)
        qd = jpinv @ twist
        qd += (np.eye(panda.NUM_JOINTS) - jpinv @ jac) @ (
            self.cfg.posture_gain_per_s * (np.asarray(POSTURE_Q_RAD) - arm.q))
        scale = float(np.max(np.abs(qd) / (0.8 * panda.QD_MAX_RAD_S)))
        return qd / scale if scale > 1.0 else qd

    def _tick(self, qd: np.ndarray, closed: bool) -> None:
        self.s.step(qd, closed)
        if self._on_tick is not None:
            self._on_tick()

    def hold(self, closed: bool, ticks: int = 1) -> None:
        for _ in range(ticks):
            self._tick(np.zeros(panda.NUM_JOINTS), closed)

    def go(self, waypoints: list[np.ndarray], closed: bool) -> None:
        """Follow straight segments between waypoints at the configured speed."""
        dt = 1.0 / self.s.cfg.sim.control_hz
        speed = self.cfg.speed_m_s if closed else self.cfg.transit_speed_m_s
        start = self.s.bench.arm.grasp_point()
        for goal in waypoints:
            n = max(1, int(math.ceil(np.linalg.norm(goal - start) / (speed * dt))))
            velocity = (goal - start) / (n * dt)
            for k in range(1, n + 1):
                self._tick(self._qd_towards(start + (goal - start) * k / n, velocity), closed)
            start = goal
        for _ in range(self.cfg.settle_ticks):
            self._tick(self._qd_towards(waypoints[-1], np.zeros(3)), closed)
        err = float(np.linalg.norm(self.s.bench.arm.grasp_point() - waypoints[-1]))
        self.max_error_m = max(self.max_error_m, err)

    def ready(self) -> None:
        """Joint-space move to the working posture above the table (from home, Cartesian
        control alone would take the elbow through a poor branch)."""
        self._joint_move(np.asarray(POSTURE_Q_RAD), closed=False)

    def home(self) -> None:
        self._joint_move(np.asarray(panda.HOME_Q_RAD), closed=False)

    def _joint_move(self, q_goal: np.ndarray, closed: bool, tolerance_rad: float = 0.01,
                    max_s: float = 4.0) -> None:
        for _ in range(int(max_s * self.s.cfg.sim.control_hz)):
            err = q_goal - self.s.bench.arm.q
            if np.abs(err).max() < tolerance_rad:
                break
            self._tick(np.clip(self.cfg.joint_gain_per_s * err, -0.8 * panda.QD_MAX_RAD_S,
                               0.8 * panda.QD_MAX_RAD_S), closed)


# A comfortable posture over the table, pulled towards in the Jacobian's null space.
POSTURE_Q_RAD = (0.0, 0.2, 0.0, -2.0, 0.0, 2.2, math.pi / 4)


def arc_about_line(start: np.ndarray, point: np.ndarray, direction: np.ndarray,
                   radius_scale: float, clearance_m: float, steps: int) -> list[np.ndarray]:
    """Points of a half turn of ``start`` about the horizontal line (point, direction), radius
    scaled, ending ``clearance_m`` above the mirror image of ``start``."""
    d = direction / np.linalg.norm(direction)
    rel = start - point
    along = (rel @ d) * d
    radial = rel - along
    radial[2] = 0.0
    r = float(np.linalg.norm(radial))
    if r < 1e-6:
        raise SimError("the grasp point lies on the fold line")
    out_dir = radial / r
    up = np.array([0.0, 0.0, 1.0])
    base = point + along
    rad = r * radius_scale
    pts = []
    for k in range(1, steps + 1):
        th = math.pi * k / steps
        z = start[2] + rad * math.sin(th) + clearance_m * (k / steps)
        pts.append(base + out_dir * rad * math.cos(th) + up * (z - base[2]))
    pts[-1] = base - out_dir * r * radius_scale + up * (start[2] + clearance_m - base[2])
    return pts


def plan_jacket_folds(session: SimSession) -> list[FoldStep]:
    """Sleeves first (cuff folded over its armhole line; a sleeve already lying across the body
    is left as it is), then the body (hem centre folded over the line halfway to the
    shoulders), from the ground-truth mesh keypoints."""
    mesh = session.mesh
    pos = session.bench.cloth_positions()
    kp = mesh.keypoints
    steps = []
    body_centre = pos[mesh.part <= 2].mean(axis=0)
    for side in ("left", "right"):
        armpit, shoulder = pos[kp[f"armpit_{side}"]], pos[kp[f"shoulder_{side}"]]
        point, direction = (armpit + shoulder) / 2, shoulder - armpit
        cuff = kp[f"sleeve_{side}_3"]
        over_body = np.linalg.norm(pos[mesh.part <= 2, :2] - pos[cuff, :2], axis=1).min()
        if over_body < 0.03 and _same_side(point, direction, pos[cuff], body_centre):
            continue  # the fling already laid this sleeve across the body
        steps.append(FoldStep(f"sleeve_{side}", cuff, point, direction))
    hem_l, hem_r = pos[kp["hem_left"]], pos[kp["hem_right"]]
    top_l, top_r = pos[kp["shoulder_left"]], pos[kp["shoulder_right"]]
    hem_centre = (hem_l + hem_r) / 2
    middle = (hem_l + hem_r + top_l + top_r) / 4  # the body folded in half, hem to shoulders
    back = np.nonzero(mesh.layer == 0)[0]
    grasp = int(back[np.argmin(np.linalg.norm(pos[back] - hem_centre, axis=1))])
    steps.append(FoldStep("body", grasp, middle, (hem_r - hem_l + top_r - top_l) / 2))
    return steps


def _same_side(point: np.ndarray, direction: np.ndarray, a: np.ndarray, b: np.ndarray) -> bool:
    """Whether a and b lie on the same side of the horizontal line (point, direction)."""
    normal = np.array([-direction[1], direction[0]])
    return bool(np.sign(normal @ (a - point)[:2]) == np.sign(normal @ (b - point)[:2]))


def run_fold(session: SimSession, follower: ArmFollower, step: FoldStep,
             cfg: ScriptedFoldConfig) -> None:
    """One lift-and-place on the session's cloth."""
    pos = session.bench.cloth_positions()
    g = pos[step.grasp_vertex].copy()
    top = float(pos[np.linalg.norm(pos[:, :2] - g[:2], axis=1) < 0.02, 2].max())
    grasp = np.array([g[0], g[1], max(top - cfg.grasp_depth_m, 0.002)])
    if np.abs(session.bench.arm.q - np.asarray(POSTURE_Q_RAD)).max() > 0.5:
        follower.ready()
    follower.go([grasp + [0, 0, cfg.approach_height_m], grasp], closed=False)
    follower.hold(closed=True)
    length = np.pi * np.linalg.norm((grasp - step.crease_point)[:2])
    arc = arc_about_line(grasp, step.crease_point, step.crease_direction, cfg.arc_radius_scale,
                         cfg.place_clearance_m, max(8, int(length * cfg.arc_steps_per_m / 4)))
    # Place: a short drag on past the mirror point, low, pulls the folded flap flat (released
    # standing in an arch, a body flap fell back open: seen in seed 10).
    outward = arc[-1] - arc[-2]
    outward[2] = 0.0
    outward *= cfg.place_drag_m / max(float(np.linalg.norm(outward)), 1e-9)
    follower.go([*arc, arc[-1] + outward], closed=True)
    follower.hold(closed=False)
    follower.go([session.bench.arm.grasp_point() + [0, 0, cfg.approach_height_m]], closed=False)
    follower.hold(False, int(cfg.settle_s * session.cfg.sim.control_hz))


class ClothExplodedError(SimError):
    """The cloth blew up during a fold (edges torn far beyond their length, vertices away)."""


def fold_demo(seed: int, session: SimSession | None = None,
              cfg: ScriptedFoldConfig | None = None, snapshots: bool = True,
              only: tuple[str, ...] | None = None,
              log: Callable[[str], None] = lambda _msg: None) -> FoldDemoResult:
    """Fling the seeded jacket, fold both sleeves and the body, and measure the result."""
    cfg = cfg or ScriptedFoldConfig()
    session = session or SimSession()
    scenario = session.reset(seed)
    log(f"seed {seed}: flung at sim {session.sim_time_s:.1f} s (attempt {scenario.attempt}, "
        f"sleeves across {scenario.sleeves_across or 'none'}, {scenario.drags} drags)")
    result = FoldDemoResult(seed=seed)
    prev = [session.bench.cloth_positions()]

    def watch() -> None:
        cur = session.bench.cloth_positions()
        if not cloth_is_sane(cur, session.mesh):
            raise ClothExplodedError(f"seed {seed}: the cloth exploded at sim time "
                                f"{session.sim_time_s:.2f} s")
        speed = float(np.linalg.norm(cur - prev[0], axis=1).max() * session.cfg.sim.control_hz)
        result.max_vertex_speed_m_s = max(result.max_vertex_speed_m_s, speed)
        prev[0] = cur

    follower = ArmFollower(session, cfg, on_tick=watch)
    obs = session.observe(render=snapshots)
    result.area_ratios.append(obs.truth.area_ratio)
    if snapshots:
        result.snapshots.append(obs.frame.rgb)
    for step in plan_jacket_folds(session):
        if only is not None and step.name not in only:
            continue
        if step is not None and step.name == "body":
            step = plan_jacket_folds(session)[-1]  # re-read the body after the sleeve folds
        try:
            run_fold(session, follower, step, cfg)
        except ClothExplodedError:
            result.exploded = True
            break
        log(f"seed {seed}: {step.name} fold done at sim {session.sim_time_s:.1f} s")
        if follower.max_error_m > cfg.max_track_error_m:
            result.unreachable.append(step.name)
            follower.max_error_m = 0.0
        obs = session.observe(render=snapshots)
        result.area_ratios.append(obs.truth.area_ratio)
        if snapshots:
            result.snapshots.append(obs.frame.rgb)
    if not result.exploded:
        follower.home()
    final = session.observe(render=snapshots)
    if snapshots:
        result.snapshots.append(final.frame.rgb)
    pos = session.bench.cloth_positions()
    result.on_table = bool(np.all(np.abs(pos[:, :2]) < 0.7) and pos[:, 2].min() > -0.03)
    result.max_diameter_m = final.truth.max_diameter_m
    result.area_ratios[-1] = final.truth.area_ratio
    result.sim_time_s = session.sim_time_s
    return result
