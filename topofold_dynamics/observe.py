"""What f_feedback sees, one featurisation for training and for the running node (pure numpy).

``ObservationHistory`` holds, for one graph topology (the nodes, edges and regions of the last
extraction), each node's position estimate and visibility over the last l frames: a visible
node's estimate is where perception puts it now (its tracked pixel on the table plane); an
occluded node keeps its last estimate and its frames-since-seen count grows. Edge lengths are
measured only between two visible ends; the longest so far stands in for the unobservable d_ij.
``tensors(action)`` gives the ObservedTensors of graphs.py.

``simulate_estimates`` makes the same inputs from a ground-truth episode segment, as a camera
would give them: visible nodes only, their pixels with Gaussian tracking noise, back-projected
onto the table plane (so a lifted node's estimate is off by its parallax and its height is 0:
f_feedback must recover h); nodes occluded at the segment's start (the extraction placed them
by the occlusion rules) start at their true position on the table plane with 5 mm of noise.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass
from functools import cached_property

import numpy as np
import torch

from msgs_json import GraphEdge, GraphNode, Region, RobotAction, TopoGraph
from msgs_json.types import NODE_TYPES
from topofold_dynamics.graphs import GraphTensors, ObservedTensors, region_centres

CONTROL_HZ = 30.0
AGE_SCALE_FRAMES = 30.0  # frames since seen enter as age / 30, clipped at 1


@dataclass(frozen=True, eq=False)
class Topology:
    """The fixed structure of one extraction: node ids and types, edges, regions."""

    node_ids: tuple[int, ...]
    node_types: np.ndarray  # [N] int
    edges: np.ndarray  # [E_undirected, 2] rows into node_ids
    member_node: np.ndarray
    member_region: np.ndarray
    region_ids: tuple[int, ...]
    region_kinds: tuple[str, ...]
    region_layers: tuple[int, ...]

    @staticmethod
    def of(graph: TopoGraph) -> Topology:
        ids = tuple(n.id for n in graph.nodes)
        index = {nid: k for k, nid in enumerate(ids)}
        mn, mr = [], []
        for k, r in enumerate(graph.regions):
            for nid in r.nodes:
                mn.append(index[nid])
                mr.append(k)
        return Topology(
            node_ids=ids,
            node_types=np.array([NODE_TYPES.index(n.type) for n in graph.nodes], dtype=np.int64),
            edges=np.array([[index[e.source], index[e.target]] for e in graph.edges],
                           dtype=np.int64).reshape(-1, 2),
            member_node=np.array(mn, dtype=np.int64), member_region=np.array(mr, dtype=np.int64),
            region_ids=tuple(r.id for r in graph.regions),
            region_kinds=tuple(r.kind for r in graph.regions),
            region_layers=tuple(r.layer for r in graph.regions))

    @property
    def num_nodes(self) -> int:
        return len(self.node_ids)

    @cached_property
    def index(self) -> dict[int, int]:
        """Node id → row."""
        return {nid: k for k, nid in enumerate(self.node_ids)}

    @cached_property
    def type_names(self) -> tuple[str, ...]:
        return tuple(NODE_TYPES[int(t)] for t in self.node_types)

    @cached_property
    def node_regions(self) -> tuple[tuple[int, ...], ...]:
        """Each node's region ids, in region order."""
        membership: list[list[int]] = [[] for _ in self.node_ids]
        for node, region in zip(self.member_node, self.member_region, strict=True):
            membership[int(node)].append(self.region_ids[int(region)])
        return tuple(tuple(m) for m in membership)

    @cached_property
    def regions(self) -> tuple[Region, ...]:
        """The regions as messages (their node ids in membership order)."""
        members: dict[int, list[int]] = {rid: [] for rid in self.region_ids}
        for node, region in zip(self.member_node, self.member_region, strict=True):
            members[self.region_ids[int(region)]].append(self.node_ids[int(node)])
        return tuple(Region(id=rid, kind=kind, layer=layer, nodes=tuple(members[rid]))
                     for rid, kind, layer in zip(self.region_ids, self.region_kinds,
                                                 self.region_layers, strict=True))

    def key(self) -> tuple:
        """Equal for equal topologies (node ids and types, edges, region membership)."""
        return (self.node_ids, self.node_types.tobytes(), self.edges.tobytes(),
                self.member_node.tobytes(), self.member_region.tobytes(), self.region_ids)

    def region_centres(self, positions: np.ndarray) -> np.ndarray:
        """Each node's mean of its regions' centres (the p_c feature), [N, 3]: graphs.py's
        ``region_centres`` as one product with a matrix kept per topology (tested equal)."""
        return self._centre_matrix @ np.asarray(positions, dtype=float)

    @cached_property
    def _centre_matrix(self) -> np.ndarray:
        return region_centres(np.eye(self.num_nodes), self.member_node, self.member_region,
                              len(self.region_ids))

    @cached_property
    def directed(self) -> tuple[np.ndarray, np.ndarray]:
        """(src, dst) [2E]: each edge as (i, j) then (j, i), so edge k's reverse is k ^ 1."""
        i, j = self.edges.T
        return np.stack([i, j], axis=1).reshape(-1), np.stack([j, i], axis=1).reshape(-1)

    @cached_property
    def constant_tensors(self) -> dict[str, torch.Tensor]:
        """The GraphTensors fields fixed by the topology (built once, shared by every frame's
        tensors: the models only read them)."""
        src, dst = self.directed
        n = self.num_nodes
        return {"node_type": torch.as_tensor(self.node_types),
                "edge_index": torch.as_tensor(np.stack([src, dst])),
                "member_node": torch.as_tensor(self.member_node),
                "member_region": torch.as_tensor(self.member_region),
                "graph_of_node": torch.zeros(n, dtype=torch.long),
                "reverse_edge": torch.arange(len(src)) ^ 1}

    def graph_tensors(self, x: np.ndarray, edge_attr: np.ndarray, action: RobotAction | None
                      ) -> GraphTensors:
        """GraphTensors over this topology: node features ``x`` [N, F], features per directed
        edge ``edge_attr`` [2E, Fe] (``directed`` order) and the grasp of ``action`` (the
        robot position on the grasped node while the gripper holds one of this graph's)."""
        n = self.num_nodes
        grasped = np.zeros(n, dtype=np.int64)
        robot = np.zeros((n, 3))
        if action is not None and action.gripper and action.grasped_node in self.node_ids:
            k = self.node_ids.index(action.grasped_node)
            grasped[k] = 1
            robot[k] = action.p_robot
        f32 = torch.float32
        const = self.constant_tensors
        return GraphTensors(
            x=torch.as_tensor(x, dtype=f32), node_type=const["node_type"],
            grasped=torch.as_tensor(grasped), robot=torch.as_tensor(robot, dtype=f32),
            edge_index=const["edge_index"], edge_attr=torch.as_tensor(edge_attr, dtype=f32),
            member_node=const["member_node"], member_region=const["member_region"],
            num_regions=len(self.region_ids), node_ids=list(self.node_ids),
            graph_of_node=const["graph_of_node"])


class ObservationHistory:
    """The last ``history`` frames of estimates of one topology; see the module docstring."""

    def __init__(self, topology: Topology, history: int) -> None:
        if history < 1:
            raise ValueError(f"history length l must be at least 1, got {history}")
        self.topology = topology
        self.history = history
        self.frames: deque[tuple[np.ndarray, np.ndarray]] = deque(maxlen=history)
        self.age = np.zeros(topology.num_nodes)
        self.max_length = np.zeros(len(topology.edges))

    def push(self, estimates: np.ndarray, visible: np.ndarray) -> None:
        """One frame: ``estimates`` [N, 3] (rows of occluded nodes may be NaN or anything: the
        last estimate is kept), ``visible`` [N] bool. The first frame must give every node."""
        est = np.array(estimates, dtype=float)
        vis = np.asarray(visible, dtype=bool)
        if self.frames:
            est[~vis] = self.frames[-1][0][~vis]
        elif not np.isfinite(est).all():
            raise ValueError("the first frame of an ObservationHistory needs every node's "
                             "estimate (the extraction's positions)")
        self.age = np.where(vis, 0.0, self.age + 1.0)
        i, j = self.topology.edges.T
        lengths = np.linalg.norm(est[j] - est[i], axis=1)
        if not self.frames:
            self.max_length = lengths.copy()
        else:
            both = vis[i] & vis[j]
            self.max_length = np.where(both, np.maximum(self.max_length, lengths),
                                       self.max_length)
        self.frames.append((est, vis))

    @property
    def current(self) -> np.ndarray:
        return self.frames[-1][0]

    def tensors(self, action: RobotAction | None) -> ObservedTensors:
        if not self.frames:
            raise ValueError("no frame pushed yet")
        topo = self.topology
        frames = list(self.frames)
        frames = [frames[0]] * (self.history - len(frames)) + frames  # pad with the oldest
        est, vis = frames[-1]
        prev = frames[-2][0] if len(frames) > 1 else est
        n = topo.num_nodes
        types = np.zeros((n, 3))
        types[np.arange(n), topo.node_types] = 1.0
        cols = [est, (est - prev) * CONTROL_HZ, vis[:, None].astype(float),
                np.minimum(self.age / AGE_SCALE_FRAMES, 1.0)[:, None], types,
                topo.region_centres(est)]
        for e_k, v_k in reversed(frames[:-1]):
            cols += [e_k - est, v_k[:, None].astype(float)]
        x = np.concatenate(cols, axis=1)
        src, dst = topo.directed  # (i, j), (j, i) pairs: reverse = k ^ 1
        lengths = np.linalg.norm(est[dst] - est[src], axis=1)
        max_len = np.repeat(self.max_length, 2)
        both = (vis[src] & vis[dst]).astype(float)
        edge_attr = np.concatenate([lengths[:, None], max_len[:, None], est[dst] - est[src],
                                    both[:, None]], axis=1)
        g = topo.graph_tensors(x, edge_attr, action)
        f32 = torch.float32
        const = topo.constant_tensors
        return ObservedTensors(
            graph=g, current_estimate=torch.as_tensor(est, dtype=f32),
            observed_max_length=torch.as_tensor(max_len, dtype=f32),
            edge_midpoint=torch.as_tensor((est[src] + est[dst]) / 2, dtype=f32),
            reverse_edge=const["reverse_edge"])


def simulate_estimates(graphs: list[TopoGraph], pixel_to_table, rng: np.random.Generator,
                       noise_px: float = 0.7, initial_noise_m: float = 0.005
                       ) -> list[tuple[np.ndarray, np.ndarray]]:
    """Per tick of a constant-topology truth segment: (estimates [N, 3], visible [N]) as the
    camera would give them (see the module docstring). ``pixel_to_table(uv [N, 2]) -> [N, 3]``
    is the camera's back-projection onto the table plane."""
    out = []
    for t, g in enumerate(graphs):
        vis = np.array([n.visible and n.pixel is not None for n in g.nodes])
        est = np.full((len(g.nodes), 3), np.nan)
        if vis.any():
            uv = np.array([n.pixel for n, v in zip(g.nodes, vis, strict=True) if v])
            est[vis] = pixel_to_table(uv + rng.normal(0.0, noise_px, uv.shape))
        if t == 0:
            truth = np.array([n.p for n in g.nodes])
            hidden = ~vis
            est[hidden] = truth[hidden] * [1.0, 1.0, 0.0]
            est[hidden, :2] += rng.normal(0.0, initial_noise_m, (int(hidden.sum()), 2))
        out.append((est, vis))
    return out


def graph_from_estimates(topology: Topology, positions: np.ndarray, previous: np.ndarray,
                         d_ij: np.ndarray, p_ij: np.ndarray, source: str, stamp_ns: int,
                         seq: int, visible: np.ndarray | None = None) -> TopoGraph:
    """A TopoGraph over ``topology`` with node positions [N, 3] (velocity from ``previous``),
    per undirected edge d_ij [E] and p_ij [E, 3] (r_ij from p_ij's offset off the edge)."""
    pos = np.asarray(positions, dtype=float)
    vel = (pos - np.asarray(previous, dtype=float)) * CONTROL_HZ
    centres = topology.region_centres(pos)
    membership = topology.node_regions
    vis = [True] * topology.num_nodes if visible is None else [bool(v) for v in visible]
    p_l, v_l, c_l, h_l = pos.tolist(), vel.tolist(), centres.tolist(), \
        np.maximum(pos[:, 2], 0.0).tolist()
    types = topology.type_names
    nodes = tuple(GraphNode(
        id=nid, type=types[k], p=tuple(p_l[k]),
        velocity=tuple(v_l[k]), h=h_l[k], p_c=tuple(c_l[k]), regions=membership[k],
        pixel=None, visible=vis[k]) for k, nid in enumerate(topology.node_ids))
    i, j = topology.edges.T
    a, b = pos[i], pos[j]
    ab = b - a
    length = np.linalg.norm(ab, axis=1)
    d = np.maximum(np.maximum(np.asarray(d_ij, dtype=float), length), 1e-6)
    p_ij = np.asarray(p_ij, dtype=float)
    t = np.clip(np.einsum("ek,ek->e", p_ij - a, ab) / np.maximum((ab * ab).sum(1), 1e-12),
                0.0, 1.0)
    off = p_ij - (a + t[:, None] * ab)
    norm = np.linalg.norm(off, axis=1, keepdims=True)
    r = np.where(norm > 1e-6, off / np.maximum(norm, 1e-12), 0.0)
    ids = topology.node_ids
    edges = [GraphEdge(source=ids[ii], target=ids[jj], length=ln, stretch=ln / dd,
                       d_ij=dd, p_ij=tuple(pp), r_ij=tuple(rr))
             for ii, jj, ln, dd, pp, rr in zip(i.tolist(), j.tolist(), length.tolist(), d.tolist(),
                                               p_ij.tolist(), r.tolist(), strict=True)]
    regions = topology.regions
    return TopoGraph(stamp_ns=stamp_ns, frame_id="table", seq=seq, source=source,
                     nodes=nodes, edges=tuple(edges), regions=regions)


def _vec(a: np.ndarray) -> tuple[float, float, float]:
    return (float(a[0]), float(a[1]), float(a[2]))
