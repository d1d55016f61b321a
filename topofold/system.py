"""The ``sim_fold`` node graph in one process: the same cores the nodes run, in the order the
lockstep graph runs them, so ``topofold bench fold`` gives the node graph's result without DDS.

Per control tick t (after the sim published frame t):

- ``perception="model"`` (the full method): the extractor runs the learned perception and the
  graph assembly on image t while the controller is between folds (its last status said
  ``extract``, or no graph was extracted yet), at most once per ``extract_period_s``; a
  success seeds the tracker at image t and resets the dynamics pipeline's topology (frame t is
  the observed graph's own frame); otherwise the tracker tracks image t and the dynamics
  pipeline takes the tracks.
- ``perception="truth"`` (ground-truth perception): the sim's ``/sim/garment_truth`` is the
  observed stream of the dynamics pipeline (a new topology after a fold resets it).

The dynamics pipeline (f_feedback, f_forward, the Jacobian) gives Ĝ_t and J_f for frame t,
with the controller's action and status of tick t-1; the controller ticks on them. Messages
that cross a process boundary in the node graph are passed here through their JSON encoding
(``_wire``), so the two see the same numbers.

``open_loop=True`` is the controller's open-loop mode (:mod:`topofold_control.controller`):
planned from the first graph, no feedback, no Jacobian, no slip refinement.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from msgs_json import DeformationJacobian, TopoGraph, decode, encode
from topofold.inprocess import DISTURBANCES, FeedbackSource, Nudge, RunResult, run_fold
from topofold_control.controller import ControllerConfig, ControllerOutput, FoldController
from topofold_control.planner import PlannerConfig
from topofold_sim.scenarios import FlingConfig
from topofold_sim.session import SessionConfig, SimSession

# mode -> (perception, open loop)
MODES: dict[str, tuple[str, bool]] = {
    "full": ("model", False),
    "truth": ("truth", False),
    "open_loop": ("model", True),
    "open_loop_truth": ("truth", True),
}


def _wire(msg):
    """The message as the receiving node decodes it."""
    return decode(encode(msg))


@dataclass(frozen=True)
class SystemConfig:
    perception: str = "model"  # "model" or "truth"
    extract_period_s: float = 1.0
    use_feedback: bool = True  # f_feedback corrects the observed graph
    perception_weights: str = ""  # a folder with perception.pt ("" = the committed weights)
    # torch threads for the perception network (0: torch's default): its low bits depend on
    # the count, so 1, the extractor node's default, makes this run the node graph's
    perception_threads: int = 1
    # a folder with forward.pt (and feedback.pt, else the committed one): "" = the committed
    # weights (topofold_dynamics.train.load_models)
    dynamics_weights: str = ""
    # keep every frame's corrected graph and every tick's action, by stamp, as the nodes
    # publish them (SystemSource.trace_graphs / trace_actions): to compare with a node
    # graph's bag (docs/results/scripts/node_graph_vs_in_process.py, tests/test_mainjob.py)
    trace: bool = False
    # False: the controller gets no J_f, so it runs its fallback law (the grasp point on its
    # own path), as FeedbackSource(jacobian="none") does for the truth: `bench fold
    # --jacobian none`, the ablation of the learned Jacobian
    jacobian: bool = True


class SystemSource(FeedbackSource):
    """Perception (or the truth) → dynamics pipeline → the controller's graph and Jacobian."""

    truth_ids = False

    def __init__(self, cfg: SystemConfig | None = None) -> None:
        from topofold_dynamics.pipeline import DynamicsPipeline
        from topofold_dynamics.train import load_models

        self.cfg = cfg = cfg or SystemConfig()
        if cfg.perception not in ("model", "truth"):
            raise ValueError(f"perception={cfg.perception!r}: use 'model' or 'truth'")
        self.render = True  # the truth's visibility comes from the rendered frame, as the node's
        self.truth_ids = cfg.perception == "truth"
        self.pipeline = DynamicsPipeline(*load_models(cfg.dynamics_weights, cfg.use_feedback))
        self.perceiver = None
        self.camera = None
        self.tracker = None
        self.schedule = None
        self._seq = 0
        self.counts = {"extractions": 0, "failed_extractions": 0, "frames": 0,
                       "dropped_frames": 0}
        self.trace_graphs: dict[int, TopoGraph] = {}
        self.trace_actions: dict[int, object] = {}
        self.failures: dict[str, int] = {}
        if cfg.perception == "model":
            from topofold_perception.infer import Perceiver
            from topofold_perception.schedule import ExtractionSchedule

            self.schedule = ExtractionSchedule("between_folds", cfg.extract_period_s)
            self.perceiver = Perceiver.load(Path(cfg.perception_weights)
                                            if cfg.perception_weights else None,
                                            threads=cfg.perception_threads or None)

    # -- the nodes, in lockstep order ---------------------------------------------------------
    def frame(self, session: SimSession, obs, ctrl: FoldController
              ) -> tuple[TopoGraph | None, DeformationJacobian | None]:
        from topofold_dynamics.pipeline import InputError, ModelError

        try:
            if self.cfg.perception == "truth":
                truth = _wire(obs.truth)
                if self.pipeline.same_topology(truth):
                    self.pipeline.on_graph_frame(truth)
                else:
                    self.pipeline.on_observed(truth)
                result = self.pipeline.frame(None, obs.stamp_ns)
            else:
                result = self._perceive(session, obs)
                if result is None:
                    return None, None
        except (InputError, ModelError) as err:  # the node drops the frame, logged
            self.counts["dropped_frames"] += 1
            self.last_drop = str(err)
            return None, None
        self.counts["frames"] += 1
        jac = None if result.jacobian is None or not self.cfg.jacobian else \
            _wire(result.jacobian)
        graph = _wire(result.corrected)
        if self.cfg.trace:
            self.trace_graphs[obs.stamp_ns] = graph
        return graph, jac

    def _perceive(self, session: SimSession, obs):
        from topofold_perception.assembly import assemble
        from topofold_perception.tracker import NodeTracker
        from topofold_perception.types import CameraModel

        if self.camera is None:
            self.camera = CameraModel.from_sim(session.cfg.sim.camera)
        rgb, stamp = obs.frame.rgb, obs.stamp_ns
        if not self.schedule.skip_reason(stamp):
            out = self.perceiver.run(rgb)
            ex = assemble(out.keypoints, out.segmentation, self.camera, stamp_ns=stamp,
                          seq=self._seq)
            self._seq += 1
            if ex.graph is not None:
                self.schedule.on_extracted(stamp)
                self.counts["extractions"] += 1
                graph = _wire(ex.graph)
                self.tracker = NodeTracker(self.camera)
                self.tracker.seed(graph, rgb)
                if self.pipeline.same_topology(graph):  # as the dynamics node does
                    self.pipeline.on_graph_frame(graph)
                else:
                    self.pipeline.on_observed(graph)
                return self.pipeline.frame(None, stamp)
            self.counts["failed_extractions"] += 1
            reason = ex.failure.reason
            self.failures[reason] = self.failures.get(reason, 0) + 1
        if self.tracker is None:
            return None
        tracks = _wire(self.tracker.update(rgb, stamp_ns=stamp))
        return self.pipeline.frame(tracks, stamp)

    def after_tick(self, out: ControllerOutput) -> None:
        action = _wire(out.action)
        if self.cfg.trace:
            self.trace_actions[action.stamp_ns] = action
        self.pipeline.on_action(action)
        status = _wire(out.status)
        self.pipeline.on_status(status)
        if self.schedule is not None:
            self.schedule.on_status(status.stage)


def run_system(seed: int, mode: str = "full", max_folds: int = 4, max_sim_s: float = 150.0,
               log=lambda _m: None, garment=None, perception_weights: str = "",
               on_tick=None, disturb: str = "none", split_hem_fold: bool = False,
               render_cues: bool = False, dynamics_weights: str = "",
               use_jacobian: bool = True, trace: bool = False
               ) -> tuple[RunResult, SystemSource]:
    """One seeded jacket folded by the node graph's cores in ``mode`` (see :data:`MODES`),
    under the disturbance ``disturb`` (:data:`topofold.inprocess.DISTURBANCES`), the hem's
    body fold in one grasp between its corners or (``split_hem_fold``) one per corner; with
    ``render_cues`` the jacket's look has the render cues (``FlingConfig.render_cues``);
    ``perception_weights`` / ``dynamics_weights``: folders of other weights (see
    :class:`SystemConfig`); ``use_jacobian=False``: the controller gets no J_f and runs its
    fallback law (``SystemConfig.jacobian``); ``trace``: keep the graphs and actions
    (``SystemConfig.trace``)."""
    if mode not in MODES:
        raise ValueError(f"unknown mode {mode!r}: use one of {sorted(MODES)}")
    if disturb not in DISTURBANCES:
        raise ValueError(f"unknown disturbance {disturb!r}: use one of {DISTURBANCES}")
    nudge = Nudge(seed) if disturb == "nudge" else None
    hooks = [h for h in (nudge, on_tick) if h is not None]  # the nudge first, then the caller's

    def each_tick(session, ctrl) -> None:
        for hook in hooks:
            hook(session, ctrl)
    perception, open_loop = MODES[mode]
    source = SystemSource(SystemConfig(perception=perception,
                                       perception_weights=perception_weights,
                                       dynamics_weights=dynamics_weights,
                                       jacobian=use_jacobian, trace=trace))
    ctrl_cfg = ControllerConfig(open_loop=open_loop, planner=PlannerConfig(
        max_folds=max_folds, split_hem_fold=split_hem_fold))
    session_cfg = SessionConfig(fling=FlingConfig(render_cues=render_cues))
    result = run_fold(seed, max_sim_s=max_sim_s, session_cfg=session_cfg,
                      controller_cfg=ctrl_cfg, log=log, source=source, garment=garment,
                      on_tick=each_tick if hooks else None)
    if nudge is not None:
        result.disturbance = nudge.describe()
    return result, source
