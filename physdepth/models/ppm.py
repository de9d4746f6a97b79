"""Physical Prior Module (paper Sec. "PPM"): a ConvNeXt on the red channel.

It returns the stage-2/3/4 feature maps (strides 8, 16, 32) that are concatenated into the depth
decoder, and, at input resolution, the three inputs of the RCA loss:

* f(R), "a linearised, denoised representation of the scene's radiance". ``fr_head="trunk"``
  (default, the paper: "f(R) represents the feature from the last layer of PPM", which "requires
  an up-sampling layer"): f(R) = clamp(R + r, eps, 1) with r from the ConvNeXt's last stage
  (stride 32) upsampled to input resolution, with a skip from stride 8. Its gradient reaches the
  trunk, so the RCA term trains the ConvNeXt and through it changes the features the decoder
  fuses, even with d_ES detached (from the first step on: the zero-initialised last conv passes
  no gradient upstream at the exact start). ``fr_head="local"`` (the "strict radiance" ablation):
  f(R) = clamp(R^γ + r_local, eps, 1) with one learnable global γ (a tone curve, 1 at init) and a
  residual from two 3×3 convolutions on R alone — a 5×5-pixel receptive field, no path to the
  trunk, so detached RCA cannot change the depth. ``fr_head="wide"`` (the old option): r from a
  head on the stride-8 ConvNeXt features. All residuals start at zero: f(R) = R at init. With
  ``input_mode="r"`` f(R) is the raw R (clamped to [eps, 1] so that ln f(R) stays finite).
* μ > 0 (softplus + eps) and λ, each ``fixed`` (a constant), ``global`` (one learnable scalar,
  the paper's main text) or ``pixel`` (a map from the wide head, the supplement's reading — with
  a per-pixel λ, d_R can equal any depth and the RCA term constrains nothing).

Identifiability (why "learnt vs fixed μ" can make no difference): with global μ, λ and f(R)'s
residual at zero, d_R = (gλ − 1 − γ·ln R)/μ. Only γ/μ (the tone curve over the attenuation)
shapes d_R; (gλ − 1)/μ is one additive constant, so g only rescales λ (any g is matched by
λ' = λ·g/g'), and a fixed μ is matched by γ and λ scaled with it. Under median scaling even the
overall 1/μ scale drops out. Only a non-zero residual (local detail, or the trunk's scene
context) makes more than γ/μ and one offset identifiable.

``rca_outputs=False`` builds the features alone (the +PPM row without the RCA term), so no
parameter is left without a gradient. The module does not compute d_R: the loss module owns its
forms.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from physdepth.errors import UserError
from physdepth.models.encoders import create_timm, crop_to, pad_to_multiple
from physdepth.rng import sub_seeded

CHANNEL_SETS = ("R", "G", "B", "RG", "RB", "GB", "RGB")
PARAM_MODES = ("fixed", "global", "pixel")
INPUT_MODES = ("fr", "r")
FR_HEADS = ("trunk", "local", "wide")
RESOLUTIONS = ("full", "half")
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
    """What the PPM returns; maps at input resolution are (B,1,H,W) unless noted. Without RCA
    outputs (``rca_outputs=False``) only ``features`` and ``red`` are set."""

    features: list[torch.Tensor]          # stage-2/3/4 maps, strides 8, 16, 32 (of the padded input)
    red: torch.Tensor                     # (B,C,H,W) the selected input channels
    f_r: torch.Tensor | None = None       # f(R) in [F_EPS, 1]
    mu: torch.Tensor | None = None        # attenuation coefficient, > 0
    lam: torch.Tensor | None = None       # lambda of I0 = exp(g*lambda - 1)


def _softplus_inverse(y: float) -> float:
    return y + math.log(-math.expm1(-y))        # log(exp(y) - 1), stable for small and large y


class _WideHead(nn.Module):
    """Stride-8 features -> stride 4, fused with the (average-pooled) input channels, -> ``n_out``
    maps, bilinearly upsampled to input resolution. Its receptive field is the whole image. The
    last conv is zero-initialised; its bias holds the initial values."""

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


class _TrunkHead(nn.Module):
    """f(R)'s residual from the ConvNeXt's last stage (stride 32), with a skip from stride 8,
    bilinearly upsampled to input resolution (the paper's "up-sampling layer"). The last conv is
    zero-initialised: f(R) = R at init."""

    def __init__(self, channels8: int, channels32: int, width: int = 32) -> None:
        super().__init__()
        self.deep = nn.Sequential(nn.Conv2d(channels32, width, 1), nn.ELU())
        self.skip = nn.Sequential(nn.Conv2d(channels8, width, 1), nn.ELU())
        self.fuse = nn.Sequential(nn.Conv2d(2 * width, width, 3, padding=1), nn.ELU())
        self.out = nn.Conv2d(width, 1, 3, padding=1)
        nn.init.zeros_(self.out.weight)
        nn.init.zeros_(self.out.bias)

    def forward(self, feat8: torch.Tensor, feat32: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
        deep = F.interpolate(self.deep(feat32), size=feat8.shape[-2:], mode="bilinear", align_corners=False)
        h = self.fuse(torch.cat([deep, self.skip(feat8)], 1))
        return F.interpolate(self.out(h), size=size, mode="bilinear", align_corners=False)


class LocalRadiance(nn.Module):
    """f(R) = clamp(R^γ + r, eps, 1): a global learnable tone curve (γ = 1 at init) and a
    denoising residual r from two 3×3 convolutions on R (5×5 receptive field, zero at init).
    No path reaches it from beyond 2 pixels, so on a constant image f(R) is constant."""

    def __init__(self, width: int = 8) -> None:
        super().__init__()
        self.gamma_raw = nn.Parameter(torch.tensor(_softplus_inverse(1.0)))
        self.residual = nn.Sequential(nn.Conv2d(1, width, 3, padding=1), nn.ELU(),
                                      nn.Conv2d(width, 1, 3, padding=1))
        nn.init.zeros_(self.residual[-1].weight)
        nn.init.zeros_(self.residual[-1].bias)

    @property
    def gamma(self) -> torch.Tensor:
        return F.softplus(self.gamma_raw)

    def forward(self, r: torch.Tensor) -> torch.Tensor:
        toned = r.clamp(F_EPS, 1.0) ** self.gamma
        # Replicate padding: a zero border would read as a dark frame edge.
        return toned + self.residual(F.pad(r, (2, 2, 2, 2), mode="replicate"))[..., 2:-2, 2:-2]


class _Scalar(nn.Module):
    """One learnable global value, expanded to a map."""

    def __init__(self, value: float) -> None:
        super().__init__()
        self.value = nn.Parameter(torch.tensor(float(value)))


class PhysicalPriorModule(nn.Module):
    """ConvNeXt on selected colour channels (red by default) -> decoder features + f(R), mu, lam.

    Args:
        encoder: timm ConvNeXt name (``convnext_atto``, ``convnext_tiny``, ...).
        weights: local weight file for the ConvNeXt, ``"timm"`` (timm's pretrained weights from
            the Hugging Face hub, cached), or None. RGB weights adapt to fewer channels: timm
            sums the stem kernels for one channel; two channels get their own two kernels
            x 1.5 (``create_timm(channels=...)``).
        channels: input channel set, one of R, G, B, RG, RB, GB, RGB.
        input_mode: "fr" (learned f(R), identity at init) or "r" (raw R).
        fr_head: "trunk" (residual from the last stage, upsampled; the paper), "local" (tone
            curve + 5×5 residual, no path to the trunk) or "wide" (head on stride-8 features).
        mu_mode, lambda_mode: "fixed", "global" or "pixel", each on its own.
        fixed_mu, fixed_lambda: the fixed values, and the initial values of the other modes.
        rca_outputs: False builds the features only (no f(R), mu, lam, no parameters for them).
        resolution: "full" (the paper: the ConvNeXt's stages 2-4 on the full-size red channel)
            or "half" (stages 1-3 on the red channel average-pooled 2x2: the same strides 8, 16,
            32 of the image, about a fifth of the work; f(R) stays at full resolution).
    """

    def __init__(self, encoder: str = "convnext_atto", weights: str | None = None,
                 channels: str = "R", input_mode: str = "fr", fr_head: str = "trunk",
                 mu_mode: str = "global", lambda_mode: str = "global",
                 fixed_mu: float = 0.05, fixed_lambda: float = 1.0, rca_outputs: bool = True,
                 resolution: str = "full") -> None:
        super().__init__()
        self.index = channel_indices(channels)
        for what, value, known in (("ppm_input", input_mode, INPUT_MODES), ("fr_head", fr_head, FR_HEADS),
                                   ("mu_mode", mu_mode, PARAM_MODES), ("lambda_mode", lambda_mode, PARAM_MODES),
                                   ("ppm_resolution", resolution, RESOLUTIONS)):
            if value not in known:
                raise UserError(f"{what}={value!r}: must be one of {', '.join(known)}")
        if not fixed_mu > MU_EPS:
            raise UserError(f"fixed_mu={fixed_mu}: must be > {MU_EPS}")
        self.channels, self.input_mode, self.fr_head = channels, input_mode, fr_head
        self.mu_mode, self.lambda_mode, self.rca_outputs = mu_mode, lambda_mode, rca_outputs
        self.resolution = resolution
        self.input_stride = 2 if resolution == "half" else 1
        stages = (0, 1, 2) if resolution == "half" else (1, 2, 3)
        # Each part from its own stream in a seeded build (physdepth.rng): a wide head or not
        # leaves the backbone and the f(R) residual as they are.
        with sub_seeded("backbone"):
            self.backbone = create_timm(encoder, weights, option="model.ppm_weights",
                                        channels=self.index, features_only=True,
                                        out_indices=stages, in_chans=len(self.index))
        strides = [s * self.input_stride for s in self.backbone.feature_info.reduction()]
        if strides != [8, 16, 32]:
            raise UserError(f"ppm_encoder={encoder!r} at {resolution} resolution: its stages "
                            f"{stages[0] + 1}-{stages[-1] + 1} must reach image strides 8, 16, 32 (got {strides})")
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
        self.local = None
        self.head = None
        self.trunk = None
        self.mu_scalar = self.lam_scalar = None
        self.register_buffer("mu_fixed", torch.tensor(float(fixed_mu)))
        self.register_buffer("lam_fixed", torch.tensor(float(fixed_lambda)))
        if not rca_outputs:
            return
        wide_fr = input_mode == "fr" and fr_head == "wide"
        bias = (([0.0] if wide_fr else []) + ([mu_raw] if mu_mode == "pixel" else [])
                + ([float(fixed_lambda)] if lambda_mode == "pixel" else []))
        if bias:
            with sub_seeded("head"):
                self.head = _WideHead(self.feature_channels[0], len(self.index), bias)
        if input_mode == "fr" and fr_head == "local":
            with sub_seeded("local"):
                self.local = LocalRadiance()
        if input_mode == "fr" and fr_head == "trunk":
            with sub_seeded("trunk"):
                self.trunk = _TrunkHead(self.feature_channels[0], self.feature_channels[2])
        if mu_mode == "global":
            self.mu_scalar = _Scalar(mu_raw)
        if lambda_mode == "global":
            self.lam_scalar = _Scalar(fixed_lambda)

    @classmethod
    def from_config(cls, cfg: object, rca_outputs: bool = True) -> "PhysicalPriorModule":
        """Build from a ``physdepth.config.ModelConfig``."""
        return cls(encoder=cfg.ppm_encoder, weights=cfg.ppm_weights, channels=cfg.ppm_channels,
                   input_mode=cfg.ppm_input, fr_head=cfg.fr_head, mu_mode=cfg.mu_mode,
                   lambda_mode=cfg.lambda_mode, fixed_mu=cfg.fixed_mu,
                   fixed_lambda=cfg.fixed_lambda, rca_outputs=rca_outputs,
                   resolution=cfg.ppm_resolution)

    def physics_parameters(self) -> list[nn.Parameter]:
        """The global scalars of the RCA model (μ, λ, the tone curve's γ), which the trainer
        gives their own learning rate."""
        out = [m.value for m in (self.mu_scalar, self.lam_scalar) if m is not None]
        return out + ([self.local.gamma_raw] if self.local is not None else [])

    def has_rca_parameters(self) -> bool:
        """Whether anything in f(R), μ or λ can learn (with raw R and fixed μ, λ nothing can)."""
        return any(m is not None for m in (self.local, self.head, self.trunk, self.mu_scalar,
                                           self.lam_scalar))

    def select(self, image: torch.Tensor) -> torch.Tensor:
        """The PPM input channels of an RGB image (B,3,H,W) -> (B,C,H,W)."""
        return image[:, self.index] if self.index != [0, 1, 2] else image

    def _map(self, mode: str, scalar: _Scalar | None, fixed: torch.Tensor, head_out: torch.Tensor | None,
             shape: tuple[int, ...], softplus: bool) -> torch.Tensor:
        if mode == "pixel":
            value = head_out
        elif mode == "global":
            value = scalar.value.expand(shape)
        else:
            return fixed.expand(shape)
        return F.softplus(value) + MU_EPS if softplus else value

    def forward(self, image: torch.Tensor) -> PPMOutput:
        """image (B,3,H,W) RGB in [0,1] (any size: padded to a multiple of 32 and cropped back).

        Returns a PPMOutput (maps cropped to the input size; features of the padded input).
        """
        padded, size = pad_to_multiple(image, 32)
        red = self.select(padded)
        x = (red - self.mean) / self.std
        if self.input_stride > 1:
            x = F.avg_pool2d(x, self.input_stride)
        x = x.contiguous(memory_format=torch.channels_last)
        features = [f.contiguous() for f in self.backbone(x)]
        if not self.rca_outputs:
            return PPMOutput(features=features, red=crop_to(red, size))
        raw = self.head(features[0], red) if self.head is not None else None
        r = red.mean(1, keepdim=True)                 # one radiance value for multi-channel sets
        if self.local is not None:
            r = self.local(r)
        elif self.trunk is not None:
            r = r + self.trunk(features[0], features[2], tuple(padded.shape[-2:]))
        elif self.input_mode == "fr":
            r = r + raw[:, :1]
        f_r = r.clamp(F_EPS, 1.0)
        shape = (image.shape[0], 1, *padded.shape[-2:])
        n_lam = 1 if self.lambda_mode == "pixel" else 0
        mu_map = raw[:, raw.shape[1] - 1 - n_lam:raw.shape[1] - n_lam] if self.mu_mode == "pixel" else None
        lam_map = raw[:, -1:] if n_lam else None
        mu = self._map(self.mu_mode, self.mu_scalar, self.mu_fixed, mu_map, shape, softplus=True)
        lam = self._map(self.lambda_mode, self.lam_scalar, self.lam_fixed, lam_map, shape, softplus=False)
        return PPMOutput(features=features, red=crop_to(red, size), f_r=crop_to(f_r, size),
                         mu=crop_to(mu, size), lam=crop_to(lam, size))
