"""Perception over DDS: the camera bridge publishes a folder of sim images with the sim's
calibration, the extractor (explicit ground-truth mode: keypoints from /sim/garment_truth, the
layer image from /sim/layers, both published here) assembles observed graphs, and the tracker
tracks their nodes on every image; malformed images and graphs are dropped and counted."""

from __future__ import annotations

import subprocess
import sys

import cv2
import numpy as np
import pytest

from tests.helpers.ros_wait import spin_until

pytestmark = pytest.mark.ros


def test_bridge_extractor_tracker_flow(ros_env, sim_observation, tmp_path) -> None:
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.node import Node
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import Image
    from std_msgs.msg import String

    from msgs_json import DecodeError, NodeTracks, TopoGraph, decode, encode
    from topofold.ros.common import stop_process_group
    from topofold_perception.bridge import calibration_yaml
    from topofold_perception.node import image_msg
    from topofold_perception.types import CameraModel
    from topofold_sim.camera import CameraConfig

    folder = tmp_path / "frames"
    folder.mkdir()
    for k in range(3):  # the same still frame: every node is trackable, none moves
        cv2.imwrite(str(folder / f"{k:03d}.png"), cv2.cvtColor(sim_observation.frame.rgb,
                                                               cv2.COLOR_RGB2BGR))
    calib = tmp_path / "camera.yaml"
    calib.write_text(calibration_yaml(CameraModel.from_sim(CameraConfig())))
    launch = subprocess.Popen(
        [sys.executable, "-m", "topofold.cli", "launch", "perception",
         "-p", f"camera_bridge.source:={folder}", "-p", f"*.calibration:={calib}",
         "-p", "camera_bridge.loop:=true", "-p", "camera_bridge.rate_hz:=15.0",
         "-p", "extractor.perception:=truth"], env=ros_env, start_new_session=True)
    rclpy.init()
    node = Node("perception_node_test")
    reliable = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
    got: dict[str, list] = {k: [] for k in ("graph", "tracks", "keypoints", "seg", "debug",
                                            "verdict")}
    diags: dict[str, dict[str, str]] = {}
    def on_graph(m: String) -> None:
        try:
            got["graph"].append(decode(m.data))
        except DecodeError:
            pass  # the malformed graph this test publishes itself

    node.create_subscription(String, "/topofold/graph/observed", on_graph, reliable)
    node.create_subscription(String, "/topofold/tracks",
                             lambda m: got["tracks"].append(decode(m.data)), reliable)
    node.create_subscription(String, "/topofold/keypoints",
                             lambda m: got["keypoints"].append(decode(m.data)), reliable)
    node.create_subscription(String, "/topofold/extraction",
                             lambda m: got["verdict"].append(decode(m.data)), reliable)
    node.create_subscription(Image, "/topofold/segmentation", got["seg"].append, reliable)
    node.create_subscription(Image, "/topofold/debug/image", got["debug"].append, reliable)
    node.create_subscription(
        DiagnosticArray, "/diagnostics",
        lambda m: diags.update({s.name: {kv.key: kv.value for kv in s.values}
                                for s in m.status}), 10)
    truth_pub = node.create_publisher(String, "/sim/garment_truth", reliable)
    layers_pub = node.create_publisher(Image, "/sim/layers", reliable)
    image_pub = node.create_publisher(Image, "/camera/color/image_raw", reliable)
    graph_pub = node.create_publisher(String, "/topofold/graph/observed", reliable)
    truth = String(data=encode(sim_observation.truth))
    layers = image_msg(sim_observation.labels.layers, sim_observation.stamp_ns, "mono8")

    def feeding(done) -> bool:
        truth_pub.publish(truth)  # the extractor keeps the latest of each
        layers_pub.publish(layers)
        return done()

    try:
        assert spin_until(node, lambda: feeding(
            lambda: node.count_subscribers("/sim/layers") > 0 and got["graph"]), 120), \
            f"no observed graph: diagnostics {diags}"
        graph = got["graph"][-1]
        assert isinstance(graph, TopoGraph) and graph.source == "observed"
        assert graph.count_by_type() == {"vertex": 8, "crease": 0, "sleeve": 8}
        graphs = lambda: {g.seq: g for g in got["graph"]}  # noqa: E731
        assert spin_until(node, lambda: any(t.graph_seq in graphs() for t in got["tracks"]),
                          60), f"no tracks of graphs {sorted(graphs())}: diagnostics {diags}"
        tracks = next(t for t in got["tracks"] if t.graph_seq in graphs())
        assert isinstance(tracks, NodeTracks) and len(tracks.tracks) == 16
        truth_px = {n.id: n.pixel for n in graphs()[tracks.graph_seq].nodes}
        assert all(t.visible and np.hypot(*np.subtract(t.pixel, truth_px[t.node_id])) < 0.5
                   for t in tracks.tracks)
        seg = got["seg"][-1]
        assert seg.encoding == "mono8" and max(seg.data) <= 4
        # the debug image is published after the graph: wait for it (under load it can lag)
        assert spin_until(node, lambda: got["keypoints"] and got["debug"], 30), \
            f"no keypoints or debug image: diagnostics {diags}"
        assert got["keypoints"][-1].image_width == 256
        # a verdict on every image: the extracted ones name the graph published before them
        assert spin_until(node, lambda: any(v.outcome == "extracted" for v in got["verdict"]),
                          30), f"no extraction status: diagnostics {diags}"
        extracted = [v for v in got["verdict"] if v.outcome == "extracted"]
        assert all(v.graph_seq in graphs() for v in extracted), (extracted, sorted(graphs()))
        assert all(v.stamp_ns == graphs()[v.graph_seq].stamp_ns for v in extracted)
        # malformed inputs are dropped, counted and do not stop the nodes
        for _ in range(3):
            image_pub.publish(Image(height=2, width=2, encoding="16UC1", step=4,
                                    data=bytes(8)))
            graph_pub.publish(String(data='{"schema": "topofold/TopoGraph"}'))
            rclpy.spin_once(node, timeout_sec=0.05)
        assert spin_until(node, lambda: int(diags.get("extractor", {}).get(
            "dropped_images", 0)) >= 1 and int(diags.get("tracker", {}).get(
                "dropped_graphs", 0)) >= 1, 30), diags
        assert spin_until(node, lambda: int(diags.get("camera_bridge", {}).get(
            "published", 0)) > 3, 10), diags
        assert launch.poll() is None, "a perception node died"
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
        stop_process_group(launch)


def test_a_half_built_rclpy_future_dies_quietly_and_other_unraisables_do_not(capsys) -> None:
    """A Ctrl-C inside rclpy's Future.__init__ leaves a future whose __del__ raises at exit;
    the nodes' unraisable hook drops exactly that (it made a node graph's clean stop print a
    traceback), and passes anything else on."""
    import gc

    from rclpy.task import Future

    from topofold.ros.common import _quiet_half_built_futures

    class Loud:
        def __del__(self):
            raise ValueError("this one is reported")

    saved = sys.unraisablehook
    sys.unraisablehook = _quiet_half_built_futures
    try:
        half = Future.__new__(Future)  # no __init__: no _exception, as after the Ctrl-C
        del half
        gc.collect()
        assert "Traceback" not in capsys.readouterr().err
        loud = Loud()
        del loud
        gc.collect()
        assert "this one is reported" in capsys.readouterr().err
    finally:
        sys.unraisablehook = saved
