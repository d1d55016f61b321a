"""Frozen dataclasses of the TopoFold messages (one per JSON Schema in ``schemas/``).

Every message carries ``stamp_ns`` (nanoseconds of ROS time, sim time under ``/clock``),
``frame_id`` (``table`` for 3D: origin on the table plane, z up, metres; ``camera_color_optical``
for pixels) and ``seq`` (per-publisher counter). ``SCHEMA`` and ``VERSION`` are class constants
and travel in the JSON as ``schema`` and ``version``.

Vectors are tuples of floats: ``Vec3 = (x, y, z)`` metres, ``Pixel = (u, v)`` pixels.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import ClassVar, Literal

Vec3 = tuple[float, float, float]
Pixel = tuple[float, float]
NodeType = Literal["vertex", "crease", "sleeve"]
GraphSource = Literal["observed", "tracked", "corrected", "predicted", "truth"]
RegionKind = Literal["body", "sleeve"]
FoldKind = Literal["none", "sleeve_left", "sleeve_right", "body"]
FoldStage = Literal["idle", "extract", "approach", "lift", "place", "leave", "done"]
ControlMode = Literal["jacobian", "fallback", "hold"]
ExtractionOutcome = Literal["extracted", "failed", "skipped"]

NODE_TYPES: tuple[str, ...] = ("vertex", "crease", "sleeve")

# Relative tolerance for stored derived quantities (stretch = length / d_ij).
DERIVED_RTOL = 1e-6
DERIVED_ATOL = 1e-9


@dataclass(frozen=True)
class Message:
    """Fields common to every message."""

    SCHEMA: ClassVar[str] = ""
    VERSION: ClassVar[int] = 1

    stamp_ns: int
    frame_id: str
    seq: int

    def invariant_errors(self) -> list[str]:
        """Content rules a JSON Schema cannot state; empty when the message is valid."""
        return []


# --- TopoGraph ----------------------------------------------------------------------------


@dataclass(frozen=True)
class GraphNode:
    """A node v_i: position p (m), velocity (m/s), height h above the table (m), region
    centre p_c (m), region ids, image pixel (or None) and visibility."""

    id: int
    type: NodeType
    p: Vec3
    velocity: Vec3
    h: float
    p_c: Vec3
    regions: tuple[int, ...]
    pixel: Pixel | None
    visible: bool


@dataclass(frozen=True)
class GraphEdge:
    """An edge e_ij along a region contour: length |p_i - p_j| (m), stretch = length / d_ij,
    rest length d_ij (m), farthest outline point p_ij (m), its unit direction r_ij."""

    source: int
    target: int
    length: float
    stretch: float
    d_ij: float
    p_ij: Vec3
    r_ij: Vec3


@dataclass(frozen=True)
class Region:
    """A region Λ_k: a flat body region cut by creases or one run of sleeve nodes; ``layer``
    counts the fabric layers folded over it (2 = two or more); ``nodes`` in contour order."""

    id: int
    kind: RegionKind
    layer: int
    nodes: tuple[int, ...]


def _graph_errors(nodes: tuple[GraphNode, ...], edges: tuple[GraphEdge, ...],
                  regions: tuple[Region, ...]) -> list[str]:
    errors: list[str] = []
    node_ids = [n.id for n in nodes]
    if len(set(node_ids)) != len(node_ids):
        errors.append("node ids are not unique")
    region_ids = [r.id for r in regions]
    if len(set(region_ids)) != len(region_ids):
        errors.append("region ids are not unique")
    known_nodes, known_regions = set(node_ids), set(region_ids)
    seen_edges: set[frozenset[int]] = set()
    for k, e in enumerate(edges):
        for end in (e.source, e.target):
            if end not in known_nodes:
                errors.append(f"edges[{k}] names unknown node {end}")
        if e.source == e.target:
            errors.append(f"edges[{k}] is a self-loop on node {e.source}")
        key = frozenset((e.source, e.target))
        if key in seen_edges:
            errors.append(f"edges[{k}] repeats edge {e.source}-{e.target}")
        seen_edges.add(key)
        if not math.isclose(e.stretch, e.length / e.d_ij, rel_tol=DERIVED_RTOL,
                            abs_tol=DERIVED_ATOL):
            errors.append(f"edges[{k}] stretch {e.stretch} != length / d_ij = "
                          f"{e.length / e.d_ij}")
    members: dict[int, set[int]] = {n: set() for n in known_nodes}
    for r in regions:
        for n in r.nodes:
            if n not in known_nodes:
                errors.append(f"region {r.id} names unknown node {n}")
            else:
                members[n].add(r.id)
    for n in nodes:
        for r in n.regions:
            if r not in known_regions:
                errors.append(f"node {n.id} names unknown region {r}")
        if set(n.regions) != members.get(n.id, set()):
            errors.append(f"node {n.id} lists regions {sorted(n.regions)} but the regions "
                          f"listing it are {sorted(members.get(n.id, set()))}")
    return errors


@dataclass(frozen=True)
class TopoGraph(Message):
    """The garment's topological graph G = <V, E> with its regions (DESIGN.md section 1)."""

    SCHEMA: ClassVar[str] = "topofold/TopoGraph"

    source: GraphSource
    nodes: tuple[GraphNode, ...]
    edges: tuple[GraphEdge, ...]
    regions: tuple[Region, ...]

    def invariant_errors(self) -> list[str]:
        return _graph_errors(self.nodes, self.edges, self.regions)

    def node(self, node_id: int) -> GraphNode:
        """The node with this id; KeyError if absent."""
        for n in self.nodes:
            if n.id == node_id:
                return n
        raise KeyError(f"no node {node_id} in graph seq {self.seq}")

    def count_by_type(self) -> dict[str, int]:
        """Number of nodes of each type, every type present as a key."""
        counts = dict.fromkeys(NODE_TYPES, 0)
        for n in self.nodes:
            counts[n.type] += 1
        return counts


@dataclass(frozen=True)
class GarmentTruth(TopoGraph):
    """The simulator's ground-truth graph (source 'truth') plus the garment's projected area
    (m^2), its flat unfolded area (m^2) and its maximum diameter on the table (m)."""

    SCHEMA: ClassVar[str] = "topofold/GarmentTruth"

    area_m2: float
    flat_area_m2: float
    max_diameter_m: float

    @property
    def area_ratio(self) -> float:
        """Projected area over flat area (1 = unfolded)."""
        return self.area_m2 / self.flat_area_m2

    def invariant_errors(self) -> list[str]:
        errors = super().invariant_errors()
        if self.source != "truth":
            errors.append(f"GarmentTruth source must be 'truth', not {self.source!r}")
        return errors


# --- Perception ---------------------------------------------------------------------------


@dataclass(frozen=True)
class Keypoint:
    """A decoded heatmap peak at column u, row v (pixels), score in [0, 1]."""

    type: NodeType
    u: float
    v: float
    score: float
    visible: bool


@dataclass(frozen=True)
class KeypointSet(Message):
    """All keypoints decoded from one image of image_width x image_height pixels."""

    SCHEMA: ClassVar[str] = "topofold/KeypointSet"

    image_width: int
    image_height: int
    keypoints: tuple[Keypoint, ...]

    def invariant_errors(self) -> list[str]:
        errors = []
        for k, kp in enumerate(self.keypoints):
            if not (0 <= kp.u <= self.image_width and 0 <= kp.v <= self.image_height):
                errors.append(f"keypoints[{k}] at ({kp.u}, {kp.v}) lies outside the "
                              f"{self.image_width}x{self.image_height} image")
        return errors


@dataclass(frozen=True)
class NodeTrack:
    """One tracked node: pixel (u, v), 3D position p in the table frame (m) or None."""

    node_id: int
    pixel: Pixel
    p: Vec3 | None
    visible: bool
    confidence: float


@dataclass(frozen=True)
class NodeTracks(Message):
    """Tracks of the nodes of observed graph ``graph_seq`` in the image of ``stamp_ns``."""

    SCHEMA: ClassVar[str] = "topofold/NodeTracks"

    graph_seq: int
    tracks: tuple[NodeTrack, ...]

    def invariant_errors(self) -> list[str]:
        ids = [t.node_id for t in self.tracks]
        return [] if len(set(ids)) == len(ids) else ["track node ids are not unique"]


@dataclass(frozen=True)
class ExtractionStatus(Message):
    """The extractor's verdict on the image of ``stamp_ns``: ``extracted`` (observed graph
    ``graph_seq`` was published for it, before this message), ``failed`` (``reason`` says
    why; it is retried on a later image) or ``skipped`` (no extraction was due: ``reason``
    says why). One per image, so a node that must act on every image in the extractor's order
    (the tracker in the sim's lockstep) knows when it has heard all there is."""

    SCHEMA: ClassVar[str] = "topofold/ExtractionStatus"

    outcome: ExtractionOutcome
    graph_seq: int | None
    reason: str

    def invariant_errors(self) -> list[str]:
        if (self.outcome == "extracted") != (self.graph_seq is not None):
            return [f"graph_seq is {self.graph_seq} for outcome {self.outcome!r}: a graph_seq "
                    "belongs to 'extracted' alone"]
        return []


# --- Dynamics and control -----------------------------------------------------------------


@dataclass(frozen=True)
class RobotAction(Message):
    """a_t = (p_robot, gripper): grasp point (m, table frame), gripper 1 = closed."""

    SCHEMA: ClassVar[str] = "topofold/RobotAction"

    p_robot: Vec3
    gripper: int
    grasped_node: int | None


@dataclass(frozen=True)
class DeformationJacobian(Message):
    """J_f, shape [3 * len(feature_nodes), 3]: rows feature node k's (x, y, z) at 3k..3k+2,
    columns the grasp point's (x, y, z); table frame, metres per metre."""

    SCHEMA: ClassVar[str] = "topofold/DeformationJacobian"

    graph_seq: int
    grasp_node: int
    feature_nodes: tuple[int, ...]
    jacobian: tuple[Vec3, ...]
    condition_number: float

    def invariant_errors(self) -> list[str]:
        rows = 3 * len(self.feature_nodes)
        if len(self.jacobian) != rows:
            return [f"jacobian has {len(self.jacobian)} rows, 3 x {len(self.feature_nodes)} "
                    f"feature nodes = {rows} expected"]
        return []


@dataclass(frozen=True)
class FoldStatus(Message):
    """The controller's place in the fold plan; ``targets[k]`` is feature_nodes[k]'s target
    (m, table frame); ``success`` is None until the trial is judged."""

    SCHEMA: ClassVar[str] = "topofold/FoldStatus"

    fold_index: int
    folds_planned: int
    fold_kind: FoldKind
    stage: FoldStage
    grasp_node: int | None
    feature_nodes: tuple[int, ...]
    targets: tuple[Vec3, ...]
    control_mode: ControlMode
    done: bool
    success: bool | None
    max_diameter_m: float | None
    area_ratio: float | None
    message: str

    def invariant_errors(self) -> list[str]:
        if len(self.targets) != len(self.feature_nodes):
            return [f"{len(self.targets)} targets for {len(self.feature_nodes)} feature nodes"]
        return []


MESSAGE_TYPES: tuple[type[Message], ...] = (
    TopoGraph, GarmentTruth, KeypointSet, NodeTracks, ExtractionStatus, RobotAction,
    DeformationJacobian, FoldStatus,
)
