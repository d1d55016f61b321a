"""The tracker's appearance thresholds over whole scripted folds, on both renders (truth seeds,
re-seeded at each fold's start as `eval perception`'s tracking table does):

    PYTHONPATH=. .venv/bin/python docs/results/scripts/tracker_thresholds.py SEEDS [SPEC ...]

SEEDS: comma-separated fling seeds (session 19: tuned on 90000,90001,90002,90003,1,2, held out
90004,90005,3,4). SPEC: TrackerConfig fields as Python keywords, e.g. "min_seed_ncc=0.7,
min_ncc=0.8" (the defaults before session 19); none: the current defaults. Per render:
good = truth-visible (node, frame) pairs tracked within 3 px, of all truth-visible pairs;
bad = visible tracks 3 px or more off or on a hidden node, of all visible tracks; seed 0 =
seed 0's first 240 ticks (tests/test_perception_geometry.py::test_tracker_on_a_sim_fold),
90th percentile of the error. About a minute of sim per seed and render."""
import sys

import numpy as np

from topofold_perception.evaluate_graph import TrackingStats, sim_frames, track_episode
from topofold_perception.tracker import TrackerConfig
from topofold_perception.types import CameraModel
from topofold_sim.scenarios import FlingConfig
from topofold_sim.session import SessionConfig, SimSession

seeds = [int(s) for s in sys.argv[1].split(",")]
configs = {spec or "defaults": TrackerConfig(**eval(f"dict({spec})"))
           for spec in (sys.argv[2:] or [""])}
RENDERS = ("default", "cues")
folds = {(r, c): TrackingStats(errors_px=[]) for r in RENDERS for c in configs}
seed0 = {}

for render in RENDERS:
    session = SimSession(SessionConfig(fling=FlingConfig(render_cues=render == "cues")))
    camera = CameraModel.from_sim(session.cfg.sim.camera)
    try:
        for seed in [0, *seeds]:
            ticks: list = []
            sim_frames(seed, session, on_tick=ticks.append, max_ticks=240 if seed == 0 else 0)
            for name, cfg in configs.items():
                if seed == 0:
                    seed0[(render, name)] = track_episode(ticks, camera, cfg)
                else:
                    track_episode(ticks, camera, cfg, stats=folds[(render, name)])
            print(f"{render}: seed {seed}, {len(ticks)} ticks", file=sys.stderr, flush=True)
    finally:
        session.close()

print(f"{'thresholds':34s} {'render':8s} {'good':>6s} {'bad':>6s} {'mean_px':>8s} "
      f"{'p95_px':>7s} {'kept':>6s} {'seed0_p90':>9s}")
for name in configs:
    for render in RENDERS:
        s, s0 = folds[(render, name)], seed0[(render, name)]
        e = np.asarray(s.errors_px)
        good = (e < 3).sum() / s.truth_visible
        bad = ((e >= 3).sum() + s.tracked_on_hidden) / (s.kept_visible + s.tracked_on_hidden)
        print(f"{name:34s} {render:8s} {good:6.3f} {bad:6.3f} {e.mean():8.2f} "
              f"{np.percentile(e, 95):7.1f} {s.kept_visible / s.truth_visible:6.3f} "
              f"{np.percentile(s0.errors_px, 90):9.2f}")
