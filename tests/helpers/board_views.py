"""Synthetic camera views of a calibration board: each pixel's ray (through OpenCV's own lens
model, inverted to 1e-12) meets the board's plane and samples the printed board, averaged
over ``supersample``² rays a pixel. The truth of every view is known, so a calibration of them
has an exact answer."""

from __future__ import annotations

import cv2
import numpy as np

from topofold_perception.calibrate import BoardConfig

PX_PER_SQUARE = 120
_ITERATE = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 60, 1e-12)


def undistort_exact(uv: np.ndarray, K: np.ndarray, D: np.ndarray,
                    P: np.ndarray | None = None) -> np.ndarray:
    """[N, 2] distorted pixels -> [N, 2] ideal ones (through P; normalised without), the
    lens model inverted to 1e-12 (cv2.undistortPoints' default 5 iterations leave 0.03 px)."""
    pts = np.asarray(uv, np.float64).reshape(-1, 1, 2)
    if hasattr(cv2, "undistortPointsIter"):  # OpenCV 4.x names the iterative variant apart
        n = cv2.undistortPointsIter(pts, K, D, None, P, _ITERATE)
    else:
        n = cv2.undistortPoints(pts, K, D, P=P, criteria=_ITERATE)
    return n.reshape(-1, 2)


def _normalised(uv: np.ndarray, K: np.ndarray, D: np.ndarray) -> np.ndarray:
    return undistort_exact(uv, K, D)


def render_view(board: BoardConfig, K: np.ndarray, D: np.ndarray, R_cam_board: np.ndarray,
                t_cam_board: np.ndarray, size: tuple[int, int], supersample: int = 2,
                background: int = 110, noise_sigma: float = 0.0,
                rng: np.random.Generator | None = None) -> np.ndarray:
    """[H, W] uint8: the board seen by a camera (K, D) with p_cam = R p_board + t."""
    width, height = size
    texture = board.image(PX_PER_SQUARE, PX_PER_SQUARE // 2).astype(np.float32)
    margin = PX_PER_SQUARE // 2
    ss = supersample
    offsets = (np.arange(ss) + 0.5) / ss - 0.5
    uu, vv = np.meshgrid((np.arange(width)[:, None] + offsets).ravel(),
                         (np.arange(height)[:, None] + offsets).ravel())
    n = _normalised(np.c_[uu.ravel(), vv.ravel()], K, D)
    R, t = np.asarray(R_cam_board, float), np.asarray(t_cam_board, float).ravel()
    origin = -R.T @ t
    dirs = np.c_[n, np.ones(len(n))] @ R  # rows: R^T [x, y, 1]
    with np.errstate(divide="ignore", invalid="ignore"):
        s = -origin[2] / dirs[:, 2]
    hit = origin[None, :2] + dirs[:, :2] * s[:, None]
    ok = np.isfinite(s) & (s > 0)
    map_x = np.where(ok, margin + hit[:, 0] / board.square_m * PX_PER_SQUARE - 0.5, -10)
    map_y = np.where(ok, margin + hit[:, 1] / board.square_m * PX_PER_SQUARE - 0.5, -10)
    shape = (height * ss, width * ss)
    sampled = cv2.remap(texture, map_x.reshape(shape).astype(np.float32),
                        map_y.reshape(shape).astype(np.float32), cv2.INTER_LINEAR,
                        borderMode=cv2.BORDER_CONSTANT, borderValue=float(background))
    image = sampled.reshape(height, ss, width, ss).mean(axis=(1, 3))
    if noise_sigma > 0:
        image = image + (rng or np.random.default_rng(0)).normal(0, noise_sigma, image.shape)
    return np.clip(np.rint(image), 0, 255).astype(np.uint8)


def rotation(axis: np.ndarray, angle_rad: float) -> np.ndarray:
    return cv2.Rodrigues(np.asarray(axis, float) / np.linalg.norm(axis) * angle_rad)[0]


def random_views(board: BoardConfig, K: np.ndarray, size: tuple[int, int], count: int,
                 rng: np.random.Generator, depth_m: tuple[float, float] = (0.45, 0.8),
                 max_tilt_deg: float = 40.0) -> list[tuple[np.ndarray, np.ndarray]]:
    """``count`` board poses (R_cam_board, t_cam_board) facing the camera, their centres
    spread over the image, tilted up to ``max_tilt_deg`` about random in-plane axes."""
    width, height = size
    cols, rows = board.squares_x, board.squares_y
    centre_board = np.array([cols * board.square_m / 2, rows * board.square_m / 2, 0.0])
    poses = []
    for _ in range(count):
        target = np.array([rng.uniform(0.2, 0.8) * width, rng.uniform(0.2, 0.8) * height, 1.0])
        z = rng.uniform(*depth_m)
        centre = np.linalg.solve(K, target) * z
        tilt_axis = np.r_[rng.normal(size=2), 0.0]
        R = rotation(tilt_axis, np.radians(rng.uniform(10.0, max_tilt_deg))) @ \
            rotation(np.array([0, 0, 1.0]), np.radians(rng.uniform(-20, 20)))
        poses.append((R, centre - R @ centre_board))
    return poses


def pybullet_board_image(board: BoardConfig, placement, camera) -> np.ndarray:
    """[H, W, 3] uint8: PyBullet's TinyRenderer (the sim's renderer of the table and the arm)
    drawing the board as a textured quad lying at ``placement`` on a grey table, seen by the
    sim's ``camera`` (a topofold_sim.camera.CameraConfig)."""
    import tempfile
    from pathlib import Path

    import pybullet as p
    import pybullet_data

    width_m = board.squares_x * board.square_m
    height_m = board.squares_y * board.square_m
    R_tb, t_tb = placement.board_to_table()
    client = p.connect(p.DIRECT)
    try:
        with tempfile.TemporaryDirectory() as folder:
            texture = Path(folder) / "board.png"
            cv2.imwrite(str(texture), cv2.cvtColor(board.image(PX_PER_SQUARE, 0),
                                                   cv2.COLOR_GRAY2BGR))
            plane = p.loadURDF(str(Path(pybullet_data.getDataPath()) / "plane.urdf"),
                               physicsClientId=client)
            p.changeVisualShape(plane, -1, rgbaColor=[0.45, 0.5, 0.55, 1.0],
                                textureUniqueId=-1, physicsClientId=client)
            # a quad in the board's frame, turned onto the table; PyBullet's texture v = 0 is
            # the image's last row (OpenGL's), the print's bottom edge at board y = height
            corners = np.array([[0, 0, 0], [width_m, 0, 0], [width_m, height_m, 0],
                                [0, height_m, 0]], float)
            visual = p.createVisualShape(
                p.GEOM_MESH, vertices=(corners @ R_tb.T).tolist(), indices=[0, 2, 1, 0, 3, 2],
                uvs=[[0, 1], [1, 1], [1, 0], [0, 0]], normals=[[0, 0, 1]] * 4,
                physicsClientId=client)
            body = p.createMultiBody(baseVisualShapeIndex=visual, basePosition=t_tb.tolist(),
                                     physicsClientId=client)
            p.changeVisualShape(body, -1, rgbaColor=[1, 1, 1, 1],
                                textureUniqueId=p.loadTexture(str(texture),
                                                              physicsClientId=client),
                                physicsClientId=client)
        view, projection = camera.pybullet_matrices()
        _, _, rgba, _, _ = p.getCameraImage(camera.width_px, camera.height_px, view,
                                            projection, shadow=0,
                                            renderer=p.ER_TINY_RENDERER,
                                            physicsClientId=client)
    finally:
        p.disconnect(client)
    rgba = np.reshape(np.asarray(rgba, np.uint8), (camera.height_px, camera.width_px, 4))
    return np.ascontiguousarray(rgba[..., :3])
