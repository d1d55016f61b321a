"""The perception eval's graph-extraction metric on hand-made frames whose answer is known, the
eval run end to end on a tiny rendered dataset, and the perception benchmark on two frames —
with a random-initialised network saved to tmp_path, so nothing here depends on the committed
weights."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from msgs_json import GarmentTruth, GraphEdge, GraphNode, Keypoint, Region
from topofold.measure import Report
from topofold_perception.evaluate_graph import (
    DATASET_AGGREGATES,
    DATASET_KINDS,
    ExtractionScore,
    TrackedFrame,
    track_episode,
)
from topofold_perception.types import CameraModel, PerceptionFrame, PerceptionOutput
from topofold_sim.camera import CameraConfig

CAMERA = CameraModel.from_sim(CameraConfig())
BODY_0 = 2
CORNERS = ((61.0, 61.0), (179.0, 61.0), (179.0, 199.0), (61.0, 199.0))  # the ring's order


def _body_label() -> np.ndarray:
    seg = np.zeros((CAMERA.height, CAMERA.width), np.uint8)
    seg[60:200, 60:180] = BODY_0
    return seg


def _truth() -> GarmentTruth:
    """One flat body region, its four corners (vertex nodes) in a ring."""
    p = CAMERA.pixel_to_table(np.array(CORNERS))
    nodes = tuple(GraphNode(id=i, type="vertex", p=tuple(map(float, p[i])),
                            velocity=(0.0, 0.0, 0.0), h=0.0,
                            p_c=tuple(map(float, p.mean(axis=0))), regions=(0,),
                            pixel=CORNERS[i], visible=True) for i in range(4))
    edges = []
    for i in range(4):
        j = (i + 1) % 4
        d = float(np.linalg.norm(p[i] - p[j]))
        edges.append(GraphEdge(source=i, target=j, length=d, stretch=1.0, d_ij=d,
                               p_ij=tuple(map(float, (p[i] + p[j]) / 2)), r_ij=(0.0, 0.0, 0.0)))
    return GarmentTruth(stamp_ns=0, frame_id="table", seq=0, source="truth", nodes=nodes,
                        edges=tuple(edges), regions=(Region(id=0, kind="body", layer=0,
                                                            nodes=(0, 1, 2, 3)),),
                        area_m2=0.1, flat_area_m2=0.1, max_diameter_m=0.5)


def _frame(kind: str) -> PerceptionFrame:
    rgb = np.zeros((CAMERA.height, CAMERA.width, 3), np.uint8)
    return PerceptionFrame(rgb=rgb, layers=_body_label(), truth=_truth(), camera=CAMERA,
                           seed=0, kind=kind, split="test")


def _output(corners) -> PerceptionOutput:
    kps = tuple(Keypoint(type="vertex", u=u, v=v, score=1.0, visible=True) for u, v in corners)
    return PerceptionOutput(keypoints=kps, segmentation=_body_label())


def test_extraction_success_on_hand_made_frames() -> None:
    """Four frames with known answers for the assembly: all four corners (success, twice), a
    corner missed (counts differ: failure), no keypoints (failure, and the template fails too,
    for the same reason)."""
    score = ExtractionScore()
    right = score.add(_output(CORNERS), _frame("fling"))["assembly (ours)"]
    assert right.success and right.edge_f1 == 1.0
    missed = score.add(_output(CORNERS[:3]), _frame("fling"))["assembly (ours)"]
    assert not missed.success and not missed.counts_equal
    assert score.add(_output(CORNERS), _frame("body_folded"))["assembly (ours)"].success
    empty = score.add(_output(()), _frame("arm_in_view"))
    assert not any(m.success for m in empty.values())
    assert empty["template baseline"].failure == "too_few_keypoints"
    assert empty["assembly (ours)"].failure  # says why (a failure or an empty graph)

    report = Report(command="test")
    rates = score.add_table(report, "hand-made", order=DATASET_KINDS,
                            aggregates=DATASET_AGGREGATES)
    ours = rates["assembly (ours)"]
    assert ours == {"fling": 0.5, "body_folded": 1.0, "arm_in_view": 0.0, "occluded": 1.0,
                    "arm_out_of_view": pytest.approx(2 / 3), "all": 0.5}
    assert report.figures["extraction_success_assembly_occluded"] == 1.0
    assert report.figures["extraction_success_assembly_all"] == 0.5
    assert math.isnan(score.rate("assembly (ours)", ["sleeve_folded"]))  # no such frames
    rows = {(r["method"], r["kind"]): r for r in report.tables[0].rows}
    assert rows[("template baseline", "arm_in_view")]["failures"] == "too_few_keypoints 1"
    assert rows[("assembly (ours)", "fling")]["frames"] == 2
    assert [r["kind"] for r in report.tables[0].rows if r["method"] == "assembly (ours)"] == [
        "fling", "body_folded", "arm_in_view", "occluded", "arm_out_of_view", "all"]


def test_tracking_seeded_by_a_failed_extraction_tracks_nothing() -> None:
    """An extractor that never gives a graph: every fold counts a seed failure, no frame is
    tracked, and no truth node is covered."""
    from topofold_perception.assembly import assemble_output

    frame = _frame("fling")
    ticks = [TrackedFrame(frame.rgb, frame.truth, k == 0) for k in range(3)]
    nothing = PerceptionOutput(keypoints=(), segmentation=np.zeros_like(_body_label()))
    stats = track_episode(ticks, CAMERA, extract=lambda f: assemble_output(nothing, CAMERA))
    assert (stats.seeds, stats.seed_failures, stats.frames, stats.covered) == (1, 1, 0, 0)
    good = track_episode(ticks, CAMERA, extract=lambda f: assemble_output(_output(CORNERS),
                                                                           CAMERA))
    assert good.seed_failures == 0 and good.frames == 2
    assert good.truth_nodes_visible == 8 and good.unmatched_visible == 0


@pytest.fixture(scope="module")
def random_weights(tmp_path_factory):
    """A random-initialised PerceptionNet (its heatmaps start near 0: no keypoints)."""
    from topofold_perception.models import PerceptionNet, checkpoint

    torch.manual_seed(0)
    out = tmp_path_factory.mktemp("weights")
    torch.save(checkpoint(PerceptionNet()), out / "perception.pt")
    return out


@pytest.fixture(scope="module")
def sim_bench(random_weights):
    from topofold_perception.bench import sim_bench_frames

    return sim_bench_frames(seed=0, states=1, ticks=4)


def test_bench_on_two_frames_reports_every_part(random_weights, sim_bench) -> None:
    from topofold_perception.bench import (
        EXTRACTION_PARTS,
        TRACKER_PARTS,
        BenchInputError,
        bench_report,
        time_tracking,
    )
    from topofold_perception.infer import Perceiver

    torch.set_num_threads(1)
    frames, ticks, camera = sim_bench
    assert [f.kind for f in frames] == ["fling"] and len(ticks) == 4 and ticks[0].reseed
    report = bench_report(Perceiver.load(random_weights), frames, ticks, camera, count=2,
                          command="test", source="sim")
    for part in (*EXTRACTION_PARTS, *TRACKER_PARTS):
        for q in ("p50", "p95"):
            value = report.figures[f"{part}_ms_{q}"]
            assert isinstance(value, float) and value >= 0.0, (part, q, value)
    assert report.figures["extraction_frames"] == 2 and report.figures["tracker_frames"] == 2
    assert report.figures["extraction_total_ms_p50"] >= report.figures["network_ms_p50"]
    assert report.figures["extraction_total_meets_goal_p95"] in ("yes", "no")
    assert {r["part"] for r in report.tables[0].rows} == {*EXTRACTION_PARTS, *TRACKER_PARTS}
    with pytest.raises(BenchInputError, match="at least 2"):
        time_tracking(ticks[:1], camera)


def test_eval_perception_end_to_end_on_a_tiny_dataset(tmp_path, random_weights) -> None:
    """Two rendered test frames through the whole eval (no tracking folds: too slow here)."""
    from topofold_perception.data import record_episode
    from topofold_perception.evaluate import evaluate

    record_episode(seed=9, k=9, out_dir=tmp_path, max_frames=2)  # k = 9: the test split
    report = evaluate(tmp_path, random_weights, "test", track_seeds=(), progress=False)
    figures = report.figures
    assert figures["frames"] == 2
    # no keypoints from the random net: every extraction fails, and says why
    assert figures["extraction_success_assembly_all"] == 0.0
    assert figures["extraction_success_template_all"] == 0.0
    titles = [t.title for t in report.tables]
    assert any(t.startswith("graph extraction on test") for t in titles)
    assert titles[-1] == "goals (issue 5)"
    goals = {r["goal"]: r["met"] for r in report.tables[-1].rows}
    assert goals["extraction success (arm_out_of_view)"] is False
    assert "--track-seeds none" in report.command
    assert figures["render_cues"] is False  # no card: the default render's folds


@pytest.mark.parametrize("cues", [False, True])
def test_eval_perception_tracks_over_folds_in_the_datasets_render(tmp_path, monkeypatch,
                                                                   cues) -> None:
    """The tracking table's sim draws its folds in the look the dataset's card names (a
    stand-in session records its config and stops the folds before any physics)."""
    import json

    import topofold_sim.session as session_module
    from topofold.measure import Report
    from topofold_perception.evaluate import _render_cues, _tracking

    class StopError(Exception):
        pass

    made = []

    class StandIn:
        def __init__(self, cfg=None) -> None:
            self.cfg, self.closed = cfg or session_module.SessionConfig(), False
            made.append(self)

        def reset(self, *args, **kwargs):
            raise StopError

        def close(self) -> None:
            self.closed = True

    assert _render_cues(tmp_path) is False  # no card: the default render
    (tmp_path / "card.json").write_text(json.dumps({"render_cues": cues}))
    monkeypatch.setattr(session_module, "SimSession", StandIn)
    with pytest.raises(StopError):
        _tracking(Report(command="test"), None, (1,), False, _render_cues(tmp_path))
    assert len(made) == 1 and made[0].cfg.fling.render_cues is cues and made[0].closed
