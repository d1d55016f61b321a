"""``topofold bench perception``: time per frame of extraction and tracking at 256x256 on this
CPU, with the torch threads given (default 1: the other core is the rest of the system's).

**Extraction** (what the extractor node does with one image, the arm out of view): the network
(resize + ViT + heads, ``Perceiver.forward``), multi-peak decoding of the three heatmaps, the
segmentation argmax, graph assembly (occlusion rules, assignment, contours, 3D, edge features),
and their sum measured end to end (goal <= 100 ms); the template baseline's fit to the same
keypoints is listed beside it. Frames: the seeded flings of ``--states`` sim seeds, or the first
``--frames`` frames of a dataset split with the arm out of view (``--data``), cycled until
``--frames`` timings.

**Tracking** (what the tracker node does with every image): one ``NodeTracker.update`` (LK
forward and backward, the patch checks, re-acquisition of lost nodes; goal <= 10 ms), and
encoding its NodeTracks message, listed apart. Frames: the first ``--frames`` control ticks of
the seeded fling's first scripted fold, rendered (the arm moving in view), the tracker seeded
from the truth's visible nodes on the first.

The first timing of each part is a warm-up and left out. A benchmark, not a test: it reports.
"""

from __future__ import annotations

import os
import time
from collections.abc import Sequence
from pathlib import Path

from topofold.measure import Report, percentiles
from topofold_perception.evaluate_graph import TrackedFrame, observed_from_truth
from topofold_perception.types import CameraModel, PerceptionFrame

GOAL_EXTRACTION_MS = 100.0
GOAL_TRACKER_MS = 10.0
EXTRACTION_PARTS = ("network", "peaks", "segmentation", "assembly", "extraction_total",
                    "template_fit")
TRACKER_PARTS = ("tracker_update", "tracks_message")


class BenchInputError(ValueError):
    """Frames or settings the benchmark cannot run on."""


class _EnoughTicksError(Exception):
    """Raised from the fold's tick callback to stop the fold once the ticks are recorded."""


def sim_bench_frames(seed: int, states: int, ticks: int, session=None
                     ) -> tuple[list[PerceptionFrame], list[TrackedFrame], CameraModel]:
    """The flung jackets of seeds ``seed .. seed + states - 1`` (PerceptionFrames, kind
    ``fling``), the first ``ticks`` (>= 2) control ticks of seed ``seed``'s first scripted
    fold, rendered (TrackedFrames, the first marked for seeding; the fold is cut there), and
    the sim's camera."""
    from topofold_perception.evaluate_graph import frame_of
    from topofold_sim import scripted
    from topofold_sim.session import SimSession

    if ticks < 2 or states < 1:
        raise BenchInputError(f"sim frames need ticks >= 2 and states >= 1, got {ticks}, "
                              f"{states}")
    own = session is None
    session = session or SimSession()
    try:
        camera = CameraModel.from_sim(session.cfg.sim.camera)
        frames: list[PerceptionFrame] = []
        for s in range(seed + states - 1, seed - 1, -1):  # seed last: its fold follows
            session.reset(s)
            frames.insert(0, frame_of(session.observe(), camera, s, "fling"))
        recorded: list[TrackedFrame] = []

        def tick() -> None:
            obs = session.observe()
            recorded.append(TrackedFrame(obs.frame.rgb, obs.truth, not recorded))
            if len(recorded) >= ticks:
                raise _EnoughTicksError

        cfg = scripted.ScriptedFoldConfig()
        follower = scripted.ArmFollower(session, cfg, on_tick=tick)
        step = scripted.plan_jacket_folds(session)[0]
        tick()  # the fold's first frame: the arm still home
        try:
            scripted.run_fold(session, follower, step, cfg)
        except _EnoughTicksError:
            pass
    finally:
        if own:
            session.close()
    return frames, recorded, camera


def dataset_bench_frames(data_dir: Path, split: str, count: int) -> list[PerceptionFrame]:
    """The first ``count`` frames of ``split`` with the arm out of view."""
    from topofold_perception.data import read_frames

    out: list[PerceptionFrame] = []
    for f in read_frames(data_dir, split):
        if f.kind != "arm_in_view":
            out.append(f)
            if len(out) >= count:
                break
    if not out:
        raise BenchInputError(f"no {split} frames with the arm out of view in {data_dir}")
    return out


def time_extraction(perceiver, frames: Sequence[PerceptionFrame], count: int
                    ) -> dict[str, list[float]]:
    """``count`` + 1 extractions over ``frames`` (cycled), each part timed (ms); the first is
    the warm-up and dropped. {part: [ms per frame]} for :data:`EXTRACTION_PARTS`."""
    from topofold_perception.assembly import assemble_output
    from topofold_perception.template import fit_template

    if not frames or count < 1:
        raise BenchInputError("extraction timing needs at least one frame and count >= 1")
    times: dict[str, list[float]] = {p: [] for p in EXTRACTION_PARTS}
    for k in range(count + 1):
        f = frames[k % len(frames)]
        t0 = time.perf_counter()
        out = perceiver.run(f.rgb)
        assemble_output(out, f.camera, stamp_ns=f.truth.stamp_ns)
        t1 = time.perf_counter()
        fit_template(out.keypoints, f.camera, stamp_ns=f.truth.stamp_ns)
        t2 = time.perf_counter()
        if k == 0:
            continue
        for part in ("network", "peaks", "segmentation"):
            times[part].append(out.timings_ms[part])
        times["extraction_total"].append((t1 - t0) * 1e3)
        times["assembly"].append((t1 - t0) * 1e3 - out.timings_ms["total"])
        times["template_fit"].append((t2 - t1) * 1e3)
    return times


def time_tracking(ticks: Sequence[TrackedFrame], camera: CameraModel
                  ) -> dict[str, list[float]]:
    """The tracker seeded from the truth on the first tick, then one update per tick (ms);
    the first update is the warm-up and dropped. {part: [ms]} for :data:`TRACKER_PARTS`."""
    from msgs_json import encode
    from topofold_perception.tracker import NodeTracker

    if len(ticks) < 2:
        raise BenchInputError(f"tracking needs at least 2 frames, got {len(ticks)}")
    tracker = NodeTracker(camera)
    tracker.seed(observed_from_truth(ticks[0].truth), ticks[0].rgb)
    times: dict[str, list[float]] = {p: [] for p in TRACKER_PARTS}
    for k, f in enumerate(ticks[1:]):
        t0 = time.perf_counter()
        tracks = tracker.update(f.rgb, stamp_ns=f.truth.stamp_ns, seq=k)
        t1 = time.perf_counter()
        encode(tracks)
        t2 = time.perf_counter()
        if k == 0 and len(ticks) > 2:
            continue
        times["tracker_update"].append((t1 - t0) * 1e3)
        times["tracks_message"].append((t2 - t1) * 1e3)
    return times


def bench_report(perceiver, frames: Sequence[PerceptionFrame], ticks: Sequence[TrackedFrame],
                 camera: CameraModel, count: int, command: str, source: str) -> Report:
    """The benchmark's report from prepared frames (``camera``: the ticks' camera)."""
    ext = time_extraction(perceiver, frames, count)
    trk = time_tracking(ticks, camera)
    report = Report(command=command)
    report.figure("frames_source", source)
    report.figure("extraction_frames", len(ext["extraction_total"]))
    report.figure("distinct_states", len(frames))
    report.figure("tracker_frames", len(trk["tracker_update"]))
    table = report.table(f"time per frame (ms, CPU, {perceiver.image_px}x{perceiver.image_px} "
                         "network input)",
                         ["part", "frames", "mean", "p50", "p95", "max", "goal_ms", "ratio_p95"])
    goals = {"extraction_total": GOAL_EXTRACTION_MS, "tracker_update": GOAL_TRACKER_MS}
    for part, samples in [*ext.items(), *trk.items()]:
        stats = percentiles(samples, part, "ms")
        goal = goals.get(part)
        p95 = stats[f"{part}_ms_p95"]
        table.add(part=part, frames=len(samples), mean=stats[f"{part}_ms_mean"],
                  p50=stats[f"{part}_ms_p50"], p95=p95, max=stats[f"{part}_ms_max"],
                  goal_ms=goal if goal else "-",
                  ratio_p95=p95 / goal if goal else "-")
        report.figure(f"{part}_ms_p50", stats[f"{part}_ms_p50"])
        report.figure(f"{part}_ms_p95", p95)
    for part, goal in goals.items():
        p95 = report.figures[f"{part}_ms_p95"]
        report.figure(f"{part}_meets_goal_p95", "yes" if p95 <= goal else "no")
    report.figure("note", "extraction_total = network + peaks + segmentation + assembly, "
                          "end to end; template_fit (the baseline) and tracks_message "
                          "(encoding NodeTracks) are listed apart")
    return report


def bench_perception(frames: int = 50, weights_dir: Path | None = None,
                     data_dir: Path | None = None, split: str = "test", seed: int = 0,
                     states: int = 3, threads: int = 1) -> Report:
    """``topofold bench perception`` (see the module docstring)."""
    import torch

    from topofold_perception.infer import WEIGHTS_DIR, Perceiver

    if frames < 1 or states < 1:
        raise BenchInputError(f"--frames {frames} and --states {states} must be >= 1")
    load_start = os.getloadavg()[0]
    torch.set_num_threads(threads)
    perceiver = Perceiver.load(weights_dir)
    sim_states, ticks, camera = sim_bench_frames(seed, 1 if data_dir else states, frames + 2)
    if data_dir is not None:
        ext_frames = dataset_bench_frames(data_dir, split, frames)
        source = f"{data_dir} ({split}, arm out of view)"
    else:
        ext_frames = sim_states
        source = f"sim flings of seeds {seed}..{seed + states - 1}"
    command = (f"topofold bench perception --frames {frames} --seed {seed}"
               + (f" --data {data_dir} --split {split}" if data_dir else f" --states {states}")
               + (f" --weights {weights_dir}" if weights_dir else "")
               + (f" --threads {threads}" if threads != 1 else ""))
    report = bench_report(perceiver, ext_frames, ticks, camera, frames, command, source)
    report.figure("tracker_source", f"the first {len(ticks)} ticks of seed {seed}'s first "
                                    "scripted fold")
    report.figure("torch_threads", threads)
    report.figure("weights", str(Path(weights_dir) if weights_dir else WEIGHTS_DIR))
    # other processes on the cores stretch every time: say how busy the machine was
    report.figure("cpu_cores", os.cpu_count() or 0)
    report.figure("load_avg_1min_at_start", load_start)
    report.figure("load_avg_1min_at_end", os.getloadavg()[0])
    return report
