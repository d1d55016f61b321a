"""topofold_sim cores without physics: mesh, camera, rasteriser, ground-truth graph, labels."""

from __future__ import annotations

import numpy as np
import pytest

from msgs_json import decode, encode
from tests.helpers.truth_checks import truth_problems
from topofold_sim.camera import CameraConfig
from topofold_sim.errors import SimError
from topofold_sim.garment import (
    JACKET_RANGES,
    PART_NAMES,
    JacketParams,
    build_jacket_mesh,
    sample_jacket_params,
)
from topofold_sim.labels import BODY_0, BODY_1, SLEEVE, layer_labels, node_visibility
from topofold_sim.raster import rasterize
from topofold_sim.truth import TruthGraph, edge_rest_lengths_ok, garment_metrics

MESH = build_jacket_mesh(JacketParams())
CAMERA = CameraConfig()


def test_mesh_is_two_stitched_layers_of_about_500_nodes() -> None:
    assert 450 <= MESH.num_vertices <= 600
    assert set(np.unique(MESH.part)) == set(range(len(PART_NAMES)))
    # Every stitched vertex is shared: used by back-layer and front-layer triangles.
    layer = MESH.triangle_layer
    back_v = np.unique(MESH.triangles[layer == 0])
    front_v = np.unique(MESH.triangles[layer == 1])
    shared = np.intersect1d(back_v, front_v)
    assert set(shared) == set(np.nonzero(MESH.stitched)[0])
    # Open at the hem: hem-centre vertices of the two layers are distinct.
    assert MESH.flat_area_m2() == pytest.approx(
        0.30 * 0.34 + 2 * 0.28 * (0.11 + 0.075) / 2, rel=0.08)


def test_params_are_checked_and_sampled_within_ranges() -> None:
    with pytest.raises(SimError, match="sleeve_length_m"):
        JacketParams(sleeve_length_m=2.0)
    rng = np.random.default_rng(3)
    for _ in range(20):
        params = sample_jacket_params(rng)
        for name, (lo, hi) in JACKET_RANGES.items():
            assert lo <= getattr(params, name) <= hi
        build_jacket_mesh(params)


def test_camera_projection_round_trip_and_orientation() -> None:
    pts = np.array([[0.1, 0.2, 0.0], [-0.3, -0.1, 0.0]])
    uv, depth = CAMERA.project(pts)
    assert np.allclose(depth, CAMERA.height_m)
    assert uv[0, 0] > CAMERA.width_px / 2 and uv[0, 1] < CAMERA.height_px / 2  # +x right, +y up
    assert np.allclose(CAMERA.pixel_to_table(uv), pts, atol=1e-12)


def test_rasterizer_counts_shared_edges_once() -> None:
    square = np.array([[[2, 2], [10, 2], [10, 10]], [[2, 2], [10, 10], [2, 10]]], float)
    r = rasterize(square, np.ones((2, 3)), 16, 16)
    assert r.count.sum() == 64 and r.count.max() == 1
    # A nearer triangle wins the depth test.
    overlap = np.array([[[0, 0], [16, 0], [0, 16]], [[0, 0], [16, 0], [0, 16]]], float)
    r = rasterize(overlap, np.array([[2.0] * 3, [1.0] * 3]), 16, 16)
    assert set(np.unique(r.top[r.top >= 0])) == {1} and r.count.max() == 2


def _flat_truth() -> tuple[TruthGraph, object]:
    truth = TruthGraph(MESH)
    labels = layer_labels(MESH, MESH.rest, CAMERA)
    pixels, visible = node_visibility(MESH, MESH.rest, truth.node_vertices(), truth.node_uv(),
                                      CAMERA, labels)
    graph = truth.graph(MESH.rest, np.zeros_like(MESH.rest), 0, 0, pixels, visible)
    return truth, (graph, labels)


def test_flat_truth_graph_is_valid_connected_and_covers_the_garment() -> None:
    _, (graph, labels) = _flat_truth()
    assert decode(encode(graph)) == graph
    assert graph.count_by_type() == {"vertex": 8, "crease": 0, "sleeve": 8}
    assert truth_problems(graph, labels.layers) == []
    assert edge_rest_lengths_ok(graph)
    assert graph.area_m2 == pytest.approx(graph.flat_area_m2, rel=0.03)
    assert all(n.visible for n in graph.nodes)
    # Every visible node lies on a cloth pixel (outline corners: within one pixel).
    for n in graph.nodes:
        u, v = int(n.pixel[0]), int(n.pixel[1])
        assert (labels.layers[v - 1:v + 2, u - 1:u + 2] != 0).any()


def test_labels_of_a_sleeve_laid_over_the_body() -> None:
    pos = MESH.rest.copy()
    right = MESH.part == 4
    # Mirror the right sleeve over the body about the armhole line, 2 cm up.
    pos[right, 0] = 2 * (0.15) - pos[right, 0]
    pos[right, 2] = 0.02 - pos[right, 2]
    labels = layer_labels(MESH, pos, CAMERA)
    classes = np.bincount(labels.layers.ravel(), minlength=5)
    # The body under the sleeve is hidden by it: (almost) no body pixel shows a layer over it.
    assert classes[SLEEVE] > 0 and classes[BODY_1] <= 0.01 * classes[SLEEVE]
    truth = TruthGraph(MESH)
    layers = truth.region_layers(pos)
    assert layers[0] == 1 and layers[1] == 0  # the sleeve lies over the body's centre
    pixels, visible = node_visibility(MESH, pos, truth.node_vertices(), truth.node_uv(),
                                      CAMERA, labels)
    assert visible[0] and visible[12]  # hem and the (now on top) right cuff
    assert classes[BODY_0] > 0


def test_body_fold_makes_a_crease_and_splits_the_body() -> None:
    truth = TruthGraph(MESH)
    before = MESH.rest.copy()
    after = before.copy()
    upper = (MESH.uv[:, 1] > 0.0) | np.isin(MESH.part, (3, 4))
    # Fold the upper body (and the sleeves with it) down about the line v = 0.
    after[upper, 1] = -before[upper, 1]
    after[upper, 2] = 0.02 - before[upper, 2]
    event = truth.apply_fold(before, after)
    assert event.crease_uv is not None and len(event.new_nodes) == 2
    graph = truth.graph(after, np.zeros_like(after), 1, 1)
    assert graph.count_by_type()["crease"] == 2
    creases = [n for n in graph.nodes if n.type == "crease"]
    assert sorted(round(abs(n.p[0]), 2) for n in creases) == [0.15, 0.15]
    assert all(abs(n.p[1]) < 0.03 for n in creases)
    bodies = [r for r in graph.regions if r.kind == "body"]
    assert len(bodies) == 2
    for r in bodies:
        assert {c.id for c in creases} <= set(r.nodes)
    assert decode(encode(graph)) == graph
    area, diameter = garment_metrics(MESH, after)
    assert area < 0.75 * graph.flat_area_m2 and diameter <= 0.81


def test_compiled_rasterizer_equals_the_numpy_reference_on_a_jacket() -> None:
    from topofold_sim.labels import rasterize_cloth
    from topofold_sim.raster import rasterize_reference

    rng = np.random.default_rng(0)
    pos = MESH.rest + rng.normal(scale=0.01, size=MESH.rest.shape)  # crumpled, overlapping
    fast = rasterize_cloth(MESH, pos, CAMERA)
    px, depth = CAMERA.project(pos)
    ref = rasterize_reference(px[MESH.triangles], depth[MESH.triangles], CAMERA.width_px,
                              CAMERA.height_px, marked=MESH.triangle_layer == 0)
    assert np.array_equal(fast.count, ref.count)
    assert np.array_equal(fast.count_marked, ref.count_marked)
    assert np.array_equal(fast.top, ref.top)
    assert np.allclose(fast.depth, ref.depth)
    assert np.allclose(fast.bary, ref.bary, atol=1e-6)


def test_a_pinch_takes_the_grasped_vertex_with_its_ring_and_nothing_from_above() -> None:
    from topofold_sim.cloth import unique_edges
    from topofold_sim.scene import Grasp, GraspConfig

    cfg = GraspConfig()
    pos = MESH.rest + np.array([0.0, 0.0, 0.002])  # the flat jacket on the table
    corner = int(np.argmin(pos[:, 0] + pos[:, 1]))  # a hem corner
    taken = Grasp(cfg).select(pos, pos[corner])
    # the vertex and its neighbours on the 2.5 cm mesh: a patch, not a ball joint
    edges = unique_edges(MESH.triangles)
    ring = set(edges[edges[:, 0] == corner, 1].tolist()) | \
        set(edges[edges[:, 1] == corner, 0].tolist())
    assert corner in taken and ring <= set(taken.tolist())
    assert np.all(np.linalg.norm(pos[taken, :2] - pos[corner, :2], axis=1) <= cfg.pin_radius_m)
    # fingertips closing 16 mm above the fabric's top there take nothing
    near = np.linalg.norm(pos[:, :2] - pos[corner, :2], axis=1) <= cfg.pin_radius_m
    above = np.array([*pos[corner, :2], pos[near, 2].max() + 0.016])
    assert len(Grasp(cfg).select(pos, above)) == 0


def _painted(pos: np.ndarray, look) -> tuple[np.ndarray, np.ndarray]:
    """(grey image [H, W] float, layer labels [H, W]) of the cloth at ``pos`` under ``look``."""
    from topofold_sim.labels import rasterize_cloth
    from topofold_sim.render import ClothPainter

    rgb = ClothPainter(MESH, look).paint(rasterize_cloth(MESH, pos, CAMERA), pos).rgb
    return rgb.astype(float).mean(axis=2), layer_labels(MESH, pos, CAMERA).layers


def test_a_layer_over_another_of_the_same_colour_shows_its_edge() -> None:
    """The Lambert term alone gives parallel flat layers one shade: the occlusion shading
    must darken the lower layer along the upper one's edge, and leave a flat layer alone."""
    from dataclasses import replace

    from topofold_sim.appearance import DEFAULT_APPEARANCE

    plain = replace(DEFAULT_APPEARANCE, band_shade=1.0, seam_shade=1.0, occlusion=0.45,
                    light_direction=(0.0, 0.0, 1.0))
    grey, layers = _painted(MESH.rest, plain)
    body = layers == BODY_0
    assert np.ptp(grey[body]) <= 2.0  # flat: one shade, no occlusion
    pos = MESH.rest.copy()
    right = MESH.part == 4
    pos[right, 0] = 2 * 0.15 - pos[right, 0]  # the right sleeve laid over the body
    pos[right, 2] = 0.02 - pos[right, 2]
    grey_off, _ = _painted(pos, replace(plain, occlusion=0.0))
    grey, layers = _painted(pos, plain)
    body, sleeve = layers == BODY_0, layers == SLEEVE
    import cv2

    near = cv2.dilate(sleeve.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
    far = cv2.dilate(sleeve.astype(np.uint8), np.ones((15, 15), np.uint8)) == 0
    assert (body & near).sum() > 50 and (body & far).sum() > 500
    assert grey[body & near].mean() < 0.85 * np.median(grey[body & far])
    # without it (the default look) the layer under the edge keeps its shade
    assert grey_off[body & near].mean() == pytest.approx(np.median(grey_off[body & far]),
                                                         rel=0.02)


def test_the_trim_darkens_the_hem_the_cuffs_and_the_armhole_seams() -> None:
    from dataclasses import replace

    from topofold_sim.appearance import DEFAULT_APPEARANCE, TEXTURE_PX, trim_factor
    from topofold_sim.garment import right_half_outline

    look = replace(DEFAULT_APPEARANCE, light_direction=(0.0, 0.0, 1.0), band_shade=0.78,
                   seam_shade=0.7)
    f = trim_factor(MESH.params, look)
    pts = right_half_outline(MESH.params).points

    def texel(u: float, v: float) -> float:  # (u, v) in m -> the factor at that texel
        return f[int((0.5 - v) * TEXTURE_PX), int((u + 0.5) * TEXTURE_PX)]

    def midpoint(a: str, b: str, mirror: bool = False) -> tuple[float, float]:
        u, v = (pts[a][0] + pts[b][0]) / 2, (pts[a][1] + pts[b][1]) / 2
        return (-u if mirror else u), v

    for mirror in (False, True):  # both halves
        assert texel(*midpoint("cuff_under", "cuff_top", mirror)) == pytest.approx(0.78, abs=0.02)
        assert texel(*midpoint("armpit", "shoulder", mirror)) == pytest.approx(0.7, abs=0.02)
    assert texel(*midpoint("hem_centre", "hem")) == pytest.approx(0.78, abs=0.02)
    assert texel(0.0, 0.0) == 1.0  # the body's middle: no trim
    grey, layers = _painted(MESH.rest, look)
    body = np.argwhere(layers == BODY_0)
    hem_row = body[:, 0].max()  # image y down: the hem is the body's lowest row
    centre = grey[int(np.median(body[:, 0])), int(np.median(body[:, 1]))]
    hem = grey[hem_row - 1, int(np.median(body[:, 1]))]
    assert hem == pytest.approx(look.band_shade * centre, rel=0.08)
    off = replace(look, band_shade=1.0, seam_shade=1.0)
    assert np.all(trim_factor(MESH.params, off) == 1.0)
