"""Measured evaluation of perception, one run, one report: on a dataset split (the held-out
test split by default), from the LEARNED network's output,

- keypoint precision / recall / F1 per node type at 4 and 8 px (256x256 input);
- segmentation IoU per class and mean;
- graph extraction success rate (node counts per type and connectivity equal to the truth's
  visible graph, :func:`topofold_perception.evaluate_graph.compare`) of our assembly
  (:mod:`topofold_perception.assembly`) and of the paper's baseline, the fixed template
  (:mod:`topofold_perception.template`) fitted to the same network's keypoints, per scenario
  kind, over the occluded states (``sleeve_across``, ``sleeve_folded``, ``body_folded``) and
  over every state extraction runs in (the arm out of view);
- tracking error in pixels over whole folds: the sim's scripted folds of fresh seeds rendered
  at every control tick, the tracker (:mod:`topofold_perception.tracker`) seeded at the start
  of each fold from the truth (the tracker alone), from our assembly of the network's output,
  and from the template fitted to it;
- a goals table (issue 5's targets) and inference time.

A predicted keypoint matches a *visible* ground-truth node of the same type within the radius,
one-to-one, greedily by distance (the closest pair first); precision and recall are summed over
all frames (micro-averaged). IoU is over all pixels of the split (one confusion matrix).

    topofold eval perception --data data/perception            # the committed weights, test
    topofold eval perception --data data/perception --track-seeds 90000..90004 --json
"""

from __future__ import annotations

import math
import os
import time
from pathlib import Path

import numpy as np

from topofold_perception.types import KEYPOINT_TYPES, LAYER_CLASSES

RADII_PX = (4.0, 8.0)


def matched_pairs(pred: np.ndarray, truth: np.ndarray, radius_px: float
                  ) -> list[tuple[int, int]]:
    """(prediction, truth) index pairs between predicted [N, 2] and truth [M, 2] pixels
    within ``radius_px``, one-to-one, closest pairs first."""
    pred, truth = np.asarray(pred).reshape(-1, 2), np.asarray(truth).reshape(-1, 2)
    if len(pred) == 0 or len(truth) == 0:
        return []
    d = np.linalg.norm(pred[:, None, :] - truth[None, :, :], axis=2)
    i, j = np.nonzero(d <= radius_px)
    order = np.argsort(d[i, j], kind="stable")
    used_p, used_t, pairs = set(), set(), []
    for k in order:
        a, b = int(i[k]), int(j[k])
        if a not in used_p and b not in used_t:
            used_p.add(a)
            used_t.add(b)
            pairs.append((a, b))
    return pairs


def match_count(pred: np.ndarray, truth: np.ndarray, radius_px: float) -> int:
    """How many of :func:`matched_pairs` there are."""
    return len(matched_pairs(pred, truth, radius_px))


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


def frame_truth_by_type(frame) -> dict[str, np.ndarray]:
    """A PerceptionFrame's visible truth nodes: type -> [N, 2] pixels."""
    kps = frame.truth_keypoints()
    return {t: np.array([(k.u, k.v) for k in kps if k.type == t]).reshape(-1, 2)
            for t in KEYPOINT_TYPES}


TRACK_SEEDS = (90_000, 90_001)  # fling seeds of the tracking folds: no dataset episode's
# (a dataset of seed S uses S * 100000 + k for its k-th episode)
GOAL_F1_8PX = 0.90
GOAL_MEAN_IOU = 0.80
GOAL_EXTRACTION = 0.90
# "Clearly above the baseline on occluded states": by at least this much success rate (on the
# 99 occluded test frames, 4 successes against none is 0.04 and no evidence either way).
GOAL_EXTRACTION_GAIN = 0.10


def _pred_by_type(out) -> dict[str, np.ndarray]:
    return {t: np.array([(k.u, k.v) for k in out.keypoints if k.type == t]).reshape(-1, 2)
            for t in KEYPOINT_TYPES}


def evaluate(data_dir: Path, weights_dir: Path | None = None, split: str = "test",
             limit: int = 0, threads: int = 1, track_seeds: tuple[int, ...] = TRACK_SEEDS,
             progress: bool = True, graph_figure: Path | None = None):
    """The report of :mod:`topofold_perception.evaluate` (see the module docstring).
    ``track_seeds`` = () skips the tracking table; ``graph_figure`` also writes a picture of
    the assembled and the template graphs on one test frame of each kind."""
    import torch
    from tqdm import tqdm

    from topofold.measure import Report, percentiles
    from topofold_perception.data import read_frames
    from topofold_perception.evaluate_graph import (
        DATASET_AGGREGATES,
        DATASET_KINDS,
        ExtractionScore,
    )
    from topofold_perception.infer import WEIGHTS_DIR, Perceiver

    torch.set_num_threads(threads)
    perceiver = Perceiver.load(weights_dir)
    kp_score = KeypointScore()
    seg_score = SegmentationScore()
    extraction = ExtractionScore()
    by_kind: dict[str, tuple[KeypointScore, SegmentationScore]] = {}
    kind_frames: dict[str, int] = {}
    sample_frames: dict[str, object] = {}  # the first frame of each kind, for the figure
    times: list[float] = []
    frames = 0
    bar = tqdm(desc=f"eval perception ({split})", unit="frame", disable=not progress)
    for frame in read_frames(data_dir, split):
        t0 = time.perf_counter()
        out = perceiver.run(frame.rgb)
        times.append((time.perf_counter() - t0) * 1e3)
        pred = _pred_by_type(out)
        truth = frame_truth_by_type(frame)
        kinds = by_kind.setdefault(frame.kind, (KeypointScore(), SegmentationScore()))
        kind_frames[frame.kind] = kind_frames.get(frame.kind, 0) + 1
        for ks, ss in ((kp_score, seg_score), kinds):
            ks.add(pred, truth)
            ss.add(out.segmentation, frame.layers)
        extraction.add(out, frame)
        sample_frames.setdefault(frame.kind, frame)
        frames += 1
        bar.update()
        if limit and frames >= limit:
            break
    bar.close()
    if frames == 0:
        raise ValueError(f"no {split} frames in {data_dir}")
    weights = Path(weights_dir) if weights_dir else WEIGHTS_DIR
    seeds_arg = (f"{track_seeds[0]}..{track_seeds[-1]}" if track_seeds else "none")
    report = Report(command=f"topofold eval perception --data {data_dir} --split {split}"
                            + (f" --weights {weights_dir}" if weights_dir else "")
                            + (f" --limit {limit}" if limit else "")
                            + f" --track-seeds {seeds_arg}")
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
    for kind in [k for k in DATASET_KINDS if k in by_kind] + sorted(set(by_kind)
                                                                     - set(DATASET_KINDS)):
        ks, ss = by_kind[kind]
        kind_table.add(kind=kind, frames=kind_frames[kind],
                       vertex_f1_8px=ks.prf("vertex", 8.0)[2],
                       crease_f1_8px=ks.prf("crease", 8.0)[2],
                       sleeve_f1_8px=ks.prf("sleeve", 8.0)[2], mean_iou=ss.mean_iou())
    report.figure("mean_iou", seg_score.mean_iou())
    rates = extraction.add_table(report, f"graph extraction on {split}, from the network's "
                                         "keypoints and segmentation", order=DATASET_KINDS,
                                 aggregates=DATASET_AGGREGATES)
    cues = _render_cues(data_dir)
    report.figure("render_cues", cues)
    if track_seeds:
        _tracking(report, perceiver, track_seeds, progress, cues)
    _goals(report, kp_score, seg_score, rates)
    report.figure("frames", frames)
    report.figures.update(percentiles(times[1:] or times, "inference", "ms"))
    report.figure("threads", threads)
    report.figure("load_avg_1min_at_end", os.getloadavg()[0])  # busy cores stretch the times
    report.figure("weights", str(weights))
    if graph_figure is not None:
        from topofold_perception.geometry_cli import overlay_sheet

        overlay_sheet(list(sample_frames.values()), lambda f: perceiver.run(f.rgb),
                      str(graph_figure))
        report.figure("graph_figure", str(graph_figure))
    return report


def _render_cues(data_dir: Path) -> bool:
    """Whether the dataset was drawn with the render cues (its card says; a card written
    before they existed: no)."""
    import json

    card = Path(data_dir) / "card.json"
    return bool(card.exists() and json.loads(card.read_text()).get("render_cues", False))


def _tracking(report, perceiver, seeds: tuple[int, ...], progress: bool,
              render_cues: bool = False) -> None:
    """The tracking table over the scripted folds of ``seeds`` (rendered every tick, in the
    look of the dataset's render: with the render cues when ``render_cues``), the
    tracker seeded from the truth, from our assembly and from the template (see
    :func:`topofold_perception.evaluate_graph.tracking_table`)."""
    import sys

    from topofold_perception.assembly import assemble_output
    from topofold_perception.evaluate_graph import TRUTH_SEEDS, sim_frames, tracking_table
    from topofold_perception.template import fit_template
    from topofold_perception.types import CameraModel
    from topofold_sim.scenarios import FlingConfig
    from topofold_sim.session import SessionConfig, SimSession

    session = SimSession(SessionConfig(fling=FlingConfig(render_cues=render_cues)))
    camera = CameraModel.from_sim(session.cfg.sim.camera)
    outputs: dict[int, object] = {}  # one network run per seeding frame, shared by the methods

    def output_of(f):
        if id(f) not in outputs:
            outputs[id(f)] = perceiver.run(f.rgb)
        return outputs[id(f)]

    methods = {
        TRUTH_SEEDS: None,
        "assembly (ours)": lambda f: assemble_output(output_of(f), camera,
                                                     stamp_ns=f.truth.stamp_ns),
        "template baseline": lambda f: fit_template(output_of(f).keypoints, camera,
                                                    stamp_ns=f.truth.stamp_ns),
    }

    def episodes():
        for seed in seeds:  # one seed at a time: a fold's ticks are ~200 MB of images
            ticks: list = []
            t0 = time.perf_counter()
            sim_frames(seed, session, on_tick=ticks.append)
            if progress:
                print(f"tracking: seed {seed}, {sum(t.reseed for t in ticks)} folds, "
                      f"{len(ticks)} ticks rendered in {time.perf_counter() - t0:.0f} s",
                      file=sys.stderr)
            outputs.clear()
            yield f"seed {seed}", ticks, camera

    try:
        tracking_table(report, episodes(), methods=methods)
    finally:
        session.close()
    report.figure("tracking_seeds", f"{seeds[0]}..{seeds[-1]}")


def _goals(report, kp_score: KeypointScore, seg_score: SegmentationScore,
           rates: dict[str, dict[str, float]]) -> None:
    """Issue 5's targets against what this run measured."""
    table = report.table("goals (issue 5)", ["goal", "measured", "target", "met"])
    for t in KEYPOINT_TYPES:
        f1 = kp_score.prf(t, 8.0)[2]
        table.add(goal=f"{t} F1@8px", measured=f1, target=f">= {GOAL_F1_8PX}",
                  met="n/a (no such nodes)" if math.isnan(f1) else bool(f1 >= GOAL_F1_8PX))
    miou = seg_score.mean_iou()
    table.add(goal="mean IoU", measured=miou, target=f">= {GOAL_MEAN_IOU}",
              met=bool(miou >= GOAL_MEAN_IOU))
    ours, tpl = rates["assembly (ours)"], rates["template baseline"]
    for group in ("arm_out_of_view", "all"):
        if group in ours:
            table.add(goal=f"extraction success ({group})", measured=ours[group],
                      target=f">= {GOAL_EXTRACTION}", met=bool(ours[group] >= GOAL_EXTRACTION))
    if "occluded" in ours:
        gain = ours["occluded"] - tpl.get("occluded", 0.0)
        table.add(goal="extraction success over the template (occluded)", measured=gain,
                  target=f">= +{GOAL_EXTRACTION_GAIN}",
                  met=bool(gain >= GOAL_EXTRACTION_GAIN))
        report.figure("extraction_success_gain_occluded", gain)
    met = [r["met"] for r in table.rows if isinstance(r["met"], bool)]
    report.figure("goals_met", f"{sum(met)}/{len(met)}")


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
