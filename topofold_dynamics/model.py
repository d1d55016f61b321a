"""The predictive GNN f_forward (pure torch): G_{t+1} from (G_t, a_t), DESIGN.md section 1.

Encoder: node MLP over [normalised node features, type embedding, gripper embedding, robot
position on the grasped node] and edge MLP over the normalised edge features, to latents of
size ``latent``. Processor: K steps; before each, the **region step** sums the member nodes'
latents per region, passes the sums through f_R, and gives every node the mean of its regions'
outputs; then messages f_E(h_i, h_j, e_ij) are summed at each node and the node update
f_V(h_i, Σ messages, region mean) is added residually (edges too). Decoder: an MLP to the
normalised displacement of each node; the prediction is p_t + displacement (residual decoder).
Paper sizes by default: MLPs with two hidden layers of 32, embeddings of 16, latent 32.

``regions=False`` drops the region step (the ablation the evaluation compares against).
Normalisation statistics (means and scales of the inputs and of the displacement) live in
buffers, so ``state_dict`` carries them and ``torch.load(weights_only=True)`` restores them.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
from torch import nn

from topofold_dynamics.graphs import EDGE_FEATURES, NODE_FEATURES, GraphTensors


@dataclass(frozen=True)
class ModelConfig:
    latent: int = 32
    hidden: int = 32
    embedding: int = 16
    steps: int = 3  # K
    regions: bool = True

    def as_dict(self) -> dict:
        return asdict(self)


def mlp(n_in: int, hidden: int, n_out: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(n_in, hidden), nn.ReLU(), nn.Linear(hidden, hidden),
                         nn.ReLU(), nn.Linear(hidden, n_out))


class ForwardModel(nn.Module):
    """f_forward; see the module docstring."""

    def __init__(self, cfg: ModelConfig | None = None) -> None:
        super().__init__()
        self.cfg = cfg = cfg or ModelConfig()
        self.type_embedding = nn.Embedding(3, cfg.embedding)
        self.gripper_embedding = nn.Embedding(2, cfg.embedding)
        self.node_encoder = mlp(NODE_FEATURES + 2 * cfg.embedding + 3, cfg.hidden, cfg.latent)
        self.edge_encoder = mlp(EDGE_FEATURES, cfg.hidden, cfg.latent)
        self.f_r = nn.ModuleList(mlp(cfg.latent, cfg.hidden, cfg.latent)
                                 for _ in range(cfg.steps))
        self.f_e = nn.ModuleList(mlp(3 * cfg.latent, cfg.hidden, cfg.latent)
                                 for _ in range(cfg.steps))
        self.f_v = nn.ModuleList(mlp(3 * cfg.latent, cfg.hidden, cfg.latent)
                                 for _ in range(cfg.steps))
        self.decoder = mlp(cfg.latent, cfg.hidden, 3)
        for name, size in (("x", NODE_FEATURES), ("e", EDGE_FEATURES), ("robot", 3),
                           ("dp", 3)):
            self.register_buffer(f"{name}_mean", torch.zeros(size))
            self.register_buffer(f"{name}_scale", torch.ones(size))

    def set_normalisation(self, stats: dict[str, tuple[torch.Tensor, torch.Tensor]]) -> None:
        for name, (mean, scale) in stats.items():
            getattr(self, f"{name}_mean").copy_(mean)
            getattr(self, f"{name}_scale").copy_(torch.clamp(scale, min=1e-6))

    def forward(self, g: GraphTensors, robot: torch.Tensor | None = None) -> torch.Tensor:
        """Predicted next node positions [N, 3]. ``robot`` [N, 3] overrides ``g.robot`` (to
        differentiate with respect to the grasp position)."""
        robot = g.robot if robot is None else robot
        grasped = g.grasped.unsqueeze(1).to(robot.dtype)
        x = (g.x - self.x_mean) / self.x_scale
        r = grasped * (robot - self.robot_mean) / self.robot_scale
        h = self.node_encoder(torch.cat([x, self.type_embedding(g.node_type),
                                         self.gripper_embedding(g.grasped), r], dim=1))
        e = self.edge_encoder((g.edge_attr - self.e_mean) / self.e_scale)
        src, dst = g.edge_index
        n = h.shape[0]
        for k in range(self.cfg.steps):
            region_mean = torch.zeros_like(h)
            if self.cfg.regions and g.member_node.numel():
                sums = torch.zeros(g.num_regions, h.shape[1], dtype=h.dtype)
                sums = sums.index_add(0, g.member_region, h[g.member_node])
                out = self.f_r[k](sums)
                region_mean = region_mean.index_add(0, g.member_node, out[g.member_region])
                count = torch.zeros(n, dtype=h.dtype).index_add(
                    0, g.member_node, torch.ones_like(g.member_node, dtype=h.dtype))
                region_mean = region_mean / count.clamp(min=1).unsqueeze(1)
            msg = self.f_e[k](torch.cat([h[dst], h[src], e], dim=1))
            e = e + msg
            agg = torch.zeros_like(h).index_add(0, dst, msg)
            h = h + self.f_v[k](torch.cat([h, agg, region_mean], dim=1))
        dp = self.decoder(h) * self.dp_scale + self.dp_mean
        return g.positions() + dp


def deformation_jacobian(model: ForwardModel, g: GraphTensors, feature_rows: list[int]
                         ) -> torch.Tensor:
    """J_f [3K, 3] = d(next positions of the feature nodes) / d(grasp position), by autograd
    through f_forward (rows: feature k's x, y, z at 3k..3k+2)."""
    grasp_rows = torch.nonzero(g.grasped).flatten()
    if grasp_rows.numel() != 1:
        raise ValueError("the Jacobian needs exactly one grasped node")
    p = g.robot[grasp_rows[0]].clone().requires_grad_(True)

    def f(point: torch.Tensor) -> torch.Tensor:
        robot = torch.zeros_like(g.robot)
        robot = robot.index_put((grasp_rows,), point.unsqueeze(0))
        return model(g, robot)[feature_rows].reshape(-1)

    return torch.autograd.functional.jacobian(f, p)
