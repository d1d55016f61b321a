"""Feature-node trajectories of one fold and their slip refinement (pure).

A fold turns the feature nodes about the crease axis (point c, unit direction u oriented so
that the folded side rises). With the node's radial vector r = p - c - ((p - c)·u) u, its angle
θ above the table and radius ρ = |r|:

- **lift**, τ ∈ [0, 1]: ``s_f(τ) = c + a + ρ (cos θ(τ) n + sin θ(τ) z)``, θ(τ) = θ_top τ
  (θ_top = 90°: the lifted part hangs from the grasp, the garment an L seen from the side);
- **place**, τ ∈ [0, 1]: ``s_pf(τ) = s_f(1) + τ (T - s_f(1))``: straight lines to the targets T
  (``place_path="line"``, the paper's), or (``place_path="arc"``) the rest of each node's circle
  about the crease: its cylindrical coordinates (along, ρ, θ) go linearly from s_f(1) to the
  target's, so every node keeps its distance from the crease and is laid down from above.

Why the arc is offered (measured in the sim, ground-truth graph, finite-difference J_f): from
the top of the L the straight line lowers the grasp towards the crease, the hanging fabric
lands bunched, and once released it slides back towards the crease: seed 0's right sleeve was
placed within 2.5 cm but settled 7-15 cm away (cuff still creeping after 4 s); the same fold
with the nodes on their circles to the end settled within 2 cm (1.6-1.9 cm).

Slip refinement (our reading of the paper's s_f(τ) with τ_0 and s_pf(τ) with τ_1; the paper's
text is not available here, so this is the reconstruction, with its properties tested): when
the tracked nodes Ŝ leave the plan at τ_0 during the lift, each node's remaining arc restarts
from where it is, θ_k(τ) = θ̂_k + (θ_top - θ̂_k)(τ - τ_0)/(1 - τ_0) at its observed radius;
during the place at τ_1, ``s_pf(τ) = Ŝ(τ_1) + (τ - τ_1)/(1 - τ_1) (T - Ŝ(τ_1))`` (on the arc the
same interpolation in cylindrical coordinates, from Ŝ(τ_1)'s to T's). With no slip
both equal the initial trajectory; both are continuous at τ_0, τ_1 (they start at Ŝ); as
τ_0, τ_1 → 1 they hold the observed positions (no time left to move).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from topofold_control.planner import Crease

THETA_TOP_RAD = math.pi / 2
PLACE_PATHS = ("line", "arc")
_EPS_TAU = 1e-6
_LENGTH_SAMPLES = 24  # points along a place arc when its length is measured


@dataclass(frozen=True)
class Arc:
    """Cylindrical coordinates of points about the crease axis."""

    centre: np.ndarray  # [3] a point on the axis
    axis: np.ndarray  # [3] unit, oriented so the folded side rises
    normal: np.ndarray  # [3] unit, horizontal, from the axis towards the folded side

    @classmethod
    def about(cls, crease: Crease, folded_point: np.ndarray) -> Arc:
        c = np.asarray(crease.point, dtype=float).copy()
        c[2] = 0.0
        n = crease.normal()
        if crease.signed_distance(folded_point)[0] < 0:
            n = -n
        # u = n x z, so that (u x n) = z: turning about u by a positive angle raises n.
        return cls(centre=c, axis=np.cross(n, [0.0, 0.0, 1.0]), normal=n)

    def coords(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(along [K], radius [K], angle [K]) of points [K, 3]; angle in (-π/2, 3π/2], so
        that a point folded over (near π) never wraps round to -π."""
        rel = np.atleast_2d(p) - self.centre
        along = rel @ self.axis
        radial = rel - along[:, None] * self.axis
        x = radial @ self.normal
        z = radial[:, 2]
        angle = np.arctan2(z, x)
        angle = np.where(angle <= -math.pi / 2, angle + 2 * math.pi, angle)
        return along, np.hypot(x, z), angle

    def point(self, along: np.ndarray, radius: np.ndarray, angle: np.ndarray) -> np.ndarray:
        z = np.array([0.0, 0.0, 1.0])
        return (self.centre + along[:, None] * self.axis
                + (radius * np.cos(angle))[:, None] * self.normal
                + (radius * np.sin(angle))[:, None] * z)


class FoldTrajectory:
    """The lift arc and place lines of the feature nodes, refined on slip."""

    def __init__(self, crease: Crease, start: np.ndarray, targets: np.ndarray,
                 theta_top: float = THETA_TOP_RAD, place_path: str = "line",
                 held: np.ndarray | None = None) -> None:
        """``held`` [K] bool: nodes an earlier part of the fold already placed; they are
        held where they are during the lift and go on straight lines to their targets during
        the place (so, at their targets, they stay there)."""
        if place_path not in PLACE_PATHS:
            raise ValueError(f"place_path {place_path!r}: use one of {PLACE_PATHS}")
        start = np.atleast_2d(np.asarray(start, dtype=float))
        self.targets = np.atleast_2d(np.asarray(targets, dtype=float))
        self.held = np.zeros(len(start), bool) if held is None else np.asarray(held, bool)
        if self.held.shape != (len(start),) or self.held.all():
            raise ValueError("held: one flag per node, and at least one node not held")
        moving = start[~self.held]
        self.arc = Arc.about(crease, moving[np.argmax(np.abs(crease.signed_distance(moving)))])
        self._held_from = start[self.held].copy()
        self.theta_top = theta_top
        self.place_path = place_path
        self._target_coords = self.arc.coords(self.targets)
        along, radius, angle = self.arc.coords(start)
        self._along, self._radius = along, radius
        self._angle0 = angle  # ~0 on the table
        self._tau0 = 0.0
        self._angle_from = angle.copy()
        self._place_from: np.ndarray | None = None
        self._tau1 = 0.0
        self._lengths: tuple[float, float] | None = None

    # -- lift --------------------------------------------------------------------------
    def lift(self, tau: float) -> np.ndarray:
        """s_f(τ) [K, 3] for τ in [0, 1]."""
        tau = float(np.clip(tau, 0.0, 1.0))
        if self._tau0 >= 1.0 - _EPS_TAU:
            frac = 0.0
        else:
            frac = float(np.clip((tau - self._tau0) / (1.0 - self._tau0), 0.0, 1.0))
        angle = self._angle_from + (self.theta_top - self._angle_from) * frac
        out = self.arc.point(self._along, self._radius, angle)
        out[self.held] = self._held_from
        return out

    def refine_lift(self, tau0: float, observed: np.ndarray) -> None:
        """Restart the remaining arc of every node from its observed position at τ_0."""
        observed = np.atleast_2d(np.asarray(observed, dtype=float))
        along, radius, angle = self.arc.coords(observed)
        self._tau0 = float(np.clip(tau0, 0.0, 1.0))
        self._along, self._radius, self._angle_from = along, radius, angle
        self._held_from = observed[self.held].copy()
        self._lengths = None

    # -- place -------------------------------------------------------------------------
    def place(self, tau: float) -> np.ndarray:
        """s_pf(τ) [K, 3] for τ in [0, 1]."""
        tau = float(np.clip(tau, 0.0, 1.0))
        start = self.lift(1.0) if self._place_from is None else self._place_from
        if self._place_from is None:
            frac = tau
        elif self._tau1 >= 1.0 - _EPS_TAU:
            return start.copy()
        else:
            frac = max(tau - self._tau1, 0.0) / (1.0 - self._tau1)
        return self._place_from_to(start, frac)

    def _place_from_to(self, start: np.ndarray, frac: float) -> np.ndarray:
        line = start + frac * (self.targets - start)
        if self.place_path == "line":
            return line
        if frac >= 1.0:
            return self.targets.copy()
        a0, r0, t0 = self.arc.coords(start)
        a1, r1, t1 = self._target_coords
        out = self.arc.point(a0 + frac * (a1 - a0), r0 + frac * (r1 - r0),
                             t0 + frac * (t1 - t0))
        out[self.held] = line[self.held]
        return out

    def refine_place(self, tau1: float, observed: np.ndarray) -> None:
        """Paths (lines, or arcs in cylindrical coordinates) from the observed positions at
        τ_1 to the targets."""
        self._tau1 = float(np.clip(tau1, 0.0, 1.0))
        self._place_from = np.atleast_2d(np.asarray(observed, dtype=float)).copy()

    def path_length_m(self) -> tuple[float, float]:
        """(lift, place) path length of the farthest-travelling node (m); the controller asks
        every tick, so it is kept until a lift refinement changes the radii."""
        if self._lengths is None:
            self._lengths = self._path_lengths()
        return self._lengths

    def _path_lengths(self) -> tuple[float, float]:
        moving = ~self.held
        lift = float((self._radius * np.abs(self.theta_top - self._angle0))[moving].max())
        top = self.lift(1.0)
        pts = np.stack([self._place_from_to(top, t)
                        for t in np.linspace(0.0, 1.0, _LENGTH_SAMPLES)])
        place = float(np.linalg.norm(np.diff(pts, axis=0), axis=2).sum(axis=0)[moving].max())
        return lift, place
