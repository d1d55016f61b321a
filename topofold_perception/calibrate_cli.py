"""``topofold calibrate``: a real camera's calibration YAML for the camera bridge, from views of
a printed board (the method is in ``calibrate.py``).

    topofold calibrate board --out board.png                  # print it; measure a square
    topofold calibrate camera runs/calib/ --out camera.yaml   # 10-40 views, board moved about
    topofold calibrate table runs/table.png --calibration camera.yaml --out camera.yaml \\
        --origin=-0.14,0.1                                    # the board flat on the table
    topofold calibrate check runs/frame.png --calibration camera.yaml --overlay check.png
    topofold launch perception -p camera_bridge.source:=/dev/video0 \\
        -p '*.calibration:=camera.yaml'
    topofold calibrate touch --out touches.yaml --corners 0,5,18,23 --origin=-0.14,0.1
                                                              # the arm's tool on each corner
    topofold calibrate robot touches.yaml --out robot.yaml    # where the arm stands
    topofold fold --robot-base robot.yaml
"""

from __future__ import annotations

import argparse
import math
import sys
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import yaml

from topofold_control.arm import Workspace
from topofold_control.base_calibration import (
    STILL_RAD,
    BaseCalibrationError,
    BaseFit,
    Touch,
    describe_fit,
    fit_base,
    load_touches,
    panda_joint_angles,
    still_reading,
    tool_points_in_base,
    touches_to_yaml,
)
from topofold_perception.bridge import (
    IMAGE_SUFFIXES,
    SIM_PX_PER_M,
    BridgeError,
    FrameSource,
    OverheadView,
    load_calibration,
)
from topofold_perception.calibrate import (
    MIN_CORNERS_PER_VIEW,
    BoardConfig,
    BoardPlacement,
    BoardView,
    CalibrationError,
    Rectifier,
    board_corners_on_table,
    board_moved,
    calibrate_intrinsics,
    camera_in_table,
    describe_calibration,
    detect_board,
    draw_intrinsics_report,
    draw_table_check,
    draw_view,
    project_table_points,
    table_pose,
    with_table_pose,
)
from topofold_sim import panda
from topofold_sim.errors import SimError

DEFAULT_MAX_VIEWS = 40  # calibrateCamera's cost grows with the views; 40 spread ones suffice
DEFAULT_MIN_MOVE_PX = 5.0
OUTSIDE_WARN = 0.05  # an overhead view this much outside the camera's image is worth a word


def _board_arguments(p: argparse.ArgumentParser) -> None:
    d = BoardConfig()
    g = p.add_argument_group("the board (as printed and measured)")
    g.add_argument("--squares", default=f"{d.squares_x}x{d.squares_y}",
                   help="squares along x and y, e.g. 7x5 (default %(default)s)")
    g.add_argument("--square-mm", type=float, default=d.square_m * 1000,
                   help="a square's side as measured on the print (default %(default)g)")
    g.add_argument("--marker-mm", type=float, default=d.marker_m * 1000,
                   help="an ArUco marker's side (default %(default)g)")
    g.add_argument("--dictionary", default=d.dictionary, help="default %(default)s")
    g.add_argument("--chessboard", action="store_true",
                   help="a plain chessboard (no markers): intrinsics only")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    verbs = parser.add_subparsers(dest="verb", metavar="VERB", required=True)

    p = verbs.add_parser("board", help="write the ChArUco board to print")
    p.add_argument("--out", type=Path, required=True, help="PNG to write")
    p.add_argument("--px-per-square", type=int, default=200)
    _board_arguments(p)

    p = verbs.add_parser("camera", help="intrinsics and distortion from views of the board")
    p.add_argument("sources", nargs="+",
                   help="image files, image folders, videos or a V4L2 device")
    p.add_argument("--out", type=Path, required=True, help="calibration YAML to write")
    p.add_argument("--size", default=None,
                   help="WxH: the resolution to ask a V4L2 device for (the one the bridge "
                        "will run it at; default the device's own; files keep theirs)")
    p.add_argument("--every", type=int, default=1,
                   help="take every Nth frame of a folder, video or device (default 1)")
    p.add_argument("--max-frames", type=int, default=0,
                   help="stop reading after this many frames (0: to the end; a device runs "
                        "until Ctrl-C, which calibrates with the views so far)")
    p.add_argument("--min-move-px", type=float, default=DEFAULT_MIN_MOVE_PX,
                   help="skip a view whose corners moved less than this on average since the "
                        "last view kept: the board held still (default %(default)g)")
    p.add_argument("--max-views", type=int, default=DEFAULT_MAX_VIEWS,
                   help="use at most this many views, evenly spread (default %(default)s)")
    p.add_argument("--k-coefficients", type=int, choices=(1, 2, 3), default=2,
                   help="radial distortion terms (default 2, as ROS's camera_calibration)")
    p.add_argument("--name", default="camera", help="camera_name in the YAML")
    p.add_argument("--overlays", type=Path, default=None,
                   help="folder for each view with its corners drawn")
    p.add_argument("--report", type=Path, default=None,
                   help="PNG of the fit: the views' corners over the image, the residual per "
                        "view, the lens (default: OUT's name with _report.png)")
    _board_arguments(p)

    p = verbs.add_parser("table", help="where the table is, from the board lying on it")
    p.add_argument("images", type=Path, nargs="+",
                   help="images of the board flat on the table, the camera fixed; several, "
                        "with the board moved between them (one --origin each), fix the "
                        "table's tilt better than one")
    p.add_argument("--calibration", type=Path, required=True,
                   help="the camera's calibration YAML (topofold calibrate camera)")
    p.add_argument("--out", type=Path, required=True,
                   help="YAML to write: the calibration with its table_pose (may be the same "
                        "file)")
    p.add_argument("--origin", action="append", default=None,
                   help="X,Y (m): where the board's printed top-left outer corner lies in the "
                        "table frame, once per image (default 0,0; negative: "
                        "--origin=-0.1,0.2)")
    p.add_argument("--yaw-deg", type=float, action="append", default=None,
                   help="the board's x axis from the table's x, counter-clockwise from above: "
                        "once for all images or once per image (default 0)")
    p.add_argument("--thickness-mm", type=float, default=0.0,
                   help="the board's printed face above the table (default 0)")
    p.add_argument("--overlay", type=Path, default=None,
                   help="PNG: the table grid, axes and robot base drawn on the first image, "
                        "every view's corners found and expected (and, with --overhead, "
                        "NAME_overhead.png: the first image as the bridge will publish it)")
    _robot_base_argument(p)
    g = p.add_argument_group("an overhead view: the bridge publishes a tilted camera as if it "
                             "looked straight down at the sim camera's scale, the view the "
                             "network was trained on")
    g.add_argument("--overhead", action="store_true", help="write an overhead_view")
    g.add_argument("--overhead-size", default="256x256", help="WxH px (default %(default)s)")
    g.add_argument("--overhead-px-per-m", type=float, default=SIM_PX_PER_M,
                   help="px per metre of table (default %(default).1f, the sim camera's)")
    g.add_argument("--overhead-centre", default="0,0",
                   help="X,Y (m): the table point at the view's centre (default 0,0; "
                        "negative: --overhead-centre=-0.1,0.2)")
    _board_arguments(p)

    p = verbs.add_parser("check", help="say what a calibration holds and what the bridge "
                                       "will publish; draw its table grid on an image")
    p.add_argument("image", type=Path, nargs="?", default=None,
                   help="an image of this camera to draw the table grid on")
    p.add_argument("--calibration", type=Path, required=True)
    p.add_argument("--overlay", type=Path, default=None,
                   help="PNG to write (default: IMAGE's name with _check.png)")
    p.add_argument("--grid-mm", type=float, default=100.0)
    p.add_argument("--published", type=Path, default=None,
                   help="PNG: the image as the camera bridge publishes it (rectified, or the "
                        "overhead view), the grid drawn on it")
    _robot_base_argument(p)
    p.add_argument("--joints", default="",
                   help="the arm's 7 joint angles (rad, comma-separated) when IMAGE was taken, "
                        "or 'ros' for the next /joint_states: the arm is drawn by its "
                        "kinematics at --robot-base over the image, to lay over the arm seen")

    p = verbs.add_parser("touch", help="record the arm's joint angles with its tool point on "
                                       "known table points (for calibrate robot)")
    p.add_argument("--out", type=Path, required=True, help="touches YAML to write")
    p.add_argument("--corners", default="",
                   help="board corners to touch, e.g. 0,5,18,23 (numbered row by row from the "
                        "board's origin, as ChArUco numbers them), the board lying at --origin "
                        "as for calibrate table")
    p.add_argument("--point", action="append", default=[],
                   help="X,Y or X,Y,Z (m): a table point to touch (repeat; after the corners)")
    p.add_argument("--origin", default="0,0",
                   help="X,Y (m): the board's printed top-left outer corner in the table frame "
                        "(default 0,0; negative: --origin=-0.1,0.2)")
    p.add_argument("--yaw-deg", type=float, default=0.0,
                   help="the board's x axis from the table's x (default 0)")
    p.add_argument("--thickness-mm", type=float, default=0.0,
                   help="the board's printed face above the table (default 0)")
    p.add_argument("--joint-states", default="/joint_states",
                   help="the arm's JointState topic (default %(default)s)")
    p.add_argument("--tip-offset-mm", type=float, default=0.0,
                   help="the touching point's distance beyond panda_grasptarget along the "
                        "gripper's axis, kept in the file for calibrate robot (default 0)")
    p.add_argument("--joint-prefix", default="panda_joint",
                   help="the arm's joint names without their number (default %(default)s; "
                        "fr3_joint for an FR3's driver)")
    p.add_argument("--samples", type=int, default=5,
                   help="joint states averaged per touch, read after Enter (default "
                        "%(default)s)")
    p.add_argument("--timeout-s", type=float, default=5.0,
                   help="how long to wait for the joint states (default %(default)g)")
    _board_arguments(p)

    p = verbs.add_parser("robot", help="where the arm stands on the table, from touches")
    p.add_argument("touches", type=Path, help="touches YAML (topofold calibrate touch)")
    p.add_argument("--out", type=Path, required=True,
                   help="YAML to write with the robot_base (for --robot-base, and the sim's "
                        "and controller's robot_base parameter)")
    p.add_argument("--dof", type=int, choices=(4, 6), default=4,
                   help="4: an upright arm (x, y, z, yaw; default); 6: any rotation")
    p.add_argument("--tip-offset-mm", type=float, default=None,
                   help="the touching point's distance beyond panda_grasptarget (the point "
                        "between the finger pads the controller steers) along the gripper's "
                        "axis (default: the touches file's, else 0)")
    p.add_argument("--picture", type=Path, default=None,
                   help="PNG: the touches, their residuals and the base from above (default: "
                        "OUT's name with _touches.png)")


def _robot_base_argument(p: argparse.ArgumentParser) -> None:
    p.add_argument("--robot-base", default="", metavar="YAML",
                   help="where the arm stands (topofold calibrate robot), for the robot base "
                        "drawn in the overlays (default: the bench's)")


def _board(args: argparse.Namespace) -> BoardConfig:
    try:
        sx, sy = (int(n) for n in args.squares.lower().split("x"))
    except ValueError as err:
        raise CalibrationError(f"--squares {args.squares!r}: expected COLSxROWS, e.g. 7x5") \
            from err
    marker = 0.0 if args.chessboard else args.marker_mm / 1000
    return BoardConfig(sx, sy, args.square_mm / 1000, marker, args.dictionary)


def _read_image(path: Path) -> np.ndarray:
    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if bgr is None:
        raise CalibrationError(f"{path}: not a readable image (PNG, JPEG, ...)")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def _frames(sources: list[str], every: int, device_size: tuple[int, int] | None = None):
    """(label, rgb) of every source: image files as given, folders/videos/devices by
    FrameSource (a device at ``device_size``), every ``every``th frame."""
    if every < 1:
        raise CalibrationError(f"--every must be >= 1, got {every}")
    for source in sources:
        path = Path(source)
        if path.is_file() and path.suffix.lower() in IMAGE_SUFFIXES:
            yield str(path), _read_image(path)
            continue
        if path.is_dir():
            files = sorted(f for f in path.iterdir() if f.suffix.lower() in IMAGE_SUFFIXES)
            if not files:
                raise CalibrationError(f"{source}: the folder holds no images "
                                       f"({', '.join(IMAGE_SUFFIXES)})")
            for file in files[::every]:
                yield str(file), _read_image(file)
            continue
        try:
            frames = FrameSource.open(source, device_size=device_size)
        except BridgeError as err:
            raise CalibrationError(str(err)) from err
        try:
            index = 0
            while (frame := frames.read()) is not None:
                if index % every == 0:
                    yield f"{source}#{index}", frame
                index += 1
        except BridgeError as err:
            raise CalibrationError(str(err)) from err
        finally:
            frames.close()


def _spread(views: list[BoardView], count: int) -> list[BoardView]:
    if len(views) <= count:
        return views
    keep = np.unique(np.linspace(0, len(views) - 1, count).round().astype(int))
    return [views[i] for i in keep]


def _write_png(path: Path, rgb: np.ndarray) -> None:
    if path.suffix.lower() != ".png":
        raise CalibrationError(f"{path}: pictures are written as PNG; name it NAME.png")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        written = cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    except (OSError, cv2.error) as err:
        raise CalibrationError(f"cannot write {path}: {err}") from err
    if not written:
        raise CalibrationError(f"cannot write {path}")


def _write_yaml(path: Path, text: str) -> None:
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)
    except OSError as err:
        raise CalibrationError(f"cannot write {path}: {err}") from err


def _load(path: Path):
    try:
        return load_calibration(path)
    except BridgeError as err:
        raise CalibrationError(str(err)) from err


def _robot_base(args: argparse.Namespace) -> panda.BasePose:
    try:
        return panda.base_pose_setting(str(getattr(args, "robot_base", "") or ""))
    except SimError as err:
        raise CalibrationError(str(err)) from err


def _robot_marks(args: argparse.Namespace) -> dict[str, tuple[float, float, float]]:
    return {"robot base": tuple(float(v) for v in _robot_base(args).xyz_m)}


def run_board(args: argparse.Namespace) -> int:
    board = _board(args)
    image = board.image(args.px_per_square)
    _write_png(args.out, cv2.cvtColor(image, cv2.COLOR_GRAY2RGB))
    kind = "ChArUco" if board.charuco else "chessboard"
    print(f"{kind} board {board.squares_x}x{board.squares_y} -> {args.out} "
          f"({image.shape[1]}x{image.shape[0]} px). Print it flat, without scaling to fit, "
          f"and measure a square: pass its side as --square-mm "
          f"({board.square_m * 1000:g} now) to calibrate camera and table.")
    return 0


def run_camera(args: argparse.Namespace) -> int:
    board = _board(args)
    report = args.report or args.out.with_name(f"{args.out.stem}_report.png")
    if report.suffix.lower() != ".png":  # before the capture, not after it
        raise CalibrationError(f"{report}: the report is a PNG; name it NAME.png")
    views: list[BoardView] = []
    seen = still = 0
    size = _pair(args.size, "--size", int) if args.size else None
    frames = _frames(args.sources, args.every, size)
    try:
        for label, rgb in frames:
            seen += 1
            view = detect_board(rgb, board, label)
            if view is not None and not board_moved(view, views[-1] if views else None,
                                                    args.min_move_px):
                still += 1
                view = None
            if args.overlays is not None:
                _write_png(args.overlays / f"view_{seen - 1:04d}.png",
                           draw_view(rgb, view, label))
            if view is not None:
                views.append(view)
            print(f"\r{seen} frames, the board in {len(views)}"
                  + (f" ({still} more held still)" if still else ""), end="",
                  file=sys.stderr, flush=True)
            if args.max_frames and seen >= args.max_frames:
                break
    except KeyboardInterrupt:
        print("\nstopped: calibrating with the views so far", end="", file=sys.stderr)
    finally:
        frames.close()
    print(file=sys.stderr)
    if seen == 0:
        raise CalibrationError("the sources gave no frames")
    used = _spread(views, args.max_views)
    fit = calibrate_intrinsics(used, args.k_coefficients)
    calibration = fit.calibration(args.name)
    _write_yaml(args.out, calibration.to_yaml())
    K, D, std = fit.K, fit.D, fit.std_intrinsics
    print(f"{len(fit.sources)} views of {seen} frames ({len(views)} with the board), "
          f"{fit.width}x{fit.height}: reprojection rms {fit.rms_px:.3f} px, views "
          f"{fit.view_rms_px.min():.3f}-{fit.view_rms_px.max():.3f} px, corners over "
          f"{fit.coverage:.0%} of the image")
    print(f"  fx {K[0, 0]:.2f} ± {std[0]:.2f}  fy {K[1, 1]:.2f} ± {std[1]:.2f}  "
          f"cx {K[0, 2]:.2f} ± {std[2]:.2f}  cy {K[1, 2]:.2f} ± {std[3]:.2f} px")
    print("  k1 k2 p1 p2 k3 " + " ".join(f"{d:+.5f}" for d in D))
    for source in fit.dropped:
        print(f"  dropped {source}: its residual was over {fit.outlier_bound_px:.2f} px")
    for warning in fit.warnings:
        print(f"  warning: {warning}")
    draw_intrinsics_report(fit, used, report)
    print(f"  report -> {report}")
    print(f"-> {args.out}. Next: lay the board flat on the table and run topofold calibrate "
          f"table IMAGE --calibration {args.out} --out {args.out} --origin X,Y")
    return 0


def _placements(args: argparse.Namespace, count: int) -> list[BoardPlacement]:
    origins = args.origin or ["0,0"]
    yaws = args.yaw_deg or [0.0]
    if len(origins) != count:
        raise CalibrationError(f"{count} images and {len(origins)} --origin: give each "
                               f"image's board origin, in the images' order")
    if len(yaws) not in (1, count):
        raise CalibrationError(f"{count} images and {len(yaws)} --yaw-deg: give one for all "
                               f"or one per image")
    placements = []
    for i, text in enumerate(origins):
        x, y = _pair(text, "--origin")
        yaw = yaws[i if len(yaws) == count else 0]
        placements.append(BoardPlacement((x, y), math.radians(yaw), args.thickness_mm / 1000))
    return placements


def _pair(text: str, what: str, kind=float) -> tuple:
    try:
        a, b = (kind(v) for v in text.replace("x", ",").split(","))
    except ValueError as err:
        raise CalibrationError(f"{what} {text!r}: expected two numbers") from err
    return a, b


def _overhead_view(args: argparse.Namespace) -> OverheadView:
    width, height = _pair(args.overhead_size, "--overhead-size", int)
    try:
        return OverheadView(width, height, args.overhead_px_per_m,
                            _pair(args.overhead_centre, "--overhead-centre"))
    except BridgeError as err:
        raise CalibrationError(str(err)) from err


def run_table(args: argparse.Namespace) -> int:
    board = _board(args)
    calibration = _load(args.calibration)
    placements = _placements(args, len(args.images))
    images, views = [], []
    for path in args.images:
        rgb = _read_image(path)
        view = detect_board(rgb, board, str(path))
        if view is None:
            raise CalibrationError(f"{path}: the board is not found (at least "
                                   f"{MIN_CORNERS_PER_VIEW} corners): check --squares and "
                                   f"--dictionary, the light and the focus")
        images.append(rgb)
        views.append(view)
    pose = table_pose(views, calibration, placements, board)
    calibrated = with_table_pose(calibration, pose)
    if args.overhead:
        calibrated = replace(calibrated, overhead=_overhead_view(args))
    _write_yaml(args.out, calibrated.to_yaml())
    centre, _ = camera_in_table(pose.R_cam_table, pose.t_cam_table)
    per_view = ", ".join(f"{r:.3f}" for r in pose.view_rms_px)
    print(f"{sum(len(v.ids) for v in views)} corners in {len(views)} views: reprojection rms "
          f"{pose.rms_px:.3f} px (per view {per_view})")
    print(f"  camera at ({centre[0]:+.3f}, {centre[1]:+.3f}, {centre[2]:.3f}) m in the table "
          f"frame, {pose.tilt_deg:.1f} deg from looking straight down; a pixel at the image's "
          f"principal point spans {pose.mm_per_px:.2f} mm of the table")
    for warning in pose.warnings:
        print(f"  warning: {warning}")
    if args.overlay is not None:
        expected = np.concatenate([
            project_table_points(calibrated, board_corners_on_table(v, p))
            for v, p in zip(views, placements, strict=True)])
        found = np.concatenate([v.image_points for v in views])
        _write_png(args.overlay, draw_table_check(images[0], calibrated, _robot_marks(args),
                                                  found_px=found, expected_px=expected))
        print(f"  overlay -> {args.overlay}: the found corners (yellow rings) hold the "
              f"expected ones (blue), the axes (x red, y green) start at the table origin")
    if args.overhead:
        rectifier = Rectifier(calibrated)
        o = calibrated.overhead
        print(f"  overhead view {o.width}x{o.height} px at {o.px_per_m:.1f} px/m around "
              f"({o.centre_xy_m[0]:g}, {o.centre_xy_m[1]:g}) m: {rectifier.outside:.0%} of it "
              f"lies outside the camera's image"
              + (" (black there: move --overhead-centre, or the camera)"
                 if rectifier.outside > OUTSIDE_WARN else ""))
        if args.overlay is not None:
            path = args.overlay.with_name(f"{args.overlay.stem}_overhead.png")
            _write_png(path, draw_table_check(rectifier(images[0]), rectifier.rectified,
                                              _robot_marks(args)))
            print(f"  overhead view -> {path}")
    print(f"-> {args.out}. Run: topofold launch perception -p camera_bridge.source:=SOURCE "
          f"-p '*.calibration:={args.out}'")
    return 0


def _skeleton(args: argparse.Namespace) -> np.ndarray | None:
    """The arm's chain of points (table frame) at --joints, or None without it."""
    if not args.joints:
        return None
    if args.joints.strip().lower() == "ros":
        from topofold.ros.joint_states import joint_state_reader

        with joint_state_reader("/joint_states", "topofold_calibrate_check") as reader:
            q, _ = _read_joints(reader, 1, 5.0)
    else:
        q = panda.parse_joint_angles(args.joints, "--joints (or 'ros')")
    from topofold_control.arm import PandaModel

    return PandaModel(_robot_base(args)).skeleton(q)


def run_check(args: argparse.Namespace) -> int:
    calibration = _load(args.calibration)
    print("\n".join(describe_calibration(calibration)))
    if args.image is None:
        if args.overlay is not None or args.published is not None:
            raise CalibrationError("--overlay and --published draw on an IMAGE: give one")
        return 0
    args.overlay = args.overlay or args.image.with_name(f"{args.image.stem}_check.png")
    rgb = _read_image(args.image)
    h, w = rgb.shape[:2]
    if (w, h) != (calibration.width, calibration.height):
        raise CalibrationError(f"{args.image} is {w}x{h} and {args.calibration} is for "
                               f"{calibration.width}x{calibration.height}")
    skeleton = _skeleton(args)
    _write_png(args.overlay, draw_table_check(rgb, calibration, _robot_marks(args),
                                              grid_m=args.grid_mm / 1000, skeleton_m=skeleton))
    print(f"-> {args.overlay}: a {args.grid_mm:g} mm grid on the table plane, the axes (x red, "
          f"y green) from the table origin, the robot base marked"
          + ("; the arm by its kinematics in orange: it lies on the arm seen when the "
             "camera's and the robot's calibrations agree" if skeleton is not None else ""))
    if args.published is not None:
        rectifier = Rectifier(calibration)
        _write_png(args.published, draw_table_check(rectifier(rgb), rectifier.rectified,
                                                    _robot_marks(args),
                                                    grid_m=args.grid_mm / 1000,
                                                    skeleton_m=skeleton))
        print(f"-> {args.published}: as the bridge publishes it")
    return 0


def _touch_points(args: argparse.Namespace) -> list[tuple[str, np.ndarray]]:
    """(label, table point) of every point to touch: the corners, then the --point ones."""
    points = []
    if args.corners:
        board = _board(args)
        try:
            ids = [int(v) for v in args.corners.split(",")]
        except ValueError as err:
            raise CalibrationError(f"--corners {args.corners!r}: expected corner numbers, "
                                   f"e.g. 0,5,18,23") from err
        bad = [i for i in ids if not 0 <= i < board.corner_count]
        if bad:
            raise CalibrationError(f"--corners: {bad} not on a {board.squares_x}x"
                                   f"{board.squares_y} board (corners 0.."
                                   f"{board.corner_count - 1})")
        x, y = _pair(args.origin, "--origin")
        placement = BoardPlacement((x, y), math.radians(args.yaw_deg), args.thickness_mm / 1000)
        R_tb, t_tb = placement.board_to_table()
        for i in ids:
            points.append((f"corner {i}", board.object_points()[i] @ R_tb.T + t_tb))
    for text in args.point:
        try:
            values = [float(v) for v in text.split(",")]
        except ValueError as err:
            raise CalibrationError(f"--point {text!r}: expected X,Y or X,Y,Z (m)") from err
        if len(values) not in (2, 3):
            raise CalibrationError(f"--point {text!r}: expected X,Y or X,Y,Z (m)")
        points.append((f"point ({text})", np.array([*values, 0.0][:3])))
    if not points:
        raise CalibrationError("nothing to touch: give --corners and/or --point")
    return points


def _read_joints(reader, samples: int, timeout_s: float, prefix: str = "panda_joint"
                 ) -> tuple[np.ndarray, float]:
    """The mean of the next ``samples`` joint states and the joints' range over them."""
    states = reader.read(samples, timeout_s)
    angles, errors = [], []
    for names, positions in states:
        try:
            angles.append(panda_joint_angles(names, positions, prefix))
        except BaseCalibrationError as err:
            errors.append(str(err))
    if len(angles) < samples:
        why = f" ({errors[-1]})" if errors else ""
        raise CalibrationError(f"{len(angles)} of {samples} joint states on {reader.topic} in "
                               f"{timeout_s:g} s{why}: is the arm's driver (or topofold launch "
                               f"sim) running, on this ROS_DOMAIN_ID?")
    return still_reading(angles)


def run_touch(args: argparse.Namespace) -> int:
    from topofold.ros.joint_states import joint_state_reader

    points = _touch_points(args)
    if args.samples < 1:
        raise CalibrationError(f"--samples must be >= 1, got {args.samples}")
    touches: list[Touch] = []
    meta = {"made_by": "topofold calibrate touch", "joint_states": args.joint_states,
            "tip_offset_mm": float(args.tip_offset_mm)}
    print(f"{len(points)} points to touch. For each: bring the tool point (between the finger "
          f"pads: panda_grasptarget) onto it, hold the arm still and press Enter; s Enter "
          f"skips it, q Enter stops. Each touch is written to {args.out} at once.")
    with joint_state_reader(args.joint_states, "topofold_calibrate_touch") as reader:
        stopped = False
        for i, (label, point) in enumerate(points):
            while not stopped:  # this point until it is kept, skipped or the run stopped
                print(f"[{i + 1}/{len(points)}] {label} at ({point[0]:+.4f}, "
                      f"{point[1]:+.4f}, {point[2]:+.4f}) m: ", end="", flush=True)
                answer = sys.stdin.readline()
                if answer == "" or answer.strip().lower() == "q":
                    print("stopped")
                    stopped = True
                    break
                if answer.strip().lower() == "s":
                    print("skipped")
                    break
                q, moved = _read_joints(reader, args.samples, args.timeout_s,
                                        args.joint_prefix)
                if moved > STILL_RAD:
                    print(f"the arm moved {moved * 1e3:.1f} mrad while it was read (not "
                          f"kept): hold it still and press Enter again")
                    continue
                touches.append(Touch(q, point, label))
                _write_yaml(args.out, touches_to_yaml(touches, **meta))
                print(f"kept (joints {np.round(q, 4).tolist()})")
                break
    print(f"{len(touches)} touches -> {args.out}. Next: topofold calibrate robot {args.out} "
          f"--out robot.yaml")
    return 0 if touches else 1


def draw_touches(fit: BaseFit, touches: list[Touch], tip_offset_m: float,
                 nominal: panda.BasePose) -> np.ndarray:
    """RGB picture from above: the table points (rings), where the fit puts each touch's tool
    point (dots, the error magnified), the fitted base and the bench's default."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rot, trans = fit.base.rotation(), fit.base.translation
    tool = tool_points_in_base(touches, tip_offset_m) @ rot.T + trans
    table = np.array([t.point_m for t in touches])
    fig, ax = plt.subplots(figsize=(6.4, 6.4), dpi=100)
    ws = Workspace()
    ax.add_patch(plt.Rectangle(ws.lo[:2], ws.hi[0] - ws.lo[0], ws.hi[1] - ws.lo[1], fill=False,
                               ls="--", color="0.6", label="controller's workspace"))
    # the errors drawn magnified, the largest as about 5 cm of table
    gain = float(np.clip(0.05 / max(float(np.max(fit.residual_mm)) / 1e3, 1e-6), 1.0, 100.0))
    ax.scatter(table[:, 0], table[:, 1], s=90, facecolors="none", edgecolors="tab:blue",
               label="touched table points")
    shown = table + gain * (tool - table)
    ax.scatter(shown[:, 0], shown[:, 1], s=14, color="tab:red",
               label=f"the fit's tool points (xy error x{gain:.0f})")
    for a, b, label in zip(table, shown, fit.labels, strict=True):
        ax.plot([a[0], b[0]], [a[1], b[1]], color="tab:red", lw=1)
        ax.annotate(label, a[:2], textcoords="offset points", xytext=(6, 6), fontsize=7)
    for base, colour, name in ((nominal, "0.5", "bench default"),
                               (fit.base, "black", "fitted base")):
        o, r = base.translation, base.rotation()
        ax.arrow(o[0], o[1], 0.1 * r[0, 0], 0.1 * r[1, 0], width=0.004, color=colour)
        ax.plot(o[0], o[1], "s", color=colour, label=f"{name} (arrow: its x axis)")
    ax.set_aspect("equal")
    ax.set_xlabel("table x (m)")
    ax.set_ylabel("table y (m)")
    ax.set_title(f"robot base, {fit.dof}-DoF fit of {len(touches)} touches: residual rms "
                 f"{fit.rms_mm:.2f} mm;\nexpected error over the work area "
                 f"{fit.expected_area_mm:.2f} mm rms at worst", fontsize=9)
    ax.legend(fontsize=7, loc="best")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.canvas.draw()
    rgb = np.asarray(fig.canvas.buffer_rgba())[..., :3].copy()
    plt.close(fig)
    return rgb


def run_robot(args: argparse.Namespace) -> int:
    touches, meta = load_touches(args.touches)
    tip_mm = args.tip_offset_mm if args.tip_offset_mm is not None \
        else float(meta.get("tip_offset_mm", 0.0) or 0.0)
    fit = fit_base(touches, dof=args.dof, tip_offset_m=tip_mm / 1000)
    nominal = panda.BasePose()
    print("\n".join(describe_fit(fit, nominal)))
    fit_info = {"dof": fit.dof, "touches": len(touches), "rms_mm": round(fit.rms_mm, 3),
                "tilt_deg": round(fit.tilt_deg, 3), "tip_offset_mm": tip_mm,
                "from": str(args.touches)}
    _write_yaml(args.out, yaml.safe_dump(fit.base.to_yaml_doc(fit=fit_info), sort_keys=False))
    picture = args.picture or args.out.with_name(f"{args.out.stem}_touches.png")
    _write_png(picture, draw_touches(fit, touches, tip_mm / 1000, nominal))
    print(f"-> {args.out} (picture {picture}). Run: topofold fold --robot-base {args.out}, or "
          f"-p '*.robot_base:={args.out}' on topofold launch")
    return 0


VERBS = {"board": run_board, "camera": run_camera, "table": run_table, "check": run_check,
         "touch": run_touch, "robot": run_robot}


def run(args: argparse.Namespace) -> int:
    return VERBS[args.verb](args)
