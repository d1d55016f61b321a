"""Training of the shared keypoint + segmentation network (``topofold train perception``).

Losses: heatmaps by binary cross-entropy against Gaussian targets (sigma ``heatmap_sigma_px``
heatmap pixels, centred at the nodes' sub-pixel positions; pixels near a node weighted up, so
the sparse peaks are not drowned by the background), layers by cross-entropy on the bilinearly
upsampled logits at half the image resolution, with class weights from the training split's
pixel frequencies (inverse square root, so the rare 2+-layer class counts). AdamW, linear
warm-up then cosine decay, a fixed number of steps. Augmentation: horizontal and vertical flips
(the node types have no left/right), colour jitter (brightness, contrast, saturation, an RGB
channel permutation, noise). Everything seeded; a checkpoint every ``checkpoint_every`` steps
lets ``--resume`` continue a stopped run where it was.

After training, the peak decoder's threshold and k_h are chosen on the validation split (a
small grid, best mean F1 at 8 px) and stored with the weights. Writes ``perception.pt``, the
training curve ``perception_curves.png`` and ``train.json`` next to it.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch.nn import functional

from topofold_perception.data import ArraySplit, load_arrays
from topofold_perception.evaluate import KeypointScore, SegmentationScore, truth_by_type
from topofold_perception.models import (
    ModelConfig,
    PerceptionNet,
    checkpoint,
    from_checkpoint,
    parameter_count,
)
from topofold_perception.peaks import PeakConfig, decode_peaks, to_image_pixels
from topofold_perception.types import KEYPOINT_TYPES, LAYER_CLASSES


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

    def __post_init__(self) -> None:
        if self.steps < 1 or self.batch < 1 or self.lr <= 0:
            raise ValueError("steps, batch and lr must be positive")
        if self.heatmap_sigma_px <= 0:
            raise ValueError("heatmap_sigma_px must be positive")


@dataclass
class History:
    step: list[int] = field(default_factory=list)
    kp_loss: list[float] = field(default_factory=list)
    seg_loss: list[float] = field(default_factory=list)
    val_step: list[int] = field(default_factory=list)
    val_f1_8px: list[float] = field(default_factory=list)
    val_miou: list[float] = field(default_factory=list)


def heatmap_targets(keypoints: list[np.ndarray], size: int, stride_px: float, sigma: float
                    ) -> np.ndarray:
    """[B, 3, size, size] Gaussian targets (max over nodes) from per-frame [K, 3]
    (u, v, type) image-pixel keypoints."""
    out = np.zeros((len(keypoints), len(KEYPOINT_TYPES), size, size), np.float32)
    grid = np.arange(size, dtype=np.float32)
    for b, kp in enumerate(keypoints):
        for u, v, t in kp:
            x, y = u / stride_px - 0.5, v / stride_px - 0.5
            gx = np.exp(-((grid - x) ** 2) / (2 * sigma**2))
            gy = np.exp(-((grid - y) ** 2) / (2 * sigma**2))
            np.maximum(out[b, int(t)], gy[:, None] * gx[None, :], out=out[b, int(t)])
    return out


def augment(rgb: np.ndarray, layers: np.ndarray, keypoints: list[np.ndarray],
            rng: np.random.Generator) -> tuple[torch.Tensor, torch.Tensor, list[np.ndarray]]:
    """Flips and colour jitter of a batch: rgb [B, H, W, 3] uint8 -> [B, 3, H, W] float,
    layers [B, H, W] -> long, keypoints flipped to match."""
    b, h, w, _ = rgb.shape
    rgb, layers, kps = rgb.copy(), layers.copy(), [k.copy() for k in keypoints]
    for i in range(b):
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
    return x.clamp(0, 1), torch.from_numpy(layers.astype(np.int64)), kps


def class_weights(layers: np.ndarray) -> np.ndarray:
    counts = np.bincount(layers.ravel(), minlength=len(LAYER_CLASSES)).astype(float)
    freq = counts / counts.sum()
    w = 1.0 / np.sqrt(np.maximum(freq, 1e-4))
    return (w / w.mean()).astype(np.float32)


def losses(model: PerceptionNet, x: torch.Tensor, layers: torch.Tensor,
           keypoints: list[np.ndarray], cfg: TrainConfig, seg_w: torch.Tensor
           ) -> tuple[torch.Tensor, torch.Tensor]:
    heat, logits = model(x)
    size = heat.shape[-1]
    target = torch.from_numpy(heatmap_targets(keypoints, size, x.shape[-1] / size,
                                              cfg.heatmap_sigma_px))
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
def predict(model: PerceptionNet, rgb: np.ndarray, batch: int = 16
            ) -> tuple[np.ndarray, np.ndarray]:
    """Heatmaps [F, 3, h, w] in [0, 1] and layer ids [F, H, W] for uint8 images [F, H, W, 3]."""
    model.eval()
    heats, segs = [], []
    for k in range(0, len(rgb), batch):
        x = torch.from_numpy(rgb[k:k + batch]).permute(0, 3, 1, 2).float() / 255.0
        heat, logits = model(x)
        up = functional.interpolate(logits, size=x.shape[-2:], mode="bilinear",
                                    align_corners=False)
        heats.append(torch.sigmoid(heat).numpy())
        segs.append(up.argmax(1).numpy().astype(np.uint8))
    return np.concatenate(heats), np.concatenate(segs)


def score(heats: np.ndarray, segs: np.ndarray, data: ArraySplit, peaks: PeakConfig,
          image_px: int) -> tuple[KeypointScore, SegmentationScore]:
    ks, ss = KeypointScore(), SegmentationScore()
    stride = image_px / heats.shape[-1]
    for i in range(len(heats)):
        pred = {}
        for t, kind in enumerate(KEYPOINT_TYPES):
            pts = [to_image_pixels(p.x, p.y, stride) for p in decode_peaks(heats[i, t], peaks)]
            pred[kind] = np.asarray(pts).reshape(-1, 2)
        ks.add(pred, truth_by_type(data.keypoints[i]))
        ss.add(segs[i], data.layers[i])
    return ks, ss


def mean_f1(ks: KeypointScore, radius: float = 8.0) -> float:
    return float(np.mean([ks.prf(t, radius)[2] for t in KEYPOINT_TYPES]))


def tune_peaks(heats: np.ndarray, segs: np.ndarray, data: ArraySplit, image_px: int
               ) -> tuple[PeakConfig, float]:
    """The (threshold, k_h) of a small grid with the best mean F1 at 8 px on ``data``."""
    best = (PeakConfig(), -1.0)
    for threshold in (0.2, 0.3, 0.4, 0.5, 0.6):
        for k_h in (0.1, 0.15, 0.2, 0.3, 0.5, 0.8):
            cfg = PeakConfig(threshold=threshold, k_h=k_h)
            f1 = mean_f1(score(heats, segs, data, cfg, image_px)[0])
            if f1 > best[1]:
                best = (cfg, f1)
    return best


def _lr(step: int, cfg: TrainConfig) -> float:
    if step < cfg.warmup_steps:
        return cfg.lr * (step + 1) / cfg.warmup_steps
    t = (step - cfg.warmup_steps) / max(1, cfg.steps - cfg.warmup_steps)
    return cfg.lr * 0.5 * (1 + math.cos(math.pi * min(t, 1.0)))


def load_splits(data_dirs: list[Path], split: str, size_px: int, limit: int = 0
                ) -> ArraySplit:
    """``split`` of every dataset in ``data_dirs``, concatenated (at most ``limit`` frames)."""
    parts = [load_arrays(d, split, size_px, limit) for d in data_dirs]
    out = ArraySplit(rgb=np.concatenate([p.rgb for p in parts]),
                     layers=np.concatenate([p.layers for p in parts]),
                     keypoints=[k for p in parts for k in p.keypoints],
                     kinds=[k for p in parts for k in p.kinds])
    if limit and len(out.rgb) > limit:
        out = ArraySplit(out.rgb[:limit], out.layers[:limit], out.keypoints[:limit],
                         out.kinds[:limit])
    return out


def train(data_dirs: Path | list[Path], out_dir: Path, model_cfg: ModelConfig | None = None,
          cfg: TrainConfig | None = None, work_dir: Path | None = None, resume: bool = False,
          init: Path | None = None, progress: bool = True) -> dict:
    """Train on the train splits of ``data_dirs`` (validate on their val splits), tune the
    decoder, save ``out_dir/perception.pt`` and the curves; returns a summary. ``work_dir``
    keeps the resumable checkpoint (default runs/perception/train). ``init``: start from the
    weights of this ``perception.pt`` (a second stage: a warm restart of the schedule)."""
    from tqdm import tqdm

    cfg = cfg or TrainConfig()
    model_cfg = model_cfg or ModelConfig()
    work_dir = Path(work_dir or "runs/perception/train")
    work_dir.mkdir(parents=True, exist_ok=True)
    out_dir.mkdir(parents=True, exist_ok=True)
    torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    previous: dict = {}
    if init is not None:
        ckpt = torch.load(init, map_location="cpu", weights_only=True)
        model_cfg = from_checkpoint(ckpt).cfg
        previous = ckpt.get("extra", {}).get("summary", {})
    t_load = time.monotonic()
    size = model_cfg.image_px
    data_dirs = [Path(data_dirs)] if isinstance(data_dirs, str | Path) else list(data_dirs)
    train_set = load_splits(data_dirs, "train", size, cfg.max_train_frames)
    val_set = load_splits(data_dirs, "val", size, cfg.val_frames)
    load_s = time.monotonic() - t_load
    seg_w_np = class_weights(train_set.layers)
    seg_w = torch.from_numpy(seg_w_np)
    model = PerceptionNet(model_cfg) if init is None else from_checkpoint(ckpt)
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
    bar = tqdm(range(start, cfg.steps), initial=start, total=cfg.steps, desc="train perception",
               unit="step", disable=not progress)
    for step in bar:
        model.train()
        for g in opt.param_groups:
            g["lr"] = _lr(step, cfg)
        idx = rng.integers(0, n, cfg.batch)
        x, layers, kps = augment(train_set.rgb[idx], train_set.layers[idx],
                                 [train_set.keypoints[i] for i in idx], rng)
        kp_loss, seg_loss = losses(model, x, layers, kps, cfg, seg_w)
        loss = kp_loss + cfg.seg_weight * seg_loss
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        opt.step()
        history.step.append(step)
        history.kp_loss.append(kp_loss.item())
        history.seg_loss.append(seg_loss.item())
        bar.set_postfix(kp=f"{float(kp_loss):.4f}", seg=f"{float(seg_loss):.3f}")
        done = step + 1
        if done % cfg.val_every == 0 or done == cfg.steps:
            heats, segs = predict(model, val_set.rgb)
            ks, ss = score(heats, segs, val_set, PeakConfig(), size)
            history.val_step.append(done)
            history.val_f1_8px.append(mean_f1(ks))
            history.val_miou.append(ss.mean_iou())
            bar.write(f"step {done}: val mean F1@8px {history.val_f1_8px[-1]:.3f}, "
                      f"mean IoU {history.val_miou[-1]:.3f}")
        if done % cfg.checkpoint_every == 0 or done == cfg.steps:
            torch.save({"model": model.state_dict(), "opt": opt.state_dict(),
                        "rng": rng.bit_generator.state, "torch_rng": torch.get_rng_state(),
                        "history": asdict(history), "step": done,
                        "wall_s": wall_before + time.monotonic() - t0}, state_path)
    bar.close()
    wall = wall_before + time.monotonic() - t0
    heats, segs = predict(model, val_set.rgb)
    peaks, val_f1 = tune_peaks(heats, segs, val_set, size)
    _, ss = score(heats, segs, val_set, peaks, size)
    summary = {
        "command": f"topofold train perception --data {' '.join(map(str, data_dirs))} "
                   f"--out {out_dir} --steps {cfg.steps} --batch {cfg.batch} --seed {cfg.seed}",
        "data": [str(d) for d in data_dirs],
        "train_frames": n, "val_frames": len(val_set.rgb), "parameters": parameter_count(model),
        "train_wall_s": wall, "load_wall_s": load_s, "threads": cfg.threads,
        "val_mean_f1_8px": val_f1, "val_mean_iou": ss.mean_iou(),
        "train": asdict(cfg), "model": model_cfg.as_dict(), "class_weights": seg_w_np.tolist(),
        "init": str(init) if init else None, "previous_stages": _stages(previous),
    }
    torch.save(checkpoint(model, {"peaks": asdict(peaks), "summary": _plain(summary)}),
               out_dir / "perception.pt")
    (out_dir / "train.json").write_text(json.dumps({**summary, "history": asdict(history)},
                                                   indent=1))
    plot_curves(history, out_dir / "perception_curves.png")
    return {**summary, "peaks": asdict(peaks)}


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
