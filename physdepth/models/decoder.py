"""Self-attention bottleneck block and the multi-scale upsampling depth decoder.

The decoder follows Monodepth2's layout (per stage: conv3x3 + ELU, nearest upsample x2,
concatenate skips, conv3x3 + ELU) and accepts *extra* skip features by channel concatenation at
any of the strides 2..32 — the Physical Prior Module's stage-2/3/4 maps enter at 8, 16, 32.
With no extra features it is the base MDE decoder alone.
"""
from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from physdepth.constants import MAX_DEPTH
from physdepth.errors import UserError
from physdepth.rng import init_seeding, sub_seeded


def depth_range_constants(min_depth: float, max_depth: float) -> tuple[float, float]:
    """alpha, beta of depth = 1 / (alpha * sigmoid(x) + beta): alpha = 1/min_depth,
    beta = 1/max_depth (the paper's alpha = 10, beta = 0.0125 for 0.1 m and 80 m), so depth lies
    in (1/(alpha+beta), 1/beta] = (0.0999, 80] m."""
    if not 0 < min_depth < max_depth:
        raise UserError(f"depth range: need 0 < min_depth < max_depth, got {min_depth}, {max_depth}")
    return 1.0 / min_depth, 1.0 / max_depth


def logits_to_depth(x: torch.Tensor, min_depth: float = 0.1,
                    max_depth: float = MAX_DEPTH) -> tuple[torch.Tensor, torch.Tensor]:
    """Map raw decoder outputs to (depth, disparity) with disparity = alpha*sigmoid(x) + beta."""
    alpha, beta = depth_range_constants(min_depth, max_depth)
    disp = alpha * torch.sigmoid(x) + beta
    return 1.0 / disp, disp


def init_depth_head(head: nn.Conv2d, depth: float | None, min_depth: float, max_depth: float) -> None:
    """Set a disparity head's bias so the untrained network predicts about ``depth`` metres
    everywhere (None: PyTorch's default, sigmoid(0), about 2 x min_depth = 0.2 m).

    Why: velocity supervision makes the pose translations metric (~1 m a frame when driving);
    from a 0.2 m start the photometric term instead pulls them down to centimetres to match, and
    the depth sits on its floor for hundreds of steps (BENCHMARKS.md, training recipe)."""
    if depth is None:
        return
    if not min_depth < depth < max_depth:
        raise UserError(f"init_depth={depth}: must lie inside the depth range ({min_depth}, {max_depth})")
    alpha, beta = depth_range_constants(min_depth, max_depth)
    p = (1.0 / depth - beta) / alpha
    with torch.no_grad():
        head.bias.fill_(math.log(p / (1.0 - p)))


class AttentionBlock(nn.Module):
    """Pre-norm transformer block (multi-head self-attention + MLP, both residual) over the
    pixels of a feature map, using ``F.scaled_dot_product_attention``."""

    def __init__(self, dim: int, heads: int = 4, mlp_ratio: float = 2.0) -> None:
        super().__init__()
        if heads < 1 or dim % heads:
            raise UserError(f"attention_heads={heads}: must divide the neck width {dim}")
        self.heads = heads
        self.norm1 = nn.LayerNorm(dim)
        self.qkv = nn.Linear(dim, 3 * dim)
        self.proj = nn.Linear(dim, dim)
        self.norm2 = nn.LayerNorm(dim)
        hidden = int(dim * mlp_ratio)
        self.mlp = nn.Sequential(nn.Linear(dim, hidden), nn.GELU(), nn.Linear(hidden, dim))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x (B,C,h,w) -> (B,C,h,w)."""
        b, c, h, w = x.shape
        t = x.flatten(2).transpose(1, 2)                        # (B, N, C)
        q, k, v = self.qkv(self.norm1(t)).view(b, -1, 3, self.heads, c // self.heads).unbind(2)
        a = F.scaled_dot_product_attention(q.transpose(1, 2), k.transpose(1, 2), v.transpose(1, 2))
        t = t + self.proj(a.transpose(1, 2).reshape(b, -1, c))
        t = t + self.mlp(self.norm2(t))
        return t.transpose(1, 2).reshape(b, c, h, w)


DECODER_BLOCKS = ("conv", "dw")


def _conv(cin: int, cout: int, block: str = "conv") -> nn.Sequential:
    """conv3x3 + ELU, or (``block="dw"``) its depthwise-separable form: a 1x1 then a depthwise
    3x3 (about 1/9 + 1/cout of the work; the stride-1 and -2 stages dominate the decoder's).
    The full convolution is the Sequential's first module either way, so the zero start of the
    PPM input channels (below) addresses the same weight."""
    # Replicate padding: Monodepth2 pads by reflection to avoid border artefacts; replicate does
    # the same job and also works on 1-pixel-wide bottlenecks.
    if block == "dw":
        return nn.Sequential(nn.Conv2d(cin, cout, 1),
                             nn.Conv2d(cout, cout, 3, padding=1, padding_mode="replicate", groups=cout),
                             nn.ELU())
    return nn.Sequential(nn.Conv2d(cin, cout, 3, padding=1, padding_mode="replicate"), nn.ELU())


def _fused_conv(cin: int, extra: int, cout: int, block: str, part: str) -> nn.Sequential:
    """:func:`_conv` taking ``cin`` base channels followed by ``extra`` fused (PPM) channels,
    whose weights start at zero (see DepthDecoder).

    Built inside a :func:`physdepth.rng.seeded` block (a training run), the layer draws from
    its own stream ``decoder.<part>`` and its base channels are drawn exactly as the base
    model's layer (same shape, same stream): a decoder with and without the PPM starts from
    bit-identical base weights, so the rows of an ablation differ only by the PPM. The zero
    columns are appended without a draw. Outside one, the layer is drawn whole from the global
    RNG, as it always was."""
    if init_seeding() is None:
        layer = _conv(cin + extra, cout, block)
        if extra:
            with torch.no_grad():
                layer[0].weight[:, -extra:] = 0
        return layer
    with sub_seeded(part):
        layer = _conv(cin, cout, block)
    if extra:
        first = layer[0]
        zeros = first.weight.new_zeros(first.weight.shape[0], extra, *first.weight.shape[2:])
        first.weight = nn.Parameter(torch.cat([first.weight.detach(), zeros], 1))
        first.in_channels = cin + extra
    return layer


class DepthDecoder(nn.Module):
    """Upsampling decoder with depth outputs at ``num_scales`` scales.

    Stage i (i = 4 .. 0) takes the map at stride 2^(i+1) to stride 2^i. Maps at stride 32 (the
    bottleneck and any extra stride-32 features) are concatenated before stage 4; skips at
    stride 2^i after stage i's upsampling.

    Args:
        in_channels: bottleneck channels (stride 32).
        skip_channels: {stride: channels} of the encoder skips (e.g. {4: 64, 8: 128, 16: 256}).
        extra_channels: {stride: channels} of extra features (the PPM's {8:…, 16:…, 32:…}),
            empty for the base model.
        channels: per-stage widths for strides 1, 2, 4, 8, 16 (Monodepth2: 16, 32, 64, 128, 256).
        num_scales: depth outputs at strides 1 .. 2^(num_scales-1).
        block: "conv" (Monodepth2's 3x3 convolutions) or "dw" (1x1 then depthwise 3x3).
    """

    def __init__(self, in_channels: int, skip_channels: dict[int, int],
                 extra_channels: dict[int, int] | None = None,
                 channels: list[int] | tuple[int, ...] = (16, 32, 64, 128, 256),
                 num_scales: int = 4, min_depth: float = 0.1, max_depth: float = MAX_DEPTH,
                 block: str = "conv") -> None:
        super().__init__()
        if block not in DECODER_BLOCKS:
            raise UserError(f"decoder_block={block!r}: must be one of {', '.join(DECODER_BLOCKS)}")
        extra_channels = dict(extra_channels or {})
        if len(channels) != 5 or min(channels) < 1:
            raise UserError(f"decoder_channels={list(channels)}: need 5 positive widths")
        if not 1 <= num_scales <= 5:
            raise UserError(f"num_scales={num_scales}: must be 1..5")
        for stride in [*skip_channels, *extra_channels]:
            if stride not in (2, 4, 8, 16, 32):
                raise UserError(f"decoder skip at stride {stride}: must be one of 2, 4, 8, 16, 32")
        self.num_scales = num_scales
        depth_range_constants(min_depth, max_depth)          # validates the range early
        self.min_depth, self.max_depth = min_depth, max_depth
        # Extra (PPM) features come last in each concatenation and start with zero weight: the
        # untrained model with the PPM predicts exactly what the base model does, so the fusion
        # cannot knock the young depth onto its floor or ceiling; the weights grow as training
        # finds the features useful (as the plug-in's widened host convolutions do).
        cin = in_channels + skip_channels.get(32, 0)
        self.up_convs = nn.ModuleList()
        self.merge_convs = nn.ModuleList()
        for n, i in enumerate(range(4, -1, -1)):
            stride = 2 ** i
            self.up_convs.append(_fused_conv(cin, extra_channels.get(32, 0) if n == 0 else 0,
                                             channels[i], block, f"up_convs.{n}"))
            self.merge_convs.append(_fused_conv(channels[i] + skip_channels.get(stride, 0),
                                                extra_channels.get(stride, 0), channels[i], block,
                                                f"merge_convs.{n}"))
            cin = channels[i]
        heads = []
        for i in range(num_scales):
            with sub_seeded(f"heads.{i}"):
                heads.append(nn.Conv2d(channels[i], 1, 3, padding=1, padding_mode="replicate"))
        self.heads = nn.ModuleList(heads)

    def forward(self, bottleneck: torch.Tensor, skips: dict[int, torch.Tensor],
                extra: dict[int, torch.Tensor] | None = None
                ) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
        """Returns (depths, disparities), lists over scales, full resolution (stride 1) first."""
        extra = extra or {}

        def gather(stride: int) -> list[torch.Tensor]:
            return [f[stride] for f in (skips, extra) if stride in f]

        x = torch.cat([bottleneck, *gather(32)], 1)
        depths: list[torch.Tensor] = []
        disps: list[torch.Tensor] = []
        for n, i in enumerate(range(4, -1, -1)):
            x = F.interpolate(self.up_convs[n](x), scale_factor=2.0, mode="nearest")
            x = self.merge_convs[n](torch.cat([x, *gather(2 ** i)], 1))
            if i < self.num_scales:
                depth, disp = logits_to_depth(self.heads[i](x), self.min_depth, self.max_depth)
                depths.insert(0, depth)
                disps.insert(0, disp)
        return depths, disps
