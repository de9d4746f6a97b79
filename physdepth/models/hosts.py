"""Host depth models the Physical Prior Module plugs into.

``Monodepth2ResNet18`` is the classic self-supervised baseline: a ResNet-18 pyramid encoder
(timm ``resnet18``, ``features_only``: strides 2, 4, 8, 16, 32 with 64, 64, 128, 256, 512
channels) and Monodepth2's depth decoder (widths 16, 32, 64, 128, 256; per stage a 3x3 conv + ELU,
nearest upsampling x2, concatenation of the encoder skip, a 3x3 conv + ELU; reflection padding;
sigmoid disparity heads at 4 scales). Disparity logits map to depth with the project's convention
(``physdepth.models.decoder.logits_to_depth``: depth = 1 / (alpha*sigmoid + beta)).

It implements the *fusion* protocol of ``physdepth.models.plugin.FusionHost``: ``encode`` / ``decode``
with optional extra skip features keyed by stride, ``extra_skip_strides`` and
``enable_extra_skips``. Extra features are concatenated after the map (and encoder skip) of their
stride, so enabling them widens the first convolution of the stage that consumes that stride.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from physdepth.constants import MAX_DEPTH
from physdepth.errors import UserError
from physdepth.models.decoder import depth_range_constants, logits_to_depth
from physdepth.models.encoders import create_timm, crop_to, pad_to_multiple
from physdepth.models.output import DepthOutput
from physdepth.models.ppm import channel_indices

RESNET_STRIDES = (2, 4, 8, 16, 32)
RESNET18_CHANNELS = (64, 64, 128, 256, 512)
MONODEPTH2_DECODER = (16, 32, 64, 128, 256)    # widths at strides 1, 2, 4, 8, 16
_IMAGENET_MEAN = (0.485, 0.456, 0.406)
_IMAGENET_STD = (0.229, 0.224, 0.225)


class Conv3x3(nn.Module):
    """3x3 convolution with reflection padding (Monodepth2), replicate on maps 1 pixel thin
    (reflection needs 2), so tiny inputs still run."""

    def __init__(self, cin: int, cout: int) -> None:
        super().__init__()
        self.conv = nn.Conv2d(cin, cout, 3)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        mode = "reflect" if min(x.shape[-2:]) > 1 else "replicate"
        return self.conv(F.pad(x, (1, 1, 1, 1), mode=mode))


class ConvBlock(nn.Module):
    """Conv3x3 + ELU (Monodepth2's ConvBlock)."""

    def __init__(self, cin: int, cout: int) -> None:
        super().__init__()
        self.conv = Conv3x3(cin, cout)
        self.act = nn.ELU(inplace=True)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.act(self.conv(x))


def widen_input(conv: nn.Conv2d, base: int, extra: int) -> nn.Conv2d:
    """A copy of ``conv`` that takes ``base + extra`` input channels: the weights of the first
    ``base`` inputs are kept, those of the ``extra`` new inputs are zero, so the layer computes
    exactly what it did before until training moves them (a trained host keeps its output)."""
    new = nn.Conv2d(base + extra, conv.out_channels, conv.kernel_size, conv.stride, conv.padding,
                    conv.dilation, conv.groups, conv.bias is not None, conv.padding_mode)
    new = new.to(device=conv.weight.device, dtype=conv.weight.dtype)
    with torch.no_grad():
        new.weight.zero_()
        new.weight[:, :base] = conv.weight[:, :base]
        if conv.bias is not None:
            new.bias.copy_(conv.bias)
    return new


class Monodepth2Decoder(nn.Module):
    """Monodepth2's depth decoder over a 5-level pyramid (strides 2..32), with optional extra skip
    features at any of the strides 2, 4, 8, 16, 32.

    Stage i (4 .. 0) maps stride 2^(i+1) to 2^i: ``upconv0[i]`` (ConvBlock), nearest x2,
    concatenation ``[x, encoder skip at 2^i (i > 0), extra at 2^i]``, ``upconv1[i]`` (ConvBlock).
    Extra stride-32 features are concatenated to the bottleneck before ``upconv0[4]``.

    Args:
        enc_channels: channels of the 5 encoder maps (strides 2, 4, 8, 16, 32).
        extra_channels: {stride: channels} of extra features, or None.
        channels: widths at strides 1, 2, 4, 8, 16.
        num_scales: disparity heads at strides 1 .. 2^(num_scales-1).
        min_depth, max_depth: the depth range of ``logits_to_depth``.
    """

    def __init__(self, enc_channels: tuple[int, ...] = RESNET18_CHANNELS,
                 extra_channels: dict[int, int] | None = None,
                 channels: tuple[int, ...] = MONODEPTH2_DECODER, num_scales: int = 4,
                 min_depth: float = 0.1, max_depth: float = MAX_DEPTH) -> None:
        super().__init__()
        if len(enc_channels) != 5 or len(channels) != 5:
            raise UserError(f"Monodepth2 decoder: need 5 encoder and 5 decoder widths, got "
                            f"{list(enc_channels)} and {list(channels)}")
        if not 1 <= num_scales <= 4:
            raise UserError(f"num_scales={num_scales}: the Monodepth2 decoder has 1..4 scales")
        depth_range_constants(min_depth, max_depth)
        self.min_depth, self.max_depth, self.num_scales = min_depth, max_depth, num_scales
        self.enc_channels, self.channels = tuple(enc_channels), tuple(channels)
        self.upconv0 = nn.ModuleList()
        self.upconv1 = nn.ModuleList()
        for i in range(5):
            cin = enc_channels[-1] if i == 4 else channels[i + 1]
            self.upconv0.append(ConvBlock(cin, channels[i]))
            skip = enc_channels[i - 1] if i > 0 else 0
            self.upconv1.append(ConvBlock(channels[i] + skip, channels[i]))
        self.dispconv = nn.ModuleList(Conv3x3(channels[s], 1) for s in range(num_scales))
        self.extra_channels: dict[int, int] = {}
        if extra_channels:
            self.enable_extra_skips(extra_channels)

    def _consumer(self, stride: int) -> tuple[ConvBlock, int]:
        """The ConvBlock whose input takes the extra map of ``stride`` and its base in-channels."""
        if stride == 32:
            return self.upconv0[4], self.enc_channels[-1]
        i = stride.bit_length() - 1
        return self.upconv1[i], self.channels[i] + self.enc_channels[i - 1]

    def enable_extra_skips(self, channels: dict[int, int]) -> None:
        """Accept extra features of ``channels[stride]`` channels at each given stride from now on
        (replaces any earlier setting). The widened convolutions keep their weights for the
        original inputs; the new inputs start at zero weight, so the output is unchanged."""
        for stride, ch in channels.items():
            if stride not in RESNET_STRIDES:
                raise UserError(f"extra skip at stride {stride}: must be one of "
                                f"{', '.join(map(str, RESNET_STRIDES))}")
            if not isinstance(ch, int) or ch < 1:
                raise UserError(f"extra skip at stride {stride}: channels must be a positive "
                                f"integer, got {ch!r}")
        for stride in set(self.extra_channels) | set(channels):
            block, base = self._consumer(stride)
            block.conv.conv = widen_input(block.conv.conv, base, channels.get(stride, 0))
        self.extra_channels = dict(channels)

    def _check_extra(self, extra: dict[int, torch.Tensor]) -> None:
        if set(extra) != set(self.extra_channels):
            raise UserError(f"decoder: extra skip features given at strides {sorted(extra)} but "
                            f"enabled at {sorted(self.extra_channels)} (see enable_extra_skips)")
        for stride, f in extra.items():
            if f.shape[1] != self.extra_channels[stride]:
                raise UserError(f"decoder: extra skip at stride {stride} has {f.shape[1]} channels, "
                                f"enabled with {self.extra_channels[stride]}")

    def forward(self, features: list[torch.Tensor], extra: dict[int, torch.Tensor] | None = None
                ) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
        """features: the 5 encoder maps (strides 2..32); extra: {stride: map}.
        Returns (depths, disparities), lists over scales, full resolution first."""
        extra = extra or {}
        self._check_extra(extra)
        if len(features) != 5:
            raise UserError(f"decoder: expected 5 encoder maps (strides 2..32), got {len(features)}")
        x = torch.cat([features[-1], *([extra[32]] if 32 in extra else [])], 1)
        depths: list[torch.Tensor] = []
        disps: list[torch.Tensor] = []
        for i in range(4, -1, -1):
            x = F.interpolate(self.upconv0[i](x), scale_factor=2.0, mode="nearest")
            parts = [x] + ([features[i - 1]] if i > 0 else []) + \
                ([extra[2 ** i]] if 2 ** i in extra else [])
            x = self.upconv1[i](torch.cat(parts, 1))
            if i < self.num_scales:
                depth, disp = logits_to_depth(self.dispconv[i](x), self.min_depth, self.max_depth)
                depths.insert(0, depth)
                disps.insert(0, disp)
        return depths, disps


class Monodepth2ResNet18(nn.Module):
    """Monodepth2-style ResNet-18 depth network; a fusion host for ``physdepth.models.plugin``.

    Args:
        min_depth, max_depth: depth range (depth = 1 / (alpha*sigmoid + beta)).
        num_scales: depth outputs at strides 1 .. 2^(num_scales-1) (1..4).
        pretrained_weights: LOCAL timm/torchvision ``resnet18`` state dict (.safetensors/.pth),
            ``"timm"`` (timm's ImageNet weights from the Hugging Face hub, downloaded once into
            its cache), or None for random weights.
        extra_channels: {stride: channels} of extra skip features the decoder accepts from the
            start (the same as calling :meth:`enable_extra_skips` later).
        input_channels: the channels the encoder sees ("RGB", or "R", "G", "RG", ...: the others
            zeroed before normalisation, as the native model's ``model.input_channels``).

    ``forward(image)`` pads H, W to a multiple of 32 (replicate) and crops the outputs back;
    ``encode`` / ``decode`` expect already padded images (the plug-in pads).
    """

    extra_skip_strides: tuple[int, ...] = RESNET_STRIDES

    def __init__(self, min_depth: float = 0.1, max_depth: float = MAX_DEPTH, num_scales: int = 4,
                 pretrained_weights: str | None = None,
                 extra_channels: dict[int, int] | None = None, input_channels: str = "RGB") -> None:
        super().__init__()
        self.min_depth, self.max_depth = min_depth, max_depth
        self.input_channels = input_channels
        keep = torch.zeros(1, 3, 1, 1)
        keep[:, channel_indices(input_channels, "input_channels")] = 1.0
        self.register_buffer("input_mask", keep, persistent=False)
        self.encoder = create_timm("resnet18", pretrained_weights, features_only=True)
        info = self.encoder.feature_info
        if tuple(info.reduction()) != RESNET_STRIDES or tuple(info.channels()) != RESNET18_CHANNELS:
            raise UserError(f"resnet18 features: unexpected strides {info.reduction()} / channels "
                            f"{info.channels()}")
        self.decoder = Monodepth2Decoder(RESNET18_CHANNELS, extra_channels, MONODEPTH2_DECODER,
                                         num_scales, min_depth, max_depth)
        self.register_buffer("mean", torch.tensor(_IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(_IMAGENET_STD).view(1, 3, 1, 1), persistent=False)

    @property
    def extra_skip_channels(self) -> dict[int, int]:
        """{stride: channels} of the extra skips the decoder currently accepts."""
        return dict(self.decoder.extra_channels)

    def enable_extra_skips(self, channels: dict[int, int]) -> None:
        """Make ``decode`` accept extra features {stride: channels}; see
        :meth:`Monodepth2Decoder.enable_extra_skips` (output unchanged until trained)."""
        self.decoder.enable_extra_skips(channels)

    def encode(self, image: torch.Tensor) -> list[torch.Tensor]:
        """image (B,3,H,W) RGB in [0,1], H, W multiples of 32 -> 5 maps at strides 2..32."""
        if image.shape[-2] % 32 or image.shape[-1] % 32:
            raise UserError(f"Monodepth2ResNet18.encode: H, W must be multiples of 32, got "
                            f"{tuple(image.shape[-2:])} (forward() pads for you)")
        if self.input_channels != "RGB":
            image = image * self.input_mask
        return list(self.encoder((image - self.mean) / self.std))

    def decode(self, features: list[torch.Tensor], extra: dict[int, torch.Tensor] | None = None
               ) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
        """Encoder maps (+ extra skips by stride) -> (depths, disparities), full resolution first."""
        return self.decoder(features, extra)

    def forward(self, image: torch.Tensor) -> DepthOutput:
        """image (B,3,H,W) RGB in [0,1], any size -> DepthOutput (PPM fields None). With extra
        skips enabled, use the plug-in (it supplies them); the host alone has none to give."""
        if image.dim() != 4 or image.shape[1] != 3:
            raise UserError(f"model input: expected RGB images (B,3,H,W), got {tuple(image.shape)}")
        padded, size = pad_to_multiple(image, 32)
        depths, disps = self.decode(self.encode(padded))
        depths = [crop_to(d, size, 2 ** i) for i, d in enumerate(depths)]
        disps = [crop_to(d, size, 2 ** i) for i, d in enumerate(disps)]
        return DepthOutput(depth=depths[0], depths=depths, disparities=disps)


HOSTS = {"resnet18": Monodepth2ResNet18}


def build_host(name: str, min_depth: float = 0.1, max_depth: float = MAX_DEPTH, num_scales: int = 4,
               weights: str | None = None, input_channels: str = "RGB") -> nn.Module:
    """A shipped host model by name (``resnet18``); unknown names -> UserError."""
    if name not in HOSTS:
        raise UserError(f"model.host={name!r}: unknown host (known: {', '.join(HOSTS)})")
    return HOSTS[name](min_depth=min_depth, max_depth=max_depth, num_scales=num_scales,
                       pretrained_weights=weights, input_channels=input_channels)
