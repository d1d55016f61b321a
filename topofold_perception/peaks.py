"""Multi-peak decoding of a keypoint heatmap, as the paper gives it.

Repeat: take the heatmap's maximum h_max at p_max; if it is not above ``threshold``, stop;
otherwise keep p_max as a keypoint and subtract the mask m_ij = h_max * exp(-k_h * |p_max - p_ij|)
from every pixel p_ij. Distances are in heatmap pixels, so ``k_h`` is per heatmap pixel.

Two additions, neither of which changes which peaks are found: ``max_peaks`` bounds the loop (a
guard against a pathological ``k_h``; the paper's loop ends by itself because the mask removes
h_max at p_max), and ``refine`` reports each kept peak at a sub-pixel position read off the
*original* heatmap around it (the mask is still centred on the grid maximum, exactly as above):

- ``subpixel="dark"``: the maximum of the second-order Taylor expansion of the log heatmap at
  the grid maximum, x* = x - H^-1 g (g, H the gradient and Hessian of log h by central
  differences), after a Gaussian blur of ``blur_px`` heatmap pixels (0: none): DARK (Zhang et
  al., "Distribution-Aware Coordinate Representation for Human Pose Estimation", CVPR 2020),
  as mmpose's heatmap codecs refine ViTPose's peaks. A Gaussian peak's log is a
  quadratic, so its centre comes out exact; where the expansion has no maximum (a
  saddle-shaped neighbourhood) or the peak is on the border the centroid below is used, and the
  step is at most one heatmap pixel.
- ``subpixel="centroid"``: the weighted centroid of the 3x3 neighbourhood, which pulls every
  peak towards its grid cell: at the network's heatmap stride of 4 image pixels, its vertex
  peaks lie 1.98 px from the truth on average (those within 8 px of it, the first dataset's
  val split), DARK's 1.54 px (docs/results/perception.md, session 30).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

SUBPIXEL_METHODS = ("dark", "centroid")


@dataclass(frozen=True)
class PeakConfig:
    """``threshold`` on heatmap values in [0, 1]; ``k_h`` per heatmap pixel; ``refine``: a
    sub-pixel position by ``subpixel`` (``SUBPIXEL_METHODS``) with a blur of ``blur_px``
    heatmap pixels (DARK only; False: the grid cell)."""

    threshold: float = 0.3
    k_h: float = 0.6
    max_peaks: int = 64
    refine: bool = True
    subpixel: str = "dark"
    blur_px: float = 0.0

    def __post_init__(self) -> None:
        if not 0.0 < self.threshold < 1.0:
            raise ValueError(f"threshold {self.threshold} must lie in (0, 1)")
        if self.k_h <= 0.0:
            raise ValueError(f"k_h {self.k_h} must be positive")
        if self.max_peaks < 1:
            raise ValueError("max_peaks must be at least 1")
        if self.subpixel not in SUBPIXEL_METHODS:
            raise ValueError(f"subpixel {self.subpixel!r}: use one of {SUBPIXEL_METHODS}")
        if not self.blur_px >= 0.0:
            raise ValueError(f"blur_px {self.blur_px} must be >= 0 (0: no blur)")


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
    log_h = None
    if cfg.refine and cfg.subpixel == "dark":
        smooth = original if cfg.blur_px <= 0 else cv2.GaussianBlur(
            original, (0, 0), cfg.blur_px, borderType=cv2.BORDER_REPLICATE)
        log_h = np.log(np.maximum(smooth, 1e-10))
    peaks: list[Peak] = []
    while len(peaks) < cfg.max_peaks:
        flat = int(np.argmax(h))
        y, x = divmod(flat, h.shape[1])
        h_max = float(h[y, x])
        if not h_max > cfg.threshold:
            break
        if not cfg.refine:
            px, py = float(x), float(y)
        elif log_h is not None:
            px, py = _taylor(log_h, original, x, y)
        else:
            px, py = _centroid(original, x, y)
        peaks.append(Peak(x=px, y=py, value=h_max))
        h = h - h_max * np.exp(-cfg.k_h * np.hypot(cols - x, rows - y))
    return peaks


def _taylor(log_h: np.ndarray, heatmap: np.ndarray, x: int, y: int) -> tuple[float, float]:
    """The maximum of the second-order expansion of ``log_h`` at (x, y) (DARK), within one
    pixel of it; the 3x3 centroid of ``heatmap`` where the expansion has no maximum."""
    if not (0 < x < log_h.shape[1] - 1 and 0 < y < log_h.shape[0] - 1):
        return _centroid(heatmap, x, y)
    n = log_h[y - 1:y + 2, x - 1:x + 2]
    gx, gy = 0.5 * (n[1, 2] - n[1, 0]), 0.5 * (n[2, 1] - n[0, 1])
    hxx, hyy = n[1, 2] - 2.0 * n[1, 1] + n[1, 0], n[2, 1] - 2.0 * n[1, 1] + n[0, 1]
    hxy = 0.25 * (n[2, 2] - n[2, 0] - n[0, 2] + n[0, 0])
    det = hxx * hyy - hxy * hxy
    if not (hxx < 0.0 and hyy < 0.0 and det > 1e-12):  # no maximum (a saddle)
        return _centroid(heatmap, x, y)
    dx = -(hyy * gx - hxy * gy) / det
    dy = -(hxx * gy - hxy * gx) / det
    return float(x + np.clip(dx, -1.0, 1.0)), float(y + np.clip(dy, -1.0, 1.0))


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
