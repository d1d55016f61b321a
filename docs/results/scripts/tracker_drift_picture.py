"""Truth (green rings) against the tracker (red dots: visible tracks) on seed 0's first 240
ticks, rendered with the render cues:

    PYTHONPATH=. .venv/bin/python docs/results/scripts/tracker_drift_picture.py OUT.png
"""
import sys

import cv2
import numpy as np

import topofold_sim.appearance as appearance
import topofold_sim.scenarios as scenarios
from topofold_perception.evaluate_graph import observed_from_truth
from topofold_perception.tracker import NodeTracker

TICKS = (25, 31, 34, 40, 60, 120)


def cued(rng, cues=False):
    return appearance.sample_appearance(rng, cues=True)


def main(out: str) -> None:
    scenarios.sample_appearance = cued
    from tests.test_perception_geometry import CAMERA, _frames_by_kind

    ticks = []
    _frames_by_kind(0, on_tick=ticks.append, max_ticks=240)
    tracker = NodeTracker(CAMERA)
    tracker.seed(observed_from_truth(ticks[0].truth), ticks[0].rgb)
    shots = []
    for k, f in enumerate(ticks[1:], start=1):
        tracks = tracker.update(f.rgb, stamp_ns=f.truth.stamp_ns)
        if k not in TICKS:
            continue
        img = cv2.resize(f.rgb.copy(), (512, 512), interpolation=cv2.INTER_NEAREST)
        truth = {n.id: n for n in f.truth.nodes}
        for t in tracks.tracks:
            n = truth.get(t.node_id)
            if n is None or n.pixel is None:
                continue
            p = tuple(int(2 * v) for v in n.pixel)
            q = tuple(int(2 * v) for v in t.pixel)
            cv2.circle(img, p, 4, (0, 255, 0), 1)
            if t.visible:
                cv2.circle(img, q, 3, (255, 0, 0), -1)
                cv2.line(img, p, q, (255, 255, 0), 1)
            cv2.putText(img, str(t.node_id), (p[0] + 4, p[1] - 4), 0, 0.35, (255, 255, 255), 1)
        cv2.putText(img, f"tick {k}", (8, 20), 0, 0.6, (255, 255, 255), 1)
        shots.append(img)
    grid = np.concatenate([np.concatenate(shots[:3], 1), np.concatenate(shots[3:], 1)], 0)
    cv2.imwrite(out, cv2.cvtColor(grid, cv2.COLOR_RGB2BGR))


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else "tracker_drift.png")
