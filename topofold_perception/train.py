"""Training of the shared keypoint + segmentation network (``topofold train perception``).

Losses: heatmaps against Gaussian targets (sigma ``heatmap_sigma_px`` heatmap pixels, centred
at the nodes' sub-pixel positions), either by binary cross-entropy with the pixels near a node
weighted up (``heatmap_loss="bce"``, so the sparse peaks are not drowned by the background) or
by CenterNet's penalty-reduced focal loss (``"focal"``, Zhou et al., 2019: the cell nearest each
node is the positive, its neighbours' penalty reduced by (1 - target)^beta, normalised by the
positives of each node type, so the rare crease counts as much as the vertex and each node is
one sharp peak); layers by cross-entropy on the bilinearly upsampled logits at half the image
resolution, with class weights from the training split's pixel frequencies (inverse power
``seg_weight_power``, default the square root, so the rare 2+-layer class counts). AdamW, linear
warm-up then cosine decay, a fixed number of steps. Augmentation: horizontal and vertical flips
(the node types have no left/right), colour jitter (brightness, contrast, saturation, an RGB
channel permutation, noise), and optionally a rotation and zoom about the image centre.
Everything seeded; a checkpoint every ``checkpoint_every`` steps lets ``--resume`` continue a
stopped run where it was.

After training, the peak decoder's threshold and k_h are chosen on the validation split (a
small grid, best F1 at 8 px, per node type) and stored with the weights. Writes
``perception.pt``, the training curve ``perception_curves.png`` and ``train.json`` next to it.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np
import torch
from torch.nn import functional

from topofold_perception.crop import (
    CropBox,
    CropConfig,
    box_placement,
    crop_batch,
    crop_labels,
    garment_box,
    jitter_box,
    predict_with_crops,
)
from topofold_perception.data import ArraySplit, load_arrays
from topofold_perception.evaluate import KeypointScore, SegmentationScore, truth_by_type
from topofold_perception.models import (
    ModelConfig,
    PerceptionNet,
    checkpoint,
    from_checkpoint,
    parameter_count,
)
from topofold_perception.peaks import HeatmapPlacement, PeakConfig, decode_peaks
from topofold_perception.types import KEYPOINT_TYPES, LAYER_CLASSES

HEATMAP_LOSSES = ("bce", "focal")


@dataclass(frozen=True)
class TrainConfig:
    steps: int = 3000
    batch: int = 8
    lr: float = 1.5e-3
    weight_decay: float = 0.05
    warmup_steps: int = 100
    heatmap_sigma_px: float = 1.0  # heatmap pixels (4 image pixels at 256 / 64)
    peak_weight: float = 10.0  # BCE weight (1 + peak_weight * target) * type weight
    type_weights: tuple[float, float, float] = (1.0, 3.0, 1.0)  # vertex, crease (rare), sleeve
    seg_weight: float = 1.0
    seed: int = 0
    val_every: int = 250
    val_frames: int = 48
    checkpoint_every: int = 50
    threads: int = 1
    max_train_frames: int = 0  # 0 = all
    heatmap_loss: str = "bce"  # "bce" (weighted binary cross-entropy) or "focal" (CenterNet)
    focal_alpha: float = 2.0  # CenterNet's exponents
    focal_beta: float = 4.0
    seg_weight_power: float = 0.5  # layer class weight = frequency ** -power
    time_limit_s: float = 0.0  # stop early after this much training time (0: none)
    rotate_deg: float = 0.0  # augmentation: a rotation by up to +-rotate_deg (0 = none)
    scale_jitter: float = 0.0  # and a zoom by a factor in [1 - s, 1 + s] (0 = none)
    # Top-down crops (topofold_perception.crop): train on the garment's box resampled to the
    # input (a fraction crop_prob of the frames; the rest whole, for the first pass), the box
    # moved by up to crop_shift of its side and scaled by up to 1 +- crop_scale.
    crop: bool = False
    crop_prob: float = 0.75
    crop_shift: float = 0.04
    crop_scale: float = 0.1
    # Rare-class sampling: a training frame that shows a crease node (visible, any count) is
    # drawn this many times as often as one that shows none (1 = uniform, as before).
    crease_frame_weight: float = 1.0

    def __post_init__(self) -> None:
        if self.steps < 1 or self.batch < 1 or self.lr <= 0:
            raise ValueError("steps, batch and lr must be positive")
        if self.heatmap_sigma_px <= 0:
            raise ValueError("heatmap_sigma_px must be positive")
        if self.heatmap_loss not in HEATMAP_LOSSES:
            raise ValueError(f"heatmap_loss {self.heatmap_loss!r}: use one of {HEATMAP_LOSSES}")
        if self.seg_weight_power < 0:
            raise ValueError("seg_weight_power must be >= 0")
        if not 0 <= self.rotate_deg <= 180 or not 0 <= self.scale_jitter < 1:
            raise ValueError("rotate_deg must lie in [0, 180] and scale_jitter in [0, 1)")
        if not 0 <= self.crop_prob <= 1 or not 0 <= self.crop_shift < 0.5 \
                or not 0 <= self.crop_scale < 1:
            raise ValueError("crop_prob must lie in [0, 1], crop_shift in [0, 0.5) and "
                             "crop_scale in [0, 1)")
        if self.crease_frame_weight < 1:
            raise ValueError("crease_frame_weight must be >= 1 (1 = uniform sampling)")


@dataclass
class History:
    step: list[int] = field(default_factory=list)
    kp_loss: list[float] = field(default_factory=list)
    seg_loss: list[float] = field(default_factory=list)
    val_step: list[int] = field(default_factory=list)
    val_f1_8px: list[float] = field(default_factory=list)
    val_miou: list[float] = field(default_factory=list)


def heatmap_targets(keypoints: list[np.ndarray], size: int, stride_px: float, sigma: float,
                    peak_cells: bool = False) -> np.ndarray:
    """[B, 3, size, size] Gaussian targets (max over nodes) from per-frame [K, 3]
    (u, v, type) image-pixel keypoints. ``peak_cells``: the cell nearest each node is set to
    exactly 1 (the focal loss's positives)."""
    out = np.zeros((len(keypoints), len(KEYPOINT_TYPES), size, size), np.float32)
    grid = np.arange(size, dtype=np.float32)
    for b, kp in enumerate(keypoints):
        for u, v, t in kp:
            x, y = u / stride_px - 0.5, v / stride_px - 0.5
            gx = np.exp(-((grid - x) ** 2) / (2 * sigma**2))
            gy = np.exp(-((grid - y) ** 2) / (2 * sigma**2))
            np.maximum(out[b, int(t)], gy[:, None] * gx[None, :], out=out[b, int(t)])
            if peak_cells:
                col, row = int(round(x)), int(round(y))
                if 0 <= col < size and 0 <= row < size:
                    out[b, int(t), row, col] = 1.0
    return out


def focal_heatmap_loss(logits: torch.Tensor, target: torch.Tensor, alpha: float, beta: float,
                       type_weights: torch.Tensor) -> torch.Tensor:
    """CenterNet's penalty-reduced pixel-wise focal loss. ``logits``, ``target`` [B, T, h, w]
    (target 1 exactly at the positives); each type's sum is divided by that type's positives
    in the batch (at least 1), then weighted by ``type_weights`` [T] and summed over types."""
    pos = target.ge(1.0).to(logits.dtype)
    log_p = functional.logsigmoid(logits)
    log_not_p = functional.logsigmoid(-logits)
    p = log_p.exp()
    pos_loss = -((1 - p) ** alpha) * log_p * pos
    neg_loss = -((1 - target) ** beta) * (p ** alpha) * log_not_p * (1 - pos)
    per_type = (pos_loss + neg_loss).sum((0, 2, 3)) / pos.sum((0, 2, 3)).clamp(min=1.0)
    return (per_type * type_weights).sum() / type_weights.sum()


def rotate_and_scale(rgb: np.ndarray, layers: np.ndarray, keypoints: np.ndarray,
                     angle_deg: float, scale: float
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One frame turned by ``angle_deg`` and zoomed by ``scale`` about the image centre:
    rgb [H, W, 3] (bilinear, borders replicated: the table goes on), layers [H, W]
    (nearest, background outside), keypoints [K, 3] (u, v, type) moved, those that leave the
    image dropped."""
    import cv2

    h, w = layers.shape
    m = cv2.getRotationMatrix2D((w / 2, h / 2), angle_deg, scale)  # on corner-origin pixels
    # cv2 puts pixel centres at integers, ours are at +0.5: the same map in its coordinates.
    mc = m.copy()
    mc[:, 2] += m[:, :2].sum(1) * 0.5 - 0.5
    rgb = cv2.warpAffine(rgb, mc, (w, h), flags=cv2.INTER_LINEAR,
                         borderMode=cv2.BORDER_REPLICATE)
    layers = cv2.warpAffine(layers, mc, (w, h), flags=cv2.INTER_NEAREST,
                            borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    uv = keypoints[:, :2] @ m[:, :2].T + m[:, 2]
    inside = (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)
    out = np.c_[uv, keypoints[:, 2]].astype(np.float32)[inside]
    return rgb, layers, out


def augment(rgb: np.ndarray, layers: np.ndarray, keypoints: list[np.ndarray],
            rng: np.random.Generator, rotate_deg: float = 0.0, scale_jitter: float = 0.0,
            crop: TrainConfig | None = None
            ) -> tuple[torch.Tensor, torch.Tensor, list[np.ndarray]]:
    """Flips, (optionally) rotation and zoom, and colour jitter of a batch: rgb [B, H, W, 3]
    uint8 -> [B, 3, H, W] float, layers [B, H, W] -> long, keypoints moved to match; then,
    with ``crop`` (a TrainConfig whose ``crop`` is on), the top-down crops of
    :func:`crop_frames`."""
    b, h, w, _ = rgb.shape
    rgb, layers, kps = rgb.copy(), layers.copy(), [k.copy() for k in keypoints]
    for i in range(b):
        if rotate_deg > 0 or scale_jitter > 0:  # no draws when off: the old stream stays
            angle = float(rng.uniform(-rotate_deg, rotate_deg))
            scale = float(rng.uniform(1 - scale_jitter, 1 + scale_jitter))
            rgb[i], layers[i], kps[i] = rotate_and_scale(rgb[i], layers[i], kps[i], angle,
                                                         scale)
        if rng.random() < 0.5:
            rgb[i], layers[i] = rgb[i, :, ::-1], layers[i, :, ::-1]
            kps[i][:, 0] = w - kps[i][:, 0]
        if rng.random() < 0.5:
            rgb[i], layers[i] = rgb[i, ::-1], layers[i, ::-1]
            kps[i][:, 1] = h - kps[i][:, 1]
        if rng.random() < 0.5:
            rgb[i] = rgb[i][..., rng.permutation(3)]
    x = torch.from_numpy(rgb).permute(0, 3, 1, 2).float() / 255.0
    gain = torch.from_numpy(rng.uniform(0.75, 1.25, (b, 1, 1, 1)).astype(np.float32))
    contrast = torch.from_numpy(rng.uniform(0.75, 1.25, (b, 1, 1, 1)).astype(np.float32))
    saturation = torch.from_numpy(rng.uniform(0.6, 1.3, (b, 1, 1, 1)).astype(np.float32))
    noise = torch.from_numpy(rng.uniform(0, 0.025, (b, 1, 1, 1)).astype(np.float32))
    grey = x.mean(1, keepdim=True)
    x = grey + (x - grey) * saturation
    mean = x.mean((1, 2, 3), keepdim=True)
    x = (mean + (x - mean) * contrast) * gain
    gen = torch.Generator().manual_seed(int(rng.integers(2**31)))
    x = x + noise * torch.randn(x.shape, generator=gen)
    x, labels = x.clamp(0, 1), torch.from_numpy(layers.astype(np.int64))
    if crop is not None and crop.crop:
        return crop_frames(x, labels, kps, rng, crop)
    return x, labels, kps


def crop_frames(x: torch.Tensor, layers: torch.Tensor, keypoints: list[np.ndarray],
                rng: np.random.Generator, cfg: TrainConfig
                ) -> tuple[torch.Tensor, torch.Tensor, list[np.ndarray]]:
    """A fraction ``cfg.crop_prob`` of the frames ``x`` [B, 3, S, S] replaced by the crop of
    their garment's box as the run time draws it from the layer image (here the true one:
    :func:`topofold_perception.crop.garment_box`), jittered (:func:`crop.jitter_box`); the
    layers and keypoints (image pixels, [K, 3]) go with them, keypoints outside the crop
    dropped. The others stay whole (the first pass sees whole frames)."""
    size = x.shape[-1]
    boxes = []
    for i in range(len(x)):
        box = None
        if rng.random() < cfg.crop_prob:
            box = garment_box(layers[i].numpy() > 0, CropConfig())
        boxes.append(CropBox.whole(size) if box is None
                     else jitter_box(box, rng, cfg.crop_shift, cfg.crop_scale))
    out_kps = []
    for box, kp in zip(boxes, keypoints, strict=True):
        u, v = box.to_crop(kp[:, 0], kp[:, 1], size)
        inside = (u >= 0) & (u < size) & (v >= 0) & (v < size)
        out_kps.append(np.c_[u, v, kp[:, 2]].astype(np.float32)[inside])
    return crop_batch(x, boxes), crop_labels(layers, boxes), out_kps


def class_weights(layers: np.ndarray, power: float = 0.5) -> np.ndarray:
    """Layer class weights frequency ** -power (1 / sqrt by default), mean 1."""
    counts = np.bincount(layers.ravel(), minlength=len(LAYER_CLASSES)).astype(float)
    freq = counts / counts.sum()
    w = np.maximum(freq, 1e-4) ** -power
    return (w / w.mean()).astype(np.float32)


def losses(model: PerceptionNet, x: torch.Tensor, layers: torch.Tensor,
           keypoints: list[np.ndarray], cfg: TrainConfig, seg_w: torch.Tensor
           ) -> tuple[torch.Tensor, torch.Tensor]:
    heat, logits = model(x)
    size = heat.shape[-1]
    focal = cfg.heatmap_loss == "focal"
    target = torch.from_numpy(heatmap_targets(keypoints, size, x.shape[-1] / size,
                                              cfg.heatmap_sigma_px, peak_cells=focal))
    if focal:
        kp = focal_heatmap_loss(heat, target, cfg.focal_alpha, cfg.focal_beta,
                                torch.tensor(cfg.type_weights, dtype=heat.dtype))
    else:
        per_type = torch.tensor(cfg.type_weights, dtype=heat.dtype).view(1, -1, 1, 1)
        kp = functional.binary_cross_entropy_with_logits(
            heat, target, weight=(1.0 + cfg.peak_weight * target) * per_type)
    # At half the image resolution: 4x cheaper than full, and still finer than the logits.
    half = layers[:, ::2, ::2]
    up = functional.interpolate(logits, size=half.shape[-2:], mode="bilinear",
                                align_corners=False)
    seg = functional.cross_entropy(up, half, weight=seg_w)
    return kp, seg


@torch.no_grad()
def predict(model: PerceptionNet, rgb: np.ndarray, batch: int = 16, tta: str = "none",
            crop: CropConfig | None = None
            ) -> tuple[np.ndarray, np.ndarray, list[HeatmapPlacement]]:
    """Heatmaps [F, 3, h, w] in [0, 1], layer ids [F, H, W] and where each heatmap lies in
    its image, for uint8 images [F, H, W, 3] (H = W = the network's input; ``tta``: the
    test-time flips averaged, :func:`models.predict_averaged`; ``crop``: top-down, as
    :class:`topofold_perception.infer.Perceiver` runs such weights)."""
    model.eval()
    heats, segs, places = [], [], []
    for k in range(0, len(rgb), batch):
        x = torch.from_numpy(rgb[k:k + batch]).permute(0, 3, 1, 2).float() / 255.0
        heat, scores, boxes = predict_with_crops(model, x, tta, crop)
        up = functional.interpolate(scores, size=x.shape[-2:], mode="bilinear",
                                    align_corners=False)
        heats.append(heat.numpy())
        segs.append(up.argmax(1).numpy().astype(np.uint8))
        places += [box_placement(b, heat.shape[-1]) for b in boxes]
    return np.concatenate(heats), np.concatenate(segs), places


def score(heats: np.ndarray, segs: np.ndarray, data: ArraySplit,
          peaks: PeakConfig | dict[str, PeakConfig], places: list[HeatmapPlacement]
          ) -> tuple[KeypointScore, SegmentationScore]:
    """Keypoint and layer scores of predictions on ``data`` (``places``: where each heatmap
    lies, from :func:`predict`); ``peaks``: one decoder for all types or one per type."""
    ks, ss = KeypointScore(), SegmentationScore()
    by_type = peaks if isinstance(peaks, dict) else dict.fromkeys(KEYPOINT_TYPES, peaks)
    for i in range(len(heats)):
        pred = {}
        for t, kind in enumerate(KEYPOINT_TYPES):
            pts = [places[i].to_image(p.x, p.y)
                   for p in decode_peaks(heats[i, t], by_type[kind])]
            pred[kind] = np.asarray(pts).reshape(-1, 2)
        ks.add(pred, truth_by_type(data.keypoints[i]))
        ss.add(segs[i], data.layers[i])
    return ks, ss


def mean_f1(ks: KeypointScore, radius: float = 8.0) -> float:
    return float(np.mean([ks.prf(t, radius)[2] for t in KEYPOINT_TYPES]))


PEAK_THRESHOLDS = (0.1, 0.15, 0.2, 0.3, 0.4, 0.5, 0.6)
PEAK_K_H = (0.1, 0.15, 0.2, 0.3, 0.5, 0.8)
# DARK's blur (heatmap pixels) the per-type F1 tuner chooses from; it moves the peaks found,
# never which ones are found (the committed weights on the first dataset's val split: vertex
# 1.0, crease 0, sleeve 0.5; docs/results/perception.md, session 30)
PEAK_BLUR_PX = (0.0, 0.5, 1.0)


def peak_grid(base: PeakConfig | None = None) -> list[PeakConfig]:
    """The decoder settings every tuner searches, in grid order (threshold, then k_h), with
    the other fields of ``base`` (default: PeakConfig's)."""
    base = base or PeakConfig()
    return [replace(base, threshold=t, k_h=k) for t in PEAK_THRESHOLDS for k in PEAK_K_H]


def _type_f1(kind: str, points: list, truths: list[dict[str, np.ndarray]]) -> float:
    """F1@8px of node type ``kind``: per frame the predicted pixels ([N, 2]-like) against the
    frame's truth (type -> [M, 2])."""
    ks = KeypointScore()
    for pts, truth in zip(points, truths, strict=True):
        ks.add({kind: np.asarray(pts, dtype=float).reshape(-1, 2)}, truth)
    return ks.prf(kind, 8.0)[2]


def tune_peaks(heats: np.ndarray, segs: np.ndarray, data: ArraySplit,
               places: list[HeatmapPlacement]) -> tuple[PeakConfig, float]:
    """The (threshold, k_h) of a small grid with the best mean F1 at 8 px on ``data``."""
    best = (PeakConfig(), -1.0)
    for cfg in peak_grid():
        f1 = mean_f1(score(heats, segs, data, cfg, places)[0])
        if f1 > best[1]:
            best = (cfg, f1)
    return best


def tune_peaks_by_type(heats: np.ndarray, data: ArraySplit, places: list[HeatmapPlacement]
                       ) -> dict[str, PeakConfig]:
    """Per node type, the (threshold, k_h) of the grid and DARK's blur (``PEAK_BLUR_PX``)
    with the best F1 at 8 px on ``data`` (ties: the first in grid order, the least blur).
    ``heats`` [F, 3, h, w], ``places`` where each lies."""
    truths = [truth_by_type(k) for k in data.keypoints]
    out = {}
    grid = [cfg for blur in PEAK_BLUR_PX for cfg in peak_grid(PeakConfig(blur_px=blur))]
    for t, kind in enumerate(KEYPOINT_TYPES):
        best = (PeakConfig(), -1.0)
        for cfg in grid:
            f1 = _type_f1(kind, [[places[i].to_image(p.x, p.y)
                                  for p in decode_peaks(heats[i, t], cfg)]
                                 for i in range(len(heats))], truths)
            if f1 > best[1]:
                best = (cfg, f1)
        out[kind] = best[0]
    return out


DECODER_OBJECTIVES = ("f1", "extraction")


def tune_peaks_for_extraction(heats: np.ndarray, segs: list[np.ndarray], frames: list,
                              start: dict[str, PeakConfig] | list[dict[str, PeakConfig]],
                              rounds: int = 2,
                              progress: bool = True,
                              places: list[HeatmapPlacement] | None = None
                              ) -> tuple[dict[str, PeakConfig], dict]:
    """Per node type, the (threshold, k_h) of the grid (the rest of the decoder as in
    ``start``) under which the most of ``frames``
    (PerceptionFrames; their network outputs: heatmaps ``heats`` [F, 3, h, w], where each
    lies in its image ``places`` (default: the whole frame) and layer
    images ``segs`` [H, W] uint8 at the frames' resolution) assemble into a
    graph with the truth's structure (node counts per type and connected: the extraction
    success of :mod:`topofold_perception.evaluate_graph`); ties go to the higher F1@8px of
    that type. Coordinate ascent from ``start`` (one type at a time, the others held),
    ``rounds`` passes. What the fold uses of perception is the graph's structure, which the
    F1-tuned decoder (:func:`tune_peaks_by_type`) does not aim at. ``start`` may be a list of
    decoders: the ascent starts from the one with the most successes (ties: the first), so
    the result is never worse than any of them (e.g. the decoder it replaces). Returns the
    decoders and {"successes_start" (the best start's), "successes", "frames",
    "successes_starts" (each start's)}."""
    from tqdm import tqdm

    from topofold_perception.assembly import assemble
    from topofold_perception.evaluate_graph import compare
    from topofold_perception.types import Keypoint

    decoded: dict[tuple[int, PeakConfig], list[list[Keypoint]]] = {}

    def peaks_of(t: int, cfg: PeakConfig) -> list[list[Keypoint]]:
        key = (t, cfg)
        if key not in decoded:
            kind = KEYPOINT_TYPES[t]
            decoded[key] = [[Keypoint(type=kind, u=u, v=v, score=p.value, visible=True)
                             for p in decode_peaks(heats[i, t], cfg)
                             for u, v in [places[i].to_image(p.x, p.y)]]
                            for i in range(len(frames))]
        return decoded[key]

    if places is None:  # as Perceiver.run maps a whole frame's heatmaps
        places = [HeatmapPlacement.whole(f.rgb.shape[1], f.rgb.shape[0], heats.shape[3],
                                         heats.shape[2]) for f in frames]
    truths = [truth_by_type(np.array([(k.u, k.v, KEYPOINT_TYPES.index(k.type))
                                      for k in f.truth_keypoints()]).reshape(-1, 3))
              for f in frames]

    def f1_of(t: int, cfg: PeakConfig) -> float:
        return _type_f1(KEYPOINT_TYPES[t], [[(k.u, k.v) for k in kps]
                                            for kps in peaks_of(t, cfg)], truths)

    truth_total = [sum(len(tr[k]) for tr in truths) for k in KEYPOINT_TYPES]

    def surplus(t: int, cfg: PeakConfig) -> bool:
        """Far more peaks than nodes (half as many again): no frame's counts can come out
        right, and the sleeve runs' path cover grows with the peaks (skipped unscored)."""
        return sum(map(len, peaks_of(t, cfg))) > 1.5 * truth_total[t] + len(frames)

    assembled: dict[tuple, bool] = {}

    def success(i: int, kps: list[Keypoint]) -> bool:
        # the assembly only drops keypoints: fewer of a type than the truth shows cannot
        # come out right (no need to assemble); the same keypoints give the same graph
        if any(sum(k.type == kind for k in kps) < len(truths[i][kind])
               for kind in KEYPOINT_TYPES):
            return False
        key = (i, tuple((k.type, k.u, k.v) for k in kps))
        if key not in assembled:
            ex = assemble(kps, segs[i], frames[i].camera)
            assembled[key] = compare(ex, frames[i].truth).success
        return assembled[key]

    def successes(chosen: dict[str, PeakConfig]) -> int:
        lists = [peaks_of(t, chosen[k]) for t, k in enumerate(KEYPOINT_TYPES)]
        return sum(success(i, [k for lst in lists for k in lst[i]])
                   for i in range(len(frames)))

    starts = [start] if isinstance(start, dict) else list(start)
    counts = [successes(c) for c in starts]
    first = best = max(counts)
    chosen = dict(starts[counts.index(first)])
    grids = {kind: peak_grid(chosen[kind]) for kind in KEYPOINT_TYPES}
    bar = tqdm(total=rounds * sum(map(len, grids.values())), desc="decoder for extraction",
               unit="setting", disable=not progress)
    for _ in range(rounds):
        for t, kind in enumerate(KEYPOINT_TYPES):
            best_key = (best, f1_of(t, chosen[kind]))
            for cfg in grids[kind]:
                bar.update()
                if cfg == chosen[kind] or surplus(t, cfg):
                    continue
                trial = {**chosen, kind: cfg}
                key = (successes(trial), f1_of(t, cfg))
                if key > best_key:
                    best_key, chosen = key, trial
            best = best_key[0]
            bar.set_postfix(successes=best)
    bar.close()
    return chosen, {"successes_start": first, "successes": best, "frames": len(frames),
                    "successes_starts": counts}


def _lr(step: int, cfg: TrainConfig) -> float:
    if step < cfg.warmup_steps:
        return cfg.lr * (step + 1) / cfg.warmup_steps
    t = (step - cfg.warmup_steps) / max(1, cfg.steps - cfg.warmup_steps)
    return cfg.lr * 0.5 * (1 + math.cos(math.pi * min(t, 1.0)))


def frame_sampling(keypoints: list[np.ndarray], crease_frame_weight: float
                   ) -> np.ndarray | None:
    """Sampling probabilities of the training frames: a frame with a visible crease node
    weighs ``crease_frame_weight``, the others 1; None for uniform sampling."""
    if crease_frame_weight == 1.0:
        return None
    crease = KEYPOINT_TYPES.index("crease")
    has = np.array([bool(len(k)) and bool((k[:, 2] == crease).any()) for k in keypoints])
    if not has.any():
        raise ValueError("crease_frame_weight: no training frame shows a crease node")
    w = np.where(has, crease_frame_weight, 1.0)
    return w / w.sum()


def load_splits(data_dirs: list[Path], split: str, size_px: int, limit: int = 0
                ) -> ArraySplit:
    """``split`` of every dataset in ``data_dirs``, concatenated (at most ``limit`` frames:
    the first ones, in the order of ``data_dirs``; a dataset past the limit is not read)."""
    parts: list[ArraySplit] = []
    for d in data_dirs:
        left = limit - sum(len(p.rgb) for p in parts) if limit else 0
        if limit and left <= 0:
            break
        parts.append(load_arrays(d, split, size_px, left))
    return ArraySplit(rgb=np.concatenate([p.rgb for p in parts]),
                      layers=np.concatenate([p.layers for p in parts]),
                      keypoints=[k for p in parts for k in p.keypoints],
                      kinds=[k for p in parts for k in p.kinds])


def train(data_dirs: Path | list[Path], out_dir: Path, model_cfg: ModelConfig | None = None,
          cfg: TrainConfig | None = None, work_dir: Path | None = None, resume: bool = False,
          init: Path | None = None, progress: bool = True) -> dict:
    """Train on the train splits of ``data_dirs`` (validate on their val splits), tune the
    decoder, save ``out_dir/perception.pt`` and the curves; returns a summary. ``work_dir``
    keeps the resumable checkpoint (default runs/perception/train). ``init``: start from the
    weights of this ``perception.pt`` (a second stage: a warm restart of the schedule), with
    its configuration, or with ``model_cfg`` if given (new modules start fresh)."""
    from tqdm import tqdm

    cfg = cfg or TrainConfig()
    work_dir = Path(work_dir or "runs/perception/train")
    work_dir.mkdir(parents=True, exist_ok=True)
    out_dir.mkdir(parents=True, exist_ok=True)
    torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    previous: dict = {}
    if init is not None:
        ckpt = torch.load(init, map_location="cpu", weights_only=True)
        model = from_checkpoint(ckpt, model_cfg)
        model_cfg = model.cfg
        previous = ckpt.get("extra", {}).get("summary", {})
    else:
        model_cfg = model_cfg or ModelConfig()
        model = PerceptionNet(model_cfg)
    t_load = time.monotonic()
    size = model_cfg.image_px
    data_dirs = [Path(data_dirs)] if isinstance(data_dirs, str | Path) else list(data_dirs)
    train_set = load_splits(data_dirs, "train", size, cfg.max_train_frames)
    val_set = load_splits(data_dirs, "val", size, cfg.val_frames)
    load_s = time.monotonic() - t_load
    crop = CropConfig() if cfg.crop else None
    seg_w_np = class_weights(train_set.layers, cfg.seg_weight_power)
    seg_w = torch.from_numpy(seg_w_np)
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    rng = np.random.default_rng(cfg.seed)
    history = History()
    start, wall_before = 0, 0.0
    state_path = work_dir / "last.pt"
    if resume and state_path.is_file():
        state = torch.load(state_path, weights_only=True)
        model.load_state_dict(state["model"])
        opt.load_state_dict(state["opt"])
        rng.bit_generator.state = state["rng"]
        torch.set_rng_state(state["torch_rng"])
        history = History(**state["history"])
        start, wall_before = state["step"], state["wall_s"]
    t0 = time.monotonic()
    n = len(train_set.rgb)
    sampling = frame_sampling(train_set.keypoints, cfg.crease_frame_weight)
    if sampling is not None and progress:
        crease_share = float(sampling[sampling > sampling.min()].sum())
        print(f"crease frames weighted x{cfg.crease_frame_weight:g}: drawn "
              f"{crease_share:.0%} of the time")
    bar = tqdm(range(start, cfg.steps), initial=start, total=cfg.steps, desc="train perception",
               unit="step", disable=not progress)
    for step in bar:
        model.train()
        for g in opt.param_groups:
            g["lr"] = _lr(step, cfg)
        idx = (rng.integers(0, n, cfg.batch) if sampling is None
               else rng.choice(n, cfg.batch, p=sampling))
        x, layers, kps = augment(train_set.rgb[idx], train_set.layers[idx],
                                 [train_set.keypoints[i] for i in idx], rng,
                                 cfg.rotate_deg, cfg.scale_jitter, cfg)
        kp_loss, seg_loss = losses(model, x, layers, kps, cfg, seg_w)
        loss = kp_loss + cfg.seg_weight * seg_loss
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        opt.step()
        history.step.append(step)
        history.kp_loss.append(kp_loss.item())
        history.seg_loss.append(seg_loss.item())
        bar.set_postfix(kp=f"{history.kp_loss[-1]:.4f}", seg=f"{history.seg_loss[-1]:.3f}")
        done = step + 1
        if done % cfg.val_every == 0 or done == cfg.steps:
            heats, segs, places = predict(model, val_set.rgb, crop=crop)
            ks, ss = score(heats, segs, val_set, PeakConfig(), places)
            history.val_step.append(done)
            history.val_f1_8px.append(mean_f1(ks))
            history.val_miou.append(ss.mean_iou())
            bar.write(f"step {done}: val mean F1@8px {history.val_f1_8px[-1]:.3f}, "
                      f"mean IoU {history.val_miou[-1]:.3f}")
        out_of_time = (cfg.time_limit_s > 0
                       and wall_before + time.monotonic() - t0 > cfg.time_limit_s)
        if done % cfg.checkpoint_every == 0 or done == cfg.steps or out_of_time:
            torch.save({"model": model.state_dict(), "opt": opt.state_dict(),
                        "rng": rng.bit_generator.state, "torch_rng": torch.get_rng_state(),
                        "history": asdict(history), "step": done,
                        "wall_s": wall_before + time.monotonic() - t0}, state_path)
        if out_of_time:
            bar.write(f"time limit {cfg.time_limit_s:.0f} s reached after {done} steps")
            break
    bar.close()
    wall = wall_before + time.monotonic() - t0
    heats, segs, places = predict(model, val_set.rgb, crop=crop)
    peaks, _ = tune_peaks(heats, segs, val_set, places)
    peaks_by_type = tune_peaks_by_type(heats, val_set, places)
    ks, ss = score(heats, segs, val_set, peaks_by_type, places)
    val_f1 = mean_f1(ks)
    summary = {
        "command": train_command(data_dirs, out_dir, cfg, model_cfg, init),
        "data": [str(d) for d in data_dirs],
        "train_frames": n, "val_frames": len(val_set.rgb), "parameters": parameter_count(model),
        "steps_done": history.step[-1] + 1 if history.step else start,
        "train_wall_s": wall, "load_wall_s": load_s, "threads": cfg.threads,
        "val_mean_f1_8px": val_f1, "val_mean_iou": ss.mean_iou(),
        "train": asdict(cfg), "model": model_cfg.as_dict(), "class_weights": seg_w_np.tolist(),
        "init": str(init) if init else None, "previous_stages": _stages(previous),
    }
    # "peaks" (one decoder for every type) stays for readers of older checkpoints.
    torch.save(checkpoint(model, {"peaks": asdict(peaks),
                                  "peaks_by_type": {k: asdict(v)
                                                    for k, v in peaks_by_type.items()},
                                  "crop": crop.as_dict() if crop else None,
                                  "summary": _plain(summary)}),
               out_dir / "perception.pt")
    (out_dir / "train.json").write_text(json.dumps({**summary, "history": asdict(history)},
                                                   indent=1))
    plot_curves(history, out_dir / "perception_curves.png")
    return {**summary, "peaks": {k: asdict(v) for k, v in peaks_by_type.items()}}


def retune_decoder(weights: Path, data_dirs: Path | list[Path], out_dir: Path,
                   frames: int = 0, threads: int = 1, objective: str = "f1",
                   tta: str | None = None) -> dict:
    """Choose the peak decoder of the checkpoint ``weights`` (a perception.pt) again, per
    node type, on the val splits of ``data_dirs`` (at most ``frames`` frames; 0 = all: the
    training run tunes on its ``val_frames`` only); the network is unchanged. ``objective``
    "f1": each type's best F1@8px; "extraction": from there, the most val frames with the
    arm out of view (where the system extracts) that assemble into the truth's structure
    (:func:`tune_peaks_for_extraction`). ``tta``: the test-time augmentation to tune for and
    store with the weights (None: the checkpoint's own, "none" if it has none). Writes
    ``out_dir/perception.pt`` (and updates ``out_dir/train.json`` if there is one)."""
    if objective not in DECODER_OBJECTIVES:
        raise ValueError(f"decoder objective {objective!r}: use one of {DECODER_OBJECTIVES}")
    torch.set_num_threads(threads)
    ckpt = torch.load(weights, map_location="cpu", weights_only=True)
    model = from_checkpoint(ckpt)
    data_dirs = [Path(data_dirs)] if isinstance(data_dirs, str | Path) else list(data_dirs)
    tta = tta if tta is not None else ckpt.get("extra", {}).get("tta", "none")
    val_set = load_splits(data_dirs, "val", model.cfg.image_px, frames)
    stored_crop = ckpt.get("extra", {}).get("crop")
    crop = CropConfig.from_dict(stored_crop) if stored_crop else None
    heats, segs, places = predict(model, val_set.rgb, tta=tta, crop=crop)
    peaks, _ = tune_peaks(heats, segs, val_set, places)
    peaks_by_type = tune_peaks_by_type(heats, val_set, places)
    decoder = {"command": f"topofold train perception --data "
                          f"{' '.join(map(str, data_dirs))} --init {weights} --out {out_dir} "
                          f"--tune-decoder-only --val-frames {frames} --tta {tta}"
                          + (f" --decoder-objective {objective}" if objective != "f1" else ""),
               "val_frames": len(val_set.rgb), "objective": objective, "tta": tta}
    if objective == "extraction":
        from topofold_perception.data import read_frames
        from topofold_perception.infer import Perceiver

        perceiver = Perceiver(model, tta=tta, crop=crop)
        picked, outs = [], []
        for d in data_dirs:
            for f in read_frames(d, "val"):
                if f.kind != "arm_in_view":
                    picked.append(f)
                    outs.append(perceiver.run(f.rgb))
                if frames and len(picked) >= frames:
                    break
        # from the F1 choice, or from the checkpoint's own decoder (its thresholds, the F1
        # choice's sub-pixel refinement) where that assembles more frames
        stored = {k: PeakConfig(**v) for k, v in
                  ckpt.get("extra", {}).get("peaks_by_type", {}).items()}
        starts = [peaks_by_type] + ([{k: replace(stored[k], subpixel=v.subpixel,
                                                 blur_px=v.blur_px)
                                      for k, v in peaks_by_type.items()}]
                                    if set(stored) == set(peaks_by_type) else [])
        peaks_by_type, found = tune_peaks_for_extraction(
            np.stack([o.heatmaps for o in outs]), [o.segmentation for o in outs], picked,
            starts, places=[o.heatmap_placement for o in outs])
        decoder.update({f"extraction_{k}": v for k, v in found.items()})
    ks, ss = score(heats, segs, val_set, peaks_by_type, places)
    decoder.update({"val_mean_f1_8px": mean_f1(ks), "val_mean_iou": ss.mean_iou(),
                    "peaks_by_type": {k: asdict(v) for k, v in peaks_by_type.items()}})
    extra = dict(ckpt.get("extra", {}))
    extra.update(peaks=asdict(peaks), peaks_by_type=decoder["peaks_by_type"], tta=tta)
    extra["summary"] = _plain({**extra.get("summary", {}), "decoder": decoder})
    out_dir.mkdir(parents=True, exist_ok=True)
    torch.save(checkpoint(model, extra), out_dir / "perception.pt")
    log = out_dir / "train.json"
    if log.is_file():
        log.write_text(json.dumps({**json.loads(log.read_text()), "decoder": decoder},
                                  indent=1))
    return decoder


def train_command(data_dirs: list[Path], out_dir: Path, cfg: TrainConfig,
                  model_cfg: ModelConfig, init: Path | None) -> str:
    """The ``topofold train perception`` command line that reproduces this run."""
    parts = [f"topofold train perception --data {' '.join(map(str, data_dirs))}",
             f"--out {out_dir} --steps {cfg.steps} --batch {cfg.batch} --seed {cfg.seed}",
             f"--lr {cfg.lr:g} --sigma {cfg.heatmap_sigma_px:g}",
             f"--heatmap-loss {cfg.heatmap_loss} --heatmap-stride {model_cfg.heatmap_stride}",
             f"--depth {model_cfg.depth} --head-blocks {model_cfg.head_blocks}",
             f"--rotate-deg {cfg.rotate_deg:g} --scale-jitter {cfg.scale_jitter:g}",
             f"--seg-weight-power {cfg.seg_weight_power:g}"]
    if cfg.crop:
        parts.append(f"--crop --crop-prob {cfg.crop_prob:g}")
    if cfg.crease_frame_weight != 1.0:
        parts.append(f"--crease-frame-weight {cfg.crease_frame_weight:g}")
    if cfg.time_limit_s > 0:
        parts.append(f"--time-limit-min {cfg.time_limit_s / 60:g}")
    if init is not None:
        parts.append(f"--init {init}")
    return " ".join(parts)


def _stages(previous: dict) -> list[dict]:
    """The earlier stages' commands and times (a checkpoint started from ``init``)."""
    if not previous:
        return []
    return [*previous.get("previous_stages", []),
            {"command": previous.get("command"), "train_wall_s": previous.get("train_wall_s"),
             "steps": previous.get("train", {}).get("steps")}]


def _plain(d: dict) -> dict:
    """JSON round trip: only plain types, as ``torch.load(weights_only=True)`` wants."""
    return json.loads(json.dumps(d))


def plot_curves(history: History, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a, b) = plt.subplots(1, 2, figsize=(10, 3.6))
    steps = np.asarray(history.step)

    def smooth(v: list[float], k: int = 25) -> np.ndarray:
        v = np.asarray(v, dtype=float)
        if len(v) < k:
            return v
        return np.convolve(v, np.ones(k) / k, mode="valid")

    for name, values in (("heatmap BCE", history.kp_loss), ("layer CE", history.seg_loss)):
        s = smooth(values)
        a.plot(steps[len(steps) - len(s):], s, label=name)
    a.set_yscale("log")
    a.set_xlabel("step")
    a.set_title("training loss (moving mean of 25)")
    a.legend()
    b.plot(history.val_step, history.val_f1_8px, "o-", label="mean keypoint F1 @ 8 px")
    b.plot(history.val_step, history.val_miou, "s-", label="mean IoU")
    b.set_ylim(0, 1)
    b.set_xlabel("step")
    b.set_title("validation (default decoder)")
    b.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
