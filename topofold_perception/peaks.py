"""Multi-peak decoding of a keypoint heatmap, as the paper gives it.

Repeat: take the heatmap's maximum h_max at p_max; if it is not above ``threshold``, stop;
otherwise keep p_max as a keypoint and subtract the mask m_ij = h_max * exp(-k_h * |p_max - p_ij|)
from every pixel p_ij. Distances are in heatmap pixels, so ``k_h`` is per heatmap pixel.

Two additions, neither of which changes which peaks are found: ``max_peaks`` bounds the loop (a
guard against a pathological ``k_h``; the paper's loop ends by itself because the mask removes
h_max at p_max), and ``refine`` reports each kept peak at the centroid of the *original*
heatmap over its 3x3 neighbourhood (sub-pixel position; the mask is still centred on the grid
maximum, exactly as above).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class PeakConfig:
    """``threshold`` on heatmap values in [0, 1]; ``k_h`` per heatmap pixel."""

    threshold: float = 0.3
    k_h: float = 0.6
    max_peaks: int = 64
    refine: bool = True

    def __post_init__(self) -> None:
        if not 0.0 < self.threshold < 1.0:
            raise ValueError(f"threshold {self.threshold} must lie in (0, 1)")
        if self.k_h <= 0.0:
            raise ValueError(f"k_h {self.k_h} must be positive")
        if self.max_peaks < 1:
            raise ValueError("max_peaks must be at least 1")


@dataclass(frozen=True)
class Peak:
    """A kept maximum: column x and row y in heatmap pixels (pixel centres at integers),
    and its value h_max."""

    x: float
    y: float
    value: float


def decode_peaks(heatmap: np.ndarray, cfg: PeakConfig | None = None) -> list[Peak]:
    """The peaks of one heatmap [h, w] (values in [0, 1]), strongest first."""
    cfg = cfg or PeakConfig()
    original = np.asarray(heatmap, dtype=np.float64)
    if original.ndim != 2 or original.size == 0:
        raise ValueError(f"heatmap must be a non-empty 2-D array, got shape {original.shape}")
    h = original.copy()
    rows, cols = np.mgrid[0:h.shape[0], 0:h.shape[1]]
    peaks: list[Peak] = []
    while len(peaks) < cfg.max_peaks:
        flat = int(np.argmax(h))
        y, x = divmod(flat, h.shape[1])
        h_max = float(h[y, x])
        if not h_max > cfg.threshold:
            break
        px, py = (_centroid(original, x, y) if cfg.refine else (float(x), float(y)))
        peaks.append(Peak(x=px, y=py, value=h_max))
        h = h - h_max * np.exp(-cfg.k_h * np.hypot(cols - x, rows - y))
    return peaks


def _centroid(heatmap: np.ndarray, x: int, y: int) -> tuple[float, float]:
    """Weighted centroid of the 3x3 neighbourhood of (x, y) (clipped at the borders)."""
    y0, y1 = max(0, y - 1), min(heatmap.shape[0], y + 2)
    x0, x1 = max(0, x - 1), min(heatmap.shape[1], x + 2)
    patch = np.clip(heatmap[y0:y1, x0:x1], 0.0, None)
    total = float(patch.sum())
    if total <= 0.0:
        return float(x), float(y)
    ry, rx = np.mgrid[y0:y1, x0:x1]
    return float((patch * rx).sum() / total), float((patch * ry).sum() / total)


def to_image_pixels(x: float, y: float, stride_px: float) -> tuple[float, float]:
    """Heatmap pixel (centres at integers) -> image pixel (u, v), origin at the image's
    top-left corner: heatmap cell j covers image columns [j * stride, (j + 1) * stride)."""
    return HeatmapPlacement(0.0, 0.0, stride_px, stride_px).to_image(x, y)


def to_heatmap_pixels(u: np.ndarray, v: np.ndarray, stride_px: float
                      ) -> tuple[np.ndarray, np.ndarray]:
    """The inverse of :func:`to_image_pixels`."""
    return np.asarray(u) / stride_px - 0.5, np.asarray(v) / stride_px - 0.5


@dataclass(frozen=True)
class HeatmapPlacement:
    """Where a heatmap lies in its image: heatmap pixel (x, y) (centres at integers) is image
    pixel (u0 + (x + 0.5) * su, v0 + (y + 0.5) * sv). The whole frame's heatmap has u0 = v0 =
    0 and su, sv its stride; a crop's (:mod:`topofold_perception.crop`) is offset and finer."""

    u0: float
    v0: float
    su: float
    sv: float

    @staticmethod
    def whole(image_w: int, image_h: int, heat_w: int, heat_h: int) -> HeatmapPlacement:
        return HeatmapPlacement(0.0, 0.0, image_w / heat_w, image_h / heat_h)

    def to_image(self, x: float, y: float) -> tuple[float, float]:
        return self.u0 + (x + 0.5) * self.su, self.v0 + (y + 0.5) * self.sv

    def scaled(self, fu: float, fv: float) -> HeatmapPlacement:
        """The same placement in an image resized by (fu, fv)."""
        return HeatmapPlacement(self.u0 * fu, self.v0 * fv, self.su * fu, self.sv * fv)
