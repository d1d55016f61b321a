"""The Jacobian control law (pure): v_r = k_v (J_fᵀ W J_f)^† J_fᵀ W ds_f, with a fallback.

``ds_f`` [3K] is the feature nodes' wanted displacement this period (the trajectory's next
point minus where the nodes are now: feed-forward plus correction), J_f [3K, 3] the deformation
Jacobian (feature positions at t+1 with respect to the grasp position). When J_f is missing or
ill-conditioned the grasp point follows its own planned path instead, and the mode says so.

W weights the feature nodes' rows: 1 for the grasped node, ``feature_weight`` for the others.
``feature_weight = 1`` is the paper's unweighted law. Measured here (sim, finite-difference
J_f, seed 0 sleeve folds): unweighted, the least-squares solution lifts the gripper well above
its path to drag the hanging middle of the sleeve onto a rigid arc it cannot follow, and the
fold lands worse (middle nodes 3.5-4.4 cm from their targets, against 1.1-1.4 cm with the
grasp point on its own path); the default keeps the grasped node dominant.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from msgs_json.types import ControlMode


@dataclass(frozen=True)
class LawConfig:
    k_v: float = 1.0
    feature_weight: float = 0.3  # rows of the feature nodes other than the grasped one
    max_condition: float = 1e3  # J_f above this: fallback
    max_speed_m_s: float = 0.25


@dataclass(frozen=True)
class LawOutput:
    v_grasp: np.ndarray  # [3] m/s, table frame
    mode: ControlMode
    condition_number: float


def jacobian_velocity(jac: np.ndarray | None, ds_f: np.ndarray, grasp_ds: np.ndarray, dt: float,
                      cfg: LawConfig, grasped_row: int | None = None) -> LawOutput:
    """Grasp velocity from the wanted feature displacement ``ds_f`` [3K] over ``dt``; the
    fallback uses the grasp point's own wanted displacement ``grasp_ds`` [3];
    ``grasped_row`` is the grasped node's index among the feature nodes (None: not one)."""
    cond = float("inf")
    mode: ControlMode = "fallback"
    v = np.asarray(grasp_ds, dtype=float) / dt
    if jac is not None and jac.shape == (ds_f.size, 3) and np.all(np.isfinite(jac)):
        w = np.full(ds_f.size, cfg.feature_weight)
        if grasped_row is not None:
            w[3 * grasped_row:3 * grasped_row + 3] = 1.0
        jw = jac * w[:, None]
        jtj = jac.T @ jw
        sv = np.linalg.svd(np.sqrt(w)[:, None] * jac, compute_uv=False)
        cond = float(sv[0] / sv[-1]) if sv[-1] > 1e-12 else float("inf")
        if cond <= cfg.max_condition:
            v = cfg.k_v * (np.linalg.pinv(jtj) @ jw.T @ ds_f) / dt
            mode = "jacobian"
    if not np.all(np.isfinite(v)):
        v, mode = np.zeros(3), "hold"
    speed = float(np.linalg.norm(v))
    if speed > cfg.max_speed_m_s:
        v = v * (cfg.max_speed_m_s / speed)
    return LawOutput(v_grasp=v, mode=mode, condition_number=cond)
