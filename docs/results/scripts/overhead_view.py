"""The overhead view against the sim's own frame: a 640x480 camera with a barrel lens, 1.2 m up
and tilted 8 degrees, sees each sim frame laid flat on the table; the camera bridge's overhead
view of it (256x256 at the sim camera's scale) is compared with the sim frame pixel by pixel,
and the committed network and assembly read a graph from each.

    PYTHONPATH=. .venv/bin/python docs/results/scripts/overhead_view.py --seeds 0..5
"""

from __future__ import annotations

import argparse

import numpy as np

from tests.test_calibrate import R_CAM_TABLE, _real_camera_view
from topofold_perception.assembly import assemble_output
from topofold_perception.bridge import Calibration, OverheadView
from topofold_perception.calibrate import Rectifier
from topofold_perception.infer import Perceiver
from topofold_perception.types import CameraModel
from topofold_sim.camera import CameraConfig
from topofold_sim.session import SimSession


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", default="0..5")
    args = parser.parse_args()
    a, b = (int(v) for v in args.seeds.split(".."))
    sim = CameraModel.from_sim(CameraConfig())
    real = Calibration(640, 480, np.array([[520.0, 0, 322], [0, 515, 238], [0, 0, 1]]),
                       "plumb_bob", np.array([-0.28, 0.09, 0.0008, -0.0006, 0.0]), np.eye(3),
                       np.zeros((3, 4)), R_CAM_TABLE, -R_CAM_TABLE @ np.array([0.0, 0.15, 1.2]),
                       "webcam", OverheadView())
    rectifier = Rectifier(real)
    view = rectifier.rectified
    camera = CameraModel(view.width, view.height, view.K, view.R_cam_table, view.t_cam_table)
    perceiver = Perceiver.load("topofold_perception/weights")
    print(f"overhead view: {rectifier.outside:.0%} outside the camera's image")
    print("| seed | pixel difference median / p99 | sim frame: nodes, to truth median / max "
          "(mm) | overhead view |")
    print("| --- | --- | --- | --- |")
    session = SimSession()
    for seed in range(a, b + 1):
        session.reset(seed)
        obs = session.observe()
        published = rectifier(_real_camera_view(obs.frame.rgb, sim, real))
        difference = np.abs(published.astype(int) - obs.frame.rgb.astype(int))
        truth = np.array([n.p for n in obs.truth.nodes])
        cells = []
        for image, cam in ((obs.frame.rgb, sim), (published, camera)):
            extraction = assemble_output(perceiver.run(image), cam)
            if not extraction.ok:
                cells.append(f"failed ({extraction.failure.reason})")
                continue
            p = np.array([n.p for n in extraction.graph.nodes])
            e = 1000 * np.linalg.norm(p[:, None, :2] - truth[None, :, :2], axis=2).min(axis=1)
            cells.append(f"{len(p)}, {np.median(e):.1f} / {e.max():.1f}")
        print(f"| {seed} | {np.median(difference):.0f} / {np.percentile(difference, 99):.0f} | "
              f"{cells[0]} | {cells[1]} |", flush=True)
    session.close()


if __name__ == "__main__":
    main()
