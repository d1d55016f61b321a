"""The simulator's own response to a small gripper displacement: a finite-difference
deformation Jacobian (no learned model), for the controller before the dynamics model exists and
as the reference the model's autograd Jacobian is checked against."""

from __future__ import annotations

import numpy as np

from topofold_sim.scene import Bench


def finite_difference_jacobian(bench: Bench, vertices: np.ndarray, delta_m: float = 0.004,
                               central: bool = False) -> np.ndarray | None:
    """J [3K, 3]: d(positions of ``vertices`` after one control period) / d(grasp position),
    by differences of forked cloth states whose grasped vertices are moved by delta along x, y,
    z (forward differences against the unmoved fork, or central ones: twice the cost). None
    when nothing is grasped."""
    if bench.cloth is None or not bench.grasp.closed:
        return None
    solver = bench.cloth.solver
    pinned = bench.grasp.pinned
    held = solver.x[pinned].copy()
    period = bench.cfg.physics_dt_s * bench.cfg.substeps
    vertices = np.asarray(vertices, dtype=np.int64)

    def moved(shift: np.ndarray) -> np.ndarray:
        probe = solver.fork()
        probe.pin(pinned, held + shift)
        probe.step(period, bench.cfg.substeps)
        return probe.x[vertices]

    base = None if central else moved(np.zeros(3))
    cols = []
    for axis in range(3):
        e = np.zeros(3)
        e[axis] = delta_m
        if central:
            cols.append(((moved(e) - moved(-e)) / (2.0 * delta_m)).ravel())
        else:
            cols.append(((moved(e) - base) / delta_m).ravel())
    return np.stack(cols, axis=1)
