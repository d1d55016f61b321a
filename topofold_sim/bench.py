"""``topofold bench sim``: real-time factor of the full bench and of its parts.

The scene is the one a fold runs in: the flung jacket (~550 cloth nodes, self-collision), the
Panda moving over it (in the camera's view, so the arm is drawn anew every frame), one 256x256
camera frame, its labels and the ground-truth graph per 1/30 s control period. Times are
wall-clock, measured in this run; the RTF is simulated time over wall time (1.0 = real time).
"""

from __future__ import annotations

import math
import time

import numpy as np

from topofold.measure import Report, percentiles
from topofold_sim import panda
from topofold_sim.scenarios import FlingConfig
from topofold_sim.session import SessionConfig, SimSession

# A pose with the hand over the garment, in the camera's view.
REACH_Q_RAD = (0.0, 0.3, 0.0, -2.0, 0.0, 2.3, math.pi / 4)


def bench_sim(ticks: int = 60, seed: int = 0) -> Report:
    """Time ``ticks`` control periods of the full scene and its parts."""
    session = SimSession(SessionConfig(fling=FlingConfig(max_drags=0,
                                                         sleeve_across_probability=0.0)))
    try:
        session.reset(seed)
        bench = session.bench
        bench.arm.reset(np.array(REACH_Q_RAD))
        arm_pixels = int((bench.render().segmentation == bench.arm.body).sum())
        period_s = 1.0 / session.cfg.sim.control_hz
        parts: dict[str, list[float]] = {"physics": [], "raster": [], "render": [],
                                         "labels": [], "truth": []}
        total_ms: list[float] = []
        rng = np.random.default_rng(seed)
        for _ in range(ticks):
            qd = rng.normal(scale=0.05, size=panda.NUM_JOINTS)
            t0 = time.perf_counter()
            session.step(qd, False)
            t1 = time.perf_counter()
            frame = session.observe(render=True).frame
            t2 = time.perf_counter()
            parts["physics"].append((t1 - t0) * 1e3)
            for name, ms in session.last_observe_ms.items():
                parts[name].append(ms)
            total_ms.append((t2 - t0) * 1e3)
        del frame
    finally:
        session.close()
    report = Report(command=f"topofold bench sim --ticks {ticks} --seed {seed}")
    substeps = session.cfg.sim.substeps
    mean_total = float(np.mean(total_ms))
    report.figure("rtf", period_s * 1e3 / mean_total)
    report.figure("rtf_physics_only", period_s * 1e3 / float(np.mean(parts["physics"])))
    report.figure("physics_step_ms_mean", float(np.mean(parts["physics"])) / substeps)
    report.figure("cloth_nodes", 0 if session.mesh is None else session.mesh.num_vertices)
    report.figure("arm_pixels_in_view", arm_pixels)
    for name, samples in (("tick", total_ms), *parts.items()):
        for k, v in percentiles(samples, name, "ms").items():
            report.figure(k, v)
    table = report.table("one 1/30 s control period", ["part", "ms_mean", "ms_p95",
                                                        "share_of_tick"])
    labels = {"physics": f"physics ({substeps} cloth substeps, arm)",
              "raster": "cloth rasterisation (shared)", "render": "image: arm + cloth shading",
              "labels": "layer labels + visibility", "truth": "truth graph + metrics"}
    for name, samples in parts.items():
        table.add(part=labels[name], ms_mean=float(np.mean(samples)),
                  ms_p95=float(np.percentile(samples, 95)),
                  share_of_tick=float(np.mean(samples)) / mean_total)
    table.add(part="total", ms_mean=mean_total, ms_p95=float(np.percentile(total_ms, 95)),
              share_of_tick=1.0)
    return report
