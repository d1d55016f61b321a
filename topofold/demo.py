"""A synthetic graph sequence for exercising the node graph and tools before the sim exists.

It is kinematics, not physics: the right sleeve of the flat example jacket
(:func:`msgs_json.examples.flat_jacket_graph`) turns rigidly about a fold line through its root
until it lies on the body. Every graph is a valid TopoGraph (edge lengths and rest lengths stay
equal, heights and velocities follow the motion), so topics, bags and echo see real payloads.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

from msgs_json import FoldStatus, GraphNode, TopoGraph
from msgs_json.examples import flat_jacket_graph, taut_edge

RIGHT_SLEEVE = (6, 7, 8)
RIGHT_SLEEVE_ROOT = 6
# The stages of one lift-and-place fold, as fractions of its duration.
STAGES = (("approach", 0.15), ("lift", 0.5), ("place", 0.85), ("leave", 1.0))
CLOTH_THICKNESS_M = 0.004


@dataclass(frozen=True)
class DemoConfig:
    """Timing of the synthetic sleeve fold."""

    rate_hz: float = 30.0
    fold_duration_s: float = 4.0

    def __post_init__(self) -> None:
        if not (0 < self.rate_hz <= 1000):
            raise ValueError(f"rate_hz must be in (0, 1000], got {self.rate_hz}")
        if not self.fold_duration_s > 0:
            raise ValueError(f"fold_duration_s must be > 0, got {self.fold_duration_s}")


def fold_angle_rad(t_s: float, cfg: DemoConfig) -> float:
    """Angle of the sleeve about its fold line at time t (0 = flat, pi = on the body)."""
    lift_start = STAGES[0][1] * cfg.fold_duration_s
    place_end = STAGES[2][1] * cfg.fold_duration_s
    s = min(max((t_s - lift_start) / (place_end - lift_start), 0.0), 1.0)
    return math.pi * (3 * s**2 - 2 * s**3)  # smooth start and stop


def stage_at(t_s: float, cfg: DemoConfig) -> str:
    """The fold stage at time t; 'done' after the fold."""
    frac = t_s / cfg.fold_duration_s
    for name, end in STAGES:
        if frac < end:
            return name
    return "done"


def _rotated(p: tuple[float, float, float], pivot_x: float, angle: float
             ) -> tuple[float, float, float]:
    dx = p[0] - pivot_x
    return (pivot_x + dx * math.cos(angle), p[1], abs(dx) * math.sin(angle)
            + CLOTH_THICKNESS_M * (angle / math.pi))


def demo_graph(t_s: float, seq: int, cfg: DemoConfig) -> TopoGraph:
    """The jacket graph at time t_s (seconds) of the synthetic fold, stamped t_s."""
    base = flat_jacket_graph(stamp_ns=int(t_s * 1e9), seq=seq)
    pivot_x = base.node(RIGHT_SLEEVE_ROOT).p[0]
    angle = fold_angle_rad(t_s, cfg)
    dt = 1.0 / cfg.rate_hz
    angle_prev = fold_angle_rad(max(t_s - dt, 0.0), cfg)
    nodes: list[GraphNode] = []
    for n in base.nodes:
        if n.id in RIGHT_SLEEVE:
            p = _rotated(n.p, pivot_x, angle)
            prev = _rotated(n.p, pivot_x, angle_prev)
            vel = tuple((a - b) / dt for a, b in zip(p, prev, strict=True))
            n = dataclasses.replace(n, p=p, velocity=vel, h=p[2])
        nodes.append(n)
    pos = {n.id: n.p for n in nodes}
    edges = tuple(taut_edge(e.source, e.target, pos[e.source], pos[e.target])
                  for e in base.edges)
    return dataclasses.replace(base, nodes=tuple(nodes), edges=edges)


def demo_status(t_s: float, seq: int, cfg: DemoConfig) -> FoldStatus:
    """The FoldStatus a controller would publish at time t_s of the synthetic fold."""
    stage = stage_at(t_s, cfg)
    target = _rotated(flat_jacket_graph().node(8).p,
                      flat_jacket_graph().node(RIGHT_SLEEVE_ROOT).p[0], math.pi)
    return FoldStatus(stamp_ns=int(t_s * 1e9), frame_id="table", seq=seq, fold_index=0,
                      folds_planned=1, fold_kind="sleeve_right", stage=stage, grasp_node=8,
                      feature_nodes=(8,), targets=(target,), control_mode="fallback",
                      done=stage == "done", success=None, max_diameter_m=None, area_ratio=None,
                      message="synthetic demo fold (kinematic, no physics)")
