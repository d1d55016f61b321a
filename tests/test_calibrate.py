"""Camera calibration (topofold_perception.calibrate, ``topofold calibrate``) on synthetic views
whose truth is known: a lens and a mounted camera are chosen, the board is rendered through
them (tests/helpers/board_views.py), and the calibration must give them back."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from tests.helpers.board_views import random_views, render_view, rotation, undistort_exact
from topofold.cli import main
from topofold_perception.bridge import BridgeError, Calibration, load_calibration
from topofold_perception.calibrate import (
    BoardConfig,
    BoardPlacement,
    CalibrationError,
    Rectifier,
    board_corners_on_table,
    calibrate_intrinsics,
    detect_board,
    project_table_points,
    table_pose,
    table_pose_setting,
    with_table_pose,
)
from topofold_perception.types import CameraModel

SIZE = (480, 360)
K_TRUE = np.array([[400.0, 0.0, 243.0], [0.0, 396.0, 178.5], [0.0, 0.0, 1.0]])
D_TRUE = np.array([-0.27, 0.085, 0.0007, -0.0005, 0.0])
BOARD = BoardConfig()  # 7x5 squares of 40 mm, 30 mm markers
TABLE_BOARD = BoardConfig(7, 5, 0.06, 0.045)  # the larger print laid on the table
# The mounted camera: 1.0 m over the table point (0.05, -0.1), tilted 8 degrees about the
# table's x, seeing the table as the sim's camera does (image x along +x, image y along -y).
R_CAM_TABLE = rotation(np.array([1.0, 0.0, 0.0]), math.radians(8.0)) @ np.diag([1.0, -1, -1])
T_CAM_TABLE = -R_CAM_TABLE @ np.array([0.05, -0.1, 1.0])
PLACEMENT = BoardPlacement((-0.14, 0.10), math.radians(5.0), 0.003)


def _truth_calibration() -> Calibration:
    return Calibration(SIZE[0], SIZE[1], K_TRUE, "plumb_bob", D_TRUE, np.eye(3),
                       np.c_[K_TRUE, np.zeros(3)], R_CAM_TABLE, T_CAM_TABLE)


def _table_image(placement: BoardPlacement = PLACEMENT, board: BoardConfig = TABLE_BOARD,
                 seed: int = 1) -> np.ndarray:
    R_tb, t_tb = placement.board_to_table()
    return render_view(board, K_TRUE, D_TRUE, R_CAM_TABLE @ R_tb,
                       R_CAM_TABLE @ t_tb + T_CAM_TABLE, SIZE, noise_sigma=2.0,
                       rng=np.random.default_rng(seed), background=170)


@pytest.fixture(scope="module")
def view_images() -> list[np.ndarray]:
    rng = np.random.default_rng(0)
    return [render_view(BOARD, K_TRUE, D_TRUE, R, t, SIZE, noise_sigma=2.0, rng=rng)
            for R, t in random_views(BOARD, K_TRUE, SIZE, 14, rng, depth_m=(0.4, 0.7))]


@pytest.fixture(scope="module")
def fit(view_images):
    views = [detect_board(image, BOARD, f"view {i}") for i, image in enumerate(view_images)]
    assert all(v is not None for v in views)
    return calibrate_intrinsics(views)


def _table_errors_mm(calibration: Calibration) -> np.ndarray:
    """Where the calibration puts table points seen by the true camera: pixels of the raw
    image over the table, undistorted by the calibration's lens and cast onto the table by its
    pose, against the true points (the error a graph node's 3D gets)."""
    truth = _truth_calibration()
    gx, gy = np.meshgrid(np.linspace(-0.3, 0.4, 15), np.linspace(-0.4, 0.2, 13))
    points = np.c_[gx.ravel(), gy.ravel(), np.zeros(gx.size)]
    uv = project_table_points(truth, points)
    inside = ((uv >= 0) & (uv < np.array(SIZE))).all(axis=1)
    ideal = cv2.undistortPoints(uv[inside].reshape(-1, 1, 2), calibration.K, calibration.D,
                                P=calibration.K).reshape(-1, 2)
    camera = CameraModel(SIZE[0], SIZE[1], calibration.K, calibration.R_cam_table,
                         calibration.t_cam_table)
    return 1000 * np.linalg.norm(camera.pixel_to_table(ideal) - points[inside], axis=1)


def test_the_corners_are_numbered_as_the_board_lays_them_out():
    for board in (BOARD, BoardConfig(marker_m=0.0)):
        image = board.image(px_per_square=60, margin_px=30)
        view = detect_board(image, board)
        assert view is not None and len(view.ids) == board.corner_count
        # the print is the board at 1500 px/m from its outer corner (pixel centres at .5)
        expected = view.object_points[:, :2] * 60 / board.square_m + 30 - 0.5
        np.testing.assert_allclose(view.image_points, expected, atol=0.6)


def test_intrinsics_and_lens_come_back_from_views_of_the_board(fit):
    assert fit.rms_px < 0.3
    assert fit.dropped == ()
    assert fit.coverage > 0.6
    # every fitted intrinsic within 4 of its own standard deviations of the truth (fx fy cx
    # cy k1 k2 p1 p2), and the deviations small
    fitted = np.r_[fit.K[0, 0], fit.K[1, 1], fit.K[0, 2], fit.K[1, 2], fit.D[:4]]
    true = np.r_[K_TRUE[0, 0], K_TRUE[1, 1], K_TRUE[0, 2], K_TRUE[1, 2], D_TRUE[:4]]
    std = fit.std_intrinsics[:8]
    assert np.all(np.abs(fitted - true) < 4 * std), (fitted, true, std)
    assert std[0] < 0.01 * fit.K[0, 0] and std[4] < 0.02


def test_the_table_pose_puts_table_points_within_millimetres(fit):
    calibration = fit.calibration()
    view = detect_board(_table_image(), TABLE_BOARD, "table")
    pose = table_pose([view], calibration, [PLACEMENT], TABLE_BOARD)
    assert pose.rms_px < 0.3 and pose.warnings == ()
    assert pose.view_rms_px == (pytest.approx(pose.rms_px),)
    centre = -pose.R_cam_table.T @ pose.t_cam_table
    np.testing.assert_allclose(centre, [0.05, -0.1, 1.0], atol=0.03)
    assert pose.tilt_deg == pytest.approx(8.0, abs=1.5)
    assert pose.mm_per_px == pytest.approx(1000 * 1.0 / math.cos(math.radians(8)) / 400,
                                           rel=0.03)
    errors = _table_errors_mm(with_table_pose(calibration, pose))
    assert len(errors) > 60
    assert np.median(errors) < 1.5 and np.percentile(errors, 95) < 4.0
    # a second placement of the board, elsewhere on the table, fixes the tilt better: with
    # the true lens the pose is then exact to a fraction of a millimetre
    other = BoardPlacement((0.02, -0.3), math.radians(-10), 0.003)
    views = [view, detect_board(_table_image(other, seed=2), TABLE_BOARD, "table 2")]
    exact = table_pose(views, _truth_calibration(), [PLACEMENT, other], TABLE_BOARD)
    assert len(exact.view_rms_px) == 2
    np.testing.assert_allclose(-exact.R_cam_table.T @ exact.t_cam_table, [0.05, -0.1, 1.0],
                               atol=3e-3)
    assert np.percentile(_table_errors_mm(with_table_pose(_truth_calibration(), exact)),
                         95) < 0.5


def test_the_placement_of_the_board_moves_the_table_frame():
    """The same image read with the board said to lie 10 cm further along x and turned: the
    table frame moves so that the board's corners land where the placement says."""
    view = detect_board(_table_image(), TABLE_BOARD)
    truth = _truth_calibration()
    moved = BoardPlacement((PLACEMENT.origin_xy_m[0] + 0.1, PLACEMENT.origin_xy_m[1]),
                           PLACEMENT.yaw_rad + math.radians(30), PLACEMENT.thickness_m)
    for placement in (PLACEMENT, moved):
        pose = table_pose([view], truth, [placement], TABLE_BOARD)
        calibrated = with_table_pose(truth, pose)
        expected = project_table_points(calibrated, board_corners_on_table(view, placement))
        assert np.abs(expected - view.image_points).max() < 1.0
    # the camera, seen from the moved frame: p_T2 = Rz(30 deg) (p_T1 - t_1) + t_2
    pose = table_pose([view], truth, [moved], TABLE_BOARD)
    centre_before = -R_CAM_TABLE.T @ T_CAM_TABLE
    centre_after = -pose.R_cam_table.T @ pose.t_cam_table
    turn = rotation(np.array([0.0, 0.0, 1.0]), math.radians(30))
    t_1, t_2 = PLACEMENT.board_to_table()[1], moved.board_to_table()[1]
    np.testing.assert_allclose(centre_after, turn @ (centre_before - t_1) + t_2, atol=0.03)
    pose_before = table_pose([view], truth, [PLACEMENT], TABLE_BOARD)
    centre_read = -pose_before.R_cam_table.T @ pose_before.t_cam_table
    np.testing.assert_allclose(centre_after, turn @ (centre_read - t_1) + t_2, atol=1e-6)


def test_a_chessboard_is_refused_for_the_table_and_too_few_views_for_intrinsics(fit):
    chess = BoardConfig(7, 5, 0.06, 0.0)
    image = render_view(chess, K_TRUE, D_TRUE, *_placement_pose(), SIZE)
    view = detect_board(image, chess)
    assert view is not None
    with pytest.raises(CalibrationError, match="half turn"):
        table_pose([view], fit.calibration(), [PLACEMENT], chess)
    with pytest.raises(CalibrationError, match="6 needed"):
        calibrate_intrinsics([view] * 3)
    assert detect_board(np.full((240, 320), 128, np.uint8), BOARD) is None


def _placement_pose() -> tuple[np.ndarray, np.ndarray]:
    R_tb, t_tb = PLACEMENT.board_to_table()
    return R_CAM_TABLE @ R_tb, R_CAM_TABLE @ t_tb + T_CAM_TABLE


def test_a_view_far_worse_than_the_others_is_dropped(view_images):
    views = [detect_board(image, BOARD, f"view {i}") for i, image in enumerate(view_images)]
    bad = views[3]
    corrupted = bad.image_points.copy()
    corrupted[::2] += 4.0  # half its corners 4 px off: a mis-detection
    views[3] = type(bad)(corrupted, bad.object_points, bad.ids, bad.image_size, "bad view")
    fit = calibrate_intrinsics(views)
    assert fit.dropped == ("bad view",)
    assert fit.dropped_rms_px[0] > fit.outlier_bound_px
    assert "bad view" not in fit.sources and fit.rms_px < 0.3


def test_rectified_frames_are_a_pinhole_view():
    """The rectifier's output, read as an ideal pinhole of its K, has the board's corners
    where that pinhole projects them."""
    truth = _truth_calibration()
    rectifier = Rectifier(truth)
    assert not np.any(rectifier.rectified.D)
    np.testing.assert_array_equal(rectifier.rectified.R_cam_table, R_CAM_TABLE)
    raw = _table_image()
    rectified = rectifier(np.dstack([raw] * 3))
    assert rectified.shape == (*raw.shape, 3)
    view = detect_board(rectified, TABLE_BOARD)
    pinhole = CameraModel(SIZE[0], SIZE[1], rectifier.rectified.K, R_CAM_TABLE, T_CAM_TABLE)
    expected = pinhole.project(board_corners_on_table(view, PLACEMENT))
    assert np.abs(expected - view.image_points).max() < 0.6
    # and the raw image, taken as a pinhole, is off by pixels: what rectifying undoes
    raw_view = detect_board(raw, TABLE_BOARD)
    raw_pinhole = CameraModel(SIZE[0], SIZE[1], K_TRUE, R_CAM_TABLE, T_CAM_TABLE)
    off = raw_pinhole.project(board_corners_on_table(raw_view, PLACEMENT))
    assert np.abs(off - raw_view.image_points).max() > 3.0


def test_a_calibration_yaml_round_trips_and_gives_the_nodes_their_table_pose(tmp_path):
    truth = _truth_calibration()
    path = tmp_path / "camera.yaml"
    path.write_text(truth.to_yaml())
    back = load_calibration(path)
    for name in ("K", "D", "R", "P", "R_cam_table", "t_cam_table"):
        np.testing.assert_array_equal(getattr(back, name), getattr(truth, name))
    sim = ((1.0, 0, 0, 0, -1, 0, 0, 0, -1), (0.0, 0.0, 1.1))
    R, t = table_pose_setting(str(path), *sim, sim)
    np.testing.assert_array_equal(R, R_CAM_TABLE)
    R, t = table_pose_setting("", *sim, sim)
    np.testing.assert_array_equal(t, sim[1])
    with pytest.raises(BridgeError, match="once"):
        table_pose_setting(str(path), sim[0], (0.0, 0.0, 2.0), sim)
    no_pose = tmp_path / "no_pose.yaml"
    no_pose.write_text(Calibration(SIZE[0], SIZE[1], K_TRUE, "plumb_bob", D_TRUE, np.eye(3),
                                   np.c_[K_TRUE, np.zeros(3)]).to_yaml())
    with pytest.raises(BridgeError, match="calibrate table"):
        table_pose_setting(str(no_pose), *sim, sim)


def test_the_commands_write_a_calibration_the_bridge_loads(tmp_path, view_images, capsys):
    views = tmp_path / "views"
    views.mkdir()
    for i, image in enumerate(view_images):
        cv2.imwrite(str(views / f"v{i:02d}.png"), image)
    cv2.imwrite(str(views / "v00b.png"), view_images[0])  # the board held still: skipped
    table_png = tmp_path / "table.png"
    cv2.imwrite(str(table_png), _table_image())
    board_png = tmp_path / "board.png"
    yaml_path = tmp_path / "camera.yaml"
    assert main(["calibrate", "board", "--out", str(board_png), "--px-per-square", "80"]) == 0
    assert detect_board(cv2.imread(str(board_png)), BOARD) is not None
    assert main(["calibrate", "camera", str(views), "--out", str(yaml_path)]) == 0
    captured = capsys.readouterr()
    assert "14 views of 15 frames" in captured.out and "reprojection rms" in captured.out
    assert "(1 more held still)" in captured.err
    assert cv2.imread(str(tmp_path / "camera_report.png")) is not None
    assert main(["calibrate", "table", str(table_png), "--calibration", str(yaml_path),
                 "--out", str(yaml_path), "--origin=-0.14,0.10", "--yaw-deg", "5",
                 "--thickness-mm", "3", "--squares", "7x5", "--square-mm", "60",
                 "--marker-mm", "45", "--overlay", str(tmp_path / "table_check.png")]) == 0
    calibration = load_calibration(yaml_path)
    assert calibration.camera_model() is not None
    errors = _table_errors_mm(calibration)
    assert np.median(errors) < 2.0
    overlay = cv2.imread(str(tmp_path / "table_check.png"))
    assert overlay.shape[:2] == (SIZE[1], SIZE[0])
    assert main(["calibrate", "check", str(table_png), "--calibration", str(yaml_path),
                 "--overlay", str(tmp_path / "check.png")]) == 0
    # wrong board settings: one line saying what to check, exit 1
    code = main(["calibrate", "table", str(table_png), "--calibration", str(yaml_path),
                 "--out", str(tmp_path / "x.yaml"), "--dictionary", "DICT_5X5_50"])
    assert code == 1
    assert "the board is not found" in capsys.readouterr().err


def _seen_through(rgb: np.ndarray, K: np.ndarray, D: np.ndarray) -> np.ndarray:
    """A pinhole image (K) as a camera with the lens D and the same K would have taken it."""
    h, w = rgb.shape[:2]
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    ideal = undistort_exact(np.c_[u.ravel(), v.ravel()], K, D, K).reshape(h, w, 2) \
        .astype(np.float32)
    return cv2.remap(rgb, ideal[..., 0], ideal[..., 1], cv2.INTER_LINEAR,
                     borderMode=cv2.BORDER_REPLICATE)


SIM_LENS = np.array([-0.25, 0.06, 0.0, 0.0, 0.0])  # a webcam's barrel distortion


def test_the_committed_perception_reads_a_distorted_camera_once_rectified(sim_observation):
    """The sim's frame through a barrel lens: rectified, the committed network and assembly
    give the graph they give on the sim's own frame, with node positions as close to the
    truth; taken as a pinhole's, the nodes near the image's edges land centimetres off."""
    from topofold_perception.assembly import assemble_output
    from topofold_perception.infer import Perceiver
    from topofold_sim.camera import CameraConfig

    camera = CameraModel.from_sim(CameraConfig())
    rgb = sim_observation.frame.rgb
    h, w = rgb.shape[:2]
    distorted = _seen_through(rgb, camera.K, SIM_LENS)
    lens = Calibration(w, h, camera.K, "plumb_bob", SIM_LENS, np.eye(3),
                       np.c_[camera.K, np.zeros(3)], camera.R_cam_table, camera.t_cam_table)
    rectifier = Rectifier(lens)
    perceiver = Perceiver.load("topofold_perception/weights")
    truth = np.array([n.p for n in sim_observation.truth.nodes])

    def node_errors_mm(image: np.ndarray, K: np.ndarray) -> tuple[dict, np.ndarray]:
        extraction = assemble_output(perceiver.run(image), CameraModel(
            w, h, K, camera.R_cam_table, camera.t_cam_table))
        assert extraction.ok, extraction.failure
        p = np.array([n.p for n in extraction.graph.nodes])
        nearest = np.linalg.norm(p[:, None, :2] - truth[None, :, :2], axis=2).min(axis=1)
        return extraction.graph.count_by_type(), 1000 * nearest

    counts, sim_errors = node_errors_mm(rgb, camera.K)
    rect_counts, rect_errors = node_errors_mm(rectifier(distorted), rectifier.rectified.K)
    assert rect_counts == counts
    assert rect_errors.max() < sim_errors.max() + 4.0
    assert np.median(rect_errors) < np.median(sim_errors) + 2.0
    _, pinhole_errors = node_errors_mm(distorted, camera.K)
    assert pinhole_errors.max() > rect_errors.max() + 4.0


@pytest.mark.ros
@pytest.mark.parametrize("view", ["rectified", "overhead"])
def test_the_camera_bridge_publishes_rectified_frames_and_their_camera_info(
        ros_env, tmp_path, sim_observation, view):
    import subprocess
    import sys

    import rclpy
    from rclpy.node import Node
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import CameraInfo, Image

    from tests.helpers.ros_wait import spin_until
    from topofold.ros.common import stop_process_group
    from topofold_perception.bridge import OverheadView, decode_image
    from topofold_sim.camera import CameraConfig

    camera = CameraModel.from_sim(CameraConfig())
    if view == "rectified":  # the sim's camera with a lens
        frame = _seen_through(sim_observation.frame.rgb, camera.K, SIM_LENS)
        h, w = frame.shape[:2]
        lens = Calibration(w, h, camera.K, "plumb_bob", SIM_LENS, np.eye(3),
                           np.c_[camera.K, np.zeros(3)], camera.R_cam_table,
                           camera.t_cam_table)
    else:  # a tilted 480x360 camera, published as the sim camera's overhead view
        lens = Calibration(*SIZE, K_TRUE, "plumb_bob", D_TRUE, np.eye(3),
                           np.c_[K_TRUE, np.zeros(3)], R_CAM_TABLE,
                           -R_CAM_TABLE @ np.array([0.0, 0.15, 1.3]), "webcam",
                           OverheadView())
        frame = _real_camera_view(sim_observation.frame.rgb, camera, lens)
    folder = tmp_path / "frames"
    folder.mkdir()
    cv2.imwrite(str(folder / "000.png"), cv2.cvtColor(frame, cv2.COLOR_RGB2BGR))
    path = tmp_path / "camera.yaml"
    path.write_text(lens.to_yaml())
    rectifier = Rectifier(lens)
    bridge = subprocess.Popen(
        [sys.executable, "-m", "topofold_perception.node", "--ros-args", "-r",
         "__node:=camera_bridge", "-p", "role:=camera_bridge", "-p", f"source:={folder}",
         "-p", f"calibration:={path}", "-p", "loop:=true", "-p", "rate_hz:=10.0"],
        env=ros_env, start_new_session=True)
    rclpy.init()
    node = Node("calibrate_bridge_test")
    reliable = QoSProfile(depth=5, reliability=ReliabilityPolicy.RELIABLE)
    infos: list[CameraInfo] = []
    images: list[Image] = []
    node.create_subscription(CameraInfo, "/camera/color/camera_info", infos.append, reliable)
    node.create_subscription(Image, "/camera/color/image_raw", images.append, reliable)
    try:
        assert spin_until(node, lambda: infos and images, 60), "the bridge published nothing"
        info, image = infos[-1], images[-1]
        assert not np.any(info.d)
        np.testing.assert_allclose(np.reshape(info.k, (3, 3)), rectifier.rectified.K)
        np.testing.assert_allclose(np.reshape(info.p, (3, 4))[:, :3], rectifier.rectified.K)
        rgb = decode_image(image.encoding, image.height, image.width, image.step,
                           bytes(image.data))
        np.testing.assert_array_equal(rgb, rectifier(frame))
        assert (info.width, info.height) == (rectifier.rectified.width,
                                             rectifier.rectified.height)
        if view == "overhead":
            assert rgb.shape == sim_observation.frame.rgb.shape
            assert np.median(np.abs(rgb.astype(int) - sim_observation.frame.rgb)) <= 2
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
        stop_process_group(bridge)


@pytest.mark.parametrize("size_px", [256, 512])
def test_the_sims_own_renderer_gives_back_its_camera_pose(size_px):
    """The board as PyBullet's TinyRenderer draws it on the sim's table (a renderer that is
    not ours): ``table_pose`` with the sim camera's K finds the sim camera's pose. What is
    left is TinyRenderer's own offset from K, about a pixel up the image (measured with the
    same corners), so the bound is that pixel on the table."""
    from tests.helpers.board_views import pybullet_board_image
    from topofold_sim.camera import CameraConfig

    camera = CameraConfig(width_px=size_px, height_px=size_px)
    truth = CameraModel.from_sim(camera)
    board = BoardConfig(7, 5, 0.08, 0.06)
    placement = BoardPlacement((-0.25, 0.18), 0.0, 0.002)
    view = detect_board(pybullet_board_image(board, placement, camera), board)
    assert view is not None and len(view.ids) == board.corner_count
    K = truth.K
    calibration = Calibration(size_px, size_px, K, "plumb_bob", np.zeros(5), np.eye(3),
                              np.c_[K, np.zeros(3)])
    pose = table_pose([view], calibration, [placement], board)
    np.testing.assert_allclose(pose.R_cam_table, truth.R_cam_table, atol=0.005)
    np.testing.assert_allclose(pose.t_cam_table, truth.t_cam_table, atol=0.006)
    found = CameraModel(size_px, size_px, K, pose.R_cam_table, pose.t_cam_table)
    u, v = np.meshgrid(np.linspace(0, size_px - 1, 12), np.linspace(0, size_px - 1, 12))
    pixels = np.c_[u.ravel(), v.ravel()]
    errors = np.linalg.norm(found.pixel_to_table(pixels) - truth.pixel_to_table(pixels), axis=1)
    assert errors.max() < 2.0 * pose.mm_per_px / 1000


def test_ctrl_c_while_calibrating_from_a_device_calibrates_with_the_views_so_far(
        tmp_path, view_images, monkeypatch, capsys):
    """The user presses Ctrl-C while the board is searched for in a device's frame: the
    views found so far are calibrated, and the device is released."""
    from topofold_perception import calibrate_cli

    class Device:
        released = False

        def __init__(self) -> None:
            self.frames = iter(view_images)

        def read(self):
            return next(self.frames, None)

        def close(self) -> None:
            Device.released = True

    calls = []

    def detect(image, board, source=""):
        calls.append(source)
        if len(calls) == len(view_images):
            raise KeyboardInterrupt
        return detect_board(image, board, source)

    monkeypatch.setattr(calibrate_cli.FrameSource, "open",
                        staticmethod(lambda source, **kw: Device()))
    monkeypatch.setattr(calibrate_cli, "detect_board", detect)
    out = tmp_path / "camera.yaml"
    assert main(["calibrate", "camera", "/dev/video0", "--out", str(out)]) == 0
    captured = capsys.readouterr()
    assert "stopped: calibrating with the views so far" in captured.err
    n = len(view_images)  # the last frame was read, and interrupted in the board's search
    assert f"{n - 1} views of {n} frames" in captured.out
    assert Device.released and load_calibration(out).width == SIZE[0]


def _real_camera_view(sim_rgb: np.ndarray, sim: CameraModel, real: Calibration) -> np.ndarray:
    """What the tilted lens camera ``real`` sees of the sim's frame laid flat on the table:
    each of its pixels' rays meets the table, and the sim camera's pixel there is taken."""
    u, v = np.meshgrid(np.arange(real.width, dtype=np.float64),
                       np.arange(real.height, dtype=np.float64))
    ideal = undistort_exact(np.c_[u.ravel(), v.ravel()], real.K, real.D, real.K)
    pinhole = CameraModel(real.width, real.height, real.K, real.R_cam_table, real.t_cam_table)
    uv = sim.project(pinhole.pixel_to_table(ideal)).astype(np.float32)
    return cv2.remap(sim_rgb, uv[:, 0].reshape(real.height, real.width),
                     uv[:, 1].reshape(real.height, real.width), cv2.INTER_LINEAR,
                     borderMode=cv2.BORDER_REPLICATE)


def test_a_tilted_lens_camera_published_as_the_overhead_view_reads_as_the_sims(
        sim_observation, tmp_path):
    """A 640x480 camera with a barrel lens, 1.2 m up and tilted 8 degrees towards the table's
    middle, sees the sim's frame laid on the table. Its calibration asks for the overhead
    view at the sim camera's scale: the bridge's frame is then the sim's frame again, and the
    committed network reads the same graph from it at the same places on the table."""
    from topofold_perception.assembly import assemble_output
    from topofold_perception.bridge import SIM_PX_PER_M, OverheadView
    from topofold_perception.calibrate import published_calibration
    from topofold_perception.infer import Perceiver
    from topofold_sim.camera import CameraConfig

    sim_config = CameraConfig()
    assert SIM_PX_PER_M == pytest.approx(sim_config.fy_px / sim_config.height_m, rel=1e-12)
    sim = CameraModel.from_sim(sim_config)
    real = Calibration(640, 480, np.array([[520.0, 0, 322], [0, 515, 238], [0, 0, 1]]),
                       "plumb_bob", np.array([-0.28, 0.09, 0.0008, -0.0006, 0.0]), np.eye(3),
                       np.zeros((3, 4)), R_CAM_TABLE, -R_CAM_TABLE @ np.array([0.0, 0.15, 1.2]),
                       "webcam", OverheadView())
    raw = _real_camera_view(sim_observation.frame.rgb, sim, real)
    rectifier = Rectifier(real)
    published = rectifier(raw)
    assert published.shape == sim_observation.frame.rgb.shape and rectifier.outside == 0.0
    difference = np.abs(published.astype(int) - sim_observation.frame.rgb.astype(int))
    assert np.median(difference) <= 2 and np.percentile(difference, 99) < 20
    # the nodes downstream take the overhead camera's pose from the same YAML
    path = tmp_path / "webcam.yaml"
    path.write_text(real.to_yaml())
    sim_pose = (tuple(sim.R_cam_table.ravel()), tuple(sim.t_cam_table))
    R, t = table_pose_setting(str(path), *sim_pose, sim_pose)
    view = published_calibration(load_calibration(path))
    np.testing.assert_allclose(R, view.R_cam_table)
    camera = CameraModel(view.width, view.height, view.K, R, t)
    # a table point lands where the sim's camera puts it (the view's scale and centre)
    points = np.array([[0.0, 0.0, 0.0], [0.2, -0.1, 0.0], [-0.3, 0.25, 0.0]])
    np.testing.assert_allclose(camera.project(points), sim.project(points), atol=1e-6)
    perceiver = Perceiver.load("topofold_perception/weights")
    graphs = [assemble_output(perceiver.run(image), cam) for image, cam in
              ((sim_observation.frame.rgb, sim), (published, camera))]
    assert all(g.ok for g in graphs)
    assert graphs[1].graph.count_by_type() == graphs[0].graph.count_by_type()
    ours, theirs = (np.array([n.p for n in g.graph.nodes]) for g in graphs)
    nearest = np.linalg.norm(ours[:, None] - theirs[None], axis=2).min(axis=1)
    assert np.median(nearest) < 0.004 and nearest.max() < 0.015


def test_the_board_lies_on_the_table_as_the_placement_says():
    """Yaw 0: the board's x along the table's x, its printed top edge (board -y) facing the
    table's +y, its face up; yaw 90 degrees turns x onto the table's +y."""
    R, t = BoardPlacement((0.1, -0.2), 0.0, 0.004).board_to_table()
    np.testing.assert_allclose(R @ [1, 0, 0], [1, 0, 0], atol=1e-12)
    np.testing.assert_allclose(R @ [0, -1, 0], [0, 1, 0], atol=1e-12)
    np.testing.assert_allclose(R @ [0, 0, -1], [0, 0, 1], atol=1e-12)  # out of the board: up
    np.testing.assert_allclose(t, [0.1, -0.2, 0.004])
    R, _ = BoardPlacement(yaw_rad=math.pi / 2).board_to_table()
    np.testing.assert_allclose(R @ [1, 0, 0], [0, 1, 0], atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0)


def test_a_bad_view_is_kept_with_a_warning_when_too_few_would_remain(view_images):
    views = [detect_board(image, BOARD, f"view {i}") for i, image in enumerate(view_images)]
    bad = views[2]
    corrupted = bad.image_points.copy()
    corrupted[::2] += 4.0
    views = views[:5] + [type(bad)(corrupted, bad.object_points, bad.ids, bad.image_size,
                                   "bad view")]
    fit = calibrate_intrinsics(views)  # 6 views: dropping one leaves 5
    assert fit.dropped == () and "bad view" in fit.sources
    assert any("bad view" in w and "kept" in w for w in fit.warnings)


def test_camera_info_that_is_not_the_calibrations_published_camera_is_named():
    from topofold_perception.bridge import OverheadView
    from topofold_perception.calibrate import camera_info_mismatch, overhead_camera

    lens = _truth_calibration()
    assert camera_info_mismatch(lens, *SIZE, Rectifier(lens).rectified.K) is None
    assert "camera_info is 256x256" in camera_info_mismatch(lens, 256, 256, K_TRUE)
    overhead = Calibration(*SIZE, K_TRUE, "plumb_bob", D_TRUE, np.eye(3),
                           np.c_[K_TRUE, np.zeros(3)], R_CAM_TABLE, T_CAM_TABLE,
                           overhead=OverheadView())
    view = overhead_camera(overhead)
    assert camera_info_mismatch(overhead, 256, 256, view.K) is None
    assert "fx" in camera_info_mismatch(overhead, 256, 256, view.K * [[1.1], [1.1], [1]])
    pinhole = Calibration(*SIZE, K_TRUE, "plumb_bob", np.zeros(5), np.eye(3),
                          np.c_[K_TRUE, np.zeros(3)], R_CAM_TABLE, T_CAM_TABLE)
    assert camera_info_mismatch(pinhole, *SIZE, K_TRUE) is None


def test_table_with_two_placements_and_an_overhead_view_through_the_commands(
        tmp_path, fit, capsys):
    yaml_in = tmp_path / "camera.yaml"
    yaml_in.write_text(fit.calibration().to_yaml())
    other = BoardPlacement((0.02, -0.3), math.radians(-10), 0.003)
    images = []
    for k, placement in enumerate((PLACEMENT, other)):
        images.append(tmp_path / f"table_{k}.png")
        cv2.imwrite(str(images[-1]), _table_image(placement, seed=k + 1))
    board = ["--squares", "7x5", "--square-mm", "60", "--marker-mm", "45"]
    out = tmp_path / "table.yaml"
    overlay = tmp_path / "table.png"
    assert main(["calibrate", "table", *map(str, images), "--calibration", str(yaml_in),
                 "--out", str(out), "--origin=-0.14,0.10", "--origin=0.02,-0.3",
                 "--yaw-deg", "5", "--yaw-deg", "-10", "--thickness-mm", "3", *board,
                 "--overlay", str(overlay), "--overhead", "--overhead-centre=0.05,-0.1"]) == 0
    printed = capsys.readouterr().out
    assert "in 2 views" in printed and "overhead view 256x256" in printed
    calibration = load_calibration(out)
    assert calibration.overhead.centre_xy_m == (0.05, -0.1)
    assert np.percentile(_table_errors_mm(calibration), 95) < 1.5
    assert cv2.imread(str(tmp_path / "table_overhead.png")).shape == (256, 256, 3)
    published = tmp_path / "published.png"
    assert main(["calibrate", "check", str(images[0]), "--calibration", str(out),
                 "--overlay", str(tmp_path / "check.png"), "--published",
                 str(published)]) == 0
    assert cv2.imread(str(published)).shape == (256, 256, 3)
    assert main(["calibrate", "check", "--calibration", str(out)]) == 0
    summary = capsys.readouterr().out
    assert "the bridge publishes the overhead view: 256x256" in summary
    assert "% of it outside the camera" in summary and "lens: k1 -0.2" in summary
    # one --origin for two images, a picture that is not a PNG, a zero grid: one line each
    for argv, message in (
            (["table", *map(str, images), "--calibration", str(yaml_in), "--out",
              str(out), *board], "2 images and 1 --origin"),
            (["board", "--out", str(tmp_path / "board.pdf")], "written as PNG"),
            (["check", str(images[0]), "--calibration", str(out), "--overlay",
              str(tmp_path / "c.png"), "--grid-mm", "0"], "grid step must be positive")):
        assert main(["calibrate", *argv]) == 1
        assert message in capsys.readouterr().err


def test_a_device_is_asked_for_the_calibrated_size(monkeypatch):
    """A V4L2 device starts at its own default size; the bridge asks it for the
    calibration's, and one that will not give it is a clear error, not a stream of skipped
    frames."""
    from topofold_perception import bridge

    mjpg = cv2.VideoWriter_fourcc(*"MJPG")

    class Capture:
        """A webcam offering 640x480 in YUYV, and 1280x720 only in MJPG; asked for a size it
        lacks, it gives the nearest it has (as V4L2 drivers do)."""

        def __init__(self, index, api=None):
            self.asked = [640, 480]
            self.fourcc = 0

        def isOpened(self):
            return True

        def set(self, prop, value):
            if prop == cv2.CAP_PROP_FOURCC:
                self.fourcc = int(value)
            else:
                self.asked[{cv2.CAP_PROP_FRAME_WIDTH: 0, cv2.CAP_PROP_FRAME_HEIGHT: 1}[prop]] \
                    = int(value)

        def size(self):
            offered = [(640, 480)] + ([(1280, 720)] if self.fourcc == mjpg else [])
            return min(offered, key=lambda s: abs(s[0] - self.asked[0]) + abs(s[1] -
                                                                              self.asked[1]))

        def get(self, prop):
            width, height = self.size()
            return {cv2.CAP_PROP_FRAME_WIDTH: width, cv2.CAP_PROP_FRAME_HEIGHT: height,
                    cv2.CAP_PROP_FPS: 30.0}[prop]

        def release(self):
            pass

    monkeypatch.setattr(bridge.cv2, "VideoCapture", Capture)
    source = bridge.FrameSource.open("/dev/video0", device_size=(1280, 720))
    assert source._capture.size() == (1280, 720) and source._capture.fourcc == mjpg
    assert bridge.FrameSource.open("/dev/video0", device_size=(640, 480))._capture.fourcc == 0
    with pytest.raises(BridgeError, match="gives 640x480 frames, not the asked 800x600"):
        bridge.FrameSource.open("/dev/video0", device_size=(800, 600))



def test_a_live_camera_hands_out_its_newest_frame_not_its_queue():
    """A device read slower than it runs gives frames from its driver's queue, each older than
    the last; LiveFrames reads it as it runs and hands out only the newest, with its age."""
    import threading
    import time

    from topofold_perception.bridge import LiveFrames

    class Camera:
        """200 frames a second, numbered; frame k's pixels hold k."""

        description = "device fake"

        def __init__(self) -> None:
            self.count = 0
            self.done = threading.Event()

        def read(self):
            time.sleep(0.005)
            self.count += 1
            if self.count > 400:
                self.done.set()
                return None
            return np.full((4, 4, 3), self.count % 256, np.uint8)

    camera = Camera()
    live = LiveFrames(camera)
    try:
        time.sleep(0.1)
        frame, age = live.latest()
        assert camera.count - 2 <= int(frame[0, 0, 0]) <= camera.count  # the newest, not #1
        assert 0.0 <= age < 0.05
        assert live.latest() is None  # nothing new since
        time.sleep(0.03)
        newer, _ = live.latest()
        assert int(newer[0, 0, 0]) > int(frame[0, 0, 0])
        assert camera.done.wait(5.0)
        time.sleep(0.05)
        assert live.ended and "gave no more frames" in live.reason
    finally:
        live.close()
