"""Top-down crops: the network's second look, at the garment alone.

ViTPose, the paper's keypoint model, is a top-down estimator: it sees a crop around its
subject, not the whole frame. Here the jacket covers a third to a half of the overhead
camera's width (its mask's larger side is 84-242 px of 256, median 133, over 218 frames of
the perception dataset), so at the network's
input most tokens see the table. The crop model runs the network twice: once on the whole
frame, whose layer image gives the garment's box (:func:`garment_box`), then on that box
resampled to the network's input size; its keypoints are mapped back to the frame and its
layer scores pasted back into the box (background outside it). A folded jacket, where the
creases and stacked layers are, is the smallest and gains the most (a zoom of about 2x).

The resampling is one ``torch.nn.functional.grid_sample`` in both directions, the same
function in training (:func:`crop_batch` on augmented frames) and at run time. Coordinates
are continuous image pixels with the origin at the top-left corner (pixel centres at +0.5),
as everywhere in this package.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
import torch
from torch.nn import functional

from topofold_perception.peaks import HeatmapPlacement


@dataclass(frozen=True)
class CropConfig:
    """How the garment's box is drawn around its mask (fractions of the mask's larger side,
    or of the image's side)."""

    margin: float = 0.08  # added on every side, of the mask's larger side
    min_side_frac: float = 0.3  # the box's least side, of the image's (zoom at most 1/0.3)
    max_side_frac: float = 1.1  # and its largest
    min_component_frac: float = 0.05  # mask blobs smaller than this of the largest: noise

    def __post_init__(self) -> None:
        if not 0 <= self.margin < 1:
            raise ValueError(f"crop margin {self.margin} must lie in [0, 1)")
        if not 0 < self.min_side_frac <= self.max_side_frac:
            raise ValueError(f"crop sides: 0 < min_side_frac ({self.min_side_frac}) <= "
                             f"max_side_frac ({self.max_side_frac}) is needed")
        if not 0 <= self.min_component_frac < 1:
            raise ValueError("min_component_frac must lie in [0, 1)")

    def as_dict(self) -> dict:
        return asdict(self)

    @staticmethod
    def from_dict(d: dict) -> CropConfig:
        return CropConfig(**d)


@dataclass(frozen=True)
class CropBox:
    """A square of ``side`` image pixels whose top-left corner is (u0, v0); the crop is it
    resampled to ``out_px`` x ``out_px``."""

    u0: float
    v0: float
    side: float

    @staticmethod
    def whole(size_px: int) -> CropBox:
        return CropBox(0.0, 0.0, float(size_px))

    def to_image(self, u_c: np.ndarray | float, v_c: np.ndarray | float, out_px: int
                 ) -> tuple[np.ndarray, np.ndarray]:
        """Crop pixels -> image pixels."""
        k = self.side / out_px
        return self.u0 + np.asarray(u_c) * k, self.v0 + np.asarray(v_c) * k

    def to_crop(self, u: np.ndarray | float, v: np.ndarray | float, out_px: int
                ) -> tuple[np.ndarray, np.ndarray]:
        """Image pixels -> crop pixels."""
        k = out_px / self.side
        return (np.asarray(u) - self.u0) * k, (np.asarray(v) - self.v0) * k


def garment_box(mask: np.ndarray, cfg: CropConfig) -> CropBox | None:
    """The square box around the garment pixels of ``mask`` [S, S] (bool): the bounding box
    of its blobs of at least ``min_component_frac`` of the largest (a few stray pixels do not
    stretch it), centred, its larger side grown by ``margin`` on each side and held within
    [min_side_frac, max_side_frac] of S. None when the mask is empty."""
    import cv2

    m = np.asarray(mask, dtype=np.uint8)
    if m.ndim != 2 or m.shape[0] != m.shape[1]:
        raise ValueError(f"garment mask must be a square 2-D array, got shape {m.shape}")
    if not m.any():
        return None
    n, _, stats, _ = cv2.connectedComponentsWithStats(m, connectivity=8)
    areas = stats[1:, cv2.CC_STAT_AREA]
    keep = np.flatnonzero(areas >= cfg.min_component_frac * areas.max()) + 1
    x0 = stats[keep, cv2.CC_STAT_LEFT].min()
    y0 = stats[keep, cv2.CC_STAT_TOP].min()
    x1 = (stats[keep, cv2.CC_STAT_LEFT] + stats[keep, cv2.CC_STAT_WIDTH]).max()
    y1 = (stats[keep, cv2.CC_STAT_TOP] + stats[keep, cv2.CC_STAT_HEIGHT]).max()
    size = m.shape[0]
    side = max(x1 - x0, y1 - y0) * (1 + 2 * cfg.margin)
    side = float(np.clip(side, cfg.min_side_frac * size, cfg.max_side_frac * size))
    cu, cv = (x0 + x1) / 2, (y0 + y1) / 2
    return CropBox(float(cu - side / 2), float(cv - side / 2), side)


def jitter_box(box: CropBox, rng: np.random.Generator, shift: float, scale: float
               ) -> CropBox:
    """``box`` moved by up to ``shift`` of its side each way and its side scaled by a factor
    in [1 - scale, 1 + scale] (about its centre): training crops are not all drawn exactly
    as the run-time box is."""
    f = float(rng.uniform(1 - scale, 1 + scale))
    du, dv = rng.uniform(-shift, shift, 2) * box.side
    side = box.side * f
    cu, cv = box.u0 + box.side / 2 + du, box.v0 + box.side / 2 + dv
    return CropBox(float(cu - side / 2), float(cv - side / 2), float(side))


def _grid(boxes: list[CropBox], out_px: int, in_px: int) -> torch.Tensor:
    """grid_sample's grid [B, out, out, 2] reading each box of an in_px image into out_px."""
    c = (torch.arange(out_px, dtype=torch.float32) + 0.5) / out_px  # crop pixel centres, 0..1
    rows = []
    for b in boxes:
        u = (b.u0 + c * b.side) / in_px * 2 - 1
        v = (b.v0 + c * b.side) / in_px * 2 - 1
        rows.append(torch.stack([u[None, :].expand(out_px, -1),
                                 v[:, None].expand(-1, out_px)], -1))
    return torch.stack(rows)


def crop_batch(x: torch.Tensor, boxes: list[CropBox], out_px: int | None = None,
               mode: str = "bilinear") -> torch.Tensor:
    """The boxes of ``x`` [B, C, S, S] resampled to [B, C, out, out] (default out = S).
    Outside the image the border is repeated (the table goes on); ``mode`` "nearest" for
    label images (given as float)."""
    out_px = out_px or x.shape[-1]
    grid = _grid(boxes, out_px, x.shape[-1]).to(x.dtype)
    return functional.grid_sample(x, grid, mode=mode, padding_mode="border",
                                  align_corners=False)


def crop_labels(layers: torch.Tensor, boxes: list[CropBox], out_px: int | None = None
                ) -> torch.Tensor:
    """Label images [B, S, S] (long) cropped as :func:`crop_batch`, nearest; background (0)
    outside the image."""
    out_px = out_px or layers.shape[-1]
    grid = _grid(boxes, out_px, layers.shape[-1])
    out = functional.grid_sample(layers[:, None].float(), grid, mode="nearest",
                                 padding_mode="zeros", align_corners=False)
    return out[:, 0].round().long()


def paste_scores(scores: torch.Tensor, boxes: list[CropBox], size_px: int,
                 background: int = 0, low: float = -80.0) -> torch.Tensor:
    """Per-class scores [B, K, h, w] of crops drawn from ``boxes`` placed back into the
    frame: [B, K, size, size], bilinear inside each box; outside it class ``background``
    scores 0 and every other class ``low``."""
    c = (torch.arange(size_px, dtype=torch.float32) + 0.5)  # frame pixel centres
    grids, inside = [], []
    for b in boxes:
        u = (c - b.u0) / b.side  # 0..1 inside the box
        v = (c - b.v0) / b.side
        grids.append(torch.stack([(u * 2 - 1)[None, :].expand(size_px, -1),
                                  (v * 2 - 1)[:, None].expand(-1, size_px)], -1))
        iu, iv = (u >= 0) & (u < 1), (v >= 0) & (v < 1)
        inside.append(iv[:, None] & iu[None, :])
    out = functional.grid_sample(scores, torch.stack(grids).to(scores.dtype), mode="bilinear",
                                 padding_mode="border", align_corners=False)
    fill = torch.full((scores.shape[1],), low, dtype=scores.dtype)
    fill[background] = 0.0
    mask = torch.stack(inside)[:, None]
    return torch.where(mask, out, fill.view(1, -1, 1, 1))


@torch.no_grad()
def predict_with_crops(model: torch.nn.Module, x: torch.Tensor, tta: str = "none",
                       crop: CropConfig | None = None
                       ) -> tuple[torch.Tensor, torch.Tensor, list[CropBox]]:
    """The network's outputs for frames ``x`` [B, 3, S, S] in [0, 1]: heatmap probabilities
    [B, 3, h, w] (of the crop where there is one), layer scores [B, 5, h', w'] covering the
    frame (the network's own, at S/4, without ``crop``; pasted back at S with it: upsample
    them to the size wanted), and the box each heatmap was read from (the whole frame
    without ``crop``, or where the first pass finds no garment). With ``crop``: a first pass
    on the frames, whose layer image gives each garment's box (:func:`garment_box`), and a
    second on the crops."""
    from topofold_perception.models import predict_averaged

    size = x.shape[-1]
    heat, scores = predict_averaged(model, x, tta)
    if crop is None:
        return heat, scores, [CropBox.whole(size)] * len(x)
    first = functional.interpolate(scores, size=(size, size), mode="bilinear",
                                   align_corners=False).argmax(1).numpy() > 0
    boxes = [garment_box(m, crop) or CropBox.whole(size) for m in first]
    heat, scores = predict_averaged(model, crop_batch(x, boxes), tta)
    return heat, paste_scores(scores, boxes, size), boxes


def box_placement(box: CropBox, heat_px: int) -> HeatmapPlacement:
    """Where a heatmap [heat_px, heat_px] of the crop ``box`` lies in the frame the box was
    drawn in (the network's input frame)."""
    k = box.side / heat_px
    return HeatmapPlacement(box.u0, box.v0, k, k)
