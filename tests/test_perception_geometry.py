"""The geometric half of perception: occlusion rules, graph assembly, the template baseline, the
tracker and the camera bridge's core, on hand-made label images, synthetic images and frames
rendered by the sim (ground-truth keypoints and segmentation)."""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np
import pytest

from msgs_json import Keypoint, TopoGraph, decode, encode
from topofold_perception.assembly import (
    AssemblyConfig,
    assemble,
    assemble_output,
    draw_graph,
    find_pieces,
    occluded_pieces_join,
)
from topofold_perception.bridge import (
    BridgeError,
    FrameSource,
    calibration_yaml,
    decode_image,
    load_calibration,
)
from topofold_perception.evaluate_graph import (
    TrackedFrame,
    TruthNoise,
    compare,
    observed_from_truth,
    sim_frames,
    track_episode,
    truth_output,
)
from topofold_perception.template import default_template, fit_template
from topofold_perception.tracker import NodeTracker, TrackerConfig, tracked_graph
from topofold_perception.types import CameraModel
from topofold_sim.camera import CameraConfig

BACKGROUND, SLEEVE, BODY_0, BODY_1 = 0, 1, 2, 3
CAMERA = CameraModel.from_sim(CameraConfig())


def kp(t: str, u: float, v: float) -> Keypoint:
    return Keypoint(type=t, u=float(u), v=float(v), score=1.0, visible=True)


# --- sim frames (one seeded fling, folded by the sim's scripted folds) --------------------


def _frames_by_kind(seed: int, **kw) -> dict:
    from topofold_sim.session import SimSession

    session = SimSession()
    try:
        return {f.kind: f for f in sim_frames(seed, session, **kw)}
    finally:
        session.close()


@pytest.fixture(scope="module")
def sim_run():
    ticks: list[TrackedFrame] = []
    return _frames_by_kind(0, on_tick=ticks.append, max_ticks=240), ticks


@pytest.fixture(scope="module")
def sim_run_seed1():
    return _frames_by_kind(1, kinds=("sleeve_folded", "body_folded"))


# With the contacts corrected in turn (up to ecfc3b5), seed 0's scripted sleeve fold landed a
# crease endpoint on the silhouette's edge, where the banding rule finds no second layer beside
# it ("crease keypoint 18 ... belongs to no region"; over seeds 0..5, 8 of 10 folded frames had
# the truth's structure, the misses seed 0's sleeve fold and seed 3's body fold). With the
# averaged contacts the same fold leaves its crease inside the fabric and assembles; the rule's
# weakness on the silhouette's edge stays. The folded kinds are checked on seeds 0 and 1.


@pytest.mark.parametrize("kind", [
    "fling",
    "sleeve_folded",
    "body_folded",
    "sleeve_folded@1", "body_folded@1"])
def test_assembly_on_sim_frames_has_the_truth_structure(sim_run, sim_run_seed1,
                                                         kind: str) -> None:
    frame = sim_run_seed1[kind.split("@")[0]] if kind.endswith("@1") else sim_run[0][kind]
    kind = kind.split("@")[0]
    ex = assemble_output(truth_output(frame), frame.camera)
    assert ex.ok, ex.failure
    m = compare(ex, frame.truth)
    assert m.counts_equal and m.connected, (ex.graph.count_by_type(), m)
    assert ex.graph.source == "observed" and not ex.graph.invariant_errors()
    assert decode(encode(ex.graph)) == ex.graph
    if kind == "fling":  # the flat jacket: the exact ground-truth graph, edge for edge
        assert m.edge_precision == 1.0 and m.edge_recall == 1.0
        assert sorted(r.kind for r in ex.graph.regions) == ["body", "sleeve", "sleeve"]
    if kind == "body_folded":  # the banding rule joins the layers: a crease in two regions
        creases = [n for n in ex.graph.nodes if n.type == "crease"]
        assert any(len(n.regions) == 2 for n in creases), creases
        assert m.edge_recall > 0.3


def test_decoder_tuned_for_extraction_drops_a_spurious_peak(sim_run) -> None:
    """Heatmaps drawn from the fling's truth plus a weak vertex blob mid-body: the F1 start
    (threshold 0.2) keeps the blob and the graph has a vertex too many; tuned for extraction,
    the vertex decoder no longer finds it and the frame assembles into the truth's
    structure."""
    from topofold_perception.peaks import PeakConfig, decode_peaks
    from topofold_perception.train import heatmap_targets, tune_peaks_for_extraction
    from topofold_perception.types import KEYPOINT_TYPES

    frame = sim_run[0]["fling"]
    h, w = frame.layers.shape
    side = 64
    stride = w / side
    assert h / stride == side, "a square frame keeps one stride (the sim camera's is square)"
    pts = np.array([(k.u, k.v, KEYPOINT_TYPES.index(k.type)) for k in frame.truth_keypoints()])
    heats = heatmap_targets([pts], side, stride, sigma=1.0)
    ys, xs = np.nonzero(frame.layers == BODY_0)
    cx, cy = xs.mean() / stride - 0.5, ys.mean() / stride - 0.5
    grid = np.arange(side)
    heats[0, 0] = np.maximum(heats[0, 0], 0.25 * np.exp(-((grid[None, :] - cx) ** 2 + (
        grid[:, None] - cy) ** 2) / 2.0))
    start = dict.fromkeys(KEYPOINT_TYPES, PeakConfig(threshold=0.2, k_h=0.3))
    chosen, found = tune_peaks_for_extraction(heats, [frame.layers], [frame], start,
                                              rounds=1, progress=False)
    assert found == {"successes_start": 0, "successes": 1, "frames": 1,
                     "successes_starts": [0]}
    truth_vertices = int((pts[:, 2] == 0).sum())
    assert len(decode_peaks(heats[0, 0], start["vertex"])) == truth_vertices + 1
    assert len(decode_peaks(heats[0, 0], chosen["vertex"])) == truth_vertices
    assert chosen["crease"] == start["crease"] and chosen["sleeve"] == start["sleeve"]
    # of several starts the ascent takes the one that assembles the most frames
    again, found = tune_peaks_for_extraction(heats, [frame.layers], [frame], [start, chosen],
                                             rounds=1, progress=False)
    assert found["successes_starts"] == [0, 1] and found["successes_start"] == 1
    assert again == chosen


def test_assembly_geometry_is_on_the_table(sim_run) -> None:
    frame = sim_run[0]["fling"]
    # the truth's own pixels (a sleeve run evened out moves its middle nodes off them)
    ex = assemble_output(truth_output(frame), frame.camera,
                         AssemblyConfig(even_sleeve_runs=False))
    truth = {tuple(np.round(n.pixel, 3)): n for n in frame.truth.nodes}
    errors = [np.linalg.norm(np.subtract(n.p[:2], truth[tuple(np.round(n.pixel, 3))].p[:2]))
              for n in ex.graph.nodes]
    assert max(errors) < 0.01  # a flat garment: the table plane is right to a centimetre
    for e in ex.graph.edges:
        assert e.stretch == pytest.approx(1.0) and e.d_ij == pytest.approx(e.length)
        assert np.linalg.norm(e.r_ij) in (pytest.approx(0.0), pytest.approx(1.0))


def test_noisy_truth_inputs_and_dropout(sim_run) -> None:
    frame = sim_run[0]["fling"]
    rng = np.random.default_rng(3)
    noisy = truth_output(frame, TruthNoise(keypoint_std_px=1.0, border_flip=0.2), rng)
    m = compare(assemble_output(noisy, frame.camera), frame.truth)
    assert m.success and m.edge_f1 > 0.9
    # a dropped keypoint: the counts no longer equal the truth's, so the extraction is judged
    # failed (the metric can fail)
    out = truth_output(frame)
    fewer = type(out)(keypoints=out.keypoints[1:], segmentation=out.segmentation)
    assert not compare(assemble_output(fewer, frame.camera), frame.truth).success


def test_template_fits_flat_but_cannot_fold(sim_run) -> None:
    flat, folded = sim_run[0]["fling"], sim_run[0]["body_folded"]
    ex = fit_template(flat.truth_keypoints(), flat.camera)
    assert ex.ok and len(ex.graph.nodes) == 16 and not ex.graph.invariant_errors()
    assert compare(ex, flat.truth).success
    ex_f = fit_template(folded.truth_keypoints(), folded.camera)
    assert ex_f.graph is None or ex_f.graph.count_by_type()["crease"] == 0
    assert not compare(ex_f, folded.truth).success


def _upscaled(frame, k: int):
    """``frame``'s truth-derived PerceptionOutput and camera as a k times larger image of the
    same view (nearest-neighbour labels, keypoints and intrinsics times k)."""
    out = truth_output(frame)
    seg = cv2.resize(out.segmentation, None, fx=k, fy=k, interpolation=cv2.INTER_NEAREST)
    kps = tuple(dataclasses.replace(p, u=p.u * k, v=p.v * k) for p in out.keypoints)
    cam = dataclasses.replace(frame.camera, width=frame.camera.width * k,
                              height=frame.camera.height * k,
                              K=np.diag([k, k, 1.0]) @ frame.camera.K)
    return dataclasses.replace(out, keypoints=kps, segmentation=seg), cam


def _structure(graph: TopoGraph) -> tuple:
    return (graph.count_by_type(), sorted((e.source, e.target) for e in graph.edges))


def test_assembly_scales_its_pixel_settings_with_the_image(sim_run) -> None:
    """The same view at 2x and 3x the sim's 256 px (a camera of another resolution) gives the
    same graph, node for node, at the same table positions; the settings taken as pixels of
    the larger image (``reference_px`` 0) break most of them apart."""
    unscaled_same = 0
    for kind, frame in sim_run[0].items():
        base = assemble_output(truth_output(frame), frame.camera)
        assert base.ok, (kind, base.failure)
        for k in (2, 3):
            out, cam = _upscaled(frame, k)
            ex = assemble_output(out, cam)
            assert ex.ok, (kind, k, ex.failure)
            assert _structure(ex.graph) == _structure(base.graph), (kind, k)
            for a, b in zip(ex.graph.nodes, base.graph.nodes, strict=True):
                assert np.linalg.norm(np.subtract(a.p, b.p)) < 1e-3, (kind, k, a.id)
            raw = assemble_output(out, cam, AssemblyConfig(reference_px=0))
            unscaled_same += raw.ok and _structure(raw.graph) == _structure(base.graph)
    assert unscaled_same <= 2, unscaled_same  # of 6: scaling is what keeps them
    scaled = AssemblyConfig().for_image(640, 480)
    factor = np.sqrt(640 * 480) / 256
    assert scaled.sleeve_gap_px == pytest.approx(60.0 * factor)
    assert scaled.min_piece_px == round(12 * factor ** 2) and scaled.max_turn_deg == 50.0
    assert AssemblyConfig().for_image(256, 256) == AssemblyConfig()
    flat = sim_run[0]["fling"]
    out, cam = _upscaled(flat, 2)
    fit = fit_template(out.keypoints, cam)  # the baseline scales its settings too
    assert fit.ok and compare(fit, flat.truth).success


def _upscaled_ticks(ticks: list[TrackedFrame], k: int) -> list[TrackedFrame]:
    out = []
    for t in ticks:
        nodes = tuple(dataclasses.replace(n, pixel=None if n.pixel is None else
                                          (n.pixel[0] * k, n.pixel[1] * k))
                      for n in t.truth.nodes)
        rgb = cv2.resize(t.rgb, None, fx=k, fy=k, interpolation=cv2.INTER_CUBIC)
        out.append(TrackedFrame(rgb, dataclasses.replace(t.truth, nodes=nodes), t.reseed))
    return out


def test_tracker_scales_its_windows_with_the_image(sim_run) -> None:
    """The sim fold at twice the resolution, tracked with the settings scaled (windows 41 px,
    forward-backward 3 px, ...), errs as at 256 px in image-relative terms; with the 256 px
    settings taken as pixels of the larger image it keeps fewer nodes."""
    _, ticks = sim_run
    cam2 = dataclasses.replace(CAMERA, width=512, height=512,
                               K=np.diag([2.0, 2.0, 1.0]) @ CAMERA.K)
    cfg2 = NodeTracker(cam2).cfg
    assert (cfg2.window_px, cfg2.patch_px, cfg2.max_reacquire_px) == (41, 41, 16.0)
    assert NodeTracker(CAMERA).cfg == TrackerConfig()
    big = _upscaled_ticks(ticks, 2)
    base = track_episode(ticks, CAMERA)
    scaled = track_episode(big, cam2)
    raw = track_episode(big, cam2, TrackerConfig(reference_px=0))
    kept = {name: st.kept_visible / st.truth_visible
            for name, st in (("base", base), ("scaled", scaled), ("raw", raw))}
    errors = np.asarray(scaled.errors_px) / 2  # in pixels at 256
    assert np.median(errors) < 1.0 and np.percentile(errors, 90) < 5.0
    assert abs(kept["scaled"] - kept["base"]) < 0.1, kept
    assert kept["raw"] < kept["scaled"] - 0.03, kept  # measured 0.763 against 0.820


def test_template_recovers_a_known_similarity() -> None:
    tpl = default_template()
    pts = tpl.points_m - tpl.points_m.mean(axis=0)
    angle, scale, shift = 0.6, 250.0, np.array([120.0, 130.0])
    for mirror in (False, True):
        r = np.array([[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]]) * scale
        m = r @ np.diag([-1.0 if mirror else 1.0, -1.0])
        uv = pts @ m.T + shift
        ex = fit_template([kp(t, u, v) for t, (u, v) in zip(tpl.types, uv, strict=True)],
                          CAMERA)
        got = np.array([n.pixel for n in ex.graph.nodes])
        # the jacket is left-right symmetric: a node may take its mirror twin's place
        nearest = np.linalg.norm(got[:, None] - uv[None], axis=2).min(axis=1)
        assert nearest.max() < 1e-6 and all(n.visible for n in ex.graph.nodes)


# --- occlusion rules on hand-made label images --------------------------------------------


def _canvas() -> np.ndarray:
    return np.zeros((CAMERA.height, CAMERA.width), np.uint8)


def test_rule1_occluded_pieces_join_only_through_upper_fabric() -> None:
    seg = _canvas()
    seg[60:120, 60:180] = BODY_0
    seg[120:140, 40:200] = SLEEVE  # a sleeve across the body
    seg[140:200, 60:180] = BODY_0
    pieces = [p for p in find_pieces(seg, 12) if p.cls == BODY_0]
    assert len(pieces) == 2
    upper = (seg > 0) & (seg != BODY_0)
    assert occluded_pieces_join(pieces[0].mask, pieces[1].mask, upper)
    gap = seg.copy()
    gap[120:140] = 0  # background between them: two garments, not one occluded
    assert not occluded_pieces_join(pieces[0].mask, pieces[1].mask, (gap > 0) & (gap != BODY_0))
    # assembled: one body region around both pieces, the sleeve's root on it
    kps = [kp("vertex", 61, 61), kp("vertex", 179, 61), kp("vertex", 179, 199),
           kp("vertex", 61, 199), kp("sleeve", 60, 130), kp("sleeve", 45, 130)]
    ex = assemble(kps, seg, CAMERA)
    assert ex.ok, ex.failure
    body = [r for r in ex.graph.regions if r.kind == "body"]
    assert len(body) == 1 and set(body[0].nodes) >= {0, 1, 2, 3}
    assert [r.nodes for r in ex.graph.regions if r.kind == "sleeve"] == [(4, 5)]


def test_body_pieces_parted_by_the_arm_are_one_region() -> None:
    """The arm across the body is background in the segmentation and parts the body's label
    (25 of the 69 test frames with the arm in view failed so, session 29): body pieces near
    each other are one region, with one outline round both."""
    seg = _canvas()
    seg[60:110, 60:180] = BODY_0
    seg[134:200, 60:180] = BODY_0  # a 24 px band of background: the arm
    kps = [kp("vertex", 61, 61), kp("vertex", 179, 61), kp("vertex", 179, 199),
           kp("vertex", 61, 199)]
    before = assemble(kps, seg, CAMERA, AssemblyConfig(near_pieces_px=0))
    assert not before.ok and before.failure.reason in ("disconnected", "too_few_keypoints")
    ex = assemble(kps, seg, CAMERA)
    assert ex.ok, ex.failure
    body = [r for r in ex.graph.regions if r.kind == "body"]
    assert len(body) == 1 and sorted(body[0].nodes) == [0, 1, 2, 3]
    # the ring goes round the body, not across it: each corner joins its two neighbours
    ring = {frozenset((e.source, e.target)) for e in ex.graph.edges}
    assert ring == {frozenset(p) for p in ((0, 1), (1, 2), (2, 3), (3, 0))}
    # and its outline runs round both pieces (a corridor over the arm), not the larger alone
    outline = next(r.outline for r in ex.regions if r.kind == "body")
    assert outline[:, 1].min() < 70 and outline[:, 1].max() > 190
    # pieces of different layer classes join too; pieces farther apart than near_pieces_px
    # do not (the frame fails, as before)
    seg[134:200, 60:180] = BODY_1
    assert assemble(kps, seg, CAMERA).ok
    assert not assemble(kps, seg, CAMERA, AssemblyConfig(near_pieces_px=20)).ok


def _folded_canvas() -> np.ndarray:
    seg = _canvas()
    seg[60:200, 60:180] = BODY_0  # the body...
    seg[130:200, 60:180] = BODY_1  # ...its lower half with a flap folded over it
    return seg


def test_rule2_crease_in_the_band_keeps_two_regions_joined() -> None:
    seg = _folded_canvas()
    corners = [kp("vertex", 61, 61), kp("vertex", 179, 61), kp("vertex", 179, 199),
               kp("vertex", 61, 199)]
    creases = [kp("crease", 60.5, 130.5), kp("crease", 179.5, 130.5)]
    ex = assemble(corners + creases, seg, CAMERA)
    assert ex.ok, ex.failure
    body = sorted((r for r in ex.graph.regions if r.kind == "body"), key=lambda r: r.nodes)
    assert len(body) == 2
    assert {4, 5} <= set(body[0].nodes) and {4, 5} <= set(body[1].nodes)
    assert {n.id: len(n.regions) for n in ex.graph.nodes if n.type == "crease"} == {4: 2, 5: 2}
    flap = next(r for r in body if 2 in r.nodes)
    assert flap.layer == 1 and set(flap.nodes) == {2, 3, 4, 5}
    # the flap's fabric lies one layer up
    assert ex.graph.node(2).h > ex.graph.node(0).h
    # no crease near the band: one top fabric over more layers, one region
    ex1 = assemble(corners, seg, CAMERA)
    assert ex1.ok and len([r for r in ex1.graph.regions if r.kind == "body"]) == 1
    # a crease far from the upper fabric is not a fold of this pair
    # (by default dropped, with the reason, and the frame assembled without it)
    far = assemble(corners + [kp("crease", 120, 80)], seg, CAMERA,
                   AssemblyConfig(lower_reach_px=40.0, drop_unplaced_creases=False))
    assert not far.ok and far.failure.reason == "unassigned_keypoint"
    far = assemble(corners + [kp("crease", 120, 80)], seg, CAMERA,
                   AssemblyConfig(lower_reach_px=40.0))
    assert far.ok, far.failure
    assert [n.type for n in far.graph.nodes] == [n.type for n in ex1.graph.nodes]
    assert any("crease keypoint at (120.0, 80.0)" in d and "no two layers" in d
               for d in far.dropped)


def test_surplus_sleeve_detections_are_thinned_into_one_run() -> None:
    """A sleeve's heatmap is a ridge: more peaks than the sleeve has nodes split its run in two,
    the outer part hanging free (a disconnected graph, seen on 7 of 20 fresh flings); joined to
    the run it continues and thinned to max_run_nodes, it is one sleeve from armhole to cuff."""
    seg = _canvas()
    seg[60:200, 60:180] = BODY_0
    seg[120:137, 180:262] = SLEEVE
    corners = [kp("vertex", 61, 61), kp("vertex", 179, 61), kp("vertex", 179, 199),
               kp("vertex", 61, 199)]
    us = [181, 197, 203, 212, 221, 236, 251, 259]
    sleeve = [Keypoint(type="sleeve", u=float(u), v=128.0, score=s, visible=True)
              for u, s in zip(us, [1.0, 0.9, 0.5, 0.8, 0.9, 0.9, 0.6, 1.0], strict=True)]
    unjoined = assemble(corners + sleeve, seg, CAMERA, AssemblyConfig(join_runs=False))
    assert unjoined.failure is not None and unjoined.failure.reason == "disconnected"
    ex = assemble(corners + sleeve, seg, CAMERA)
    assert ex.ok, ex.failure
    runs = [r for r in ex.graph.regions if r.kind == "sleeve"]
    assert len(runs) == 1 and len(runs[0].nodes) == AssemblyConfig().max_run_nodes
    ends = [ex.graph.node(runs[0].nodes[k]).pixel[0] for k in (0, -1)]
    assert ends == [181.0, 259.0]  # the armhole and the cuff are never thinned
    assert len(ex.dropped) == len(us) - 4 and all("surplus" in d for d in ex.dropped)
    assert any("(203.0" in d for d in ex.dropped)  # the weak duplicate went
    # a cuff detected just past the label's end (within off_garment_px) is the run's tip
    past = [*sleeve[:-1], Keypoint(type="sleeve", u=267.0, v=128.0, score=1.0, visible=True)]
    ex2 = assemble(corners + past, seg, CAMERA)
    assert ex2.ok, ex2.failure
    run = next(r for r in ex2.graph.regions if r.kind == "sleeve")
    assert ex2.graph.node(run.nodes[-1]).pixel[0] == 267.0


def _sleeve_runs_of(ex) -> list[list[float]]:
    assert ex.ok, ex.failure
    return [[ex.graph.node(n).pixel[0] for n in r.nodes] for r in ex.graph.regions
            if r.kind == "sleeve"]


def test_a_sleeve_leaving_the_image_has_its_cuff_out_of_view() -> None:
    """The truth shows no node out of view, and a sleeve's last sample is its cuff: a run whose
    sleeve fabric leaves the image beyond its tip holds one sleeve node fewer, and its tip may
    be the one thinned (the network fires along the visible stretch as on a whole sleeve). A
    sleeve that ends inside the image, or only grazes its edge, keeps its four."""
    corners = [kp("vertex", 61, 61), kp("vertex", 179, 61), kp("vertex", 179, 199),
               kp("vertex", 61, 199)]
    us, scores = [181, 207, 233, 250], [1.0, 0.9, 0.9, 0.7]
    sleeve = [Keypoint(type="sleeve", u=float(u), v=128.0, score=sc, visible=True)
              for u, sc in zip(us, scores, strict=True)]
    seg = _canvas()
    seg[60:200, 60:180] = BODY_0
    seg[120:137, 180:256] = SLEEVE  # out of the image at the right
    ex = assemble(corners + sleeve, seg, CAMERA)
    assert _sleeve_runs_of(ex) == [[181.0, 207.0, 233.0]]
    assert any("(250.0, 128.0)" in d and "surplus" in d for d in ex.dropped)
    off = assemble(corners + sleeve, seg, CAMERA, AssemblyConfig(out_of_view_px=0.0))
    assert [len(r) for r in _sleeve_runs_of(off)] == [4]
    inside = seg.copy()
    inside[120:137, 252:256] = BACKGROUND  # the cuff ends 2 px inside the image
    assert [len(r) for r in _sleeve_runs_of(assemble(corners + sleeve, inside, CAMERA))] == [4]
    grazing = inside.copy()
    grazing[128:130, 252:256] = SLEEVE  # 2 px of fabric reach the edge: not out of view
    assert [len(r) for r in _sleeve_runs_of(assemble(corners + sleeve, grazing, CAMERA))] == [4]


def test_thinning_a_sleeve_out_of_view_never_parts_its_run() -> None:
    """Seed 16's fling in the loop: thinning the closest pair of a run leaving the image would
    leave a step longer than sleeve_gap_px, the run fell apart and every extraction failed as
    disconnected. The detection nearest the edge goes instead, and the run stays whole."""
    seg = _canvas()
    seg[60:200, 20:100] = BODY_0
    seg[120:137, 100:256] = SLEEVE  # out of the image at the right
    corners = [kp("vertex", 21, 61), kp("vertex", 99, 61), kp("vertex", 99, 199),
               kp("vertex", 21, 199)]
    us, scores = [101, 140, 146, 205, 250], [1.0, 0.9, 0.7, 0.9, 0.8]
    sleeve = [Keypoint(type="sleeve", u=float(u), v=128.0, score=sc, visible=True)
              for u, sc in zip(us, scores, strict=True)]
    ex = assemble(corners + sleeve, seg, CAMERA)
    runs = _sleeve_runs_of(ex)
    assert len(runs) == 1 and runs[0][0] == 101.0 and len(runs[0]) == 3, runs
    steps = np.diff(runs[0])
    assert steps.max() <= AssemblyConfig().sleeve_gap_px, runs


def test_a_second_peak_on_an_armhole_is_dropped() -> None:
    """A lone sleeve detection within duplicate_root_px of another run's root is a second peak
    on that armhole (the truth's armholes have another sleeve node that close in 1.4 % of
    cases): the weaker goes, and the graph keeps one sleeve, not a second of one node."""
    seg = _canvas()
    seg[60:200, 60:180] = BODY_0
    seg[120:137, 180:240] = SLEEVE
    corners = [kp("vertex", 61, 61), kp("vertex", 179, 61), kp("vertex", 179, 199),
               kp("vertex", 61, 199)]
    sleeve = [kp("sleeve", u, 128) for u in (181, 200, 219, 238)]
    second = Keypoint(type="sleeve", u=176.0, v=121.0, score=0.6, visible=True)
    ex = assemble(corners + sleeve + [second], seg, CAMERA)
    assert _sleeve_runs_of(ex) == [[181.0, 200.0, 219.0, 238.0]]
    assert any("(176.0, 121.0)" in d for d in ex.dropped)
    off = assemble(corners + sleeve + [second], seg, CAMERA,
                   AssemblyConfig(duplicate_root_px=0.0))
    assert sorted(len(r) for r in _sleeve_runs_of(off)) == [1, 4]


def test_a_whole_sleeve_run_places_its_middle_nodes_at_equal_arc_length() -> None:
    """The sleeve's samples are equally spaced along its axis and the heatmap's ridge places
    them least well along it: a run of max_run_nodes sleeve nodes keeps its armhole and cuff
    and evens out the nodes between along the run (even_sleeve_runs); a shorter run, where a
    node may be missing, and a run with a crease keep the peaks' pixels."""
    from topofold_perception.assembly import even_along

    bent = np.array([[0.0, 0.0], [1.0, 0.0], [3.0, 0.0], [3.0, 3.0]])
    np.testing.assert_allclose(even_along(bent), [[0, 0], [2, 0], [3, 1], [3, 3]])
    np.testing.assert_array_equal(even_along(np.zeros((3, 2))), np.zeros((3, 2)))
    seg = _canvas()
    seg[60:200, 60:180] = BODY_0
    seg[120:137, 180:262] = SLEEVE
    corners = [kp("vertex", 61, 61), kp("vertex", 179, 61), kp("vertex", 179, 199),
               kp("vertex", 61, 199)]

    def run_us(us: list[float], cfg: AssemblyConfig | None = None) -> list[float]:
        ex = assemble(corners + [kp("sleeve", u, 128) for u in us], seg, CAMERA, cfg)
        assert ex.ok, ex.failure
        (run,) = [r for r in ex.graph.regions if r.kind == "sleeve"]
        return [ex.graph.node(n).pixel[0] for n in run.nodes]

    np.testing.assert_allclose(run_us([181, 191, 236, 259]), [181, 207, 233, 259])
    assert run_us([181, 191, 236, 259], AssemblyConfig(even_sleeve_runs=False)) == \
        [181, 191, 236, 259]
    assert run_us([181, 215, 259]) == [181, 215, 259]  # three nodes: one may be hidden


def test_sleeve_runs_hold_at_most_max_run_creases_crease_nodes() -> None:
    """Crease peaks along a sleeve (a decoder that fires on every wrinkle): every keypoint is
    covered by exactly one run and no run takes more than max_run_creases of them, which
    bounds the paths enumerated (unbounded, runs through freely turning crease nodes grew
    combinatorially: 73 s for one test frame with 7 crease peaks, 0.9 s with the bound)."""
    from topofold_perception.assembly import sleeve_path_cover

    fabric = np.zeros((140, 300), bool)
    fabric[60:80, 20:280] = True
    uv = np.array([[25.0, 70.0], [275.0, 70.0]] + [[40.0 + 30 * k, 66.0 + 8 * (k % 2)]
                                                  for k in range(8)])
    types = ["sleeve", "sleeve"] + ["crease"] * 8
    ids = list(range(len(uv)))
    for bound in (1, 2, 3):
        runs = sleeve_path_cover(ids, uv, types, fabric, AssemblyConfig(max_run_creases=bound))
        assert sorted(i for r in runs for i in r) == ids
        assert max(sum(types[i] == "crease" for i in r) for r in runs) <= bound
    with pytest.raises(ValueError, match="max_run_creases"):
        AssemblyConfig(max_run_creases=0)


def test_failures_say_why() -> None:
    ex = assemble([kp("vertex", 10, 10)], _canvas(), CAMERA)
    assert ex.failure.reason == "no_garment" and "no garment" in ex.failure.message
    bad = assemble([], np.zeros((10, 10), np.uint8), CAMERA)
    assert bad.failure.reason == "bad_input" and "calibration" in bad.failure.message
    seg = _canvas()
    seg[60:200, 60:180] = BODY_0
    few = assemble([kp("vertex", 61, 61)], seg, CAMERA)
    assert few.failure.reason == "too_few_keypoints" and "retry" in few.failure.message
    none = assemble([], seg, CAMERA)  # a garment in view, no keypoints: a failure, not a graph
    assert not none.ok and none.failure.reason == "too_few_keypoints", none
    seg[100:110, 200:250] = SLEEVE  # a sleeve lying apart, its keypoints unjoinable
    apart = assemble([kp("vertex", 61, 61), kp("vertex", 179, 61), kp("vertex", 179, 199),
                      kp("sleeve", 230, 105), kp("sleeve", 245, 105)], seg, CAMERA)
    assert apart.failure.reason == "disconnected" and "2 parts" in apart.failure.message
    off = assemble([kp("vertex", 61, 61), kp("vertex", 179, 61), kp("vertex", 5, 5)], seg,
                   CAMERA)
    assert off.ok and len(off.dropped) == 1 and "off the garment" in off.dropped[0]


def test_overlay_draws_the_graph(sim_run) -> None:
    frame = sim_run[0]["fling"]
    ex = assemble_output(truth_output(frame), frame.camera)
    img = draw_graph(frame.rgb, ex.graph, frame.layers, scale=2)
    assert img.shape == (2 * frame.rgb.shape[0], 2 * frame.rgb.shape[1], 3)
    plain = cv2.resize(frame.rgb, None, fx=2, fy=2, interpolation=cv2.INTER_NEAREST)
    assert (img != plain).any(axis=2).mean() > 0.02


# --- tracker ---------------------------------------------------------------------------


def _texture(seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    noise = rng.integers(0, 255, (64, 64, 3), dtype=np.uint8)
    return cv2.GaussianBlur(cv2.resize(noise, (256, 256), interpolation=cv2.INTER_LINEAR),
                            (5, 5), 0)


def _graph(points: list[tuple[float, float]]) -> TopoGraph:
    from msgs_json import GraphNode

    nodes = tuple(GraphNode(id=i, type="vertex", p=(0.0, 0.0, 0.0), velocity=(0.0, 0.0, 0.0),
                            h=0.0, p_c=(0.0, 0.0, 0.0), regions=(), pixel=p, visible=True)
                  for i, p in enumerate(points))
    return TopoGraph(stamp_ns=0, frame_id="table", seq=7, source="observed", nodes=nodes,
                     edges=(), regions=())


def test_tracker_follows_a_moving_texture() -> None:
    base = _texture()
    points = [(80.0, 90.0), (150.5, 120.25), (170.0, 60.0)]
    tracker = NodeTracker(CAMERA)
    tracker.seed(_graph(points), base)
    step = np.array([1.7, -1.1])
    for k in range(1, 11):
        shift = np.float32([[1, 0, step[0] * k], [0, 1, step[1] * k]])
        tracks = tracker.update(cv2.warpAffine(base, shift, (256, 256),
                                               borderMode=cv2.BORDER_REFLECT), stamp_ns=k)
    assert tracks.graph_seq == 7 and not tracks.invariant_errors()
    for t, p in zip(tracks.tracks, points, strict=True):
        assert t.visible and t.confidence > 0.5
        assert np.linalg.norm(np.subtract(t.pixel, np.add(p, 10 * step))) < 0.3


def test_forward_backward_rejects_an_occluded_node() -> None:
    base = _texture(1)
    points = [(80.0, 90.0), (170.0, 170.0)]
    tracker = NodeTracker(CAMERA)
    tracker.seed(_graph(points), base)
    occluded = base.copy()
    occluded[150:195, 150:195] = _texture(2)[150:195, 150:195]  # something else on top
    t = tracker.update(occluded).tracks
    assert t[0].visible and not t[1].visible and t[1].confidence == 0.0
    assert t[1].pixel == pytest.approx(points[1])  # held where it was last seen
    t = tracker.update(base).tracks  # the occluder leaves: the node is found again
    assert t[1].visible and np.linalg.norm(np.subtract(t[1].pixel, points[1])) < 0.3


def test_a_lost_node_found_far_from_where_it_was_held_stays_lost() -> None:
    """Fabric under an occluder mostly stays put: a node found again farther than
    ``max_reacquire_px`` from where it was held is not taken back (the eval's folds:
    Lucas-Kanade from the last-seen image landed 28 px off on the same fabric)."""
    noise = np.random.default_rng(3).integers(0, 255, (32, 32, 3), dtype=np.uint8)
    base = cv2.GaussianBlur(cv2.resize(noise, (256, 256), interpolation=cv2.INTER_CUBIC),
                            (15, 15), 0)  # coarse: Lucas-Kanade reaches 12 px
    point = (128.0, 128.0)
    occluded = base.copy()
    occluded[100:156, 100:156] = 0
    moved = cv2.warpAffine(base, np.float32([[1, 0, 12], [0, 1, 0]]), (256, 256),
                           borderMode=cv2.BORDER_REFLECT)  # came back 12 px to the right
    found = {}
    for limit in (0.0, 8.0):
        tracker = NodeTracker(CAMERA, TrackerConfig(max_reacquire_px=limit))
        tracker.seed(_graph([point]), base)
        assert not tracker.update(occluded).tracks[0].visible
        found[limit] = tracker.update(moved).tracks[0]
    assert found[0.0].visible  # no limit: taken 12 px away
    assert np.linalg.norm(np.subtract(found[0.0].pixel, (140.0, 128.0))) < 0.5
    assert not found[8.0].visible and found[8.0].pixel == pytest.approx(point)
    assert TrackerConfig().max_reacquire_px == 8.0


def test_tracker_on_a_sim_fold(sim_run) -> None:
    _, ticks = sim_run
    stats = track_episode(ticks, CAMERA)
    assert stats.frames >= 200
    errors = np.asarray(stats.errors_px)
    assert np.median(errors) < 1.0 and np.percentile(errors, 90) < 5.0
    assert stats.kept_visible / stats.truth_visible > 0.4  # a node lost by a fold stays lost


def test_tracked_graph_moves_the_observed_graph(sim_run) -> None:
    frame = sim_run[0]["fling"]
    graph = assemble_output(truth_output(frame), frame.camera).graph
    tracker = NodeTracker(frame.camera)
    tracker.seed(graph, frame.rgb)
    shifted = cv2.warpAffine(frame.rgb, np.float32([[1, 0, 2], [0, 1, 0]]), (256, 256),
                             borderMode=cv2.BORDER_REPLICATE)
    tracks = tracker.update(shifted, stamp_ns=graph.stamp_ns + 33_000_000)
    moved = tracked_graph(graph, tracks, frame.camera, previous=graph)
    assert moved.source == "tracked" and not moved.invariant_errors()
    seen = [n for n in moved.nodes if n.visible]
    assert len(seen) > len(moved.nodes) // 2
    for n in seen:  # 2 px right = table +x
        assert n.velocity[0] > 0
    with pytest.raises(ValueError, match="cannot move graph"):
        other = observed_from_truth(frame.truth)
        tracked_graph(type(other)(**{**other.__dict__, "seq": graph.seq + 1}), tracks,
                      frame.camera)


def test_tracker_config_and_inputs_are_checked() -> None:
    with pytest.raises(ValueError, match="odd"):
        TrackerConfig(window_px=20)
    with pytest.raises(ValueError, match="max_reacquire_px"):
        TrackerConfig(max_reacquire_px=-1.0)
    tracker = NodeTracker(CAMERA)
    with pytest.raises(RuntimeError, match="before seed"):
        tracker.update(_texture())
    with pytest.raises(ValueError, match="uint8"):
        tracker.seed(_graph([(1.0, 1.0)]), np.zeros((256, 256, 3), np.float32))


def test_pixels_back_project_onto_one_plane_each() -> None:
    """pixel_to_table with one height per pixel equals one call per pixel, each point on its
    own plane and projecting back onto its pixel (the tracker's tracks use it at once)."""
    uv = np.array([[30.0, 200.0], [128.0, 128.0], [250.0, 10.0]])
    z = np.array([0.0, 0.004, 0.012])
    p = CAMERA.pixel_to_table(uv, z)
    for k in range(len(uv)):
        assert np.allclose(p[k], CAMERA.pixel_to_table(uv[k:k + 1], float(z[k]))[0], atol=1e-15)
    assert np.allclose(p[:, 2], z) and np.allclose(CAMERA.project(p), uv, atol=1e-9)


# --- bridge core -------------------------------------------------------------------------


def test_calibration_round_trip_and_errors(tmp_path) -> None:
    path = tmp_path / "cam.yaml"
    path.write_text(calibration_yaml(CAMERA))
    calib = load_calibration(path)
    model = calib.camera_model()
    assert np.allclose(model.K, CAMERA.K) and np.allclose(model.t_cam_table, CAMERA.t_cam_table)
    uv = np.array([[30.0, 200.0]])
    assert np.allclose(model.pixel_to_table(uv), CAMERA.pixel_to_table(uv))
    bad = tmp_path / "bad.yaml"
    bad.write_text("image_width: 256\nimage_height: 256\ncamera_matrix: {data: [1, 2]}\n")
    with pytest.raises(BridgeError, match="camera_matrix must hold 9"):
        load_calibration(bad)


def test_frame_source_reads_an_image_folder(tmp_path) -> None:
    for k in range(3):
        cv2.imwrite(str(tmp_path / f"f{k:02d}.png"), np.full((8, 10, 3), 10 * k, np.uint8))
    src = FrameSource.open(str(tmp_path))
    frames = list(src)
    assert len(frames) == 3 and frames[2].shape == (8, 10, 3) and frames[2][0, 0, 0] == 20
    with pytest.raises(BridgeError, match="no such"):
        FrameSource.open(str(tmp_path / "missing"))


def test_decode_image_rejects_malformed_payloads() -> None:
    rgb = np.arange(2 * 3 * 3, dtype=np.uint8).reshape(2, 3, 3)
    assert (decode_image("rgb8", 2, 3, 9, rgb.tobytes()) == rgb).all()
    assert (decode_image("bgr8", 2, 3, 9, rgb.tobytes()) == rgb[..., ::-1]).all()
    with pytest.raises(BridgeError, match="encoding"):
        decode_image("16UC1", 2, 3, 6, b"\0" * 12)
    with pytest.raises(BridgeError, match="bytes"):
        decode_image("rgb8", 2, 3, 9, b"\0" * 10)
    with pytest.raises(BridgeError, match="empty"):
        decode_image("rgb8", 0, 3, 9, b"")
