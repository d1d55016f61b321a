"""The Franka Panda as the bench and the controller both see it: URDF, frames and real limits.

Limits are Franka's datasheet values for the Panda (joint position, velocity, acceleration),
tighter than the bundled URDF's position limits; the sim enforces them and the controller plans
within them.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

NUM_JOINTS = 7
JOINT_NAMES: tuple[str, ...] = tuple(f"panda_joint{i}" for i in range(1, 8))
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
