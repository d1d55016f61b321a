"""Graph extraction and tracking, measured against the simulator's ground truth.

**Extraction success** (the issue's definition): the extracted graph has, per node type, as many
nodes as the ground truth shows (its *visible* nodes: no camera sees a node under a flap) and
the same connectivity (one connected graph, as the garment is one piece). Reported beside it:
*edge F1*, the extracted edges against the truth's visible structure (each truth region's visible
nodes joined in their contour order, a hidden node skipped), after matching the nodes by type
and pixel (Hungarian, at most ``match_px`` apart) — a stricter figure than the success rate.

**Tracking error**: pixel distance between a track and the truth node's pixel, over every frame
of whole folds, where both the truth and the tracker say the node is visible; also how many of
the truth's visible nodes the tracker kept visible (recall) and how many tracks it calls
visible on hidden nodes.

Frames and fold episodes can be made in-process from a :class:`~topofold_sim.session.SimSession`
(:func:`sim_frames`, :func:`sim_fold_episode`) or read from the perception dataset.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass

import numpy as np
from scipy.optimize import linear_sum_assignment

from msgs_json import NODE_TYPES, GarmentTruth, TopoGraph
from topofold.measure import Report
from topofold_perception.assembly import Extraction, assemble_output
from topofold_perception.template import fit_template
from topofold_perception.tracker import NodeTracker, TrackerConfig
from topofold_perception.types import CameraModel, PerceptionFrame, PerceptionOutput

# Frame kinds grouped as the issue reports them.
KIND_GROUPS = {"fling": "flat/fling", "sleeve_folded": "sleeve folded",
               "body_folded": "body folded"}
MATCH_PX = 8.0  # a node and a truth node further apart than this are not the same


@dataclass(frozen=True)
class StructureMatch:
    """How one extracted graph compares with the truth's visible structure."""

    ok: bool  # extraction returned a graph
    counts_equal: bool
    connected: bool
    edge_precision: float
    edge_recall: float
    failure: str  # the failure reason, "" if none

    @property
    def success(self) -> bool:
        return self.ok and self.counts_equal and self.connected

    @property
    def edge_f1(self) -> float:
        p, r = self.edge_precision, self.edge_recall
        return 0.0 if p + r == 0 else 2 * p * r / (p + r)


def visible_counts(truth: GarmentTruth) -> dict[str, int]:
    counts = dict.fromkeys(NODE_TYPES, 0)
    for n in truth.nodes:
        if n.visible and n.pixel is not None:
            counts[n.type] += 1
    return counts


def visible_edges(truth: GarmentTruth) -> set[frozenset[int]]:
    """Edges of the truth's visible structure: each region's visible nodes in contour order
    (a ring for a body region, a chain for a sleeve run)."""
    seen = {n.id for n in truth.nodes if n.visible and n.pixel is not None}
    edges: set[frozenset[int]] = set()
    for r in truth.regions:
        ids = [i for i in r.nodes if i in seen]
        ring = list(zip(ids, ids[1:], strict=False))
        if r.kind == "body" and len(ids) >= 3:
            ring.append((ids[-1], ids[0]))
        edges |= {frozenset(e) for e in ring if e[0] != e[1]}
    return edges


def is_connected(graph: TopoGraph) -> bool:
    ids = [n.id for n in graph.nodes]
    if not ids:
        return False
    adj: dict[int, set[int]] = {i: set() for i in ids}
    for e in graph.edges:
        adj[e.source].add(e.target)
        adj[e.target].add(e.source)
    seen, stack = {ids[0]}, [ids[0]]
    while stack:
        for j in adj[stack.pop()] - seen:
            seen.add(j)
            stack.append(j)
    return len(seen) == len(ids)


def match_nodes(graph: TopoGraph, truth: GarmentTruth, match_px: float = MATCH_PX
                ) -> dict[int, int]:
    """Graph node id -> truth node id, by type and pixel (Hungarian), within ``match_px``."""
    out: dict[int, int] = {}
    for t in NODE_TYPES:
        ours = [n for n in graph.nodes if n.type == t and n.visible and n.pixel is not None]
        theirs = [n for n in truth.nodes if n.type == t and n.visible and n.pixel is not None]
        if not ours or not theirs:
            continue
        cost = np.linalg.norm(np.array([n.pixel for n in ours])[:, None, :]
                              - np.array([n.pixel for n in theirs])[None, :, :], axis=2)
        rows, cols = linear_sum_assignment(cost)
        for a, b in zip(rows, cols, strict=True):
            if cost[a, b] <= match_px:
                out[ours[a].id] = theirs[b].id
    return out


def compare(extraction: Extraction | TopoGraph | None, truth: GarmentTruth,
            match_px: float = MATCH_PX) -> StructureMatch:
    """The extracted graph (or a failed extraction) against the truth's visible structure."""
    graph = extraction.graph if isinstance(extraction, Extraction) else extraction
    failure = (extraction.failure.reason if isinstance(extraction, Extraction)
               and extraction.failure else "")
    if graph is None:
        return StructureMatch(False, False, False, 0.0, 0.0, failure or "no graph")
    counts = dict.fromkeys(NODE_TYPES, 0)
    for n in graph.nodes:
        counts[n.type] += int(n.visible)
    counts_equal = counts == visible_counts(truth)
    match = match_nodes(graph, truth, match_px)
    ours = {frozenset((match[e.source], match[e.target])) for e in graph.edges
            if e.source in match and e.target in match}
    theirs = visible_edges(truth)
    shown = {n.id for n in graph.nodes if n.visible}
    n_ours = sum(e.source in shown and e.target in shown for e in graph.edges)
    precision = len(ours & theirs) / n_ours if n_ours else 0.0
    recall = len(ours & theirs) / len(theirs) if theirs else float(not graph.edges)
    return StructureMatch(True, counts_equal, is_connected(graph), precision, recall, failure)


# --- making outputs from the ground truth (until the learned half is wired in) ----------


@dataclass(frozen=True)
class TruthNoise:
    """Corruptions of ground-truth perception: pixel noise (px, std), a keypoint dropout
    probability, and a probability per label pixel on a class border of taking a neighbour's
    class (a rough segmentation edge)."""

    keypoint_std_px: float = 0.0
    dropout: float = 0.0
    border_flip: float = 0.0

    def __post_init__(self) -> None:
        if self.keypoint_std_px < 0 or not (0 <= self.dropout <= 1) or not (
                0 <= self.border_flip <= 1):
            raise ValueError(f"TruthNoise out of range: {self}")


def truth_output(frame: PerceptionFrame, noise: TruthNoise | None = None,
                 rng: np.random.Generator | None = None) -> PerceptionOutput:
    """A PerceptionOutput from the frame's visible truth keypoints and true layer image,
    optionally corrupted (seeded by ``rng``)."""
    from msgs_json import Keypoint

    noise = noise or TruthNoise()
    rng = rng or np.random.default_rng(frame.seed)
    h, w = frame.layers.shape
    kps = []
    for kp in frame.truth_keypoints():
        if noise.dropout and rng.random() < noise.dropout:
            continue
        du, dv = rng.normal(0, noise.keypoint_std_px, 2) if noise.keypoint_std_px else (0, 0)
        kps.append(Keypoint(type=kp.type, u=float(np.clip(kp.u + du, 0, w)),
                            v=float(np.clip(kp.v + dv, 0, h)), score=1.0, visible=True))
    seg = frame.layers.copy()
    if noise.border_flip:
        import cv2

        kernel = np.ones((3, 3), np.uint8)
        border = cv2.dilate(seg, kernel) != cv2.erode(seg, kernel)
        ys, xs = np.nonzero(border & (rng.random(seg.shape) < noise.border_flip))
        dy, dx = rng.integers(-1, 2, (2, len(ys)))
        seg[ys, xs] = frame.layers[np.clip(ys + dy, 0, h - 1), np.clip(xs + dx, 0, w - 1)]
    return PerceptionOutput(keypoints=tuple(kps), segmentation=seg)


# --- frames from the simulator ------------------------------------------------------------


def frame_of(obs, camera: CameraModel, seed: int, kind: str, split: str = "test"
             ) -> PerceptionFrame:
    """A PerceptionFrame of a SimSession observation."""
    return PerceptionFrame(rgb=obs.frame.rgb, layers=obs.labels.layers, truth=obs.truth,
                           camera=camera, seed=seed, kind=kind, split=split)


@dataclass(frozen=True)
class TrackedFrame:
    """One frame of a fold episode: the image, the truth graph (pixels + visibility) and
    whether an extraction runs on it (the arm is out of view: start and after each fold)."""

    rgb: np.ndarray
    truth: GarmentTruth
    reseed: bool


def sim_frames(seed: int, session=None, kinds: Sequence[str] = tuple(KIND_GROUPS),
               on_tick: Callable[[TrackedFrame], None] | None = None,
               max_ticks: int = 0) -> list[PerceptionFrame]:
    """Frames of the seeded fling (``fling``), after both sleeve folds (``sleeve_folded``) and
    after the body fold (``body_folded``), by the sim's scripted folds, each with the arm back
    home (out of view); ``on_tick`` receives every control tick's frame on the way (for
    tracking), the first of each fold marked for re-seeding; only the first ``max_ticks`` of
    them when it is not 0."""
    from topofold_sim import scripted
    from topofold_sim.session import SimSession

    session = session or SimSession()
    session.reset(seed)
    camera = CameraModel.from_sim(session.cfg.sim.camera)
    cfg = scripted.ScriptedFoldConfig()
    reseed = [True]
    sent = [0]

    def tick() -> None:
        if on_tick is not None and (not max_ticks or sent[0] < max_ticks):
            obs = session.observe()
            on_tick(TrackedFrame(obs.frame.rgb, obs.truth, reseed[0]))
            reseed[0] = False
            sent[0] += 1

    follower = scripted.ArmFollower(session, cfg, on_tick=tick if on_tick else None)
    frames: list[PerceptionFrame] = []
    if "fling" in kinds:
        frames.append(frame_of(session.observe(), camera, seed, "fling"))
    steps = scripted.plan_jacket_folds(session)
    want_body = "body_folded" in kinds
    for k, step in enumerate(steps):
        if step.name == "body":
            if not want_body:
                break
            step = scripted.plan_jacket_folds(session)[-1]
        reseed[0] = True  # an extraction before each fold (the arm is out of view)
        tick()
        scripted.run_fold(session, follower, step, cfg)
        follower.home()  # extraction runs with the arm out of view
        last_sleeve = step.name != "body" and (k + 1 == len(steps) or steps[k + 1].name
                                               == "body")
        if last_sleeve and "sleeve_folded" in kinds:
            frames.append(frame_of(session.observe(), camera, seed, "sleeve_folded"))
        if step.name == "body":
            frames.append(frame_of(session.observe(), camera, seed, "body_folded"))
    return frames


# --- extraction table --------------------------------------------------------------------


def _extract_assembly(output: PerceptionOutput, frame: PerceptionFrame) -> Extraction:
    return assemble_output(output, frame.camera, stamp_ns=frame.truth.stamp_ns)


def _extract_template(output: PerceptionOutput, frame: PerceptionFrame) -> Extraction:
    return fit_template(output.keypoints, frame.camera, stamp_ns=frame.truth.stamp_ns)


METHODS: dict[str, Callable[[PerceptionOutput, PerceptionFrame], Extraction]] = {
    "assembly (ours)": _extract_assembly,
    "template baseline": _extract_template,
}


def extraction_table(report: Report, frames: Iterable[PerceptionFrame],
                     make_output: Callable[[PerceptionFrame], PerceptionOutput],
                     title: str = "graph extraction") -> dict[str, dict[str, float]]:
    """Add the extraction table (success rate by frame kind, for the assembly and the template
    baseline) to ``report``; ``make_output(frame)`` is the perception under test (the learned
    half, or :func:`truth_output`). Returns {method: {group: success rate}}."""
    results: dict[str, dict[str, list[StructureMatch]]] = {m: {} for m in METHODS}
    failures: dict[str, dict[str, int]] = {m: {} for m in METHODS}
    timings_ms: dict[str, list[float]] = {}
    n_frames = 0
    for frame in frames:
        n_frames += 1
        output = make_output(frame)
        group = KIND_GROUPS.get(frame.kind, frame.kind)
        for name, method in METHODS.items():
            t0 = time.perf_counter()
            extraction = method(output, frame)
            timings_ms.setdefault(name, []).append((time.perf_counter() - t0) * 1e3)
            m = compare(extraction, frame.truth)
            results[name].setdefault(group, []).append(m)
            if m.failure:
                failures[name][m.failure] = failures[name].get(m.failure, 0) + 1
    table = report.table(f"{title} ({n_frames} frames): success = node counts per type and "
                         f"connectivity equal to the truth's visible graph",
                         ["method", "frames", "kind", "success_rate", "counts_equal",
                          "connected", "edge_f1", "ms_mean", "failures"])
    rates: dict[str, dict[str, float]] = {}
    order = [*dict.fromkeys([*KIND_GROUPS.values(), *[g for r in results.values()
                                                       for g in r]])]
    for name in METHODS:
        rates[name] = {}
        groups = [g for g in order if g in results[name]]
        for group in [*groups, "all"]:
            ms = (results[name][group] if group != "all"
                  else [m for g in groups for m in results[name][g]])
            if not ms:
                continue
            rate = float(np.mean([m.success for m in ms]))
            rates[name][group] = rate
            fails = ({} if group != "all" else failures[name])
            table.add(method=name, frames=len(ms), kind=group, success_rate=rate,
                      counts_equal=float(np.mean([m.counts_equal for m in ms])),
                      connected=float(np.mean([m.connected for m in ms])),
                      edge_f1=float(np.mean([m.edge_f1 for m in ms])),
                      ms_mean=float(np.mean(timings_ms[name])) if group == "all" else math.nan,
                      failures=", ".join(f"{k} {v}" for k, v in sorted(fails.items())) or "-")
        slug = "assembly" if name.startswith("assembly") else "template"
        report.figure(f"extraction_ms_mean_{slug}",
                      float(np.mean(timings_ms.get(name, [math.nan]))))
        for group, rate in rates[name].items():
            key = group.replace("/", "_").replace(" ", "_")
            report.figure(f"extraction_success_{slug}_{key}", rate)
    return rates


# --- tracking table ----------------------------------------------------------------------


@dataclass
class TrackingStats:
    """Accumulated per-frame tracking errors (px) and visibility agreement."""

    errors_px: list[float]
    truth_visible: int = 0
    kept_visible: int = 0
    tracked_on_hidden: int = 0
    tracked: int = 0
    frames: int = 0
    step_ms: list[float] | None = None


def track_episode(frames: Iterable[TrackedFrame], camera: CameraModel,
                  cfg: TrackerConfig | None = None,
                  seed_graph: Callable[[TrackedFrame], TopoGraph] | None = None,
                  stats: TrackingStats | None = None) -> TrackingStats:
    """Run the tracker over one episode: re-seeded on the frames marked ``reseed`` from
    ``seed_graph(frame)`` (default: the truth's visible nodes, so tracking is measured apart
    from extraction), compared with the truth on every other frame."""
    stats = stats or TrackingStats(errors_px=[], step_ms=[])
    tracker = NodeTracker(camera, cfg)
    seeded = False
    for f in frames:
        if f.reseed or not seeded:
            graph = seed_graph(f) if seed_graph else observed_from_truth(f.truth)
            tracker.seed(graph, f.rgb)
            seeded = True
            continue
        t0 = time.perf_counter()
        tracks = tracker.update(f.rgb, stamp_ns=f.truth.stamp_ns)
        if stats.step_ms is not None:
            stats.step_ms.append((time.perf_counter() - t0) * 1e3)
        stats.frames += 1
        truth = {n.id: n for n in f.truth.nodes}
        for t in tracks.tracks:
            n = truth.get(t.node_id)
            if n is None or n.pixel is None:
                continue
            stats.tracked += 1
            if n.visible:
                stats.truth_visible += 1
                if t.visible:
                    stats.kept_visible += 1
                    stats.errors_px.append(float(math.dist(t.pixel, n.pixel)))
            elif t.visible:
                stats.tracked_on_hidden += 1
    return stats


def observed_from_truth(truth: GarmentTruth) -> TopoGraph:
    """The truth graph's visible nodes as an observed graph (ids kept; no edges, no regions:
    what the tracker needs)."""
    from dataclasses import replace

    return TopoGraph(stamp_ns=truth.stamp_ns, frame_id=truth.frame_id, seq=truth.seq,
                     source="observed", nodes=tuple(replace(n, regions=()) for n in truth.nodes
                                                    if n.visible), edges=(), regions=())


def tracking_table(report: Report, episodes: Iterable[tuple[str, Iterable[TrackedFrame],
                                                             CameraModel]],
                   cfg: TrackerConfig | None = None) -> TrackingStats:
    """Add the tracking table (error px over whole folds, visible nodes only) to ``report``;
    ``episodes`` yields (name, frames, camera)."""
    total = TrackingStats(errors_px=[], step_ms=[])
    table = report.table("tracking over whole folds (truth-visible and tracked-visible nodes)",
                         ["episode", "frames", "error_px_mean", "error_px_p50",
                          "error_px_p95", "kept_visible", "visible_on_hidden"])

    def row(name: str, s: TrackingStats) -> None:
        e = np.asarray(s.errors_px)
        table.add(episode=name, frames=s.frames,
                  error_px_mean=float(e.mean()) if e.size else math.nan,
                  error_px_p50=float(np.percentile(e, 50)) if e.size else math.nan,
                  error_px_p95=float(np.percentile(e, 95)) if e.size else math.nan,
                  kept_visible=s.kept_visible / max(1, s.truth_visible),
                  visible_on_hidden=s.tracked_on_hidden / max(1, s.tracked - s.truth_visible))

    for name, frames, camera in episodes:
        s = track_episode(frames, camera, cfg)
        row(name, s)
        total.errors_px += s.errors_px
        total.step_ms += s.step_ms or []
        total.truth_visible += s.truth_visible
        total.kept_visible += s.kept_visible
        total.tracked_on_hidden += s.tracked_on_hidden
        total.tracked += s.tracked
        total.frames += s.frames
    row("all", total)
    e = np.asarray(total.errors_px)
    report.figure("tracking_error_px_mean", float(e.mean()) if e.size else math.nan)
    report.figure("tracking_error_px_p95", float(np.percentile(e, 95)) if e.size else math.nan)
    report.figure("tracking_kept_visible", total.kept_visible / max(1, total.truth_visible))
    report.figure("tracking_frames", total.frames)
    steps = np.asarray(total.step_ms or [])
    report.figure("tracker_step_ms_mean", float(steps.mean()) if steps.size else math.nan)
    return total


def sim_fold_episode(seed: int, session=None) -> tuple[list[PerceptionFrame],
                                                       Iterator[TrackedFrame]]:
    """Not lazy: runs the seeded folds, recording every tick (see :func:`sim_frames`)."""
    recorded: list[TrackedFrame] = []
    frames = sim_frames(seed, session, on_tick=recorded.append)
    return frames, iter(recorded)
