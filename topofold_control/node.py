"""controller node: the fold controller as a ROS 2 node (DESIGN.md sections 3 and 4).

Subscribes ``/joint_states``, the graph (``graph_topic``: ``/topofold/graph`` from the dynamics
node, or ``/sim/garment_truth`` to fold from the sim's ground truth) and ``/topofold/jacobian``;
publishes ``command_topic`` (``/velocity_controller/commands``; the cell's, through the command
guard: ``/topofold/velocity_commands``), ``/gripper/command``, ``/topofold/action``,
``/topofold/fold_status``, ``/topofold/markers`` and ``/diagnostics``.

Timing: one control tick per 1/rate_hz of ROS time (``/clock`` under ``use_sim_time``). A tick
that is due waits, at most ``input_wait_s`` of wall time, for the graph of the current instant
(stamped at the clock's time), so that in the sim's lockstep mode every tick uses the frame it
answers (30 Hz feedback) whatever the machine's load. Malformed or inconsistent graphs and
Jacobians are dropped with a logged reason and counted in the diagnostics.

With ``jacobian_wait`` (the sim_fold profiles), a tick whose last action held a node also waits
(as boundedly) for the Jacobian of the current instant: the dynamics node publishes one for
every frame in which the action it has holds a node, so every tick of the fold uses its own
frame's J_f. The action and status are published before the command, so they reach the
dynamics node before the frame that command produces. ``open_loop`` is the controller's
open-loop baseline (``ControllerConfig.open_loop``). With ``exit_when_done`` the node exits
``done_hold_s`` (sim time) after the fold is done, or gives up at ``max_sim_s`` (the
launcher's ``exit_shuts_down`` ends the run there).

The operator's services (std_srvs/Trigger; ``topofold control pause|resume|stop``):
``/controller/pause`` brakes and holds (the gripper keeps what it holds, the stage clock stops),
``/controller/resume`` goes on where the fold was, ``/controller/stop`` ends the run (brakes and
stays; done, not a success; with ``exit_when_done`` the node then exits). Each answers with
where the fold was.
"""

from __future__ import annotations

import collections
import time
from dataclasses import dataclass

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import Point
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from rclpy.qos import QoSProfile, ReliabilityPolicy
from rclpy.task import Future
from sensor_msgs.msg import JointState
from std_msgs.msg import Bool, ColorRGBA, Float64MultiArray, String
from std_srvs.srv import Trigger
from visualization_msgs.msg import Marker, MarkerArray

from msgs_json import DecodeError, DeformationJacobian, TopoGraph, decode, encode
from topofold.ros.common import BoundedWait, declare_config, run_node
from topofold_control.arm import Workspace
from topofold_control.controller import (
    ControllerConfig,
    ControllerInput,
    ControllerOutput,
    FoldController,
)
from topofold_control.planner import PlannerConfig
from topofold_sim import panda

FINGER_NAMES = panda.FINGER_JOINT_NAMES
OPERATOR_VERBS = ("pause", "resume", "stop")  # the node's Trigger services, ~/VERB
NO_GRAPH_WAIT_S = 0.5  # the most a tick waits while no graph has ever arrived


@dataclass(frozen=True)
class ControllerNodeConfig:
    graph_topic: str = "/topofold/graph"
    # the joint velocities' topic: the arm's JointGroupVelocityController, or the command
    # guard in front of it (topofold_control.nodes.command_guard; the cell profile)
    command_topic: str = "/velocity_controller/commands"
    rate_hz: float = 30.0
    max_input_age_s: float = 0.2
    input_wait_s: float = 0.5
    max_folds: int = 4
    jacobian_wait: bool = False
    open_loop: bool = False
    exit_when_done: bool = False
    done_hold_s: float = 0.5
    # with exit_when_done: give up (exit, not done) at this much sim time (0 = never), e.g. a
    # perception that never extracts a graph
    max_sim_s: float = 0.0
    # the first tick waits this long (wall) for a first graph: the nodes of the graph come up
    # in their own time, and in lockstep the sim waits for this node's first command
    start_wait_s: float = 0.0
    # A free-running servo (a real robot; no lockstep): tick on a timer of the node's clock at
    # rate_hz with the latest inputs, never waiting for the frame of the instant; the watchdog
    # (max_input_age_s) brakes on stale ones. False: a tick is due at each 1/rate_hz of ROS
    # time and waits (input_wait_s) for its own frame, which in the sim's lockstep makes every
    # tick answer its frame.
    tick_timer: bool = False
    # The first tick waits (at most subscriber_wait_s, wall) until the node of this name has
    # subscribed to every topic this node publishes but /diagnostics, and to its graph and
    # Jacobian inputs: a run's bag recorder
    # (``topofold fold`` sets it), so that the bag holds the fold from its first tick. In
    # lockstep the sim waits for that first command, so the whole run waits with it.
    wait_for_subscriber: str = ""
    subscriber_wait_s: float = 30.0
    # where the arm stands on the table: a robot_base YAML (topofold calibrate robot); empty:
    # the bench's default (topofold_sim.panda.BasePose)
    robot_base: str = ""
    # a close that reports nothing held after this long (wall or sim time) is retried lower:
    # 0 takes the core's empty_close_ticks (0.2 s at 30 Hz, the sim's instant pinch); a hand
    # closing at the Franka Hand's 0.1 m/s takes about 0.4 s from open (the cell gives it 1 s)
    empty_close_s: float = 0.0
    # the box the grasp point stays in (table frame, m; the IK cuts any velocity that leaves
    # it): a cell's table and what stands on it (default: the bench's table)
    workspace_lo: tuple[float, float, float] = Workspace().lo
    workspace_hi: tuple[float, float, float] = Workspace().hi
    # where the arm waits between folds, out of the camera's view (7 rad; default the
    # bench's, topofold_sim.panda.HOME_Q_RAD)
    home_q: tuple[float, ...] = panda.HOME_Q_RAD


class ControllerNode(Node):
    """Thin ROS shell over :class:`~topofold_control.controller.FoldController`."""

    def __init__(self) -> None:
        super().__init__("controller")
        self.cfg = cfg = declare_config(self, ControllerNodeConfig)
        self.core = FoldController(ControllerConfig(
            rate_hz=float(cfg.rate_hz), max_input_age_s=float(cfg.max_input_age_s),
            open_loop=bool(cfg.open_loop), planner=PlannerConfig(max_folds=int(cfg.max_folds)),
            robot_base=panda.base_pose_setting(str(cfg.robot_base)),
            workspace=Workspace(tuple(cfg.workspace_lo), tuple(cfg.workspace_hi)),
            home_q=tuple(float(v) for v in cfg.home_q),
            plan_in_background=bool(cfg.tick_timer),
            **({"empty_close_ticks": max(1, round(float(cfg.empty_close_s) * float(cfg.rate_hz)))}
               if cfg.empty_close_s > 0 else {})))
        if cfg.robot_base:
            self.get_logger().info(f"the arm's base at {self.core.cfg.robot_base.describe()} "
                                   f"({cfg.robot_base})")
        if tuple(self.core.cfg.home_q) != tuple(panda.HOME_Q_RAD):
            self.get_logger().info("home at q = [" + ", ".join(
                f"{v:.3f}" for v in self.core.cfg.home_q) + "] rad")
        if self.core.cfg.workspace != Workspace():
            self.get_logger().info(f"the grasp point's workspace "
                                   f"{self.core.cfg.workspace.describe()}")
        self.finished = Future()
        self._done_at_s: float | None = None
        self._holding_node = False  # the last action held a node: a Jacobian is due
        self._q: np.ndarray | None = None
        self._q_at_ns = 0  # when the last joint state arrived (this node's clock)
        self._qd = np.zeros(panda.NUM_JOINTS)
        self._gripper_closed = False
        self._graph: TopoGraph | None = None
        self._jacobian: DeformationJacobian | None = None
        self._next_tick_s: float | None = None
        self._due_since: float | None = None
        self._counts = {"ticks": 0, "dropped_graphs": 0, "dropped_jacobians": 0,
                        "input_waits_timed_out": 0}
        self._last_reason = ""
        self._subscriber_wait = BoundedWait(float(cfg.subscriber_wait_s))
        self.tick_ms: list[float] = []
        self.command_ms = collections.deque(maxlen=300)  # tick's start -> its command sent

        reliable = QoSProfile(depth=2, reliability=ReliabilityPolicy.RELIABLE)
        self._cmd_pub = self.create_publisher(Float64MultiArray, str(cfg.command_topic), 10)
        self._grip_pub = self.create_publisher(Bool, "/gripper/command", 10)
        self._action_pub = self.create_publisher(String, "/topofold/action", reliable)
        self._status_pub = self.create_publisher(String, "/topofold/fold_status", reliable)
        self._marker_pub = self.create_publisher(MarkerArray, "/topofold/markers", 2)
        self._diag_pub = self.create_publisher(DiagnosticArray, "/diagnostics", 10)
        self.create_subscription(JointState, "/joint_states", self._on_joints, 10)
        self.create_subscription(String, cfg.graph_topic, self._on_graph, reliable)
        self.create_subscription(String, "/topofold/jacobian", self._on_jacobian, reliable)
        for verb in OPERATOR_VERBS:
            self.create_service(Trigger, f"~/{verb}",
                                lambda req, res, verb=verb: self._on_operator(verb, res))
        # A steady (wall) poll: a timer on ROS time would wait for a /clock that, in lockstep,
        # only advances after this node's command. The ticks themselves follow ROS time.
        # A tick is tried whenever an input arrives, and by this poll for the bounded waits.
        if cfg.tick_timer:
            self._poll = self.create_timer(1.0 / float(cfg.rate_hz), self._timer_tick)
        else:
            self._poll = self.create_timer(0.01, self._maybe_tick,
                                           clock=Clock(clock_type=ClockType.STEADY_TIME))
        self.create_timer(1.0, self._publish_diagnostics)

    # --- inputs ---------------------------------------------------------------------------
    def _on_joints(self, msg: JointState) -> None:
        pos = dict(zip(msg.name, msg.position, strict=False))
        vel = dict(zip(msg.name, msg.velocity, strict=False))
        try:
            self._q = np.array([pos[n] for n in panda.JOINT_NAMES], dtype=float)
            qd = np.array([vel.get(n, 0.0) for n in panda.JOINT_NAMES], dtype=float)
        except KeyError as err:
            self._drop("joint_states", f"joint state without {err}")
            return
        # The reference of the next command's acceleration limits. Free-running (a real
        # arm), it is the last command: a driver's limits act on the command signal, and its
        # measured velocity lags that by its own period and the network, so a reference
        # taken from it let one command differ from the one before by up to twice the
        # Panda's acceleration step (the command guard's clips in session 39's dry run). In
        # the sim's lockstep each joint state answers the command before it: the measured
        # velocity, as the in-process run takes it.
        if not self.cfg.tick_timer:
            self._qd = qd
        self._q_at_ns = self.get_clock().now().nanoseconds
        fingers = [pos[n] for n in FINGER_NAMES if n in pos]
        if fingers:
            self._gripper_closed = float(np.mean(fingers)) < panda.FINGER_OPEN_M / 2

    def _on_graph(self, msg: String) -> None:
        graph = self._decode(msg, "graph", TopoGraph,
                             lambda g: all(np.all(np.isfinite(n.p)) for n in g.nodes))
        if graph is not None:
            self._graph = graph
            self._maybe_tick()

    def _on_jacobian(self, msg: String) -> None:
        jac = self._decode(msg, "jacobian", DeformationJacobian,
                           lambda j: bool(np.all(np.isfinite(j.jacobian))))
        if jac is not None:
            self._jacobian = jac
            self._maybe_tick()

    def _decode(self, msg: String, what: str, kind: type, finite):
        """The payload as ``kind`` if it decodes, is one and is finite; else dropped and
        counted in ``dropped_<what>s`` with the reason logged."""
        try:
            value = decode(msg.data)
            reason = "" if isinstance(value, kind) else \
                f"a {type(value).__name__} where a {kind.__name__} belongs"
            if not reason and not finite(value):
                reason = "non-finite values"
        except DecodeError as err:
            reason = str(err)
        if reason:
            self._counts[f"dropped_{what}s"] += 1
            self._drop(what, reason)
            return None
        return value

    def _drop(self, what: str, reason: str) -> None:
        self._last_reason = f"dropped a {what}: {reason}"
        self.get_logger().warning(self._last_reason, throttle_duration_sec=1.0)

    def _on_operator(self, verb: str, response: Trigger.Response) -> Trigger.Response:
        reason = f"{self.get_fully_qualified_name()}/{verb} called"
        if verb == "pause":
            answer = self.core.pause(reason)
        elif verb == "resume":
            answer = self.core.resume()
        else:
            answer = self.core.stop(reason)
        done = answer.startswith(("paused at", "resumed at", "stopped at"))
        if verb == "resume":  # one severity per call site (rclpy's logger insists)
            self.get_logger().info(f"operator: {answer}")
        else:
            self.get_logger().warning(f"operator: {answer}")
        response.success, response.message = done, answer
        return response

    # --- ticking --------------------------------------------------------------------------
    def _timer_tick(self) -> None:
        if self._q is not None and self._subscriber_ready():
            self._tick(self.get_clock().now().nanoseconds)

    def _maybe_tick(self) -> None:
        if self._q is None or self.cfg.tick_timer or not self._subscriber_ready():
            return
        now_ns = self.get_clock().now().nanoseconds
        now = now_ns * 1e-9
        if self._next_tick_s is None:
            self._next_tick_s = now
        if now + 1e-9 < self._next_tick_s:
            return
        if self._due_since is None:
            self._due_since = time.monotonic()
        current = self._graph is not None and self._graph.stamp_ns >= now_ns - 1000
        if current and self.cfg.jacobian_wait and self._holding_node and \
                self._graph.source != "truth":
            current = self._jacobian is not None and self._jacobian.stamp_ns >= now_ns - 1000
        if self._graph is not None:
            wait = self.cfg.input_wait_s
        elif not self._counts["ticks"]:
            wait = max(self.cfg.input_wait_s, float(self.cfg.start_wait_s))
        else:  # no graph yet (perception has not extracted one): do not stall the sim on it
            wait = min(self.cfg.input_wait_s, NO_GRAPH_WAIT_S)
        if not current and time.monotonic() - self._due_since < wait:
            return
        if not current:
            self._counts["input_waits_timed_out"] += 1
        self._due_since = None
        period = 1.0 / float(self.cfg.rate_hz)
        self._next_tick_s = max(self._next_tick_s + period, now + 0.5 * period)
        self._tick(now_ns)

    def _awaited_topics(self) -> list[str]:
        """This node's published topics that ``wait_for_subscriber`` has not subscribed to
        (or whose publisher has not yet matched every subscription the graph shows), and its
        graph and Jacobian inputs that it has not subscribed to (their publisher, the dynamics
        node, may come up last: a recorder subscribes to a topic only once it sees it, and a
        bag lacked the first 11 graphs of a fold when the ticks began before that)."""
        name = str(self.cfg.wait_for_subscriber)
        missing = []
        for pub in (self._action_pub, self._status_pub, self._marker_pub, self._grip_pub,
                    self._cmd_pub):
            infos = self.get_subscriptions_info_by_topic(pub.topic_name)
            if not any(i.node_name == name for i in infos) or \
                    pub.get_subscription_count() < len(infos):
                missing.append(pub.topic_name)
        for topic in (self.cfg.graph_topic, "/topofold/jacobian"):
            if not any(i.node_name == name for i in self.get_subscriptions_info_by_topic(topic)):
                missing.append(topic)
        return missing

    def _subscriber_ready(self) -> bool:
        """False while the first tick waits for ``wait_for_subscriber`` (bounded)."""
        if not self.cfg.wait_for_subscriber or self._counts["ticks"]:
            return True
        return self._subscriber_wait.done(
            self._awaited_topics(), self.get_logger(),
            f"{self.cfg.wait_for_subscriber} has not subscribed to {{missing}} after {{limit}} "
            f"s: starting without it (is it running, on this ROS_DOMAIN_ID, and not excluding "
            f"those topics?)")

    def _tick(self, now_ns: int) -> None:
        now = now_ns * 1e-9
        t0 = time.perf_counter()
        out = self.core.tick(ControllerInput(now_s=now, q=self._q, qd=self._qd,
                                             gripper_closed=self._gripper_closed,
                                             graph=self._graph, jacobian=self._jacobian,
                                             q_age_s=max(0.0, (now_ns - self._q_at_ns) * 1e-9)))
        self.tick_ms.append((time.perf_counter() - t0) * 1e3)
        self._counts["ticks"] += 1
        self._qd = out.qd  # what was commanded is the reference for the next limits
        self._holding_node = bool(out.action.gripper) and out.action.grasped_node is not None \
            and self._graph is not None and \
            any(n.id == out.action.grasped_node for n in self._graph.nodes)
        self._publish(out, t0)
        if self.cfg.exit_when_done and self.cfg.max_sim_s and now >= self.cfg.max_sim_s \
                and not out.status.done and not self.finished.done():
            self.get_logger().warning(f"{now:.1f} s of sim time and not done "
                                      f"({out.status.message or out.status.stage}): giving up")
            self.finished.set_result(False)
        if self.cfg.exit_when_done and out.status.done:
            self._done_at_s = now if self._done_at_s is None else self._done_at_s
            if now - self._done_at_s >= float(self.cfg.done_hold_s) and \
                    not self.finished.done():
                self.get_logger().info(f"fold done ({out.status.message}): exiting")
                self.finished.set_result(True)

    def brake_to_rest(self, limit_s: float = 2.0) -> int:
        """Stopped by a signal (Ctrl-C, the launcher's shutdown): command the arm to rest
        within its acceleration limits, on wall time, then zeros (``DiffIK.brake_to_rest``).
        A velocity controller holds its last command, so a node that just exited would leave
        the arm moving. Returns the ticks it took; the gripper is left as it is."""
        if self._q is None:
            return 0
        dt = 1.0 / float(self.cfg.rate_hz)
        commands = self.core.ik.brake_to_rest(self._q, self._qd, dt, int(limit_s / dt))
        for k, qd in enumerate(commands):
            if k:
                time.sleep(dt)
            self._cmd_pub.publish(Float64MultiArray(data=[float(x) for x in qd]))
        ticks = len(commands) - 1
        self.get_logger().info(f"interrupted: the arm braked to rest in {ticks} ticks")
        return ticks

    # --- outputs --------------------------------------------------------------------------
    def _publish(self, out: ControllerOutput, t0: float) -> None:
        """The tick's outputs. In lockstep the action and status go first: the dynamics node
        needs them before the frame the command produces. Free-running, the command goes
        first: each publish wakes its subscribers, and on a loaded machine the kernel runs
        them before this node goes on (in the cell's dry run on 2 cores the action took
        3.5 ms and the gripper 2.5 ms per publish of wall time, for 3.7 ms of this node's
        CPU per tick), so a command published last left 11-13 ms (p50) after the tick began."""
        command = Float64MultiArray(data=[float(x) for x in out.qd])
        if self.cfg.tick_timer:
            self._cmd_pub.publish(command)
            self.command_ms.append((time.perf_counter() - t0) * 1e3)
            self._grip_pub.publish(Bool(data=bool(out.close_gripper)))
        self._action_pub.publish(String(data=encode(out.action)))
        self._status_pub.publish(String(data=encode(out.status)))
        self._marker_pub.publish(markers(out, self._graph, self.get_clock().now().to_msg()))
        if not self.cfg.tick_timer:
            self._grip_pub.publish(Bool(data=bool(out.close_gripper)))
            self._cmd_pub.publish(command)
            self.command_ms.append((time.perf_counter() - t0) * 1e3)

    def _publish_diagnostics(self) -> None:
        ms = self.tick_ms[-300:]
        status = DiagnosticStatus(name="controller", hardware_id="topofold",
                                  level=DiagnosticStatus.OK if not self._last_reason
                                  else DiagnosticStatus.WARN,
                                  message=self._last_reason or "ok")
        status.values = [KeyValue(key=k, value=str(v)) for k, v in self._counts.items()]
        operator = "stopped" if self.core.stopped else \
            "paused" if self.core.paused is not None else ""
        status.values += [KeyValue(key="stage", value=self.core.stage),
                          KeyValue(key="operator", value=operator),
                          KeyValue(key="mode", value=self.core.mode),
                          KeyValue(key="tick_ms_p99",
                                   value=f"{np.percentile(ms, 99):.3f}" if ms else "n/a"),
                          KeyValue(key="tick_ms_max", value=f"{max(ms):.3f}" if ms else "n/a"),
                          KeyValue(key="command_ms_p50",
                                   value=f"{np.percentile(self.command_ms, 50):.3f}"
                                   if self.command_ms else "n/a"),
                          KeyValue(key="command_ms_p99",
                                   value=f"{np.percentile(self.command_ms, 99):.3f}"
                                   if self.command_ms else "n/a"),
                          KeyValue(key="plan_ms_max", value=f"{max(self.core.plan_s) * 1e3:.1f}"
                                   if self.core.plan_s else "n/a")]
        msg = DiagnosticArray(status=[status])
        msg.header.stamp = self.get_clock().now().to_msg()
        self._diag_pub.publish(msg)


def _colour(r: float, g: float, b: float, a: float = 1.0) -> ColorRGBA:
    return ColorRGBA(r=r, g=g, b=b, a=a)


def markers(out: ControllerOutput, graph: TopoGraph | None, stamp) -> MarkerArray:
    """The graph grey, grasp node blue, feature nodes green, targets red, paths yellow."""
    arr = MarkerArray()

    def marker(mid: int, kind: int, colour: ColorRGBA, scale: float,
               points: list[tuple[float, float, float]]) -> None:
        m = Marker(id=mid, type=kind, action=Marker.ADD, ns="topofold")
        m.header.frame_id, m.header.stamp = "table", stamp
        m.scale.x = m.scale.y = m.scale.z = scale
        m.pose.orientation.w = 1.0
        m.color = colour
        m.points = [Point(x=float(p[0]), y=float(p[1]), z=float(p[2])) for p in points]
        arr.markers.append(m)

    if graph is not None:
        pos = {n.id: n.p for n in graph.nodes}
        marker(0, Marker.SPHERE_LIST, _colour(0.6, 0.6, 0.6), 0.012, list(pos.values()))
        marker(1, Marker.LINE_LIST, _colour(0.6, 0.6, 0.6), 0.003,
               [p for e in graph.edges for p in (pos[e.source], pos[e.target])])
        s = out.status
        if s.grasp_node is not None and s.grasp_node in pos:
            marker(2, Marker.SPHERE_LIST, _colour(0.1, 0.3, 1.0), 0.02, [pos[s.grasp_node]])
        feats = [pos[i] for i in s.feature_nodes if i in pos]
        marker(3, Marker.SPHERE_LIST, _colour(0.1, 0.8, 0.2), 0.016, feats)
        marker(4, Marker.SPHERE_LIST, _colour(0.9, 0.1, 0.1), 0.016, list(s.targets))
    if len(out.preview):
        marker(5, Marker.POINTS, _colour(0.95, 0.8, 0.1), 0.006, [tuple(p) for p in out.preview])
    return arr


def main(args: list[str] | None = None) -> None:
    run_node(ControllerNode, args, finished=lambda node: node.finished,
             on_interrupt=lambda node: node.brake_to_rest())


if __name__ == "__main__":
    main()
