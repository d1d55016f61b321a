"""Whether a cell's parts fit together (pure, no ROS): the table the camera sees, the box the
grasp point may move in, the arm's reach from where it stands, and its home pose out of view.

A garment can be folded where the camera sees the table, inside the workspace box, within the
arm's reach (``PlannerConfig.min_reach_m`` to ``reach_m`` of the base's axis, horizontally, as
the planner judges its targets). :func:`cell_layout` samples the workspace's table area on a
grid and says how much of it is seen, and how much of the seen part the arm reaches; and
whether the arm at its home pose (the links as chains of points) is in the image, where it
would hide the garment from the extraction that plans each fold. ``topofold doctor
--calibration camera.yaml --robot-base robot.yaml`` reports it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from topofold_control.arm import PandaModel, Workspace
from topofold_control.planner import PlannerConfig
from topofold_sim import panda

GRID_M = 0.01  # the table sample's spacing
LINK_SAMPLES = 8  # points along each link of the arm's chain


@dataclass(frozen=True)
class CellLayout:
    workspace_area_m2: float  # the workspace box's table area
    seen_area_m2: float  # of it, what the camera sees
    reachable_share: float  # of the seen part, the share within the arm's reach
    seen_extent_m: tuple[float, float, float, float]  # x0, x1, y0, y1 of the seen part
    home_in_view: int  # points of the arm's chain at home inside the image
    home_points: int

    def describe(self) -> str:
        x0, x1, y0, y1 = self.seen_extent_m
        return (f"the camera sees {self.seen_area_m2:.2f} of the workspace's "
                f"{self.workspace_area_m2:.2f} m² of table (x {x0:+.2f}..{x1:+.2f}, y "
                f"{y0:+.2f}..{y1:+.2f} m); the arm reaches {self.reachable_share:.0%} of it; "
                f"at home {self.home_in_view} of {self.home_points} points of the arm are in "
                f"the image")


def _in_image(camera, points: np.ndarray) -> np.ndarray:
    """[N] whether each table point lies in front of the camera and inside its image."""
    p_cam = (camera.R_cam_table @ points.T).T + camera.t_cam_table
    front = p_cam[:, 2] > 1e-6
    uv = camera.project(points)
    inside = (uv[:, 0] >= 0) & (uv[:, 0] < camera.width) & (uv[:, 1] >= 0) & \
        (uv[:, 1] < camera.height)
    return front & inside


def cell_layout(camera, base: panda.BasePose | None = None,
                workspace: Workspace | None = None, home_q=panda.HOME_Q_RAD,
                planner: PlannerConfig | None = None) -> CellLayout:
    """``camera``: a perception ``CameraModel`` with the table pose (p_cam = R p + t)."""
    base = base or panda.BasePose()
    workspace = workspace or Workspace()
    planner = planner or PlannerConfig()
    lo, hi = np.asarray(workspace.lo), np.asarray(workspace.hi)
    xs = np.arange(lo[0] + GRID_M / 2, hi[0], GRID_M)
    ys = np.arange(lo[1] + GRID_M / 2, hi[1], GRID_M)
    gx, gy = np.meshgrid(xs, ys)
    table = np.c_[gx.ravel(), gy.ravel(), np.zeros(gx.size)]
    seen = _in_image(camera, table)
    model = PandaModel(base)
    axis = model.base.translation[:2]
    d = np.linalg.norm(table[seen, :2] - axis, axis=1)
    reach = (d >= planner.min_reach_m) & (d <= planner.reach_m)
    chain = model.skeleton(np.asarray(home_q, dtype=float))
    t = np.linspace(0.0, 1.0, LINK_SAMPLES, endpoint=False)
    links = np.concatenate([a + t[:, None] * (b - a) for a, b in zip(chain[:-1], chain[1:],
                                                                      strict=True)]
                           + [chain[-1:]])
    cell = GRID_M * GRID_M
    pts = table[seen]
    extent = (tuple(float(v) for v in (pts[:, 0].min(), pts[:, 0].max(), pts[:, 1].min(),
                                       pts[:, 1].max())) if len(pts) else (np.nan,) * 4)
    return CellLayout(workspace_area_m2=float(len(table) * cell),
                      seen_area_m2=float(seen.sum() * cell),
                      reachable_share=float(reach.mean()) if len(reach) else 0.0,
                      seen_extent_m=extent,
                      home_in_view=int(_in_image(camera, links).sum()),
                      home_points=len(links))
