"""sim node: the PyBullet bench as a ROS 2 node (DESIGN.md sections 3 and 4).

Publishes ``/clock``, ``/camera/color/image_raw`` (rgb8, reliable), ``/camera/color/camera_info``,
``/camera/depth/image_raw`` (32FC1, m), ``/joint_states``, ``/sim/garment_truth`` (GarmentTruth
JSON) and ``/diagnostics``; takes ``/velocity_controller/commands`` (7 joint velocities, rad/s),
``/gripper/command`` (true = close) and ``/sim/reset`` (JSON ``{"seed": N}``, optionally with
``"garment": {JacketParams fields}`` to fix the jacket's shape instead of sampling it).

Lockstep (default): after publishing the frame of tick k the sim waits for the next velocity
command, then advances one control period, so the same seed gives the same run on a busy or an
idle machine; if none arrives within ``lockstep_timeout_s`` (wall) it advances holding the arm
still and counts it; while it waits it publishes the current frame again every ``republish_s``
(wall; same stamp), so that a node that came up after the frame went out still gets it
(consumers skip a frame whose stamp they already have). Free-running: one control period per
1/control_hz of wall time.
Malformed commands (wrong length, NaN/inf) are logged, counted and never reach the physics.
A cloth that blew up (the session's 10 Hz sanity check) is frozen where it was; the node logs
it once and its ``/diagnostics`` status turns ERROR with ``cloth_exploded_at_s``.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, fields, replace

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rclpy.node import Node
from rclpy.qos import QoSProfile, ReliabilityPolicy
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import CameraInfo, Image, JointState
from std_msgs.msg import Bool, Float64MultiArray, String

from msgs_json import encode
from topofold.ros.common import declare_config, run_node
from topofold_sim import panda
from topofold_sim.errors import SimError
from topofold_sim.garment import JacketParams, garment_params
from topofold_sim.scenarios import FlingConfig
from topofold_sim.scene import SimConfig
from topofold_sim.session import EXPLODED_KEY, Observation, SessionConfig, SimSession

CAMERA_FRAME = "camera_color_optical"


@dataclass(frozen=True)
class SimNodeConfig:
    """ROS parameters of the sim node (defaults live here)."""

    seed: int = 0
    lockstep: bool = True
    lockstep_timeout_s: float = 2.0
    republish_s: float = 1.0  # lockstep: the waiting frame again this often (0 = never)
    # lockstep: also wait for the tick's gripper command (a controller that sends one every
    # tick, as ours does), so the step never uses the previous tick's gripper
    lockstep_gripper: bool = False
    publish_depth: bool = True
    arrange: bool = True  # false: a plain drop (no sleeves moved, no drags), for quick tests
    max_ticks: int = 0  # stop after this many control periods (0 = never)
    # the jacket's shape for the first reset, as JSON of JacketParams fields (e.g.
    # '{"body_width_m": 0.3}'); empty: sampled from the seed
    garment: str = ""
    # the render cues in the jacket's look (FlingConfig.render_cues): for perception weights
    # trained on them (topofold_perception/weights_cues)
    render_cues: bool = False
    # where the arm stands on the table: a robot_base YAML (topofold calibrate robot); empty:
    # the bench's default (topofold_sim.panda.BasePose)
    robot_base: str = ""

    def __post_init__(self) -> None:
        if self.lockstep_timeout_s <= 0:
            raise SimError("lockstep_timeout_s must be > 0")


class SimNode(Node):
    """Thin ROS shell over :class:`~topofold_sim.session.SimSession`."""

    def __init__(self) -> None:
        super().__init__("sim")
        self.config = declare_config(self, SimNodeConfig)
        fling = FlingConfig(render_cues=self.config.render_cues)
        if not self.config.arrange:
            fling = replace(fling, max_drags=0, sleeve_across_probability=0.0)
        base = panda.base_pose_setting(self.config.robot_base)
        self.session = SimSession(SessionConfig(sim=SimConfig(robot_base=base), fling=fling))
        if self.config.robot_base:
            self.get_logger().info(f"the arm stands at {base.describe()} "
                                   f"({self.config.robot_base})")
        self._qd = np.zeros(panda.NUM_JOINTS)
        self._close = False
        self._command_fresh = False
        self._gripper_fresh = False
        self._counts = {"ticks": 0, "rejected_commands": 0, "velocity_clamps": 0,
                        "position_clamps": 0, "lockstep_timeouts": 0}
        self._last_reason = ""
        self._waiting_since = time.monotonic()
        self._republished = 0
        self._last_obs: Observation | None = None

        reliable = QoSProfile(depth=2, reliability=ReliabilityPolicy.RELIABLE)
        self._clock_pub = self.create_publisher(Clock, "/clock", 10)
        self._image_pub = self.create_publisher(Image, "/camera/color/image_raw", reliable)
        self._info_pub = self.create_publisher(CameraInfo, "/camera/color/camera_info", reliable)
        self._depth_pub = self.create_publisher(Image, "/camera/depth/image_raw", reliable)
        self._joint_pub = self.create_publisher(JointState, "/joint_states", 10)
        self._truth_pub = self.create_publisher(String, "/sim/garment_truth", reliable)
        self._diag_pub = self.create_publisher(DiagnosticArray, "/diagnostics", 10)
        # The gripper first: when both wait, the executor takes them in this order, and a
        # velocity command steps the sim (lockstep) with the gripper of the same tick.
        self.create_subscription(Bool, "/gripper/command", self._on_gripper, 10)
        self.create_subscription(Float64MultiArray, "/velocity_controller/commands",
                                 self._on_command, 10)
        self.create_subscription(String, "/sim/reset", self._on_reset, 10)

        self._reset(self.config.seed, garment_params(self.config.garment))
        period = 1.0 / self.session.cfg.sim.control_hz
        # Lockstep: a command steps the sim at once (_on_command); this poll handles the
        # timeout and the republishing of a waiting frame.
        self._timer = self.create_timer(0.01 if self.config.lockstep else period, self._tick)
        self._diag_timer = self.create_timer(1.0, self._publish_diagnostics)

    # --- inputs -----------------------------------------------------------------------------

    def _on_command(self, msg: Float64MultiArray) -> None:
        qd = np.asarray(msg.data, dtype=float)
        if qd.shape != (panda.NUM_JOINTS,) or not np.all(np.isfinite(qd)):
            self._counts["rejected_commands"] += 1
            what = (f"{qd.size} values" if qd.size != panda.NUM_JOINTS
                    else "non-finite values")
            self._last_reason = (f"rejected a velocity command with {what} (need "
                                 f"{panda.NUM_JOINTS} finite joint velocities in rad/s)")
            self.get_logger().warning(self._last_reason, throttle_duration_sec=1.0)
            return
        self._qd = qd
        self._command_fresh = True
        if self.config.lockstep:
            self._tick()

    def _on_gripper(self, msg: Bool) -> None:
        self._close = bool(msg.data)
        self._gripper_fresh = True
        if self.config.lockstep and self._command_fresh:
            self._tick()

    def _on_reset(self, msg: String) -> None:
        try:
            request = json.loads(msg.data)
            seed = int(request["seed"])
            garment = request.get("garment")
            params = None if garment is None else JacketParams(**garment)
        except (ValueError, KeyError, TypeError, SimError) as err:
            self.get_logger().warning(
                f"bad /sim/reset {msg.data!r}: {err}; want "
                '{"seed": N} or {"seed": N, "garment": {"body_width_m": 0.3, ...}} with '
                f"fields of JacketParams: {', '.join(f.name for f in fields(JacketParams))}")
            return
        self._reset(seed, params)

    def _reset(self, seed: int, params: JacketParams | None = None) -> None:
        t0 = time.monotonic()
        scenario = self.session.reset(seed, params)
        self._qd = np.zeros(panda.NUM_JOINTS)
        self._close = False
        self.get_logger().info(f"reset to seed {seed} (attempt {scenario.attempt}) in "
                               f"{time.monotonic() - t0:.1f} s")
        self._publish(self.session.observe())
        # The lockstep wait starts when the frame is out, not before a (slow) reset.
        self._waiting_since = time.monotonic()
        self._republished = 0
        self._command_fresh = self._gripper_fresh = False

    # --- stepping ---------------------------------------------------------------------------

    def _tick(self) -> None:
        if self.config.max_ticks and self._counts["ticks"] >= self.config.max_ticks:
            return
        ready = self._command_fresh and (self._gripper_fresh or
                                         not self.config.lockstep_gripper)
        if self.config.lockstep and not ready:
            waited = time.monotonic() - self._waiting_since
            if waited < self.config.lockstep_timeout_s:
                every = self.config.republish_s
                if every > 0 and waited >= every * (self._republished + 1):
                    self._republished += 1
                    self._publish(self._last_obs)
                return
            self._counts["lockstep_timeouts"] += 1
            self._qd = np.zeros(panda.NUM_JOINTS)
        self._command_fresh = self._gripper_fresh = False
        was_sane = self.session.exploded_at_s is None
        report = self.session.step(self._qd, self._close)
        if was_sane and self.session.exploded_at_s is not None:
            self._last_reason = (
                f"the simulated cloth exploded at sim {self.session.exploded_at_s:.1f} s (a "
                "failure of the cloth solver, not of the fold): the cloth is frozen where it "
                "was; this run's result is void, run another seed or report it with the bag")
            self.get_logger().error(self._last_reason)
            self._publish_diagnostics()
        self._counts["ticks"] += 1
        self._counts["velocity_clamps"] += len(report.velocity_clamped)
        self._counts["position_clamps"] += len(report.position_clamped)
        self._publish(self.session.observe())
        self._waiting_since = time.monotonic()
        self._republished = 0

    # --- outputs ----------------------------------------------------------------------------

    def _publish(self, obs: Observation) -> None:
        self._last_obs = obs
        stamp = _stamp(obs.stamp_ns)
        self._clock_pub.publish(Clock(clock=stamp))
        cam = self.session.cfg.sim.camera
        image = Image(height=cam.height_px, width=cam.width_px, encoding="rgb8", is_bigendian=0,
                      step=3 * cam.width_px, data=obs.frame.rgb.tobytes())
        image.header.stamp, image.header.frame_id = stamp, CAMERA_FRAME
        self._image_pub.publish(image)
        info = CameraInfo(height=cam.height_px, width=cam.width_px,
                          distortion_model="plumb_bob", d=[0.0] * 5,
                          k=cam.K.ravel().tolist(), r=np.eye(3).ravel().tolist(),
                          p=np.hstack([cam.K, np.zeros((3, 1))]).ravel().tolist())
        info.header.stamp, info.header.frame_id = stamp, CAMERA_FRAME
        self._info_pub.publish(info)
        if self.config.publish_depth:
            depth = Image(height=cam.height_px, width=cam.width_px, encoding="32FC1",
                          is_bigendian=0, step=4 * cam.width_px,
                          data=obs.frame.depth_m.astype(np.float32).tobytes())
            depth.header.stamp, depth.header.frame_id = stamp, CAMERA_FRAME
            self._depth_pub.publish(depth)
        finger = 0.0 if obs.gripper_closed else panda.FINGER_OPEN_M
        joints = JointState(name=[*panda.JOINT_NAMES, *panda.FINGER_JOINT_NAMES],
                            position=[*obs.q_rad.tolist(), finger, finger],
                            velocity=[*obs.qd_rad_s.tolist(), 0.0, 0.0])
        joints.header.stamp = stamp
        self._joint_pub.publish(joints)
        self._truth_pub.publish(String(data=encode(obs.truth)))

    def _publish_diagnostics(self) -> None:
        exploded = self.session.exploded_at_s
        level = (DiagnosticStatus.ERROR if exploded is not None else
                 DiagnosticStatus.WARN if self._last_reason else DiagnosticStatus.OK)
        status = DiagnosticStatus(name="sim", hardware_id="pybullet", level=level,
                                  message=self._last_reason or "ok")
        status.values = [KeyValue(key=k, value=str(v)) for k, v in self._counts.items()]
        status.values.append(KeyValue(key="sim_time_s", value=f"{self.session.sim_time_s:.3f}"))
        if exploded is not None:
            status.values.append(KeyValue(key=EXPLODED_KEY, value=f"{exploded:.3f}"))
        msg = DiagnosticArray(status=[status])
        msg.header.stamp = _stamp(int(self.session.sim_time_s * 1e9))
        self._diag_pub.publish(msg)

    def destroy_node(self) -> None:
        self.session.close()
        super().destroy_node()


def _stamp(ns: int):  # -> builtin_interfaces/Time
    from builtin_interfaces.msg import Time

    return Time(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)


def main(args: list[str] | None = None) -> None:
    run_node(SimNode, args)


if __name__ == "__main__":
    main()
