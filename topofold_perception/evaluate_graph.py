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
    if not graph.nodes:  # a graph, but nothing in it: as good as none
        return StructureMatch(True, visible_counts(truth) == dict.fromkeys(NODE_TYPES, 0),
                              False, 0.0, 0.0, failure or "empty_graph")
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


# Frame kinds of the perception dataset, in the order the tables list them, and the groups
# reported beside them: the occluded states (a sleeve or a flap over the body) and every state
# the system extracts in (the arm out of view: extraction never runs with the arm over the
# garment, DESIGN.md section 1).
DATASET_KINDS = ("fling", "sleeve_across", "sleeve_folded", "body_folded", "arm_in_view")
OCCLUDED_KINDS = ("sleeve_across", "sleeve_folded", "body_folded")
DATASET_AGGREGATES: dict[str, tuple[str, ...]] = {
    "occluded": OCCLUDED_KINDS,
    "arm_out_of_view": ("fling", *OCCLUDED_KINDS),
}


def method_slug(name: str) -> str:
    """"assembly (ours)" -> "assembly", "template baseline" -> "template" (figure names)."""
    return name.split()[0]


def group_key(group: str) -> str:
    return group.replace("/", "_").replace(" ", "_")


class ExtractionScore:
    """Extraction success of every method in :data:`METHODS`, accumulated frame by frame from
    the same perception output, grouped by ``group_of(frame.kind)``."""

    def __init__(self, group_of: Callable[[str], str] | None = None) -> None:
        self.group_of = group_of or (lambda kind: kind)
        self.results: dict[str, dict[str, list[StructureMatch]]] = {m: {} for m in METHODS}
        self.failures: dict[str, dict[str, dict[str, int]]] = {m: {} for m in METHODS}
        self.timings_ms: dict[str, list[float]] = {m: [] for m in METHODS}
        self.frames = 0

    def add(self, output: PerceptionOutput, frame: PerceptionFrame
            ) -> dict[str, StructureMatch]:
        """Extract with every method from ``output`` and compare with ``frame.truth``."""
        self.frames += 1
        group = self.group_of(frame.kind)
        out: dict[str, StructureMatch] = {}
        for name, method in METHODS.items():
            t0 = time.perf_counter()
            extraction = method(output, frame)
            self.timings_ms[name].append((time.perf_counter() - t0) * 1e3)
            m = compare(extraction, frame.truth)
            self.results[name].setdefault(group, []).append(m)
            if m.failure:
                fails = self.failures[name].setdefault(group, {})
                fails[m.failure] = fails.get(m.failure, 0) + 1
            out[name] = m
        return out

    def rate(self, method: str, groups: Iterable[str] | None = None) -> float:
        """Success rate of ``method`` over ``groups`` (all groups if None; NaN if no frame)."""
        ms = self._matches(method, groups)
        return float(np.mean([m.success for m in ms])) if ms else math.nan

    def _matches(self, method: str, groups: Iterable[str] | None) -> list[StructureMatch]:
        by_group = self.results[method]
        keys = list(by_group) if groups is None else [g for g in groups if g in by_group]
        return [m for g in keys for m in by_group[g]]

    def add_table(self, report: Report, title: str, order: Sequence[str] = (),
                  aggregates: dict[str, Sequence[str]] | None = None
                  ) -> dict[str, dict[str, float]]:
        """Add the table (one row per method and group, then the ``aggregates`` {name:
        groups}, then ``all``) and the figures ``extraction_success_{method}_{group}`` to
        ``report``. Returns {method: {group: success rate}}."""
        table = report.table(f"{title} ({self.frames} frames): success = node counts per "
                             "type and connectivity equal to the truth's visible graph",
                             ["method", "kind", "frames", "success_rate", "counts_equal",
                              "connected", "edge_f1", "ms_mean", "failures"])
        rates: dict[str, dict[str, float]] = {}
        seen = [g for r in self.results.values() for g in r]
        groups = [*dict.fromkeys([*[g for g in order if g in seen], *seen])]
        rows: list[tuple[str, Sequence[str] | None]] = [(g, (g,)) for g in groups]
        rows += [(name, tuple(gs)) for name, gs in (aggregates or {}).items()]
        rows.append(("all", None))
        for name in METHODS:
            rates[name] = {}
            for label, gs in rows:
                ms = self._matches(name, gs)
                if not ms:
                    continue
                rate = float(np.mean([m.success for m in ms]))
                rates[name][label] = rate
                fails: dict[str, int] = {}
                for g in (self.failures[name] if gs is None else gs):
                    for reason, n in self.failures[name].get(g, {}).items():
                        fails[reason] = fails.get(reason, 0) + n
                table.add(method=name, frames=len(ms), kind=label, success_rate=rate,
                          counts_equal=float(np.mean([m.counts_equal for m in ms])),
                          connected=float(np.mean([m.connected for m in ms])),
                          edge_f1=float(np.mean([m.edge_f1 for m in ms])),
                          ms_mean=(float(np.mean(self.timings_ms[name])) if gs is None
                                   else math.nan),
                          failures=", ".join(f"{k} {v}" for k, v in sorted(fails.items()))
                          or "-")
            slug = method_slug(name)
            report.figure(f"extraction_ms_mean_{slug}",
                          float(np.mean(self.timings_ms[name] or [math.nan])))
            for label, rate in rates[name].items():
                report.figure(f"extraction_success_{slug}_{group_key(label)}", rate)
        return rates


def extraction_table(report: Report, frames: Iterable[PerceptionFrame],
                     make_output: Callable[[PerceptionFrame], PerceptionOutput],
                     title: str = "graph extraction") -> dict[str, dict[str, float]]:
    """Add the extraction table (success rate by frame kind, for the assembly and the template
    baseline) to ``report``; ``make_output(frame)`` is the perception under test (the learned
    half, or :func:`truth_output`). Returns {method: {group: success rate}}."""
    score = ExtractionScore(lambda kind: KIND_GROUPS.get(kind, kind))
    for frame in frames:
        score.add(make_output(frame), frame)
    return score.add_table(report, title, order=tuple(KIND_GROUPS.values()))


# --- tracking table ----------------------------------------------------------------------


@dataclass
class TrackingStats:
    """Accumulated per-frame tracking errors (px) and visibility agreement.

    Counts are over (node, frame) pairs of the frames after a seed: ``truth_visible`` of the
    tracks on a truth node the truth shows, ``kept_visible`` of those the tracker calls visible
    (their errors are ``errors_px``), ``tracked_on_hidden`` of the tracks it calls visible on a
    hidden truth node; ``truth_nodes_visible`` of every truth node the truth shows and
    ``covered`` of those with a visible track (a node the seeding graph missed is not
    covered); ``unmatched_visible`` of visible tracks on no truth node (a spurious node)."""

    errors_px: list[float]
    truth_visible: int = 0
    kept_visible: int = 0
    tracked_on_hidden: int = 0
    tracked: int = 0
    frames: int = 0
    step_ms: list[float] | None = None
    truth_nodes_visible: int = 0
    covered: int = 0
    unmatched_visible: int = 0
    seeds: int = 0
    seed_failures: int = 0

    def merge(self, other: TrackingStats) -> None:
        """Add ``other``'s samples and counts to these."""
        self.errors_px += other.errors_px
        if self.step_ms is not None:
            self.step_ms += other.step_ms or []
        for name in ("truth_visible", "kept_visible", "tracked_on_hidden", "tracked", "frames",
                     "truth_nodes_visible", "covered", "unmatched_visible", "seeds",
                     "seed_failures"):
            setattr(self, name, getattr(self, name) + getattr(other, name))


def track_episode(frames: Iterable[TrackedFrame], camera: CameraModel,
                  cfg: TrackerConfig | None = None,
                  seed_graph: Callable[[TrackedFrame], TopoGraph] | None = None,
                  stats: TrackingStats | None = None,
                  extract: Callable[[TrackedFrame], Extraction] | None = None
                  ) -> TrackingStats:
    """Run the tracker over one episode, re-seeded on the frames marked ``reseed`` and
    compared with the truth on every other frame.

    The seeds: ``extract(frame)`` when given (an extraction from the image, its nodes matched
    to the truth's by type and pixel, :func:`match_nodes`; a failed extraction keeps the
    tracker on its previous graph, as the system does until an extraction succeeds), else
    ``seed_graph(frame)`` (node ids are truth ids), else the truth's visible nodes (tracking
    measured apart from extraction)."""
    stats = stats or TrackingStats(errors_px=[], step_ms=[])
    tracker = NodeTracker(camera, cfg)
    to_truth: dict[int, int] | None = None  # None: track ids are truth ids
    seeded = False
    for f in frames:
        if extract is not None and f.reseed:
            stats.seeds += 1
            ex = extract(f)
            if ex.graph is not None and ex.graph.nodes:
                tracker.seed(ex.graph, f.rgb)
                to_truth = match_nodes(ex.graph, f.truth)
                seeded = True
                continue
            stats.seed_failures += 1  # tracked on with the previous graph, if any
        elif extract is None and (f.reseed or not seeded):
            graph = seed_graph(f) if seed_graph else observed_from_truth(f.truth)
            tracker.seed(graph, f.rgb)
            seeded = True
            continue
        if not seeded:
            continue  # no graph yet: nothing to track (counted in seed_failures)
        t0 = time.perf_counter()
        tracks = tracker.update(f.rgb, stamp_ns=f.truth.stamp_ns)
        if stats.step_ms is not None:
            stats.step_ms.append((time.perf_counter() - t0) * 1e3)
        stats.frames += 1
        truth = {n.id: n for n in f.truth.nodes}
        shown = {i for i, n in truth.items() if n.visible and n.pixel is not None}
        covered: set[int] = set()
        for t in tracks.tracks:
            tid = t.node_id if to_truth is None else to_truth.get(t.node_id)
            n = truth.get(tid) if tid is not None else None
            if n is None or n.pixel is None:
                stats.unmatched_visible += int(t.visible)
                continue
            stats.tracked += 1
            if n.visible:
                stats.truth_visible += 1
                if t.visible:
                    stats.kept_visible += 1
                    covered.add(n.id)
                    stats.errors_px.append(float(math.dist(t.pixel, n.pixel)))
            elif t.visible:
                stats.tracked_on_hidden += 1
        stats.truth_nodes_visible += len(shown)
        stats.covered += len(covered & shown)
    return stats


def observed_from_truth(truth: GarmentTruth) -> TopoGraph:
    """The truth graph's visible nodes as an observed graph (ids kept; no edges, no regions:
    what the tracker needs)."""
    from dataclasses import replace

    return TopoGraph(stamp_ns=truth.stamp_ns, frame_id=truth.frame_id, seq=truth.seq,
                     source="observed", nodes=tuple(replace(n, regions=()) for n in truth.nodes
                                                    if n.visible), edges=(), regions=())


TRUTH_SEEDS = "tracker (truth seeds)"


def tracking_table(report: Report, episodes: Iterable[tuple[str, Iterable[TrackedFrame],
                                                             CameraModel]],
                   cfg: TrackerConfig | None = None,
                   methods: dict[str, Callable[[TrackedFrame], Extraction] | None] | None = None,
                   ) -> dict[str, TrackingStats]:
    """Add the tracking table (error px over whole folds, visible nodes only) to ``report``;
    ``episodes`` yields (name, frames, camera). ``methods``: {name: extract} — how each fold's
    first frame is turned into the tracker's seeds (None: the truth's visible nodes, the
    default and only method when not given); every method tracks the same frames. The figures
    of the truth-seeded tracker are ``tracking_*``, of another method ``tracking_*_{slug}``."""
    methods = methods or {TRUTH_SEEDS: None}
    totals = {m: TrackingStats(errors_px=[], step_ms=[]) for m in methods}
    table = report.table("tracking over whole folds (pixel error of truth-visible nodes that "
                         "the tracker calls visible)",
                         ["seeds", "episode", "frames", "error_px_mean", "error_px_p50",
                          "error_px_p95", "kept_visible", "covered", "visible_on_hidden",
                          "spurious_visible", "seed_failures"])

    def row(method: str, name: str, s: TrackingStats) -> None:
        e = np.asarray(s.errors_px)
        table.add(seeds=method, episode=name, frames=s.frames,
                  error_px_mean=float(e.mean()) if e.size else math.nan,
                  error_px_p50=float(np.percentile(e, 50)) if e.size else math.nan,
                  error_px_p95=float(np.percentile(e, 95)) if e.size else math.nan,
                  kept_visible=s.kept_visible / max(1, s.truth_visible),
                  covered=s.covered / max(1, s.truth_nodes_visible),
                  visible_on_hidden=s.tracked_on_hidden / max(1, s.tracked - s.truth_visible),
                  spurious_visible=s.unmatched_visible / max(1, s.frames),
                  seed_failures=f"{s.seed_failures}/{s.seeds}" if s.seeds else "-")

    for name, frames, camera in episodes:
        frames = list(frames)
        for method, extract in methods.items():
            s = track_episode(frames, camera, cfg, extract=extract)
            row(method, name, s)
            totals[method].merge(s)
    for method, total in totals.items():
        row(method, "all", total)
        suffix = "" if methods[method] is None else f"_{method_slug(method)}"
        e = np.asarray(total.errors_px)
        report.figure(f"tracking_error_px_mean{suffix}", float(e.mean()) if e.size else math.nan)
        report.figure(f"tracking_error_px_p95{suffix}",
                      float(np.percentile(e, 95)) if e.size else math.nan)
        report.figure(f"tracking_kept_visible{suffix}",
                      total.kept_visible / max(1, total.truth_visible))
        report.figure(f"tracking_covered{suffix}",
                      total.covered / max(1, total.truth_nodes_visible))
        if methods[method] is None:
            report.figure("tracking_frames", total.frames)
            steps = np.asarray(total.step_ms or [])
            report.figure("tracker_step_ms_mean",
                          float(steps.mean()) if steps.size else math.nan)
    return totals


def sim_fold_episode(seed: int, session=None) -> tuple[list[PerceptionFrame],
                                                       Iterator[TrackedFrame]]:
    """Not lazy: runs the seeded folds, recording every tick (see :func:`sim_frames`)."""
    recorded: list[TrackedFrame] = []
    frames = sim_frames(seed, session, on_tick=recorded.append)
    return frames, iter(recorded)
