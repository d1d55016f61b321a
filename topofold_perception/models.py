"""The learned half's networks (pure torch): keypoint heatmaps and occlusion-layer segmentation.

**Keypoints, ViTPose-style.** A plain ViT encoder (pre-norm transformer blocks over patch
tokens, learned position embeddings, global attention) with a light deconvolution head (two
4x4 stride-2 transposed convolutions, then a 1x1 convolution to one heatmap per node type:
vertex, crease, sleeve), as ViTPose (Xu et al., 2022) and the paper use.

**Segmentation** into the five ``LAYER_CLASSES`` from the same tokens. The paper used
Mask2Former; its multi-scale deformable attention is a CUDA op (the pure-PyTorch fallback is
slow and memory-hungry) and its smallest model is ~45 M parameters: out of reach on two CPU
cores. What decides the layer classes is global (which fabric lies over which: a fold line, the
garment's outline) with sharp boundaries, so the compact choice is the ViT's global context
plus a small U-Net-style decoder that mixes the stem's high-resolution features back in (the
SETR/"plain ViT + progressive upsampling" family, with skips), and a last refinement at half
the input resolution for the boundaries.

**One backbone, two heads.** Both tasks read the same image structure (outline, fold lines,
sleeves over the body), the paper's pipeline runs both on every extraction, and the encoder is
most of the cost: sharing it halves inference and training time here, which is what lets the
model train in ~30 min on one CPU thread. The heads only share the first upsampling stage.

**The stem.** A patch-16 ViT at 256x256 costs ~2.6 s per training step of 16 here (issue 5).
Three strided 3x3 convolutions (256 -> 32 px) followed by a 2x2 patch embedding give 16x16
tokens of a small-width ViT at a fraction of the cost, and keep fine detail for the skips
("early convolutions help transformers see better", Xiao et al., 2021).

Shapes: input ``rgb`` [B, 3, S, S] float in [0, 1] (S = ``image_px``, default 256), outputs
``heatmaps`` [B, 3, S/r, S/r] (r = ``heatmap_stride``, 4 or 2; logits; sigmoid gives the
heatmap in [0, 1]) and ``layers`` [B, 5, S/4, S/4] (logits). The input normalisation lives
in buffers, and the configuration is a plain dict, so ``torch.load(weights_only=True)``
restores a checkpoint.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
from torch import nn

from topofold_perception.types import KEYPOINT_TYPES, LAYER_CLASSES

# ImageNet statistics: a convention, not fitted here (our images are synthetic).
RGB_MEAN = (0.485, 0.456, 0.406)
RGB_STD = (0.229, 0.224, 0.225)


@dataclass(frozen=True)
class ModelConfig:
    """Sizes of :class:`PerceptionNet` (pixels at the network's input)."""

    image_px: int = 256
    stem_channels: tuple[int, int] = (32, 64)  # at S/4 (a 4x4 stride-4 patchify), S/8
    width: int = 96  # ViT token width
    depth: int = 4
    heads: int = 3
    mlp_ratio: float = 2.0
    decoder_channels: tuple[int, int] = (48, 32)  # at S/8, S/4
    # Image pixels per heatmap pixel: 4 (the heatmaps at S/4, ViTPose's two deconvolutions)
    # or 2 (a third deconvolution to S/2, fused with a stride-2 convolution of the image).
    heatmap_stride: int = 4
    stem2_channels: int = 16  # the S/2 skip's channels (heatmap_stride 2 only)
    # Residual 3x3 blocks before each head (0: none, the heads see only 1x1 convolutions
    # after the last upsampling): local context at the heads' resolution.
    head_blocks: int = 0

    def __post_init__(self) -> None:
        if self.image_px % 16 or self.image_px < 64:
            raise ValueError(f"image_px {self.image_px} must be a multiple of 16, >= 64")
        if self.width % self.heads:
            raise ValueError(f"width {self.width} must be divisible by heads {self.heads}")
        if self.depth < 1 or self.mlp_ratio <= 0:
            raise ValueError("depth must be >= 1 and mlp_ratio > 0")
        if self.head_blocks < 0:
            raise ValueError(f"head_blocks {self.head_blocks} must be >= 0")
        if self.heatmap_stride not in (2, 4):
            raise ValueError(f"heatmap_stride {self.heatmap_stride} must be 2 or 4")

    @property
    def tokens_per_side(self) -> int:
        return self.image_px // 16

    def as_dict(self) -> dict:
        return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}

    @staticmethod
    def from_dict(d: dict) -> ModelConfig:
        return ModelConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in d.items()})


def _conv_bn(cin: int, cout: int, k: int = 3, stride: int = 1) -> nn.Sequential:
    pad = k // 2 if stride == 1 or k % 2 else 0
    return nn.Sequential(nn.Conv2d(cin, cout, k, stride, pad, bias=False),
                         nn.BatchNorm2d(cout), nn.ReLU(inplace=True))


def _deconv_bn(cin: int, cout: int) -> nn.Sequential:
    """ViTPose's upsampling block: 4x4 transposed convolution, stride 2, BN, ReLU."""
    return nn.Sequential(nn.ConvTranspose2d(cin, cout, 4, 2, 1, bias=False),
                         nn.BatchNorm2d(cout), nn.ReLU(inplace=True))


class ResidualConvBlock(nn.Module):
    """x + BN(conv3x3(ReLU(BN(conv3x3(x))))): [B, C, h, w] -> same. The last BN's scale
    starts at 0, so a new block is the identity (a warm start keeps the network's function)."""

    def __init__(self, channels: int) -> None:
        super().__init__()
        self.body = nn.Sequential(_conv_bn(channels, channels),
                                  nn.Conv2d(channels, channels, 3, 1, 1, bias=False),
                                  nn.BatchNorm2d(channels))
        nn.init.zeros_(self.body[-1].weight)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.body(x)


class Block(nn.Module):
    """A pre-norm transformer block: x + MHSA(LN(x)), then x + MLP(LN(x)). [B, N, D]."""

    def __init__(self, width: int, heads: int, mlp_ratio: float) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(width)
        self.attn = nn.MultiheadAttention(width, heads, batch_first=True)
        self.norm2 = nn.LayerNorm(width)
        hidden = int(round(width * mlp_ratio))
        self.mlp = nn.Sequential(nn.Linear(width, hidden), nn.GELU(), nn.Linear(hidden, width))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = self.norm1(x)
        x = x + self.attn(h, h, h, need_weights=False)[0]
        return x + self.mlp(self.norm2(x))


class ViTEncoder(nn.Module):
    """Conv stem + 2x2 patch embedding + plain ViT. [B, 3, S, S] -> tokens [B, D, S/16, S/16]
    and the stem's features at S/4 and S/8 (for the decoder's skips)."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        c1, c2 = cfg.stem_channels
        self.stem4 = _conv_bn(3, c1, k=4, stride=4)
        self.stem8 = _conv_bn(c1, c2, stride=2)
        self.patch = nn.Conv2d(c2, cfg.width, 2, 2)
        n = cfg.tokens_per_side
        self.pos = nn.Parameter(torch.zeros(1, n * n, cfg.width))
        nn.init.trunc_normal_(self.pos, std=0.02)
        self.blocks = nn.ModuleList([Block(cfg.width, cfg.heads, cfg.mlp_ratio)
                                     for _ in range(cfg.depth)])
        self.norm = nn.LayerNorm(cfg.width)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        s4 = self.stem4(x)
        s8 = self.stem8(s4)
        t = self.patch(s8)  # [B, D, n, n]
        b, d, n, _ = t.shape
        t = t.flatten(2).transpose(1, 2) + self.pos  # [B, N, D]
        for block in self.blocks:
            t = block(t)
        t = self.norm(t).transpose(1, 2).reshape(b, d, n, n)
        return t, s4, s8


class PerceptionNet(nn.Module):
    """The shared encoder and upsampling with the keypoint heatmap head and the segmentation
    head; see the module docstring for shapes."""

    def __init__(self, cfg: ModelConfig | None = None) -> None:
        super().__init__()
        self.cfg = cfg or ModelConfig()
        c1, c2 = self.cfg.stem_channels
        d1, d2 = self.cfg.decoder_channels
        self.register_buffer("rgb_mean", torch.tensor(RGB_MEAN).view(1, 3, 1, 1))
        self.register_buffer("rgb_std", torch.tensor(RGB_STD).view(1, 3, 1, 1))
        self.encoder = ViTEncoder(self.cfg)
        # ViTPose's two deconvolutions (S/16 -> S/8 -> S/4), each fused with the stem's
        # features at its scale by a 1x1 convolution (the skips keep boundaries sharp).
        self.up1 = _deconv_bn(self.cfg.width, d1)
        self.fuse1 = _conv_bn(d1 + c2, d1, k=1)
        self.up2 = _deconv_bn(d1, d2)
        self.fuse2 = _conv_bn(d2 + c1, d2, k=1)
        if self.cfg.heatmap_stride == 2:
            # Keypoint-only refinement to S/2: localisation at 2 px instead of 4 (the layer
            # head stays at S/4; its boundaries come from the bilinear upsampling).
            self.stem2 = _conv_bn(3, self.cfg.stem2_channels, stride=2)
            self.up3 = _deconv_bn(d2, d2)
            self.fuse3 = _conv_bn(d2 + self.cfg.stem2_channels, d2, k=1)
        self.kp_blocks = nn.Sequential(*[ResidualConvBlock(d2)
                                         for _ in range(self.cfg.head_blocks)])
        self.seg_blocks = nn.Sequential(*[ResidualConvBlock(d2)
                                          for _ in range(self.cfg.head_blocks)])
        # One private 1x1 layer per task, then the outputs.
        self.kp_head = nn.Sequential(_conv_bn(d2, d2, k=1),
                                     nn.Conv2d(d2, len(KEYPOINT_TYPES), 1))
        self.seg_head = nn.Sequential(_conv_bn(d2, d2, k=1),
                                      nn.Conv2d(d2, len(LAYER_CLASSES), 1))
        # Start the heatmaps near zero (sigmoid ~0.01): most pixels are background.
        nn.init.constant_(self.kp_head[-1].bias, -4.6)

    def forward(self, rgb: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """[B, 3, S, S] in [0, 1] -> (heatmap logits [B, 3, S/r, S/r] with r =
        ``heatmap_stride``, layer logits [B, 5, S/4, S/4])."""
        x = (rgb - self.rgb_mean) / self.rgb_std
        tokens, s4, s8 = self.encoder(x)
        f8 = self.fuse1(torch.cat([self.up1(tokens), s8], 1))
        f4 = self.fuse2(torch.cat([self.up2(f8), s4], 1))
        kp = self.kp_blocks(f4)
        seg = self.seg_head(self.seg_blocks(f4))
        if self.cfg.heatmap_stride == 2:
            kp = self.fuse3(torch.cat([self.up3(kp), self.stem2(x)], 1))
        return self.kp_head(kp), seg


# Test-time augmentation: the flips (tensor dims of [B, C, H, W]) whose outputs are averaged.
TTA_FLIPS: dict[str, tuple[tuple[int, ...], ...]] = {
    "none": ((),), "flip": ((), (3,)), "flip4": ((), (3,), (2,), (2, 3))}


def predict_averaged(model: PerceptionNet, x: torch.Tensor, tta: str = "none"
                     ) -> tuple[torch.Tensor, torch.Tensor]:
    """(heatmap probabilities [B, 3, h, w], layer scores [B, 5, h', w']) of ``x`` [B, 3, S, S]
    in [0, 1], averaged over the flips of ``TTA_FLIPS[tta]``, each output flipped back (node
    types and layer classes have no left or right, and training flips images both ways). The
    layer scores are the network's logits for "none" (one pass) and the log of the averaged
    probabilities otherwise ("flip" doubles the network's time, "flip4" quadruples it); their
    argmax is the layer image either way."""
    if tta not in TTA_FLIPS:
        raise ValueError(f"test-time augmentation {tta!r}: use one of {sorted(TTA_FLIPS)}")
    flips = TTA_FLIPS[tta]
    if len(flips) == 1:
        h, logits = model(x)
        return torch.sigmoid(h), logits
    heat = layers = None
    for dims in flips:
        h, logits = model(x.flip(dims) if dims else x)
        h, p = torch.sigmoid(h), torch.softmax(logits, 1)
        if dims:
            h, p = h.flip(dims), p.flip(dims)
        heat = h if heat is None else heat + h
        layers = p if layers is None else layers + p
    return heat / len(flips), torch.log(layers / len(flips)).clamp(min=-80.0)


def parameter_count(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())


def checkpoint(model: PerceptionNet, extra: dict | None = None) -> dict:
    """A ``torch.load(weights_only=True)``-safe checkpoint: state dict + plain config."""
    return {"format": "topofold_perception/PerceptionNet", "version": 1,
            "config": model.cfg.as_dict(), "state_dict": model.state_dict(),
            "extra": dict(extra or {})}


def from_checkpoint(ckpt: dict, cfg: ModelConfig | None = None) -> PerceptionNet:
    """The network of ``ckpt``. With ``cfg`` (another configuration: a finer
    ``heatmap_stride``, a greater ``depth``): that network, with every weight ``ckpt`` has for
    it, its new modules freshly initialised (a warm start; transformer blocks beyond the
    checkpoint's depth start as the identity, so the network computes what the checkpoint
    did); a weight of another shape is an error."""
    if ckpt.get("format") != "topofold_perception/PerceptionNet":
        raise ValueError(f"not a PerceptionNet checkpoint (format {ckpt.get('format')!r})")
    stored = ModelConfig.from_dict(ckpt["config"])
    if cfg is None or cfg == stored:
        model = PerceptionNet(stored)
        model.load_state_dict(ckpt["state_dict"])
        return model.eval()
    model = PerceptionNet(cfg)
    try:
        result = model.load_state_dict(ckpt["state_dict"], strict=False)
    except RuntimeError as err:
        raise ValueError(f"the checkpoint's weights do not fit {cfg}: {err}") from err
    if result.unexpected_keys:
        raise ValueError(f"the checkpoint has weights that {cfg} lacks: "
                         f"{result.unexpected_keys[:4]}")
    with torch.no_grad():
        for block in model.encoder.blocks[stored.depth:]:
            for layer in (block.attn.out_proj, block.mlp[-1]):  # residual branches -> 0
                layer.weight.zero_()
                layer.bias.zero_()
    return model.eval()
