"""One valid example of every message: a flat jacket seen from above.

Used by the golden-file tests, the fuzz tests' seeds and the demo publisher. The jacket is the
paper's topology at rest: one body region (vertex nodes at hem, armpits, shoulders) and two
sleeve regions (axis nodes from the shoulder to the cuff), every edge taut (stretch 1).
"""

from __future__ import annotations

import math

from msgs_json.types import (
    DeformationJacobian,
    ExtractionStatus,
    FoldStatus,
    GarmentTruth,
    GraphEdge,
    GraphNode,
    Keypoint,
    KeypointSet,
    NodeTrack,
    NodeTracks,
    Region,
    RobotAction,
    TopoGraph,
    Vec3,
)

# Flat jacket in the table frame, metres: (id, type, x, y).
_JACKET_NODES: tuple[tuple[int, str, float, float], ...] = (
    (0, "vertex", -0.25, -0.35),  # hem, left
    (1, "vertex", 0.25, -0.35),  # hem, right
    (2, "vertex", 0.25, 0.10),  # armpit, right
    (3, "vertex", 0.20, 0.30),  # shoulder, right
    (4, "vertex", -0.20, 0.30),  # shoulder, left
    (5, "vertex", -0.25, 0.10),  # armpit, left
    (6, "sleeve", 0.33, 0.22),  # right sleeve root
    (7, "sleeve", 0.50, 0.05),
    (8, "sleeve", 0.66, -0.12),  # right cuff
    (9, "sleeve", -0.33, 0.22),  # left sleeve root
    (10, "sleeve", -0.50, 0.05),
    (11, "sleeve", -0.66, -0.12),  # left cuff
)
_JACKET_REGIONS: tuple[tuple[int, str, tuple[int, ...]], ...] = (
    (0, "body", (0, 1, 2, 3, 4, 5)),
    (1, "sleeve", (6, 7, 8)),
    (2, "sleeve", (9, 10, 11)),
)
# Sleeve roots hang on the shoulders: these edges join the parts along the outline.
_JOINING_EDGES: tuple[tuple[int, int], ...] = ((3, 6), (4, 9))


def _sub(a: Vec3, b: Vec3) -> Vec3:
    return (a[0] - b[0], a[1] - b[1], a[2] - b[2])


def _norm(a: Vec3) -> float:
    return math.sqrt(a[0] ** 2 + a[1] ** 2 + a[2] ** 2)


def taut_edge(i: int, j: int, p_i: Vec3, p_j: Vec3) -> GraphEdge:
    """Edge at rest: d_ij = current length, outline straight (p_ij at the midpoint, r_ij = 0)."""
    length = _norm(_sub(p_i, p_j))
    mid = ((p_i[0] + p_j[0]) / 2, (p_i[1] + p_j[1]) / 2, (p_i[2] + p_j[2]) / 2)
    return GraphEdge(source=i, target=j, length=length, stretch=1.0, d_ij=length, p_ij=mid,
                     r_ij=(0.0, 0.0, 0.0))


def flat_jacket_graph(stamp_ns: int = 1_000_000_000, seq: int = 0,
                      source: str = "observed") -> TopoGraph:
    """The flat jacket as a TopoGraph in the table frame (12 nodes, 3 regions)."""
    pos = {i: (x, y, 0.0) for i, _, x, y in _JACKET_NODES}
    member: dict[int, list[int]] = {i: [] for i in pos}
    centre: dict[int, Vec3] = {}
    for rid, _, ids in _JACKET_REGIONS:
        for i in ids:
            member[i].append(rid)
        centre[rid] = tuple(sum(pos[i][a] for i in ids) / len(ids) for a in range(3))
    nodes = []
    for i, kind, x, y in _JACKET_NODES:
        cs = [centre[r] for r in member[i]]
        p_c = tuple(sum(c[a] for c in cs) / len(cs) for a in range(3))
        pixel = (320.0 + 400.0 * x, 240.0 - 400.0 * y)
        nodes.append(GraphNode(id=i, type=kind, p=pos[i], velocity=(0.0, 0.0, 0.0), h=0.0,
                               p_c=p_c, regions=tuple(member[i]), pixel=pixel, visible=True))
    pairs: list[tuple[int, int]] = []
    for _, kind, ids in _JACKET_REGIONS:
        ring = list(zip(ids, ids[1:], strict=False))
        if kind == "body":
            ring.append((ids[-1], ids[0]))
        pairs.extend(ring)
    pairs.extend(_JOINING_EDGES)
    edges = tuple(taut_edge(i, j, pos[i], pos[j]) for i, j in pairs)
    regions = tuple(Region(id=rid, kind=kind, layer=0, nodes=ids)
                    for rid, kind, ids in _JACKET_REGIONS)
    return TopoGraph(stamp_ns=stamp_ns, frame_id="table", seq=seq, source=source,
                     nodes=tuple(nodes), edges=edges, regions=regions)


def flat_jacket_truth(stamp_ns: int = 1_000_000_000, seq: int = 0) -> GarmentTruth:
    """The flat jacket as the simulator's ground truth, with its area and diameter."""
    g = flat_jacket_graph(stamp_ns, seq, source="truth")
    return GarmentTruth(stamp_ns=g.stamp_ns, frame_id=g.frame_id, seq=g.seq, source="truth",
                        nodes=g.nodes, edges=g.edges, regions=g.regions, area_m2=0.31,
                        flat_area_m2=0.31, max_diameter_m=1.32)


def examples() -> dict[str, object]:
    """One valid instance of every message type, keyed by its schema's short name."""
    g = flat_jacket_graph()
    stamp = g.stamp_ns
    kps = tuple(Keypoint(type=n.type, u=n.pixel[0], v=n.pixel[1], score=0.9, visible=True)
                for n in g.nodes if n.pixel is not None)
    return {
        "TopoGraph": g,
        "GarmentTruth": flat_jacket_truth(),
        "KeypointSet": KeypointSet(stamp_ns=stamp, frame_id="camera_color_optical", seq=0,
                                   image_width=640, image_height=480, keypoints=kps),
        "NodeTracks": NodeTracks(stamp_ns=stamp, frame_id="camera_color_optical", seq=0,
                                 graph_seq=g.seq,
                                 tracks=tuple(NodeTrack(node_id=n.id, pixel=n.pixel, p=n.p,
                                                        visible=True, confidence=1.0)
                                              for n in g.nodes)),
        "ExtractionStatus": ExtractionStatus(stamp_ns=stamp, frame_id="camera_color_optical",
                                             seq=0, outcome="extracted", graph_seq=g.seq,
                                             reason=""),
        "RobotAction": RobotAction(stamp_ns=stamp, frame_id="table", seq=0,
                                   p_robot=(0.66, -0.12, 0.05), gripper=1, grasped_node=8),
        "DeformationJacobian": DeformationJacobian(
            stamp_ns=stamp, frame_id="table", seq=0, graph_seq=g.seq, grasp_node=8,
            feature_nodes=(7, 8),
            jacobian=((0.5, 0.0, 0.0), (0.0, 0.5, 0.0), (0.0, 0.0, 0.5),
                      (1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0)),
            condition_number=2.0),
        "FoldStatus": FoldStatus(stamp_ns=stamp, frame_id="table", seq=0, fold_index=0,
                                 folds_planned=3, fold_kind="sleeve_right", stage="lift",
                                 grasp_node=8, feature_nodes=(8,),
                                 targets=((0.15, 0.0, 0.0),), control_mode="jacobian",
                                 done=False, success=None, max_diameter_m=1.32,
                                 area_ratio=1.0, message="lifting the right cuff"),
    }
