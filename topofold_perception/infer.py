"""The learned half at run time: one RGB image -> decoded keypoints, the layer image, heatmaps.

    perceiver = Perceiver.load()            # the committed weights
    out = perceiver.run(rgb)                # rgb [H, W, 3] uint8 -> PerceptionOutput

Keypoints are in full-resolution image pixels (u right, v down, origin at the top-left corner);
an image of another size than the network's input is resized to it and the keypoints scaled
back. The segmentation is the argmax of the layer logits upsampled (bilinear) to H x W.
Weights trained on crops (``crop`` stored with them) run top-down: a first pass on the frame
finds the garment's box, a second reads the box (:mod:`topofold_perception.crop`).
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import torch
from torch.nn import functional

from msgs_json import Keypoint
from topofold_perception.crop import CropConfig, box_placement, predict_with_crops
from topofold_perception.models import TTA_FLIPS, PerceptionNet, from_checkpoint
from topofold_perception.peaks import HeatmapPlacement, PeakConfig, decode_peaks
from topofold_perception.types import KEYPOINT_TYPES, PerceptionOutput

WEIGHTS_DIR = Path(__file__).resolve().parent / "weights"
WEIGHTS_FILE = "perception.pt"


def decode_keypoints(heatmaps: np.ndarray, placement: HeatmapPlacement,
                     peaks_by_type: dict[str, PeakConfig]) -> tuple[Keypoint, ...]:
    """The keypoints of heatmaps [3, h, w] (``KEYPOINT_TYPES`` order) lying in the image at
    ``placement``, each type decoded with its ``peaks_by_type`` setting: image pixels, the
    peak's value (clipped to [0, 1]) as the score."""
    return tuple(Keypoint(type=kind, u=float(u), v=float(v),
                          score=float(min(max(peak.value, 0.0), 1.0)), visible=True)
                 for k, kind in enumerate(KEYPOINT_TYPES)
                 for peak in decode_peaks(heatmaps[k], peaks_by_type[kind])
                 for u, v in [placement.to_image(peak.x, peak.y)])


class PerceptionInputError(ValueError):
    """An image the networks cannot take (wrong shape, dtype or size)."""


def check_image(rgb: np.ndarray) -> np.ndarray:
    """``rgb`` as a contiguous [H, W, 3] uint8 array, or PerceptionInputError saying why."""
    arr = np.asarray(rgb)
    if arr.ndim != 3 or arr.shape[2] != 3:
        raise PerceptionInputError(f"expected an [H, W, 3] RGB image, got shape {arr.shape}")
    if arr.shape[0] < 16 or arr.shape[1] < 16:
        raise PerceptionInputError(f"image {arr.shape[1]}x{arr.shape[0]} is too small "
                                   "(at least 16x16)")
    if arr.dtype != np.uint8:
        raise PerceptionInputError(f"expected uint8 RGB (rgb8), got dtype {arr.dtype}")
    return np.ascontiguousarray(arr)


class Perceiver:
    """The keypoint + segmentation network with its peak decoder (one for every node type,
    or one per type: ``peaks`` {type: PeakConfig}, every type of ``KEYPOINT_TYPES``), its
    test-time augmentation ``tta`` (a key of ``TTA_FLIPS``: outputs averaged over flips) and
    its ``crop`` (None: one pass on the whole frame)."""

    def __init__(self, model: PerceptionNet,
                 peaks: PeakConfig | dict[str, PeakConfig] | None = None,
                 threads: int | None = None, tta: str = "none",
                 crop: CropConfig | None = None) -> None:
        if tta not in TTA_FLIPS:
            raise ValueError(f"test-time augmentation {tta!r}: use one of {sorted(TTA_FLIPS)}")
        self.tta = tta
        self.crop = crop
        self.model = model.eval()
        if isinstance(peaks, dict):
            missing = set(KEYPOINT_TYPES) - set(peaks)
            if missing:
                raise ValueError(f"no peak decoder for node types {sorted(missing)}")
            self.peaks_by_type = {k: peaks[k] for k in KEYPOINT_TYPES}
        else:
            self.peaks_by_type = dict.fromkeys(KEYPOINT_TYPES, peaks or PeakConfig())
        if threads is not None:
            torch.set_num_threads(threads)

    @staticmethod
    def load(weights_dir: Path | None = None,
             peaks: PeakConfig | dict[str, PeakConfig] | None = None,
             threads: int | None = None, tta: str | None = None) -> Perceiver:
        """The network from ``weights_dir/perception.pt`` (default: the committed weights);
        the decoder settings, test-time augmentation and crop stored with it (per type where
        it has them; a checkpoint without ``tta`` runs one pass, one without ``crop`` reads
        the whole frame) unless ``peaks`` / ``tta`` are given."""
        path = Path(weights_dir or WEIGHTS_DIR) / WEIGHTS_FILE
        if not path.is_file():
            raise FileNotFoundError(f"no perception weights at {path}; train them with "
                                    "`topofold train perception --data DIR`")
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
        extra = ckpt.get("extra", {})
        if peaks is None and extra.get("peaks_by_type"):
            peaks = {k: PeakConfig(**v) for k, v in extra["peaks_by_type"].items()}
        elif peaks is None and extra.get("peaks"):
            peaks = PeakConfig(**extra["peaks"])
        crop = CropConfig.from_dict(extra["crop"]) if extra.get("crop") else None
        return Perceiver(from_checkpoint(ckpt), peaks, threads,
                         tta if tta is not None else extra.get("tta", "none"), crop)

    @property
    def image_px(self) -> int:
        return self.model.cfg.image_px

    @torch.no_grad()
    def forward(self, rgb: np.ndarray) -> tuple[np.ndarray, np.ndarray, HeatmapPlacement]:
        """(heatmaps [3, S/r, S/r] in [0, 1] (r: the model's ``heatmap_stride``), layer
        logits [5, H, W], where the heatmaps lie in the image) for one image."""
        arr = check_image(rgb)
        h, w = arr.shape[:2]
        x = torch.from_numpy(arr).permute(2, 0, 1)[None].float() / 255.0
        size = self.image_px
        if (h, w) != (size, size):
            x = functional.interpolate(x, size=(size, size), mode="bilinear",
                                       antialias=True, align_corners=False)
        heat, layers, boxes = predict_with_crops(self.model, x, self.tta, self.crop)
        layers = functional.interpolate(layers, size=(h, w), mode="bilinear", align_corners=False)
        placement = box_placement(boxes[0], heat.shape[-1]).scaled(w / size, h / size)
        return heat[0].numpy(), layers[0].numpy(), placement

    def run(self, rgb: np.ndarray) -> PerceptionOutput:
        """Keypoints (full-resolution pixels), segmentation [H, W] uint8, heatmaps (with
        where they lie in the image), timings."""
        t0 = time.perf_counter()
        heat, logits, placement = self.forward(rgb)
        t1 = time.perf_counter()
        keypoints = decode_keypoints(heat, placement, self.peaks_by_type)
        t2 = time.perf_counter()
        segmentation = logits.argmax(axis=0).astype(np.uint8)
        t3 = time.perf_counter()
        return PerceptionOutput(keypoints=keypoints, segmentation=segmentation,
                                heatmaps=heat.astype(np.float32),
                                heatmap_placement=placement,
                                timings_ms={"network": (t1 - t0) * 1e3,
                                            "peaks": (t2 - t1) * 1e3,
                                            "segmentation": (t3 - t2) * 1e3,
                                            "total": (t3 - t0) * 1e3})
