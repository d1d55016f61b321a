"""The paper's baseline: a fixed jacket template fitted to semantic keypoints (its Fig. 5,
"traditional semantic keypoint detection").

The template is the flat jacket's 16 semantic keypoints (hem corners, armpits, shoulders, neck
corners, and four samples along each sleeve from the armhole to the cuff) with the fixed
structure of the flat ground-truth graph: one body ring through the eight body keypoints and
the two armholes, and one chain per sleeve. It is fitted to the detected keypoints by a
similarity transform (rotation, uniform scale, translation, optionally mirrored: a garment may
lie face down) alternated with a Hungarian assignment per node type; the transform is
re-estimated robustly from the matched pairs (``cv2.estimateAffinePartial2D``, RANSAC).

The template cannot represent folds: it has no crease nodes and no way to split a region, which
is the point of the comparison. Template nodes with no detection within ``assign_px`` keep the
template's predicted pixel and are marked not visible.
"""

from __future__ import annotations

import functools
from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np
from scipy.optimize import linear_sum_assignment

from msgs_json import GraphEdge, GraphNode, Keypoint, Region, TopoGraph
from topofold_perception.assembly import Extraction, ExtractionFailure
from topofold_perception.types import REFERENCE_IMAGE_PX, CameraModel, scaled_settings

BODY_ORDER = ("hem_right", "armpit_right", "sleeve_right_0", "shoulder_right", "neck_right",
              "neck_left", "shoulder_left", "sleeve_left_0", "armpit_left", "hem_left")
SLEEVE_SAMPLES = 4  # along each sleeve, armhole first (the sim's SLEEVE_AXIS_NODES)


@dataclass(frozen=True)
class TemplateConfig:
    """Fitting settings, in pixels of an image of ``reference_px`` x ``reference_px`` (scaled
    for another size by :meth:`for_image`, as :func:`fit_template` does; 0: no scaling)."""

    match_px: float = 10.0  # a detection this close to a template node fits the transform
    assign_px: float = 30.0  # ... and this close, after the fit, names it (garments vary)
    iterations: int = 8  # assignment / transform alternations per start
    start_angles: int = 8  # initial rotations tried (and each mirrored)
    ransac_px: float = 6.0
    min_matches: int = 3
    reference_px: int = REFERENCE_IMAGE_PX

    def __post_init__(self) -> None:
        if self.match_px <= 0 or self.assign_px < self.match_px or self.ransac_px <= 0 or \
                self.iterations < 1 or self.reference_px < 0 or \
                self.start_angles < 1 or self.min_matches < 2:
            raise ValueError(f"TemplateConfig out of range: {self}")

    def for_image(self, width: int, height: int) -> TemplateConfig:
        """These settings for a ``width`` x ``height`` image (pixel distances times
        :func:`pixel_scale`)."""
        return scaled_settings(self, width, height,
                               lengths=("match_px", "assign_px", "ransac_px"))


@dataclass(frozen=True)
class JacketTemplate:
    """Names, types and canonical flat positions (m, garment frame) of the template nodes."""

    names: tuple[str, ...]
    types: tuple[str, ...]
    points_m: np.ndarray  # [16, 2]
    regions: tuple[tuple[str, tuple[int, ...]], ...]  # (kind, node indices in order)


@functools.cache
def default_template() -> JacketTemplate:
    """The template of the mean jacket (the sim's default JacketParams), flat."""
    from topofold_sim.garment import JacketParams, build_jacket_mesh

    mesh = build_jacket_mesh(JacketParams())
    names = list(BODY_ORDER) + [f"sleeve_{s}_{k}" for s in ("right", "left")
                                for k in range(1, SLEEVE_SAMPLES)]
    index = {n: i for i, n in enumerate(names)}
    types = tuple("sleeve" if n.startswith("sleeve") else "vertex" for n in names)
    points = np.array([mesh.uv[mesh.keypoints[n]] for n in names], dtype=float)
    regions = (("body", tuple(range(len(BODY_ORDER)))),
               *(("sleeve", tuple(index[f"sleeve_{s}_{k}"] for k in range(SLEEVE_SAMPLES)))
                 for s in ("right", "left")))
    return JacketTemplate(tuple(names), types, points, regions)


def _similarity(angle: float, scale: float, mirror: bool, shift: np.ndarray) -> np.ndarray:
    c, s = np.cos(angle) * scale, np.sin(angle) * scale
    m = np.array([[c, -s], [s, c]])
    if mirror:
        m = m @ np.diag([-1.0, 1.0])
    return np.c_[m, shift]


def _apply(affine: np.ndarray, pts: np.ndarray) -> np.ndarray:
    return pts @ affine[:, :2].T + affine[:, 2]


def _assign(pred: np.ndarray, types: Sequence[str], det: np.ndarray, det_types: Sequence[str],
            match_px: float) -> list[tuple[int, int]]:
    """(template index, detection index) pairs by type (Hungarian), within ``match_px``."""
    pairs = []
    for t in set(types):
        ti = [i for i, x in enumerate(types) if x == t]
        di = [j for j, x in enumerate(det_types) if x == t]
        if not ti or not di:
            continue
        cost = np.linalg.norm(pred[ti][:, None] - det[di][None], axis=2)
        rows, cols = linear_sum_assignment(cost)
        pairs += [(ti[r], di[c]) for r, c in zip(rows, cols, strict=True)
                  if cost[r, c] <= match_px]
    return pairs


def fit_template(keypoints: Sequence[Keypoint], camera: CameraModel,
                 cfg: TemplateConfig | None = None, template: JacketTemplate | None = None,
                 stamp_ns: int = 0, seq: int = 0) -> Extraction:
    """Fit the fixed template to the detected keypoints (crease detections are ignored: the
    template has none); an Extraction with the template-structured graph."""
    cfg = (cfg or TemplateConfig()).for_image(camera.width, camera.height)
    tpl = template or default_template()
    kps = [k for k in keypoints if k.visible and k.type in ("vertex", "sleeve")]
    if len(kps) < cfg.min_matches:
        return Extraction(None, ExtractionFailure(
            "too_few_keypoints", f"{len(kps)} vertex/sleeve keypoints, the template needs "
                                 f"{cfg.min_matches}"), keypoints=tuple(keypoints))
    det = np.array([[k.u, k.v] for k in kps])
    det_types = [k.type for k in kps]
    # RANSAC draws from OpenCV's per-thread generator, whose state every earlier draw in the
    # process moves: seeded here, one fit gives one result whatever ran before it (unseeded,
    # the same 183 test frames gave 12 or 15 exact graphs from one run to the next)
    cv2.setRNGSeed(0)
    # the template in pixels at the table plane: metres -> pixels by the camera's scale there
    centre = det.mean(axis=0)
    scale_px_m = _pixels_per_metre(camera, centre)
    tpl_pts = tpl.points_m - tpl.points_m.mean(axis=0)
    best: tuple[float, np.ndarray, list[tuple[int, int]]] | None = None
    for mirror in (False, True):
        for a in range(cfg.start_angles):
            angle = 2 * np.pi * a / cfg.start_angles
            # image v points down, the garment frame's y up: a flip is part of the start
            affine = _similarity(angle, scale_px_m, mirror, centre) @ np.diag([1.0, -1.0, 1.0])
            pairs: list[tuple[int, int]] = []
            for _ in range(cfg.iterations):
                pred = _apply(affine, tpl_pts)
                pairs = _assign(pred, tpl.types, det, det_types, 4 * cfg.match_px)
                if len(pairs) < cfg.min_matches:
                    break
                src = tpl_pts[[p for p, _ in pairs]].astype(np.float32)
                dst = det[[d for _, d in pairs]].astype(np.float32)
                est, _ = cv2.estimateAffinePartial2D(src, dst, method=cv2.RANSAC,
                                                     ransacReprojThreshold=cfg.ransac_px)
                if est is None:
                    break
                if np.linalg.det(est[:, :2]) * np.linalg.det(affine[:, :2]) < 0:
                    break  # a partial affine cannot mirror: keep this start's handedness
                affine = est
            pred = _apply(affine, tpl_pts)
            pairs = _assign(pred, tpl.types, det, det_types, cfg.match_px)
            residual = sum(float(np.linalg.norm(pred[p] - det[d])) for p, d in pairs)
            # cost: unexplained detections count as a full match radius each
            cost = residual + cfg.match_px * (len(det) - len(pairs))
            if best is None or cost < best[0]:
                best = (cost, affine, pairs)
    assert best is not None
    _, affine, pairs = best
    if len(pairs) < cfg.min_matches:
        return Extraction(None, ExtractionFailure(
            "too_few_keypoints", f"the template matched {len(pairs)} of {len(det)} "
                                 f"keypoints, {cfg.min_matches} needed"),
            keypoints=tuple(keypoints))
    pred = _apply(affine, tpl_pts)
    pairs = _assign(pred, tpl.types, det, det_types, cfg.assign_px)
    matched = dict(pairs)
    uv = np.array([det[matched[i]] if i in matched else pred[i]
                   for i in range(len(tpl.names))])
    return Extraction(_template_graph(tpl, uv, matched, camera, stamp_ns, seq), None,
                      keypoints=tuple(keypoints))


def _pixels_per_metre(camera: CameraModel, uv: np.ndarray) -> float:
    a = camera.pixel_to_table(uv[None])[0]
    b = camera.pixel_to_table(uv[None] + [[10.0, 0.0]])[0]
    return 10.0 / max(float(np.linalg.norm(b - a)), 1e-9)


def _template_graph(tpl: JacketTemplate, uv: np.ndarray, matched: dict[int, int],
                    camera: CameraModel, stamp_ns: int, seq: int) -> TopoGraph:
    p = camera.pixel_to_table(uv)
    regions = tuple(Region(id=r, kind=kind, layer=0, nodes=nodes)
                    for r, (kind, nodes) in enumerate(tpl.regions))
    centres = {r.id: p[list(r.nodes)].mean(axis=0) for r in regions}
    membership = {i: [r.id for r in regions if i in r.nodes] for i in range(len(uv))}
    nodes = tuple(GraphNode(
        id=i, type=tpl.types[i], p=_vec(p[i]), velocity=(0.0, 0.0, 0.0), h=0.0,
        p_c=_vec(np.mean([centres[r] for r in membership[i]], axis=0)),
        regions=tuple(membership[i]), pixel=(float(uv[i, 0]), float(uv[i, 1])),
        visible=i in matched) for i in range(len(uv)))
    edges = []
    seen: set[frozenset[int]] = set()
    for r in regions:
        ring = list(zip(r.nodes, r.nodes[1:], strict=False))
        if r.kind == "body":
            ring.append((r.nodes[-1], r.nodes[0]))
        for i, j in ring:
            if frozenset((i, j)) in seen:
                continue
            seen.add(frozenset((i, j)))
            length = float(np.linalg.norm(p[i] - p[j]))
            d_ij = max(length, 1e-9)
            edges.append(GraphEdge(source=i, target=j, length=length, stretch=length / d_ij,
                                   d_ij=d_ij, p_ij=_vec((p[i] + p[j]) / 2),
                                   r_ij=(0.0, 0.0, 0.0)))
    return TopoGraph(stamp_ns=stamp_ns, frame_id="table", seq=seq, source="observed",
                     nodes=nodes, edges=tuple(edges), regions=regions)


def _vec(a: np.ndarray) -> tuple[float, float, float]:
    return (float(a[0]), float(a[1]), float(a[2]))
