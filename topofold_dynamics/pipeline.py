"""The per-frame dynamics core the node runs (pure, no ROS): correct, predict, Jacobian.

Inputs, in any order: an observed graph (a new extraction: its nodes, edges and regions become
the topology, its positions the first estimates), node tracks (one frame: the visible nodes'
table-plane positions; the others keep their estimate), actions (the last one is a_t) and,
optionally, the controller's fold status (which feature nodes the Jacobian is for; all nodes
otherwise). ``frame(tracks)`` runs, for that frame:

1. f_feedback on the last l frames → the corrected graph Ĝ_t (positions with occluded nodes
   and heights recovered, d_ij and p_ij); without a feedback model, Ĝ_t is the tracked graph
   with d_ij the longest length seen and p_ij at the edge midpoints.
2. f_forward on (Ĝ_t, a_t) → the predicted graph G_{t+1} and, in the same batched-tangent pass,
   the deformation Jacobian J_f of the feature nodes with respect to the grasp position (only
   while the gripper holds a node of the graph: otherwise the prediction carries no action
   and there is no Jacobian).

Inconsistent inputs raise ``InputError`` with the reason (the node drops and reports them); a
non-finite model output raises ``ModelError`` and nothing of that frame is returned.
"""

from __future__ import annotations

import time
from collections import deque
from dataclasses import dataclass, field

import numpy as np
import torch

from msgs_json import DeformationJacobian, FoldStatus, NodeTracks, RobotAction, TopoGraph
from topofold_dynamics.graphs import GraphTensors
from topofold_dynamics.model import FeedbackModel, ForwardModel
from topofold_dynamics.observe import ObservationHistory, Topology, graph_from_estimates


class InputError(ValueError):
    """An input that does not fit the current graph (named in the message)."""


class ModelError(RuntimeError):
    """The model produced a non-finite output."""


@dataclass
class FrameResult:
    corrected: TopoGraph
    predicted: TopoGraph
    jacobian: DeformationJacobian | None
    timings_ms: dict[str, float] = field(default_factory=dict)


def forward_tensors(topo: Topology, pos: np.ndarray, prev: np.ndarray, d_ij: np.ndarray,
                    p_ij: np.ndarray, action: RobotAction | None) -> GraphTensors:
    """f_forward's input for positions [N, 3] (previous [N, 3]) and per-edge d_ij, p_ij over
    ``topo``, equal to ``to_tensors(graph_from_estimates(...), action)`` without building the
    message (tested)."""
    n = topo.num_nodes
    x = np.zeros((n, 13))
    x[:, 0:3] = pos
    x[:, 3:6] = (pos - prev) * 30.0
    x[:, 6] = np.maximum(pos[:, 2], 0.0)
    x[np.arange(n), 7 + topo.node_types] = 1.0
    x[:, 10:13] = topo.region_centres(pos)
    i, j = topo.edges.T
    a, b = pos[i], pos[j]
    ab = b - a
    length = np.linalg.norm(ab, axis=1)
    d = np.maximum(np.maximum(d_ij, length), 1e-6)
    t = np.clip(np.einsum("ek,ek->e", p_ij - a, ab) / np.maximum((ab * ab).sum(1), 1e-12),
                0.0, 1.0)
    off = p_ij - (a + t[:, None] * ab)
    norm = np.linalg.norm(off, axis=1, keepdims=True)
    r = np.where(norm > 1e-6, off / np.maximum(norm, 1e-12), 0.0)
    feat = np.concatenate([length[:, None], (length / d)[:, None], p_ij - (a + b) / 2, r],
                          axis=1)
    return topo.graph_tensors(x, np.repeat(feat, 2, axis=0), action)


def jacobian_message(j: np.ndarray, stamp_ns: int, grasp_node: int, feature_nodes,
                     seq: int = 0) -> DeformationJacobian:
    """J_f [3K, 3] as a DeformationJacobian, its condition number from the singular values
    (capped at 1e12; a rank-deficient J_f gets the cap)."""
    sv = np.linalg.svd(j, compute_uv=False)
    cond = float(sv[0] / sv[-1]) if sv[-1] > 1e-12 else 1e12
    return DeformationJacobian(stamp_ns=stamp_ns, frame_id="table", seq=seq, graph_seq=seq,
                               grasp_node=int(grasp_node),
                               feature_nodes=tuple(int(i) for i in feature_nodes),
                               jacobian=tuple(tuple(float(v) for v in row) for row in j),
                               condition_number=min(cond, 1e12))


class EarlyTracks:
    """Tracks that came before their observed graph, held until it comes.

    Free-running (no lockstep), the tracker re-seeds on an extraction and its next tracks can
    reach this node before the extraction itself does: they name a graph seq newer than the
    current one. They are held (at most ``max_frames``, the oldest let go first) and handed
    back, in stamp order, once the graph of their seq is in; those of a graph that never came
    are let go when a newer one is. The extractor numbers its graphs in increasing order."""

    def __init__(self, max_frames: int = 60) -> None:
        self._held: deque[NodeTracks] = deque()
        self.max_frames = max_frames

    def __len__(self) -> int:
        return len(self._held)

    def early(self, tracks: NodeTracks, graph_seq: int | None) -> bool:
        """Whether ``tracks`` are of a graph newer than the current ``graph_seq`` (or come
        before any graph)."""
        return graph_seq is None or tracks.graph_seq > graph_seq

    def hold(self, tracks: NodeTracks) -> NodeTracks | None:
        """Hold ``tracks``; returns the held tracks let go to make room, if any."""
        self._held.append(tracks)
        return self._held.popleft() if len(self._held) > self.max_frames else None

    def release(self, graph_seq: int, after_ns: int) -> tuple[list[NodeTracks], int]:
        """(the held tracks of ``graph_seq`` newer than ``after_ns``, in stamp order; how many
        held tracks were let go: those of older graphs, or of frames not after ``after_ns``).
        Tracks of newer graphs stay held."""
        keep: deque[NodeTracks] = deque()
        out: list[NodeTracks] = []
        gone = 0
        for t in self._held:
            if t.graph_seq > graph_seq:
                keep.append(t)
            elif t.graph_seq == graph_seq and t.stamp_ns > after_ns:
                out.append(t)
            else:
                gone += 1
        self._held = keep
        return sorted(out, key=lambda t: t.stamp_ns), gone


class DynamicsPipeline:
    """See the module docstring."""

    def __init__(self, forward: ForwardModel, feedback: FeedbackModel | None = None,
                 history: int | None = None) -> None:
        self.forward = forward.eval()
        self.feedback = None if feedback is None else feedback.eval()
        self.history_len = history or (feedback.cfg.history if feedback else 1)
        self.topology: Topology | None = None
        self.graph_seq: int | None = None
        self.history: ObservationHistory | None = None
        self.action: RobotAction | None = None
        self.status: FoldStatus | None = None
        self._prev_corrected: np.ndarray | None = None
        self._seq = 0

    # -- inputs ------------------------------------------------------------------------------
    def on_observed(self, graph: TopoGraph) -> None:
        errors = graph.invariant_errors()
        if errors:
            raise InputError(f"observed graph seq {graph.seq} is inconsistent: {errors[0]}")
        if not graph.nodes:
            raise InputError(f"observed graph seq {graph.seq} has no nodes")
        pos = np.array([n.p for n in graph.nodes], dtype=float)
        if not np.isfinite(pos).all():
            raise InputError(f"observed graph seq {graph.seq} has non-finite positions")
        self.topology = Topology.of(graph)
        self.graph_seq = graph.seq
        self.history = ObservationHistory(self.topology, self.history_len)
        self.history.push(pos, np.array([n.visible for n in graph.nodes]))
        self._prev_corrected = None

    def same_topology(self, graph: TopoGraph) -> bool:
        """Whether ``graph`` has the current topology's nodes, edges and regions."""
        return self.topology is not None and Topology.of(graph).key() == self.topology.key()

    def on_graph_frame(self, graph: TopoGraph) -> None:
        """One frame from a whole graph of the current topology (its visible nodes count); the
        tracks that follow are of this graph (a re-extraction that found the same topology
        re-seeds the tracker with its own seq)."""
        if not self.same_topology(graph):
            raise InputError(f"graph seq {graph.seq} does not have the current topology")
        self.graph_seq = graph.seq
        pos = np.array([n.p for n in graph.nodes], dtype=float)
        vis = np.array([n.visible for n in graph.nodes]) & np.isfinite(pos).all(axis=1)
        self.history.push(pos, vis)

    def adopt_seq(self, graph: TopoGraph) -> None:
        """A re-extraction of the current topology that came after a newer frame: its frame is
        not pushed (it is older than the history's last), but the tracks that follow are of
        its seq (the tracker re-seeded on it), so they are taken as the current graph's."""
        if not self.same_topology(graph):
            raise InputError(f"graph seq {graph.seq} does not have the current topology")
        self.graph_seq = graph.seq

    def on_action(self, action: RobotAction) -> None:
        if not np.isfinite(action.p_robot).all():
            raise InputError(f"action seq {action.seq} has a non-finite p_robot")
        self.action = action

    def on_status(self, status: FoldStatus) -> None:
        self.status = status

    def _push_tracks(self, tracks: NodeTracks) -> None:
        if self.topology is None or self.history is None:
            raise InputError("tracks before any observed graph: waiting for "
                             "/topofold/graph/observed")
        if tracks.graph_seq != self.graph_seq:
            raise InputError(f"tracks of graph seq {tracks.graph_seq}, but the current "
                             f"observed graph is seq {self.graph_seq}")
        index = self.topology.index
        n = self.topology.num_nodes
        rows, points = [], []
        for t in tracks.tracks:
            k = index.get(t.node_id)
            if k is None:
                raise InputError(f"track of node {t.node_id}, not in observed graph seq "
                                 f"{self.graph_seq}")
            if t.visible and t.p is not None:
                rows.append(k)
                points.append(t.p)
        est = np.full((n, 3), np.nan)
        vis = np.zeros(n, dtype=bool)
        if rows:  # one array for the visible tracks; a non-finite one counts as unseen
            rows_a, p = np.array(rows), np.array(points, dtype=float).reshape(-1, 3)
            ok = np.isfinite(p).all(axis=1)
            est[rows_a[ok]], vis[rows_a[ok]] = p[ok], True
        self.history.push(est, vis)

    # -- one frame ---------------------------------------------------------------------------
    def frame(self, tracks: NodeTracks | None, stamp_ns: int) -> FrameResult:
        """Correct, predict and differentiate for this frame (``tracks`` None: the observed
        graph's own frame)."""
        t0 = time.perf_counter()
        if tracks is not None:
            self._push_tracks(tracks)
        if self.history is None or self.topology is None:
            raise InputError("no observed graph yet: waiting for /topofold/graph/observed")
        topo, hist = self.topology, self.history
        t1 = time.perf_counter()
        if self.feedback is not None:
            p, d, pij = self.feedback.infer(hist.tensors(self.action))
            pos, d_ij, p_ij = p.double().numpy(), d[::2].double().numpy(), \
                pij[::2].double().numpy()
        else:
            pos = hist.current
            d_ij = hist.max_length
            i, j = topo.edges.T
            p_ij = (pos[i] + pos[j]) / 2
        if not (np.isfinite(pos).all() and np.isfinite(d_ij).all() and np.isfinite(p_ij).all()):
            raise ModelError("f_feedback gave a non-finite output: frame dropped")
        t2 = time.perf_counter()
        prev = pos if self._prev_corrected is None else self._prev_corrected
        g = forward_tensors(topo, pos, prev, d_ij, p_ij, self.action)
        grasped = int(g.grasped.sum()) == 1
        feature_ids = self._feature_ids()
        rows = [topo.node_ids.index(i) for i in feature_ids]
        if grasped:
            nxt, jac = self.forward.predict_with_jacobian(g, rows)
        else:
            nxt, jac = self.forward.predict(g), None
        nxt = nxt.double().numpy()
        if not np.isfinite(nxt).all() or (jac is not None and not torch.isfinite(jac).all()):
            raise ModelError("f_forward gave a non-finite output: frame dropped")
        t3 = time.perf_counter()
        self._prev_corrected = pos
        seq = self._seq
        self._seq += 1
        vis = hist.frames[-1][1]
        corrected = graph_from_estimates(topo, pos, prev, d_ij, p_ij, "corrected", stamp_ns, seq,
                                         vis)
        predicted = graph_from_estimates(topo, nxt, pos, d_ij, p_ij, "predicted",
                                         stamp_ns + int(1e9 / 30), seq)
        jmsg = None
        if jac is not None:
            jmsg = jacobian_message(jac.double().numpy(), stamp_ns,
                                    int(self.action.grasped_node), feature_ids, seq)
        t4 = time.perf_counter()
        return FrameResult(corrected, predicted, jmsg, {
            "inputs": (t1 - t0) * 1e3, "correct": (t2 - t1) * 1e3,
            "predict_jacobian": (t3 - t2) * 1e3, "messages": (t4 - t3) * 1e3})

    def _feature_ids(self) -> list[int]:
        ids = list(self.topology.node_ids)
        s = self.status
        if s is not None and s.feature_nodes and all(f in ids for f in s.feature_nodes):
            return list(s.feature_nodes)
        return ids
