"""The extraction schedule and the tracker's queue in the extractor's order
(topofold_perception.schedule), which the nodes and the in-process run share."""

from __future__ import annotations

import pytest

from msgs_json import ExtractionStatus
from topofold_perception.schedule import ExtractionSchedule, InExtractorOrder

S = 1_000_000_000  # one second in ns


def test_between_folds_extracts_until_a_success_then_only_while_the_controller_asks() -> None:
    sched = ExtractionSchedule("between_folds", period_s=1.0)
    sched.on_status("approach")
    assert sched.skip_reason(0) == ""  # nothing extracted yet: the stage does not matter
    assert not sched.stage_matters
    sched.on_extracted(0)
    assert sched.stage_matters
    assert "stage is 'approach'" in sched.skip_reason(S // 30)
    sched.on_status("extract")
    assert "within 1 s" in sched.skip_reason(S // 2)  # the period, in ROS time
    assert sched.skip_reason(S) == ""
    always = ExtractionSchedule("always", period_s=0.0)
    always.on_extracted(0)
    always.on_status("lift")
    assert always.skip_reason(1) == "" and not always.stage_matters
    with pytest.raises(ValueError, match="extract_when='sometimes'"):
        ExtractionSchedule("sometimes")


def _verdict(stamp: int, outcome: str, graph_seq: int | None = None) -> ExtractionStatus:
    return ExtractionStatus(stamp_ns=stamp, frame_id="camera_color_optical", seq=0,
                            outcome=outcome, graph_seq=graph_seq, reason="")


class _Graph:
    def __init__(self, stamp_ns: int, seq: int) -> None:
        self.stamp_ns, self.seq = stamp_ns, seq


def test_images_are_taken_in_order_once_their_verdict_and_graph_are_in() -> None:
    q = InExtractorOrder(wait_s=5.0)
    q.push_image(1, "im1", now=0.0)
    q.push_image(2, "im2", now=0.0)
    assert q.take(0.1) == [] and q.waiting == 2  # no verdict on image 1 yet
    q.on_verdict(_verdict(2, "skipped"))
    assert q.take(0.1) == []  # image 2's verdict does not let image 1 be skipped over
    q.on_verdict(_verdict(1, "extracted", 7))
    assert q.take(0.1) == []  # extracted: its graph is not here yet
    q.on_graph(_Graph(1, 7))
    taken = q.take(0.2)
    assert [(t.kind, t.stamp_ns, t.image) for t in taken] == [("seed", 1, "im1"),
                                                              ("track", 2, "im2")]
    assert taken[0].graph.seq == 7 and taken[1].graph is None
    assert not any(t.timed_out for t in taken) and q.waiting == 0


def test_a_failed_or_missing_verdict_tracks_and_a_wait_is_bounded() -> None:
    q = InExtractorOrder(wait_s=5.0)
    q.push_image(1, "im1", now=0.0)
    q.on_verdict(_verdict(1, "failed"))
    assert [(t.kind, t.timed_out) for t in q.take(0.0)] == [("track", False)]
    q.push_image(2, "im2", now=1.0)
    assert q.take(5.9) == []
    assert [(t.kind, t.stamp_ns, t.timed_out) for t in q.take(6.0)] == [("track", 2, True)]
    q.push_image(3, "im3", now=7.0)
    q.on_verdict(_verdict(3, "extracted", 9))  # its graph never comes: tracked, in time
    assert [(t.kind, t.timed_out) for t in q.take(12.0)] == [("track", True)]


def test_a_graph_of_an_image_never_received_seeds_the_next_image() -> None:
    q = InExtractorOrder(wait_s=5.0)
    q.on_verdict(_verdict(1, "extracted", 3))  # this node missed image 1 (it came up late)
    q.on_graph(_Graph(1, 3))
    q.push_image(2, "im2", now=0.0)
    q.on_verdict(_verdict(2, "skipped"))
    taken = q.take(0.0)
    assert [(t.kind, t.stamp_ns) for t in taken] == [("track", 2)]
    assert taken[0].graph.seq == 3  # seed with it, then track image 2
    q.push_image(3, "im3", now=0.0)
    q.on_verdict(_verdict(3, "skipped"))
    assert q.take(0.0)[0].graph is None  # seeded once


def test_old_verdicts_and_graphs_are_forgotten() -> None:
    q = InExtractorOrder(keep=8)
    for s in range(20):
        q.on_verdict(_verdict(s, "skipped"))
        q.on_graph(_Graph(s, s))
    assert len(q._verdicts) == 8 and min(q._verdicts) == 12
    assert len(q._graphs) == 8
