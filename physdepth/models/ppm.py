"""Physical Prior Module (paper Sec. "PPM"): a ConvNeXt on the red channel.

It returns the stage-2/3/4 feature maps (strides 8, 16, 32) that are concatenated into the depth
decoder, and, at input resolution, the three inputs of the RCA loss:

* f(R) = clamp(R + r, eps, 1): a residual on the red channel whose last convolution is
  zero-initialised, so f(R) = R exactly at initialisation (the paper's identity start). With
  ``input_mode="r"`` f(R) is the raw R (clamped to [eps, 1] so that ln f(R) stays finite).
* mu > 0 (softplus + eps) and lambda: per-pixel maps from the same head ("pixel", default), one
  learnable scalar each ("global"), or constants ("fixed", no parameters).

The module does not compute the RCA depth d_R itself: the loss module owns its forms.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from physdepth.errors import UserError
from physdepth.models.encoders import create_timm, crop_to, pad_to_multiple

CHANNEL_SETS = ("R", "G", "B", "RG", "RB", "GB", "RGB")
MU_LAMBDA_MODES = ("pixel", "global", "fixed")
INPUT_MODES = ("fr", "r")
_RGB_INDEX = {"R": 0, "G": 1, "B": 2}
_IMAGENET_MEAN = (0.485, 0.456, 0.406)
_IMAGENET_STD = (0.229, 0.224, 0.225)

F_EPS = 1e-3     # lower bound of f(R): ln f(R) >= -6.9, never -inf
MU_EPS = 1e-4    # lower bound of mu: 1/mu stays finite


def channel_indices(channels: str, what: str = "ppm_channels") -> list[int]:
    """RGB indices of a channel set such as "R" or "RG"; refuses unknown sets."""
    if channels not in CHANNEL_SETS:
        raise UserError(f"{what}={channels!r}: must be one of {', '.join(CHANNEL_SETS)}")
    return [_RGB_INDEX[c] for c in channels]


@dataclass
class PPMOutput:
    """What the PPM returns; maps at input resolution are (B,1,H,W) unless noted."""

    features: list[torch.Tensor]   # stage-2/3/4 maps, strides 8, 16, 32 (of the padded input)
    red: torch.Tensor              # (B,C,H,W) the selected input channels
    f_r: torch.Tensor              # f(R) in [F_EPS, 1]
    mu: torch.Tensor               # attenuation coefficient, > 0
    lam: torch.Tensor              # lambda of I0 = exp(g*lambda - 1)


def _softplus_inverse(y: float) -> float:
    return y + math.log(-math.expm1(-y))        # log(exp(y) - 1), stable for small and large y


class _Head(nn.Module):
    """Light head: stride-8 features -> stride 4, fused with the (average-pooled) input channels,
    -> ``n_out`` maps, bilinearly upsampled to input resolution. Working at stride 4 keeps the head
    cheap; full-resolution detail of f(R) comes from R itself (f(R) = R + r). The last conv is
    zero-initialised; its bias holds the initial values."""

    def __init__(self, feat_channels: int, in_channels: int, bias: list[float],
                 width: int = 32) -> None:
        super().__init__()
        self.reduce = nn.Sequential(nn.Conv2d(feat_channels, width, 3, padding=1), nn.ELU())
        self.fuse = nn.Sequential(nn.Conv2d(width + in_channels, width, 3, padding=1), nn.ELU())
        self.out = nn.Conv2d(width, len(bias), 3, padding=1)
        nn.init.zeros_(self.out.weight)
        with torch.no_grad():
            self.out.bias.copy_(torch.tensor(bias))

    def forward(self, feat8: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        h = F.interpolate(self.reduce(feat8), scale_factor=2.0, mode="bilinear", align_corners=False)
        h = self.fuse(torch.cat([h, F.avg_pool2d(x, 4)], 1))
        return F.interpolate(self.out(h), size=x.shape[-2:], mode="bilinear", align_corners=False)


class PhysicalPriorModule(nn.Module):
    """ConvNeXt on selected colour channels (red by default) -> decoder features + f(R), mu, lam.

    Args:
        encoder: timm ConvNeXt name (``convnext_atto``, ``convnext_tiny``, ...).
        weights: local weight file for the ConvNeXt (RGB weights adapt to fewer channels:
            timm sums the stem kernels for one channel), or None.
        channels: input channel set, one of R, G, B, RG, RB, GB, RGB.
        input_mode: "fr" (learned f(R), identity at init) or "r" (raw R).
        mu_lambda: "pixel", "global" or "fixed".
        fixed_mu, fixed_lambda: the fixed values, and the initial values of the other modes.
    """

    def __init__(self, encoder: str = "convnext_atto", weights: str | None = None,
                 channels: str = "R", input_mode: str = "fr", mu_lambda: str = "pixel",
                 fixed_mu: float = 0.05, fixed_lambda: float = 1.0) -> None:
        super().__init__()
        self.index = channel_indices(channels)
        if input_mode not in INPUT_MODES:
            raise UserError(f"ppm_input={input_mode!r}: must be one of {', '.join(INPUT_MODES)}")
        if mu_lambda not in MU_LAMBDA_MODES:
            raise UserError(f"mu_lambda={mu_lambda!r}: must be one of {', '.join(MU_LAMBDA_MODES)}")
        if not fixed_mu > MU_EPS:
            raise UserError(f"fixed_mu={fixed_mu}: must be > {MU_EPS}")
        self.channels, self.input_mode, self.mu_lambda = channels, input_mode, mu_lambda
        self.backbone = create_timm(encoder, weights, features_only=True, out_indices=(1, 2, 3),
                                    in_chans=len(self.index))
        if list(self.backbone.feature_info.reduction()) != [8, 16, 32]:
            raise UserError(f"ppm_encoder={encoder!r}: stages 2-4 must be at strides 8, 16, 32")
        # channels_last makes timm's ConvNeXt (1x1-conv MLPs, depthwise 7x7) ~20 % faster on CPU.
        self.backbone.to(memory_format=torch.channels_last)
        self.feature_channels = list(self.backbone.feature_info.channels())
        self.feature_strides = [8, 16, 32]
        self.register_buffer("mean", torch.tensor([_IMAGENET_MEAN[i] for i in self.index])
                             .view(1, -1, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor([_IMAGENET_STD[i] for i in self.index])
                             .view(1, -1, 1, 1), persistent=False)
        mu_raw = _softplus_inverse(fixed_mu - MU_EPS)
        # Only parameters that every forward uses exist (DDP without find_unused_parameters).
        bias = ([0.0] if input_mode == "fr" else []) + ([mu_raw, fixed_lambda]
                                                         if mu_lambda == "pixel" else [])
        self.head = _Head(self.feature_channels[0], len(self.index), bias) if bias else None
        if mu_lambda == "global":
            self.mu_raw = nn.Parameter(torch.tensor(mu_raw))
            self.lam = nn.Parameter(torch.tensor(float(fixed_lambda)))
        elif mu_lambda == "fixed":
            self.register_buffer("mu_fixed", torch.tensor(float(fixed_mu)))
            self.register_buffer("lam_fixed", torch.tensor(float(fixed_lambda)))

    @classmethod
    def from_config(cls, cfg: object) -> "PhysicalPriorModule":
        """Build from a ``physdepth.config.ModelConfig``."""
        return cls(encoder=cfg.ppm_encoder, weights=cfg.ppm_weights, channels=cfg.ppm_channels,
                   input_mode=cfg.ppm_input, mu_lambda=cfg.mu_lambda, fixed_mu=cfg.fixed_mu,
                   fixed_lambda=cfg.fixed_lambda)

    def select(self, image: torch.Tensor) -> torch.Tensor:
        """The PPM input channels of an RGB image (B,3,H,W) -> (B,C,H,W)."""
        return image[:, self.index] if self.index != [0, 1, 2] else image

    def forward(self, image: torch.Tensor) -> PPMOutput:
        """image (B,3,H,W) RGB in [0,1] (any size: padded to a multiple of 32 and cropped back).

        Returns a PPMOutput (maps cropped to the input size; features of the padded input).
        """
        padded, size = pad_to_multiple(image, 32)
        red = self.select(padded)
        x = ((red - self.mean) / self.std).contiguous(memory_format=torch.channels_last)
        features = [f.contiguous() for f in self.backbone(x)]
        raw = self.head(features[0], red) if self.head is not None else None
        r = red.mean(1, keepdim=True)                 # one radiance value for multi-channel sets
        if self.input_mode == "fr":
            r = r + raw[:, :1]
        f_r = r.clamp(F_EPS, 1.0)
        shape = (image.shape[0], 1, *padded.shape[-2:])
        if self.mu_lambda == "pixel":
            mu = F.softplus(raw[:, -2:-1]) + MU_EPS
            lam = raw[:, -1:]
        elif self.mu_lambda == "global":
            mu = (F.softplus(self.mu_raw) + MU_EPS).expand(shape)
            lam = self.lam.expand(shape)
        else:
            mu, lam = self.mu_fixed.expand(shape), self.lam_fixed.expand(shape)
        return PPMOutput(features=features, red=crop_to(red, size), f_r=crop_to(f_r, size),
                         mu=crop_to(mu, size), lam=crop_to(lam, size))
