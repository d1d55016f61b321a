"""The camera bridge's core: frames from a video file, an image folder or a V4L2 device, and a
camera calibration from a YAML file (no ROS here; the node is in ``node.py``).

The calibration YAML is the ROS ``camera_calibration`` format (``image_width``,
``image_height``, ``camera_matrix``, ``distortion_model``, ``distortion_coefficients``,
``rectification_matrix``, ``projection_matrix``, each matrix as ``{rows, cols, data}``), plus an
optional ``table_pose`` that the graph's 3D needs: ``R_cam_table`` (9 numbers, row-major) and
``t_cam_table`` (3 numbers, m), so that p_cam = R p_table + t.

    source = FrameSource.open("runs/footage/")          # sorted *.png / *.jpg
    source = FrameSource.open("clip.mp4")               # any file OpenCV can decode
    source = FrameSource.open("/dev/video0")            # V4L2 device (or "0")
    calib = load_calibration("ros_ws/config/camera.yaml")
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import yaml

from topofold_perception.types import CameraModel

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")
# The sim camera's scale on the table (topofold_sim.camera.CameraConfig: fy 309.0 px at 1.1
# m): the scale the network learned the garment at.
SIM_PX_PER_M = 309.01933598375615 / 1.1


class BridgeError(Exception):
    """A frame source or a calibration that cannot be used (the message says why)."""


@dataclass(frozen=True)
class OverheadView:
    """How the camera bridge publishes a tilted real camera: as a virtual camera at the same
    place looking straight down (image x along the table's +x, image y along -y, as the sim's),
    ``width`` x ``height`` px, at ``px_per_m`` on the table, the table point ``centre_xy_m``
    at the image centre. The network then sees the garment as it saw the sim's: from above,
    at the sim's scale (``SIM_PX_PER_M``)."""

    width: int = 256
    height: int = 256
    px_per_m: float = SIM_PX_PER_M
    centre_xy_m: tuple[float, float] = (0.0, 0.0)

    def __post_init__(self) -> None:
        if not (16 <= self.width <= 4096 and 16 <= self.height <= 4096):
            raise BridgeError(f"overhead_view size {self.width}x{self.height} is outside "
                              f"16..4096")
        if not (self.px_per_m > 0 and np.isfinite(self.px_per_m)):
            raise BridgeError(f"overhead_view px_per_m must be positive, got {self.px_per_m}")
        if len(self.centre_xy_m) != 2 or not np.all(np.isfinite(self.centre_xy_m)):
            raise BridgeError(f"overhead_view centre_xy_m must be two numbers (m), got "
                              f"{self.centre_xy_m}")


@dataclass(frozen=True)
class Calibration:
    """A camera's intrinsics (and where the table is) as read from a calibration YAML."""

    width: int
    height: int
    K: np.ndarray  # [3, 3]
    distortion_model: str
    D: np.ndarray  # [n]
    R: np.ndarray  # [3, 3] rectification
    P: np.ndarray  # [3, 4]
    R_cam_table: np.ndarray | None = None
    t_cam_table: np.ndarray | None = None
    name: str = "camera"
    overhead: OverheadView | None = None  # publish as a virtual overhead camera (see above)

    def to_yaml(self) -> str:
        """This calibration as the YAML ``load_calibration`` reads (see the module docstring)."""
        def matrix(a: np.ndarray) -> dict:
            a = np.atleast_2d(np.asarray(a, dtype=float))
            return {"rows": a.shape[0], "cols": a.shape[1], "data": a.ravel().tolist()}

        doc = {
            "image_width": self.width, "image_height": self.height, "camera_name": self.name,
            "camera_matrix": matrix(self.K),
            "distortion_model": self.distortion_model,
            "distortion_coefficients": matrix(self.D),
            "rectification_matrix": matrix(self.R),
            "projection_matrix": matrix(self.P),
        }
        if self.R_cam_table is not None and self.t_cam_table is not None:
            doc["table_pose"] = {
                "R_cam_table": np.asarray(self.R_cam_table, float).ravel().tolist(),
                "t_cam_table": np.asarray(self.t_cam_table, float).ravel().tolist()}
        if self.overhead is not None:
            o = self.overhead
            doc["overhead_view"] = {"width": o.width, "height": o.height,
                                    "px_per_m": float(o.px_per_m),
                                    "centre_xy_m": [float(v) for v in o.centre_xy_m]}
        return yaml.safe_dump(doc, sort_keys=False)

    def camera_model(self) -> CameraModel:
        """The CameraModel of this calibration (needs the YAML's ``table_pose``)."""
        if self.R_cam_table is None or self.t_cam_table is None:
            raise BridgeError("the calibration has no table_pose (R_cam_table, t_cam_table): "
                              "add it to the YAML to get 3D positions on the table")
        return CameraModel(self.width, self.height, self.K, self.R_cam_table, self.t_cam_table)


def _matrix(doc: dict, key: str, shape: tuple[int, ...], path: Path) -> np.ndarray:
    entry = doc.get(key)
    try:
        data = np.asarray(entry["data"] if isinstance(entry, dict) else entry, dtype=float)
        return data.reshape(shape)
    except (TypeError, KeyError, ValueError) as err:
        raise BridgeError(f"{path}: {key} must hold {int(np.prod(shape))} numbers "
                          f"({'x'.join(map(str, shape))}), got {entry!r}") from err


def load_calibration(path: str | Path) -> Calibration:
    """Read a ROS camera_calibration YAML (see the module docstring)."""
    path = Path(path)
    try:
        doc = yaml.safe_load(path.read_text())
    except (OSError, yaml.YAMLError) as err:
        raise BridgeError(f"cannot read the calibration {path}: {err}") from err
    if not isinstance(doc, dict):
        raise BridgeError(f"{path}: a calibration is a YAML mapping")
    try:
        width, height = int(doc["image_width"]), int(doc["image_height"])
    except (KeyError, TypeError, ValueError) as err:
        raise BridgeError(f"{path}: image_width and image_height are required integers") \
            from err
    if width <= 0 or height <= 0:
        raise BridgeError(f"{path}: image size {width}x{height} must be positive")
    K = _matrix(doc, "camera_matrix", (3, 3), path)
    dist = doc.get("distortion_coefficients", {"data": [0.0] * 5})
    D = np.asarray(dist["data"] if isinstance(dist, dict) else dist, dtype=float).ravel()
    R = _matrix(doc, "rectification_matrix", (3, 3), path) if "rectification_matrix" in doc \
        else np.eye(3)
    P = _matrix(doc, "projection_matrix", (3, 4), path) if "projection_matrix" in doc \
        else np.c_[K, np.zeros(3)]
    pose = doc.get("table_pose")
    R_t = t_t = None
    if pose is not None:
        R_t = _matrix(pose, "R_cam_table", (3, 3), path)
        t_t = _matrix(pose, "t_cam_table", (3,), path)
    overhead = None
    view = doc.get("overhead_view")
    if view is not None:
        if R_t is None:
            raise BridgeError(f"{path}: overhead_view needs the table_pose (topofold "
                              f"calibrate table)")
        try:
            overhead = OverheadView(int(view["width"]), int(view["height"]),
                                    float(view["px_per_m"]),
                                    tuple(float(v) for v in view.get("centre_xy_m", (0, 0))))
        except (KeyError, TypeError, ValueError) as err:
            raise BridgeError(f"{path}: overhead_view needs width, height, px_per_m and "
                              f"optionally centre_xy_m [x, y], got {view!r}") from err
    return Calibration(width, height, K, str(doc.get("distortion_model", "plumb_bob")), D, R,
                       P, R_t, t_t, str(doc.get("camera_name", "camera")), overhead)


def calibration_yaml(camera: CameraModel, name: str = "camera") -> str:
    """The calibration YAML of a CameraModel (e.g. the sim's camera), distortion-free."""
    K = np.asarray(camera.K, dtype=float)
    return Calibration(camera.width, camera.height, K, "plumb_bob", np.zeros(5), np.eye(3),
                       np.c_[K, np.zeros(3)], np.asarray(camera.R_cam_table, float),
                       np.asarray(camera.t_cam_table, float), name).to_yaml()


def _ask_size(cap: cv2.VideoCapture, size: tuple[int, int]) -> tuple[int, int]:
    """Ask a device for ``size`` and return the size it then gives. Many UVC webcams offer
    their larger sizes only as MJPG, while OpenCV's V4L2 backend starts in YUYV: MJPG is
    asked for when the first answer falls short."""
    def ask() -> tuple[int, int]:
        cap.set(cv2.CAP_PROP_FRAME_WIDTH, size[0])
        cap.set(cv2.CAP_PROP_FRAME_HEIGHT, size[1])
        return int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))

    got = ask()
    if got != tuple(size):
        cap.set(cv2.CAP_PROP_FOURCC, cv2.VideoWriter_fourcc(*"MJPG"))
        got = ask()
    return got


class FrameSource:
    """RGB frames ([H, W, 3] uint8) from an image folder, a video file or a V4L2 device."""

    def __init__(self, description: str, files: list[Path] | None = None,
                 capture: cv2.VideoCapture | None = None, loop: bool = False) -> None:
        self.description = description
        self._files = files
        self._capture = capture
        self._loop = loop
        self._index = 0

    @staticmethod
    def open(source: str, loop: bool = False,
             device_size: tuple[int, int] | None = None) -> FrameSource:
        """An image folder, a video file, ``/dev/videoN`` or a device number ``N``.
        ``device_size`` (width, height) asks a device for that resolution (a webcam starts at
        its default, often 640x480, whatever it was calibrated at); BridgeError when the
        device will not give it. Files keep their own size."""
        path = Path(source)
        if path.is_dir():
            files = sorted(p for p in path.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
            if not files:
                raise BridgeError(f"{source}: the folder holds no images "
                                  f"({', '.join(IMAGE_SUFFIXES)})")
            return FrameSource(f"folder {source} ({len(files)} images)", files=files,
                               loop=loop)
        if source.isdigit() or source.startswith("/dev/video"):
            index = int(source) if source.isdigit() else source
            cap = cv2.VideoCapture(index, cv2.CAP_V4L2)
            kind = "device"
        elif path.is_file():
            cap = cv2.VideoCapture(str(path))
            kind = "video"
        else:
            raise BridgeError(f"{source}: no such image folder, video file or V4L2 device")
        if not cap.isOpened():
            raise BridgeError(f"{source}: OpenCV cannot open this {kind} (codec, permissions "
                              f"or the device in use?)")
        if kind == "device" and device_size is not None:
            got = _ask_size(cap, device_size)
            if got != tuple(device_size):
                cap.release()
                raise BridgeError(f"{source} gives {got[0]}x{got[1]} frames, not the asked "
                                  f"{device_size[0]}x{device_size[1]}, in YUYV or MJPG: "
                                  f"calibrate at a size it offers (v4l2-ctl "
                                  f"--list-formats-ext)")
        return FrameSource(f"{kind} {source}", capture=cap, loop=loop)

    @property
    def is_device(self) -> bool:
        """A live camera (its frames come at its own pace), not a folder or a file."""
        return self.description.startswith("device ")

    @property
    def rate_hz(self) -> float | None:
        """The video's frame rate when it has one."""
        if self._capture is None:
            return None
        fps = float(self._capture.get(cv2.CAP_PROP_FPS))
        return fps if fps > 0 else None

    def read(self) -> np.ndarray | None:
        """The next frame, or None at the end (a folder or video without ``loop``)."""
        if self._files is not None:
            if self._index >= len(self._files):
                if not self._loop:
                    return None
                self._index = 0
            path = self._files[self._index]
            self._index += 1
            bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
            if bgr is None:
                raise BridgeError(f"{path}: not a readable image")
            return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
        assert self._capture is not None
        ok, bgr = self._capture.read()
        if not ok and self._loop and self._capture.get(cv2.CAP_PROP_FRAME_COUNT) > 0:
            self._capture.set(cv2.CAP_PROP_POS_FRAMES, 0)
            ok, bgr = self._capture.read()
        return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB) if ok else None

    def __iter__(self) -> Iterator[np.ndarray]:
        while (frame := self.read()) is not None:
            yield frame

    def close(self) -> None:
        if self._capture is not None:
            self._capture.release()


class LiveFrames:
    """A live camera's frames, read in a thread as fast as it gives them, only the newest kept.

    Read at a lower rate than it runs, a V4L2 device hands out frames from its driver's queue
    (about four), each older than the last, and every image then reaches the controller that
    much later. ``latest()`` gives the newest frame not handed out yet with its age (s), or
    None; ``ended`` says the device stopped giving frames (``reason`` says why)."""

    def __init__(self, source: FrameSource, clock: Callable[[], float] = time.monotonic
                 ) -> None:
        self._source = source
        self._clock = clock
        self._lock = threading.Lock()
        self._newest: tuple[np.ndarray, float] | None = None
        self._stop = threading.Event()
        self.ended = False
        self.reason = ""
        self._thread = threading.Thread(target=self._run, name="live-frames", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        try:
            while not self._stop.is_set():
                frame = self._source.read()
                if frame is None:
                    self.reason = f"{self._source.description} gave no more frames"
                    break
                with self._lock:
                    self._newest = (frame, self._clock())
        except (BridgeError, cv2.error) as err:
            self.reason = f"{self._source.description}: {err}"
        finally:
            self.ended = True

    def latest(self) -> tuple[np.ndarray, float] | None:
        with self._lock:
            newest, self._newest = self._newest, None
        if newest is None:
            return None
        frame, taken = newest
        return frame, self._clock() - taken

    def close(self, timeout_s: float = 2.0) -> None:
        self._stop.set()
        self._thread.join(timeout_s)


def fit_to_calibration(frame: np.ndarray, calib: Calibration) -> np.ndarray:
    """The frame, checked against the calibration's size (a mismatch is an error: intrinsics
    scale with the image, resizing silently would mislead every 3D position)."""
    h, w = frame.shape[:2]
    if (w, h) != (calib.width, calib.height):
        raise BridgeError(f"a {w}x{h} frame does not match the {calib.width}x{calib.height} "
                          f"calibration: calibrate at this resolution or change the source's")
    return frame


IMAGE_ENCODINGS = {"rgb8": 3, "bgr8": 3, "mono8": 1}


def decode_image(encoding: str, height: int, width: int, step: int, data: bytes
                 ) -> np.ndarray:
    """An image message's payload as an array: rgb8/bgr8 -> [H, W, 3] rgb uint8, mono8 ->
    [H, W] uint8. BridgeError says what is wrong with a malformed one."""
    if encoding not in IMAGE_ENCODINGS:
        raise BridgeError(f"encoding {encoding!r} is not one of {sorted(IMAGE_ENCODINGS)}")
    channels = IMAGE_ENCODINGS[encoding]
    if height <= 0 or width <= 0:
        raise BridgeError(f"image size {width}x{height} is empty")
    if step < width * channels:
        raise BridgeError(f"row step {step} is shorter than {width} px x {channels} bytes")
    if len(data) < step * height:
        raise BridgeError(f"{len(data)} bytes for {height} rows of {step}")
    rows = np.frombuffer(data, np.uint8, count=step * height).reshape(height, step)
    pixels = rows[:, :width * channels]
    if channels == 1:
        return pixels.copy()
    image = pixels.reshape(height, width, 3)
    return image[..., ::-1].copy() if encoding == "bgr8" else image.copy()
