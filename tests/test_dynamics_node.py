"""The dynamics node over DDS with the committed weights: an observed graph and tracks in, the
corrected and predicted graphs for every frame out, the Jacobian while the gripper holds a node;
malformed and inconsistent inputs dropped and counted in the diagnostics."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from tests.helpers.ros_wait import spin_until

pytestmark = pytest.mark.ros


def test_dynamics_node_answers_every_frame_and_drops_bad_input(ros_env) -> None:
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.node import Node
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from std_msgs.msg import String

    from msgs_json import NodeTrack, NodeTracks, RobotAction, decode, encode
    from topofold_dynamics.bench import synthetic_graph

    proc = subprocess.Popen([sys.executable, "-m", "topofold_dynamics.node"], env=ros_env,
                            start_new_session=True)
    rclpy.init()
    node = Node("dynamics_node_test")
    reliable = QoSProfile(depth=50, reliability=ReliabilityPolicy.RELIABLE)
    got: dict[str, list] = {"graph": [], "predicted": [], "jacobian": []}
    diags: list[dict[str, str]] = []
    for key, topic in (("graph", "/topofold/graph"), ("predicted", "/topofold/graph/predicted"),
                       ("jacobian", "/topofold/jacobian")):
        node.create_subscription(String, topic, lambda m, k=key: got[k].append(decode(m.data)),
                                 reliable)
    node.create_subscription(
        DiagnosticArray, "/diagnostics",
        lambda m: [diags.append({kv.key: kv.value for kv in s.values})
                   for s in m.status if s.name == "dynamics"], 10)
    pubs = {t: node.create_publisher(String, t, reliable) for t in (
        "/topofold/graph/observed", "/topofold/tracks", "/topofold/action")}
    g = synthetic_graph(16)
    try:
        assert spin_until(node, lambda: all(p.get_subscription_count() for p in pubs.values())
                          and node.count_publishers("/topofold/graph"), 60), \
            "the dynamics node did not come up"
        pubs["/topofold/graph/observed"].publish(String(data=encode(g)))
        assert spin_until(node, lambda: got["graph"], 20), "no corrected graph"
        grasp = g.nodes[-1]
        frames = 12
        for f in range(1, frames + 1):
            p = np.add(grasp.p, [0.0, 0.0, 0.004 * f]).tolist()
            pubs["/topofold/action"].publish(String(data=encode(RobotAction(
                stamp_ns=f, frame_id="table", seq=f, p_robot=tuple(p), gripper=1,
                grasped_node=grasp.id))))
            tracks = NodeTracks(stamp_ns=f * 33_333_333, frame_id="table", seq=f, graph_seq=0,
                                tracks=tuple(NodeTrack(node_id=n.id, pixel=(0.0, 0.0), p=n.p,
                                                       visible=True, confidence=1.0)
                                             for n in g.nodes))
            pubs["/topofold/tracks"].publish(String(data=encode(tracks)))
            assert spin_until(node, lambda f=f: len(got["graph"]) >= f + 1, 10), \
                f"frame {f} got no corrected graph"
        assert spin_until(node, lambda: len(got["predicted"]) == frames + 1, 10), \
            f"{len(got['predicted'])} predicted graphs for {frames + 1} frames"
        assert got["jacobian"], "no Jacobian while the gripper held a node"
        jac = got["jacobian"][-1]
        assert jac.grasp_node == grasp.id and np.isfinite(jac.jacobian).all()
        assert all(not x.invariant_errors() for x in got["graph"] + got["predicted"])
        stamps = [x.stamp_ns for x in got["graph"][1:]]
        assert stamps == [f * 33_333_333 for f in range(1, frames + 1)]
        # A re-extraction of the same topology, of an image older than the last frame (no
        # lockstep: it came late), re-seeds the tracker: its tracks are taken
        import dataclasses

        late = dataclasses.replace(g, seq=5, stamp_ns=3 * 33_333_333)
        pubs["/topofold/graph/observed"].publish(String(data=encode(late)))
        count = len(got["graph"])
        for f in range(frames + 1, frames + 4):
            pubs["/topofold/tracks"].publish(String(data=encode(NodeTracks(
                stamp_ns=f * 33_333_333, frame_id="table", seq=f, graph_seq=5,
                tracks=tuple(NodeTrack(node_id=n.id, pixel=(0.0, 0.0), p=n.p, visible=True,
                                       confidence=1.0) for n in g.nodes)))))
        assert spin_until(node, lambda: any(x.stamp_ns == (frames + 3) * 33_333_333
                                            for x in got["graph"][count:]), 10), \
            "the tracks of a late re-extraction were not taken"
        # Tracks that come before their graph (the tracker re-seeded on an extraction still
        # on its way here): held, and taken in order once the graph comes.
        base = (frames + 10) * 33_333_333
        for f in range(1, 4):
            pubs["/topofold/tracks"].publish(String(data=encode(NodeTracks(
                stamp_ns=base + f * 33_333_333, frame_id="table", seq=100 + f, graph_seq=9,
                tracks=tuple(NodeTrack(node_id=n.id, pixel=(0.0, 0.0), p=n.p, visible=True,
                                       confidence=1.0) for n in g.nodes)))))
        assert spin_until(node, lambda: diags and int(diags[-1]["held_tracks"]) >= 3, 15), \
            f"the early tracks were not held: {diags[-1:]}"
        count = len(got["graph"])
        pubs["/topofold/graph/observed"].publish(String(data=encode(
            dataclasses.replace(g, seq=9, stamp_ns=base))))
        want = [base + f * 33_333_333 for f in range(4)]
        assert spin_until(node, lambda: len(got["graph"]) >= count + 4, 10), \
            "the held tracks were not taken after their graph"
        assert [x.stamp_ns for x in got["graph"][count:count + 4]] == want
        assert spin_until(node, lambda: int(diags[-1]["held_tracks_taken"]) >= 3, 15), \
            diags[-1:]
        # Malformed and inconsistent inputs: dropped and counted, and the node lives on.
        for k in range(6):
            pubs["/topofold/tracks"].publish(String(data="not json" if k % 2 else encode(
                NodeTracks(stamp_ns=1, frame_id="table", seq=1, graph_seq=41, tracks=()))))
            pubs["/topofold/graph/observed"].publish(String(data='{"schema": "x"}'))
            rclpy.spin_once(node, timeout_sec=0.05)
        assert spin_until(node, lambda: diags and int(diags[-1]["dropped_inputs"]) >= 6, 15), \
            diags[-1:]
        assert proc.poll() is None, "the dynamics node died"
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
        from topofold.ros.common import stop_process_group

        stop_process_group(proc)
