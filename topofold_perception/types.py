"""The perception package's internal contract (pure numpy, no ROS, no torch).

Two halves meet here: the learned half (keypoint heatmaps + multi-peak decoding, occlusion-layer
segmentation) produces a ``PerceptionOutput`` from an RGB image; the geometric half (occlusion
rules, graph assembly, template baseline, tracker) turns a ``PerceptionOutput`` plus the camera
calibration into a TopoGraph. ``PerceptionFrame`` is one labelled frame (from the perception
dataset or straight from a SimSession) used by both halves for training and evaluation.

Pixels are full-resolution image pixels (u right, v down, origin at the top-left pixel's
corner, as the sim's camera uses). Segmentation ids are ``topofold_sim.labels.LAYER_CLASSES``:
0 background, 1 sleeve, 2 body_0, 3 body_1, 4 body_2plus.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np

from msgs_json import GarmentTruth, Keypoint
from topofold_perception.peaks import HeatmapPlacement

LAYER_CLASSES: tuple[str, ...] = ("background", "sleeve", "body_0", "body_1", "body_2plus")
KEYPOINT_TYPES: tuple[str, ...] = ("vertex", "crease", "sleeve")  # one heatmap each


# The image side (pixels) the geometric half's pixel settings were chosen at: the sim camera's
# and the network's input. An image of another size scales them (:func:`pixel_scale`).
REFERENCE_IMAGE_PX = 256


def pixel_scale(width: int, height: int, reference_px: int = REFERENCE_IMAGE_PX) -> float:
    """How many pixels of a ``width`` x ``height`` image one pixel at ``reference_px`` x
    ``reference_px`` spans: sqrt(width * height) / reference_px (1 at the reference; the network
    reads every image resized to its square input, so lengths in the image scale with it).
    ``reference_px`` 0 turns scaling off (1)."""
    if reference_px <= 0:
        return 1.0
    return float(np.sqrt(float(width) * float(height)) / reference_px)


def scaled_settings(cfg, width: int, height: int, lengths: tuple[str, ...] = (),
                    odd: tuple[str, ...] = (), whole: tuple[str, ...] = (),
                    areas: tuple[str, ...] = ()):
    """A frozen settings dataclass with a ``reference_px`` field, for a ``width`` x ``height``
    image: the fields named in ``lengths`` times :func:`pixel_scale`, ``odd`` ones (window
    sides) to the nearest odd size >= 3, ``whole`` ones rounded (never below 1 where they were
    1 or more), ``areas`` times its square (at least 1); ``reference_px`` 0 on the result.
    ``cfg`` itself at the reference size, or with ``reference_px`` 0."""
    s = pixel_scale(width, height, cfg.reference_px)
    if abs(s - 1.0) < 1e-9:
        return cfg
    changes = {n: getattr(cfg, n) * s for n in lengths}
    changes |= {n: max(3, 2 * round((getattr(cfg, n) * s - 1) / 2) + 1) for n in odd}
    changes |= {n: max(min(1, getattr(cfg, n)), round(getattr(cfg, n) * s)) for n in whole}
    changes |= {n: max(1, round(getattr(cfg, n) * s * s)) for n in areas}
    return dataclasses.replace(cfg, reference_px=0, **changes)


@dataclass(frozen=True)
class CameraModel:
    """Pinhole intrinsics and the table pose in the camera (what CameraInfo + TF give).

    ``K`` [3, 3]; ``R_cam_table`` [3, 3] and ``t_cam_table`` [3]: p_cam = R p_table + t.
    """

    width: int
    height: int
    K: np.ndarray
    R_cam_table: np.ndarray
    t_cam_table: np.ndarray

    def pixel_to_table(self, uv: np.ndarray, plane_z_m: float | np.ndarray = 0.0
                       ) -> np.ndarray:
        """[N, 2] pixels -> [N, 3] table points on the plane z = plane_z_m (one height for
        all, or [N]: one per pixel)."""
        uv = np.atleast_2d(np.asarray(uv, dtype=float))
        plane_z_m = np.asarray(plane_z_m, dtype=float)
        rays_cam = np.linalg.solve(self.K, np.c_[uv, np.ones(len(uv))].T)  # [3, N]
        R, t = self.R_cam_table, self.t_cam_table
        origin = -R.T @ t  # camera centre in the table frame
        dirs = (R.T @ rays_cam).T  # [N, 3]
        s = (plane_z_m - origin[2]) / dirs[:, 2]
        return origin + dirs * s[:, None]

    def project(self, p_table: np.ndarray) -> np.ndarray:
        """[N, 3] table points -> [N, 2] pixels."""
        p = (self.R_cam_table @ np.atleast_2d(p_table).T).T + self.t_cam_table
        uvw = (self.K @ p.T).T
        return uvw[:, :2] / uvw[:, 2:3]

    @staticmethod
    def from_sim(cam) -> CameraModel:  # a topofold_sim.camera.CameraConfig
        return CameraModel(width=cam.width_px, height=cam.height_px, K=np.asarray(cam.K),
                           R_cam_table=np.asarray(cam.R_cam_table),
                           t_cam_table=np.asarray(cam.t_cam_table))


@dataclass(frozen=True)
class PerceptionOutput:
    """What the learned half gives for one image."""

    keypoints: tuple[Keypoint, ...]  # decoded peaks, full-resolution pixels, score in [0, 1]
    segmentation: np.ndarray  # [H, W] uint8 LAYER_CLASSES ids, full resolution
    heatmaps: np.ndarray | None = None  # [3, h, w] float32 at the network's resolution
    # where the heatmaps lie in the image (None: the whole frame); a crop's are offset
    heatmap_placement: HeatmapPlacement | None = None
    timings_ms: dict[str, float] = field(default_factory=dict)


@dataclass(frozen=True)
class PerceptionFrame:
    """One labelled frame: the image, its labels and the ground-truth graph."""

    rgb: np.ndarray  # [H, W, 3] uint8
    layers: np.ndarray  # [H, W] uint8 LAYER_CLASSES ids (ground truth)
    truth: GarmentTruth  # nodes carry pixel + visible
    camera: CameraModel
    seed: int
    kind: str  # the scenario ("fling", "sleeve_folded", "body_folded", "arm_in_view", ...)
    split: str = "train"

    def truth_keypoints(self) -> tuple[Keypoint, ...]:
        """The visible ground-truth nodes as keypoints (score 1)."""
        return tuple(Keypoint(type=n.type, u=float(n.pixel[0]), v=float(n.pixel[1]),
                              score=1.0, visible=True)
                     for n in self.truth.nodes if n.visible and n.pixel is not None)
