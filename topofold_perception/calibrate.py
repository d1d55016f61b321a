"""Calibrating a real camera for the camera bridge: its intrinsics from views of a board, where
the table is from views of the board lying on it, and the frames the bridge publishes, rectified
or as an overhead view (no ROS here; the commands are ``topofold calibrate``,
``calibrate_cli.py``).

The sim's camera is an ideal pinhole whose pose is known; a real one has a lens that bends
straight lines and stands wherever it was mounted. The graph's 3D positions come from the
table pose and K, and the network saw only undistorted frames, so both matter:

1. ``calibrate_intrinsics``: K and the distortion (OpenCV's plumb_bob model, k1 k2 p1 p2 k3)
   from 15-40 views of a board held at varied positions, distances and tilts
   (``cv2.calibrateCameraExtended``), with the residual per view and the standard deviation of
   every intrinsic; a view far worse than the others is dropped and the fit redone once.
2. ``table_pose``: ``R_cam_table``, ``t_cam_table`` (p_cam = R p_table + t) from views of a
   ChArUco board lying flat on the table, each at a measured place (``BoardPlacement``), by
   ``cv2.solvePnP`` (IPPE, the planar solver, on one view, then Levenberg-Marquardt over the
   corners of all).
3. ``Rectifier``: each frame remapped to the ideal pinhole of ``getOptimalNewCameraMatrix``
   (alpha 0: every pixel of the result sees the scene), and the calibration it then has
   (no distortion, the new K), as ROS's ``image_proc`` rectifies; or, with the YAML's
   ``overhead_view``, to a virtual camera looking straight down at the sim camera's scale
   (``overhead_camera``).

Board frame (OpenCV's): the origin at the printed board's top-left outer corner, x along its
first row of squares, y down the printed page, z into the board. The table frame (DESIGN.md
section 3): z up, metres. ``BoardPlacement`` says where the board's origin lies on the table
and how it is turned: with yaw 0 the board's x runs along the table's +x and the printed top
edge faces the table's +y.

A ChArUco board (a chessboard with ArUco markers in its white squares) names every corner, so a
partly seen or half-turned board still gives each corner its place; a plain chessboard reads
the same under a half turn, which is harmless for intrinsics but would turn the table frame,
so ``table_pose`` refuses one.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import cv2
import numpy as np

from topofold.errors import TopofoldError
from topofold_perception.bridge import BridgeError, Calibration, load_calibration

# Fewer detected corners than this on a view and it is not used (a pose from a few corners of
# one square is unstable, and OpenCV needs 4 for a homography).
MIN_CORNERS_PER_VIEW = 8
# Views needed for intrinsics: 4 parameters of K and up to 5 of distortion, each view adds 6
# pose unknowns; ROS's camera_calibration also asks for a spread of views, checked below.
MIN_VIEWS = 6
# A view whose residual exceeds this multiple of the median view's (and 1 px) is dropped and
# the fit redone once: a motion-blurred or mis-detected frame, not the lens.
OUTLIER_VIEW_FACTOR = 3.0
OUTLIER_VIEW_FLOOR_PX = 1.0
# The spread of the views: the image is cut into COVERAGE_CELLS x COVERAGE_CELLS cells and a
# cell counts when a detected corner lies in it. Below the warning share the border distortion
# is extrapolated, not measured.
COVERAGE_CELLS = 4
COVERAGE_WARN = 0.6
# A residual past this (px) on the table view means the board was not flat, or the intrinsics
# belong to another camera or focus.
TABLE_RMS_WARN_PX = 1.0


class CalibrationError(TopofoldError):
    """Views or a board that cannot give a calibration (the message says what to change)."""


@dataclass(frozen=True)
class BoardConfig:
    """The printed board. ``marker_m`` > 0: a ChArUco board (markers of that side in the white
    squares, from ``dictionary``); 0: a plain chessboard. Sizes are of the print as measured."""

    squares_x: int = 7  # squares along the board's x (its first row)
    squares_y: int = 5  # squares along its y
    square_m: float = 0.04  # side of one square
    marker_m: float = 0.03  # side of one ArUco marker; 0 = a plain chessboard
    dictionary: str = "DICT_4X4_50"  # cv2.aruco's predefined dictionary

    def __post_init__(self) -> None:
        if self.squares_x < 3 or self.squares_y < 3:
            raise CalibrationError(f"a board needs at least 3x3 squares, got "
                                   f"{self.squares_x}x{self.squares_y}")
        if not (self.square_m > 0 and math.isfinite(self.square_m)):
            raise CalibrationError(f"square_m must be a positive length, got {self.square_m}")
        if not math.isfinite(self.marker_m) or self.marker_m < 0 \
                or (self.marker_m > 0 and self.marker_m >= self.square_m):
            raise CalibrationError(f"marker_m must be 0 (a chessboard) or smaller than the "
                                   f"square ({self.square_m} m), got {self.marker_m}")
        if self.marker_m > 0:
            if not hasattr(cv2.aruco, self.dictionary):
                raise CalibrationError(f"{self.dictionary!r} is not one of cv2.aruco's "
                                       f"dictionaries (e.g. DICT_4X4_50, DICT_5X5_100)")
            markers = (self.squares_x * self.squares_y) // 2
            size = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, self.dictionary))
            if markers > size.bytesList.shape[0]:
                raise CalibrationError(f"a {self.squares_x}x{self.squares_y} ChArUco board "
                                       f"needs {markers} markers and {self.dictionary} has "
                                       f"{size.bytesList.shape[0]}: take a larger dictionary")

    @property
    def charuco(self) -> bool:
        return self.marker_m > 0

    @property
    def inner_corners(self) -> tuple[int, int]:
        """(columns, rows) of the corners where four squares meet."""
        return self.squares_x - 1, self.squares_y - 1

    @property
    def corner_count(self) -> int:
        cols, rows = self.inner_corners
        return cols * rows

    def object_points(self) -> np.ndarray:
        """[N, 3] the inner corners in the board frame (m), row by row from the origin side:
        corner i is at ((i % cols + 1) s, (i // cols + 1) s, 0), as ChArUco numbers them."""
        cols, rows = self.inner_corners
        ix, iy = np.meshgrid(np.arange(cols), np.arange(rows))
        xy = (np.c_[ix.ravel(), iy.ravel()] + 1.0) * self.square_m
        return np.c_[xy, np.zeros(len(xy))]

    def charuco_board(self) -> cv2.aruco.CharucoBoard:
        if not self.charuco:
            raise CalibrationError("a plain chessboard has no ChArUco board")
        dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, self.dictionary))
        return cv2.aruco.CharucoBoard((self.squares_x, self.squares_y), self.square_m,
                                      self.marker_m, dictionary)

    def image(self, px_per_square: int = 200, margin_px: int | None = None) -> np.ndarray:
        """[H, W] uint8: the board to print (a white margin of half a square by default)."""
        if px_per_square < 20:
            raise CalibrationError(f"px_per_square {px_per_square} is too coarse to print "
                                   f"(markers need >= 20 px a square)")
        margin = px_per_square // 2 if margin_px is None else int(margin_px)
        size = (self.squares_x * px_per_square + 2 * margin,
                self.squares_y * px_per_square + 2 * margin)
        if self.charuco:
            return self.charuco_board().generateImage(size, marginSize=margin, borderBits=1)
        iy, ix = np.mgrid[0:self.squares_y, 0:self.squares_x]
        squares = np.where((ix + iy) % 2 == 0, 0, 255).astype(np.uint8)
        board = np.kron(squares, np.ones((px_per_square, px_per_square), np.uint8))
        return cv2.copyMakeBorder(board, margin, margin, margin, margin, cv2.BORDER_CONSTANT,
                                  value=255)


@dataclass(frozen=True)
class BoardView:
    """The board's corners found in one image: ``image_points`` [N, 2] px, ``object_points``
    [N, 3] m in the board frame, ``ids`` [N] the corners' numbers (see object_points)."""

    image_points: np.ndarray
    object_points: np.ndarray
    ids: np.ndarray
    image_size: tuple[int, int]  # (width, height)
    source: str = ""


def _gray(image: np.ndarray) -> np.ndarray:
    if image.ndim == 2:
        return image
    if image.ndim == 3 and image.shape[2] == 3:
        return cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
    raise CalibrationError(f"an image is [H, W] or [H, W, 3], got shape {image.shape}")


def detect_board(image: np.ndarray, board: BoardConfig, source: str = "") -> BoardView | None:
    """The board's corners in an RGB or gray image, or None where fewer than
    ``MIN_CORNERS_PER_VIEW`` are found (a ChArUco board may be partly in view)."""
    gray = _gray(image)
    size = (gray.shape[1], gray.shape[0])
    if board.charuco:
        detector = cv2.aruco.CharucoDetector(board.charuco_board())
        corners, ids, _, _ = detector.detectBoard(gray)
        if ids is None or len(ids) < MIN_CORNERS_PER_VIEW:
            return None
        ids = ids.ravel().astype(int)
        uv = corners.reshape(-1, 2).astype(np.float64)
    else:
        found, corners = cv2.findChessboardCornersSB(
            gray, board.inner_corners, flags=cv2.CALIB_CB_EXHAUSTIVE | cv2.CALIB_CB_ACCURACY)
        if not found:
            return None
        ids = np.arange(board.corner_count)
        uv = corners.reshape(-1, 2).astype(np.float64)
    return BoardView(uv, board.object_points()[ids], ids, size, source)


@dataclass(frozen=True)
class IntrinsicsFit:
    """What ``calibrate_intrinsics`` found: ``K`` [3, 3], ``D`` [5] (k1 k2 p1 p2 k3), the
    overall residual ``rms_px``, one per view used, the standard deviation of fx fy cx cy k1
    k2 p1 p2 k3, the image share the corners covered, the views used and those dropped (by
    source), and what to improve (``warnings``)."""

    width: int
    height: int
    K: np.ndarray
    D: np.ndarray
    rms_px: float
    view_rms_px: np.ndarray
    std_intrinsics: np.ndarray
    coverage: float
    sources: tuple[str, ...]
    dropped: tuple[str, ...] = ()
    dropped_rms_px: tuple[float, ...] = ()  # their residuals in the first fit
    outlier_bound_px: float = 0.0  # views over this residual in the first fit were dropped
    warnings: tuple[str, ...] = ()

    def calibration(self, name: str = "camera") -> Calibration:
        """As the bridge's Calibration (no table pose yet; ``table_pose`` adds it)."""
        P = np.c_[self.K, np.zeros(3)]
        return Calibration(self.width, self.height, self.K.copy(), "plumb_bob", self.D.copy(),
                           np.eye(3), P, name=name)


def board_moved(view: BoardView, previous: BoardView | None, min_px: float) -> bool:
    """Whether the board's corners moved by ``min_px`` or more on average since ``previous``
    (the corners both found): consecutive video frames of a board held still add no
    information to a calibration, only weight on one pose (ROS's camera_calibration skips
    them too)."""
    if previous is None:
        return True
    common, here, there = np.intersect1d(view.ids, previous.ids, return_indices=True)
    if len(common) < MIN_CORNERS_PER_VIEW:
        return True
    moved = np.linalg.norm(view.image_points[here] - previous.image_points[there], axis=1)
    return bool(moved.mean() >= min_px)


def coverage(views: Sequence[BoardView], size: tuple[int, int],
             cells: int = COVERAGE_CELLS) -> float:
    """The share of ``cells`` x ``cells`` image cells holding at least one detected corner."""
    width, height = size
    hit = np.zeros((cells, cells), bool)
    for view in views:
        cx = np.clip((view.image_points[:, 0] / width * cells).astype(int), 0, cells - 1)
        cy = np.clip((view.image_points[:, 1] / height * cells).astype(int), 0, cells - 1)
        hit[cy, cx] = True
    return float(hit.mean())


def _flags(k_coefficients: int) -> int:
    if k_coefficients not in (1, 2, 3):
        raise CalibrationError(f"k_coefficients is 1, 2 or 3 radial terms, got "
                               f"{k_coefficients}")
    flags = 0
    if k_coefficients < 3:
        flags |= cv2.CALIB_FIX_K3
    if k_coefficients < 2:
        flags |= cv2.CALIB_FIX_K2
    return flags


def _fit(views: Sequence[BoardView], size: tuple[int, int], flags: int):
    obj = [v.object_points.astype(np.float32).reshape(-1, 1, 3) for v in views]
    img = [v.image_points.astype(np.float32).reshape(-1, 1, 2) for v in views]
    try:
        rms, K, D, _, _, std_in, _, per_view = cv2.calibrateCameraExtended(
            obj, img, size, None, None, flags=flags)
    except cv2.error as err:
        raise CalibrationError(f"OpenCV could not fit the intrinsics ({err.msg.strip()}): "
                               f"take views with the board tilted in different directions") \
            from err
    return float(rms), K, D.ravel()[:5], std_in.ravel()[:9], per_view.ravel()


def calibrate_intrinsics(views: Sequence[BoardView], k_coefficients: int = 2
                         ) -> IntrinsicsFit:
    """K and the distortion from views of one board (all of one image size).

    ``k_coefficients``: the radial terms fitted (2: k1 k2, as ROS's camera_calibration does by
    default; 3 adds k3, for wide lenses with many views). Raises CalibrationError when there are
    too few views or sizes differ; weak spreads come back as ``warnings``.
    """
    views = [v for v in views if v is not None]
    if len(views) < MIN_VIEWS:
        raise CalibrationError(f"{len(views)} views with the board found, {MIN_VIEWS} needed: "
                               f"take more, with the board at different places, distances "
                               f"and tilts")
    sizes = {v.image_size for v in views}
    if len(sizes) > 1:
        raise CalibrationError(f"the views have different sizes {sorted(sizes)}: calibrate "
                               f"one resolution at a time")
    size = sizes.pop()
    flags = _flags(k_coefficients)
    rms, K, D, std_in, per_view = _fit(views, size, flags)
    bound = max(OUTLIER_VIEW_FACTOR * float(np.median(per_view)), OUTLIER_VIEW_FLOOR_PX)
    keep = per_view <= bound
    dropped = tuple(v.source for v, k in zip(views, keep, strict=True) if not k)
    dropped_rms = tuple(float(r) for r, k in zip(per_view, keep, strict=True) if not k)
    warnings = []
    if dropped and keep.sum() >= MIN_VIEWS:
        views = [v for v, k in zip(views, keep, strict=True) if k]
        rms, K, D, std_in, per_view = _fit(views, size, flags)
    elif dropped:
        warnings.append(f"{', '.join(dropped)}: over {bound:.2f} px, and kept because only "
                        f"{int(keep.sum())} views would remain ({MIN_VIEWS} needed): take "
                        f"more views")
        dropped, dropped_rms = (), ()
    cover = coverage(views, size)
    if cover < COVERAGE_WARN:
        warnings.append(f"the corners cover {cover:.0%} of the image: the distortion at the "
                        f"uncovered borders is extrapolated; add views with the board near "
                        f"the edges and corners")
    focal_std = float(max(std_in[0] / K[0, 0], std_in[1] / K[1, 1]))
    if focal_std > 0.01:
        warnings.append(f"the focal length is uncertain by {focal_std:.1%}: add views with "
                        f"the board tilted (30-45 degrees) in different directions")
    return IntrinsicsFit(size[0], size[1], K, D, rms, per_view, std_in, cover,
                         tuple(v.source for v in views), dropped, dropped_rms, bound,
                         tuple(warnings))


@dataclass(frozen=True)
class BoardPlacement:
    """Where the board lies on the table: its origin (the printed top-left outer corner) at
    ``origin_xy_m`` in the table frame, its x axis turned ``yaw_rad`` from the table's x
    (counter-clockwise seen from above), its printed face ``thickness_m`` above the table."""

    origin_xy_m: tuple[float, float] = (0.0, 0.0)
    yaw_rad: float = 0.0
    thickness_m: float = 0.0

    def __post_init__(self) -> None:
        values = (*self.origin_xy_m, self.yaw_rad, self.thickness_m)
        if len(self.origin_xy_m) != 2 or not all(math.isfinite(v) for v in values):
            raise CalibrationError(f"a board placement needs a finite origin (x, y), yaw and "
                                   f"thickness, got {self}")
        if self.thickness_m < 0:
            raise CalibrationError(f"thickness_m must be >= 0, got {self.thickness_m}")

    def board_to_table(self) -> tuple[np.ndarray, np.ndarray]:
        """(R, t): p_table = R p_board + t. The board's z points into it, so down."""
        c, s = math.cos(self.yaw_rad), math.sin(self.yaw_rad)
        yaw = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        flip = np.diag([1.0, -1.0, -1.0])  # printed y down the page -> table -y, z up
        t = np.array([self.origin_xy_m[0], self.origin_xy_m[1], self.thickness_m])
        return yaw @ flip, t


@dataclass(frozen=True)
class TablePose:
    """``R_cam_table`` [3, 3], ``t_cam_table`` [3] (p_cam = R p_table + t), the residual over
    all views and per view, the camera's height over the table, its tilt from looking
    straight down, and how far one pixel at the principal point reaches on the table (across
    the tilt; along it, 1/cos(tilt) farther)."""

    R_cam_table: np.ndarray
    t_cam_table: np.ndarray
    rms_px: float
    view_rms_px: tuple[float, ...]
    camera_height_m: float
    tilt_deg: float
    mm_per_px: float
    warnings: tuple[str, ...] = ()


def camera_in_table(R_cam_table: np.ndarray, t_cam_table: np.ndarray
                    ) -> tuple[np.ndarray, float]:
    """The camera's centre [3] in the table frame (m) and its tilt from looking straight
    down (degrees), from p_cam = R p_table + t."""
    R = np.asarray(R_cam_table, float)
    centre = -R.T @ np.asarray(t_cam_table, float)
    axis = R.T @ np.array([0.0, 0.0, 1.0])  # where it looks, in the table frame
    return centre, float(np.degrees(np.arccos(np.clip(-axis[2], -1.0, 1.0))))


def board_corners_on_table(view: BoardView, placement: BoardPlacement) -> np.ndarray:
    """[N, 3] the view's corners in the table frame, by the placement alone."""
    R_tb, t_tb = placement.board_to_table()
    return view.object_points @ R_tb.T + t_tb


def _rms(residual: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.sum(residual ** 2, axis=1))))


def table_pose(views: Sequence[BoardView], calibration: Calibration,
               placements: Sequence[BoardPlacement], board: BoardConfig) -> TablePose:
    """The table's pose in the camera from views of the board lying on the table, each at
    its measured placement (one view: the board's own pose; more, at places spread over the
    table: one pose through all their corners, which a small board's tilt alone does not fix
    as well). The camera must not move between the views."""
    if not board.charuco:
        raise CalibrationError("a plain chessboard reads the same under a half turn, so the "
                               "table frame could come out turned: lay a ChArUco board "
                               "(topofold calibrate board) on the table")
    if not views or len(views) != len(placements):
        raise CalibrationError(f"one placement per view: {len(views)} views, "
                               f"{len(placements)} placements")
    for view in views:
        if view.image_size != (calibration.width, calibration.height):
            raise CalibrationError(
                f"{view.source or 'the table view'} is {view.image_size[0]}x"
                f"{view.image_size[1]} and the calibration {calibration.width}x"
                f"{calibration.height}: take the views at the calibrated size")
        if len(view.ids) < MIN_CORNERS_PER_VIEW:
            raise CalibrationError(f"{len(view.ids)} corners of the board found in "
                                   f"{view.source or 'a view'}, {MIN_CORNERS_PER_VIEW} needed")
    K, D = calibration.K, calibration.D
    # a first pose from the view with the most corners, by the planar solver in its board's
    # frame, taken to the table frame; then every corner of every view refines it
    first = max(range(len(views)), key=lambda i: len(views[i].ids))
    table_points = np.concatenate([board_corners_on_table(v, p)
                                   for v, p in zip(views, placements, strict=True)])
    image_points = np.concatenate([v.image_points for v in views])
    try:
        ok, rvec, tvec = cv2.solvePnP(views[first].object_points, views[first].image_points,
                                      K, D, flags=cv2.SOLVEPNP_IPPE)
        if not ok:
            raise CalibrationError("OpenCV found no pose of the board (is it flat in view?)")
        R_tb, t_tb = placements[first].board_to_table()
        R_ct = cv2.Rodrigues(rvec)[0] @ R_tb.T
        t_ct = tvec.ravel() - R_ct @ t_tb
        rvec, tvec = cv2.solvePnPRefineLM(table_points, image_points, K, D,
                                          cv2.Rodrigues(R_ct)[0], t_ct.reshape(3, 1))
    except cv2.error as err:
        raise CalibrationError(f"OpenCV could not fit the board's pose ({err.msg.strip()}): "
                               f"the corners found may lie on one line; show more of the "
                               f"board") from err
    R_ct, t_ct = cv2.Rodrigues(rvec)[0], tvec.ravel()
    projected, _ = cv2.projectPoints(table_points, rvec, tvec, K, D)
    residual = projected.reshape(-1, 2) - image_points
    bounds = np.cumsum([0] + [len(v.ids) for v in views])
    view_rms = tuple(_rms(residual[a:b]) for a, b in zip(bounds[:-1], bounds[1:], strict=True))
    centre, tilt = camera_in_table(R_ct, t_ct)
    if centre[2] <= 0:
        raise CalibrationError(f"the camera comes out {centre[2]:.3f} m under the table: the "
                               f"board was seen from below, or its sizes are wrong")
    warnings = [f"{view.source or 'a view'}'s corners are {rms:.2f} px off the fitted pose: "
                f"is the board flat and its placement right, and are the intrinsics of this "
                f"camera at this focus?"
                for view, rms in zip(views, view_rms, strict=True) if rms > TABLE_RMS_WARN_PX]
    # a pixel at the principal point, on the table, across the tilt: the distance along the
    # ray over the focal length (along the tilt it is 1/cos(tilt) longer)
    along = float(centre[2] / max(math.cos(math.radians(tilt)), 1e-6))
    mm_per_px = 1000.0 * along / float(K[0, 0])
    return TablePose(R_ct, t_ct, _rms(residual), view_rms, float(centre[2]), tilt, mm_per_px,
                     tuple(warnings))


def with_table_pose(calibration: Calibration, pose: TablePose) -> Calibration:
    return replace(calibration, R_cam_table=np.asarray(pose.R_cam_table, float),
                   t_cam_table=np.asarray(pose.t_cam_table, float))


# The camera's own scale over the overhead view's past this ratio: the frame is blurred first
# so that resampling it down does not alias the fabric's texture.
ALIAS_RATIO = 1.25


def overhead_camera(calibration: Calibration) -> Calibration:
    """The virtual camera of ``calibration.overhead``: at the real camera's centre, looking
    straight down, no distortion; its K puts the view's centre point at the image centre at
    the view's scale."""
    view = calibration.overhead
    if view is None or calibration.R_cam_table is None or calibration.t_cam_table is None:
        raise CalibrationError("an overhead view needs the calibration's overhead_view and "
                               "table_pose")
    centre, _ = camera_in_table(calibration.R_cam_table, calibration.t_cam_table)
    if centre[2] <= 0:
        raise CalibrationError("the calibration's camera is not above the table")
    f = view.px_per_m * centre[2]
    cx = view.width / 2 + view.px_per_m * (centre[0] - view.centre_xy_m[0])
    cy = view.height / 2 - view.px_per_m * (centre[1] - view.centre_xy_m[1])
    K = np.array([[f, 0.0, cx], [0.0, f, cy], [0.0, 0.0, 1.0]])
    R_down = np.diag([1.0, -1.0, -1.0])  # the sim camera's: image x = +x, image y = -y
    return Calibration(view.width, view.height, K, "plumb_bob", np.zeros(5), np.eye(3),
                       np.c_[K, np.zeros(3)], R_down, -R_down @ centre,
                       f"{calibration.name}_overhead")


def published_calibration(calibration: Calibration) -> Calibration:
    """What the camera bridge's frames are a view of, as far as the table pose goes: the
    overhead camera when the YAML asks for one, else the camera itself (rectifying a lens in
    place does not turn it)."""
    return overhead_camera(calibration) if calibration.overhead is not None else calibration


def camera_info_mismatch(calibration: Calibration, width: int, height: int,
                         K: np.ndarray) -> str | None:
    """Why a camera_info (size, K) is not what the camera bridge publishes with this
    calibration YAML, or None: the overhead camera, the camera itself, or for a rectified
    lens its size (the rectified K depends on the bridge's ``rectify_alpha``)."""
    expected = overhead_camera(calibration) if calibration.overhead is not None \
        else calibration
    if (width, height) != (expected.width, expected.height):
        return (f"camera_info is {width}x{height} and the calibration's published camera "
                f"{expected.width}x{expected.height}")
    K_known = calibration.overhead is not None or not has_distortion(calibration)
    if K_known and not np.allclose(np.asarray(K, float), expected.K, rtol=1e-6, atol=1e-6):
        return (f"camera_info's fx {float(np.asarray(K)[0, 0]):.2f} px is not the "
                f"calibration's {float(expected.K[0, 0]):.2f}")
    return None


def table_pose_setting(calibration: str, R_cam_table: Sequence[float],
                       t_cam_table: Sequence[float],
                       defaults: tuple[Sequence[float], Sequence[float]]
                       ) -> tuple[np.ndarray, np.ndarray]:
    """The table pose (R [3, 3], t [3]) a node downstream of the bridge runs with: that of
    the calibration YAML ``calibration`` as the bridge publishes it (see
    ``published_calibration``) when one is named, else ``R_cam_table`` (9 numbers, row-major)
    and ``t_cam_table`` (3). Naming both a calibration and a pose other than ``defaults`` is
    an error: one of them would be ignored."""
    R = np.asarray(R_cam_table, float)
    t = np.asarray(t_cam_table, float)
    if R.size != 9 or t.size != 3:
        raise BridgeError(f"R_cam_table needs 9 numbers and t_cam_table 3, got {R.size} and "
                          f"{t.size}")
    if not calibration:
        return R.reshape(3, 3), t
    if not (np.array_equal(R.ravel(), np.asarray(defaults[0], float).ravel())
            and np.array_equal(t, np.asarray(defaults[1], float))):
        raise BridgeError(f"both calibration ({calibration}) and R_cam_table/t_cam_table are "
                          f"set: give the table pose once")
    published = published_calibration(load_calibration(calibration))
    if published.R_cam_table is None or published.t_cam_table is None:
        raise BridgeError(f"{calibration} has no table_pose: run topofold calibrate table "
                          f"with the board lying on the table")
    return published.R_cam_table, published.t_cam_table


class Rectifier:
    """Frames of a real camera remapped to an ideal pinhole.

    Without an overhead view: the same size, the lens undone; ``alpha`` as in
    ``cv2.getOptimalNewCameraMatrix``: 0 keeps only pixels that see the scene (no black
    borders, which the network never saw), 1 keeps every source pixel. ``rectified`` is then
    the calibration of the output frames: the new K, no distortion, the same table pose.

    With ``calibration.overhead``: the frames of the overhead camera (``overhead_camera``),
    the lens undone and the view turned to look straight down (``initUndistortRectifyMap``'s
    rotation); ``alpha`` does not apply (the view's size and scale are its own). Where it
    sees past the camera's image it is black; ``outside`` is that share.
    """

    def __init__(self, calibration: Calibration, alpha: float = 0.0) -> None:
        if not 0.0 <= alpha <= 1.0:
            raise CalibrationError(f"alpha is between 0 and 1, got {alpha}")
        size = (calibration.width, calibration.height)
        self._blur_sigma = 0.0
        self.outside = 0.0
        if calibration.overhead is None:
            K_new, _ = cv2.getOptimalNewCameraMatrix(calibration.K, calibration.D, size,
                                                     alpha, size)
            self._maps = cv2.initUndistortRectifyMap(calibration.K, calibration.D,
                                                     np.eye(3), K_new, size, cv2.CV_16SC2)
            self.rectified = replace(calibration, K=K_new, D=np.zeros(5), R=np.eye(3),
                                     P=np.c_[K_new, np.zeros(3)])
            return
        view = overhead_camera(calibration)
        # a rotation from the real camera's frame to the overhead one's
        R_rect = view.R_cam_table @ np.asarray(calibration.R_cam_table, float).T
        out = (view.width, view.height)
        self._maps = cv2.initUndistortRectifyMap(calibration.K, calibration.D, R_rect, view.K,
                                                 out, cv2.CV_32FC1)
        map_x, map_y = self._maps
        self.outside = float(np.mean((map_x < 0) | (map_y < 0) | (map_x > size[0] - 1)
                                     | (map_y > size[1] - 1)))
        # the camera's own scale at the view's centre point: its focal over the distance
        camera_centre, _ = camera_in_table(view.R_cam_table, view.t_cam_table)
        target = np.array([*calibration.overhead.centre_xy_m, 0.0])
        distance_m = float(np.linalg.norm(camera_centre - target))
        ratio = float(calibration.K[0, 0]) / distance_m / calibration.overhead.px_per_m
        if ratio > ALIAS_RATIO:
            self._blur_sigma = 0.5 * math.sqrt(ratio ** 2 - 1.0)
        self.rectified = view

    def __call__(self, frame: np.ndarray) -> np.ndarray:
        """[H, W, 3] uint8 of the camera -> the published frame."""
        if self._blur_sigma > 0:
            frame = cv2.GaussianBlur(frame, (0, 0), self._blur_sigma)
        return cv2.remap(frame, self._maps[0], self._maps[1], cv2.INTER_LINEAR,
                         borderMode=cv2.BORDER_CONSTANT)


def has_distortion(calibration: Calibration) -> bool:
    return bool(np.any(np.abs(calibration.D) > 0))


def describe_calibration(calibration: Calibration) -> list[str]:
    """What a calibration holds and what the camera bridge will publish with it, in lines."""
    K, D = calibration.K, calibration.D
    lines = [f"{calibration.name}: {calibration.width}x{calibration.height}, fx {K[0, 0]:.2f} "
             f"fy {K[1, 1]:.2f} cx {K[0, 2]:.2f} cy {K[1, 2]:.2f} px"]
    if has_distortion(calibration):
        w, h = calibration.width, calibration.height
        corners = np.array([[0, 0], [w - 1, 0], [0, h - 1], [w - 1, h - 1]], float)
        ideal = cv2.undistortPoints(corners.reshape(-1, 1, 2), K, D, P=K).reshape(-1, 2)
        lines.append(f"  lens: k1 {D[0]:+.4f} k2 {D[1]:+.4f}; it moves the image corners by "
                     f"up to {np.linalg.norm(ideal - corners, axis=1).max():.1f} px")
    else:
        lines.append("  lens: no distortion (an ideal pinhole)")
    if calibration.R_cam_table is None:
        lines.append("  table pose: none; the extractor and tracker need one (topofold "
                     "calibrate table)")
    else:
        centre, tilt = camera_in_table(calibration.R_cam_table, calibration.t_cam_table)
        lines.append(f"  table pose: the camera at ({centre[0]:+.3f}, {centre[1]:+.3f}, "
                     f"{centre[2]:.3f}) m, {tilt:.1f} deg from looking straight down")
    if calibration.overhead is not None:
        rectifier = Rectifier(calibration)
        o, view = calibration.overhead, rectifier.rectified
        lines.append(f"  the bridge publishes the overhead view: {o.width}x{o.height} px at "
                     f"{o.px_per_m:.1f} px/m around ({o.centre_xy_m[0]:g}, "
                     f"{o.centre_xy_m[1]:g}) m, fx {view.K[0, 0]:.1f}; "
                     f"{rectifier.outside:.0%} of it outside the camera's image")
    elif has_distortion(calibration):
        rectified = Rectifier(calibration).rectified
        lines.append(f"  the bridge publishes the frames rectified: fx {rectified.K[0, 0]:.1f} "
                     f"px, no distortion (with its defaults rectify:=true, rectify_alpha:=0)")
    else:
        lines.append("  the bridge publishes the frames as they come")
    return lines


# --- pictures to check by eye --------------------------------------------------------------

def draw_view(image: np.ndarray, view: BoardView | None, label: str = "") -> np.ndarray:
    """The image with the found corners (green) and the corner 0 (red), and a label."""
    out = cv2.cvtColor(image, cv2.COLOR_GRAY2RGB) if image.ndim == 2 else image.copy()
    scale = max(1, round(max(out.shape[:2]) / 400))
    if view is not None:
        for (u, v), i in zip(view.image_points, view.ids, strict=True):
            color = (255, 0, 0) if i == 0 else (0, 200, 0)
            cv2.circle(out, (round(u), round(v)), 2 * scale, color, -1, cv2.LINE_AA)
    text = label or ("no board" if view is None else f"{len(view.ids)} corners")
    cv2.putText(out, text, (6, 16 * scale), cv2.FONT_HERSHEY_SIMPLEX, 0.45 * scale,
                (255, 255, 0), max(1, scale // 2), cv2.LINE_AA)
    return out


def project_table_points(calibration: Calibration, p_table: np.ndarray) -> np.ndarray:
    """[N, 3] table points -> [N, 2] pixels of the raw (distorted) image."""
    if calibration.R_cam_table is None or calibration.t_cam_table is None:
        raise CalibrationError("the calibration has no table_pose: run topofold calibrate "
                               "table first")
    rvec = cv2.Rodrigues(np.asarray(calibration.R_cam_table, float))[0]
    uv, _ = cv2.projectPoints(np.asarray(p_table, float).reshape(-1, 1, 3), rvec,
                              np.asarray(calibration.t_cam_table, float), calibration.K,
                              calibration.D)
    return uv.reshape(-1, 2)


def draw_table_check(image: np.ndarray, calibration: Calibration,
                     marks: dict[str, tuple[float, float, float]] | None = None,
                     grid_m: float = 0.1, extent_m: float = 1.0,
                     found_px: np.ndarray | None = None,
                     expected_px: np.ndarray | None = None,
                     skeleton_m: np.ndarray | None = None) -> np.ndarray:
    """The image with the table plane's grid every ``grid_m`` (grey), its x (red) and y
    (green) axes from the origin, named table points ``marks`` (e.g. the robot's base), board
    corners where they were found (``found_px``, yellow rings) and where the calibration puts
    them (``expected_px``, blue dots), and a chain of table-frame points (``skeleton_m`` [K, 3],
    orange with dots at the points: the arm by its kinematics, to lay over the arm seen)."""
    out = cv2.cvtColor(image, cv2.COLOR_GRAY2RGB) if image.ndim == 2 else image.copy()
    h, w = out.shape[:2]
    scale = max(1, round(max(h, w) / 400))
    if not grid_m > 0:
        raise CalibrationError(f"the grid step must be positive, got {grid_m} m")
    ticks = np.arange(-extent_m, extent_m + 1e-9, grid_m)
    line = np.linspace(-extent_m, extent_m, 80)

    def polyline(points: np.ndarray, color: tuple[int, int, int], width: int) -> None:
        cam = (np.asarray(calibration.R_cam_table) @ points.T).T + calibration.t_cam_table
        uv = project_table_points(calibration, points)
        # points behind the camera or far outside the frame (where the lens model no longer
        # holds) are not drawn
        inside = (cam[:, 2] > 1e-3) & (np.abs(uv) < 2 * max(h, w)).all(axis=1)
        for a, b, ok in zip(uv[:-1], uv[1:], inside[:-1] & inside[1:], strict=True):
            if ok:
                cv2.line(out, (round(a[0]), round(a[1])), (round(b[0]), round(b[1])), color,
                         width, cv2.LINE_AA)

    for tick in ticks:
        polyline(np.c_[np.full_like(line, tick), line, np.zeros_like(line)], (150, 150, 150), 1)
        polyline(np.c_[line, np.full_like(line, tick), np.zeros_like(line)], (150, 150, 150), 1)
    axis = np.linspace(0.0, max(grid_m, 0.1), 20)
    polyline(np.c_[axis, 0 * axis, 0 * axis], (255, 0, 0), 2 * scale)
    polyline(np.c_[0 * axis, axis, 0 * axis], (0, 200, 0), 2 * scale)
    if skeleton_m is not None and len(skeleton_m):
        chain = np.asarray(skeleton_m, dtype=float)
        steps = np.linspace(0.0, 1.0, 12)[:, None]
        for a, b in zip(chain[:-1], chain[1:], strict=True):
            polyline(a + steps * (b - a), (255, 140, 0), 2 * scale)
        for u, v in project_table_points(calibration, chain):
            if abs(u) < 2 * w and abs(v) < 2 * h:
                cv2.circle(out, (round(u), round(v)), 2 * scale, (255, 140, 0), -1, cv2.LINE_AA)
    for name, point in (marks or {}).items():
        u, v = project_table_points(calibration, np.array([point]))[0]
        if abs(u) < 2 * w and abs(v) < 2 * h:
            cv2.drawMarker(out, (round(u), round(v)), (255, 0, 255), cv2.MARKER_CROSS,
                           12 * scale, 2)
            cv2.putText(out, name, (round(u) + 6, round(v) - 6), cv2.FONT_HERSHEY_SIMPLEX,
                        0.4 * scale, (255, 0, 255), 1, cv2.LINE_AA)
    for u, v in ([] if found_px is None else found_px):
        cv2.circle(out, (round(u), round(v)), 3 * scale, (255, 255, 0), 1, cv2.LINE_AA)
    for u, v in ([] if expected_px is None else expected_px):
        cv2.circle(out, (round(u), round(v)), scale, (0, 80, 255), -1, cv2.LINE_AA)
    return out


def draw_intrinsics_report(fit: IntrinsicsFit, views: Sequence[BoardView], path) -> None:
    """A PNG of an intrinsics fit, to judge it by eye: every view's corners over the image
    (cells without a corner shaded: the lens is extrapolated there), the residual of each view
    (dropped ones red, against the bound), and how far the lens moves each pixel."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    w, h = fit.width, fit.height
    used = set(fit.sources)
    fig, axes = plt.subplots(1, 3, figsize=(14, 4.2))
    ax = axes[0]
    cells = COVERAGE_CELLS
    hit = np.zeros((cells, cells), bool)
    for k, view in enumerate(views):
        colour = plt.cm.tab20(k % 20) if view.source in used else (0.6, 0.6, 0.6, 1.0)
        ax.scatter(view.image_points[:, 0], view.image_points[:, 1], s=4, color=colour)
        if view.source in used:
            cx = np.clip((view.image_points[:, 0] / w * cells).astype(int), 0, cells - 1)
            cy = np.clip((view.image_points[:, 1] / h * cells).astype(int), 0, cells - 1)
            hit[cy, cx] = True
    for iy, ix in zip(*np.nonzero(~hit), strict=True):
        ax.add_patch(plt.Rectangle((ix * w / cells, iy * h / cells), w / cells, h / cells,
                                   color="tab:red", alpha=0.15))
    ax.set_xlim(0, w)
    ax.set_ylim(h, 0)
    ax.set_aspect("equal")
    ax.set_title(f"corners of {len(used)} views: {fit.coverage:.0%} of the cells "
                 f"(red: none)", fontsize=9)
    ax = axes[1]
    sources = [v.source for v in views]
    rms = {**dict(zip(fit.dropped, fit.dropped_rms_px, strict=True)),
           **dict(zip(fit.sources, fit.view_rms_px, strict=True))}
    colours = ["tab:blue" if s in used else "tab:red" for s in sources]
    ax.bar(range(len(sources)), [rms.get(s, 0.0) for s in sources], color=colours)
    ax.axhline(fit.outlier_bound_px, color="tab:red", ls="--", lw=0.8,
               label=f"drop bound {fit.outlier_bound_px:.2f} px")
    ax.axhline(fit.rms_px, color="k", lw=0.8, label=f"overall {fit.rms_px:.3f} px")
    ax.set_xlabel("view")
    ax.set_ylabel("reprojection rms (px)")
    ax.set_title(f"residual per view ({len(fit.dropped)} dropped, red)", fontsize=9)
    ax.legend(fontsize=8)
    ax = axes[2]
    u, v = np.meshgrid(np.linspace(0, w - 1, 64), np.linspace(0, h - 1, 48))
    pixels = np.c_[u.ravel(), v.ravel()].reshape(-1, 1, 2)
    ideal = cv2.undistortPoints(pixels, fit.K, fit.D, P=fit.K).reshape(-1, 2)
    shift = np.linalg.norm(ideal - pixels.reshape(-1, 2), axis=1).reshape(u.shape)
    image = ax.imshow(shift, extent=(0, w, h, 0), cmap="magma")
    fig.colorbar(image, ax=ax, label="px the lens moves the pixel")
    ax.set_title(f"the lens: fx {fit.K[0, 0]:.1f}, k1 {fit.D[0]:+.3f}, k2 {fit.D[1]:+.3f}",
                 fontsize=9)
    fig.tight_layout()
    try:
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(path, dpi=80)
    except OSError as err:
        raise CalibrationError(f"cannot write {path}: {err}") from err
    finally:
        plt.close(fig)

