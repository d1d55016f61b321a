"""dynamics node: f_feedback + f_forward + the deformation Jacobian per frame (DESIGN.md 3).

Subscribes ``/topofold/graph/observed`` (a new extraction resets the topology; an observed graph
of the same topology as the current one counts as one more frame, so a stream of graphs, e.g.
``/sim/garment_truth`` via ``observed_topic``, works without a tracker), ``/topofold/tracks``
(one frame each), ``/topofold/action`` and ``/topofold/fold_status`` (the feature nodes the
Jacobian is for). For every frame it receives it publishes ``/topofold/graph`` (Ĝ_t),
``/topofold/graph/predicted`` (G_{t+1}) and, while the gripper holds a node,
``/topofold/jacobian``, all stamped with the frame's stamp. Malformed or inconsistent inputs
and non-finite model outputs are dropped with a logged reason and counted in ``/diagnostics``.
A frame with the last frame's stamp (the sim publishes a waiting frame again)
is skipped, unless it brings a new topology. Tracks of a graph seq newer than the current one
(free-running, the tracker's tracks of a re-extraction can come before it) are held until that
graph comes (``pipeline.EarlyTracks``; counted as ``held_tracks``, and ``held_tracks_taken``
once their graph came).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rclpy.node import Node
from rclpy.qos import QoSProfile, ReliabilityPolicy
from std_msgs.msg import String

from msgs_json import DecodeError, FoldStatus, NodeTracks, RobotAction, TopoGraph, decode, encode
from topofold.ros.common import declare_config, run_node
from topofold_dynamics.pipeline import DynamicsPipeline, EarlyTracks, InputError, ModelError


@dataclass(frozen=True)
class DynamicsNodeConfig:
    # forward.pt (and feedback.pt, else the committed one); empty: the committed weights
    weights_dir: str = ""
    use_feedback: bool = True
    observed_topic: str = "/topofold/graph/observed"


class DynamicsNode(Node):
    """Thin ROS shell over :class:`~topofold_dynamics.pipeline.DynamicsPipeline`."""

    def __init__(self) -> None:
        super().__init__("dynamics")
        self.cfg = cfg = declare_config(self, DynamicsNodeConfig)
        from topofold_dynamics.train import load_models

        self.core = DynamicsPipeline(*load_models(cfg.weights_dir, cfg.use_feedback))
        self._counts = {"frames": 0, "dropped_inputs": 0, "dropped_outputs": 0,
                         "held_tracks": 0, "held_tracks_taken": 0}
        self._early = EarlyTracks()
        self._last_reason = ""
        self._last_frame_ns: int | None = None
        self.frame_ms: list[float] = []
        reliable = QoSProfile(depth=5, reliability=ReliabilityPolicy.RELIABLE)
        self._graph_pub = self.create_publisher(String, "/topofold/graph", reliable)
        self._pred_pub = self.create_publisher(String, "/topofold/graph/predicted", reliable)
        self._jac_pub = self.create_publisher(String, "/topofold/jacobian", reliable)
        self._diag_pub = self.create_publisher(DiagnosticArray, "/diagnostics", 10)
        # The action and status first: when a frame and the action of the tick before it are
        # both waiting, the executor takes them in this order (lockstep: frame t goes with
        # the controller's action of tick t-1, as in topofold.system).
        self.create_subscription(String, "/topofold/action", self._on_action, reliable)
        self.create_subscription(String, "/topofold/fold_status", self._on_status, reliable)
        self.create_subscription(String, cfg.observed_topic, self._on_observed, reliable)
        self.create_subscription(String, "/topofold/tracks", self._on_tracks, reliable)
        self.create_timer(1.0, self._publish_diagnostics)

    def _decode(self, msg: String, kind: type):
        try:
            value = decode(msg.data)
        except DecodeError as err:
            return self._drop(f"a {kind.__name__} that does not decode: {err}")
        if not isinstance(value, kind):
            return self._drop(f"a {type(value).__name__} where a {kind.__name__} belongs")
        return value

    def _drop(self, reason: str, counter: str = "dropped_inputs", count: int = 1) -> None:
        self._counts[counter] += count
        self._last_reason = reason
        self.get_logger().warning(f"dropped {reason}", throttle_duration_sec=1.0)
        return None

    def _on_observed(self, msg: String) -> None:
        graph = self._decode(msg, TopoGraph)
        if graph is None:
            return
        try:
            if self.core.same_topology(graph):
                if self._seen(graph.stamp_ns):
                    # Free-running (no lockstep): a re-extraction of an image older than the
                    # last frame, which the tracker re-seeded on. Without its seq, every track
                    # of it was dropped and no corrected graph came again (the cell's dry run
                    # on still footage: the controller's watchdog held for minutes).
                    if graph.seq != self.core.graph_seq:
                        self.core.adopt_seq(graph)
                    self._replay_early(graph)
                    return
                self.core.on_graph_frame(graph)
            else:
                self.core.on_observed(graph)
        except InputError as err:
            self._drop(str(err))
            return
        self._frame(None, graph.stamp_ns)
        self._replay_early(graph)

    def _on_tracks(self, msg: String) -> None:
        tracks = self._decode(msg, NodeTracks)
        if tracks is None:
            return
        if self._early.early(tracks, self.core.graph_seq):
            # The tracker re-seeded on a graph that has not reached this node yet.
            self._counts["held_tracks"] += 1
            gone = self._early.hold(tracks)
            if gone is not None:
                self._drop(f"tracks of graph seq {gone.graph_seq}: held for "
                           f"{self._early.max_frames} frames and their observed graph never "
                           f"came (is the extractor's /topofold/graph/observed reaching this "
                           f"node?)")
            return
        if not self._seen(tracks.stamp_ns):
            self._frame(tracks, tracks.stamp_ns)

    def _replay_early(self, graph: TopoGraph) -> None:
        """The held tracks of ``graph``, now that it is in, as frames in their order."""
        ready, gone = self._early.release(graph.seq, graph.stamp_ns)
        if gone:
            self._drop(f"{gone} held tracks of graphs that never came or of frames before "
                       f"graph seq {graph.seq}", count=gone)
        for tracks in ready:
            if not self._seen(tracks.stamp_ns):
                self._counts["held_tracks_taken"] += 1
                self._frame(tracks, tracks.stamp_ns)

    def _seen(self, stamp_ns: int) -> bool:
        """A frame this node has had, or an older one (a waiting frame's graph said again
        after the next frame's tracks)."""
        return self._last_frame_ns is not None and stamp_ns <= self._last_frame_ns

    def _on_action(self, msg: String) -> None:
        action = self._decode(msg, RobotAction)
        if action is not None:
            try:
                self.core.on_action(action)
            except InputError as err:
                self._drop(str(err))

    def _on_status(self, msg: String) -> None:
        status = self._decode(msg, FoldStatus)
        if status is not None:
            self.core.on_status(status)

    def _frame(self, tracks: NodeTracks | None, stamp_ns: int) -> None:
        try:
            result = self.core.frame(tracks, stamp_ns)
        except InputError as err:
            self._drop(str(err))
            return
        except ModelError as err:
            self._drop(str(err), "dropped_outputs")
            self.get_logger().error(str(err))
            return
        self._counts["frames"] += 1
        self._last_frame_ns = stamp_ns
        self.frame_ms.append(sum(v for k, v in result.timings_ms.items() if k != "messages"))
        if result.jacobian is not None:  # before the graph the controller's tick waits for
            self._jac_pub.publish(String(data=encode(result.jacobian)))
        self._graph_pub.publish(String(data=encode(result.corrected)))
        self._pred_pub.publish(String(data=encode(result.predicted)))

    def _publish_diagnostics(self) -> None:
        ms = self.frame_ms[-300:]
        self.frame_ms = ms
        status = DiagnosticStatus(name="dynamics", hardware_id="topofold",
                                  level=DiagnosticStatus.OK if not self._last_reason
                                  else DiagnosticStatus.WARN,
                                  message=self._last_reason or "ok")
        status.values = [KeyValue(key=k, value=str(v)) for k, v in self._counts.items()]
        status.values.append(KeyValue(key="frame_ms_p99",
                                      value=f"{np.percentile(ms, 99):.3f}" if ms else "n/a"))
        msg = DiagnosticArray(status=[status])
        msg.header.stamp = self.get_clock().now().to_msg()
        self._diag_pub.publish(msg)


def main(args: list[str] | None = None) -> None:
    run_node(DynamicsNode, args)


if __name__ == "__main__":
    main()
