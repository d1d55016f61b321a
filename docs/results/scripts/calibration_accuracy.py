"""How well ``topofold calibrate`` places table points, on synthetic views with a known lens and
camera (tests/helpers/board_views.py renders them through OpenCV's lens model).

For each of several seeds: intrinsics from N views of the 7x5 / 40 mm board, then the table
pose from 1, 2 or 3 placements of a 7x5 / 60 mm board on the table; the error is where the
calibration puts table points (a 5 cm grid over the visible table) against the truth, as a
graph node's 3D would be off. Also the error of taking the raw image as a pinhole (no lens
model), which is what the bridge's rectification undoes.

    PYTHONPATH=. .venv/bin/python docs/results/scripts/calibration_accuracy.py --seeds 0..4
"""

from __future__ import annotations

import argparse
import math

import cv2
import numpy as np

from tests.helpers.board_views import random_views, render_view, rotation
from topofold_perception.bridge import Calibration
from topofold_perception.calibrate import (
    BoardConfig,
    BoardPlacement,
    calibrate_intrinsics,
    detect_board,
    project_table_points,
    table_pose,
    with_table_pose,
)
from topofold_perception.types import CameraModel

SIZE = (640, 480)
K_TRUE = np.array([[520.0, 0.0, 322.0], [0.0, 515.0, 238.0], [0.0, 0.0, 1.0]])
D_TRUE = np.array([-0.28, 0.09, 0.0008, -0.0006, 0.0])
R_CT = rotation(np.array([1.0, 0.0, 0.0]), math.radians(8.0)) @ np.diag([1.0, -1, -1])
T_CT = -R_CT @ np.array([0.05, -0.1, 1.0])
BOARD = BoardConfig()
TABLE_BOARD = BoardConfig(7, 5, 0.06, 0.045)
PLACEMENTS = [BoardPlacement((-0.21, 0.15), 0.0, 0.003),
              BoardPlacement((-0.05, -0.25), math.radians(-10), 0.003),
              BoardPlacement((0.10, 0.05), math.radians(15), 0.003)]


def truth() -> Calibration:
    return Calibration(*SIZE, K_TRUE, "plumb_bob", D_TRUE, np.eye(3), np.c_[K_TRUE, np.zeros(3)],
                       R_CT, T_CT)


def grid_pixels() -> tuple[np.ndarray, np.ndarray]:
    """The 5 cm table grid's points the camera sees ([N, 3] m) and their raw pixels [N, 2]."""
    gx, gy = np.meshgrid(np.arange(-0.45, 0.55, 0.05), np.arange(-0.45, 0.3, 0.05))
    points = np.c_[gx.ravel(), gy.ravel(), np.zeros(gx.size)]
    uv = project_table_points(truth(), points)
    inside = ((uv >= 0) & (uv < np.array(SIZE))).all(axis=1)
    return points[inside], uv[inside]


def table_errors_mm(calibration: Calibration, pinhole: bool = False) -> np.ndarray:
    points, uv = grid_pixels()
    if not pinhole:
        uv = cv2.undistortPoints(uv.reshape(-1, 1, 2), calibration.K, calibration.D,
                                 P=calibration.K).reshape(-1, 2)
    camera = CameraModel(*SIZE, calibration.K, calibration.R_cam_table, calibration.t_cam_table)
    return 1000 * np.linalg.norm(camera.pixel_to_table(uv) - points, axis=1)


def _where(errors: np.ndarray, views) -> str:
    """Where the largest error lies: its pixel, its distance to the image's edge and to the
    nearest board corner any intrinsics view saw (and that distance's median over the grid)."""
    _, uv = grid_pixels()
    seen = np.concatenate([v.image_points for v in views])
    nearest = np.linalg.norm(uv[:, None] - seen[None], axis=2).min(axis=1)
    k = int(np.argmax(errors))
    edge = min(uv[k, 0], SIZE[0] - 1 - uv[k, 0], uv[k, 1], SIZE[1] - 1 - uv[k, 1])
    return (f"2 placements' max {errors[k]:.2f} mm at px ({uv[k, 0]:.0f}, {uv[k, 1]:.0f}), "
            f"{edge:.0f} px from the edge, {nearest[k]:.0f} px from a seen corner (grid "
            f"median {np.median(nearest):.0f})")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", default="0..4")
    parser.add_argument("--views", type=int, default=16)
    args = parser.parse_args()
    a, b = (int(v) for v in args.seeds.split(".."))
    rows: dict[str, list[np.ndarray]] = {}
    fits = []
    for seed in range(a, b + 1):
        rng = np.random.default_rng(seed)
        views = [detect_board(render_view(BOARD, K_TRUE, D_TRUE, R, t, SIZE, noise_sigma=2.0,
                                          rng=rng), BOARD, str(i))
                 for i, (R, t) in enumerate(random_views(BOARD, K_TRUE, SIZE, args.views, rng))]
        fit = calibrate_intrinsics([v for v in views if v is not None])
        fits.append(fit)
        table_views = []
        for placement in PLACEMENTS:
            R_tb, t_tb = placement.board_to_table()
            image = render_view(TABLE_BOARD, K_TRUE, D_TRUE, R_CT @ R_tb, R_CT @ t_tb + T_CT,
                                SIZE, noise_sigma=2.0, rng=rng, background=170)
            table_views.append(detect_board(image, TABLE_BOARD))
        for lens_name, lens in (("fitted lens", fit.calibration()), ("true lens", truth())):
            for n in (1, 2, 3):
                pose = table_pose(table_views[:n], lens, PLACEMENTS[:n], TABLE_BOARD)
                errors = table_errors_mm(with_table_pose(lens, pose))
                rows.setdefault(f"{lens_name}, {n} placement{'s' if n > 1 else ''}",
                                []).append(errors)
                if lens_name == "fitted lens" and n == 2:
                    worst = _where(errors, [v for v in views if v is not None])
        rows.setdefault("raw image taken as a pinhole (true K, pose)", []).append(
            table_errors_mm(truth(), pinhole=True))
        print(f"seed {seed}: rms {fit.rms_px:.3f} px, fx {fit.K[0, 0]:.2f}, "
              f"cx {fit.K[0, 2]:.2f}, cy {fit.K[1, 2]:.2f}, coverage {fit.coverage:.0%}; "
              f"{worst}", flush=True)
    fx = np.array([f.K[0, 0] for f in fits])
    own_std = np.mean([f.std_intrinsics[0] for f in fits])
    print(f"\nfx over {len(fits)} seeds: {fx.mean():.2f} ± {fx.std():.2f} (true "
          f"{K_TRUE[0, 0]:g}); the fit's own std {own_std:.2f}")
    print("\n| table point error (mm), 5 cm grid over the view | median | p95 | max |")
    print("| --- | --- | --- | --- |")
    for name, errors in rows.items():
        e = np.concatenate(errors)
        print(f"| {name} | {np.median(e):.2f} | {np.percentile(e, 95):.2f} | {e.max():.2f} |")


if __name__ == "__main__":
    main()
