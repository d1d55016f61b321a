"""Occlusion rules and graph assembly (the paper's section III-B): keypoints + the occlusion-layer
segmentation + the calibrated camera -> a TopoGraph (source ``observed``).

Steps (pixels are full-resolution image pixels, ``topofold_perception.types``):

1. **Pieces**: connected components of each segmentation class (sleeve, body_0, body_1,
   body_2plus); components under ``min_piece_px`` are label noise and ignored.
2. **Occlusion rules** over the body pieces (union-find):
   - *occluded, non-adjacent* pieces of one class are one region when the upper fabric (every
     other garment class) inside their joint convex hull connects them (a sleeve lying across
     the body cuts the body's label into two pieces);
   - pieces on different layers are two regions joined at a fold when a crease keypoint lies
     in their banding area: within ``band_px`` of the upper (higher-layer) piece and no farther
     from the lower piece than ``lower_reach_px`` (the lower fabric next to a fold is hidden
     under the flap, so the crease sits on the upper fabric's edge, away from the visible lower
     fabric, which need not even touch the flap); *adjacent* pieces on different layers without
     a crease are one region (one top fabric over a varying number of layers, e.g. a flap over
     a sleeve shows body_2plus beside body_1). No union may join the two sides of a fold.
   - *near* pieces that no rule above joins, within ``near_pieces_px`` of each other, are one
     region (the body is one cloth: what lies between them covers it, e.g. the arm, which the
     segmentation calls background); the region's outline runs along a corridor between
     pieces that lie apart across the background.
3. **Assignment**: crease keypoints to the two regions of their band; vertex keypoints to the
   region with the nearest outline; sleeve keypoints by distance into runs (a run's root is the
   node on a body outline, and the next node is the nearest one joined to the run's tip over
   garment fabric); a crease keypoint inside a sleeve splits its run into two sleeve regions.
   A run that does not start at an armhole is joined to the run whose cuff end it continues,
   and a run with more sleeve nodes than a sleeve has (``max_run_nodes``: the decoder finds
   extra peaks along a sleeve's ridge-like heatmap) is thinned, the weaker of the closest
   pair of detections left out, and the graph assembled again without them.
4. **Connection along contours**: a body region's nodes are ordered along its outline (with the
   regions folded over it: its own crease nodes lie on the flap's edge) and joined in a ring; a
   sleeve run is a chain, root first. A whole sleeve's run (``max_run_nodes`` sleeve nodes, no
   crease) places the nodes between its armhole and cuff at equal arc length along it
   (``even_sleeve_runs``).
5. **3D** on the table plane: ``CameraModel.pixel_to_table`` at the height h = (fabric layers
   under the top fabric at the node's pixel) x ``fabric_thickness_m``; a simplification (the
   segmentation counts layers, not millimetres); the corrective model refines h.
6. **Edge features** from the contours: length |p_i - p_j|, d_ij = length (stretch 1: rest lengths
   are not observable in one image), p_ij = the outline point between the two nodes farthest from
   the edge, r_ij = its unit direction from the edge (zero when the outline lies on the edge).

A failed extraction returns :class:`ExtractionFailure` with a reason code and a message saying
what was wrong; the caller retries on the next frame.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Literal

import cv2
import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from msgs_json import GraphEdge, GraphNode, Keypoint, Region, TopoGraph
from topofold_perception.types import (
    REFERENCE_IMAGE_PX,
    CameraModel,
    PerceptionOutput,
    scaled_settings,
)

BACKGROUND, SLEEVE, BODY_0, BODY_1, BODY_2PLUS = range(5)
BODY_CLASSES = (BODY_0, BODY_1, BODY_2PLUS)
# Fabric layers under the top fabric, by segmentation class.
LAYERS_BELOW = {BACKGROUND: 0, SLEEVE: 0, BODY_0: 0, BODY_1: 1, BODY_2PLUS: 2}

FailureReason = Literal["no_garment", "too_few_keypoints", "unassigned_keypoint",
                        "disconnected", "bad_input"]


@dataclass(frozen=True)
class AssemblyConfig:
    """Thresholds of the occlusion rules and the assignment, in pixels of an image of
    ``reference_px`` x ``reference_px`` (the sim camera's and the network's input). An image of
    another size scales every pixel length (and ``min_piece_px``, an area, by the square):
    :meth:`for_image`, which :func:`assemble` applies. ``reference_px`` 0: no scaling."""

    min_piece_px: int = 12  # smaller label components are noise
    adjacency_px: int = 2  # pieces this close touch
    band_px: float = 8.0  # a crease keypoint this close to the upper piece is on its edge
    lower_reach_px: float = 80.0  # ... and at most this far from the lower piece
    attach_px: float = 40.0  # a sleeve run's root end this close to a body outline joins it
    max_turn_deg: float = 50.0  # a sleeve run bends at most this much at a sleeve node
    turn_cost_px: float = 30.0  # cost of turning a run by one radian, as path length
    run_cost_px: float = 60.0  # cost of one more run, as path length (above any one step)
    max_run_nodes: int = 4  # sleeve nodes per run: the sleeve's samples, armhole to cuff
    # crease nodes per run: the sim's sleeves hold at most 3 (30 of 4000 sleeves in the
    # perception dataset; 46 hold 2). Unbounded, the runs through crease peaks (which may turn
    # freely) grew combinatorially: 73 s for one frame with 7 crease peaks.
    max_run_creases: int = 3
    max_cover_nodes: int = 12  # exact run cover up to this many sleeve keypoints
    join_runs: bool = True  # join sleeve runs that do not start at an armhole to their sleeve
    max_thinning_passes: int = 2  # assemblies again without surplus sleeve detections
    # A crease keypoint that no occlusion rule places (no two layers of fabric beside it, no
    # sleeve under it) is, by the rules, no crease: drop it and assemble again (False: the
    # frame fails as ``unassigned_keypoint``, as before)
    drop_unplaced_creases: bool = True
    sleeve_gap_px: float = 60.0  # the longest step between two nodes of one sleeve run
    # A run of exactly ``max_run_nodes`` sleeve nodes (a whole sleeve, no crease) keeps its root
    # and cuff and places the nodes between at equal arc length along the run: the sleeve's
    # samples are equally spaced along its axis, and the heatmap's ridge along the sleeve
    # places them least well along it (False: the peaks' own pixels)
    even_sleeve_runs: bool = True
    fabric_fraction: float = 0.6  # of a sleeve step's segment that must lie on sleeve fabric
    # A sleeve run whose fabric leaves the image (over at least out_of_view_min_px of the
    # image's edge) within out_of_view_px of its tip, beyond it, has its cuff out of view: it
    # holds at most max_run_nodes - 1 sleeve nodes (the cuff is the sleeve's last sample), and
    # its tip is no cuff. The truth shows no node out of view, while the network fires along
    # the sleeve's visible stretch as on a whole sleeve. 30 / 4 px chosen on the first
    # dataset's val split (docs/results/perception.md, session 28); 0: off
    out_of_view_px: float = 30.0
    out_of_view_min_px: float = 4.0
    # A run of one sleeve detection this close to another run's root is a second peak on that
    # armhole: the weaker of the two is left out. In the truth an armhole has another visible
    # sleeve node this close in 1.4 % of the 560 armholes of the first dataset's val and test
    # splits (docs/results/perception.md, session 28); 0: off
    duplicate_root_px: float = 10.0
    # Body pieces that no other rule joins, of any layer classes, this close to each other are
    # one region (unless a fold parts them): the body is one piece of cloth, so what lies
    # between them covers it. That is a sleeve over pieces of two classes, which rule 1 (one
    # class) does not join, or the arm, which the segmentation calls background: of the 69
    # test frames with the arm in view, 25 failed to assemble (6 with this rule). A region
    # whose pieces lie apart across the background gets a corridor between them in its
    # outline. The val split's exact graphs and failures read the same from 45 to 250 px
    # (30 px: six more failures), 60 px near the plateau's low end (docs/results/
    # perception.md, session 29); 0: off
    near_pieces_px: float = 60.0
    off_garment_px: float = 8.0  # keypoints farther than this from the garment are dropped
    min_region_nodes: int = 2  # a body outline needs at least this many keypoints
    fabric_thickness_m: float = 0.004  # one fabric layer (for h)
    outline_on_edge_px: float = 1.0  # an outline this close to its edge gives r_ij = 0
    on_outline_px: float = 6.0  # a node this close to a region's outline is on it
    reference_px: int = REFERENCE_IMAGE_PX

    def __post_init__(self) -> None:
        if self.max_run_nodes < 2 or not 2 <= self.max_cover_nodes <= 16 or \
                self.max_run_creases < 1:
            raise ValueError("max_run_nodes >= 2, max_cover_nodes in 2..16 and "
                             "max_run_creases >= 1 needed")
        if self.min_piece_px < 1 or self.adjacency_px < 1 or self.min_region_nodes < 2:
            raise ValueError("min_piece_px, adjacency_px >= 1 and min_region_nodes >= 2 needed")
        for name in ("band_px", "lower_reach_px", "attach_px", "max_turn_deg", "turn_cost_px",
                     "run_cost_px", "sleeve_gap_px", "off_garment_px",
                     "fabric_thickness_m", "outline_on_edge_px", "on_outline_px"):
            if not getattr(self, name) > 0:
                raise ValueError(f"AssemblyConfig.{name} must be > 0, got {getattr(self, name)}")
        if not 0 < self.fabric_fraction <= 1:
            raise ValueError(f"fabric_fraction {self.fabric_fraction} is outside (0, 1]")
        if min(self.reference_px, self.out_of_view_px, self.out_of_view_min_px,
               self.duplicate_root_px, self.near_pieces_px) < 0:
            raise ValueError(f"reference_px {self.reference_px}, out_of_view_px "
                             f"{self.out_of_view_px}, out_of_view_min_px "
                             f"{self.out_of_view_min_px}, duplicate_root_px "
                             f"{self.duplicate_root_px} and near_pieces_px "
                             f"{self.near_pieces_px} must be >= 0 (0: off)")

    def for_image(self, width: int, height: int) -> AssemblyConfig:
        """These settings for a ``width`` x ``height`` image: pixel lengths times
        :func:`pixel_scale` (itself at the reference size, or with ``reference_px`` 0)."""
        return scaled_settings(self, width, height, lengths=_PIXEL_LENGTHS,
                               whole=("adjacency_px",), areas=("min_piece_px",))


# AssemblyConfig's lengths in pixels (min_piece_px is an area, adjacency_px a whole radius)
_PIXEL_LENGTHS = ("band_px", "lower_reach_px", "attach_px", "turn_cost_px", "run_cost_px",
                  "sleeve_gap_px", "off_garment_px", "outline_on_edge_px", "on_outline_px",
                  "out_of_view_px", "out_of_view_min_px", "duplicate_root_px",
                  "near_pieces_px")


@dataclass(frozen=True)
class Piece:
    """One connected component of one segmentation class (``mask`` [H, W] bool)."""

    index: int
    cls: int
    mask: np.ndarray
    area_px: int


@dataclass(frozen=True)
class RegionPart:
    """A region as assembled (for the graph, the overlay and the tests)."""

    id: int
    kind: Literal["body", "sleeve"]
    layer: int
    pieces: tuple[int, ...]  # Piece.index (body regions)
    nodes: tuple[int, ...]  # keypoint indices in contour order
    outline: np.ndarray  # [K, 2] (u, v) contour the nodes were ordered along ([0, 2] if none)


@dataclass(frozen=True)
class ExtractionFailure:
    """Why an extraction gave no graph; ``message`` says what was wrong and what helps."""

    reason: FailureReason
    message: str


@dataclass(frozen=True)
class Extraction:
    """The result of :func:`assemble`: a graph, or a failure, and what was built on the way."""

    graph: TopoGraph | None
    failure: ExtractionFailure | None
    regions: tuple[RegionPart, ...] = ()
    keypoints: tuple[Keypoint, ...] = ()  # the keypoints used, node id = index here
    dropped: tuple[str, ...] = ()  # keypoints left out, with the reason

    @property
    def ok(self) -> bool:
        return self.graph is not None


@dataclass
class _Ctx:
    cfg: AssemblyConfig
    seg: np.ndarray
    pieces: list[Piece]
    body_dist: dict[int, np.ndarray] = field(default_factory=dict)  # piece -> distance map
    # (gap px, piece, piece) of every pair of body pieces, nearest first: the pieces stay the
    # same over an image's assembly passes, so this is measured once (near_pieces_px)
    body_gaps: list[tuple[float, int, int]] | None = None


# --- pieces and occlusion rules ----------------------------------------------------------


def find_pieces(seg: np.ndarray, min_piece_px: int) -> list[Piece]:
    """Connected components (8-connected) of each garment class of ``seg`` [H, W]."""
    pieces: list[Piece] = []
    for cls in (SLEEVE, *BODY_CLASSES):
        count, labels, stats, _ = cv2.connectedComponentsWithStats(
            (seg == cls).astype(np.uint8), connectivity=8)
        for k in range(1, count):
            area = int(stats[k, cv2.CC_STAT_AREA])
            if area >= min_piece_px:
                pieces.append(Piece(len(pieces), cls, labels == k, area))
    return pieces


def _distance_to(mask: np.ndarray) -> np.ndarray:
    """[H, W] Euclidean distance (px) of each pixel to the nearest pixel of ``mask``."""
    return cv2.distanceTransform((~mask).astype(np.uint8), cv2.DIST_L2, 5)


def _dilate(mask: np.ndarray, radius_px: int) -> np.ndarray:
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius_px + 1,) * 2)
    return cv2.dilate(mask.astype(np.uint8), kernel).astype(bool)


def adjacent(a: np.ndarray, b: np.ndarray, adjacency_px: int) -> bool:
    """Whether masks ``a`` and ``b`` come within ``adjacency_px`` of each other."""
    return bool((_dilate(a, adjacency_px) & b).any())


def hull_mask(mask: np.ndarray) -> np.ndarray:
    """The filled convex hull of ``mask``'s pixels."""
    pts = cv2.findNonZero(mask.astype(np.uint8))
    out = np.zeros(mask.shape, np.uint8)
    if pts is not None:
        cv2.fillConvexPoly(out, cv2.convexHull(pts), 1)
    return out.astype(bool)


def occluded_pieces_join(a: np.ndarray, b: np.ndarray, upper: np.ndarray) -> bool:
    """Rule 1: non-adjacent pieces ``a`` and ``b`` are one region when the upper fabric inside
    their joint convex hull connects them (masks [H, W] bool)."""
    joint = a | b
    bridge = joint | (upper & hull_mask(joint))
    _, labels = cv2.connectedComponents(bridge.astype(np.uint8), connectivity=8)
    la, lb = set(np.unique(labels[a])), set(np.unique(labels[b]))
    return bool(la & lb)


def crease_in_band(uv: np.ndarray, upper_dist: np.ndarray, lower_dist: np.ndarray,
                   band_px: float, lower_reach_px: float) -> bool:
    """Rule 2: a crease keypoint at ``uv`` joins two adjacent regions on different layers when
    it lies within ``band_px`` of the upper fabric and within ``lower_reach_px`` of the lower."""
    x, y = _pixel_index(uv, upper_dist.shape)
    return bool(upper_dist[y, x] <= band_px and lower_dist[y, x] <= lower_reach_px)


def _pixel_index(uv: np.ndarray, shape: tuple[int, ...]) -> tuple[int, int]:
    h, w = shape[:2]
    return (int(np.clip(np.floor(uv[0]), 0, w - 1)), int(np.clip(np.floor(uv[1]), 0, h - 1)))


class _UnionFind:
    def __init__(self, n: int) -> None:
        self.parent = list(range(n))

    def find(self, i: int) -> int:
        while self.parent[i] != i:
            self.parent[i] = self.parent[self.parent[i]]
            i = self.parent[i]
        return i

    def union(self, i: int, j: int) -> None:
        self.parent[self.find(i)] = self.find(j)


# --- contours ----------------------------------------------------------------------------


def outer_contour(mask: np.ndarray) -> np.ndarray:
    """[K, 2] float (u, v) pixel-centre points of the largest external contour of ``mask``."""
    contours, _ = cv2.findContours(mask.astype(np.uint8), cv2.RETR_EXTERNAL,
                                   cv2.CHAIN_APPROX_NONE)
    if not contours:
        return np.zeros((0, 2))
    best = max(contours, key=cv2.contourArea)
    return best[:, 0, :].astype(float) + 0.5


def _nearest_index(contour: np.ndarray, uv: np.ndarray) -> tuple[int, float]:
    d = np.linalg.norm(contour - uv, axis=1)
    k = int(np.argmin(d))
    return k, float(d[k])


# --- assembly ----------------------------------------------------------------------------


def assemble(keypoints: Sequence[Keypoint], segmentation: np.ndarray, camera: CameraModel,
             cfg: AssemblyConfig | None = None, stamp_ns: int = 0, seq: int = 0) -> Extraction:
    """The observed graph of one image: ``keypoints`` (full-resolution pixels), the
    ``segmentation`` [H, W] uint8 (LAYER_CLASSES ids) and the ``camera`` of that image."""
    cfg = cfg or AssemblyConfig()
    seg = np.asarray(segmentation)
    if seg.ndim != 2 or seg.dtype != np.uint8 or seg.size == 0:
        return _fail("bad_input", f"segmentation must be a non-empty [H, W] uint8 image, got "
                                  f"shape {seg.shape} dtype {seg.dtype}")
    if seg.shape != (camera.height, camera.width):
        return _fail("bad_input", f"segmentation is {seg.shape[1]}x{seg.shape[0]} but the "
                                  f"camera is {camera.width}x{camera.height}: use the "
                                  f"calibration of this image")
    if seg.max() > BODY_2PLUS:
        return _fail("bad_input", f"segmentation holds class id {int(seg.max())}; ids are 0..4")
    cfg = cfg.for_image(camera.width, camera.height)
    garment = seg > BACKGROUND
    if garment.sum() < cfg.min_piece_px:
        return _fail("no_garment", "the segmentation shows no garment (check the camera view)")
    garment_dist = _distance_to(garment)
    kept: list[Keypoint] = []
    dropped: list[str] = []
    for kp in keypoints:
        if not kp.visible:
            continue
        x, y = _pixel_index(np.array([kp.u, kp.v]), seg.shape)
        if garment_dist[y, x] > cfg.off_garment_px:
            dropped.append(f"{kp.type} keypoint at ({kp.u:.1f}, {kp.v:.1f}) lies "
                           f"{garment_dist[y, x]:.1f} px off the garment")
            continue
        kept.append(kp)
    pieces = find_pieces(seg, cfg.min_piece_px)
    ctx = _Ctx(cfg, seg, pieces)
    body = [p for p in pieces if p.cls in BODY_CLASSES]
    if not body:
        return _fail("no_garment", "the segmentation shows no body fabric, only sleeves",
                     kept, dropped)
    for p in body:
        ctx.body_dist[p.index] = _distance_to(p.mask)
    thinning = crease_drops = 0
    while True:
        uv = np.array([[k.u, k.v] for k in kept], dtype=float).reshape(-1, 2)
        types = [k.type for k in kept]
        groups, links = _body_regions(ctx, body, uv, types)
        result = _build(ctx, groups, links, uv, types, kept, dropped, camera, stamp_ns, seq)
        if not isinstance(result, _Surplus):
            return result
        if result.kind == "surplus_sleeve":
            thinning += 1
            if thinning > cfg.max_thinning_passes:
                return _fail("disconnected", f"the sleeve runs still held surplus detections "
                                             f"after {cfg.max_thinning_passes} thinning passes: "
                                             "retry on the next frame", kept, dropped)
        else:
            crease_drops += 1
            if crease_drops > MAX_CREASE_DROP_PASSES:
                return _fail("unassigned_keypoint", "crease keypoints still belong to no region "
                                                    f"after {MAX_CREASE_DROP_PASSES} passes: "
                                                    "retry on the next frame", kept, dropped)
        # a detached piece of a sleeve was joined to its run and the run held more nodes than
        # a sleeve has, or crease peaks lie where no rule places a crease: assemble again
        # without them
        for i in sorted(result.indices, reverse=True):
            k = kept.pop(i)
            dropped.append(f"{k.type} keypoint at ({k.u:.1f}, {k.v:.1f}): {result.why}")


# Assemblies again without unplaced crease peaks (dropping some can unplace others: a crease
# in a banding area joins two regions)
MAX_CREASE_DROP_PASSES = 2


@dataclass(frozen=True)
class _Surplus:
    """Keypoint indices to leave out before assembling again: surplus sleeve detections (see
    :func:`_join_detached`) or crease peaks no occlusion rule places."""

    indices: tuple[int, ...]
    kind: Literal["surplus_sleeve", "unplaced_crease"]
    why: str  # the reason each one is dropped, for ``Extraction.dropped``


def _fail(reason: FailureReason, message: str, kept: Sequence[Keypoint] = (),
          dropped: Sequence[str] = ()) -> Extraction:
    return Extraction(None, ExtractionFailure(reason, message), (), tuple(kept), tuple(dropped))


def _body_regions(ctx: _Ctx, body: list[Piece], uv: np.ndarray, types: list[str]
                  ) -> tuple[list[list[Piece]], dict[int, tuple[int, int]]]:
    """Body pieces grouped into regions by the occlusion rules, and crease links: keypoint
    index -> (lower group, upper group)."""
    cfg = ctx.cfg
    uf = _UnionFind(len(ctx.pieces))
    creases = [i for i, t in enumerate(types) if t == "crease"]
    # rule 2: pieces on different layers with a crease in their band are two regions joined
    # at the fold; a crease folds the pair with the least-covered lower piece (a flap over
    # body_0, rather than the body_1 / body_2plus parts of one flap), then the nearest
    pairs = [(a, b) for a in body for b in body
             if a.cls < b.cls and adjacent(a.mask, b.mask, cfg.adjacency_px)]
    crease_pair: dict[int, tuple[int, int]] = {}
    # the lower fabric beside a fold may be hidden right up to the crease (the flap covers
    # it): a fold pairs an upper piece with any lower piece within reach, adjacent or not
    layered = [(a, b) for a in body for b in body if a.cls < b.cls]
    for i in creases:
        best: tuple[int, float, int, int] | None = None
        for a, b in layered:
            lower, upper = ctx.body_dist[a.index], ctx.body_dist[b.index]
            if not crease_in_band(uv[i], upper, lower, cfg.band_px, cfg.lower_reach_px):
                continue
            x, y = _pixel_index(uv[i], lower.shape)
            key = (a.cls, float(upper[y, x] + lower[y, x]), a.index, b.index)
            if best is None or key < best:
                best = key
        if best is not None:
            crease_pair[i] = (best[2], best[3])
    folded = set(crease_pair.values())

    def join(i: int, j: int) -> None:
        """Union, unless it would put the two sides of a fold into one region."""
        ri, rj = uf.find(i), uf.find(j)
        if ri == rj or any({uf.find(lo), uf.find(hi)} == {ri, rj} for lo, hi in folded):
            return
        uf.union(i, j)

    garment = ctx.seg > BACKGROUND
    for a in body:  # one layer: touching (a thin line of another label between), or rule 1
        for b in body:
            if a.index < b.index and a.cls == b.cls and (
                    adjacent(a.mask, b.mask, cfg.adjacency_px)
                    or occluded_pieces_join(a.mask, b.mask, garment & (ctx.seg != a.cls))):
                join(a.index, b.index)
    for a, b in sorted(pairs, key=lambda ab: -min(ab[0].area_px, ab[1].area_px)):
        if (a.index, b.index) not in folded:
            join(a.index, b.index)  # one top fabric over a varying number of layers
    if cfg.near_pieces_px > 0:  # one cloth: what lies between near pieces covers it
        if ctx.body_gaps is None:
            ctx.body_gaps = sorted((float(ctx.body_dist[a.index][b.mask].min()), a.index,
                                    b.index) for a in body for b in body if a.index < b.index)
        for gap, i, j in ctx.body_gaps:
            if gap > cfg.near_pieces_px:
                break
            join(i, j)
    roots: dict[int, list[Piece]] = {}
    for p in body:
        roots.setdefault(uf.find(p.index), []).append(p)
    groups = sorted(roots.values(), key=lambda g: -sum(p.area_px for p in g))
    group_of = {p.index: gi for gi, g in enumerate(groups) for p in g}
    links: dict[int, tuple[int, int]] = {}
    for i, (lo, hi) in crease_pair.items():
        g_lo, g_hi = group_of[lo], group_of[hi]
        if g_lo != g_hi:
            links[i] = (g_lo, g_hi)
    return groups, links


def _parts(mask: np.ndarray, own: np.ndarray) -> int:
    """How many connected components of ``mask`` hold pixels of ``own``."""
    _, labels = cv2.connectedComponents(mask.astype(np.uint8), connectivity=8)
    return int((np.unique(labels[own]) > 0).sum())


def _connect_parts(mask: np.ndarray, own: np.ndarray, width_px: int = 3) -> np.ndarray:
    """``mask`` with its components that hold pixels of ``own`` joined, the largest to the
    nearest of the others in turn, by a straight corridor ``width_px`` wide between their
    closest pixels."""
    out = mask.astype(np.uint8)
    while True:
        _, labels, stats, _ = cv2.connectedComponentsWithStats(out, connectivity=8)
        ids = [k for k in np.unique(labels[own]) if k > 0]
        if len(ids) < 2:
            return out.astype(bool)
        base = max(ids, key=lambda k: stats[k, cv2.CC_STAT_AREA])
        dist = _distance_to(labels == base)
        others = np.isin(labels, [k for k in ids if k != base])
        ys, xs = np.nonzero(others)
        m = int(np.argmin(dist[ys, xs]))
        yb, xb = np.nonzero(labels == base)
        n = int(np.argmin((xb - xs[m]) ** 2 + (yb - ys[m]) ** 2))
        cv2.line(out, (int(xs[m]), int(ys[m])), (int(xb[n]), int(yb[n])), 1, width_px)


def _region_mask(ctx: _Ctx, group: list[Piece]) -> np.ndarray:
    """A body region's pieces plus the upper fabric inside their convex hull (what occludes
    the region's own fabric), and a corridor between pieces that lie apart across the
    background (``near_pieces_px``)."""
    own = np.zeros(ctx.seg.shape, bool)
    for p in group:
        own |= p.mask
    garment = ctx.seg > BACKGROUND
    hull = hull_mask(own)
    filled = own | (garment & hull & (ctx.seg > min(p.cls for p in group)))
    filled |= own
    if ctx.cfg.near_pieces_px > 0 and len(group) > 1 and _parts(filled | (garment & hull),
                                                                   own) > 1:
        # pieces apart across the background (an arm over the body): one outline round them
        filled = _connect_parts(filled, own)
    # keep the part connected to the region's own fabric
    _, labels = cv2.connectedComponents(filled.astype(np.uint8), connectivity=8)
    keep = np.unique(labels[own])
    return np.isin(labels, keep[keep > 0])


def _build(ctx: _Ctx, groups: list[list[Piece]], links: dict[int, tuple[int, int]],
           uv: np.ndarray, types: list[str], kept: list[Keypoint], dropped: list[str],
           camera: CameraModel, stamp_ns: int, seq: int) -> Extraction | _Surplus:
    cfg = ctx.cfg
    masks = [_region_mask(ctx, g) for g in groups]
    outlines = [outer_contour(m) for m in masks]
    members: dict[int, list[int]] = {gi: [] for gi in range(len(groups))}
    # creases: the two regions of their band; a crease in no band may split a sleeve
    sleeve_creases: list[int] = []
    sleeve_dist = _distance_to(ctx.seg == SLEEVE)
    for i, t in enumerate(types):
        if t != "crease":
            continue
        if i in links:
            for g in links[i]:
                members[g].append(i)
        elif sleeve_dist[_pixel_index(uv[i], ctx.seg.shape)[::-1]] <= cfg.band_px:
            sleeve_creases.append(i)  # a fold inside a sleeve (a long sleeve folded twice)
    # vertices: the region with the nearest outline
    for i, t in enumerate(types):
        if t == "vertex":
            d = [_nearest_index(o, uv[i])[1] if len(o) else np.inf for o in outlines]
            members[int(np.argmin(d))].append(i)
    # sleeve runs
    sleeve_ids = [i for i, t in enumerate(types) if t == "sleeve"] + sleeve_creases
    silhouette = outer_contour(ctx.seg > BACKGROUND)
    runs, run_root_group, root_dist = _sleeve_runs(ctx, sleeve_ids, uv, types, outlines,
                                                   silhouette)
    surplus = [] if not ctx.cfg.join_runs else _join_detached(
        runs, run_root_group, root_dist, uv, types, np.array([k.score for k in kept]),
        ctx.seg == SLEEVE, ctx.cfg)
    if surplus:
        return _Surplus(tuple(surplus), "surplus_sleeve",
                        f"a surplus detection on a sleeve run of more than "
                        f"{cfg.max_run_nodes} nodes")
    for run, g in zip(runs, run_root_group, strict=True):
        if g is not None:
            members[g].append(run[0])
    used = {i for r in runs for i in r} | {i for m in members.values() for i in m}
    unplaced = [i for i in range(len(types)) if i not in used]
    creases = [i for i in unplaced if types[i] == "crease"]
    if creases and cfg.drop_unplaced_creases:
        return _Surplus(tuple(creases), "unplaced_crease",
                        "a crease peak with no two layers of fabric beside it and no sleeve "
                        "under it")
    if unplaced:
        i = unplaced[0]
        why = ("a crease needs two layers of fabric beside it" if types[i] == "crease"
               else "no sleeve run or body outline takes it")
        return _fail("unassigned_keypoint",
                     f"{types[i]} keypoint {i} at ({uv[i, 0]:.1f}, {uv[i, 1]:.1f}) belongs "
                     f"to no region ({why}): retry on the next frame", kept, dropped)
    # ring order along the outline of the region with the regions folded over it
    parts: list[RegionPart] = []
    for gi, group in enumerate(groups):
        nodes = members[gi]
        if not nodes:
            continue  # a patch of fabric without keypoints (e.g. the body under a flap)
        above = {hi for i, (lo, hi) in links.items() if lo == gi}
        joint = masks[gi].copy()
        for hi in above:
            joint |= masks[hi]
        outline = outer_contour(joint)
        order = ring_order(sorted(set(nodes)), uv, outline, cfg.on_outline_px)
        if len(order) < cfg.min_region_nodes:
            if all(types[i] == "crease" for i in order):
                continue  # the other side of a fold whose own fabric is hidden
            return _fail("too_few_keypoints",
                         f"body region {gi} ({sum(p.area_px for p in group)} px) has "
                         f"{len(order)} keypoints on its contour, {cfg.min_region_nodes} are "
                         f"needed: retry on the next frame", kept, dropped)
        layer = int(np.bincount([p.cls for p in group],
                                weights=[p.area_px for p in group]).argmax()) - BODY_0
        parts.append(RegionPart(len(parts), "body", max(0, min(2, layer)),
                                tuple(p.index for p in group), tuple(order), outline))
    if not parts:
        return _fail("too_few_keypoints",
                     f"the garment is in view but none of its {len(groups)} body region(s) has "
                     f"keypoints on its contour ({len(kept)} kept, {len(dropped)} dropped): "
                     "retry on the next frame", kept, dropped)
    sleeve_union = ctx.seg == SLEEVE
    if cfg.even_sleeve_runs:
        uv = uv.copy()
        for run in runs:
            if len(run) == cfg.max_run_nodes and all(types[i] == "sleeve" for i in run):
                uv[run] = even_along(uv[run])
    for run in runs:
        parts.extend(_split_run(run, types, len(parts), outer_contour(
            _run_mask(sleeve_union, run, uv))))
    graph_or_fail = _graph(ctx, parts, uv, types, camera, stamp_ns, seq)
    if isinstance(graph_or_fail, ExtractionFailure):
        return Extraction(None, graph_or_fail, tuple(parts), tuple(kept), tuple(dropped))
    return Extraction(graph_or_fail, None, tuple(parts), tuple(kept), tuple(dropped))


def ring_order(nodes: list[int], uv: np.ndarray, outline: np.ndarray, on_outline_px: float
               ) -> list[int]:
    """A body region's nodes in ring order: those on its outline in the outline's order, then
    each node inside (a sleeve's end lying on the body) where it lengthens the ring least."""
    if len(outline) == 0:
        return nodes
    near = {i: _nearest_index(outline, uv[i]) for i in nodes}
    ring = sorted((i for i in nodes if near[i][1] <= on_outline_px), key=lambda i: near[i][0])
    inside = sorted((i for i in nodes if near[i][1] > on_outline_px), key=lambda i: near[i][1])
    for i in inside:
        if len(ring) < 2:
            ring.append(i)
            continue
        cost = [np.linalg.norm(uv[ring[k]] - uv[i]) + np.linalg.norm(uv[i] - uv[ring[k - 1]])
                - np.linalg.norm(uv[ring[k]] - uv[ring[k - 1]]) for k in range(len(ring))]
        ring.insert(int(np.argmin(cost)), i)
    return ring


def _on_fabric(garment: np.ndarray, a: np.ndarray, b: np.ndarray) -> float:
    """Fraction of the segment a-b (pixels) that lies on ``garment``."""
    n = max(2, int(np.ceil(np.linalg.norm(b - a))) + 1)
    pts = a + np.linspace(0, 1, n)[:, None] * (b - a)
    h, w = garment.shape
    x = np.clip(pts[:, 0].astype(int), 0, w - 1)
    y = np.clip(pts[:, 1].astype(int), 0, h - 1)
    return float(garment[y, x].mean())


def _sleeve_runs(ctx: _Ctx, ids: list[int], uv: np.ndarray, types: list[str],
                 filled_outlines: list[np.ndarray], silhouette: np.ndarray
                 ) -> tuple[list[list[int]], list[int | None], list[float]]:
    """Sleeve keypoints grouped by distance into runs, root first, the body region each run
    joins (None: no body outline near) and its root's distance (px) from that outline.

    Two sleeve keypoints may be consecutive when they are at most ``sleeve_gap_px`` apart over
    sleeve fabric; the runs are the cheapest cover of the keypoints by such paths of at most
    ``max_run_nodes`` sleeve nodes (and ``max_run_creases`` crease nodes) that turn by at most
    ``max_turn_deg`` at a sleeve node (a crease node may fold a run back): cost = path length
    + ``turn_cost_px`` per radian turned + ``run_cost_px`` per run (:func:`sleeve_path_cover`).
    The root is the run's end nearest both the body's outline and the garment's silhouette: an
    armhole is on the body's outline when the sleeve lies flat, and on the silhouette when the
    sleeve is folded over the body (its cuff then lies inside)."""
    cfg = ctx.cfg
    runs = sleeve_path_cover(ids, uv, types, ctx.seg == SLEEVE, cfg)
    groups: list[int | None] = []
    root_dist: list[float] = []
    for r, run in enumerate(runs):
        def score(i: int) -> tuple[float, float, int]:
            d_body = [_outline_distance(f, uv[i]) for f in filled_outlines]
            g = int(np.argmin(d_body))
            return d_body[g] + _outline_distance(silhouette, uv[i]), d_body[g], g

        ends = [run[0], run[-1]] if len(run) > 1 else [run[0]]
        scored = [(score(i), i) for i in ends if types[i] == "sleeve"] or [(score(run[0]),
                                                                             run[0])]
        (_, d_body, g), root = min(scored)
        if root != run[0]:
            runs[r] = run[::-1]
        groups.append(g if d_body <= cfg.attach_px else None)
        root_dist.append(d_body)
    return runs, groups, root_dist


def _join_detached(runs: list[list[int]], groups: list[int | None], root_dist: list[float],
                   uv: np.ndarray, types: list[str], scores: np.ndarray, fabric: np.ndarray,
                   cfg: AssemblyConfig) -> list[int]:
    """Join each sleeve run that does not start at an armhole to the attached run whose cuff end
    it continues, and return the surplus sleeve detections of runs that then hold more than
    ``max_run_nodes`` nodes (``runs``, ``groups`` and ``root_dist`` are updated in place).

    The heatmap of a sleeve is a ridge along the sleeve's axis, so the decoder may find more
    peaks on one sleeve than the sleeve has nodes; the cover then needs two runs for it and the
    outer one hangs free (or, near the body's side, is taken for a sleeve of its own). A run
    hanging free joins the attached run whose tip is nearest one of its ends, within
    ``sleeve_gap_px`` over sleeve fabric; an attached run whose root lies farther from the body
    than another run's root (by more than ``on_outline_px``) may join that run's tip by its own
    root (not by its tip: two cuffs meeting on the body are two sleeves). A run too long is
    thinned: the closer of two neighbouring sleeve detections is a duplicate; of such a pair
    the weaker is left out (never the root, never the cuff end, never a crease). A run whose
    fabric leaves the image beyond its tip (``out_of_view_px``) has its cuff out of view: one
    node fewer, and its tip may go. Fabric here
    reaches ``off_garment_px`` beyond the sleeve's label, as keypoints do (a cuff detected just
    past the label's end is the cuff)."""
    exits = _exits(fabric) if cfg.out_of_view_px > 0 else np.zeros((0, 2))
    fabric = _dilate(fabric, max(1, int(round(cfg.off_garment_px))))
    while True:
        best: tuple[float, int, int, bool] | None = None
        for d, run in enumerate(runs):
            detached = groups[d] is None
            for a, tip_run in enumerate(runs):
                if a == d or groups[a] is None or \
                        not (detached or root_dist[d] > root_dist[a] + cfg.on_outline_px):
                    continue  # an attached run continues one nearer the body, or is a sleeve
                tip = uv[tip_run[-1]]
                # an attached run continues by its root (two cuffs meeting on the body are
                # two sleeves); a detached one by either end
                for flip, end in ((False, run[0]), (True, run[-1]))[:2 if detached else 1]:
                    gap = float(np.linalg.norm(uv[end] - tip))
                    if gap <= cfg.sleeve_gap_px and \
                            _on_fabric(fabric, tip, uv[end]) >= cfg.fabric_fraction and \
                            (best is None or gap < best[0]):
                        best = (gap, d, a, flip)
        if best is None:
            break
        _, d, a, flip = best
        runs[a] = runs[a] + (runs[d][::-1] if flip else runs[d])
        del runs[d], groups[d], root_dist[d]
    surplus: list[int] = _duplicate_roots(runs, uv, types, scores, cfg.duplicate_root_px)
    if surplus:
        return surplus
    for run in runs:
        run = list(run)
        cut = len(run) > 1 and _leaves_view(uv[run[0]], uv[run[-1]], exits, cfg)
        while sum(types[i] == "sleeve" for i in run) > cfg.max_run_nodes - cut:
            pairs = [(float(np.linalg.norm(uv[run[k + 1]] - uv[run[k]])), k)
                     for k in range(len(run) - 1)]
            choice = None
            for _, k in sorted(pairs):
                cands = [m for m in (k, k + 1) if 0 < m < len(run) - (not cut)
                         and types[run[m]] == "sleeve"]
                if cands:
                    choice = min(cands, key=lambda m: scores[run[m]])
                    break
            if choice is None:
                break
            if cut and choice < len(run) - 1 and types[run[-1]] == "sleeve" and \
                    np.linalg.norm(uv[run[choice + 1]] - uv[run[choice - 1]]) > cfg.sleeve_gap_px:
                # the cuff is out of view and dropping this one would part the run past
                # sleeve_gap_px (seed 16's fling in the loop, never assembled): the
                # detection nearest the edge goes instead
                choice = len(run) - 1
            surplus.append(run.pop(choice))
    return surplus


def _duplicate_roots(runs: list[list[int]], uv: np.ndarray, types: list[str],
                     scores: np.ndarray, within_px: float) -> list[int]:
    """The weaker detection of each run of one sleeve detection lying within ``within_px``
    of another run's root (a second peak on one armhole)."""
    out: list[int] = []
    if within_px <= 0:
        return out
    for r, run in enumerate(runs):
        if len(run) != 1 or types[run[0]] != "sleeve" or run[0] in out:
            continue
        for o, other in enumerate(runs):
            root = other[0]
            if o != r and types[root] == "sleeve" and root not in out and \
                    np.linalg.norm(uv[root] - uv[run[0]]) <= within_px:
                out.append(min((run[0], root), key=lambda i: scores[i]))
                break
    return out


def _exits(fabric: np.ndarray) -> np.ndarray:
    """[K, 2] (u, v) pixel centres of ``fabric`` on the image's outermost rows and columns:
    where the fabric leaves the view."""
    frame = np.zeros_like(fabric, dtype=bool)
    frame[0, :] = frame[-1, :] = frame[:, 0] = frame[:, -1] = True
    ys, xs = np.nonzero(fabric & frame)
    return np.c_[xs, ys].astype(float) + 0.5


def _leaves_view(root: np.ndarray, tip: np.ndarray, exits: np.ndarray,
                 cfg: AssemblyConfig) -> bool:
    """Whether the sleeve fabric of a run from ``root`` to ``tip`` leaves the image within
    ``out_of_view_px`` of the tip, beyond it (farther from the root than the tip is), over
    ``out_of_view_min_px`` of the image's edge or more (a cuff in view may graze the edge):
    its cuff, the sleeve's last sample, is then out of view."""
    if not len(exits) or cfg.out_of_view_px <= 0:
        return False
    near = np.linalg.norm(exits - tip, axis=1) <= cfg.out_of_view_px
    beyond = np.linalg.norm(exits - root, axis=1) > np.linalg.norm(tip - root)
    return float((near & beyond).sum()) >= max(1.0, cfg.out_of_view_min_px)


def _outline_distance(outline: np.ndarray, uv: np.ndarray) -> float:
    return _nearest_index(outline, uv)[1] if len(outline) else float("inf")


def _step_weights(group: list[int], uv: np.ndarray, fabric: np.ndarray,
                  cfg: AssemblyConfig) -> np.ndarray:
    """[n, n] step lengths (px) between the group's keypoints, 0 where no step is allowed."""
    n = len(group)
    w = np.zeros((n, n))
    for a in range(n):
        for b in range(a + 1, n):
            pa, pb = uv[group[a]], uv[group[b]]
            d = float(np.linalg.norm(pa - pb))
            if d <= cfg.sleeve_gap_px and _on_fabric(fabric, pa, pb) >= cfg.fabric_fraction:
                w[a, b] = w[b, a] = d + 1e-6
    return w


def sleeve_path_cover(ids: list[int], uv: np.ndarray, types: list[str], fabric: np.ndarray,
                      cfg: AssemblyConfig) -> list[list[int]]:
    """The cheapest cover of keypoints ``ids`` by disjoint paths (see :func:`_sleeve_runs`),
    exactly by dynamic programming over subsets (``ids`` beyond ``max_cover_nodes`` are covered
    greedily in chunks)."""
    if len(ids) > cfg.max_cover_nodes:
        ordered = sorted(ids, key=lambda i: (uv[i, 0], uv[i, 1]))
        half = len(ordered) // 2
        return (sleeve_path_cover(ordered[:half], uv, types, fabric, cfg)
                + sleeve_path_cover(ordered[half:], uv, types, fabric, cfg))
    n = len(ids)
    if n == 0:
        return []
    w = _step_weights(ids, uv, fabric, cfg)
    cos_max = np.cos(np.radians(cfg.max_turn_deg))
    paths: list[tuple[int, float, list[int]]] = []  # (bit mask, cost, local indices)
    # the tables the path search reads: neighbours, and per (previous, tip, next) step the
    # turn's cosine and angle (the search visits the same triples many times over)
    p = uv[ids]
    steps = p[None, :, :] - p[:, None, :]  # [a, b] = p[b] - p[a]
    lengths = np.linalg.norm(steps, axis=2)
    cos = np.einsum("abk,bck->abc", steps, steps) / (
        lengths[:, :, None] * lengths[None, :, :] + 1e-9)
    turns = np.arccos(np.clip(cos, -1.0, 1.0))
    neighbours = [np.nonzero(w[a])[0].tolist() for a in range(n)]
    is_sleeve = [types[i] == "sleeve" for i in ids]
    is_crease = [types[i] == "crease" for i in ids]

    def extend(path: list[int], cost: float, sleeves: int, creases: int) -> None:
        mask = sum(1 << k for k in path)
        paths.append((mask, cost + cfg.run_cost_px, list(path)))
        tip = path[-1]
        for nxt in neighbours[tip]:
            if nxt in path:
                continue
            more = sleeves + is_sleeve[nxt]
            folds = creases + is_crease[nxt]
            if more > cfg.max_run_nodes or folds > cfg.max_run_creases:
                continue
            turn = 0.0
            if len(path) >= 2:
                prev = path[-2]
                if cos[prev, tip, nxt] < cos_max and not is_crease[tip]:
                    continue
                turn = float(turns[prev, tip, nxt])
            extend([*path, nxt], cost + float(w[tip, nxt]) + cfg.turn_cost_px * turn, more,
                   folds)

    for start in range(n):
        kind = types[ids[start]]
        extend([start], 0.0, int(kind == "sleeve"), int(kind == "crease"))
    by_low: dict[int, list[tuple[int, float, list[int]]]] = {}
    for p in paths:
        low = (p[0] & -p[0]).bit_length() - 1
        by_low.setdefault(low, []).append(p)
    full = (1 << n) - 1
    best: dict[int, tuple[float, int, list[int]]] = {0: (0.0, -1, [])}
    for mask in range(full + 1):  # increasing: every subset is final before it is extended
        if mask not in best:
            continue
        rest = full & ~mask
        if not rest:
            continue
        low = (rest & -rest).bit_length() - 1
        for pmask, cost, path in by_low.get(low, []):
            if pmask & mask or pmask & ~rest:
                continue
            # a path counted from its lowest node: it must not include covered nodes
            new = mask | pmask
            total = best[mask][0] + cost
            if new not in best or total < best[new][0]:
                best[new] = (total, mask, path)
    runs = []
    mask = full
    while mask:
        _, prev, path = best[mask]
        runs.append([ids[k] for k in path])
        mask = prev
    return runs[::-1]


def even_along(points: np.ndarray) -> np.ndarray:
    """The polyline ``points`` [K, 2] with its first and last point kept and the ones between
    moved along it to equal arc length (a degenerate polyline is returned as it is)."""
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    if cum[-1] <= 0:
        return points.copy()
    s = np.linspace(0.0, cum[-1], len(points))
    return np.stack([np.interp(s, cum, points[:, 0]), np.interp(s, cum, points[:, 1])], axis=1)


def _run_mask(sleeve: np.ndarray, run: list[int], uv: np.ndarray) -> np.ndarray:
    """The sleeve fabric connected to the run's nodes."""
    _, labels = cv2.connectedComponents(_dilate(sleeve, 1).astype(np.uint8), connectivity=8)
    ids = {labels[_pixel_index(uv[i], sleeve.shape)[::-1]] for i in run}
    ids.discard(0)
    return np.isin(labels, list(ids)) & sleeve if ids else np.zeros_like(sleeve)


def _split_run(run: list[int], types: list[str], first_id: int, outline: np.ndarray
               ) -> list[RegionPart]:
    """A sleeve run as one region per stretch between crease nodes (a crease is in both)."""
    parts: list[RegionPart] = []
    current: list[int] = []
    for i in run:
        current.append(i)
        if types[i] == "crease" and len(current) > 1:
            parts.append(RegionPart(first_id + len(parts), "sleeve", 0, (), tuple(current),
                                    outline))
            current = [i]
    if len(current) > 1 or not parts:
        parts.append(RegionPart(first_id + len(parts), "sleeve", 0, (), tuple(current),
                                outline))
    return parts


def _graph(ctx: _Ctx, parts: list[RegionPart], uv: np.ndarray, types: list[str],
           camera: CameraModel, stamp_ns: int, seq: int) -> TopoGraph | ExtractionFailure:
    cfg = ctx.cfg
    n = len(types)
    garment = ctx.seg > BACKGROUND
    heights = np.zeros(n)
    for i in range(n):
        x, y = _pixel_index(uv[i], ctx.seg.shape)
        window = ctx.seg[max(0, y - 1):y + 2, max(0, x - 1):x + 2].ravel()
        window = window[window > BACKGROUND]
        below = max((LAYERS_BELOW[int(c)] for c in window), default=0)
        if types[i] != "vertex" and window.size and (window == SLEEVE).all():
            below = 0
        heights[i] = below * cfg.fabric_thickness_m
    p = np.array([camera.pixel_to_table(uv[i:i + 1], heights[i])[0] for i in range(n)])
    p = p.reshape(-1, 3)
    centres: dict[int, np.ndarray] = {}
    for part in parts:
        if part.kind == "body":
            mask = np.zeros(ctx.seg.shape, bool)
            for k in part.pieces:
                mask |= ctx.pieces[k].mask
            ys, xs = np.nonzero(mask)
            c_uv = np.array([[xs.mean() + 0.5, ys.mean() + 0.5]])
            centres[part.id] = camera.pixel_to_table(c_uv, float(np.mean(heights[list(
                part.nodes)])))[0]
        else:
            centres[part.id] = p[list(part.nodes)].mean(axis=0)
    membership: dict[int, list[int]] = {i: [] for i in range(n)}
    for part in parts:
        for i in part.nodes:
            membership[i].append(part.id)
    pairs: list[tuple[int, int, RegionPart]] = []
    seen: set[frozenset[int]] = set()
    for part in parts:
        ring = list(zip(part.nodes, part.nodes[1:], strict=False))
        if part.kind == "body" and len(part.nodes) >= 3:
            ring.append((part.nodes[-1], part.nodes[0]))
        for i, j in ring:
            key = frozenset((i, j))
            if i != j and key not in seen:
                seen.add(key)
                pairs.append((i, j, part))
    if n:
        rows = [i for i, _, _ in pairs] + list(range(n))
        cols = [j for _, j, _ in pairs] + list(range(n))
        adj = coo_matrix((np.ones(len(rows)), (rows, cols)), shape=(n, n))
        count, labels = connected_components(adj, directed=False)
        if count > 1:
            comps = [sorted(np.nonzero(labels == c)[0].tolist()) for c in range(count)]
            desc = "; ".join(", ".join(f"{types[i]}{i}" for i in c) for c in comps)
            return ExtractionFailure("disconnected",
                                     f"the graph falls into {count} parts ({desc}): a part "
                                     f"without a keypoint where it joins the rest; retry on "
                                     f"the next frame")
    nodes = []
    for i in range(n):
        regs = sorted(set(membership[i]))
        pc = np.mean([centres[r] for r in regs], axis=0) if regs else p[i]
        nodes.append(GraphNode(id=i, type=types[i], p=_vec(p[i]), velocity=(0.0, 0.0, 0.0),
                               h=float(heights[i]), p_c=_vec(pc), regions=tuple(regs),
                               pixel=(float(uv[i, 0]), float(uv[i, 1])), visible=True))
    edges = [_edge(i, j, part, uv, p, heights, camera, cfg, garment) for i, j, part in pairs]
    regions = tuple(Region(id=part.id, kind=part.kind, layer=part.layer, nodes=part.nodes)
                    for part in parts)
    return TopoGraph(stamp_ns=stamp_ns, frame_id="table", seq=seq, source="observed",
                     nodes=tuple(nodes), edges=tuple(edges), regions=regions)


def _edge(i: int, j: int, part: RegionPart, uv: np.ndarray, p: np.ndarray,
          heights: np.ndarray, camera: CameraModel, cfg: AssemblyConfig,
          garment: np.ndarray) -> GraphEdge:
    """Edge features from the outline between nodes i and j (see the module docstring)."""
    length = float(np.linalg.norm(p[i] - p[j]))
    outline = part.outline
    arc = np.zeros((0, 2))
    if len(outline):
        a, _ = _nearest_index(outline, uv[i])
        b, _ = _nearest_index(outline, uv[j])
        k = len(outline)
        if part.kind == "body":
            lo, hi = (a, b) if a <= b else (b, a)
            inner = outline[lo:hi + 1]
            outer = np.concatenate([outline[hi:], outline[:lo + 1]])
            # the arc between the two nodes is the one without the region's other nodes
            others = [_nearest_index(outline, uv[m])[0] for m in part.nodes if m not in (i, j)]
            inside = sum(lo < o < hi for o in others)
            arc = inner if inside == 0 or (inside < len(others) and len(inner) <= k / 2) \
                else outer
        else:
            d = uv[j] - uv[i]
            t = ((outline - uv[i]) @ d) / max(float(d @ d), 1e-9)
            arc = outline[(t >= 0) & (t <= 1)]
    mid_h = float((heights[i] + heights[j]) / 2)
    if len(arc) == 0:
        return GraphEdge(source=i, target=j, length=length, stretch=1.0,
                         d_ij=max(length, 1e-9), p_ij=_vec((p[i] + p[j]) / 2),
                         r_ij=(0.0, 0.0, 0.0))
    d = uv[j] - uv[i]
    t = np.clip(((arc - uv[i]) @ d) / max(float(d @ d), 1e-9), 0, 1)
    closest = uv[i] + t[:, None] * d
    dist = np.linalg.norm(arc - closest, axis=1)
    k = int(np.argmax(dist))
    p_ij = camera.pixel_to_table(arc[k:k + 1], mid_h)[0]
    foot = camera.pixel_to_table(closest[k:k + 1], mid_h)[0]
    offset = p_ij - foot
    norm = float(np.linalg.norm(offset))
    r_ij = offset / norm if dist[k] > cfg.outline_on_edge_px and norm > 0 else np.zeros(3)
    d_ij = max(length, 1e-9)
    return GraphEdge(source=i, target=j, length=length, stretch=length / d_ij, d_ij=d_ij,
                     p_ij=_vec(p_ij), r_ij=_vec(r_ij))


def _vec(a: np.ndarray) -> tuple[float, float, float]:
    return (float(a[0]), float(a[1]), float(a[2]))


def assemble_output(output: PerceptionOutput, camera: CameraModel,
                    cfg: AssemblyConfig | None = None, stamp_ns: int = 0,
                    seq: int = 0) -> Extraction:
    """:func:`assemble` on the learned half's output for one image."""
    return assemble(output.keypoints, output.segmentation, camera, cfg, stamp_ns, seq)


# --- drawing -------------------------------------------------------------------------------

LAYER_COLOURS_RGB = np.array([[0, 0, 0], [255, 200, 0], [0, 160, 0], [0, 120, 200],
                              [200, 0, 200]], np.uint8)
NODE_COLOURS_RGB = {"vertex": (255, 60, 60), "crease": (60, 255, 255), "sleeve": (255, 255, 60)}


def draw_graph(rgb: np.ndarray, graph: TopoGraph | None, segmentation: np.ndarray | None = None,
               scale: int = 1, label: str = "") -> np.ndarray:
    """An rgb8 overlay: the image (blended with the segmentation's colours when given), the
    graph's edges and its nodes (red vertex, cyan crease, yellow sleeve; hollow = not visible),
    upscaled ``scale`` times; ``label`` written in the corner."""
    img = np.asarray(rgb, np.uint8).copy()
    if segmentation is not None:
        colours = LAYER_COLOURS_RGB[np.clip(segmentation, 0, len(LAYER_COLOURS_RGB) - 1)]
        garment = (segmentation > 0)[..., None]
        img = np.where(garment, (0.5 * img + 0.5 * colours).astype(np.uint8), img)
    if scale > 1:
        img = cv2.resize(img, None, fx=scale, fy=scale, interpolation=cv2.INTER_NEAREST)
    if graph is not None:
        px = {n.id: n.pixel for n in graph.nodes if n.pixel is not None}
        for e in graph.edges:
            if e.source in px and e.target in px:
                a = tuple(int(round(c * scale)) for c in px[e.source])
                b = tuple(int(round(c * scale)) for c in px[e.target])
                cv2.line(img, a, b, (255, 255, 255), max(1, scale // 2), cv2.LINE_AA)
        for n in graph.nodes:
            if n.pixel is None:
                continue
            c = tuple(int(round(v * scale)) for v in n.pixel)
            cv2.circle(img, c, max(2, scale + 1), NODE_COLOURS_RGB[n.type],
                       -1 if n.visible else 1, cv2.LINE_AA)
    if label:
        cv2.putText(img, label, (4, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (255, 255, 255), 1,
                    cv2.LINE_AA)
    return img
