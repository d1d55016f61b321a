"""`topofold bag export`: images as PNGs (or an MP4), TopoFold payloads and other messages as
JSON lines, from a bag written here with known content."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from rosbags.typesys import Stores, get_typestore

from msgs_json import encode, to_dict
from msgs_json.examples import flat_jacket_graph
from topofold.bag import BagError, BagWriter, WriterConfig
from topofold.bag.export import ExportConfig, export, image_array
from topofold.cli import main as topofold_main

STORE = get_typestore(Stores.ROS2_JAZZY)
T0_NS = 1_700_000_000_000_000_000
STEP_NS = 33_333_333
W, H, N = 40, 30, 6


def _image(i: int, encoding: str = "rgb8") -> tuple[bytes, np.ndarray]:
    """The i-th test image (an rgb gradient shifted by i) serialised, and its pixels (RGB)."""
    t = STORE.types
    rgb = np.zeros((H, W, 3), np.uint8)
    rgb[..., 0] = (np.arange(W)[None, :] * 6 + i) % 256
    rgb[..., 1] = (np.arange(H)[:, None] * 8) % 256
    rgb[..., 2] = 200
    header = t["std_msgs/msg/Header"](stamp=t["builtin_interfaces/msg/Time"](sec=1, nanosec=i),
                                      frame_id="camera_color_optical")
    msg = t["sensor_msgs/msg/Image"](header=header, height=H, width=W, encoding=encoding,
                                     is_bigendian=0, step=W * 3, data=rgb.reshape(-1))
    return bytes(STORE.serialize_cdr(msg, "sensor_msgs/msg/Image")), rgb


def _string(text: str) -> bytes:
    return bytes(STORE.serialize_cdr(STORE.types["std_msgs/msg/String"](data=text),
                                     "std_msgs/msg/String"))


def _bool(value: bool) -> bytes:
    return bytes(STORE.serialize_cdr(STORE.types["std_msgs/msg/Bool"](data=value),
                                     "std_msgs/msg/Bool"))


@pytest.fixture
def bag(tmp_path: Path) -> tuple[Path, list[np.ndarray]]:
    """N images, N graphs (one of them not valid), N gripper commands."""
    path = tmp_path / "bag"
    images = []
    with BagWriter(path, WriterConfig(flush_interval_s=3600)) as w:
        w.add_topic("/camera/color/image_raw", "sensor_msgs/msg/Image")
        w.add_topic("/topofold/graph", "std_msgs/msg/String")
        w.add_topic("/gripper/command", "std_msgs/msg/Bool")
        graph = flat_jacket_graph()
        for i in range(N):
            t = T0_NS + i * STEP_NS
            data, rgb = _image(i)
            images.append(rgb)
            w.write("/camera/color/image_raw", data, t)
            payload = encode(graph) if i != 3 else '{"schema": "topofold/TopoGraph"}'
            w.write("/topofold/graph", _string(payload), t + 1)
            w.write("/gripper/command", _bool(i % 2 == 0), t + 2)
    return path, images


def test_export_writes_every_topic_as_files_people_read(bag, tmp_path: Path) -> None:
    path, images = bag
    out = tmp_path / "out"
    report = export(path, out, progress=False)
    assert report["/camera/color/image_raw"]["written"] == N
    pngs = sorted((out / "camera__color__image_raw").glob("*.png"))
    assert [p.name for p in pngs] == [f"{i:06d}_{1_000_000_000 + i}.png" for i in range(N)]
    for png, rgb in zip(pngs, images, strict=True):
        assert np.array_equal(cv2.imread(str(png))[..., ::-1], rgb)  # the pixels, in RGB

    lines = [json.loads(s) for s in (out / "topofold__graph.jsonl").read_text().splitlines()]
    assert len(lines) == N and lines[0]["log_time_ns"] == T0_NS + 1
    assert lines[0]["message"] == to_dict(flat_jacket_graph())
    assert "invalid" in lines[3] and lines[3]["data"].startswith('{"schema"')
    commands = [json.loads(s)["message"]["data"]
                for s in (out / "gripper__command.jsonl").read_text().splitlines()]
    assert commands == [i % 2 == 0 for i in range(N)]
    manifest = json.loads((out / "export.json").read_text())
    assert manifest["topics"]["/gripper/command"]["written"] == N

    with pytest.raises(BagError, match="already exists"):
        export(path, out, progress=False)


def test_export_every_nth_within_a_time_window_and_as_video(bag, tmp_path: Path) -> None:
    path, _ = bag
    out = tmp_path / "window"
    # from the 2nd frame (33 ms) to the 5th (133 ms), every 2nd message of each topic
    report = export(path, out, ExportConfig(topics=("/camera/color/image_raw",
                                                    "/gripper/command"),
                                            every=2, start_s=0.030, end_s=0.140),
                    progress=False)
    assert set(report) == {"/camera/color/image_raw", "/gripper/command"}
    assert report["/camera/color/image_raw"]["messages_in_range"] == 4
    names = sorted(p.name for p in (out / "camera__color__image_raw").glob("*.png"))
    assert names == [f"000000_{1_000_000_001}.png", f"000001_{1_000_000_003}.png"]

    video = tmp_path / "video"
    report = export(path, video, ExportConfig(topics=("/camera/color/image_raw",),
                                              video_fps=30.0), progress=False)
    cap = cv2.VideoCapture(str(video / "camera__color__image_raw.mp4"))
    frames = 0
    while cap.read()[0]:
        frames += 1
    assert frames == N == report["/camera/color/image_raw"]["written"]


def test_export_says_what_is_wrong(bag, tmp_path: Path, capsys) -> None:
    path, _ = bag
    with pytest.raises(BagError, match=r"has no topic /nope \(it has: /camera"):
        export(path, tmp_path / "x", ExportConfig(topics=("/nope",)), progress=False)
    assert topofold_main(["bag", "export", str(path), "--out", str(tmp_path / "y"),
                          "--every", "0"]) == 1
    assert "--every must be at least 1" in capsys.readouterr().err
    # an encoding export does not write is counted, with the reason, not a crash
    t = STORE.types
    msg = t["sensor_msgs/msg/Image"](header=t["std_msgs/msg/Header"](
        stamp=t["builtin_interfaces/msg/Time"](sec=0, nanosec=0), frame_id=""), height=2,
        width=2, encoding="yuv422", is_bigendian=0, step=4, data=np.zeros(8, np.uint8))
    with pytest.raises(BagError, match="encoding 'yuv422'"):
        image_array(msg)
    # an image shorter than its header says is one BagError, not a reshape's ValueError
    short = t["sensor_msgs/msg/Image"](header=msg.header, height=4, width=4, encoding="rgb8",
                                       is_bigendian=0, step=12, data=np.zeros(20, np.uint8))
    with pytest.raises(BagError, match="fewer than its size says"):
        image_array(short)


def test_a_depth_image_is_written_in_millimetres() -> None:
    t = STORE.types
    depth = np.array([[0.5, 1.25], [np.inf, 2.0]], np.float32)
    msg = t["sensor_msgs/msg/Image"](header=t["std_msgs/msg/Header"](
        stamp=t["builtin_interfaces/msg/Time"](sec=0, nanosec=0), frame_id=""), height=2,
        width=2, encoding="32FC1", is_bigendian=0, step=8,
        data=np.frombuffer(depth.tobytes(), np.uint8))
    mm = image_array(msg)
    assert mm.dtype == np.uint16 and mm.tolist() == [[500, 1250], [0, 2000]]


def test_a_reader_that_goes_away_stops_a_command_quietly(bag) -> None:
    """`topofold ... | head`: the pipe closes before the output is written."""
    import subprocess
    import sys

    path, _ = bag
    import os

    env = {k: v for k, v in os.environ.items() if k != "PYTHONUNBUFFERED"}  # stdout buffered
    proc = subprocess.Popen([sys.executable, "-m", "topofold.cli", "bag", "info", str(path)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    proc.stdout.close()
    err = proc.stderr.read()
    assert proc.wait(timeout=60) == 0, err
    assert "Traceback" not in err and "BrokenPipe" not in err
