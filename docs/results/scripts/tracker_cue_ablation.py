"""The tracker from truth seeds on seed 0's first 240 ticks (the fold of
tests/test_perception_geometry.py::test_tracker_on_a_sim_fold) under each render:

    PYTHONPATH=. .venv/bin/python docs/results/scripts/tracker_cue_ablation.py MODE

MODE: default (the sim's look), cues (trim + occlusion shading), occlusion (shading only),
trim (trim only)."""
import sys
from dataclasses import replace

import numpy as np

import topofold_sim.appearance as appearance
import topofold_sim.scenarios as scenarios

mode = sys.argv[1] if len(sys.argv) > 1 else "default"
if mode not in ("default", "cues", "occlusion", "trim"):
    raise SystemExit(f"mode {mode!r}: use default, cues, occlusion or trim")


def look(rng, cues=False):
    out = appearance.sample_appearance(rng, cues=mode != "default")
    if mode == "occlusion":
        out = replace(out, band_shade=1.0, seam_shade=1.0)
    elif mode == "trim":
        out = replace(out, occlusion=0.0)
    return out


scenarios.sample_appearance = look

from tests.test_perception_geometry import CAMERA, _frames_by_kind, track_episode  # noqa: E402

ticks = []
_frames_by_kind(0, on_tick=ticks.append, max_ticks=240)
s = track_episode(ticks, CAMERA)
e = np.asarray(s.errors_px)
print(f"{mode}: median {np.median(e):.2f} px, p90 {np.percentile(e, 90):.2f}, mean "
      f"{e.mean():.2f}, kept visible {s.kept_visible / s.truth_visible:.3f}")
