"""Ground truth from the mesh: the topological graph (DESIGN.md section 1), its updates after
each fold, and the garment's area and maximum diameter on the table.

Every graph node is anchored to one mesh vertex of the back layer (present everywhere, whichever
side faces up), so its position is read off the simulated cloth. Regions are polygons in the
canonical flat (u, v) coordinates: a body region is a flat piece of the body cut by creases, a
sleeve region one run of adjacent sleeve-axis nodes. After a fold the vertices whose fabric was
turned over (their normal flipped) are compared with those that were not, as the paper compared
the garment's projections before and after: the boundary between the two is the new crease; it
splits the regions it crosses and its endpoints on their outlines become crease nodes.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from matplotlib.path import Path as PolygonPath
from scipy.spatial import ConvexHull, QhullError

from msgs_json import GarmentTruth, GraphEdge, GraphNode, Region
from topofold_sim.garment import (
    BACK,
    FRONT_LEFT,
    FRONT_RIGHT,
    SLEEVE_AXIS_NODES,
    SLEEVE_LEFT,
    SLEEVE_RIGHT,
    JacketMesh,
)
from topofold_sim.raster import rasterize

BODY_PARTS = (BACK, FRONT_LEFT, FRONT_RIGHT)
# A node already on the crease line (within this many mesh spacings) is reused as its endpoint.
REUSE_NODE_SPACINGS = 1.2
# A region is split only if both sides hold at least this fraction of its vertices.
MIN_SPLIT_FRACTION = 0.08
# Fabric more than this above a region's centre counts as a layer folded over it.
LAYER_CLEARANCE_M = 0.008


@dataclass
class _Node:
    id: int
    type: str
    vertex: int  # anchor: a back-layer mesh vertex
    uv: np.ndarray


@dataclass
class _Region:
    id: int
    kind: str  # "body" | "sleeve"
    nodes: list[int]  # contour order (sleeve: along the axis, root first)
    polygon_uv: np.ndarray  # [K, 2] closed implicitly; for sleeves, the sleeve's outline
    members: np.ndarray  # mesh vertex indices (both layers)


@dataclass(frozen=True)
class FoldEvent:
    """What a fold changed: the folded vertices, the crease (uv endpoints) and new nodes."""

    folded_vertices: int
    crease_uv: tuple[tuple[float, float], tuple[float, float]] | None
    new_nodes: tuple[int, ...]
    split_regions: tuple[int, ...]


def vertex_normals(positions: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """[N, 3] area-weighted unit vertex normals of the mesh at ``positions``."""
    a, b, c = (positions[triangles[:, k]] for k in range(3))
    face = np.cross(b - a, c - a)
    normals = np.zeros_like(positions)
    for k in range(3):
        np.add.at(normals, triangles[:, k], face)
    return normals / (np.linalg.norm(normals, axis=1, keepdims=True) + 1e-12)


def _segment_distance(points: np.ndarray, a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray,
                                                                                 np.ndarray]:
    """Distances of points [N, D] to segment ab and the closest points [N, D]."""
    d = b - a
    t = np.clip(((points - a) @ d) / max(float(d @ d), 1e-18), 0.0, 1.0)
    closest = a + t[:, None] * d
    return np.linalg.norm(points - closest, axis=1), closest


def outline_vertices(mesh: JacketMesh) -> np.ndarray:
    """[N] True for vertices on the garment's outline (boundary of the back piece)."""
    tri = mesh.triangles[mesh.triangle_layer == 0]
    edges = np.sort(np.concatenate([tri[:, [0, 1]], tri[:, [1, 2]], tri[:, [2, 0]]]), axis=1)
    unique, counts = np.unique(edges, axis=0, return_counts=True)
    mask = np.zeros(mesh.num_vertices, dtype=bool)
    mask[unique[counts == 1].ravel()] = True
    return mask


def garment_metrics(mesh: JacketMesh, positions: np.ndarray, resolution_m: float = 0.004
                    ) -> tuple[float, float]:
    """(area m^2, max diameter m) of the garment's projection on the table plane."""
    xy = positions[:, :2]
    lo = xy.min(axis=0) - 2 * resolution_m
    size = np.ceil((xy.max(axis=0) - lo) / resolution_m).astype(int) + 2
    tri = mesh.triangles[mesh.triangle_layer == 0]
    px = (xy[tri] - lo) / resolution_m
    r = rasterize(px, np.zeros(tri.shape), int(size[0]), int(size[1]))
    area = float((r.count > 0).sum()) * resolution_m**2
    try:
        hull = xy[ConvexHull(xy).vertices]
    except QhullError:
        hull = xy
    diffs = hull[:, None, :] - hull[None, :, :]
    diameter = float(np.sqrt((diffs**2).sum(-1)).max())
    return area, diameter


class TruthGraph:
    """The ground-truth graph of one jacket mesh, kept up to date across folds."""

    def __init__(self, mesh: JacketMesh) -> None:
        self.mesh = mesh
        self._back = np.nonzero(mesh.layer == 0)[0]
        self._nodes: dict[int, _Node] = {}
        self._regions: dict[int, _Region] = {}
        self._max_length: dict[tuple[int, int], float] = {}
        self._outline = outline_vertices(mesh)
        self._build_initial()
        self.flat_area_m2 = mesh.flat_area_m2()

    # --- construction ---------------------------------------------------------------------

    def _add_node(self, kind: str, vertex: int) -> int:
        nid = len(self._nodes)
        self._nodes[nid] = _Node(nid, kind, int(vertex), self.mesh.uv[vertex].copy())
        return nid

    def _build_initial(self) -> None:
        kp = self.mesh.keypoints
        node_of: dict[str, int] = {}
        body_order = ("hem_right", "armpit_right", "sleeve_right_0", "shoulder_right",
                      "neck_right", "neck_left", "shoulder_left", "sleeve_left_0",
                      "armpit_left", "hem_left")
        for name in body_order:
            node_of[name] = self._add_node("sleeve" if name.startswith("sleeve") else "vertex",
                                           kp[name])
        for side in ("right", "left"):
            for k in range(1, SLEEVE_AXIS_NODES):
                node_of[f"sleeve_{side}_{k}"] = self._add_node("sleeve", kp[f"sleeve_{side}_{k}"])
        body_members = np.nonzero(np.isin(self.mesh.part, BODY_PARTS))[0]
        body_poly = np.array([self.mesh.uv[kp[n]] for n in body_order])
        self._regions[0] = _Region(0, "body", [node_of[n] for n in body_order], body_poly,
                                   body_members)
        for rid, (side, part) in enumerate((("right", SLEEVE_RIGHT), ("left", SLEEVE_LEFT)),
                                           start=1):
            members = np.nonzero(self.mesh.part == part)[0]
            nodes = [node_of[f"sleeve_{side}_{k}"] for k in range(SLEEVE_AXIS_NODES)]
            self._regions[rid] = _Region(rid, "sleeve", nodes, self.mesh.uv[members], members)

    # --- topology ---------------------------------------------------------------------------

    def _edge_pairs(self) -> list[tuple[int, int]]:
        pairs: list[tuple[int, int]] = []
        seen: set[frozenset[int]] = set()
        for r in self._regions.values():
            ring = list(zip(r.nodes, r.nodes[1:], strict=False))
            if r.kind == "body":
                ring.append((r.nodes[-1], r.nodes[0]))
            for i, j in ring:
                key = frozenset((i, j))
                if i != j and key not in seen:
                    seen.add(key)
                    pairs.append((i, j))
        return pairs

    def _region_of_edge(self, i: int, j: int) -> _Region:
        for r in self._regions.values():
            if i in r.nodes and j in r.nodes:
                return r
        raise KeyError((i, j))

    # --- per-frame graph --------------------------------------------------------------------

    def graph(self, positions: np.ndarray, velocities: np.ndarray, stamp_ns: int, seq: int,
              pixels: dict[int, tuple[float, float]] | None = None,
              visible: dict[int, bool] | None = None) -> GarmentTruth:
        """The ground-truth GarmentTruth for cloth vertex ``positions`` [N, 3] (m) and
        ``velocities`` [N, 3] (m/s); pixels and visibility per node id when known."""
        centres = {rid: positions[r.members].mean(axis=0) for rid, r in self._regions.items()}
        membership: dict[int, list[int]] = {nid: [] for nid in self._nodes}
        for rid, r in self._regions.items():
            for nid in r.nodes:
                membership[nid].append(rid)
        nodes = []
        for nid, n in self._nodes.items():
            p = positions[n.vertex]
            cs = np.mean([centres[r] for r in membership[nid]], axis=0)
            pixel = None if pixels is None else pixels.get(nid)
            nodes.append(GraphNode(
                id=nid, type=n.type, p=_vec(p), velocity=_vec(velocities[n.vertex]),
                h=float(p[2]), p_c=_vec(cs), regions=tuple(membership[nid]),
                pixel=None if pixel is None else (float(pixel[0]), float(pixel[1])),
                visible=True if visible is None else bool(visible.get(nid, False))))
        edges = [self._edge(i, j, positions) for i, j in self._edge_pairs()]
        layers = self.region_layers(positions)
        regions = tuple(Region(id=rid, kind=r.kind, layer=layers[rid], nodes=tuple(r.nodes))
                        for rid, r in self._regions.items())
        area, diameter = garment_metrics(self.mesh, positions)
        return GarmentTruth(stamp_ns=stamp_ns, frame_id="table", seq=seq, source="truth",
                            nodes=tuple(nodes), edges=tuple(edges), regions=regions,
                            area_m2=area, flat_area_m2=self.flat_area_m2,
                            max_diameter_m=diameter)

    def _edge(self, i: int, j: int, positions: np.ndarray) -> GraphEdge:
        ni, nj = self._nodes[i], self._nodes[j]
        pi, pj = positions[ni.vertex], positions[nj.vertex]
        length = float(np.linalg.norm(pi - pj))
        key = (min(i, j), max(i, j))
        rest = float(np.linalg.norm(ni.uv - nj.uv))
        # d_ij: the largest distance the two nodes have had (the paper's definition), never
        # below the flat rest length.
        d_ij = max(self._max_length.get(key, rest), rest, length)
        self._max_length[key] = d_ij
        outline = self._edge_outline(i, j)
        if len(outline):
            dist, closest = _segment_distance(positions[outline], pi, pj)
            k = int(np.argmax(dist))
            p_ij = positions[outline[k]]
            offset = p_ij - closest[k]
            norm = float(np.linalg.norm(offset))
            # An outline that lies on the edge (within a quarter spacing: the layers' own
            # thickness) has no direction.
            r_ij = offset / norm if norm > 0.25 * self.mesh.spacing_m else np.zeros(3)
        else:
            p_ij, r_ij = (pi + pj) / 2, np.zeros(3)
        return GraphEdge(source=i, target=j, length=length,
                         stretch=length / d_ij if d_ij > 0 else 1.0, d_ij=d_ij,
                         p_ij=_vec(p_ij), r_ij=_vec(r_ij))

    def _edge_outline(self, i: int, j: int) -> np.ndarray:
        """Mesh vertices of the fabric outline that edge (i, j) stands for."""
        region = self._region_of_edge(i, j)
        a, b = self._nodes[i].uv, self._nodes[j].uv
        uv = self.mesh.uv[region.members]
        spacing = self.mesh.spacing_m
        if region.kind == "sleeve":
            # The sleeve's sides between the two axis nodes.
            d = b - a
            t = ((uv - a) @ d) / max(float(d @ d), 1e-18)
            side = self.mesh.stitched[region.members]
            return region.members[(t >= 0) & (t <= 1) & side]
        dist, _ = _segment_distance(uv, a, b)
        # Outline candidates: the garment's own outline, or fabric right on the edge (an
        # armhole or a crease cutting the body).
        candidate = self._outline[region.members] | (dist <= 0.6 * spacing)
        others = [(self._nodes[x].uv, self._nodes[y].uv)
                  for x, y in zip(region.nodes, region.nodes[1:] + region.nodes[:1],
                                  strict=True) if {x, y} != {i, j}]
        nearest_other = np.min([_segment_distance(uv, p, q)[0] for p, q in others], axis=0) \
            if others else np.full(len(uv), np.inf)
        return region.members[candidate & (dist <= nearest_other)
                              & (self.mesh.layer[region.members] == 0)]

    def region_layers(self, positions: np.ndarray) -> dict[int, int]:
        """Fabric layers folded over each region's centre (0, 1, 2 = two or more)."""
        back_tris = self.mesh.triangles[self.mesh.triangle_layer == 0]
        tri = positions[back_tris]  # [T, 3, 3]
        out: dict[int, int] = {}
        for rid, r in self._regions.items():
            back_members = r.members[self.mesh.layer[r.members] == 0]
            centre = positions[back_members].mean(axis=0)
            v = back_members[np.argmin(np.linalg.norm(positions[back_members] - centre, axis=1))]
            q = positions[v]
            a, b, c = tri[:, 0, :2], tri[:, 1, :2], tri[:, 2, :2]
            det = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0]
                                                                                    - a[:, 0])
            det = np.where(np.abs(det) < 1e-14, 1e-14, det)
            l1 = ((b[:, 1] - c[:, 1]) * (q[0] - c[:, 0]) + (c[:, 0] - b[:, 0]) * (q[1] - c[:, 1])
                  ) / det
            l2 = ((c[:, 1] - a[:, 1]) * (q[0] - c[:, 0]) + (a[:, 0] - c[:, 0]) * (q[1] - c[:, 1])
                  ) / det
            l3 = 1 - l1 - l2
            inside = (l1 >= 0) & (l2 >= 0) & (l3 >= 0)
            z = l1 * tri[:, 0, 2] + l2 * tri[:, 1, 2] + l3 * tri[:, 2, 2]
            above = inside & (z > q[2] + LAYER_CLEARANCE_M)
            out[rid] = int(min(2, above.sum()))
        return out

    # --- folds ------------------------------------------------------------------------------

    def apply_fold(self, before: np.ndarray, after: np.ndarray) -> FoldEvent:
        """Update creases and regions from cloth positions before and after a fold."""
        # Back-layer triangles only: they are consistently oriented, whereas a stitched vertex
        # is shared by both layers and its all-triangle normal cancels out.
        back_tris = self.mesh.triangles[self.mesh.triangle_layer == 0]
        n_before = vertex_normals(before, back_tris)
        n_after = vertex_normals(after, back_tris)
        folded = (n_before[:, 2] * n_after[:, 2]) < 0
        folded_back = folded & (self.mesh.layer == 0)
        crease = self._crease_line(folded_back)
        if crease is None:
            return FoldEvent(int(folded_back.sum()), None, (), ())
        point, direction = crease
        new_nodes: list[int] = []
        split: list[int] = []
        endpoints: list[np.ndarray] = []
        for rid in list(self._regions):
            region = self._regions[rid]
            frac = folded_back[region.members].sum() / max(
                1, (self.mesh.layer[region.members] == 0).sum())
            if not (MIN_SPLIT_FRACTION <= frac <= 1 - MIN_SPLIT_FRACTION):
                continue
            n_nodes, n_new, n_ends = len(self._nodes), len(new_nodes), len(endpoints)
            made = (self._split_body(region, point, direction, new_nodes, endpoints)
                    if region.kind == "body"
                    else self._split_sleeve(region, folded_back, new_nodes, endpoints))
            if made:
                split.append(rid)
            else:  # roll back crease nodes made for a split that did not happen
                for nid in range(n_nodes, len(self._nodes)):
                    del self._nodes[nid]
                del new_nodes[n_new:], endpoints[n_ends:]
        ends = None
        if len(endpoints) >= 2:
            ends = (tuple(float(x) for x in endpoints[0]), tuple(float(x) for x in endpoints[1]))
        return FoldEvent(int(folded_back.sum()), ends, tuple(new_nodes), tuple(split))

    def _crease_line(self, folded_back: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
        """A line (point, unit direction) in uv through the folded/unfolded boundary."""
        tri = self.mesh.triangles
        edges = np.concatenate([tri[:, [0, 1]], tri[:, [1, 2]], tri[:, [2, 0]]])
        back = (self.mesh.layer[edges] == 0).all(axis=1)
        edges = edges[back]
        cross = folded_back[edges[:, 0]] != folded_back[edges[:, 1]]
        if cross.sum() < 3:
            return None
        mids = self.mesh.uv[edges[cross]].mean(axis=1)
        centre = mids.mean(axis=0)
        _, _, vt = np.linalg.svd(mids - centre)
        return centre, vt[0]

    def _split_body(self, region: _Region, point: np.ndarray, direction: np.ndarray,
                    new_nodes: list[int], endpoints: list[np.ndarray]) -> bool:
        poly = region.polygon_uv
        normal = np.array([-direction[1], direction[0]])
        side = (poly - point) @ normal
        cuts: list[tuple[int, np.ndarray]] = []  # (index of the edge start, point)
        k = len(poly)
        for e in range(k):
            s0, s1 = side[e], side[(e + 1) % k]
            if (s0 > 0) != (s1 > 0):
                t = s0 / (s0 - s1)
                cuts.append((e, poly[e] + t * (poly[(e + 1) % k] - poly[e])))
        if len(cuts) != 2:
            return False
        spacing = self.mesh.spacing_m
        crease_ids: list[int] = []
        for _edge_start, q in cuts:
            near = [nid for nid in region.nodes
                    if np.linalg.norm(self._nodes[nid].uv - q) < REUSE_NODE_SPACINGS * spacing]
            if near:
                nid = min(near, key=lambda n: np.linalg.norm(self._nodes[n].uv - q))
            else:
                v = self._back[np.argmin(np.linalg.norm(self.mesh.uv[self._back] - q, axis=1))]
                nid = self._add_node("crease", v)
                self._nodes[nid].uv = q.copy()
                new_nodes.append(nid)
            crease_ids.append(nid)
            endpoints.append(q)
        # Walk the contour, inserting the crease nodes after their edge's start.
        (e0, q0), (e1, q1) = cuts
        ring_nodes = list(region.nodes)
        ring_uv = [p for p in poly]
        part_a_nodes = ring_nodes[e0 + 1:e1 + 1]
        part_a_uv = ring_uv[e0 + 1:e1 + 1]
        part_b_nodes = ring_nodes[e1 + 1:] + ring_nodes[:e0 + 1]
        part_b_uv = ring_uv[e1 + 1:] + ring_uv[:e0 + 1]
        c0, c1 = crease_ids
        nodes_a = _dedupe([c0, *part_a_nodes, c1])
        nodes_b = _dedupe([c1, *part_b_nodes, c0])
        poly_a = np.array([q0, *part_a_uv, q1])
        poly_b = np.array([q1, *part_b_uv, q0])
        if len(nodes_a) < 3 or len(nodes_b) < 3:
            return False
        members = region.members
        uv = self.mesh.uv[members]
        in_a = PolygonPath(poly_a).contains_points(uv, radius=1e-9) | \
            PolygonPath(poly_a).contains_points(uv, radius=-1e-9)
        if in_a.all() or not in_a.any():
            return False  # the crease misses the fabric of this region
        new_id = max(self._regions) + 1
        self._regions[region.id] = _Region(region.id, "body", nodes_a, poly_a, members[in_a])
        self._regions[new_id] = _Region(new_id, "body", nodes_b, poly_b, members[~in_a])
        return True

    def _split_sleeve(self, region: _Region, folded_back: np.ndarray, new_nodes: list[int],
                      endpoints: list[np.ndarray]) -> bool:
        root, cuff = self._nodes[region.nodes[0]].uv, self._nodes[region.nodes[-1]].uv
        d = cuff - root
        members = region.members
        t = ((self.mesh.uv[members] - root) @ d) / float(d @ d)
        back = self.mesh.layer[members] == 0
        f = folded_back[members] & back
        u = ~folded_back[members] & back
        if f.sum() == 0 or u.sum() == 0:
            return False
        # The hinge: between the unfolded part (near the root) and the folded part (cuff).
        hinge_t = float(np.clip((np.percentile(t[u], 95) + np.percentile(t[f], 5)) / 2, 0, 1))
        hinge = root + hinge_t * d
        node_t = [float(((self._nodes[n].uv - root) @ d) / float(d @ d)) for n in region.nodes]
        spacing = self.mesh.spacing_m
        length = float(np.linalg.norm(d))
        near = [n for n, nt in zip(region.nodes, node_t, strict=True)
                if abs(nt - hinge_t) * length < REUSE_NODE_SPACINGS * spacing]
        if (t <= hinge_t).all() or (t > hinge_t).all():
            return False
        if near and near[0] in (region.nodes[0], region.nodes[-1]):
            return False  # folded at its root or cuff: no new crease inside the sleeve
        if near:
            nid = near[0]
        else:
            cand = members[back]
            v = cand[np.argmin(np.linalg.norm(self.mesh.uv[cand] - hinge, axis=1))]
            nid = self._add_node("crease", v)
            new_nodes.append(nid)
        self._nodes[nid].type = "crease"
        endpoints.append(hinge)
        first = [n for n, nt in zip(region.nodes, node_t, strict=True) if nt < hinge_t]
        second = [n for n, nt in zip(region.nodes, node_t, strict=True) if nt > hinge_t]
        first = _dedupe([*[n for n in first if n != nid], nid])
        second = _dedupe([nid, *[n for n in second if n != nid]])
        new_id = max(self._regions) + 1
        self._regions[region.id] = _Region(region.id, "sleeve", first,
                                           self.mesh.uv[members[t <= hinge_t]],
                                           members[t <= hinge_t])
        self._regions[new_id] = _Region(new_id, "sleeve", second,
                                        self.mesh.uv[members[t > hinge_t]],
                                        members[t > hinge_t])
        return True

    # --- accessors --------------------------------------------------------------------------

    def node_vertices(self) -> dict[int, int]:
        """Anchor mesh vertex of every node id."""
        return {nid: n.vertex for nid, n in self._nodes.items()}

    def node_uv(self) -> dict[int, np.ndarray]:
        return {nid: n.uv.copy() for nid, n in self._nodes.items()}

    def node_types(self) -> dict[int, str]:
        return {nid: n.type for nid, n in self._nodes.items()}

    def region_members(self) -> dict[int, np.ndarray]:
        return {rid: r.members.copy() for rid, r in self._regions.items()}


def _dedupe(ids: list[int]) -> list[int]:
    out: list[int] = []
    for i in ids:
        if i not in out:
            out.append(i)
    return out


def _vec(a: np.ndarray) -> tuple[float, float, float]:
    return (float(a[0]), float(a[1]), float(a[2]))


def edge_rest_lengths_ok(graph: GarmentTruth) -> bool:
    """Every edge's d_ij is at least its current length (tolerating float rounding)."""
    return all(e.d_ij + 1e-9 >= e.length for e in graph.edges)


def max_angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    cos = float(a @ b / (np.linalg.norm(a) * np.linalg.norm(b) + 1e-12))
    return math.degrees(math.acos(max(-1.0, min(1.0, cos))))
