"""Measured evaluation of the learned half: keypoint precision / recall / F1 per node type at
4 and 8 px, segmentation IoU per class and mean, and inference time, on a dataset split.

A predicted keypoint matches a *visible* ground-truth node of the same type within the radius,
one-to-one, greedily by distance (the closest pair first); precision and recall are summed over
all frames (micro-averaged). IoU is over all pixels of the split (one confusion matrix).

    topofold eval perception --data data/perception            # the committed weights, test
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from topofold_perception.types import KEYPOINT_TYPES, LAYER_CLASSES

RADII_PX = (4.0, 8.0)


def match_count(pred: np.ndarray, truth: np.ndarray, radius_px: float) -> int:
    """Matched pairs between predicted [N, 2] and truth [M, 2] pixels within ``radius_px``,
    one-to-one, closest pairs first."""
    pred, truth = np.asarray(pred).reshape(-1, 2), np.asarray(truth).reshape(-1, 2)
    if len(pred) == 0 or len(truth) == 0:
        return 0
    d = np.linalg.norm(pred[:, None, :] - truth[None, :, :], axis=2)
    i, j = np.nonzero(d <= radius_px)
    order = np.argsort(d[i, j], kind="stable")
    used_p, used_t = set(), set()
    for k in order:
        a, b = int(i[k]), int(j[k])
        if a not in used_p and b not in used_t:
            used_p.add(a)
            used_t.add(b)
    return len(used_p)


class KeypointScore:
    """Running true positives / predictions / truths per type and radius."""

    def __init__(self, radii_px: tuple[float, ...] = RADII_PX) -> None:
        self.radii = radii_px
        self.tp = {(t, r): 0 for t in KEYPOINT_TYPES for r in radii_px}
        self.n_pred = dict.fromkeys(KEYPOINT_TYPES, 0)
        self.n_truth = dict.fromkeys(KEYPOINT_TYPES, 0)

    def add(self, pred: dict[str, np.ndarray], truth: dict[str, np.ndarray]) -> None:
        """``pred`` and ``truth``: type -> [N, 2] pixels of one frame."""
        for t in KEYPOINT_TYPES:
            p = np.asarray(pred.get(t, np.zeros((0, 2)))).reshape(-1, 2)
            g = np.asarray(truth.get(t, np.zeros((0, 2)))).reshape(-1, 2)
            self.n_pred[t] += len(p)
            self.n_truth[t] += len(g)
            for r in self.radii:
                self.tp[(t, r)] += match_count(p, g, r)

    def prf(self, kind: str, radius_px: float) -> tuple[float, float, float]:
        """Precision, recall, F1 (NaN where undefined: no predictions, no truths)."""
        tp = self.tp[(kind, radius_px)]
        n_pred, n_truth = self.n_pred[kind], self.n_truth[kind]
        precision = tp / n_pred if n_pred else float("nan")
        recall = tp / n_truth if n_truth else float("nan")
        if not n_pred and not n_truth:
            return precision, recall, float("nan")
        if not n_pred or not n_truth or tp == 0:
            return precision, recall, 0.0
        return precision, recall, 2 * precision * recall / (precision + recall)


class SegmentationScore:
    """One confusion matrix over all pixels; IoU per class and their mean."""

    def __init__(self, classes: int = len(LAYER_CLASSES)) -> None:
        self.confusion = np.zeros((classes, classes), dtype=np.int64)

    def add(self, pred: np.ndarray, truth: np.ndarray) -> None:
        n = self.confusion.shape[0]
        idx = truth.astype(np.int64).ravel() * n + pred.astype(np.int64).ravel()
        self.confusion += np.bincount(idx, minlength=n * n).reshape(n, n)

    def iou(self) -> np.ndarray:
        tp = np.diag(self.confusion).astype(float)
        union = self.confusion.sum(0) + self.confusion.sum(1) - tp
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where(union > 0, tp / np.maximum(union, 1), np.nan)

    def mean_iou(self) -> float:
        return float(np.nanmean(self.iou()))


def truth_by_type(keypoints: np.ndarray) -> dict[str, np.ndarray]:
    """[K, 3] (u, v, type index) -> type -> [N, 2]."""
    kp = np.asarray(keypoints).reshape(-1, 3)
    return {t: kp[kp[:, 2] == i, :2] for i, t in enumerate(KEYPOINT_TYPES)}


def evaluate(data_dir: Path, weights_dir: Path | None = None, split: str = "test",
             limit: int = 0, threads: int = 1):
    """The report of :mod:`topofold_perception.evaluate` (see the module docstring)."""
    import torch

    from topofold.measure import Report, percentiles
    from topofold_perception.data import read_frames
    from topofold_perception.infer import Perceiver

    torch.set_num_threads(threads)
    perceiver = Perceiver.load(weights_dir)
    kp_score = KeypointScore()
    seg_score = SegmentationScore()
    by_kind: dict[str, tuple[KeypointScore, SegmentationScore]] = {}
    kind_frames: dict[str, int] = {}
    times: list[float] = []
    frames = 0
    for frame in read_frames(data_dir, split):
        t0 = time.perf_counter()
        out = perceiver.run(frame.rgb)
        times.append((time.perf_counter() - t0) * 1e3)
        pred = {t: np.array([(k.u, k.v) for k in out.keypoints if k.type == t]).reshape(-1, 2)
                for t in KEYPOINT_TYPES}
        truth = {t: np.array([(k.u, k.v) for k in frame.truth_keypoints() if k.type == t]
                             ).reshape(-1, 2) for t in KEYPOINT_TYPES}
        kinds = by_kind.setdefault(frame.kind, (KeypointScore(), SegmentationScore()))
        kind_frames[frame.kind] = kind_frames.get(frame.kind, 0) + 1
        for ks, ss in ((kp_score, seg_score), kinds):
            ks.add(pred, truth)
            ss.add(out.segmentation, frame.layers)
        frames += 1
        if limit and frames >= limit:
            break
    if frames == 0:
        raise ValueError(f"no {split} frames in {data_dir}")
    weights = Path(weights_dir) if weights_dir else Path("topofold_perception/weights")
    report = Report(command=f"topofold eval perception --data {data_dir} --split {split}"
                            + (f" --weights {weights_dir}" if weights_dir else ""))
    kp_table = report.table(f"keypoints on {split} ({frames} frames, visible truth nodes)",
                            ["type", "truth", "predicted", "p_4px", "r_4px", "f1_4px",
                             "p_8px", "r_8px", "f1_8px"])
    for t in KEYPOINT_TYPES:
        p4, r4, f4 = kp_score.prf(t, 4.0)
        p8, r8, f8 = kp_score.prf(t, 8.0)
        kp_table.add(type=t, truth=kp_score.n_truth[t], predicted=kp_score.n_pred[t],
                     p_4px=p4, r_4px=r4, f1_4px=f4, p_8px=p8, r_8px=r8, f1_8px=f8)
        report.figure(f"{t}_f1_8px", f8)
        report.figure(f"{t}_f1_4px", f4)
    seg_table = report.table(f"segmentation IoU on {split}",
                             ["scope", *LAYER_CLASSES, "mean"])
    seg_table.add(scope="all", **dict(zip(LAYER_CLASSES, seg_score.iou().tolist(),
                                          strict=True)), mean=seg_score.mean_iou())
    kind_table = report.table(f"by scenario kind on {split}",
                              ["kind", "frames", "vertex_f1_8px", "crease_f1_8px",
                               "sleeve_f1_8px", "mean_iou"])
    for kind in sorted(by_kind):
        ks, ss = by_kind[kind]
        kind_table.add(kind=kind, frames=kind_frames[kind],
                       vertex_f1_8px=ks.prf("vertex", 8.0)[2],
                       crease_f1_8px=ks.prf("crease", 8.0)[2],
                       sleeve_f1_8px=ks.prf("sleeve", 8.0)[2], mean_iou=ss.mean_iou())
    report.figure("mean_iou", seg_score.mean_iou())
    report.figure("frames", frames)
    report.figures.update(percentiles(times[1:] or times, "inference", "ms"))
    report.figure("threads", threads)
    report.figure("weights", str(weights))
    return report


PALETTE = np.array([[20, 20, 20], [255, 200, 0], [0, 120, 255], [0, 220, 120],
                    [230, 0, 230]], np.uint8)  # LAYER_CLASSES colours
TYPE_COLOURS = {"vertex": (255, 40, 40), "crease": (40, 255, 40), "sleeve": (60, 160, 255)}


def overlay_strip(data_dir: Path, path: Path, weights_dir: Path | None = None,
                  split: str = "test", per_kind: int = 1, max_columns: int = 6) -> Path:
    """A PNG: per column one frame (one per scenario kind, first of each); rows: the image
    with truth nodes (rings) and predicted peaks (dots), the true layers, the predicted
    layers."""
    import cv2

    from topofold_perception.data import read_frames
    from topofold_perception.infer import Perceiver

    perceiver = Perceiver.load(weights_dir)
    taken: dict[str, int] = {}
    columns = []
    for frame in read_frames(data_dir, split):
        if taken.get(frame.kind, 0) >= per_kind:
            continue
        taken[frame.kind] = taken.get(frame.kind, 0) + 1
        out = perceiver.run(frame.rgb)
        img = frame.rgb.copy()
        for k in frame.truth_keypoints():
            cv2.circle(img, (round(k.u), round(k.v)), 4, TYPE_COLOURS[k.type], 1, cv2.LINE_AA)
        for k in out.keypoints:
            cv2.circle(img, (round(k.u), round(k.v)), 1, TYPE_COLOURS[k.type], -1, cv2.LINE_AA)
        cv2.putText(img, frame.kind, (4, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (255, 255, 255),
                    1, cv2.LINE_AA)
        columns.append(np.concatenate([img, PALETTE[frame.layers],
                                       PALETTE[out.segmentation]], 0))
        if len(columns) >= max_columns:
            break
    if not columns:
        raise ValueError(f"no {split} frames in {data_dir}")
    strip = np.concatenate(columns, 1)
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), strip[..., ::-1])
    return path
