"""Graph tensors (pure numpy/torch, no ROS): a TopoGraph and an action as the arrays the GNNs
eat, and batches of them.

Node features (13): p (3), velocity (3), h (1), type one-hot (vertex, crease, sleeve: 3), p_c
(3: the mean of the node's regions' centres, a region's centre being the mean of its nodes'
positions, computed here from the positions so that a graph from perception, the corrected
graph and a rollout all get the same feature as training). Edge features (8), both
directions of every edge: length, stretch = length / d_ij,
p_ij - midpoint (3), r_ij (3). Regions: (node, region) membership pairs. The action enters as
the grasped-node flag (gripper embedding) and the robot position, concatenated to the grasped
node only (zeros elsewhere), as the paper does.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
import torch

from msgs_json import RobotAction, TopoGraph
from msgs_json.types import NODE_TYPES

NODE_FEATURES = 13
EDGE_FEATURES = 8


@dataclass
class GraphTensors:
    """One graph (or a batch: indices offset, ``graph_of_node`` says which)."""

    x: torch.Tensor  # [N, 13]
    node_type: torch.Tensor  # [N] long
    grasped: torch.Tensor  # [N] long 0/1
    robot: torch.Tensor  # [N, 3] robot position on the grasped node, zeros elsewhere
    edge_index: torch.Tensor  # [2, E] long (source, target), both directions
    edge_attr: torch.Tensor  # [E, 8]
    member_node: torch.Tensor  # [M] long: node of each (node, region) pair
    member_region: torch.Tensor  # [M] long: region of each pair (0..R-1)
    num_regions: int
    node_ids: list[int]
    graph_of_node: torch.Tensor  # [N] long
    # [N, 3] the gripper's position at t on the grasped node (``robot`` is where it is at
    # t+1): the model sees the step robot - robot_prev. None: no step (robot_prev = robot).
    robot_prev: torch.Tensor | None = None

    def gripper_step(self, robot: torch.Tensor | None = None) -> torch.Tensor:
        """[N, 3] (robot - robot_prev) on the grasped node, zeros elsewhere; ``robot``
        overrides ``self.robot`` (robot_prev stays: the derivative is with respect to the
        position at t+1)."""
        robot = self.robot if robot is None else robot
        prev = self.robot if self.robot_prev is None else self.robot_prev
        return robot - prev.to(robot.dtype)

    @property
    def num_nodes(self) -> int:
        return int(self.x.shape[0])

    @property
    def num_graphs(self) -> int:
        """Graphs in the batch (``graph_of_node`` numbers them from 0)."""
        return int(self.graph_of_node.max()) + 1 if self.num_nodes else 0

    def positions(self) -> torch.Tensor:
        return self.x[:, 0:3]


def region_centres(positions: np.ndarray, member_node: np.ndarray, member_region: np.ndarray,
                   num_regions: int) -> np.ndarray:
    """Each node's mean of its regions' centres (region centre = mean of its nodes), [N, D]
    for positions [N, D]; a node in no region gets its own position."""
    positions = np.asarray(positions, dtype=float)
    sums = np.zeros((num_regions, positions.shape[1]))
    np.add.at(sums, member_region, positions[member_node])
    counts = np.bincount(member_region, minlength=num_regions).clip(min=1)
    centres = sums / counts[:, None]
    out = np.zeros_like(positions)
    np.add.at(out, member_node, centres[member_region])
    per_node = np.bincount(member_node, minlength=len(positions))
    out[per_node == 0] = positions[per_node == 0]
    return out / per_node.clip(min=1)[:, None]


def to_tensors(graph: TopoGraph, action: RobotAction | None,
               previous: RobotAction | None = None) -> GraphTensors:
    """G_t and a_t (the grasp position at t+1) as tensors; ``previous``: the action at t (its
    p_robot is where the gripper is at t); None: the gripper takes no step."""
    ids = [n.id for n in graph.nodes]
    index = {nid: k for k, nid in enumerate(ids)}
    x = np.zeros((len(ids), NODE_FEATURES), dtype=np.float32)
    node_type = np.zeros(len(ids), dtype=np.int64)
    for k, n in enumerate(graph.nodes):
        t = NODE_TYPES.index(n.type)
        x[k, 0:3], x[k, 3:6], x[k, 6] = n.p, n.velocity, n.h
        x[k, 7 + t] = 1.0
        node_type[k] = t
    src, dst, attr = [], [], []
    for e in graph.edges:
        i, j = index[e.source], index[e.target]
        mid = (np.asarray(graph.nodes[i].p) + np.asarray(graph.nodes[j].p)) / 2
        feat = [e.length, e.stretch, *(np.asarray(e.p_ij) - mid), *e.r_ij]
        for a, b in ((i, j), (j, i)):
            src.append(a)
            dst.append(b)
            attr.append(feat)
    regions = {r.id: k for k, r in enumerate(graph.regions)}
    mn, mr = [], []
    for r in graph.regions:
        for nid in r.nodes:
            mn.append(index[nid])
            mr.append(regions[r.id])
    x[:, 10:13] = region_centres(x[:, 0:3], np.array(mn, dtype=np.int64),
                                 np.array(mr, dtype=np.int64), len(regions))
    grasped = np.zeros(len(ids), dtype=np.int64)
    robot = np.zeros((len(ids), 3), dtype=np.float32)
    if action is not None and action.gripper and action.grasped_node in index:
        k = index[action.grasped_node]
        grasped[k] = 1
        robot[k] = action.p_robot
    robot_prev = robot.copy()
    if previous is not None and grasped.any():
        robot_prev[grasped == 1] = previous.p_robot
    return GraphTensors(
        x=torch.from_numpy(x), node_type=torch.from_numpy(node_type),
        grasped=torch.from_numpy(grasped), robot=torch.from_numpy(robot),
        edge_index=torch.tensor([src, dst], dtype=torch.long).reshape(2, -1),
        edge_attr=torch.tensor(attr, dtype=torch.float32).reshape(-1, EDGE_FEATURES),
        member_node=torch.tensor(mn, dtype=torch.long),
        member_region=torch.tensor(mr, dtype=torch.long), num_regions=len(regions),
        node_ids=ids, graph_of_node=torch.zeros(len(ids), dtype=torch.long),
        robot_prev=torch.from_numpy(robot_prev))


def with_global_region(g: GraphTensors) -> GraphTensors:
    """``g`` with one more region per graph holding all its nodes (the whole garment), after
    its own regions: the region step then carries a message across the whole garment in every
    processor step (``ModelConfig.global_region``). The node features (region centres) are
    unchanged."""
    nodes = torch.arange(g.num_nodes, dtype=torch.long)
    return replace(g, member_node=torch.cat([g.member_node, nodes]),
                   member_region=torch.cat([g.member_region, g.num_regions + g.graph_of_node]),
                   num_regions=g.num_regions + g.num_graphs)


def batch(graphs: list[GraphTensors]) -> GraphTensors:
    """Disjoint union of graphs (node, edge and region indices offset)."""
    xs, types, gr, rob, ei, ea, mn, mr, gon, ids = [], [], [], [], [], [], [], [], [], []
    prev: list[torch.Tensor] = []
    n_off = r_off = 0
    for g_idx, g in enumerate(graphs):
        xs.append(g.x)
        types.append(g.node_type)
        gr.append(g.grasped)
        rob.append(g.robot)
        prev.append(g.robot if g.robot_prev is None else g.robot_prev)
        ei.append(g.edge_index + n_off)
        ea.append(g.edge_attr)
        mn.append(g.member_node + n_off)
        mr.append(g.member_region + r_off)
        gon.append(torch.full((g.num_nodes,), g_idx, dtype=torch.long))
        ids += g.node_ids
        n_off += g.num_nodes
        r_off += g.num_regions
    return GraphTensors(x=torch.cat(xs), node_type=torch.cat(types), grasped=torch.cat(gr),
                        robot=torch.cat(rob), edge_index=torch.cat(ei, dim=1),
                        edge_attr=torch.cat(ea), member_node=torch.cat(mn),
                        member_region=torch.cat(mr), num_regions=r_off, node_ids=ids,
                        graph_of_node=torch.cat(gon), robot_prev=torch.cat(prev))


# f_feedback's inputs (see observe.py): per node the current estimate (3), its velocity (3),
# visible now (1), frames since seen / 30 (1), type one-hot (3), the estimates' region centre
# (3), and for each of the l-1 earlier frames the estimate's offset from now (3) and visibility
# (1); per directed edge the observed length now (1), the longest observed length (1), the
# estimate difference p_j - p_i (3) and both-ends-visible (1).
OBSERVED_NODE_BASE = 14
OBSERVED_EDGE_FEATURES = 6


def observed_feature_sizes(history: int) -> tuple[int, int]:
    """(node, edge) input widths of f_feedback for history length l."""
    if history < 1:
        raise ValueError(f"history length l must be at least 1, got {history}")
    return OBSERVED_NODE_BASE + 4 * (history - 1), OBSERVED_EDGE_FEATURES


@dataclass
class ObservedTensors:
    """f_feedback's input: ``graph`` carries the observed node/edge features in x/edge_attr
    (with the topology, action and regions of GraphTensors); the rest are the estimates the
    decoders add their residuals to."""

    graph: GraphTensors
    current_estimate: torch.Tensor  # [N, 3]
    observed_max_length: torch.Tensor  # [E]
    edge_midpoint: torch.Tensor  # [E, 3]
    reverse_edge: torch.Tensor  # [E] long: index of the same edge in the other direction


def batch_observed(items: list[ObservedTensors]) -> ObservedTensors:
    offsets = np.cumsum([0] + [o.graph.edge_attr.shape[0] for o in items[:-1]])
    return ObservedTensors(
        graph=batch([o.graph for o in items]),
        current_estimate=torch.cat([o.current_estimate for o in items]),
        observed_max_length=torch.cat([o.observed_max_length for o in items]),
        edge_midpoint=torch.cat([o.edge_midpoint for o in items]),
        reverse_edge=torch.cat([o.reverse_edge + int(k) for o, k in
                                zip(items, offsets, strict=True)]))


def with_positions(g: GraphTensors, new: torch.Tensor, prev: torch.Tensor) -> GraphTensors:
    """``g`` (a batch too) with node positions ``new`` and previous positions ``prev``: the
    position-derived features recomputed (velocity, h, region centres; edge length, stretch
    against the edge's d_ij = length / stretch, p_ij kept where it was), the rest kept."""
    x = g.x.clone()
    x[:, 0:3] = new
    x[:, 3:6] = (new - prev) * 30.0
    x[:, 6] = new[:, 2].clamp(min=0.0)
    if g.member_node.numel():
        sums = torch.zeros(g.num_regions, 3, dtype=new.dtype).index_add(
            0, g.member_region, new[g.member_node])
        cnt = torch.zeros(g.num_regions, dtype=new.dtype).index_add(
            0, g.member_region, torch.ones(len(g.member_region), dtype=new.dtype))
        centre = sums / cnt.clamp(min=1).unsqueeze(1)
        acc = torch.zeros_like(new).index_add(0, g.member_node, centre[g.member_region])
        per = torch.zeros(len(new), dtype=new.dtype).index_add(
            0, g.member_node, torch.ones(len(g.member_node), dtype=new.dtype))
        x[:, 10:13] = torch.where(per.unsqueeze(1) > 0, acc / per.clamp(min=1).unsqueeze(1),
                                  new)
    src, dst = g.edge_index
    old_pos = g.x[:, 0:3]
    a = g.edge_attr
    d = a[:, 0] / a[:, 1].clamp(min=1e-6)
    p_ij = (old_pos[src] + old_pos[dst]) / 2 + a[:, 2:5]
    length = (new[dst] - new[src]).norm(dim=1)
    e = torch.cat([length.unsqueeze(1),
                   (length / torch.maximum(d, length).clamp(min=1e-6)).unsqueeze(1),
                   p_ij - (new[src] + new[dst]) / 2, a[:, 5:]], dim=1)
    return GraphTensors(x=x, node_type=g.node_type, grasped=g.grasped, robot=g.robot,
                        edge_index=g.edge_index, edge_attr=e, member_node=g.member_node,
                        member_region=g.member_region, num_regions=g.num_regions,
                        node_ids=g.node_ids, graph_of_node=g.graph_of_node,
                        robot_prev=g.robot_prev)
