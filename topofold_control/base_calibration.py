"""Where the robot stands on the table: the arm's base pose in the table frame, from touches.

The camera's calibration (``topofold calibrate table``) fixes the table frame by the board lying
on the table. To put the arm in that frame, its tool point touches known table points (the
board's corners where it lay, or any point measured in the table frame) and each touch's joint
angles are read from the arm. The forward kinematics of the same URDF the controller uses gives
the tool point p_i in the base frame; the base pose is the rigid map T with T p_i = t_i for the
touched table points t_i, in least squares:

- ``dof=4`` (the default): x, y, z and the yaw, roll = pitch = 0. An arm bolted to the table
  stands upright to well under a degree, and touches on one plane (the board's) leave its tilt
  weakly determined, so the upright fit is the better estimate. Closed form: the yaw from the
  centred points' cross- and dot-sums in xy (the 2D Kabsch/Umeyama solution), then the
  translation from the centroids.
- ``dof=6``: the full rotation by Umeyama's method (OpenCV's ``estimateAffine3D`` with
  ``force_rotation``, scale 1); it is always computed, and its tilt reported, as a check that
  the arm does stand upright.

Every fit reports each touch's residual, and a leave-one-out spread: the touches refitted
without each one in turn, and how far those fits move points of the work area (the controller's
workspace box on the table) from the fit with all of them. One bad touch shows as a large
residual and a large spread where it is left out.

The tool point is the controller's (``panda_grasptarget``, between the finger pads) moved
``tip_offset_m`` on along the gripper's axis: the point that really touches (closed
fingertips' ends, a pointer in the gripper) lies that far beyond it.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import yaml
from scipy.spatial.transform import Rotation

from topofold.errors import TopofoldError
from topofold.yamlio import read_yaml_mapping
from topofold_control.arm import PandaModel, Workspace
from topofold_sim import panda

MIN_SPREAD_M = 0.05  # the touches must span at least this (second singular value, xy)
RESIDUAL_WARN_MM = 3.0  # a touch this far from its fitted point is worth a word
TILT_WARN_DEG = 1.0  # the full fit's tilt beyond which the upright fit is doubtful
AT_ORIGIN = panda.BasePose((0.0, 0.0, 0.0), (0.0, 0.0, 0.0))  # the base frame itself


class BaseCalibrationError(TopofoldError):
    """The touches cannot fix the robot's base (too few, all in a line, malformed)."""


@dataclass(frozen=True)
class Touch:
    """One touch: the arm's seven joint angles (rad) with its tool point on ``point_m``
    (table frame, m)."""

    q_rad: np.ndarray
    point_m: np.ndarray
    label: str = ""

    def __post_init__(self) -> None:
        q = np.asarray(self.q_rad, dtype=float).ravel()
        point = np.asarray(self.point_m, dtype=float).ravel()
        what = self.label or "a touch"
        if q.shape != (panda.NUM_JOINTS,) or not np.all(np.isfinite(q)):
            raise BaseCalibrationError(f"{what}: q_rad must be {panda.NUM_JOINTS} finite joint "
                                       f"angles (rad), got {self.q_rad!r}")
        if point.shape != (3,) or not np.all(np.isfinite(point)):
            raise BaseCalibrationError(f"{what}: the touched point must be three finite "
                                       f"numbers (m, table frame), got {self.point_m!r}")
        object.__setattr__(self, "q_rad", q)
        object.__setattr__(self, "point_m", point)


@dataclass(frozen=True)
class BaseFit:
    """The fitted base pose and how well the touches agree with it."""

    base: panda.BasePose
    dof: int
    residual_mm: np.ndarray  # [N] each touch's tool point (by the fit) from its table point
    rms_mm: float
    leave_one_out_mm: np.ndarray  # [N] the work area's largest move, refitted without touch i
    tilt_deg: float  # the full (6-DoF) fit's tilt from upright
    labels: tuple[str, ...]
    warnings: tuple[str, ...] = field(default_factory=tuple)
    # the rms error the fit itself expects over the work area (the largest over its points):
    # the residuals' variance carried through the least squares (nan without redundancy)
    expected_area_mm: float = float("nan")

    def moved_from(self, other: panda.BasePose) -> tuple[float, float]:
        """(mm, deg): how far this base stands from ``other``, and its turn about z."""
        shift = float(np.linalg.norm(self.base.translation - other.translation)) * 1e3
        turn = _yaw_of(self.base.rotation().T @ other.rotation())
        return shift, abs(math.degrees(turn))


def tool_points_in_base(touches: Sequence[Touch], tip_offset_m: float = 0.0) -> np.ndarray:
    """[N, 3] each touch's tool point in the arm's base frame (forward kinematics)."""
    at_base = PandaModel(AT_ORIGIN)
    points = []
    for touch in touches:
        pos, rot = at_base.grasp_pose(touch.q_rad)
        points.append(pos + tip_offset_m * rot[:, 2])  # the gripper's axis points out of it
    return np.asarray(points).reshape(-1, 3)


def _yaw_of(rot: np.ndarray) -> float:
    return math.atan2(rot[1, 0], rot[0, 0])


def _rpy_of(rot: np.ndarray) -> tuple[float, float, float]:
    """(roll, pitch, yaw) with R = Rz(yaw) Ry(pitch) Rx(roll) (panda.BasePose's order)."""
    return tuple(float(v) for v in Rotation.from_matrix(rot).as_euler("xyz"))  # type: ignore


def _fit_upright(p: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """R = Rz(yaw), x minimising sum |R p_i + x - t_i|^2: the 2D Kabsch solution in xy, the
    mean offset in z."""
    pc, tc = p.mean(axis=0), t.mean(axis=0)
    a, b = p[:, :2] - pc[:2], t[:, :2] - tc[:2]
    yaw = math.atan2(float(np.sum(a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0])),
                     float(np.sum(a[:, 0] * b[:, 0] + a[:, 1] * b[:, 1])))
    c, s = math.cos(yaw), math.sin(yaw)
    rot = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return rot, tc - rot @ pc


def _fit_full(p: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The rigid map by Umeyama's method (OpenCV's), without its scale: the rotation is the
    nearest orthonormal matrix to OpenCV's, the translation refitted for it."""
    out, _scale = cv2.estimateAffine3D(p.astype(np.float64), t.astype(np.float64),
                                       force_rotation=True)
    if out is None:
        raise BaseCalibrationError("the full (6-DoF) fit failed: the touches are degenerate")
    rot = np.asarray(out[:, :3], dtype=float)
    u, _, vt = np.linalg.svd(rot)
    rot = u @ np.diag([1.0, 1.0, np.sign(np.linalg.det(u @ vt))]) @ vt
    return rot, t.mean(axis=0) - rot @ p.mean(axis=0)


def _fit(p: np.ndarray, t: np.ndarray, dof: int) -> tuple[np.ndarray, np.ndarray]:
    return _fit_upright(p, t) if dof == 4 else _fit_full(p, t)


def _work_area(workspace: Workspace) -> np.ndarray:
    """[9, 3] points of the work area on the table at z = 0: a 3x3 grid over its box (a rigid
    map's error is largest at the corners)."""
    xs = (workspace.lo[0], 0.5 * (workspace.lo[0] + workspace.hi[0]), workspace.hi[0])
    ys = (workspace.lo[1], 0.5 * (workspace.lo[1] + workspace.hi[1]), workspace.hi[1])
    return np.array([(x, y, 0.0) for x in xs for y in ys])


def _skew(v: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def expected_error_mm(p: np.ndarray, t: np.ndarray, rot: np.ndarray, trans: np.ndarray,
                      dof: int, area: np.ndarray) -> float:
    """The largest rms error over ``area`` that the fit expects from its own residuals: with
    the parameters (translation; a small turn about the table's z, or about all three axes)
    linearised at the fit, their covariance is s^2 (J^T J)^-1, s^2 the residuals' sum of
    squares over 3N - k, and a work-area point moves by [I | -[a - x]_x] in them."""
    k = 4 if dof == 4 else 6
    resid = p @ rot.T + trans - t
    redundancy = 3 * len(p) - k
    if redundancy <= 0:
        return float("nan")
    s2 = float(np.sum(resid ** 2)) / redundancy
    turn_axes = slice(2, 3) if dof == 4 else slice(0, 3)
    rows = [np.hstack([np.eye(3), -_skew(rot @ pi)[:, turn_axes]]) for pi in p]
    jac = np.vstack(rows)
    cov = s2 * np.linalg.pinv(jac.T @ jac)
    worst = 0.0
    for a in area:
        ja = np.hstack([np.eye(3), -_skew(a - trans)[:, turn_axes]])
        worst = max(worst, float(np.trace(ja @ cov @ ja.T)))
    return float(np.sqrt(worst)) * 1e3


def check_spread(points: np.ndarray, dof: int) -> None:
    """Refuse touches that do not fix the pose: too few, or all near one point or one line."""
    need = 2 if dof == 4 else 3
    if len(points) < need + 1:
        raise BaseCalibrationError(
            f"{len(points)} touches: the {dof}-DoF fit needs at least {need + 1} (one more "
            f"than the {need} that fix it exactly, so that a bad touch shows in the residuals)"
            f"; touch points spread over the work area")
    xy = points[:, :2] - points[:, :2].mean(axis=0)
    spread = np.linalg.svd(xy, compute_uv=False) / math.sqrt(len(points))
    if spread[0] < MIN_SPREAD_M or (dof == 6 and spread[1] < MIN_SPREAD_M):
        raise BaseCalibrationError(
            f"the touched points span {spread[0] * 1e3:.0f} x {spread[1] * 1e3:.0f} mm (rms "
            f"about their centre): too close together{' or on one line' if dof == 6 else ''} "
            f"to fix the base; touch points at least {MIN_SPREAD_M * 1e3:.0f} mm apart, over "
            f"the work area")


def fit_base(touches: Sequence[Touch], dof: int = 4, tip_offset_m: float = 0.0,
             workspace: Workspace | None = None) -> BaseFit:
    """The base pose that maps every touch's tool point onto its table point (module doc)."""
    if dof not in (4, 6):
        raise BaseCalibrationError(f"dof must be 4 (upright: x, y, z, yaw) or 6, got {dof}")
    touches = list(touches)
    t = np.array([touch.point_m for touch in touches]).reshape(-1, 3)
    check_spread(t, dof)
    p = tool_points_in_base(touches, tip_offset_m)
    rot, trans = _fit(p, t, dof)
    residual = np.linalg.norm(p @ rot.T + trans - t, axis=1) * 1e3
    area = _work_area(workspace or Workspace())
    # the work area's points in the base frame under this fit, then mapped by each refit
    area_base = (area - trans) @ rot
    spread = np.zeros(len(touches))
    if len(touches) > (3 if dof == 4 else 4):
        for i in range(len(touches)):
            keep = np.arange(len(touches)) != i
            r_i, x_i = _fit(p[keep], t[keep], dof)
            spread[i] = float(np.max(np.linalg.norm(area_base @ r_i.T + x_i - area,
                                                    axis=1))) * 1e3
    else:
        spread[:] = np.nan  # leaving one out leaves the exact minimum: no check
    r_full, _ = _fit_full(p, t) if len(touches) >= 3 else (rot, trans)
    tilt = math.degrees(math.acos(max(-1.0, min(1.0, float(r_full[2, 2])))))
    labels = tuple(touch.label or f"touch {i}" for i, touch in enumerate(touches))
    warnings = []
    for label, r in zip(labels, residual, strict=True):
        if r > RESIDUAL_WARN_MM:
            warnings.append(f"{label} lies {r:.1f} mm from the fit (over "
                            f"{RESIDUAL_WARN_MM:g}): touched another point, or its table "
                            f"point is wrong? Touch it again or leave it out")
    if dof == 4 and tilt > TILT_WARN_DEG:
        warnings.append(f"the full fit tilts the base {tilt:.2f} deg from upright (over "
                        f"{TILT_WARN_DEG:g}): the touches disagree with an upright arm; check "
                        f"the points' heights, or fit with --dof 6")
    base = panda.BasePose(tuple(float(v) for v in trans), _rpy_of(rot))  # type: ignore[arg-type]
    return BaseFit(base, dof, residual, float(np.sqrt(np.mean(residual ** 2))), spread, tilt,
                   labels, tuple(warnings), expected_error_mm(p, t, rot, trans, dof, area))


def describe_fit(fit: BaseFit, nominal: panda.BasePose | None = None) -> list[str]:
    """The fit in lines for a person: the pose, the residuals, the spread, the warnings."""
    b = fit.base
    roll, pitch, yaw = (math.degrees(v) for v in b.rpy_rad)
    lines = [f"robot base ({fit.dof}-DoF fit of {len(fit.labels)} touches): xyz "
             f"({b.xyz_m[0]:+.4f}, {b.xyz_m[1]:+.4f}, {b.xyz_m[2]:+.4f}) m, rpy "
             f"({roll:+.2f}, {pitch:+.2f}, {yaw:+.2f}) deg",
             f"  residual rms {fit.rms_mm:.2f} mm, largest {float(np.max(fit.residual_mm)):.2f}"
             f" mm; the full fit's tilt {fit.tilt_deg:.2f} deg"]
    if math.isfinite(fit.expected_area_mm):
        lines.append(f"  expected error over the work area (from the residuals): "
                     f"{fit.expected_area_mm:.2f} mm rms at its worst point")
    if np.all(np.isfinite(fit.leave_one_out_mm)):
        worst = int(np.argmax(fit.leave_one_out_mm))
        lines.append(f"  leaving one touch out moves the work area by at most "
                     f"{fit.leave_one_out_mm[worst]:.2f} mm ({fit.labels[worst]})")
    else:
        lines.append("  too few touches for the leave-one-out check (one more than the "
                     "minimum gives it)")
    for label, r, loo in zip(fit.labels, fit.residual_mm, fit.leave_one_out_mm, strict=True):
        extra = f", left out: work area moves {loo:.2f} mm" if math.isfinite(loo) else ""
        lines.append(f"    {label}: {r:.2f} mm{extra}")
    if nominal is not None:
        shift, turn = fit.moved_from(nominal)
        lines.append(f"  from the bench's default base: {shift:.1f} mm away, turned "
                     f"{turn:.2f} deg")
    lines += [f"  warning: {w}" for w in fit.warnings]
    return lines


TOUCHES_KEY = "touches"
STILL_RAD = 2e-3  # a reading whose joints move more than this is of an arm not held still


def panda_joint_angles(names: Sequence[str], positions: Sequence[float],
                       prefix: str = "panda_joint") -> np.ndarray:
    """[7] the arm's joint angles (``prefix``1..7: panda_joint1..7, or e.g. fr3_joint1..7 from
    an FR3's driver) out of a JointState's names and positions, in any order and among other
    joints."""
    if len(names) != len(positions):
        raise BaseCalibrationError(f"a joint state with {len(names)} names and "
                                   f"{len(positions)} positions")
    by_name = dict(zip(names, positions, strict=True))
    wanted = [f"{prefix}{i}" for i in range(1, panda.NUM_JOINTS + 1)]
    missing = [n for n in wanted if n not in by_name]
    if missing:
        raise BaseCalibrationError(f"the joint state has no {', '.join(missing)} (it has "
                                   f"{', '.join(names) or 'no joints'}): is it the arm's? "
                                   f"(--joint-prefix names its joints)")
    q = np.array([float(by_name[n]) for n in wanted])
    if not np.all(np.isfinite(q)):
        raise BaseCalibrationError(f"the joint state holds non-finite angles {q.tolist()}")
    return q


def still_reading(samples: Sequence[np.ndarray]) -> tuple[np.ndarray, float]:
    """(the mean joint angles, the largest joint's range in rad) of readings of one touch."""
    arr = np.asarray(samples, dtype=float).reshape(-1, panda.NUM_JOINTS)
    return arr.mean(axis=0), float(np.max(arr.max(axis=0) - arr.min(axis=0)))


def touches_to_yaml(touches: Sequence[Touch], **meta) -> str:
    """A touches file (``topofold calibrate touch`` writes it, ``calibrate robot`` reads it)."""
    doc = dict(meta)
    doc[TOUCHES_KEY] = [{"label": t.label, "point_m": [float(v) for v in t.point_m],
                         "q_rad": [float(v) for v in t.q_rad]} for t in touches]
    return yaml.safe_dump(doc, sort_keys=False)


def load_touches(path: str | Path) -> tuple[list[Touch], dict]:
    """(the touches, the file's other keys) of a touches file."""
    path = Path(path)
    doc = read_yaml_mapping(path, BaseCalibrationError, "touches")
    entries = doc.get(TOUCHES_KEY)
    if not isinstance(entries, list):
        raise BaseCalibrationError(f"{path}: no {TOUCHES_KEY!r} list (entries with label, "
                                   f"point_m and q_rad); record one with topofold calibrate "
                                   f"touch")
    touches = []
    for i, entry in enumerate(entries):
        if not isinstance(entry, dict) or "point_m" not in entry or "q_rad" not in entry:
            raise BaseCalibrationError(f"{path}: touch {i} needs point_m (3 numbers, m) and "
                                       f"q_rad (7 numbers, rad), got {entry!r}")
        try:
            touches.append(Touch(np.asarray(entry["q_rad"], dtype=float),
                                 np.asarray(entry["point_m"], dtype=float),
                                 str(entry.get("label") or f"touch {i}")))
        except (TypeError, ValueError) as err:
            raise BaseCalibrationError(f"{path}: touch {i}: {err}") from err
    return touches, {k: v for k, v in doc.items() if k != TOUCHES_KEY}
