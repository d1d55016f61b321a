"""The fold, in one process, through the same cores the ROS nodes run: the sim session, the
fold controller and a Jacobian source, ticked in lockstep at 30 Hz (no ROS).

Jacobian sources: ``sim_fd`` (the simulator's finite-difference response, no learned parts),
``learned`` (the committed f_forward's J_f on the graph, by batched tangents: the dynamics
node's computation, in process) or ``none`` (the controller's fallback: the grasp point
follows its own path). The graph is the
sim's ground truth (``perception="truth"``).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from msgs_json import DeformationJacobian, TopoGraph
from topofold_control.controller import (
    ControllerConfig,
    ControllerInput,
    ControllerOutput,
    FoldController,
)
from topofold_sim.probe import finite_difference_jacobian
from topofold_sim.session import SessionConfig, SimSession


@dataclass
class FoldRecord:
    """One pick-and-place as it happened."""

    kind: str
    grasp_node: int
    feature_nodes: tuple[int, ...]
    note: str = ""  # the plan's note, e.g. "hem corner 1 of 2"
    # The max feature-target distance at release over the nodes the graph saw then (NaN if it
    # saw none, or the fold never released); placed_unmeasured counts the nodes it did not see.
    placed_error_m: float = float("nan")
    placed_unmeasured: int = 0
    released: bool = False  # the fold let go as planned (False: given up before its place)
    settled_error_m: float = float("nan")  # the same once the cloth settled, arm home
    placed_errors_m: tuple[float, ...] = ()  # per feature node, in feature_nodes order
    settled_errors_m: tuple[float, ...] = ()
    slips: int = 0
    modes: dict[str, int] = field(default_factory=dict)
    # The garment's area ratio (the sim's truth) when the fold began and once it settled
    # (the next fold's start, or the end): which folds helped and which undid earlier ones.
    area_before: float = float("nan")
    area_after: float = float("nan")
    outline_ratio: float = float("nan")  # what the plan expected of the area (FoldPlan)
    # How far the fold dragged the fabric it should have left lying: the median horizontal
    # displacement (m) of the cloth vertices more than BASE_MARGIN_M on the crease's side where
    # the targets lie (away from the grasp), between the fold's start and once it settled (the
    # sim's truth).
    base_shift_m: float = float("nan")
    # The same question as placed_error_m asked of the sim's truth, in any mode (the graph's
    # node ids need not be the sim's): per feature node, the distance when the fold let go (or
    # gave up) between its target and the cloth point that lay under it when the fold started
    # (the anchor vertex of the sim's graph node nearest where the plan's graph put it, within
    # MATERIAL_RADIUS_M; else the cloth vertex nearest that place).
    truth_errors_m: tuple[float, ...] = ()
    truth_error_m: float = float("nan")  # their max
    _material: tuple[np.ndarray, np.ndarray] | None = field(default=None, repr=False)


BASE_MARGIN_M = 0.05
MATERIAL_RADIUS_M = 0.05


def _material_start(session: SimSession, ctrl: FoldController
                    ) -> tuple[np.ndarray, np.ndarray]:
    """The cloth vertices the plan's feature nodes stand for as the fold starts, and their
    targets (see FoldRecord.truth_errors_m). The sim's own graph nodes first: under a folded
    sleeve the topmost fabric at a body corner is the sleeve's, not the corner's."""
    pos = session.bench.cloth_positions()
    anchors = np.array(list(session.truth.node_vertices().values()), dtype=np.int64)
    ids = []
    for p in ctrl.start_positions:
        d = np.linalg.norm(pos[anchors, :2] - p[:2], axis=1)
        k = int(np.argmin(d)) if len(anchors) else -1
        ids.append(int(anchors[k]) if k >= 0 and d[k] <= MATERIAL_RADIUS_M else
                   int(np.argmin(np.linalg.norm(pos - p, axis=1))))
    return np.array(ids, dtype=np.int64), np.asarray(ctrl.plan.targets, dtype=float).copy()


def _measure_truth_errors(record: FoldRecord, session: SimSession) -> None:
    """FoldRecord.truth_errors_m, as the fold lets go."""
    if record._material is not None:
        ids, targets = record._material
        err = np.linalg.norm(session.bench.cloth_positions()[ids] - targets, axis=1)
        record.truth_errors_m = tuple(float(e) for e in err)
        record.truth_error_m = float(err.max()) if len(err) else float("nan")


def _close_record(record: FoldRecord, session: SimSession, truth,
                  base: tuple[np.ndarray, np.ndarray]) -> None:
    """What the fold left once the cloth settled (the sim's truth)."""
    record.area_after = float(truth.area_ratio)
    record.base_shift_m = _base_shift(base, session)


def _base_start(session: SimSession, ctrl: FoldController) -> tuple[np.ndarray, np.ndarray]:
    """The cloth vertices the fold should leave lying (see FoldRecord.base_shift_m), on the
    side of its crease where its targets lie, and their xy [K, 2]."""
    plan = ctrl.plan
    pos = session.bench.cloth_positions()
    side = np.sign(plan.crease.signed_distance(plan.targets.mean(axis=0))[0])
    base = np.nonzero(side * plan.crease.signed_distance(pos) > BASE_MARGIN_M)[0]
    return base, pos[base, :2].copy()


def _base_shift(start: tuple[np.ndarray, np.ndarray], session: SimSession) -> float:
    idx, xy0 = start
    if not len(idx):
        return float("nan")
    xy = session.bench.cloth_positions()[idx, :2]
    return float(np.median(np.linalg.norm(xy - xy0, axis=1)))


@dataclass
class RunResult:
    seed: int
    folds: list[FoldRecord] = field(default_factory=list)
    area_ratio: float = float("nan")
    max_diameter_m: float = float("nan")
    done: bool = False
    on_table: bool = True
    folds_used: int = 0  # pick-and-places started (each part of a two-part fold counts)
    sim_time_s: float = 0.0
    wall_s: float = 0.0
    tick_ms: list[float] = field(default_factory=list)
    message: str = ""
    # The simulated cloth blew up (cloth_is_sane): the trial ends there, a failure of the sim's
    # solver rather than of the fold (seed 16, full perception: a folded stack released at
    # 44 s flew off the table 2 s later, the arm touching nothing).
    exploded: bool = False
    disturbance: str = ""  # what a disturbance did (Nudge.describe), "" without one


JACOBIAN_SOURCES = ("sim_fd", "learned", "none")


class Nudge:
    """A disturbance the first plan cannot foresee (``topofold bench fold --disturb nudge``):
    once the arm has let go after its first pick-and-place, the garment is slid on the table
    as a hand would (:func:`topofold_sim.scene.slide_cloth`), by ``shift_m`` in a seeded random
    direction and turned by ``rotation_deg`` either way. Used as ``run_fold``'s ``on_tick``."""

    def __init__(self, seed: int, shift_m: tuple[float, float] = (0.06, 0.10),
                 rotation_deg: tuple[float, float] = (10.0, 20.0), after_folds: int = 1) -> None:
        rng = np.random.default_rng([seed, 0xD15])
        angle = rng.uniform(0.0, 2.0 * np.pi)
        self.shift_xy_m = rng.uniform(*shift_m) * np.array([np.cos(angle), np.sin(angle)])
        self.rotation_rad = float(np.radians(rng.uniform(*rotation_deg))
                                  * rng.choice([-1.0, 1.0]))
        self.after_folds = after_folds
        self.applied_at_s: float | None = None

    def __call__(self, session: SimSession, ctrl: FoldController) -> None:
        if self.applied_at_s is not None or ctrl.stage != "leave" or \
                ctrl.folds_done != self.after_folds - 1 or session.bench.grasp.closed:
            return
        from topofold_sim.scene import slide_cloth

        slide_cloth(session.bench, self.shift_xy_m, self.rotation_rad)
        self.applied_at_s = session.sim_time_s

    def describe(self) -> str:
        if self.applied_at_s is None:
            return "nudge: not applied (no pick-and-place was let go)"
        return (f"nudge at sim {self.applied_at_s:.1f} s: garment slid "
                f"{100 * np.linalg.norm(self.shift_xy_m):.1f} cm, turned "
                f"{np.degrees(self.rotation_rad):+.0f} deg")


DISTURBANCES = ("none", "nudge")


class FeedbackSource:
    """What the controller sees each tick: the sim's ground-truth graph and a Jacobian source
    (``jacobian``: ``sim_fd``, ``learned`` or ``none``). :mod:`topofold.system` adds the node
    graph's sources (perception and the dynamics pipeline)."""

    render = False  # whether the source needs the camera image
    truth_ids = True  # whether its node ids are the sim's (settled errors are measured)

    def __init__(self, jacobian: str = "sim_fd") -> None:
        if jacobian not in JACOBIAN_SOURCES:
            raise ValueError(f"unknown jacobian source {jacobian!r}: use one of "
                             f"{JACOBIAN_SOURCES}")
        self.jacobian = jacobian
        self.model = None
        if jacobian == "learned":
            from topofold_dynamics.cli import WEIGHTS_DIR
            from topofold_dynamics.train import load_model

            self.model = load_model(WEIGHTS_DIR / "forward.pt")

    def frame(self, session: SimSession, obs, ctrl: FoldController
              ) -> tuple[TopoGraph | None, DeformationJacobian | None]:
        jac = None
        if self.jacobian != "none" and ctrl.plan is not None and ctrl.stage in ("lift", "place"):
            jac = _sim_jacobian(session, ctrl, obs.stamp_ns) if self.model is None else \
                _learned_jacobian(self.model, obs, ctrl)
        return obs.truth, jac

    def after_tick(self, out: ControllerOutput) -> None:
        """The controller's outputs of this tick (the action and status the nodes share)."""


def run_fold(seed: int, jacobian: str = "sim_fd", max_sim_s: float = 150.0,
             session_cfg: SessionConfig | None = None,
             controller_cfg: ControllerConfig | None = None,
             on_tick: Callable[[SimSession, FoldController], None] | None = None,
             log: Callable[[str], None] = lambda _m: None,
             source: FeedbackSource | None = None, garment=None) -> RunResult:
    """Fling the seeded jacket and fold it under the controller until done or ``max_sim_s``;
    the controller sees ``source`` (default: the ground truth with ``jacobian``); ``garment``
    (JacketParams) fixes the jacket's shape instead of sampling it from the seed."""
    source = source or FeedbackSource(jacobian)
    t0 = time.monotonic()
    session = SimSession(session_cfg)
    result = RunResult(seed=seed)
    try:
        session.reset(seed, garment)
        ctrl = FoldController(controller_cfg)
        current: FoldRecord | None = None
        base = (np.zeros(0, dtype=np.int64), np.zeros((0, 2)))  # the fold's base (_base_start)
        last_stage = ctrl.stage
        while not ctrl.done and session.sim_time_s < max_sim_s:
            obs = session.observe(render=source.render)
            graph, jac = source.frame(session, obs, ctrl)
            t1 = time.perf_counter()
            # now as the node reads it: the frame's nanosecond stamp (the /clock), not the
            # running float sum of periods, so both decide time comparisons alike
            out = ctrl.tick(ControllerInput(now_s=obs.stamp_ns * 1e-9, q=obs.q_rad,
                                            qd=obs.qd_rad_s, gripper_closed=obs.gripper_closed,
                                            graph=graph, jacobian=jac))
            result.tick_ms.append((time.perf_counter() - t1) * 1e3)
            source.after_tick(out)
            if ctrl.stage == "approach" and last_stage != "approach" and ctrl.plan is not None:
                if current is not None:
                    _close_record(current, session, obs.truth, base)
                    if source.truth_ids:
                        _settled(current, obs.truth, ctrl)
                current = FoldRecord(ctrl.plan.kind, ctrl.plan.grasp_node,
                                     ctrl.plan.feature_nodes, ctrl.plan.note,
                                     area_before=float(obs.truth.area_ratio),
                                     outline_ratio=float(ctrl.plan.outline_ratio))
                base = _base_start(session, ctrl)
                current._material = _material_start(session, ctrl)
                result.folds.append(current)
                log(f"seed {seed}: {ctrl.message} at sim {session.sim_time_s:.1f} s")
            if current is not None:
                current.modes[out.status.control_mode] = \
                    current.modes.get(out.status.control_mode, 0) + 1
                if ctrl.stage == "leave" and last_stage != "leave":
                    _measure_truth_errors(current, session)  # before a Nudge moves the cloth
                if last_stage == "place" and ctrl.stage == "leave" and ctrl.place_errors_m:
                    errors = ctrl.place_errors_m[-1]
                    seen = np.isfinite(errors)
                    current.released = True
                    current.placed_error_m = float(errors[seen].max()) if seen.any() else \
                        float("nan")
                    current.placed_unmeasured = int((~seen).sum())
                    current.placed_errors_m = tuple(float(e) for e in errors)
                    current.slips = ctrl.slips
            last_stage = ctrl.stage
            if on_tick is not None:
                on_tick(session, ctrl)
            session.step(out.qd, out.close_gripper)
            if session.exploded_at_s is not None:
                result.exploded = True
                break
        final = session.observe(render=False)
        if current is not None:
            _close_record(current, session, final.truth, base)
            if source.truth_ids:
                _settled(current, final.truth, ctrl)
        result.area_ratio = final.truth.area_ratio
        result.max_diameter_m = final.truth.max_diameter_m
        from topofold.foldrun import on_table

        result.on_table = on_table(final.truth)
        result.folds_used = ctrl.folds_done + (ctrl.plan is not None)
        result.done = ctrl.done
        result.message = ctrl.message if not result.exploded else (
            f"the simulated cloth exploded at sim {session.exploded_at_s:.1f} s (a solver "
            f"failure, not the fold's; last status: {ctrl.message})")
        result.sim_time_s = session.sim_time_s
    finally:
        session.close()
    result.wall_s = time.monotonic() - t0
    return result


def _settled(record: FoldRecord, graph, ctrl: FoldController) -> None:
    """Feature-target error once the fold is over (the graph keeps the node ids)."""
    plan_targets = ctrl.last_fold_targets
    if plan_targets is None:
        return
    pos = {n.id: np.asarray(n.p) for n in graph.nodes}
    ids, targets = plan_targets
    err = [float(np.linalg.norm(pos[i] - t)) if i in pos else float("nan")
           for i, t in zip(ids, targets, strict=True)]
    record.settled_errors_m = tuple(err)
    if any(np.isfinite(err)):
        record.settled_error_m = float(np.nanmax(err))


def _sim_jacobian(session: SimSession, ctrl: FoldController, stamp_ns: int
                  ) -> DeformationJacobian | None:
    plan = ctrl.plan
    verts = session.truth.node_vertices()
    ids = [i for i in plan.feature_nodes if i in verts]
    if len(ids) != len(plan.feature_nodes):
        return None
    from topofold_dynamics.pipeline import jacobian_message

    jac = finite_difference_jacobian(session.bench, np.array([verts[i] for i in ids]))
    if jac is None:
        return None
    return jacobian_message(jac, stamp_ns, plan.grasp_node, plan.feature_nodes)


def _learned_jacobian(model, obs, ctrl: FoldController) -> DeformationJacobian | None:
    """f_forward's J_f of the plan's feature nodes on the graph of this tick, the grasped node
    being the node nearest the pinch (as in the fold dataset); None while nothing is held."""
    import torch

    from msgs_json import RobotAction
    from topofold_dynamics.graphs import to_tensors
    from topofold_dynamics.pipeline import jacobian_message

    plan, graph = ctrl.plan, obs.truth
    if not obs.gripper_closed:
        return None
    ids = [n.id for n in graph.nodes]
    if any(i not in ids for i in plan.feature_nodes):
        return None
    pos = np.array([n.p for n in graph.nodes])
    grasped = ids[int(np.argmin(np.linalg.norm(pos - obs.grasp_point_m, axis=1)))]
    action = RobotAction(stamp_ns=obs.stamp_ns, frame_id="table", seq=0,
                         p_robot=tuple(float(v) for v in obs.grasp_point_m), gripper=1,
                         grasped_node=grasped)
    rows = [ids.index(i) for i in plan.feature_nodes]
    with torch.no_grad():
        _, jac = model.predict_with_jacobian(to_tensors(graph, action), rows)
    j = jac.double().numpy()
    if not np.isfinite(j).all():
        return None
    return jacobian_message(j, obs.stamp_ns, plan.grasp_node, plan.feature_nodes)
