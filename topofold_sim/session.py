"""One simulated episode as the ROS node and the in-process tools both use it (no ROS here).

:class:`SimSession` owns a :class:`~topofold_sim.scene.Bench`, the jacket's
:class:`~topofold_sim.truth.TruthGraph` and the label pipeline. It resets to a seeded fling,
steps one control period per command, and observes a frame: the camera image, depth, joint
state and the ground-truth graph with its metrics. It updates the graph's creases and regions
when a grasp is released and the cloth has settled (the fold is over).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from msgs_json import GarmentTruth
from topofold_sim import panda
from topofold_sim.garment import JacketMesh, JacketParams
from topofold_sim.labels import FrameLabels, layer_labels, node_visibility, rasterize_cloth
from topofold_sim.scenarios import FlingConfig, Scenario, cloth_is_sane, fling
from topofold_sim.scene import Bench, Frame, LimitReport, SimConfig
from topofold_sim.truth import FoldEvent, TruthGraph

# The sim node's "sim" diagnostic status (level ERROR) carries this key once the cloth solver
# blew up: SimSession.exploded_at_s (sim s).
EXPLODED_KEY = "cloth_exploded_at_s"


@dataclass(frozen=True)
class SessionConfig:
    """Bench, scenario and fold-bookkeeping settings."""

    sim: SimConfig = field(default_factory=SimConfig)
    fling: FlingConfig = field(default_factory=FlingConfig)
    spacing_m: float = 0.025
    # After a release, the fold is judged once the cloth has settled this long.
    fold_settle_s: float = 0.5
    # The cloth's sanity (scenarios.cloth_is_sane) is checked every this many control periods
    # (10 Hz); once it fails, the cloth is frozen where it is and ``exploded_at_s`` is set.
    sanity_every_ticks: int = 3


@dataclass(frozen=True)
class Observation:
    """Everything the bench shows at one instant (sim time ``stamp_ns``)."""

    stamp_ns: int
    frame: Frame
    labels: FrameLabels
    truth: GarmentTruth
    q_rad: np.ndarray
    qd_rad_s: np.ndarray
    gripper_closed: bool
    grasp_point_m: np.ndarray


class SimSession:
    """A seeded episode on the bench; see the module docstring."""

    def __init__(self, cfg: SessionConfig | None = None) -> None:
        self.cfg = cfg or SessionConfig()
        self.bench: Bench | None = None
        self.mesh: JacketMesh | None = None
        self.truth: TruthGraph | None = None
        self.scenario: Scenario | None = None
        self.fold_events: list[FoldEvent] = []
        self._seq = 0
        self._prev_positions: np.ndarray | None = None
        self._grasp_start: np.ndarray | None = None
        self._release_time_s: float | None = None
        self._ticks = 0
        # Sim time at which the cloth solver blew up (a failure of the simulation, not of the
        # fold); None while the cloth is sane.
        self.exploded_at_s: float | None = None
        self.last_observe_ms: dict[str, float] = {}

    def reset(self, seed: int, params: JacketParams | None = None) -> Scenario:
        """A fresh bench with the seeded flung jacket; the arm at home."""
        self.close()
        self.bench, self.mesh, self.scenario = fling(lambda: Bench(self.cfg.sim), seed, params,
                                                     self.cfg.fling, self.cfg.spacing_m)
        self.truth = TruthGraph(self.mesh)
        self.fold_events = []
        self._seq = 0
        self._prev_positions = self.bench.cloth_positions()
        self._grasp_start = None
        self._release_time_s = None
        self._ticks = 0
        self.exploded_at_s = None
        return self.scenario

    def close(self) -> None:
        if self.bench is not None:
            self.bench.close()
            self.bench = None

    @property
    def sim_time_s(self) -> float:
        return 0.0 if self.bench is None else self.bench.sim_time_s

    def _require(self) -> tuple[Bench, JacketMesh, TruthGraph]:
        if self.bench is None or self.mesh is None or self.truth is None:
            raise RuntimeError("SimSession.reset() must be called first")
        return self.bench, self.mesh, self.truth

    def step(self, qd_rad_s: np.ndarray, close_gripper: bool) -> LimitReport:
        """One control period under a joint velocity command (rad/s) and gripper command."""
        bench, _, truth = self._require()
        was_closed = bench.grasp.closed
        self._prev_positions = bench.cloth_positions()
        report = bench.step(np.asarray(qd_rad_s, dtype=float), close_gripper)
        self._ticks += 1
        if (self.exploded_at_s is None and self._ticks % self.cfg.sanity_every_ticks == 0
                and not cloth_is_sane(bench.cloth_positions(), self.mesh)):
            self.exploded_at_s = bench.sim_time_s
            bench.cloth_frozen = True
        if bench.grasp.closed and not was_closed:
            self._grasp_start = self._prev_positions
            self._release_time_s = None
        elif was_closed and not bench.grasp.closed:
            self._release_time_s = bench.sim_time_s
        if (self._release_time_s is not None and self._grasp_start is not None
                and bench.sim_time_s - self._release_time_s >= self.cfg.fold_settle_s):
            self.fold_events.append(truth.apply_fold(self._grasp_start,
                                                     bench.cloth_positions()))
            self._grasp_start = None
            self._release_time_s = None
        return report

    def cloth_velocities(self) -> np.ndarray:
        bench, _, _ = self._require()
        if self._prev_positions is None:
            return np.zeros((self.mesh.num_vertices, 3))
        return (bench.cloth_positions() - self._prev_positions) * self.cfg.sim.control_hz

    def truth_graph(self, with_visibility: bool = True) -> GarmentTruth:
        """The ground-truth graph now (pixels and visibility from the camera if asked)."""
        return self.observe(render=with_visibility).truth

    def observe(self, render: bool = True) -> Observation:
        """Render (optional) and label the current instant."""
        bench, mesh, truth = self._require()
        clock = _Stopwatch()
        pos = bench.cloth_positions()
        cam = self.cfg.sim.camera
        raster = rasterize_cloth(mesh, pos, cam)  # one pass: the drawn cloth and its labels
        clock.lap("raster")
        frame = bench.render(raster) if render else None
        clock.lap("render")
        depth = None if frame is None else frame.depth_m
        labels = layer_labels(mesh, pos, cam, depth, raster)
        pixels, visible = node_visibility(mesh, pos, truth.node_vertices(), truth.node_uv(),
                                          cam, labels, depth)
        clock.lap("labels")
        stamp_ns = int(round(bench.sim_time_s * 1e9))
        graph = truth.graph(pos, self.cloth_velocities(), stamp_ns, self._seq, pixels, visible)
        clock.lap("truth")
        self.last_observe_ms = clock.laps_ms
        self._seq += 1
        if frame is None:
            h, w = cam.height_px, cam.width_px
            frame = Frame(rgb=np.zeros((h, w, 3), np.uint8),
                          depth_m=np.full((h, w), np.inf, np.float32),
                          segmentation=np.full((h, w), -1, np.int32))
        return Observation(stamp_ns=stamp_ns, frame=frame, labels=labels, truth=graph,
                           q_rad=bench.arm.q.copy(), qd_rad_s=bench.arm.qd.copy(),
                           gripper_closed=bench.grasp.closed,
                           grasp_point_m=bench.arm.grasp_point())


class _Stopwatch:
    """Wall time of the named parts of one call, in ms (for ``topofold bench sim``)."""

    def __init__(self) -> None:
        self.laps_ms: dict[str, float] = {}
        self._t = time.perf_counter()

    def lap(self, name: str) -> None:
        now = time.perf_counter()
        self.laps_ms[name] = (now - self._t) * 1e3
        self._t = now


def joint_names() -> tuple[str, ...]:
    return panda.JOINT_NAMES
