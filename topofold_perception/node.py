"""Perception's ROS 2 nodes (DESIGN.md section 3): the extractor, the tracker and the camera
bridge, thin shells over ``assembly``, ``tracker`` and ``bridge``.

- **extractor** subscribes ``/camera/color/image_raw`` (rgb8/bgr8) and
  ``/camera/color/camera_info``; publishes ``/topofold/keypoints`` (KeypointSet JSON),
  ``/topofold/segmentation`` (mono8 class ids), ``/topofold/graph/observed`` (TopoGraph JSON,
  when the extraction succeeds; a failure is logged with its reason and counted) and
  ``/topofold/debug/image`` (rgb8 overlay), and its verdict on every image on
  ``/topofold/extraction`` (ExtractionStatus JSON: extracted, after the graph; failed or
  skipped, with the reason). ``perception:=model`` (default) runs the learned
  half (``topofold_perception.infer.Perceiver``; a clear error if it or its weights are
  missing). ``perception:=truth`` is the explicit ground-truth mode: keypoints from
  ``/sim/garment_truth`` and the layer image from ``truth_layers_topic`` (mono8), for tests and
  for measuring the geometric half alone.
- **tracker** subscribes the image, the camera info and ``/topofold/graph/observed``; tracks
  every node on every image and publishes ``/topofold/tracks`` (NodeTracks JSON). With
  ``wait_for_extractor`` it takes the images in the extractor's order
  (``schedule.InExtractorOrder``): an extracted image seeds it, any other is tracked.
- **camera_bridge** publishes the camera topics from a video file, an image folder or a V4L2
  device with a calibration YAML (``bridge.py``; ``topofold calibrate`` makes one). A lens with
  distortion is undone: each frame is rectified to an ideal pinhole and camera_info says so
  (``calibrate.Rectifier``, ``rectify``).

Every node publishes ``/diagnostics`` once a second; a malformed input is dropped with a logged
(throttled) reason and counted. One module, three nodes: ``role:=extractor|tracker|
camera_bridge`` picks one (``python -m topofold_perception.node --ros-args -p role:=tracker``);
the colcon executables ``extractor``, ``tracker`` and ``camera_bridge`` do the same.

The table pose (``R_cam_table``, ``t_cam_table``: p_cam = R p_table + t) is a parameter of the
extractor and tracker (CameraInfo has none); the defaults are the sim's overhead camera, and
``calibration:=FILE`` takes it from a calibration YAML's ``table_pose`` instead.
"""

from __future__ import annotations

import sys
import time
from collections import deque
from dataclasses import dataclass

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from rclpy.qos import QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import CameraInfo, Image
from std_msgs.msg import String

from msgs_json import (
    DecodeError,
    ExtractionStatus,
    FoldStatus,
    KeypointSet,
    TopoGraph,
    decode,
    encode,
)
from topofold.ros.common import BoundedWait, declare_config, run_node
from topofold_perception.assembly import AssemblyConfig, assemble, draw_graph
from topofold_perception.bridge import (
    BridgeError,
    Calibration,
    FrameSource,
    LiveFrames,
    decode_image,
    fit_to_calibration,
    load_calibration,
)
from topofold_perception.calibrate import (
    CalibrationError,
    Rectifier,
    camera_info_mismatch,
    has_distortion,
    table_pose_setting,
)
from topofold_perception.schedule import ExtractionSchedule, InExtractorOrder
from topofold_perception.tracker import NodeTracker, TrackerConfig
from topofold_perception.types import CameraModel, PerceptionOutput

CAMERA_FRAME = "camera_color_optical"
IMAGE_TOPIC = "/camera/color/image_raw"
INFO_TOPIC = "/camera/color/camera_info"
EXTRACTION_TOPIC = "/topofold/extraction"  # the extractor's verdict on every image
# The sim's overhead camera looking straight down from 1.1 m (topofold_sim.camera).
SIM_R_CAM_TABLE = (1.0, 0.0, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0, -1.0)
SIM_T_CAM_TABLE = (0.0, 0.0, 1.1)


def _stamp_ns(header) -> int:
    return int(header.stamp.sec) * 1_000_000_000 + int(header.stamp.nanosec)


def _time_msg(ns: int):
    from builtin_interfaces.msg import Time

    return Time(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)


def image_msg(array: np.ndarray, stamp_ns: int, encoding: str = "rgb8") -> Image:
    """An rgb8 [H, W, 3] or mono8 [H, W] array as a sensor_msgs/Image."""
    h, w = array.shape[:2]
    channels = 1 if array.ndim == 2 else 3
    msg = Image(height=h, width=w, encoding=encoding, is_bigendian=0, step=channels * w,
                data=np.ascontiguousarray(array, np.uint8).tobytes())
    msg.header.stamp, msg.header.frame_id = _time_msg(stamp_ns), CAMERA_FRAME
    return msg


def camera_info_msg(width: int, height: int, K: np.ndarray, D: np.ndarray, R: np.ndarray,
                    P: np.ndarray, model: str, stamp_ns: int) -> CameraInfo:
    info = CameraInfo(height=height, width=width, distortion_model=model,
                      d=[float(x) for x in D], k=np.asarray(K, float).ravel().tolist(),
                      r=np.asarray(R, float).ravel().tolist(),
                      p=np.asarray(P, float).ravel().tolist())
    info.header.stamp, info.header.frame_id = _time_msg(stamp_ns), CAMERA_FRAME
    return info


class _PerceptionNode(Node):
    """Shared plumbing: counters, dropping with a reason, image + camera info, diagnostics."""

    def __init__(self, name: str, counters: tuple[str, ...]) -> None:
        super().__init__(name)
        self._diag_name = name
        self._counts = dict.fromkeys(("images", "dropped_images", *counters), 0)
        self._last_reason = ""
        self._camera: CameraModel | None = None
        self._calibration: Calibration | None = None  # a `calibration` YAML, when named
        self._diag_pub = self.create_publisher(DiagnosticArray, "/diagnostics", 10)
        self.create_timer(1.0, self._publish_diagnostics)
        self._poll_timer = None
        self._held_image: Image | None = None

    def _poll_soon(self) -> None:
        """Call ``_on_poll`` every 20 ms of wall time while it says something waits. The timer
        runs only then: an idle node's timer would make an executor task every tick, and a
        Ctrl-C landing in one makes rclpy print a traceback at exit."""
        if self._poll_timer is None:
            self._poll_timer = self.create_timer(0.02, self._poll,
                                                 clock=Clock(clock_type=ClockType.STEADY_TIME))
        elif self._poll_timer.is_canceled():
            self._poll_timer.reset()

    def _poll(self) -> None:
        if not self._on_poll():
            self._poll_timer.cancel()

    def _on_poll(self) -> bool:
        """The bounded waits' check; True while something still waits."""
        return False

    def _drop(self, counter: str, reason: str) -> None:
        self._counts[counter] = self._counts.get(counter, 0) + 1
        self._last_reason = reason
        self.get_logger().warning(reason, throttle_duration_sec=1.0)

    def _table_pose(self, cfg) -> tuple[np.ndarray, np.ndarray]:
        try:
            R, t = table_pose_setting(cfg.calibration, cfg.R_cam_table, cfg.t_cam_table,
                                      (SIM_R_CAM_TABLE, SIM_T_CAM_TABLE))
        except (BridgeError, CalibrationError) as err:
            raise ValueError(str(err)) from err
        if cfg.calibration:
            self.get_logger().info(f"table pose from {cfg.calibration}")
            self._calibration = load_calibration(cfg.calibration)
        return R, t

    def _on_info(self, msg: CameraInfo) -> None:
        K = np.asarray(msg.k, float).reshape(3, 3)
        if msg.width <= 0 or msg.height <= 0 or K[0, 0] <= 0 or K[1, 1] <= 0:
            self._drop("dropped_infos", f"dropped a camera_info: size {msg.width}x"
                                        f"{msg.height}, fx {K[0, 0]}, fy {K[1, 1]}")
            return
        R, t = self._pose
        first = self._camera is None
        if first and self._calibration is not None:
            reason = camera_info_mismatch(self._calibration, int(msg.width), int(msg.height), K)
            if reason:
                self.get_logger().warning(
                    f"{reason}: is the camera bridge running with the same calibration "
                    f"(-p '*.calibration:=FILE')? The graph's 3D would be off")
        self._camera = CameraModel(int(msg.width), int(msg.height), K, R, t)
        held, self._held_image = self._held_image, None
        if first and held is not None and hasattr(self, "_on_image"):
            self._on_image(held)  # the image that came before the first camera_info

    def _image(self, msg: Image) -> np.ndarray | None:
        """The message as an rgb array matching the camera info, or None (dropped)."""
        self._counts["images"] += 1
        try:
            rgb = decode_image(msg.encoding, msg.height, msg.width, msg.step, bytes(msg.data))
        except BridgeError as err:
            self._drop("dropped_images", f"dropped an image: {err}")
            return None
        if rgb.ndim != 3:
            self._drop("dropped_images", f"dropped an image: {msg.encoding} where rgb8 or bgr8 "
                                         f"belongs")
            return None
        if self._camera is None:  # the latest such image is taken with the first camera_info
            self._held_image = msg  # (a camera publishes the image first, then its info)
            self.get_logger().info("an image before any camera_info: held until it comes",
                                   throttle_duration_sec=1.0)
            return None
        if (self._camera.width, self._camera.height) != (rgb.shape[1], rgb.shape[0]):
            self._drop("dropped_images", f"dropped a {rgb.shape[1]}x{rgb.shape[0]} image: the "
                                         f"camera_info is {self._camera.width}x"
                                         f"{self._camera.height}")
            return None
        return rgb

    def _publish_diagnostics(self) -> None:
        status = DiagnosticStatus(name=self._diag_name, hardware_id="topofold",
                                  level=DiagnosticStatus.OK if not self._last_reason
                                  else DiagnosticStatus.WARN,
                                  message=self._last_reason or "ok")
        status.values = [KeyValue(key=k, value=str(v)) for k, v in self._counts.items()]
        status.values += [KeyValue(key=k, value=v) for k, v in self._extra_diagnostics()]
        msg = DiagnosticArray(status=[status])
        msg.header.stamp = self.get_clock().now().to_msg()
        self._diag_pub.publish(msg)

    def _extra_diagnostics(self) -> list[tuple[str, str]]:
        return []


# --- extractor ---------------------------------------------------------------------------


@dataclass(frozen=True)
class ExtractorNodeConfig:
    perception: str = "model"  # "model" (the learned half) or "truth" (ground truth, explicit)
    weights: str = ""  # the Perceiver's weights ("" = its committed default)
    truth_layers_topic: str = "/sim/layers"
    # at most one successful extraction per this much ROS time (0 = every image); a failed
    # one is retried on the next image
    extract_period_s: float = 0.0
    # "always", or "between_folds": only until the first success and while the controller's
    # /topofold/fold_status says "extract" (the sim_fold profiles: a new extraction renumbers
    # the nodes, so none is made while a fold's plan holds node ids; the tracker carries them)
    extract_when: str = "always"
    # between_folds: before deciding on an image, wait at most this long (wall) for the
    # controller's status of the frame before it, so the decision takes the status the
    # in-process run takes (0 = decide on the status at hand)
    status_wait_s: float = 0.0
    # before the first extraction, wait at most subscriber_wait_s (wall) until these nodes
    # (comma-separated names) subscribe to /topofold/graph/observed, a node on
    # /topofold/extraction also to the image, and every such subscription is matched: in the
    # lockstep the first graph is then heard by all (the sim republishes its waiting frame)
    wait_for_subscribers: str = ""
    subscriber_wait_s: float = 30.0
    # torch threads for the network: its low bits (and so its peaks) depend on the count; 1
    # is what `bench fold` and the in-process run use (0 = torch's default)
    threads: int = 1
    publish_debug: bool = True
    # the table pose: a calibration YAML's table_pose (topofold calibrate table), or else
    # R_cam_table and t_cam_table (p_cam = R p_table + t; the defaults are the sim's camera)
    calibration: str = ""
    R_cam_table: tuple[float, ...] = SIM_R_CAM_TABLE
    t_cam_table: tuple[float, ...] = SIM_T_CAM_TABLE
    fabric_thickness_m: float = AssemblyConfig.fabric_thickness_m
    # the assembly's pixel thresholds are for a reference_px x reference_px image (the sim's);
    # a camera of another size scales them by sqrt(width * height) / reference_px (0: off)
    reference_px: int = AssemblyConfig.reference_px


class ExtractorNode(_PerceptionNode):
    """Image -> keypoints, segmentation, observed graph, debug overlay."""

    def __init__(self) -> None:
        super().__init__("extractor", ("dropped_infos", "dropped_truths", "dropped_statuses",
                                       "extractions", "failed_extractions",
                                       "status_waits_timed_out", "status_waits_cut_short"))
        self.cfg = cfg = declare_config(self, ExtractorNodeConfig)
        self._pose = self._table_pose(cfg)
        self._assembly = AssemblyConfig(fabric_thickness_m=float(cfg.fabric_thickness_m),
                                        reference_px=int(cfg.reference_px))
        self._perceiver = None
        self._truth = None
        self._layers: tuple[int, np.ndarray] | None = None
        self._seq = 0
        self._verdict_seq = 0
        self._extract_ms: deque[float] = deque(maxlen=300)
        if cfg.perception == "model":
            self._perceiver = _load_perceiver(cfg.weights, int(cfg.threads))
        elif cfg.perception != "truth":
            raise ValueError(f"perception:={cfg.perception!r}: use 'model' or 'truth'")
        try:
            self._schedule = ExtractionSchedule(cfg.extract_when, float(cfg.extract_period_s))
        except ValueError as err:
            raise ValueError(f"extract_when:={cfg.extract_when!r}: {err}") from err
        self._status_ns: int | None = None  # the stamp of the last status heard
        self._last_image_ns: int | None = None
        self._prev_image_ns: int | None = None  # the new image before the last one
        # an image waiting for the status of the frame before it: (stamp, rgb, since)
        self._pending: tuple[int, np.ndarray, float] | None = None
        # the last verdict and, when it was an extraction, its graph: said again for a
        # waiting frame published again
        self._last_verdict: tuple[int, str, str | None] | None = None  # stamp, text, graph
        self._awaited = [n.strip() for n in cfg.wait_for_subscribers.split(",") if n.strip()]
        self._subscriber_wait = BoundedWait(float(cfg.subscriber_wait_s))
        reliable = QoSProfile(depth=2, reliability=ReliabilityPolicy.RELIABLE)
        self._kp_pub = self.create_publisher(String, "/topofold/keypoints", reliable)
        self._seg_pub = self.create_publisher(Image, "/topofold/segmentation", reliable)
        self._graph_pub = self.create_publisher(String, "/topofold/graph/observed", reliable)
        self._verdict_pub = self.create_publisher(String, EXTRACTION_TOPIC,
                                                  QoSProfile(depth=10,
                                                             reliability=ReliabilityPolicy.RELIABLE))
        self._debug_pub = self.create_publisher(Image, "/topofold/debug/image", reliable)
        self.create_subscription(CameraInfo, INFO_TOPIC, self._on_info, reliable)
        self.create_subscription(Image, IMAGE_TOPIC, self._on_image, reliable)
        if cfg.extract_when == "between_folds":
            self.create_subscription(String, "/topofold/fold_status", self._on_status, reliable)
        if cfg.perception == "truth":
            self.create_subscription(String, "/sim/garment_truth", self._on_truth, reliable)
            self.create_subscription(Image, cfg.truth_layers_topic, self._on_layers, reliable)
            self.get_logger().info(f"ground-truth perception: keypoints from "
                                   f"/sim/garment_truth, layers from {cfg.truth_layers_topic}")

    def _decoded(self, msg: String, kind: type, counter: str, topic: str):
        """The payload as ``kind``, or None with the reason dropped and counted."""
        try:
            value = decode(msg.data)
        except DecodeError as err:
            self._drop(counter, f"dropped a message on {topic}: {err}")
            return None
        if not isinstance(value, kind):
            self._drop(counter, f"dropped a {type(value).__name__} on {topic}")
            return None
        return value

    def _on_truth(self, msg: String) -> None:
        truth = self._decoded(msg, TopoGraph, "dropped_truths", "/sim/garment_truth")
        if truth is not None:
            self._truth = truth

    def _on_status(self, msg: String) -> None:
        status = self._decoded(msg, FoldStatus, "dropped_statuses", "/topofold/fold_status")
        if status is not None:
            self._schedule.on_status(status.stage)
            self._status_ns = status.stamp_ns
            if self._pending is not None and self._status_heard():
                self._decide_pending()

    def _on_layers(self, msg: Image) -> None:
        try:
            layers = decode_image(msg.encoding, msg.height, msg.width, msg.step,
                                  bytes(msg.data))
        except BridgeError as err:
            self._drop("dropped_truths", f"dropped a layer image: {err}")
            return
        if layers.ndim != 2 or layers.max(initial=0) > 4:
            self._drop("dropped_truths", "dropped a layer image: mono8 class ids 0..4 needed")
            return
        self._layers = (_stamp_ns(msg.header), layers)

    def _perceive(self, rgb: np.ndarray) -> PerceptionOutput | None:
        if self._perceiver is not None:
            return self._perceiver.run(rgb)
        from msgs_json import Keypoint

        if self._truth is None or self._layers is None:
            self._drop("dropped_images", "truth perception: no /sim/garment_truth or layer "
                                         "image received yet")
            return None
        kps = tuple(Keypoint(type=n.type, u=float(n.pixel[0]), v=float(n.pixel[1]), score=1.0,
                             visible=True)
                    for n in self._truth.nodes if n.visible and n.pixel is not None)
        return PerceptionOutput(keypoints=kps, segmentation=self._layers[1])

    def _on_image(self, msg: Image) -> None:
        rgb = self._image(msg)
        if rgb is None:
            return
        stamp = _stamp_ns(msg.header)
        if stamp == self._last_image_ns:  # a frame published again (the sim waiting in lockstep)
            if self._pending is None:
                self._say_again(stamp)
            return
        if not self._subscribers_ready():
            return  # not taken: the sim publishes its waiting frame again
        if self._pending is not None:  # a newer image: decide the waiting one on what is known
            self._counts["status_waits_cut_short"] += 1
            self._decide_pending()
        self._prev_image_ns, self._last_image_ns = self._last_image_ns, stamp
        if self._needs_status() and not self._status_heard():
            self._pending = (stamp, rgb, time.monotonic())
            self._poll_soon()  # the wait is bounded
            return
        self._decide(rgb, stamp)

    # -- the verdict on each image, in the order of the in-process run (topofold.system) ----
    def _needs_status(self) -> bool:
        """Whether the decision on the next image depends on the controller's status."""
        return self._schedule.stage_matters and self.cfg.status_wait_s > 0

    def _status_heard(self) -> bool:
        """Whether the status of the frame before the last image (the new image before it)
        or a later one has arrived."""
        prev = self._prev_image_ns
        return prev is None or (self._status_ns is not None and self._status_ns >= prev)

    def _on_poll(self) -> bool:
        if self._pending is not None and \
                time.monotonic() - self._pending[2] >= float(self.cfg.status_wait_s):
            self._counts["status_waits_timed_out"] += 1
            self.get_logger().warning(
                f"no /topofold/fold_status of the frame before {self._pending[0]} ns after "
                f"{float(self.cfg.status_wait_s):g} s: deciding on the stage "
                f"{self._schedule.stage!r} (is the controller running?)",
                throttle_duration_sec=5.0)
            self._decide_pending()
        return self._pending is not None

    def _decide_pending(self) -> None:
        stamp, rgb, _ = self._pending
        self._pending = None
        self._decide(rgb, stamp)

    def _decide(self, rgb: np.ndarray, stamp: int) -> None:
        skip = self._schedule.skip_reason(stamp)
        if skip:
            self._verdict(stamp, "skipped", skip)
            return
        t0 = time.perf_counter()
        out = self._perceive(rgb)
        if out is None:
            self._verdict(stamp, "failed", self._last_reason)
            return
        if out.segmentation.shape != rgb.shape[:2]:
            self._drop("dropped_images", f"segmentation {out.segmentation.shape} does not match "
                                         f"the image {rgb.shape[:2]}")
            self._verdict(stamp, "failed", self._last_reason)
            return
        h, w = rgb.shape[:2]
        ex = assemble(out.keypoints, out.segmentation, self._camera, self._assembly, stamp,
                      self._seq)
        self._extract_ms.append((time.perf_counter() - t0) * 1e3)
        if ex.graph is not None:  # a failed extraction is retried on the next image
            self._schedule.on_extracted(stamp)
        kps = tuple(k for k in out.keypoints if 0 <= k.u <= w and 0 <= k.v <= h)
        self._kp_pub.publish(String(data=encode(KeypointSet(
            stamp_ns=stamp, frame_id=CAMERA_FRAME, seq=self._seq, image_width=w,
            image_height=h, keypoints=kps))))
        self._seg_pub.publish(image_msg(out.segmentation, stamp, "mono8"))
        if ex.graph is not None:
            self._counts["extractions"] += 1
            graph_text = encode(ex.graph)
            self._graph_pub.publish(String(data=graph_text))
            self._verdict(stamp, "extracted", "", ex.graph.seq, graph_text)
        else:
            self._drop("failed_extractions", f"extraction failed ({ex.failure.reason}): "
                                             f"{ex.failure.message}")
            self._verdict(stamp, "failed", f"{ex.failure.reason}: {ex.failure.message}")
        if self.cfg.publish_debug:
            label = "ok" if ex.graph is not None else f"failed: {ex.failure.reason}"
            self._debug_pub.publish(image_msg(draw_graph(rgb, ex.graph, out.segmentation,
                                                         label=label), stamp))
        self._seq += 1

    def _verdict(self, stamp: int, outcome: str, reason: str, graph_seq: int | None = None,
                 graph_text: str | None = None) -> None:
        text = encode(ExtractionStatus(stamp_ns=stamp, frame_id=CAMERA_FRAME,
                                       seq=self._verdict_seq, outcome=outcome,
                                       graph_seq=graph_seq, reason=reason[:1024]))
        self._verdict_seq += 1
        self._last_verdict = (stamp, text, graph_text)
        self._verdict_pub.publish(String(data=text))

    def _say_again(self, stamp: int) -> None:
        """A waiting frame came again: its graph and verdict again, for a node that came up
        late (the nodes skip what they already have)."""
        if self._last_verdict is None or self._last_verdict[0] != stamp:
            return
        _, text, graph_text = self._last_verdict
        if graph_text is not None:
            self._graph_pub.publish(String(data=graph_text))
        self._verdict_pub.publish(String(data=text))

    def _subscribers_ready(self) -> bool:
        """False while the first extraction waits for ``wait_for_subscribers`` (bounded)."""
        if not self._awaited or self._schedule.extracted:
            return True
        missing = []
        graph_subs = self.get_subscriptions_info_by_topic(self._graph_pub.topic_name)
        missing += [f"{n} on {self._graph_pub.topic_name}" for n in self._awaited
                    if not any(i.node_name == n for i in graph_subs)]
        on_image = {i.node_name for i in self.get_subscriptions_info_by_topic(IMAGE_TOPIC)}
        missing += [f"{n} on {IMAGE_TOPIC}" for n in sorted(
            {i.node_name for i in self.get_subscriptions_info_by_topic(EXTRACTION_TOPIC)})
            if n not in on_image]
        for pub in (self._graph_pub, self._verdict_pub):
            if pub.get_subscription_count() < len(self.get_subscriptions_info_by_topic(
                    pub.topic_name)):
                missing.append(f"matching on {pub.topic_name}")
        return self._subscriber_wait.done(
            missing, self.get_logger(), "still waiting for {missing} after {limit} s: "
            "extracting without them (are those nodes running on this ROS_DOMAIN_ID?)")

    def _extra_diagnostics(self) -> list[tuple[str, str]]:
        ms = list(self._extract_ms)
        return [("perception", self.cfg.perception),
                ("extract_ms_p99", f"{np.percentile(ms, 99):.1f}" if ms else "n/a")]


def _load_perceiver(weights: str, threads: int = 0):
    """The learned half on ``threads`` torch threads (0: torch's default), or a clear error
    saying what is missing and what to do."""
    try:
        from topofold_perception.infer import Perceiver
    except ImportError as err:
        raise RuntimeError(f"the learned perception (topofold_perception.infer.Perceiver) is "
                           f"not available ({err}); train it with `topofold train perception`"
                           f", or run the extractor with -p perception:=truth on the sim's "
                           f"ground truth") from err
    try:
        return Perceiver.load(weights or None, threads=threads or None)
    except (OSError, ValueError, RuntimeError) as err:
        raise RuntimeError(f"cannot load the perception weights {weights or '(default)'}: "
                           f"{err}") from err


# --- tracker -----------------------------------------------------------------------------


@dataclass(frozen=True)
class TrackerNodeConfig:
    window_px: int = TrackerConfig.window_px
    pyramid_levels: int = TrackerConfig.pyramid_levels
    fb_max_px: float = TrackerConfig.fb_max_px
    max_reacquire_px: float = TrackerConfig.max_reacquire_px
    # the pixel settings above are for a reference_px x reference_px image (the sim's); a
    # camera of another size scales them by sqrt(width * height) / reference_px (0: off)
    reference_px: int = TrackerConfig.reference_px
    image_buffer: int = 30  # recent images kept to seed a graph at its own image
    # take every image in the extractor's order: wait (at most extractor_wait_s, wall) for
    # its verdict on the image (/topofold/extraction); an image it extracted seeds the
    # tracker and gets no tracks (the dynamics node has its observed graph), any other is
    # tracked. The lockstep profiles set it: the run is then the in-process run, frame for
    # frame. Off, a graph seeds the tracker whenever it arrives.
    wait_for_extractor: bool = False
    extractor_wait_s: float = 5.0
    # the table pose: a calibration YAML's table_pose (topofold calibrate table), or else
    # R_cam_table and t_cam_table (p_cam = R p_table + t; the defaults are the sim's camera)
    calibration: str = ""
    R_cam_table: tuple[float, ...] = SIM_R_CAM_TABLE
    t_cam_table: tuple[float, ...] = SIM_T_CAM_TABLE


class TrackerNode(_PerceptionNode):
    """Image + observed graph -> tracks of every node, every image."""

    def __init__(self) -> None:
        super().__init__("tracker", ("dropped_infos", "dropped_graphs", "dropped_verdicts",
                                     "seeds", "tracks", "extractor_waits_timed_out"))
        self.cfg = cfg = declare_config(self, TrackerNodeConfig)
        self._pose = self._table_pose(cfg)
        self._tracker_cfg = TrackerConfig(window_px=int(cfg.window_px),
                                          pyramid_levels=int(cfg.pyramid_levels),
                                          fb_max_px=float(cfg.fb_max_px),
                                          max_reacquire_px=float(cfg.max_reacquire_px),
                                          reference_px=int(cfg.reference_px))
        self._tracker: NodeTracker | None = None
        self._images: deque[tuple[int, np.ndarray]] = deque(maxlen=max(1, cfg.image_buffer))
        self._seq = 0
        self._step_ms: deque[float] = deque(maxlen=300)
        reliable = QoSProfile(depth=2, reliability=ReliabilityPolicy.RELIABLE)
        self._tracks_pub = self.create_publisher(String, "/topofold/tracks", reliable)
        self.create_subscription(CameraInfo, INFO_TOPIC, self._on_info, reliable)
        self.create_subscription(Image, IMAGE_TOPIC, self._on_image, reliable)
        self.create_subscription(String, "/topofold/graph/observed", self._on_graph, reliable)
        # wait_for_extractor: the images in the extractor's order
        self._order = InExtractorOrder(float(cfg.extractor_wait_s),
                                       keep=2 * int(cfg.image_buffer))
        if cfg.wait_for_extractor:
            self.create_subscription(String, EXTRACTION_TOPIC, self._on_verdict,
                                     QoSProfile(depth=10,
                                                reliability=ReliabilityPolicy.RELIABLE))

    def _on_graph(self, msg: String) -> None:
        try:
            graph = decode(msg.data)
        except DecodeError as err:
            self._drop("dropped_graphs", f"dropped a graph: {err}")
            return
        if not isinstance(graph, TopoGraph):
            self._drop("dropped_graphs", f"dropped a {type(graph).__name__} where a TopoGraph "
                                         f"belongs")
            return
        if self.cfg.wait_for_extractor:
            self._order.on_graph(graph)
            self._take_images()
            return
        if self._camera is None or not self._images:
            self._drop("dropped_graphs", "dropped a graph: no image or camera_info yet")
            return
        # seed at the graph's own image when it is still buffered, else the latest
        image = next((im for s, im in self._images if s == graph.stamp_ns), self._images[-1][1])
        self._seed(graph, image)

    def _seed(self, graph: TopoGraph, image: np.ndarray) -> None:
        self._tracker = NodeTracker(self._camera, self._tracker_cfg)
        self._tracker.seed(graph, image)
        self._counts["seeds"] += 1

    def _on_verdict(self, msg: String) -> None:
        try:
            verdict = decode(msg.data, ExtractionStatus)
        except DecodeError as err:
            self._drop("dropped_verdicts", f"dropped an extraction status: {err}")
            return
        self._order.on_verdict(verdict)
        self._take_images()

    def _take_images(self) -> None:
        """The waiting images that can be taken now, in order: each once the extractor's
        verdict on it (and, when it extracted, its graph) is here, or extractor_wait_s on."""
        for take in self._order.take(time.monotonic()):
            if take.timed_out:  # counted and logged
                self._drop("extractor_waits_timed_out",
                           f"no extraction status (or its graph) for the image of "
                           f"{take.stamp_ns} ns after {self._order.wait_s:g} s: tracking it "
                           f"(is the extractor running?)")
            if take.kind == "seed":  # the dynamics node takes the observed graph
                self._seed(take.graph, take.image)
                continue
            if take.graph is not None:
                self.get_logger().warning(f"seeding graph {take.graph.seq}, of an image this "
                                          f"node did not receive, at the image of "
                                          f"{take.stamp_ns} ns")
                self._seed(take.graph, take.image)
            self._track(take.image, take.stamp_ns)
        if self._order.waiting:
            self._poll_soon()  # the wait is bounded

    def _on_poll(self) -> bool:
        self._take_images()
        return self._order.waiting > 0

    def _track(self, rgb: np.ndarray, stamp: int) -> None:
        if self._tracker is None:
            return
        t0 = time.perf_counter()
        tracks = self._tracker.update(rgb, stamp_ns=stamp, seq=self._seq)
        self._step_ms.append((time.perf_counter() - t0) * 1e3)
        self._tracks_pub.publish(String(data=encode(tracks)))
        self._counts["tracks"] += 1
        self._seq += 1

    def _on_image(self, msg: Image) -> None:
        rgb = self._image(msg)
        if rgb is None:
            return
        stamp = _stamp_ns(msg.header)
        if self._images and stamp == self._images[-1][0]:
            return  # a frame published again (the sim waiting in lockstep)
        self._images.append((stamp, rgb))
        if self.cfg.wait_for_extractor:
            self._order.push_image(stamp, rgb, time.monotonic())
            self._take_images()
            return
        self._track(rgb, stamp)

    def _extra_diagnostics(self) -> list[tuple[str, str]]:
        ms = list(self._step_ms)
        return [("track_ms_p99", f"{np.percentile(ms, 99):.2f}" if ms else "n/a")]


# --- camera bridge -----------------------------------------------------------------------


@dataclass(frozen=True)
class BridgeNodeConfig:
    source: str = ""  # an image folder, a video file, /dev/videoN or N
    calibration: str = ""  # a camera_calibration YAML (see bridge.py)
    rate_hz: float = 30.0  # publishing rate (a video's own rate when 0)
    loop: bool = False  # start the folder or video over at its end
    # a calibration with lens distortion: publish each frame remapped to an ideal pinhole
    # (calibrate.Rectifier, as image_proc rectifies) and camera_info without distortion, since
    # the network and the graph's 3D take the image as a pinhole's. Off: the raw frames and
    # the YAML's camera_info as they are (a warning then says the distortion is not undone)
    rectify: bool = True  # (a calibration with an overhead_view needs it on)
    rectify_alpha: float = 0.0  # 0: only pixels that see the scene (no black borders); 1: all


class CameraBridgeNode(_PerceptionNode):
    """Frames from a folder, video or V4L2 device -> the camera topics."""

    def __init__(self) -> None:
        super().__init__("camera_bridge", ("published",))
        self.cfg = cfg = declare_config(self, BridgeNodeConfig)
        if not cfg.source or not cfg.calibration:
            raise ValueError("camera_bridge needs -p source:=FOLDER|VIDEO|/dev/videoN and "
                             "-p calibration:=CAMERA.yaml")
        try:
            self._raw_calib, self._rectifier = self._camera_setup(cfg)
            # a device is asked for the calibrated size (a file keeps its own, checked per
            # frame)
            self._source = FrameSource.open(cfg.source, loop=bool(cfg.loop),
                                            device_size=(self._raw_calib.width,
                                                         self._raw_calib.height))
        except (BridgeError, CalibrationError) as err:
            raise ValueError(f"camera_bridge: {err}") from err
        self._calib = self._rectifier.rectified if self._rectifier is not None \
            else self._raw_calib
        # a live camera is read as it runs and the newest frame published, stamped when taken
        self._live = LiveFrames(self._source) if self._source.is_device else None
        rate = float(cfg.rate_hz) or (self._source.rate_hz or 30.0)
        reliable = QoSProfile(depth=2, reliability=ReliabilityPolicy.RELIABLE)
        self._image_pub = self.create_publisher(Image, IMAGE_TOPIC, reliable)
        self._info_pub = self.create_publisher(CameraInfo, INFO_TOPIC, reliable)
        self._ended = False
        self.create_timer(1.0 / rate, self._publish_frame)
        self.get_logger().info(f"publishing {self._source.description} at {rate:g} Hz")

    def _camera_setup(self, cfg: BridgeNodeConfig) -> tuple[Calibration, Rectifier | None]:
        """The calibration of the source's frames and, where they are remapped before they
        are published, the Rectifier that does it."""
        raw = load_calibration(cfg.calibration)
        if raw.overhead is not None:
            if not cfg.rectify:
                raise CalibrationError(f"{cfg.calibration} asks for an overhead view, which "
                                       f"needs rectify:=true")
            rectifier = Rectifier(raw, float(cfg.rectify_alpha))
            o = raw.overhead
            self.get_logger().info(
                f"publishing the overhead view: {o.width}x{o.height} px at {o.px_per_m:g} "
                f"px/m around ({o.centre_xy_m[0]:g}, {o.centre_xy_m[1]:g}) m, "
                f"{rectifier.outside:.0%} of it outside the camera's image")
            return raw, rectifier
        if not has_distortion(raw):
            return raw, None
        if not cfg.rectify:
            self.get_logger().warning("the calibration has lens distortion and rectify is "
                                      "off: the extractor takes the frames as a pinhole's")
            return raw, None
        rectifier = Rectifier(raw, float(cfg.rectify_alpha))
        self.get_logger().info(f"rectifying the frames (fx {rectifier.rectified.K[0, 0]:.1f} "
                               f"px after)")
        return raw, rectifier

    def _next_frame(self) -> tuple[np.ndarray | None, float]:
        """(frame or None at the end, its age in s); a live camera with no new frame since
        the last tick gives (None, -1)."""
        if self._live is None:
            return self._source.read(), 0.0
        got = self._live.latest()
        if got is not None:
            return got
        return (None, 0.0) if self._live.ended else (None, -1.0)

    def _publish_frame(self) -> None:
        if self._ended:
            return
        try:
            frame, age_s = self._next_frame()
            if frame is None and age_s < 0:
                return  # the camera has no new frame yet
            if frame is not None:
                frame = fit_to_calibration(frame, self._raw_calib)
                if self._rectifier is not None:
                    frame = self._rectifier(frame)
        except BridgeError as err:
            self._drop("dropped_images", f"skipped a frame: {err}")
            return
        if frame is None:
            self._ended = True
            self._last_reason = self._live.reason if self._live is not None and \
                self._live.reason else f"end of {self._source.description}"
            self.get_logger().info(self._last_reason)
            return
        stamp = self.get_clock().now().nanoseconds - int(age_s * 1e9)
        c = self._calib
        self._info_pub.publish(camera_info_msg(c.width, c.height, c.K, c.D, c.R, c.P,
                                               c.distortion_model, stamp))
        self._image_pub.publish(image_msg(frame, stamp))
        self._counts["published"] += 1

    def destroy_node(self) -> None:
        if self._live is not None:
            self._live.close()
        self._source.close()
        super().destroy_node()


# --- entry points ------------------------------------------------------------------------

ROLES = {"extractor": ExtractorNode, "tracker": TrackerNode, "camera_bridge": CameraBridgeNode}


def role_from_args(argv: list[str]) -> str:
    """The ``role`` parameter given as ``-p role:=NAME`` among the ROS arguments."""
    for k, arg in enumerate(argv):
        if arg in ("-p", "--param") and k + 1 < len(argv) and argv[k + 1].startswith("role:="):
            return argv[k + 1].split(":=", 1)[1]
    raise SystemExit(f"topofold_perception.node: pass --ros-args -p role:=NAME with NAME one "
                     f"of {', '.join(ROLES)}")


def _drop_role(argv: list[str]) -> list[str]:
    out: list[str] = []
    skip = False
    for k, arg in enumerate(argv):
        if skip:
            skip = False
            continue
        if arg in ("-p", "--param") and k + 1 < len(argv) and argv[k + 1].startswith("role:="):
            skip = True
            continue
        out.append(arg)
    return out


def main(args: list[str] | None = None) -> None:
    argv = list(sys.argv if args is None else args)
    role = role_from_args(argv)
    if role not in ROLES:
        raise SystemExit(f"role:={role}: use one of {', '.join(ROLES)}")
    run_node(ROLES[role], _drop_role(argv))


def extractor_main(args: list[str] | None = None) -> None:
    run_node(ExtractorNode, args)


def tracker_main(args: list[str] | None = None) -> None:
    run_node(TrackerNode, args)


def camera_bridge_main(args: list[str] | None = None) -> None:
    run_node(CameraBridgeNode, args)


if __name__ == "__main__":
    main()

