"""The two GNNs of the method (pure torch): the predictive f_forward and the corrective
f_feedback, on one encoder → processor → decoder core (DESIGN.md section 1, step 3).

Core (``GraphNet``): node and edge MLP encoders to latents of size ``latent``; K processor
steps; before each, the **region step** sums the member nodes' latents per region, passes the
sums through f_R, and gives every node the mean of its regions' outputs; then messages
f_E(h_i, h_j, e_ij) update the edges residually, are summed at each node, and the node update
f_V(h_i, Σ messages, region mean) is added residually. ``regions=False`` drops the region step
(the ablation the evaluation compares against). Paper sizes by default: MLPs with two hidden
layers of 32, embeddings of 16.

**Batched tangents.** Every tensor of the core carries a leading axis T: T = 1 is the plain
pass; T = 4 carries the primal and three tangents (the derivatives with respect to the grasp
position's x, y, z) through the same operations: a linear layer multiplies all of them by the
weights and adds its bias to the primal only, a ReLU masks all of them by the primal's sign,
gathers and sums are linear. One pass over a [4, N, ·] stack therefore gives the prediction and
its exact Jacobian together (forward-mode differentiation without autograd's per-op
bookkeeping); ``torch.autograd.functional.jacobian`` through the plain pass gives the same
numbers ~10x slower (tested equal, and equal to finite differences).

f_forward: inputs the graph G_t (13 node features, 8 edge features, see graphs.py), the type
and gripper embeddings and, on the grasped node only, the robot position at t+1, its offset
from the node (the paper concatenates the robot position; the offset is the same information
in the frame the displacement is decoded in, and trains several times faster) and the
gripper's step from t to t+1 (robot - robot_prev: with the offset alone a grasp between nodes,
the nearest node up to 15 cm from the pinch, leaves the step ambiguous, and open-loop rollouts
fell behind the gripper; the Jacobian is with respect to the position at t+1); decodes the
normalised displacement of every node; the prediction is p_t + displacement (residual).

f_feedback: inputs what perception gives over the last l frames (observed positions from the
table plane, visibility, frames since seen, observed edge lengths; no d_ij, no p_ij, see
graphs.observed_tensors) and the action; decodes a residual on each node's current estimate
(occluded nodes, h) and, per edge, a residual on the longest observed length (d_ij) and the
farthest outline point's offset from the edge midpoint (p_ij).

Options of f_forward (ModelConfig; session 20 measured them, docs/results/dynamics.md; the
committed weights use none): ``relative`` sees the graph in no fixed frame on the table (the
physics does not depend on where the jacket lies): no absolute x, y of the nodes or the robot,
the region centre as its offset from the node, p_j - p_i on every edge, the height z kept;
``gripper_offsets`` gives every node of a held graph its offset to the gripper; ``pin_m`` moves
a grasped node the pinch holds (within pin_m of the gripper) with the gripper instead of by
the decoder. Session 21 (``topofold_dynamics/weights_shift``): ``garment_shift`` adds one shift
per garment, decoded from its mean latent, to every node's displacement; ``global_region``
makes the whole garment one more region of the region step; ``velocity=False`` hides the
nodes' velocities.

Normalisation statistics (means and scales of inputs and targets) live in buffers, so
``state_dict`` carries them and ``torch.load(weights_only=True)`` restores them.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
import torch
from torch import nn

from topofold_dynamics.compiled import CompiledCore, by_tangent
from topofold_dynamics.graphs import (
    EDGE_FEATURES,
    NODE_FEATURES,
    GraphTensors,
    ObservedTensors,
    observed_feature_sizes,
    with_global_region,
)


@dataclass(frozen=True)
class ModelConfig:
    latent: int = 32
    hidden: int = 32
    embedding: int = 16
    steps: int = 3  # K
    regions: bool = True
    history: int = 4  # l, f_feedback only
    # f_forward only: see the table's plane in no fixed frame (translation invariant in x, y):
    # no absolute x, y of the nodes or the robot, region centres as offsets from the node, and
    # each edge's p_j - p_i among its features (as graph network simulators see positions).
    relative: bool = False
    # f_forward only: every node of a graph whose gripper holds the fabric also gets its offset
    # to the gripper (robot - p_i) and a held flag, not just the grasped node.
    gripper_offsets: bool = False
    # f_forward only: a grasped node within this distance of the gripper at t is held by the
    # pinch, so it moves with the gripper (p_t+1 = p_t + robot - robot_prev, its Jacobian the
    # identity) instead of by the decoder; a node farther off (a pinch between nodes) is
    # predicted as any other. 0 = off.
    pin_m: float = 0.0
    # f_forward only: the region step also sums the whole garment as one more region
    # (graphs.with_global_region), so each processor step carries a message across it (a
    # hem carried drags the far side of the jacket, session 20). Needs ``regions``.
    global_region: bool = False
    # f_forward only: a second decoder reads the garment's mean latent and its output, one
    # shift per garment, is added to every node's decoded displacement (a carried sleeve drags
    # the whole body along the table: 42 of the other nodes' 54 mm while held, session 21).
    garment_shift: bool = False
    # f_forward only: see the nodes' velocities (off: the motion must come from the state and
    # the action alone, not from carrying on at the last tick's velocity).
    velocity: bool = True

    def as_dict(self) -> dict:
        return asdict(self)


def mlp(n_in: int, hidden: int, n_out: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(n_in, hidden), nn.ReLU(), nn.Linear(hidden, hidden),
                         nn.ReLU(), nn.Linear(hidden, n_out))


def _linear(layer: nn.Linear, x: torch.Tensor) -> torch.Tensor:
    """[T, *, in] -> [T, *, out]; the bias goes to the primal (index 0) only."""
    if x.shape[0] == 1:
        return nn.functional.linear(x, layer.weight, layer.bias)
    y = nn.functional.linear(x, layer.weight)
    if torch.is_grad_enabled():
        return torch.cat([y[:1] + layer.bias, y[1:]])
    y[0] += layer.bias  # in place: a tangent pass runs without autograd (fewer ops)
    return y


def run_mlp(seq: nn.Sequential, x: torch.Tensor) -> torch.Tensor:
    """An ``mlp`` applied to a [T, *, in] stack of primal and tangents."""
    for layer in seq:
        if isinstance(layer, nn.Linear):
            x = _linear(layer, x)
        elif x.shape[0] == 1:
            x = torch.relu(x)
        else:  # ReLU: the primal's mask for every row of the stack
            x = x * (x[:1] > 0)
    return x


class GraphNet(nn.Module):
    """Encoder → K region + message-passing steps → latent node and edge features."""

    def __init__(self, cfg: ModelConfig, node_in: int, edge_in: int) -> None:
        super().__init__()
        self.cfg = cfg
        self.node_encoder = mlp(node_in, cfg.hidden, cfg.latent)
        self.edge_encoder = mlp(edge_in, cfg.hidden, cfg.latent)
        self.f_r = nn.ModuleList(mlp(cfg.latent, cfg.hidden, cfg.latent)
                                 for _ in range(cfg.steps))
        self.f_e = nn.ModuleList(mlp(3 * cfg.latent, cfg.hidden, cfg.latent)
                                 for _ in range(cfg.steps))
        self.f_v = nn.ModuleList(mlp(3 * cfg.latent, cfg.hidden, cfg.latent)
                                 for _ in range(cfg.steps))

    def forward(self, node_in: torch.Tensor, edge_in: torch.Tensor, g: GraphTensors
                ) -> tuple[torch.Tensor, torch.Tensor]:
        """``node_in`` [T, N, node_in], ``edge_in`` [T, E, edge_in] -> latents [T, N, L],
        [T, E, L]."""
        h = run_mlp(self.node_encoder, node_in)
        e = run_mlp(self.edge_encoder, edge_in)
        src, dst = g.edge_index
        T, n, L = h.shape
        use_regions = self.cfg.regions and g.member_node.numel() > 0
        if use_regions:
            count = torch.zeros(n, dtype=h.dtype).index_add(
                0, g.member_node, torch.ones_like(g.member_node, dtype=h.dtype))
            inv_count = (1.0 / count.clamp(min=1)).unsqueeze(1)
        for k in range(self.cfg.steps):
            if use_regions:
                sums = h.new_zeros(T, g.num_regions, L).index_add(
                    1, g.member_region, h[:, g.member_node])
                out = run_mlp(self.f_r[k], sums)
                region_mean = h.new_zeros(T, n, L).index_add(
                    1, g.member_node, out[:, g.member_region]) * inv_count
            else:
                region_mean = torch.zeros_like(h)
            msg = run_mlp(self.f_e[k], torch.cat([h[:, dst], h[:, src], e], dim=2))
            e = e + msg
            agg = torch.zeros_like(h).index_add(1, dst, msg)
            h = h + run_mlp(self.f_v[k], torch.cat([h, agg, region_mean], dim=2))
        return h, e


def _buffers(module: nn.Module, sizes: dict[str, int]) -> None:
    for name, size in sizes.items():
        module.register_buffer(f"{name}_mean", torch.zeros(size))
        module.register_buffer(f"{name}_scale", torch.ones(size))


def _set_normalisation(module: nn.Module, stats: dict[str, tuple[torch.Tensor, torch.Tensor]]
                       ) -> None:
    for name, (mean, scale) in stats.items():
        getattr(module, f"{name}_mean").copy_(mean)
        getattr(module, f"{name}_scale").copy_(torch.clamp(scale, min=MIN_SCALE))


MIN_SCALE = 1e-6  # the stored scale of a feature that was constant over the training set


def normalise(v: torch.Tensor, mean: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
    """(v - mean) / scale, and 0 for features constant over the training set: the estimates'
    z, for one, is on the table plane in every training frame, and a real graph's 2 mm would
    otherwise come out as thousands of standard deviations (seen: metres off)."""
    return torch.where(scale > 2 * MIN_SCALE, (v - mean) / scale, torch.zeros_like(v))


def normalise_array(v: np.ndarray, mean: np.ndarray, scale: np.ndarray) -> np.ndarray:
    """``normalise`` in numpy, with the same float32 operations (the compiled pass's inputs)."""
    return np.where(scale > 2 * MIN_SCALE, (v - mean) / scale, 0)


def _array_inputs(state: dict[str, np.ndarray], g: GraphTensors, x: np.ndarray
                  ) -> tuple[list[np.ndarray], np.ndarray, np.ndarray]:
    """What both models' compiled inputs start with, in numpy (the float32 operations of their
    torch inputs): [the normalised node features ``x``, the type and gripper embeddings], the
    grasped flag [N, 1], and the normalised edge rows."""
    grasped = g.grasped.numpy()
    parts = [normalise_array(x, state["x_mean"], state["x_scale"]),
             state["type_embedding.weight"][g.node_type.numpy()],
             state["gripper_embedding.weight"][grasped]]
    edge = normalise_array(g.edge_attr.numpy(), state["e_mean"], state["e_scale"])
    return parts, grasped[:, None].astype(g.robot.numpy().dtype), edge


def _slopes(scale: torch.Tensor, dtype: torch.dtype, seen: torch.Tensor | float = 1.0
            ) -> torch.Tensor:
    """[3 tangents, 1, 3]: d(normalised input) / d(grasp position) for an input seen with slope
    ``seen`` and normalised by ``scale``; one the training set held constant enters as 0
    (``normalise``), so it has no slope."""
    inv = torch.where(scale > 2 * MIN_SCALE, seen / scale, torch.zeros_like(scale))
    return torch.diag(inv).to(dtype).unsqueeze(1)


def _garment_means(h: torch.Tensor, g: GraphTensors) -> tuple[torch.Tensor, torch.Tensor]:
    """([T, G, L] each garment's mean node latent, [N] the garment of each node) for the
    [T, N, L] latents of ``g`` (a batch: one garment per graph)."""
    node_graph, graphs = g.graph_of_node, g.num_graphs
    count = torch.zeros(graphs, dtype=h.dtype).index_add(
        0, node_graph, torch.ones(len(node_graph), dtype=h.dtype)).clamp(min=1)
    sums = h.new_zeros(h.shape[0], graphs, h.shape[2]).index_add(1, node_graph, h)
    return sums / count[None, :, None], node_graph


class ForwardModel(nn.Module):
    """f_forward; see the module docstring."""

    kind = "forward"

    def __init__(self, cfg: ModelConfig | None = None) -> None:
        super().__init__()
        self.cfg = cfg = cfg or ModelConfig()
        self.type_embedding = nn.Embedding(3, cfg.embedding)
        self.gripper_embedding = nn.Embedding(2, cfg.embedding)
        edge_in = EDGE_FEATURES + (3 if cfg.relative else 0)
        extra = 4 if cfg.gripper_offsets else 0
        self.core = GraphNet(cfg, NODE_FEATURES + 2 * cfg.embedding + extra + 9, edge_in)
        self.decoder = mlp(cfg.latent, cfg.hidden, 3)
        if cfg.garment_shift:
            self.shift_decoder = mlp(cfg.latent, cfg.hidden, 3)
        _buffers(self, {"x": NODE_FEATURES, "e": edge_in, "robot": 3, "robot_rel": 3,
                        "robot_step": 3, "dp": 3, **({"robot_all": 3} if extra else {})})

    def set_normalisation(self, stats: dict[str, tuple[torch.Tensor, torch.Tensor]]) -> None:
        _set_normalisation(self, stats)

    def node_features(self, g: GraphTensors) -> torch.Tensor:
        """[N, 13] the node features as this model sees them (before normalisation)."""
        if not self.cfg.relative and self.cfg.velocity:
            return g.x
        x = g.x.clone()
        if self.cfg.relative:
            x[:, 0:2] = 0.0
            x[:, 10:13] = g.x[:, 10:13] - g.x[:, 0:3]
        if not self.cfg.velocity:
            x[:, 3:6] = 0.0
        return x

    def edge_features(self, g: GraphTensors) -> torch.Tensor:
        """[E, 8 (+3)] the edge features as this model sees them (before normalisation)."""
        if not self.cfg.relative:
            return g.edge_attr
        p = g.positions()
        src, dst = g.edge_index
        return torch.cat([g.edge_attr, p[dst] - p[src]], dim=1)

    def gripper_offsets(self, g: GraphTensors, robot: torch.Tensor
                        ) -> tuple[torch.Tensor, torch.Tensor]:
        """([N, 3] robot - p_i for every node of a graph whose gripper holds a node, zeros
        elsewhere; [N, 1] that graph-holds flag)."""
        on = g.grasped == 1
        graphs = g.num_graphs
        at = robot.new_zeros(graphs, 3).index_copy(0, g.graph_of_node[on], robot[on])
        held = robot.new_zeros(graphs).index_fill(0, g.graph_of_node[on], 1.0)
        flag = held[g.graph_of_node].unsqueeze(1)
        return flag * (at[g.graph_of_node] - g.positions()), flag

    def robot_features(self, robot: torch.Tensor) -> torch.Tensor:
        """[N, 3] the robot position as this model sees it (relative: its height only)."""
        if not self.cfg.relative:
            return robot
        return torch.cat([torch.zeros_like(robot[:, :2]), robot[:, 2:]], dim=1)

    def _stack(self, g: GraphTensors, robot: torch.Tensor, tangents: bool
               ) -> tuple[torch.Tensor, torch.Tensor]:
        grasped = g.grasped.unsqueeze(1).to(robot.dtype)
        x = normalise(self.node_features(g), self.x_mean, self.x_scale)
        r = grasped * normalise(self.robot_features(robot), self.robot_mean, self.robot_scale)
        rel = grasped * (robot - g.positions() - self.robot_rel_mean) / self.robot_rel_scale
        step = grasped * (g.gripper_step(robot) - self.robot_step_mean) / self.robot_step_scale
        parts = [x, self.type_embedding(g.node_type), self.gripper_embedding(g.grasped)]
        if self.cfg.gripper_offsets:
            off, flag = self.gripper_offsets(g, robot)
            parts += [flag * normalise(off, self.robot_all_mean, self.robot_all_scale), flag]
        node = torch.cat([*parts, r, rel, step], dim=1).unsqueeze(0)
        edge = normalise(self.edge_features(g), self.e_mean, self.e_scale).unsqueeze(0)
        if tangents:  # d(node input)/d(grasp position): only the grasped rows' robot parts
            tan = node.new_zeros(3, *node.shape[1:])
            if self.cfg.gripper_offsets:  # every held graph's offsets
                tan[:, :, -13:-10] = flag.unsqueeze(0) * _slopes(self.robot_all_scale,
                                                                 node.dtype)
            seen = self.robot_features(torch.ones(1, 3, dtype=node.dtype))[0]  # d r / d robot
            for part, scale, slope in ((slice(-9, -6), self.robot_scale, seen),
                                       (slice(-6, -3), self.robot_rel_scale, 1.0),
                                       (slice(-3, None), self.robot_step_scale, 1.0)):
                tan[:, :, part] = grasped.unsqueeze(0) * _slopes(scale, node.dtype, slope)
            node = torch.cat([node, tan])
            edge = torch.cat([edge, edge.new_zeros(3, *edge.shape[1:])])
        return node, edge

    def _decode(self, h: torch.Tensor, g: GraphTensors) -> torch.Tensor:
        out = run_mlp(self.decoder, h)  # [T, N, 3]
        if self.cfg.garment_shift:
            pooled, node_graph = _garment_means(h, g)
            out = out + run_mlp(self.shift_decoder, pooled)[:, node_graph]
        return self._decode_scaled(out)

    def forward(self, g: GraphTensors, robot: torch.Tensor | None = None) -> torch.Tensor:
        """Predicted next node positions [N, 3]. ``robot`` [N, 3] overrides ``g.robot`` (to
        differentiate with respect to the grasp position)."""
        robot = g.robot if robot is None else robot
        node, edge = self._stack(g, robot, tangents=False)
        h, _ = self.core(node, edge, self._core_graph(g))
        return g.positions() + self._pin(g, robot, self._decode(h, g))[0]

    def predict(self, g: GraphTensors) -> torch.Tensor:
        """``forward(g)`` for inference, through the compiled pass (no autograd)."""
        with torch.no_grad():
            return g.positions() + self._pin(g, g.robot, self._compiled(g, tangents=False))[0]

    def _core_graph(self, g: GraphTensors) -> GraphTensors:
        """The graph the core's region step sees: ``g``, with the whole garment as one more
        region under ``ModelConfig.global_region``."""
        return with_global_region(g) if self.cfg.global_region else g

    def pinned(self, g: GraphTensors) -> torch.Tensor:
        """[N] bool: the grasped nodes the pinch holds (``ModelConfig.pin_m``)."""
        if self.cfg.pin_m <= 0:
            return torch.zeros(g.num_nodes, dtype=torch.bool)
        prev = g.robot if g.robot_prev is None else g.robot_prev
        near = (prev.to(g.x.dtype) - g.positions()).norm(dim=1) < self.cfg.pin_m
        return (g.grasped == 1) & near

    def _pin(self, g: GraphTensors, robot: torch.Tensor, out: torch.Tensor) -> torch.Tensor:
        """``out`` [T, N, 3] (displacement, then its tangents) with the pinned nodes' rows
        replaced: the gripper's step, and the identity's columns as tangents."""
        if self.cfg.pin_m <= 0:  # off (the committed weights): nothing on the frame's path
            return out
        rows = self.pinned(g)
        if not bool(rows.any()):
            return out
        out = out.clone()
        out[0, rows] = g.gripper_step(robot)[rows].to(out.dtype)
        out[1:, rows] = torch.eye(3, dtype=out.dtype)[:out.shape[0] - 1, None, :]
        return out

    def _compiled(self, g: GraphTensors, tangents: bool) -> torch.Tensor:
        """``_decode(core(*_stack(g, g.robot, tangents)))`` [T, N, 3] through
        :mod:`topofold_dynamics.compiled`. Without the ``relative`` and ``gripper_offsets``
        options (the committed weights) the inputs are made in numpy (``_input_rows``: a
        fraction of the torch ops' time) and only the grasped node's tangents enter the
        encoder."""
        decoders = (self.decoder, self.shift_decoder) if self.cfg.garment_shift else \
            (self.decoder,)
        cc = CompiledCore.for_module(self, self.core, decoders)
        n = g.num_nodes
        if self.cfg.relative or self.cfg.gripper_offsets:
            node, edge = self._stack(g, g.robot, tangents)
            h, _ = cc.run(node, edge, self._core_graph(g))
        else:
            node, edge, rows = self._input_rows(g, cc, tangents)
            h, _ = cc.run(node, edge, self._core_graph(g), stack=4 if tangents else 1,
                          node_tan_rows=rows, edge_tangents=False)
        stack = h.shape[0] // n
        out = torch.from_numpy(np.ascontiguousarray(cc.decode(h, 0, stack)))
        if self.cfg.garment_shift:
            latents = torch.from_numpy(np.ascontiguousarray(by_tangent(h, stack)))
            pooled, node_graph = _garment_means(latents, g)  # [T, G, L]
            shift = cc.decode(pooled.transpose(0, 1).reshape(-1, pooled.shape[2]).numpy(), 1,
                              stack)
            out = out + torch.from_numpy(np.ascontiguousarray(shift))[:, node_graph]
        return self._decode_scaled(out)

    def _input_rows(self, g: GraphTensors, cc: CompiledCore, tangents: bool
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``_stack(g, g.robot, tangents)`` (no ``relative``, no ``gripper_offsets``) as the
        compiled pass's numpy rows, with the same float32 operations (tested equal): the
        node rows (the primal, then each tangent's grasped rows: the only nonzero ones), the
        edge rows (the primal: the edge inputs do not depend on the grasp) and the grasped
        rows."""
        s = cc.state
        x = g.x.numpy()
        pos = x[:, 0:3]
        if not self.cfg.velocity:
            x = x.copy()
            x[:, 3:6] = 0.0
        parts, on, edge = _array_inputs(s, g, x)
        robot = g.robot.numpy()
        prev = robot if g.robot_prev is None else g.robot_prev.numpy().astype(robot.dtype)
        node = np.concatenate([
            *parts, on * normalise_array(robot, s["robot_mean"], s["robot_scale"]),
            on * (robot - pos - s["robot_rel_mean"]) / s["robot_rel_scale"],
            on * (robot - prev - s["robot_step_mean"]) / s["robot_step_scale"]], axis=1)
        rows = np.flatnonzero(g.grasped.numpy())
        if tangents:  # d(node input)/d(grasp position) on the grasped rows, as _slopes
            width = node.shape[1]
            tan = np.zeros((3, len(rows), width), dtype=node.dtype)
            for part, name in enumerate(("robot_scale", "robot_rel_scale", "robot_step_scale")):
                scale = s[name]
                inv = np.where(scale > 2 * MIN_SCALE, 1.0 / scale, 0)
                for t in range(3):
                    tan[t, :, width - 9 + 3 * part + t] = inv[t]
            node = np.concatenate([node, tan.reshape(-1, width)])
        return (np.ascontiguousarray(node, dtype=cc.dtype),
                np.ascontiguousarray(edge, dtype=cc.dtype), rows)

    def _decode_scaled(self, out: torch.Tensor) -> torch.Tensor:
        out = out * self.dp_scale
        return torch.cat([out[:1] + self.dp_mean, out[1:]])

    def predict_with_jacobian(self, g: GraphTensors, feature_rows: list[int],
                              compiled: bool = True) -> tuple[torch.Tensor, torch.Tensor]:
        """(next positions [N, 3], J_f [3K, 3]) in one batched-tangent pass (no autograd),
        compiled (default) or through the torch modules. J_f's rows are feature k's x, y, z at
        3k..3k+2; columns the grasp's x, y, z."""
        if int(g.grasped.sum()) != 1:
            raise ValueError("the Jacobian needs exactly one grasped node")
        with torch.no_grad():
            if compiled:
                out = self._compiled(g, tangents=True)
            else:
                node, edge = self._stack(g, g.robot, tangents=True)
                h, _ = self.core(node, edge, self._core_graph(g))
                out = self._decode(h, g)
            out = self._pin(g, g.robot, out)
        jac = out[1:, feature_rows].permute(1, 2, 0).reshape(-1, 3)
        return g.positions() + out[0], jac


def deformation_jacobian(model: ForwardModel, g: GraphTensors, feature_rows: list[int]
                         ) -> torch.Tensor:
    """J_f [3K, 3] = d(next positions of the feature nodes) / d(grasp position), by reverse-mode
    autograd through the plain pass (the reference; ``predict_with_jacobian`` is the fast way).
    """
    grasp_rows = torch.nonzero(g.grasped).flatten()
    if grasp_rows.numel() != 1:
        raise ValueError("the Jacobian needs exactly one grasped node")
    p = g.robot[grasp_rows[0]].clone().requires_grad_(True)

    def f(point: torch.Tensor) -> torch.Tensor:
        robot = torch.zeros_like(g.robot)
        robot = robot.index_put((grasp_rows,), point.unsqueeze(0))
        return model(g, robot)[feature_rows].reshape(-1)

    return torch.autograd.functional.jacobian(f, p)


class FeedbackModel(nn.Module):
    """f_feedback; see the module docstring. Outputs (corrected node positions [N, 3],
    d_ij [E], p_ij [E, 3]) for every directed edge (both directions of an edge are averaged)."""

    kind = "feedback"

    def __init__(self, cfg: ModelConfig | None = None) -> None:
        super().__init__()
        self.cfg = cfg = cfg or ModelConfig()
        n_node, n_edge = observed_feature_sizes(cfg.history)
        self.type_embedding = nn.Embedding(3, cfg.embedding)
        self.gripper_embedding = nn.Embedding(2, cfg.embedding)
        self.core = GraphNet(cfg, n_node + 2 * cfg.embedding + 6, n_edge)
        self.node_decoder = mlp(cfg.latent, cfg.hidden, 3)
        self.edge_decoder = mlp(cfg.latent, cfg.hidden, 4)
        _buffers(self, {"x": n_node, "e": n_edge, "robot": 3, "robot_rel": 3, "dp": 3,
                        "edge_out": 4})

    def set_normalisation(self, stats: dict[str, tuple[torch.Tensor, torch.Tensor]]) -> None:
        _set_normalisation(self, stats)

    def forward(self, o: ObservedTensors) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        node, edge = self._inputs(o)
        h, e = self.core(node, edge, o.graph)
        return self._outputs(o, run_mlp(self.node_decoder, h)[0],
                             run_mlp(self.edge_decoder, e)[0])

    def infer(self, o: ObservedTensors) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``forward(o)`` for inference, through the compiled pass (no autograd), its inputs
        made in numpy with ``_inputs``' float32 operations (tested equal)."""
        cc = CompiledCore.for_module(self, self.core, (self.node_decoder, self.edge_decoder))
        s, g = cc.state, o.graph
        parts, on, edge = _array_inputs(s, g, g.x.numpy())
        robot = g.robot.numpy()
        node = np.concatenate([
            *parts, on * (robot - s["robot_mean"]) / s["robot_scale"],
            on * (robot - o.current_estimate.numpy() - s["robot_rel_mean"]) /
            s["robot_rel_scale"]], axis=1)
        h, e = cc.run(np.ascontiguousarray(node, dtype=cc.dtype),
                      np.ascontiguousarray(edge, dtype=cc.dtype), g, stack=1)
        with torch.no_grad():
            return self._outputs(o, torch.from_numpy(cc.decode(h, 0)[0]),
                                 torch.from_numpy(cc.decode(e, 1)[0]))

    def _inputs(self, o: ObservedTensors) -> tuple[torch.Tensor, torch.Tensor]:
        g = o.graph
        grasped = g.grasped.unsqueeze(1).to(g.robot.dtype)
        x = normalise(g.x, self.x_mean, self.x_scale)
        r = grasped * (g.robot - self.robot_mean) / self.robot_scale
        rel = grasped * (g.robot - o.current_estimate - self.robot_rel_mean) / \
            self.robot_rel_scale
        node = torch.cat([x, self.type_embedding(g.node_type),
                          self.gripper_embedding(g.grasped), r, rel], dim=1).unsqueeze(0)
        return node, normalise(g.edge_attr, self.e_mean, self.e_scale).unsqueeze(0)

    def _outputs(self, o: ObservedTensors, node_out: torch.Tensor, edge_out: torch.Tensor
                 ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        dp = node_out * self.dp_scale + self.dp_mean
        out = edge_out * self.edge_out_scale + self.edge_out_mean
        out = (out + out[o.reverse_edge]) / 2  # one answer per undirected edge
        d_ij = o.observed_max_length + out[:, 0]
        p_ij = o.edge_midpoint + out[:, 1:4]
        return o.current_estimate + dp, d_ij, p_ij
