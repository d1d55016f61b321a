"""The fixed overhead camera: intrinsics, extrinsics, projection, and PyBullet matrices.

Frames: ``table`` (origin on the table plane, z up, metres) and ``camera_color_optical``
(x right, y down in the image, z along the view ray). The camera looks straight down at the
table origin from ``height_m``: table +x is image right and table +y is image up.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from topofold_sim.errors import SimError


@dataclass(frozen=True)
class CameraConfig:
    """An ideal pinhole camera above the table."""

    width_px: int = 256
    height_px: int = 256
    vertical_fov_deg: float = 45.0
    height_m: float = 1.1
    near_m: float = 0.1
    far_m: float = 2.0

    def __post_init__(self) -> None:
        if not (16 <= self.width_px <= 4096 and 16 <= self.height_px <= 4096):
            raise SimError(f"camera size {self.width_px}x{self.height_px} is outside 16..4096")
        if not 10.0 <= self.vertical_fov_deg <= 120.0:
            raise SimError(f"vertical_fov_deg {self.vertical_fov_deg} is outside [10, 120]")
        if not 0 < self.near_m < self.height_m < self.far_m:
            raise SimError("need 0 < near_m < height_m < far_m")

    @property
    def fy_px(self) -> float:
        return (self.height_px / 2) / math.tan(math.radians(self.vertical_fov_deg) / 2)

    @property
    def fx_px(self) -> float:
        return self.fy_px  # square pixels

    @property
    def K(self) -> np.ndarray:
        """3x3 intrinsic matrix (pixels); principal point at the image centre."""
        return np.array([[self.fx_px, 0.0, self.width_px / 2],
                         [0.0, self.fy_px, self.height_px / 2],
                         [0.0, 0.0, 1.0]])

    @property
    def R_cam_table(self) -> np.ndarray:
        """Rotation taking table-frame vectors into the optical frame."""
        return np.diag([1.0, -1.0, -1.0])

    @property
    def t_cam_table(self) -> np.ndarray:
        """Translation of the table origin in the optical frame (m)."""
        return -self.R_cam_table @ np.array([0.0, 0.0, self.height_m])

    def table_to_camera(self, p_table: np.ndarray) -> np.ndarray:
        """[N, 3] table-frame points (m) to the optical frame (m)."""
        return p_table @ self.R_cam_table.T + self.t_cam_table

    def project(self, p_table: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pixels [N, 2] (u, v; pixel centres at +0.5) and depths [N] (m) of table points."""
        pc = self.table_to_camera(np.atleast_2d(p_table))
        z = pc[:, 2]
        uv = pc[:, :2] / z[:, None] * np.array([self.fx_px, self.fy_px]) \
            + np.array([self.width_px / 2, self.height_px / 2])
        return uv, z

    def pixel_to_table(self, uv: np.ndarray, plane_z_m: float = 0.0) -> np.ndarray:
        """Rays through pixels [N, 2] intersected with the plane z = plane_z_m (table frame)."""
        uv = np.atleast_2d(uv)
        rays = np.stack([(uv[:, 0] - self.width_px / 2) / self.fx_px,
                         (uv[:, 1] - self.height_px / 2) / self.fy_px,
                         np.ones(len(uv))], axis=1)
        depth = self.height_m - plane_z_m
        pc = rays * depth
        return (pc - self.t_cam_table) @ self.R_cam_table

    def table_half_extent_m(self) -> tuple[float, float]:
        """Half-width and half-height of the table area in view (m)."""
        return (self.height_m * (self.width_px / 2) / self.fx_px,
                self.height_m * (self.height_px / 2) / self.fy_px)

    def pybullet_matrices(self) -> tuple[list[float], list[float]]:
        """(view, projection) matrices for ``pybullet.getCameraImage`` matching K exactly."""
        import pybullet as p

        view = p.computeViewMatrix([0.0, 0.0, self.height_m], [0.0, 0.0, 0.0], [0.0, 1.0, 0.0])
        proj = p.computeProjectionMatrixFOV(self.vertical_fov_deg,
                                            self.width_px / self.height_px,
                                            self.near_m, self.far_m)
        return list(view), list(proj)

    def depth_from_buffer(self, zbuffer: np.ndarray) -> np.ndarray:
        """Metric depth along the optical axis (m) from PyBullet's non-linear depth buffer."""
        n, f = self.near_m, self.far_m
        return f * n / (f - (f - n) * zbuffer)
