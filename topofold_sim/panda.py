"""The Franka Panda as the bench and the controller both see it: URDF, frames and real limits.

Limits are Franka's datasheet values for the Panda (joint position, velocity, acceleration),
tighter than the bundled URDF's position limits; the sim enforces them and the controller plans
within them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from topofold.yamlio import read_yaml_mapping
from topofold_sim.errors import SimError

NUM_JOINTS = 7
JOINT_NAMES: tuple[str, ...] = tuple(f"panda_joint{i}" for i in range(1, 8))
FINGER_JOINT_NAMES: tuple[str, str] = ("panda_finger_joint1", "panda_finger_joint2")
FINGER_JOINTS: tuple[int, int] = (9, 10)  # PyBullet joint indices of the two fingers
GRASP_LINK = 11  # panda_grasptarget: the point between the fingertips
HAND_LINK = 8  # panda_hand; the fingers are 9 and 10
FINGER_OPEN_M = 0.04

Q_MIN_RAD = np.array([-2.8973, -1.7628, -2.8973, -3.0718, -2.8973, -0.0175, -2.8973])
Q_MAX_RAD = np.array([2.8973, 1.7628, 2.8973, -0.0698, 2.8973, 3.7525, 2.8973])
QD_MAX_RAD_S = np.array([2.1750, 2.1750, 2.1750, 2.1750, 2.6100, 2.6100, 2.6100])
QDD_MAX_RAD_S2 = np.array([15.0, 7.5, 10.0, 12.5, 15.0, 20.0, 20.0])

# Where the arm stands in the table frame (m, rad): at the near edge of the table, facing +y.
BASE_XYZ_M = (0.0, -0.53, 0.0)
BASE_YAW_RAD = math.pi / 2
ROBOT_BASE_KEY = "robot_base"  # the YAML's key (topofold calibrate robot writes it)


@dataclass(frozen=True)
class BasePose:
    """Where the arm's base (``panda_link0``) stands in the table frame: ``xyz_m`` and
    ``rpy_rad`` (roll, pitch, yaw about the table's fixed x, y, z axes, applied in that order:
    R = Rz(yaw) Ry(pitch) Rx(roll), as pinocchio's rpyToMatrix and PyBullet's
    getQuaternionFromEuler). The default is the bench's, :data:`BASE_XYZ_M` turned by
    :data:`BASE_YAW_RAD`; a real cell measures its own with ``topofold calibrate robot``."""

    xyz_m: tuple[float, float, float] = BASE_XYZ_M
    rpy_rad: tuple[float, float, float] = (0.0, 0.0, BASE_YAW_RAD)

    def __post_init__(self) -> None:
        values = (*self.xyz_m, *self.rpy_rad)
        if len(self.xyz_m) != 3 or len(self.rpy_rad) != 3 \
                or not all(math.isfinite(float(v)) for v in values):
            raise SimError(f"a robot base pose needs three finite xyz_m and three finite "
                           f"rpy_rad, got {self}")

    def rotation(self) -> np.ndarray:
        """[3, 3] the base's axes in the table frame."""
        from scipy.spatial.transform import Rotation

        return Rotation.from_euler("xyz", [float(v) for v in self.rpy_rad]).as_matrix()

    @property
    def translation(self) -> np.ndarray:
        return np.asarray(self.xyz_m, dtype=float)

    @property
    def is_nominal(self) -> bool:
        return self == BasePose()

    def describe(self) -> str:
        x, y, z = self.xyz_m
        roll, pitch, yaw = (math.degrees(v) for v in self.rpy_rad)
        tilt = f", roll {roll:+.2f} pitch {pitch:+.2f}" if roll or pitch else ""
        return f"({x:+.4f}, {y:+.4f}, {z:+.4f}) m, yaw {yaw:.2f} deg{tilt}"

    def to_yaml_doc(self, **extra) -> dict:
        """``{robot_base: {xyz_m, rpy_rad, ...extra}}``: what :func:`load_base_pose` reads."""
        return {ROBOT_BASE_KEY: {"xyz_m": [float(v) for v in self.xyz_m],
                                 "rpy_rad": [float(v) for v in self.rpy_rad], **extra}}


def load_base_entry(path: str | Path) -> tuple[BasePose, dict]:
    """(the pose, its whole mapping: ``fit`` too, where calibrate robot wrote one) of the
    ``robot_base`` of a YAML file; other keys are ignored, so it may live in the camera's
    calibration file too."""
    path = Path(path)
    entry = read_yaml_mapping(path, SimError, "robot base file").get(ROBOT_BASE_KEY)
    if not isinstance(entry, dict):
        raise SimError(f"{path}: no {ROBOT_BASE_KEY!r} mapping (with xyz_m and rpy_rad); "
                       f"make one with topofold calibrate robot")
    try:
        xyz = tuple(float(v) for v in entry["xyz_m"])
        rpy = tuple(float(v) for v in entry.get("rpy_rad", (0.0, 0.0, BASE_YAW_RAD)))
    except (KeyError, TypeError, ValueError) as err:
        raise SimError(f"{path}: {ROBOT_BASE_KEY}.xyz_m must be three numbers (m) and "
                       f"rpy_rad three numbers (rad), got {entry!r}") from err
    return BasePose(xyz, rpy), entry  # type: ignore[arg-type]


def load_base_pose(path: str | Path) -> BasePose:
    """The ``robot_base`` of a YAML file (``topofold calibrate robot --out``)."""
    return load_base_entry(path)[0]


def parse_joint_angles(text: str, option: str) -> np.ndarray:
    """Seven comma-separated joint angles (rad) as given to ``option``; a SimError says what
    was wrong."""
    try:
        q = np.array([float(v) for v in text.split(",")])
    except ValueError as err:
        raise SimError(f"{option} {text!r}: expected {NUM_JOINTS} comma-separated angles "
                       f"(rad)") from err
    if q.shape != (NUM_JOINTS,):
        raise SimError(f"{option}: {q.size} angles given, the Panda has {NUM_JOINTS}")
    return q


def base_pose_setting(path: str) -> BasePose:
    """A node's or command's ``robot_base`` setting: a file, or "" for the bench's default."""
    return load_base_pose(path) if path else BasePose()


# Home pose: retracted over the base, out of the overhead camera's view.
HOME_Q_RAD = (0.0, -1.7, 0.0, -2.7, 0.0, 1.5, math.pi / 4)


def urdf_path() -> Path:
    """The Panda URDF shipped with pybullet_data (the one the sim loads)."""
    import pybullet_data

    return Path(pybullet_data.getDataPath()) / "franka_panda" / "panda.urdf"


def drawing_urdf(workdir: Path) -> Path:
    """A copy of :func:`urdf_path` whose links are drawn with the simplified collision meshes
    (~3.5k triangles instead of ~100k: TinyRenderer spent ~24 ms per frame on the full ones).
    Kinematics, joints and limits are the original's, byte for byte."""
    src = urdf_path()
    meshes = src.parent / "meshes"
    text = src.read_text()
    text = text.replace("package://meshes/visual/", "package://meshes/collision/")
    text = text.replace("package://meshes/", f"{meshes.as_posix()}/")
    out = workdir / "panda_drawing.urdf"
    out.write_text(text)
    return out
