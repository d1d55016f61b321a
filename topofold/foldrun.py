"""A recorded fold, read back from its bag: the report, the stage strip and the animation.

``read_fold(bag)`` collects what the sim_fold node graph published (fold status, the sim's
ground truth, the controller's graph, actions, camera images) by stamp; ``fold_report`` turns it
into the run's figures (success as ``topofold bench fold`` judges it, area ratio, folds used,
sim and wall time, feedback rate, image-to-command latency); ``stage_strip`` draws the paper's
Fig. 6 style strip (the graph grey, the grasp node blue, the feature nodes green, their targets
red) on the camera images at the fold's key instants, and ``animation`` writes a GIF.
"""

from __future__ import annotations

import bisect
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from rosbags.typesys import Stores, get_typestore

from msgs_json import DecodeError, FoldStatus, GarmentTruth, RobotAction, TopoGraph, decode
from topofold.bag.reader import BagReader
from topofold.errors import TopofoldError

IMAGE_TOPIC = "/camera/color/image_raw"
STATUS_TOPIC = "/topofold/fold_status"
GRAPH_TOPIC = "/topofold/graph"
TRUTH_TOPIC = "/sim/garment_truth"
ACTION_TOPIC = "/topofold/action"
DIAGNOSTICS_TOPIC = "/diagnostics"
JSON_TOPICS = (STATUS_TOPIC, GRAPH_TOPIC, TRUTH_TOPIC, ACTION_TOPIC)
SUCCESS_AREA_RATIO = 0.40  # of the flat area, after at most MAX_FOLDS pick-and-places
MAX_FOLDS = 4

GREY, BLUE, GREEN, RED = (170, 170, 170), (30, 80, 255), (30, 210, 60), (235, 30, 30)


class FoldRunError(TopofoldError):
    """A recorded fold could not be read back."""


@dataclass
class FoldLog:
    """What a sim_fold bag holds, by sim stamp (ns)."""

    bag: Path
    statuses: list[FoldStatus] = field(default_factory=list)
    truths: dict[int, GarmentTruth] = field(default_factory=dict)
    graphs: dict[int, TopoGraph] = field(default_factory=dict)
    actions: dict[int, RobotAction] = field(default_factory=dict)
    image_log_ns: dict[int, int] = field(default_factory=dict)  # stamp -> first log time
    action_log_ns: dict[int, int] = field(default_factory=dict)
    K: np.ndarray | None = None
    wall_s: float = 0.0
    invalid_payloads: int = 0
    # From the sim's /diagnostics: when its cloth solver blew up (sim s), or None.
    cloth_exploded_at_s: float | None = None
    cloth_exploded_message: str = ""

    def graph_at(self, stamp_ns: int) -> TopoGraph | None:
        """The controller's graph at ``stamp_ns`` or the latest before it."""
        keys = sorted(self.graphs)
        k = bisect.bisect_right(keys, stamp_ns)
        return self.graphs[keys[k - 1]] if k else None


def read_fold(bag: Path) -> FoldLog:
    reader = BagReader(bag)
    meta = reader.metadata
    log = FoldLog(bag=bag, wall_s=meta.duration_ns / 1e9)
    store = get_typestore(Stores.ROS2_JAZZY)
    for m in reader.messages([*JSON_TOPICS, IMAGE_TOPIC, "/camera/color/camera_info",
                              DIAGNOSTICS_TOPIC]):
        if m.topic == DIAGNOSTICS_TOPIC:
            if log.cloth_exploded_at_s is None:
                _read_explosion(log, store.deserialize_cdr(
                    m.data, "diagnostic_msgs/msg/DiagnosticArray"))
            continue
        if m.topic == IMAGE_TOPIC:
            stamp = _header_stamp(store.deserialize_cdr(m.data, "sensor_msgs/msg/Image"))
            log.image_log_ns.setdefault(stamp, m.log_time_ns)
            continue
        if m.topic == "/camera/color/camera_info":
            if log.K is None:
                info = store.deserialize_cdr(m.data, "sensor_msgs/msg/CameraInfo")
                log.K = np.asarray(info.k, float).reshape(3, 3)
            continue
        text = store.deserialize_cdr(m.data, "std_msgs/msg/String").data
        try:
            msg = decode(text)
        except DecodeError:
            log.invalid_payloads += 1
            continue
        if m.topic == STATUS_TOPIC and isinstance(msg, FoldStatus):
            log.statuses.append(msg)
        elif m.topic == TRUTH_TOPIC and isinstance(msg, GarmentTruth):
            log.truths[msg.stamp_ns] = msg
        elif m.topic == GRAPH_TOPIC and isinstance(msg, TopoGraph):
            log.graphs.setdefault(msg.stamp_ns, msg)
        elif m.topic == ACTION_TOPIC and isinstance(msg, RobotAction):
            log.actions[msg.stamp_ns] = msg
            log.action_log_ns.setdefault(msg.stamp_ns, m.log_time_ns)
    if not log.statuses:
        raise FoldRunError(f"{bag}: no {STATUS_TOPIC} messages were recorded: did the "
                           f"controller run? (see its output in the launch log)")
    if not log.truths:
        raise FoldRunError(f"{bag}: no {TRUTH_TOPIC} messages were recorded")
    return log


def _read_explosion(log: FoldLog, array) -> None:
    from topofold_sim.session import EXPLODED_KEY  # the sim node's diagnostic key

    for status in (s for s in array.status if s.name == "sim"):
        for kv in (kv for kv in status.values if kv.key == EXPLODED_KEY):
            log.cloth_exploded_at_s = float(kv.value)
            log.cloth_exploded_message = status.message


def _header_stamp(msg) -> int:
    return int(msg.header.stamp.sec) * 1_000_000_000 + int(msg.header.stamp.nanosec)


def image_at(bag: Path, stamps: list[int]) -> dict[int, np.ndarray]:
    """The camera images (rgb) at ``stamps`` (the first of each stamp)."""
    want, out = set(stamps), {}
    store = get_typestore(Stores.ROS2_JAZZY)
    for m in BagReader(bag).messages([IMAGE_TOPIC]):
        img = store.deserialize_cdr(m.data, "sensor_msgs/msg/Image")
        stamp = _header_stamp(img)
        if stamp in want and stamp not in out:
            out[stamp] = np.frombuffer(bytes(img.data), np.uint8).reshape(
                img.height, img.width, 3).copy()
    return out


# --- the report ---------------------------------------------------------------------------

def on_table(graph: TopoGraph) -> bool:
    """Every node over the table top (±0.7 m) and not below it."""
    p = np.array([n.p for n in graph.nodes])
    return bool(np.all(np.abs(p[:, :2]) < 0.7) and p[:, 2].min() > -0.03)


def trial_success(done: bool, area_ratio: float, folds_used: int, on_the_table: bool) -> bool:
    """The issue's trial: done, area <= 0.40 of the flat area after at most 4 pick-and-places,
    the garment on the table."""
    return bool(done and area_ratio <= SUCCESS_AREA_RATIO and folds_used <= MAX_FOLDS
                and on_the_table)


def fold_events(log: FoldLog) -> list[dict[str, Any]]:
    """One entry per pick-and-place: its kind, start (approach) and release stamps."""
    events: list[dict[str, Any]] = []
    prev = None
    for s in log.statuses:
        if s.stage == "approach" and (prev is None or prev.stage != "approach"):
            events.append({"fold": s.fold_index, "kind": s.fold_kind, "start_ns": s.stamp_ns,
                           "release_ns": None, "status": s})
        if prev is not None and prev.stage == "place" and s.stage == "leave" and events:
            events[-1]["release_ns"] = s.stamp_ns
            events[-1]["status_at_release"] = prev
        prev = s
    return events


def fold_report(log: FoldLog) -> dict[str, Any]:
    last = log.statuses[-1]
    final = log.truths[max(log.truths)]
    first = log.truths[min(log.truths)]
    events = fold_events(log)
    folds_used = len({e["fold"] for e in events})
    table = on_table(final)
    exploded = log.cloth_exploded_at_s is not None
    # A trial whose simulated cloth blew up is void: not a success, whatever its area says.
    # So is one the operator stopped (topofold control stop), however it lies.
    from topofold_control.controller import STOPPED_PREFIX

    stopped = last.message.startswith(STOPPED_PREFIX)
    success = trial_success(last.done, final.area_ratio, folds_used, table) and not exploded \
        and not stopped
    ticks = sorted({s.stamp_ns for s in log.statuses})
    fed = sum(1 for t in ticks if t in log.graphs)
    sim_s = (ticks[-1] - ticks[0]) * 1e-9 if len(ticks) > 1 else 0.0
    latencies = [(log.action_log_ns[t] - log.image_log_ns[t]) * 1e-6 for t in ticks
                 if t in log.action_log_ns and t in log.image_log_ns]
    modes: dict[str, int] = {}
    for s in log.statuses:
        modes[s.control_mode] = modes.get(s.control_mode, 0) + 1

    def pct(v: list[float], q: float) -> float | None:
        return float(np.percentile(v, q)) if v else None

    return {
        "success": success, "done": bool(last.done), "stopped_by_operator": stopped,
        "message": log.cloth_exploded_message if exploded else last.message,
        "cloth_exploded_at_s": log.cloth_exploded_at_s,
        "area_ratio_start": float(first.area_ratio), "area_ratio": float(final.area_ratio),
        "max_diameter_m": float(final.max_diameter_m), "on_table": table,
        "folds_used": folds_used,
        "folds": [{"fold": e["fold"], "kind": e["kind"], "start_s": e["start_ns"] * 1e-9,
                   "release_s": None if e["release_ns"] is None else e["release_ns"] * 1e-9}
                  for e in events],
        "sim_time_s": sim_s, "wall_s": log.wall_s,
        "real_time_factor": sim_s / log.wall_s if log.wall_s > 0 else None,
        "controller_ticks": len(ticks),
        "ticks_with_their_frames_graph": fed,
        "feedback_rate_hz": fed / sim_s if sim_s > 0 else None,
        "image_to_command_ms_p50": pct(latencies, 50),
        "image_to_command_ms_p95": pct(latencies, 95),
        "control_modes": modes, "invalid_payloads": log.invalid_payloads,
    }


# --- pictures -----------------------------------------------------------------------------

def _camera(K: np.ndarray):
    """The sim's overhead camera with the recorded intrinsics (CameraInfo has no pose)."""
    from topofold_perception.types import CameraModel
    from topofold_sim.camera import CameraConfig

    cam = CameraConfig()
    return CameraModel(width=cam.width_px, height=cam.height_px, K=K,
                       R_cam_table=np.asarray(cam.R_cam_table),
                       t_cam_table=np.asarray(cam.t_cam_table))


def draw_plan(rgb: np.ndarray, graph: TopoGraph | None, status: FoldStatus | None,
              K: np.ndarray, label: str, scale: int = 2) -> np.ndarray:
    """The paper's Fig. 6 colours over the camera image: graph grey, grasp node blue, feature
    nodes green, their targets red (upscaled ``scale`` times)."""
    img = cv2.resize(np.ascontiguousarray(rgb), None, fx=scale, fy=scale,
                     interpolation=cv2.INTER_LINEAR)

    camera = _camera(K)

    def px(p) -> tuple[int, int]:
        uv = camera.project(np.asarray(p, float))[0] * scale
        return int(round(uv[0])), int(round(uv[1]))

    if graph is not None:
        pos = {n.id: n.p for n in graph.nodes}
        for e in graph.edges:
            cv2.line(img, px(pos[e.source]), px(pos[e.target]), GREY, 2, cv2.LINE_AA)
        for p in pos.values():
            cv2.circle(img, px(p), 4, GREY, -1, cv2.LINE_AA)
        if status is not None:
            for p in status.targets:
                cv2.circle(img, px(p), 6, RED, 2, cv2.LINE_AA)
            for i in status.feature_nodes:
                if i in pos:
                    cv2.circle(img, px(pos[i]), 5, GREEN, -1, cv2.LINE_AA)
            if status.grasp_node is not None and status.grasp_node in pos:
                cv2.circle(img, px(pos[status.grasp_node]), 7, BLUE, -1, cv2.LINE_AA)
    cv2.rectangle(img, (0, 0), (img.shape[1], 20), (0, 0, 0), -1)
    cv2.putText(img, label, (5, 15), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1,
                cv2.LINE_AA)
    return img


def key_instants(log: FoldLog) -> list[tuple[int, str, FoldStatus | None]]:
    """(stamp, label, status whose plan is drawn): the start, each fold planned and released,
    the end."""
    stamps = sorted(log.image_log_ns)
    out: list[tuple[int, str, FoldStatus | None]] = [(stamps[0], "flung", None)]
    for e in fold_events(log):
        out.append((e["start_ns"], f"fold {e['fold']}: {e['kind']} planned", e["status"]))
        if e["release_ns"] is not None:
            out.append((e["release_ns"], f"fold {e['fold']}: released",
                        e.get("status_at_release")))
    last = log.statuses[-1]
    area = log.truths[max(log.truths)].area_ratio
    out.append((stamps[-1], f"end: area {area:.2f}" + (" done" if last.done else ""), None))
    return [(min(stamps, key=lambda s, t=t: abs(s - t)), lab, st) for t, lab, st in out]


def stage_strip(log: FoldLog, path: Path, per_row: int = 5) -> Path:
    instants = key_instants(log)
    images = image_at(log.bag, [t for t, _, _ in instants])
    K = log.K if log.K is not None else _default_K()
    tiles = [draw_plan(images[t], log.graph_at(t), st, K, f"{lab}  t={t * 1e-9:.1f}s")
             for t, lab, st in instants if t in images]
    if not tiles:
        raise FoldRunError(f"{log.bag}: no camera images recorded for the strip")
    rows = []
    for k in range(0, len(tiles), per_row):
        row = tiles[k:k + per_row]
        row += [np.zeros_like(tiles[0])] * (per_row - len(row)) if len(tiles) > per_row else []
        rows.append(np.concatenate(row, axis=1))
    strip = np.concatenate(rows, axis=0)
    cv2.imwrite(str(path), cv2.cvtColor(strip, cv2.COLOR_RGB2BGR))
    return path


def animation(log: FoldLog, path: Path, every: int = 6, fps: int = 10) -> Path:
    """A GIF of every ``every``-th camera frame with the graph and the current plan."""
    from PIL import Image as PILImage

    stamps = sorted(log.image_log_ns)[::every]
    images = image_at(log.bag, stamps)
    K = log.K if log.K is not None else _default_K()
    by_stamp = {s.stamp_ns: s for s in log.statuses}
    frames = []
    for t in stamps:
        if t not in images:
            continue
        st = by_stamp.get(t)
        label = f"t={t * 1e-9:5.1f}s" + (f"  fold {st.fold_index} {st.fold_kind} {st.stage}"
                                         if st is not None else "")
        frames.append(PILImage.fromarray(draw_plan(images[t], log.graph_at(t), st, K, label,
                                                   scale=1)))
    if not frames:
        raise FoldRunError(f"{log.bag}: no camera images recorded for the animation")
    frames[0].save(path, save_all=True, append_images=frames[1:], duration=int(1000 / fps),
                   loop=0, optimize=True)
    return path


def _default_K() -> np.ndarray:
    from topofold_sim.camera import CameraConfig

    return np.asarray(CameraConfig().K, float)
