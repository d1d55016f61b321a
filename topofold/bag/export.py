"""``topofold bag export``: a bag's messages as files that people and notebooks read.

- ``sensor_msgs/Image`` topics: one PNG per message (``OUT/<topic>/<index>_<stamp_ns>.png``;
  a 32FC1 depth image as a 16-bit PNG in millimetres), or with ``video_fps`` one MP4 per
  topic (``OUT/<topic>.mp4``);
- TopoFold's JSON payloads (``std_msgs/String``): one JSON line per message
  (``OUT/<topic>.jsonl``: ``log_time_ns`` and the decoded ``message``); a payload that does
  not validate against its schema is kept raw with the reason (``invalid``);
- every other type: one JSON line per message, its fields by introspection.

``OUT/export.json`` lists what was written per topic. Messages are deserialised with the
``rosbags`` type store, so no ROS installation is needed. Nothing under OUT is overwritten.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, fields, is_dataclass
from pathlib import Path
from typing import Any

import numpy as np

from msgs_json import DecodeError, decode, to_dict
from topofold.bag.errors import BagError
from topofold.bag.reader import BagReader

IMAGE_TYPE = "sensor_msgs/msg/Image"
JSON_TYPE = "std_msgs/msg/String"
MANIFEST = "export.json"


@dataclass(frozen=True)
class ExportConfig:
    """``topics`` (empty: all); every ``every``-th message of each topic; ``start_s`` /
    ``end_s`` seconds from the bag's start (None: its ends); ``video_fps`` > 0: images as
    one MP4 per topic at that rate."""

    topics: tuple[str, ...] = ()
    every: int = 1
    start_s: float | None = None
    end_s: float | None = None
    video_fps: float = 0.0

    def __post_init__(self) -> None:
        if self.every < 1:
            raise BagError(f"--every must be at least 1, got {self.every}")
        if self.video_fps < 0 or not math.isfinite(self.video_fps):
            raise BagError(f"--video must be a positive frame rate, got {self.video_fps:g}")
        if self.start_s is not None and self.end_s is not None and self.end_s < self.start_s:
            raise BagError(f"--end {self.end_s:g} s lies before --start {self.start_s:g} s")


def topic_slug(topic: str) -> str:
    """A file name for a topic: ``/camera/color/image_raw`` -> ``camera__color__image_raw``."""
    return topic.strip("/").replace("/", "__") or "_"


def plain(value: Any) -> Any:
    """A deserialised rosbags message as JSON-ready values (dicts in field order)."""
    if is_dataclass(value):
        return {f.name: plain(getattr(value, f.name)) for f in fields(value)
                if f.name != "__msgtype__"}
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, list | tuple):
        return [plain(v) for v in value]
    if isinstance(value, float) and not math.isfinite(value):
        return str(value)  # JSON has no inf / nan
    return value


def image_array(msg: Any) -> np.ndarray:
    """A sensor_msgs/Image as an array cv2.imwrite takes (BGR, gray or 16-bit depth in mm);
    BagError for an encoding it does not know."""
    h, w, enc, step = int(msg.height), int(msg.width), str(msg.encoding), int(msg.step)
    data = np.asarray(msg.data, dtype=np.uint8)
    if h <= 0 or w <= 0 or data.size < h * step:
        raise BagError(f"image {w}x{h} (step {step}) holds {data.size} bytes, fewer than its "
                       f"size says")
    data = data[:h * step]
    channels = {"rgb8": 3, "bgr8": 3, "rgba8": 4, "bgra8": 4, "mono8": 1, "8UC1": 1}
    if enc in channels:
        c = channels[enc]
        if step < w * c:
            raise BagError(f"image row step {step} is shorter than {w} pixels of {enc}")
        rows = data.reshape(h, step)[:, :w * c]
        img = rows.reshape(h, w, c) if c > 1 else rows.reshape(h, w)
        if enc.startswith("rgb"):
            return np.ascontiguousarray(img[..., [2, 1, 0]])
        return np.ascontiguousarray(img[..., :3]) if c == 4 else np.ascontiguousarray(img)
    if enc in ("32FC1", "16UC1", "mono16"):
        dtype = np.dtype(np.float32 if enc == "32FC1" else np.uint16)
        dtype = dtype.newbyteorder(">" if msg.is_bigendian else "<")
        if step < w * dtype.itemsize:
            raise BagError(f"image row step {step} is shorter than {w} pixels of {enc}")
        rows = data.reshape(h, step)[:, :w * dtype.itemsize]
        img = np.frombuffer(rows.tobytes(), dtype=dtype).reshape(h, w)
        if enc == "32FC1":  # metres -> millimetres; no return (inf, nan) -> 0
            mm = np.where(np.isfinite(img), img * 1000.0, 0.0)
            return np.clip(np.round(mm), 0, 65535).astype(np.uint16)
        return img.astype(np.uint16)
    raise BagError(f"image encoding {enc!r} is not one export writes (rgb8, bgr8, rgba8, "
                   f"bgra8, mono8, mono16, 16UC1, 32FC1)")


class _Topic:
    """What is written for one topic."""

    def __init__(self, out: Path, name: str, msg_type: str, cfg: ExportConfig) -> None:
        self.name, self.type, self.cfg = name, msg_type, cfg
        self.seen = self.written = 0
        self.skipped: dict[str, int] = {}
        self.path: Path
        self._video = None
        self._lines = None
        if msg_type == IMAGE_TYPE:
            self.kind = "video" if cfg.video_fps > 0 else "png"
            self.path = out / (topic_slug(name) + (".mp4" if cfg.video_fps > 0 else ""))
        else:
            self.kind = "jsonl"
            self.path = out / f"{topic_slug(name)}.jsonl"
            self._lines = self.path.open("w")

    def add(self, store: Any, log_time_ns: int, raw: bytes) -> None:
        self.seen += 1
        if (self.seen - 1) % self.cfg.every:
            return
        msg = store.deserialize_cdr(raw, self.type)
        if self.kind == "jsonl":
            self._lines.write(json.dumps({"log_time_ns": log_time_ns,
                                          **self._record(msg)}) + "\n")
            self.written += 1
            return
        try:
            img = image_array(msg)
        except BagError as err:
            self.skipped[str(err)] = self.skipped.get(str(err), 0) + 1
            return
        self._write_image(img, msg, log_time_ns)
        self.written += 1

    def _record(self, msg: Any) -> dict:
        if self.type != JSON_TYPE:
            return {"message": plain(msg)}
        try:
            return {"message": to_dict(decode(msg.data))}
        except DecodeError as err:
            return {"invalid": str(err), "data": msg.data}

    def _write_image(self, img: np.ndarray, msg: Any, log_time_ns: int) -> None:
        import cv2

        if self.kind == "png":
            self.path.mkdir(exist_ok=True)
            stamp = int(msg.header.stamp.sec) * 1_000_000_000 + int(msg.header.stamp.nanosec)
            name = self.path / f"{self.written:06d}_{stamp or log_time_ns}.png"
            if not cv2.imwrite(str(name), img):
                raise BagError(f"cannot write {name}")
            return
        if img.ndim == 2:  # the video is 8-bit colour: gray (depth scaled to its range)
            if img.dtype != np.uint8:
                top = max(int(img.max()), 1)
                img = (img.astype(np.float64) * (255.0 / top)).astype(np.uint8)
            img = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
        if self._video is None:
            self._video = cv2.VideoWriter(str(self.path), cv2.VideoWriter_fourcc(*"mp4v"),
                                          self.cfg.video_fps, (img.shape[1], img.shape[0]))
            if not self._video.isOpened():
                raise BagError(f"OpenCV cannot write {self.path} (no mp4v encoder)")
            self._size = (img.shape[1], img.shape[0])
        if (img.shape[1], img.shape[0]) != self._size:
            reason = f"frame size {img.shape[1]}x{img.shape[0]} differs from the video's"
            self.skipped[reason] = self.skipped.get(reason, 0) + 1
            self.written -= 1
            return
        self._video.write(img)

    def close(self) -> dict:
        if self._lines is not None:
            self._lines.close()
        if self._video is not None:
            self._video.release()
        return {"type": self.type, "kind": self.kind, "path": self.path.name,
                "messages_in_range": self.seen, "written": self.written,
                "skipped": self.skipped}


def export(bag: Path, out: Path, cfg: ExportConfig | None = None,
           progress: bool = True) -> dict[str, dict]:
    """Write the bag's messages under ``out`` (which must not exist yet); per topic what was
    written (also in ``out/export.json``)."""
    from rosbags.typesys import Stores, get_typestore
    from tqdm import tqdm

    cfg = cfg or ExportConfig()
    reader = BagReader(bag)
    meta = reader.metadata
    known = {t.name: t for t in meta.topics}
    missing = [t for t in cfg.topics if t not in known]
    if missing:
        raise BagError(f"{bag} has no topic {', '.join(missing)} (it has: "
                       f"{', '.join(sorted(known))})")
    chosen = [known[t] for t in (cfg.topics or sorted(known))]
    if out.exists():
        raise BagError(f"{out} already exists; not overwriting (choose another --out)")
    store = get_typestore(Stores.ROS2_JAZZY)
    unknown = [t.name for t in chosen if t.type not in store.types]
    if unknown and cfg.topics:
        raise BagError(f"no message definition for {', '.join(unknown)} in the rosbags type "
                       f"store; export the other topics")
    chosen = [t for t in chosen if t.name not in unknown]
    start_ns = None if cfg.start_s is None else meta.starting_time_ns + int(cfg.start_s * 1e9)
    end_ns = None if cfg.end_s is None else meta.starting_time_ns + int(cfg.end_s * 1e9)
    out.mkdir(parents=True)
    writers = {t.name: _Topic(out, t.name, t.type, cfg) for t in chosen}
    total = sum(t.message_count for t in chosen)
    try:
        with tqdm(total=total, desc=f"export {bag.name}", unit="msg",
                  disable=not progress) as bar:
            for m in reader.messages(list(writers), start_ns=start_ns):
                bar.update()
                if end_ns is not None and m.log_time_ns > end_ns:
                    continue
                try:
                    writers[m.topic].add(store, m.log_time_ns, m.data)
                except (ValueError, TypeError, KeyError, IndexError) as err:
                    raise BagError(f"{m.topic}: a message at {m.log_time_ns} ns does not "
                                   f"deserialise as {writers[m.topic].type} ({err}); the "
                                   f"export so far is in {out}: remove it to try again") \
                        from err
    finally:
        report = {name: w.close() for name, w in writers.items()}
    if unknown:
        report.update({name: {"type": known[name].type, "kind": "none", "written": 0,
                              "skipped": {"no message definition in the type store": 1}}
                       for name in unknown})
    (out / MANIFEST).write_text(json.dumps({"bag": str(bag), "config": {
        "topics": list(cfg.topics), "every": cfg.every, "start_s": cfg.start_s,
        "end_s": cfg.end_s, "video_fps": cfg.video_fps}, "topics": report}, indent=2) + "\n")
    return report
