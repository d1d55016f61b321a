"""Seeded initial states: the jacket "flung" onto the table, as in the paper's trials.

A fling loads the flat jacket rigidly rotated (random yaw, face up or down, a tilt) above the
table, drops it, optionally lays one or both sleeves across the body (self-occlusion), drags a
few random points (wrinkles), and lets it settle. All randomness comes from one seed, and the
same seed gives the same vertex positions (the cloth solver is deterministic numpy).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from topofold_sim.appearance import DEFAULT_APPEARANCE, Appearance, sample_appearance
from topofold_sim.errors import SimError
from topofold_sim.garment import JacketMesh, JacketParams, build_jacket_mesh, sample_jacket_params
from topofold_sim.scene import Bench, drag_pinned


@dataclass(frozen=True)
class FlingConfig:
    """Ranges of the random initial state."""

    drop_height_m: tuple[float, float] = (0.05, 0.15)
    max_tilt_deg: float = 25.0
    max_yaw_deg: float = 25.0
    centre_xy_m: tuple[float, float] = (0.0, -0.04)
    max_offset_m: float = 0.04
    # Face-down flings are off: the ground-truth graph and the fold plans assume the back
    # lies on the table (the paper's trials show the jacket face up too).
    flip_probability: float = 0.0
    sleeve_across_probability: float = 0.35
    max_drags: int = 2
    drag_lift_m: tuple[float, float] = (0.04, 0.10)
    drag_shift_m: tuple[float, float] = (0.02, 0.08)
    drag_speed_m_s: float = 0.2
    pin_radius_m: float = 0.012
    release_clearance_m: float = 0.025
    drop_time_s: float = 0.8
    settle_time_s: float = 0.6
    max_attempts: int = 4
    random_appearance: bool = True
    # the render cues (trim, occlusion shading; ``sample_appearance(rng, cues=True)``) in the
    # random look: the look the cue-trained perception weights were trained on
    render_cues: bool = False

    def __post_init__(self) -> None:
        if not 0 <= self.flip_probability <= 1 or not 0 <= self.sleeve_across_probability <= 1:
            raise SimError("probabilities must lie in [0, 1]")


@dataclass(frozen=True)
class Scenario:
    """What a seed produced: the garment and the steps taken to make the initial state."""

    seed: int
    params: JacketParams
    yaw_rad: float
    flipped: bool
    sleeves_across: tuple[str, ...]
    drags: int
    attempt: int
    appearance: Appearance


def _initial_positions(mesh: JacketMesh, rng: np.random.Generator, cfg: FlingConfig
                       ) -> tuple[np.ndarray, float, bool]:
    pos = mesh.rest.copy()
    flipped = bool(rng.random() < cfg.flip_probability)
    if flipped:  # turn it over about its own v axis: front faces the table
        pos[:, 0] *= -1
        pos[:, 2] *= -1
    # Sleeves roughly across the robot's view (the Panda at the near edge must reach both
    # cuffs with the gripper pointing down), turned by up to max_yaw_deg either way.
    yaw = math.radians(float(rng.uniform(-cfg.max_yaw_deg, cfg.max_yaw_deg)))
    axis_angle = float(rng.uniform(0, 2 * math.pi))
    tilt = math.radians(float(rng.uniform(0, cfg.max_tilt_deg)))
    axis = np.array([math.cos(axis_angle), math.sin(axis_angle), 0.0])
    pos = pos @ _rodrigues(np.array([0.0, 0.0, 1.0]), yaw).T
    pos = pos @ _rodrigues(axis, tilt).T
    pos[:, :2] += rng.uniform(-cfg.max_offset_m, cfg.max_offset_m, size=2) + np.array(
        cfg.centre_xy_m)
    pos[:, 2] += float(rng.uniform(*cfg.drop_height_m)) - pos[:, 2].min()
    return pos, yaw, flipped


def _rodrigues(axis: np.ndarray, angle: float) -> np.ndarray:
    axis = axis / np.linalg.norm(axis)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + math.sin(angle) * k + (1 - math.cos(angle)) * (k @ k)


def top_vertices_near(pos: np.ndarray, point: np.ndarray, radius_m: float,
                      depth_m: float = 0.004) -> np.ndarray:
    """Vertices within ``radius_m`` of ``point`` in xy that lie on top (within ``depth_m`` of
    the highest one there): what a hand pinching from above would hold."""
    near = np.nonzero(np.linalg.norm(pos[:, :2] - point[:2], axis=1) <= radius_m)[0]
    if len(near) == 0:
        return near
    return near[pos[near, 2] >= pos[near, 2].max() - depth_m]


def _surface_z(pos: np.ndarray, point: np.ndarray, exclude: np.ndarray,
               radius_m: float = 0.05) -> float:
    """Height of the highest cloth vertex within ``radius_m`` (xy) of ``point`` (0 if none)."""
    mask = np.linalg.norm(pos[:, :2] - point[:2], axis=1) <= radius_m
    mask[exclude] = False
    return float(pos[mask, 2].max()) if mask.any() else 0.0


def _settle(bench: Bench, seconds: float) -> None:
    for _ in range(int(round(seconds / bench.cfg.physics_dt_s))):
        bench.physics_step()


def cloth_is_sane(positions: np.ndarray, mesh: JacketMesh | None = None,
                  max_extent_m: float = 1.2, z_range_m: tuple[float, float] = (-0.03, 0.5),
                  max_edge_stretch: float = 3.0, overstretch: float = 1.6,
                  max_overstretched_fraction: float = 0.02) -> bool:
    """False when the cloth has exploded: vertices far away or under the table,
    or (given the mesh) an edge beyond ``max_edge_stretch`` times its rest length or more than
    ``max_overstretched_fraction`` of the edges beyond ``overstretch``. (A pinned vertex
    pulled from its neighbours alone stretches an edge to ~1.7x: measured, not an explosion.)"""
    z = positions[:, 2]
    ok = bool(np.all(np.isfinite(positions)) and z.min() >= z_range_m[0]
              and z.max() <= z_range_m[1]
              and np.ptp(positions[:, :2], axis=0).max() <= max_extent_m)
    if ok and mesh is not None:
        edges = mesh.edges
        now = np.linalg.norm(positions[edges[:, 0]] - positions[edges[:, 1]], axis=1)
        ratio = now / np.maximum(mesh.edge_rest_m, 1e-9)
        ok = bool(ratio.max() <= max_edge_stretch
                  and (ratio > overstretch).mean() <= max_overstretched_fraction)
    return ok


def fling(make_bench: Callable[[], Bench], seed: int, params: JacketParams | None = None,
          cfg: FlingConfig | None = None, spacing_m: float = 0.025
          ) -> tuple[Bench, JacketMesh, Scenario]:
    """The seeded initial state on a new bench from ``make_bench``.

    An attempt whose cloth is not sane afterwards (a safety net: the position-based solver has
    not produced one in the seeds measured) is thrown away and the next one is drawn from the
    same seed (deterministically), up to ``cfg.max_attempts``; the last is a plain drop.
    """
    cfg = cfg or FlingConfig()
    rng = np.random.default_rng(seed)
    params = params or sample_jacket_params(rng)
    look = sample_appearance(rng, cues=cfg.render_cues) if cfg.random_appearance \
        else DEFAULT_APPEARANCE
    for attempt in range(cfg.max_attempts):
        bench = make_bench()
        plain = attempt == cfg.max_attempts - 1
        attempt_rng = np.random.default_rng([seed, attempt])
        mesh, scenario = _arrange(bench, seed, attempt, attempt_rng, params, look, cfg,
                                  spacing_m, plain)
        if cloth_is_sane(bench.cloth_positions(), mesh):
            return bench, mesh, scenario
        bench.close()
    raise SimError(f"seed {seed}: the cloth exploded in all {cfg.max_attempts} attempts")


def _arrange(bench: Bench, seed: int, attempt: int, rng: np.random.Generator,
             params: JacketParams, look: Appearance, cfg: FlingConfig, spacing_m: float,
             plain: bool) -> tuple[JacketMesh, Scenario]:
    mesh = build_jacket_mesh(params, spacing_m)
    pos, yaw, flipped = _initial_positions(mesh, rng, cfg)
    bench.load_cloth(mesh, pos, look)
    _settle(bench, cfg.drop_time_s)
    if plain:
        _settle(bench, cfg.settle_time_s)
        return mesh, Scenario(seed=seed, params=params, yaw_rad=yaw, flipped=flipped,
                              sleeves_across=(), drags=0, attempt=attempt, appearance=look)
    across: list[str] = []
    for side in ("left", "right"):
        if rng.random() < cfg.sleeve_across_probability and cloth_is_sane(
                bench.cloth_positions()):
            cur = bench.cloth_positions()
            cuff = mesh.keypoints[f"sleeve_{side}_3"]
            centre = cur[mesh.part <= 2].mean(axis=0)  # body vertices
            target = centre + rng.uniform(-0.04, 0.04, size=3) * np.array([1, 1, 0])
            lift = np.array([0.0, 0.0, 0.08])
            near = top_vertices_near(cur, cur[cuff], cfg.pin_radius_m)
            target[2] = _surface_z(cur, target, exclude=near) + cfg.release_clearance_m
            path = np.array([cur[cuff] + lift, (cur[cuff] + target) / 2 + 1.5 * lift,
                             target])
            drag_pinned(bench, near, path, cfg.drag_speed_m_s)
            across.append(side)
    drags = int(rng.integers(0, cfg.max_drags + 1))
    for _ in range(drags):
        cur = bench.cloth_positions()
        if not cloth_is_sane(cur):
            break
        v = int(rng.integers(0, mesh.num_vertices))
        v = int(top_vertices_near(cur, cur[v], cfg.pin_radius_m)[0])
        direction = rng.normal(size=2)
        direction /= np.linalg.norm(direction) + 1e-12
        shift = float(rng.uniform(*cfg.drag_shift_m))
        lift = float(rng.uniform(*cfg.drag_lift_m))
        near = top_vertices_near(cur, cur[v], cfg.pin_radius_m)
        top = cur[v] + np.array([0.0, 0.0, lift])
        end = top + np.array([direction[0] * shift, direction[1] * shift, 0.0])
        # Lower it only to just above the cloth already there: a kinematic pin pushed into
        # the cloth below would force the layers through each other.
        low = end.copy()
        low[2] = max(_surface_z(cur, end, exclude=near) + cfg.release_clearance_m,
                     end[2] - lift)
        drag_pinned(bench, near, np.array([top, end, low]), cfg.drag_speed_m_s)
    _settle(bench, cfg.settle_time_s)
    return mesh, Scenario(seed=seed, params=params, yaw_rad=yaw, flipped=flipped,
                          sleeves_across=tuple(across), drags=drags, attempt=attempt,
                          appearance=look)
