"""The 30 Hz fold controller (pure): plan → approach → lift → place → leave, per tick.

Each :meth:`FoldController.tick` takes the joint state, the measured gripper state, the latest
graph and the latest deformation Jacobian (either may be missing or old), and returns one joint
velocity command that keeps every limit (:class:`~topofold_control.arm.DiffIK`), the gripper
command, the action a_t for the dynamics model, and the fold status.

Safety: during approach, lift and place a graph older than ``max_input_age_s`` (sim time), or a
Jacobian that was arriving and went stale, puts the controller in ``hold``: the arm brakes as hard
as its acceleration limits allow, the stage clock stops, and motion resumes when fresh data
returns. A joint state older than that (the arm's driver went quiet) holds in every stage. A
gripper found open while the plan holds cloth aborts the fold (the grasp was lost); the
controller leaves and plans again from the next graph.

The operator (``pause``, ``resume``, ``stop``; the controller node's services): paused, every tick
brakes as the watchdog's hold does, the gripper keeps what it holds and the stage clock stops,
so ``resume`` goes on where the fold was. ``stop`` ends the run: the arm brakes and stays, the
gripper keeps what it holds, and the status is done and not a success.

Open loop (``open_loop=True``, the baseline the paper argues against): the first graph the
controller plans from is the only one it ever sees. Every later tick gets that belief (restamped,
so the watchdog is satisfied), no Jacobian and no slip refinement; after each placed fold the
belief is updated as the plan expected (the nodes on the grasped side of the crease mirrored
over it, the feature nodes on their targets), and the next fold is planned from that belief.
"""

from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass, field, replace
from typing import get_args

import numpy as np

from msgs_json import DeformationJacobian, FoldStatus, RobotAction, TopoGraph
from msgs_json.types import ControlMode, FoldKind, FoldStage
from topofold.errors import TopofoldError
from topofold_control.arm import POSTURE_Q_RAD, DiffIK, IKConfig, PandaModel, Workspace
from topofold_control.law import LawConfig, jacobian_velocity
from topofold_control.planner import (
    LONG_SLEEVE_FIRST_HALF,
    FoldPlan,
    PlannerConfig,
    max_diameter,
    plan_next,
    sleeve_plans,
)
from topofold_control.trajectory import PLACE_PATHS, FoldTrajectory
from topofold_sim import panda

SLEEVE_KINDS = frozenset(k for k in get_args(FoldKind) if k.startswith("sleeve"))
TABLE_FABRIC_Z_M = 0.002  # the lowest grasp point: a single layer's middle on the table


@dataclass(frozen=True)
class ControllerConfig:
    rate_hz: float = 30.0
    max_input_age_s: float = 0.2  # MoveIt Servo's command timeout is 0.1 s
    transit_speed_m_s: float = 0.3
    fold_speed_m_s: float = 0.12  # of the farthest feature node along its path
    approach_height_m: float = 0.06
    # A body grasp on a node goes down from this lower point: a hem corner near the robot's
    # base lies at the arm's inner reach, where the elbow limit stopped it 6 cm up (seed 5).
    body_approach_height_m: float = 0.02
    grasp_depth_m: float = 0.004  # below the grasp node
    # Grasps between two nodes: this far inside the edge (the mesh is 2.5 cm); a grasp on a
    # node takes the node itself (a corner pinched there is carried exactly).
    grasp_inset_m: float = 0.015
    position_gain_per_s: float = 6.0
    lift_top_deg: float = 90.0  # the lift arc ends this far round the crease (90: L-shape)
    # "arc": the place stage carries the nodes on round their circles to the targets; "line":
    # the paper's straight lines (measured: the flap lands bunched and slides back, see
    # topofold_control.trajectory).
    place_path: str = "arc"
    # After the place path: drag the grasp this far on, low, away from the crease, then hold
    # still this long before opening (the scripted fold's 3 cm drag pulls the flap flat; 0, 0:
    # release at the targets, the paper's place).
    place_drag_m: float = 0.0
    # Flaps grasped between two nodes, released standing, fell back open (seed 0); a grasp on
    # a node releases at its target.
    body_place_drag_m: float = 0.03
    place_dwell_s: float = 0.0
    slip_threshold_m: float = 0.015
    # A slip (the refinement of the paper's s_f(τ), s_pf(τ)) is a feature node off its path by
    # more than slip_threshold_m on this many ticks in a row, counting only the nodes the camera
    # sees (an occluded node's position is the corrective model's memory, not a measurement)
    # and the grasped point. Counting every tick's reading of every node, perception noise of
    # 1-3 cm restarted the trajectory every few ticks (seed 10, full perception: 50 restarts
    # in one body fold's 4.5 s) and the law chased the noise: the fingers went down to the
    # table and ended 4 cm to the side, dragging the folded jacket open (area 0.32 -> 0.53).
    slip_confirm_ticks: int = 5
    lag_gain: float = 1.0  # of the grasp point's lag behind its path, removed per tick
    max_lag_m: float = 0.03  # the stage clock waits while the grasp lags more than this
    close_ticks: int = 3
    approach_timeout_s: float = 20.0
    # A close that holds nothing (the gripper reports no fabric after this many ticks: a graph
    # node read 1-2 cm above a single layer puts the fingertips over it) opens and goes down
    # regrasp_step_m lower, at most max_regrasps times, not below the table's fabric height;
    # then the fold is given up at once instead of at the approach timeout. "Holds nothing":
    # the sim reports the gripper closed only while it pins fabric; on a real Franka Hand this
    # is the grasp action's result (a width outside its epsilon: closed on air).
    empty_close_ticks: int = 6
    regrasp_step_m: float = 0.008
    max_regrasps: int = 2
    # The descent to the grasp point ends on contact: stalled this long, within this height of
    # the goal (see FoldController._touched).
    contact_stall_s: float = 0.5
    contact_depth_m: float = 0.02
    # a lift or place still going this long after its planned duration has stalled (a grasp
    # point that cannot follow its path, e.g. out of reach: seen stuck for minutes, seed 4):
    # the cloth is released where it is; the drag after the place path is bounded by it too
    stall_timeout_s: float = 10.0
    # Each sleeve is folded once (a long sleeve's first half does not count): a sleeve seen out
    # again after its fold is left. The trial allows 4 pick-and-places, two for the sleeves and
    # two for the body; a re-extraction after a sleeve fold often reads the folded sleeve as
    # still out (full perception, 7 of 12 failures at 457f47d), and a second sleeve fold then
    # costs the body fold that halves the area. 2 brings back the retry (seed 4, truth).
    max_sleeve_attempts: int = 1
    # A sleeve that lay on the body in the first graph is not folded later: folding the other
    # sleeve or the body does not take it out, but the perception of a folded jacket often
    # reads one out (full perception, seeds 4 and 8 at c97c8f0: a second sleeve fold that
    # grew the area, 0.705 -> 0.748 and 0.739 -> 0.747, and cost the fold the body needed).
    sleeves_from_first_graph: bool = True
    release_ticks: int = 3
    settle_s: float = 0.5  # after reaching home, before planning from a new graph
    home_tolerance_rad: float = 0.02
    joint_gain_per_s: float = 3.0
    open_loop: bool = False  # plan from the first graph only; no feedback (module docstring)
    planner: PlannerConfig = field(default_factory=PlannerConfig)
    law: LawConfig = field(default_factory=LawConfig)
    # where the arm stands on the table (a cell's own: topofold calibrate robot); the IK's
    # kinematics and the planner's reach follow it
    robot_base: panda.BasePose = field(default_factory=panda.BasePose)
    # the box the grasp point stays in (table frame): the IK cuts any velocity that leaves it
    workspace: Workspace = field(default_factory=Workspace)
    # where the arm waits between folds, out of the camera's view (7 joint angles, rad; a
    # cell's own where its camera or mount differs from the bench's)
    home_q: tuple[float, ...] = panda.HOME_Q_RAD
    # Plan the next fold in a worker thread while the ticks hold the arm at home (a
    # free-running servo: a body fold's crease search took 0.8-1.2 s of Python, and planned in
    # the tick it stopped the 30 Hz commands that long: session 39's dry run). False: in the
    # tick, so that in the sim's lockstep the plan is the same on every run and machine.
    plan_in_background: bool = False

    def __post_init__(self) -> None:
        if self.place_path not in PLACE_PATHS:
            raise ValueError(f"ControllerConfig.place_path = {self.place_path!r}: use one of "
                             f"{PLACE_PATHS}")
        home = np.asarray(self.home_q, dtype=float)
        margin = IKConfig().position_margin_rad
        if home.shape != (panda.NUM_JOINTS,) or not np.isfinite(home).all() or \
                np.any(home < panda.Q_MIN_RAD + margin) or \
                np.any(home > panda.Q_MAX_RAD - margin):
            limits = ", ".join(f"[{a:.3f}, {b:.3f}]"
                               for a, b in zip(panda.Q_MIN_RAD, panda.Q_MAX_RAD, strict=True))
            raise TopofoldError(
                f"home_q {tuple(self.home_q)}: give {panda.NUM_JOINTS} joint angles (rad), "
                f"each at least {margin} rad inside the Panda's limits {limits}")
        if not 0.0 < self.lift_top_deg <= 180.0:
            raise ValueError(f"ControllerConfig.lift_top_deg = {self.lift_top_deg}: the lift "
                             "arc must end in (0, 180] degrees round the crease")


@dataclass(frozen=True)
class ControllerInput:
    now_s: float
    q: np.ndarray
    qd: np.ndarray
    gripper_closed: bool
    graph: TopoGraph | None
    jacobian: DeformationJacobian | None = None
    # how old the joint state q is (s of the controller's clock since it arrived): a state older
    # than max_input_age_s brakes and holds in every stage (the arm's driver went quiet)
    q_age_s: float = 0.0


@dataclass(frozen=True)
class ControllerOutput:
    qd: np.ndarray
    close_gripper: bool
    action: RobotAction
    status: FoldStatus
    plan: FoldPlan | None
    preview: np.ndarray  # [M, 3] the feature nodes' remaining path (for markers)


GRASP_BETWEEN = -1  # trajectory row id of a grasp point between two nodes


def _positions(graph: TopoGraph, plan: FoldPlan) -> dict[int, np.ndarray]:
    """Node positions by id, plus the grasp point between two nodes when the plan has one."""
    pos = {n.id: np.asarray(n.p, dtype=float) for n in graph.nodes}
    if plan.grasp_between and all(i in pos for i in plan.grasp_between):
        a, b = plan.grasp_between
        pos[GRASP_BETWEEN] = (pos[a] + pos[b]) / 2
    return pos


def _age(stamp_ns: int, now_s: float) -> float:
    return now_s - stamp_ns * 1e-9


WATCHDOG_PREFIX = "watchdog: "
PAUSED_PREFIX = "paused by the operator"
STOPPED_PREFIX = "stopped by the operator"
PREVIEW_TAUS = np.linspace(0.0, 1.0, 9)  # the stage clock's samples of the previewed path


def place_drag_m(cfg: ControllerConfig, plan: FoldPlan) -> float:
    """How far the grasp drags on, low, past the place path: a grasp between two nodes (a
    hem) by ``body_place_drag_m``, a grasp on a node by ``place_drag_m``."""
    return cfg.body_place_drag_m if plan.grasp_between else cfg.place_drag_m


class FoldController:
    """See the module docstring."""

    def __init__(self, cfg: ControllerConfig | None = None, ik: DiffIK | None = None) -> None:
        self.cfg = cfg or ControllerConfig()
        self.ik = ik or DiffIK(PandaModel(self.cfg.robot_base),
                               IKConfig(workspace=self.cfg.workspace))
        self.dt = 1.0 / self.cfg.rate_hz
        self.base_xy = self.ik.model.base.translation[:2].copy()  # the planner's reach
        self.home = np.asarray(self.cfg.home_q, dtype=float)
        self.stage: FoldStage = "extract"
        self.plan: FoldPlan | None = None
        self.traj: FoldTrajectory | None = None
        self.folds_done = 0
        self.tau = 0.0
        self.done = False
        self.message = ""
        self._standing_message = ""  # the message a watchdog's replaced (see tick)
        self.mode: ControlMode = "hold"
        self._seq = 0
        self._ticks_in_stage = 0
        self._waypoints: list[np.ndarray] = []
        self._descent: tuple[float, int] | None = None  # lowest grasp z in the descent, tick
        self._regrasps = 0  # empty closes of this grasp so far
        self._closed = False
        self._home_since: float | None = None
        self._jacobian_seen = False
        self._first_area: float | None = None
        self.slips = 0
        self._traj_serial = 0  # which trajectory the preview was sampled from
        self._preview_key: tuple | None = None
        self._preview_points = np.zeros((len(PREVIEW_TAUS), 0, 3))
        self._slip_run = 0  # ticks in a row with a measured node off its path
        self.body_folded = False
        # Grasp points the approach timed out on or closed on nothing at: later body folds
        # grasp elsewhere (seed 5: a node perceived off the fabric, tried for all 4 folds).
        self.unreached_xy: list[np.ndarray] = []
        self.sleeve_attempts: dict[str, int] = {}  # by fold kind: a split sleeve changes cuff
        # The sleeves out in the first graph planned from (by fold kind); only these are ever
        # folded (see ControllerConfig.sleeves_from_first_graph). None until the first plan.
        self.sleeves_out: frozenset[str] | None = None
        self._posture = np.asarray(POSTURE_Q_RAD, dtype=float)
        self._to_posture = False
        self._rise_goal: np.ndarray | None = None
        self.last_fold_targets: tuple[tuple[int, ...], np.ndarray] | None = None
        self._rows: list[int] = []
        self._grasp_row = 0
        self._grasp_offset = np.zeros(3)
        # per released fold, each feature node's distance from its target (NaN: unseen)
        self.place_errors_m: list[np.ndarray] = []
        self.start_positions = np.zeros((0, 3))  # the plan's feature nodes when it started
        # plan_in_background: the graph planned from and the worker's [plan or error] when done
        self._planning: tuple[TopoGraph, threading.Thread, list] | None = None
        self.plan_s: list[float] = []  # how long each plan_next took (s of wall time)
        self._finish_goal: np.ndarray | None = None  # the drag's end, once the place path ends
        self._finish_ticks = 0
        self._drag_ticks = 0  # ticks since the place path ended (the drag is bounded too)
        self._then: FoldPlan | None = None  # the second part of a two-part fold, once due
        self.belief: TopoGraph | None = None  # open loop: the graph it plans and folds on
        self.paused: str | None = None  # the operator's reason while paused
        self.stopped = False

    # -- the operator ------------------------------------------------------------------------
    def where(self) -> str:
        """Where the run is, in words (for the operator's answers)."""
        fold = self.folds_done + (0 if self.plan is None else 1)
        kind = "" if self.plan is None else f" {self.plan.kind}"
        return f"stage {self.stage}, fold {fold}{kind}"

    def pause(self, reason: str = "") -> str:
        """Brake and hold from the next tick on, until :meth:`resume`; returns what it did."""
        if self.stopped:
            return f"stopped already ({self.where()}): nothing to pause"
        self.paused = reason or "no reason given"
        return f"paused at {self.where()}"

    def resume(self) -> str:
        if self.stopped:
            return f"stopped ({self.where()}): a stopped run does not resume; start a new one"
        if self.paused is None:
            return f"not paused ({self.where()})"
        self.paused = None
        return f"resumed at {self.where()}"

    def stop(self, reason: str = "") -> str:
        """End the run: brake and stay, the gripper as it is; done, not a success."""
        if self.stopped:
            return f"stopped already ({self.where()})"
        where = self.where()
        self.stopped, self.paused, self.done = True, None, True
        self.stage = "done"
        self.message = f"{STOPPED_PREFIX} at {where}: {reason or 'no reason given'}"
        return f"stopped at {where}"

    # ------------------------------------------------------------------------------------
    def tick(self, inp: ControllerInput) -> ControllerOutput:
        # A watchdog's message lasts while it holds: the tick after, the message it replaced
        # is back (and a tick still stale sets it again). Kept, it read "holding" through a
        # whole fold that had moved on after one stale tick (a dry run of the cell profile).
        if self.message.startswith((WATCHDOG_PREFIX, PAUSED_PREFIX)):
            self.message = self._standing_message
        else:
            self._standing_message = self.message
        q = np.asarray(inp.q, dtype=float)
        qd_prev = np.asarray(inp.qd, dtype=float)
        grasp_now = self.ik.model.grasp_position(q)
        v = np.zeros(3)
        joint_target: np.ndarray | None = None
        self.mode = "hold"
        if self.cfg.open_loop:
            inp = self._open_loop_input(inp)
        graph = inp.graph
        fresh_graph = graph is not None and _age(graph.stamp_ns, inp.now_s) <= \
            self.cfg.max_input_age_s
        if graph is not None and self._first_area is None:
            self._first_area = getattr(graph, "flat_area_m2", None)
        stage = self.stage
        if self.paused is not None or self.stopped:
            if self.paused is not None:
                self.message = f"{PAUSED_PREFIX}: {self.paused}"
        elif inp.q_age_s > self.cfg.max_input_age_s:
            self.message = (f"{WATCHDOG_PREFIX}joint states {inp.q_age_s:.2f} s old (over "
                            f"max_input_age_s): holding")
        elif stage in ("approach", "lift", "place") and not fresh_graph:
            self.message = f"{WATCHDOG_PREFIX}graph older than max_input_age_s (or none): holding"
        elif stage == "extract":
            joint_target = self._extract(inp, q)
        elif stage == "approach":
            if self._to_posture and np.abs(q - self._posture).max() > 0.05:
                joint_target = self._posture  # from home, Cartesian control alone would take
            else:                             # the elbow through a poor branch (seen: stuck)
                self._to_posture = False
                v = self._approach(inp, grasp_now)
        elif stage in ("lift", "place"):
            v = self._fold(inp, grasp_now)
        elif stage == "leave":
            v, joint_target = self._leave(inp, q, grasp_now)
        if joint_target is not None:
            err = joint_target - q
            qd = self.ik.joint_command(q, qd_prev, self.cfg.joint_gain_per_s * err, self.dt)
            self.mode = "fallback" if np.abs(err).max() > 1e-3 else "hold"
        elif self.mode == "hold":
            qd = self.ik.joint_command(q, qd_prev, np.zeros(7), self.dt)  # brake
        else:
            qd = self.ik.command(q, qd_prev, v, self.dt).qd
        if not self.ik.admissible(q, qd_prev, qd, self.dt):  # last line of defence
            qd = self.ik.joint_command(q, qd_prev, np.zeros(7), self.dt)
            self.message = "a command outside the limits was replaced by braking"
        if self.paused is None:  # paused, the stage clock stops
            self._ticks_in_stage += 1
        return self._output(inp, qd, grasp_now, graph)

    # -- stages --------------------------------------------------------------------------
    def _extract(self, inp: ControllerInput, q: np.ndarray) -> np.ndarray | None:
        """At home, out of view: wait for the cloth to settle and a fresh graph, then plan."""
        if np.abs(q - self.home).max() > self.cfg.home_tolerance_rad:
            return self.home
        if self._home_since is None:
            self._home_since = inp.now_s
        g = inp.graph
        if g is None or g.stamp_ns * 1e-9 < self._home_since + self.cfg.settle_s:
            return self.home
        if self.done:
            return self.home
        then, self._then = self._then, None
        if then is not None and set(then.feature_nodes) | {then.grasp_node} <= \
                {n.id for n in g.nodes}:
            self._start(then, g)  # node ids persist through the graph's update after a fold
            return None
        if self.cfg.open_loop and self.belief is None:
            self.belief = g  # the only graph open loop ever plans from
        if self.cfg.plan_in_background:
            if self._planning is None:
                box: list = []
                worker = threading.Thread(target=self._plan_into, args=(g, box),
                                          name="fold-planner", daemon=True)
                self._planning = (g, worker, box)
                worker.start()
            g, worker, box = self._planning
            if worker.is_alive():
                self.message = f"planning the next fold from graph seq {g.seq}"
                return self.home  # the arm holds there; the ticks go on
            self._planning = None
            result = box[0]
        else:
            result = self._plan_into(g, [])
        if isinstance(result, ValueError):
            self.message = f"no plan from this graph ({result}); waiting for the next one"
            return self.home
        plan = result
        if plan is None:
            self.done = True
            self.stage = "done"
            self.message = "done: the garment is small enough" if self.folds_done < \
                self.cfg.planner.max_folds else "done: out of folds"
            return self.home
        if plan.kind != "body" and plan.note != LONG_SLEEVE_FIRST_HALF:
            self.sleeve_attempts[plan.kind] = self.sleeve_attempts.get(plan.kind, 0) + 1
        self._start(plan, g)
        return None

    def _plan_into(self, g: TopoGraph, box: list) -> FoldPlan | ValueError | None:
        """plan_next from graph ``g``: the plan (None: nothing left to fold) or the
        ValueError that said why there is none, appended to ``box`` and returned."""
        t0 = time.perf_counter()
        try:
            given_up = frozenset(n for n, k in self.sleeve_attempts.items()
                                 if k >= self.cfg.max_sleeve_attempts)
            if self.cfg.sleeves_from_first_graph:
                if self.sleeves_out is None:
                    self.sleeves_out = frozenset(
                        p.kind for p in sleeve_plans(g, self.cfg.planner, self.base_xy))
                given_up |= SLEEVE_KINDS - self.sleeves_out
            result = plan_next(g, self.cfg.planner, self.base_xy, self.folds_done,
                               self.body_folded, given_up, tuple(self.unreached_xy))
        except ValueError as exc:
            result = exc
        self.plan_s.append(time.perf_counter() - t0)
        box.append(result)
        return result

    def _start(self, plan: FoldPlan, graph: TopoGraph) -> None:
        pos = _positions(graph, plan)
        feature = [pos[i] for i in plan.feature_nodes]
        rows = list(plan.feature_nodes)
        targets = list(plan.targets)
        grasp_id = GRASP_BETWEEN if plan.grasp_between else plan.grasp_node
        if grasp_id not in plan.feature_nodes:
            rows.append(grasp_id)
            feature.append(pos[grasp_id])
            targets.append(plan.crease.mirror(pos[grasp_id])[0]
                           * [1, 1, 0] + [0, 0, self.cfg.planner.place_height_m])
        self._rows = rows
        self._grasp_row = rows.index(grasp_id)
        self.plan = plan
        # where the graph the plan came from put the feature nodes (the belief, in open loop)
        self.start_positions = np.array(feature[:len(plan.feature_nodes)])
        held = np.array([i in plan.held_nodes for i in rows])
        self._traj_serial += 1
        self.traj = FoldTrajectory(plan.crease, np.array(feature), np.array(targets),
                                   theta_top=math.radians(self.cfg.lift_top_deg),
                                   place_path=self.cfg.place_path, held=held)
        g = pos[grasp_id].copy()
        height = self.cfg.approach_height_m
        if plan.kind == "body" and plan.grasp_between:  # a little inside the edge
            g[:2] -= self.cfg.grasp_inset_m * plan.crease.towards(g)[:2]
        elif plan.kind == "body":
            height = self.cfg.body_approach_height_m
        grasp_z = max(g[2] - self.cfg.grasp_depth_m, TABLE_FABRIC_Z_M)
        self._waypoints = [np.array([g[0], g[1], grasp_z + height]),
                           np.array([g[0], g[1], grasp_z])]
        self._grasp_offset = np.array([0.0, 0.0, grasp_z - g[2]])
        self._descent = None
        self._regrasps = 0
        self._enter("approach")
        self._to_posture = True
        self.message = f"fold {self.folds_done + 1}: {plan.kind}" + (
            "" if plan.reachable else " (some targets beyond the arm's reach)")
        self._home_since = None

    def _approach(self, inp: ControllerInput, grasp_now: np.ndarray) -> np.ndarray:
        self.mode = "fallback"
        if self._ticks_in_stage > self.cfg.approach_timeout_s * self.cfg.rate_hz:
            self.message = (f"could not reach the grasp node {self.plan.grasp_node} in "
                            f"{self.cfg.approach_timeout_s:.0f} s: fold abandoned")
            self.unreached_xy.append(self._waypoints[-1][:2].copy())
            self._closed = False
            self._enter("leave")
            return np.zeros(3)
        if self._closed:
            if self._ticks_in_stage >= self.cfg.close_ticks and inp.gripper_closed:
                self._enter("lift")
            elif self._ticks_in_stage >= self.cfg.empty_close_ticks and not inp.gripper_closed:
                self._regrasp()
            return np.zeros(3)
        goal = self._waypoints[0]
        if np.linalg.norm(goal - grasp_now) < 0.004 or (
                len(self._waypoints) == 1 and self._touched(goal, grasp_now)):
            if len(self._waypoints) > 1:
                self._waypoints.pop(0)
            else:
                self._closed = True
                self._ticks_in_stage = 0
                return np.zeros(3)
        return self._towards(goal, grasp_now, self.cfg.transit_speed_m_s)

    def _regrasp(self) -> None:
        """The close took nothing: open and try again lower, or give the fold up."""
        goal = self._waypoints[-1]
        lower = max(goal[2] - self.cfg.regrasp_step_m, TABLE_FABRIC_Z_M)
        self._closed = False
        self._ticks_in_stage = 0
        if self._regrasps >= self.cfg.max_regrasps or lower >= goal[2] - 1e-4:
            self.message = (f"fold {self.folds_done + 1}: the gripper closed on nothing at the "
                            f"grasp node {self.plan.grasp_node} ({self._regrasps} regrasps, "
                            f"down to {goal[2] * 100:.1f} cm): fold abandoned")
            self.unreached_xy.append(goal[:2].copy())
            self._enter("leave")
            return
        self._regrasps += 1
        self._waypoints = [np.array([goal[0], goal[1], lower])]
        self._grasp_offset = self._grasp_offset + [0.0, 0.0, lower - goal[2]]
        self._descent = None
        self.message = (f"fold {self.folds_done + 1}: the gripper closed on nothing, regrasp "
                        f"{self._regrasps} {(goal[2] - lower) * 1000:.0f} mm lower")

    def _touched(self, goal: np.ndarray, grasp_now: np.ndarray) -> bool:
        """The last descent to the grasp point stalled: above the goal by less than
        ``contact_depth_m``, on it horizontally, and no lower for ``contact_stall_s`` (a guarded
        move; on a real arm, fingers resting on a folded stack). In the sim, where the arm does
        not collide with the cloth, what stalls it is the IK: its posture term, projected with
        the damped inverse, leaks into the task and held seed 0's second body grasp 5 mm above
        its goal for 20 s, short of the 4 mm the approach needs, and the fold was abandoned.
        Projecting the posture exactly removes the offset but lowered the bench from 9 to 7 of
        20 (README), so the guard stays and the IK is unchanged."""
        tick = self._ticks_in_stage
        if self._descent is None or grasp_now[2] < self._descent[0] - 0.001:
            self._descent = (float(grasp_now[2]), tick)
            return False
        return bool(np.linalg.norm((goal - grasp_now)[:2]) < 0.006
                    and grasp_now[2] - goal[2] < self.cfg.contact_depth_m
                    and tick - self._descent[1] >= self.cfg.contact_stall_s * self.cfg.rate_hz)

    def _fold(self, inp: ControllerInput, grasp_now: np.ndarray) -> np.ndarray:
        assert self.traj is not None and self.plan is not None
        if not inp.gripper_closed:
            self.message = "gripper found open while holding the cloth: grasp lost, leaving"
            self._closed = False
            self._enter("leave")
            return np.zeros(3)
        graph = inp.graph
        pos = _positions(graph, self.plan)
        k = len(self.plan.feature_nodes)
        seen = {n.id for n in graph.nodes if n.visible}
        measured = np.array([i in pos and i in seen for i in self._rows])
        if self._finish_goal is not None:
            observed = np.array([pos[i] if measured[j] else self.traj.targets[j]
                                 for j, i in enumerate(self._rows)])
            if not measured[self._grasp_row]:  # held: the arm knows where it is
                observed[self._grasp_row] = grasp_now - self._grasp_offset
            measured[self._grasp_row] = True
            return self._finish_place(grasp_now, observed, k, measured)
        lift = self.stage == "lift"
        lift_len, place_len = self.traj.path_length_m()
        duration = max(1.0, (lift_len if lift else place_len) / self.cfg.fold_speed_m_s)
        want = self.traj.lift(self.tau) if lift else self.traj.place(self.tau)
        # A node not measured this tick stays on its path.
        observed = np.array([pos[i] if measured[k] else want[k]
                             for k, i in enumerate(self._rows)])
        # The grasped point is where the gripper holds it (a point between two nodes is not
        # observed at all; their mean hangs below the gripper).
        observed[self._grasp_row] = grasp_now - self._grasp_offset
        measured[self._grasp_row] = True
        off = np.abs(observed - want).max(axis=1) > self.cfg.slip_threshold_m
        self._slip_run = self._slip_run + 1 if (off & measured).any() else 0
        if not self.cfg.open_loop and self._slip_run >= self.cfg.slip_confirm_ticks:
            self.slips += 1
            self._slip_run = 0
            (self.traj.refine_lift if lift else self.traj.refine_place)(self.tau, observed)
            want = observed
        grasp_want = want[self._grasp_row] + self._grasp_offset
        if self._ticks_in_stage > (duration + self.cfg.stall_timeout_s) * self.cfg.rate_hz:
            self.message = (f"fold {self.folds_done + 1} stalled in the {self.stage} "
                            f"({self._ticks_in_stage / self.cfg.rate_hz:.0f} s; the grasp "
                            f"cannot follow its path): released where it is")
            self._finish_goal = grasp_now.copy()
            self._finish_ticks = self._drag_ticks = 0
            return self._finish_place(grasp_now, observed, k, measured)
        if np.linalg.norm(grasp_want - grasp_now) <= self.cfg.max_lag_m:
            self.tau = min(1.0, self.tau + self.dt / duration)
        nxt = self.traj.lift(self.tau) if lift else self.traj.place(self.tau)
        # The law's ds_f/dτ: the (refined) trajectory's own increment; the observations enter
        # through the refinement, which restarts the trajectory where the nodes are.
        ds_f = (nxt[:k] - want[:k]).ravel()
        grasp_ds = nxt[self._grasp_row] + self._grasp_offset - grasp_now
        jac = self._usable_jacobian(inp)
        if jac is False:
            return np.zeros(3)  # stale Jacobian: hold
        grasped_row = self._grasp_row if self._grasp_row < k else None
        if jac is not None and grasped_row is None:
            # The grasped point is not a feature node (a point between two): it moves with the
            # gripper (J = I) and joins the law with the grasped row's weight.
            jac = np.vstack([jac, np.eye(3)])
            ds_f = np.concatenate([ds_f, nxt[self._grasp_row] - want[self._grasp_row]])
            grasped_row = k
        out = jacobian_velocity(jac, ds_f, grasp_ds, self.dt, self.cfg.law, grasped_row)
        self.mode = out.mode
        v = out.v_grasp
        if out.mode == "jacobian":  # and the gripper's lag behind its own path is corrected
            v = v + self.cfg.lag_gain * (grasp_want - grasp_now) / self.dt
            n = float(np.linalg.norm(v))
            cap = self.cfg.law.max_speed_m_s
            v = v * (cap / n) if n > cap else v
        if self.tau >= 1.0 and np.linalg.norm(grasp_ds) < 0.005:
            if lift:
                self._enter("lift_done")
                self._enter("place")
            else:
                self._finish_goal = grasp_now + self._drag_vector()
                self._finish_ticks = self._drag_ticks = 0
                return self._finish_place(grasp_now, observed, k, measured)
        return v

    def _drag_vector(self) -> np.ndarray:
        """The place drag: horizontal, away from the crease on the side the flap lands."""
        assert self.plan is not None and self.traj is not None
        return place_drag_m(self.cfg, self.plan) * self.plan.crease.towards(
            self.traj.targets[self._grasp_row])

    def _finish_place(self, grasp_now: np.ndarray, observed: np.ndarray, k: int,
                      measured: np.ndarray) -> np.ndarray:
        """Drag on (if configured), dwell, then release and measure the placement: per feature
        node its distance from its target, NaN for a node the graph did not see as it let go
        (unmeasured, not "on its path": a sleeve fold's worst node read 0.2 cm that way while
        the sim's truth put it 7 cm off)."""
        assert self._finish_goal is not None and self.traj is not None
        self.mode = "fallback"
        self._drag_ticks += 1
        if np.linalg.norm(self._finish_goal - grasp_now) > 0.003 and \
                self._drag_ticks <= self.cfg.stall_timeout_s * self.cfg.rate_hz:
            self._finish_ticks = 0
            return self._towards(self._finish_goal, grasp_now, self.cfg.fold_speed_m_s)
        self._finish_ticks += 1
        if self._finish_ticks <= round(self.cfg.place_dwell_s * self.cfg.rate_hz):
            return np.zeros(3)
        err = np.linalg.norm(observed[:k] - self.traj.targets[:k], axis=1)
        self.place_errors_m.append(np.where(measured[:k], err, np.nan))
        self.last_fold_targets = (self.plan.feature_nodes, self.traj.targets[:k].copy())
        self._then = self.plan.then  # released as planned: the fold's next part is due
        if self.cfg.open_loop:
            self._believe_placed()
        self._finish_goal = None
        self._closed = False
        self._enter("leave")
        return np.zeros(3)

    def _usable_jacobian(self, inp: ControllerInput) -> np.ndarray | None | bool:
        """J_f [3K, 3] if usable; None (fallback) if absent or for another plan; False if it
        was arriving and went stale (hold)."""
        j = inp.jacobian
        plan = self.plan
        if j is None:
            if self._jacobian_seen:
                self.message = "watchdog: no Jacobian any more: holding"
                return False
            return None
        self._jacobian_seen = True
        if _age(j.stamp_ns, inp.now_s) > self.cfg.max_input_age_s:
            self.message = "watchdog: Jacobian older than max_input_age_s: holding"
            return False
        if j.grasp_node != plan.grasp_node or tuple(j.feature_nodes) != plan.feature_nodes:
            return None
        return np.asarray(j.jacobian, dtype=float)

    def _leave(self, inp: ControllerInput, q: np.ndarray, grasp_now: np.ndarray
               ) -> tuple[np.ndarray, np.ndarray | None]:
        self.mode = "fallback"
        if self._ticks_in_stage < self.cfg.release_ticks:
            return np.zeros(3), None
        if self._rise_goal is None:
            self._rise_goal = grasp_now + [0.0, 0.0, self.cfg.approach_height_m]
        if np.linalg.norm(self._rise_goal - grasp_now) > 0.01 and self._ticks_in_stage < 60:
            return self._towards(self._rise_goal, grasp_now, self.cfg.transit_speed_m_s), None
        if np.abs(q - self.home).max() <= self.cfg.home_tolerance_rad:
            self._rise_goal = None
            # Each pick-and-place counts against max_folds, the parts of a two-part fold too
            # (a trial succeeds after at most 4 pick-and-places; plan_next splits a fold only
            # while both parts fit).
            self.folds_done += 1
            self.body_folded |= self.plan is not None and self.plan.kind == "body"
            self.plan, self.traj = None, None
            self._enter("extract")
            return np.zeros(3), self.home
        return np.zeros(3), self.home

    # -- open loop ---------------------------------------------------------------------------
    def _open_loop_input(self, inp: ControllerInput) -> ControllerInput:
        """The belief in place of the observation, once the first plan took it."""
        if self.belief is None:  # taken by _extract when it plans
            return replace(inp, jacobian=None)
        return replace(inp, graph=replace(self.belief, stamp_ns=int(round(inp.now_s * 1e9))),
                       jacobian=None)

    def _believe_placed(self) -> None:
        """The fold as planned: the grasped side mirrored over the crease, one layer up, the
        feature nodes on their targets."""
        assert self.plan is not None and self.belief is not None
        plan = self.plan
        pos = {n.id: np.asarray(n.p, dtype=float) for n in self.belief.nodes}
        side = np.sign(plan.crease.signed_distance(pos[plan.grasp_node])[0])
        targets = dict(zip(plan.feature_nodes, plan.targets, strict=True))
        thickness = self.cfg.planner.place_height_m
        nodes = []
        for n in self.belief.nodes:
            p = pos[n.id]
            if n.id in targets:
                p = np.asarray(targets[n.id], dtype=float)
            elif np.sign(plan.crease.signed_distance(p)[0]) == side:
                p = plan.crease.mirror(p)[0] + [0.0, 0.0, thickness]
            nodes.append(replace(n, p=tuple(float(x) for x in p)))
        self.belief = replace(self.belief, nodes=tuple(nodes))

    # -- helpers ---------------------------------------------------------------------------
    def _enter(self, stage: str) -> None:
        if stage != "lift_done":
            self.stage = stage  # type: ignore[assignment]
        self._finish_goal = None
        self._ticks_in_stage = 0
        self._slip_run = 0
        self.tau = 0.0

    def _towards(self, goal: np.ndarray, now: np.ndarray, speed: float) -> np.ndarray:
        v = self.cfg.position_gain_per_s * (goal - now)
        n = float(np.linalg.norm(v))
        return v * (speed / n) if n > speed else v

    def _output(self, inp: ControllerInput, qd: np.ndarray, grasp_now: np.ndarray,
                graph: TopoGraph | None) -> ControllerOutput:
        stamp = int(round(inp.now_s * 1e9))
        self._seq += 1
        plan = self.plan
        grasped = plan.grasp_node if (plan is not None and self._closed) else None
        action = RobotAction(stamp_ns=stamp, frame_id="table", seq=self._seq,
                             p_robot=tuple(float(x) for x in grasp_now),
                             gripper=int(self._closed), grasped_node=grasped)
        area_ratio = None
        diameter = None
        if graph is not None:
            diameter = max_diameter(np.array([n.p for n in graph.nodes]))
            area = getattr(graph, "area_m2", None)
            flat = getattr(graph, "flat_area_m2", None)
            if area is not None and flat:
                area_ratio = float(area / flat)
        success = None
        if self.stopped:
            success = False  # an aborted trial is not a success, however it lies
        elif self.done and area_ratio is not None:
            success = bool(area_ratio <= self.cfg.planner.success_area_ratio)
        targets = () if plan is None else tuple(tuple(float(x) for x in t) for t in plan.targets)
        status = FoldStatus(
            stamp_ns=stamp, frame_id="table", seq=self._seq,
            fold_index=self.folds_done + (0 if plan is None else 1),
            folds_planned=self.cfg.planner.max_folds,
            fold_kind="none" if plan is None else plan.kind, stage=self.stage,
            grasp_node=None if plan is None else plan.grasp_node,
            feature_nodes=() if plan is None else plan.feature_nodes, targets=targets,
            control_mode=self.mode, done=self.done, success=success,
            max_diameter_m=None if diameter is None or not math.isfinite(diameter) else diameter,
            area_ratio=area_ratio, message=self.message)
        return ControllerOutput(qd=qd, close_gripper=self._closed, action=action,
                                status=status, plan=plan, preview=self._preview())

    def _preview(self) -> np.ndarray:
        """[M, 3] the feature nodes' remaining path in this stage (for markers): the stage's
        path sampled once at PREVIEW_TAUS (again after a slip refinement), the samples past
        the clock shown (tau <= 1, so the stage's end always). Sampling it every tick cost
        0.26 ms of a fold tick (profiled over seed 0's first 20 s)."""
        plan = self.plan
        if self.traj is None or plan is None or self.stage not in ("lift", "place"):
            return np.zeros((0, 3))
        key = (self._traj_serial, self.stage, self.slips)
        if self._preview_key != key:
            fn = self.traj.lift if self.stage == "lift" else self.traj.place
            self._preview_points = np.stack([fn(t)[:len(plan.feature_nodes)]
                                             for t in PREVIEW_TAUS])
            self._preview_key = key
        return self._preview_points[PREVIEW_TAUS >= self.tau].reshape(-1, 3)
