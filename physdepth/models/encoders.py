"""timm-backed base encoders behind one interface, and the UniDepth-style neck.

Every encoder maps an RGB image in [0, 1] of shape (B, 3, H, W) (H, W multiples of 32) to a list
of feature maps; ``encoder.channels`` and ``encoder.strides`` describe them. The first three maps
are the decoder skips at strides 4, 8, 16; the last one is the encoder output that the neck
turns into the stride-32 bottleneck (its native stride is 16 for a ViT-*/16, 32 otherwise).

* ViTs (``vit_*``, ``deit_*``) are single-scale: four intermediate token maps are taken and the
  first three are resampled DPT-style ("reassemble": 1x1 projection, then transposed
  convolution up to strides 4 / 8 / 16, or a strided convolution down).
* Hierarchical CNNs (ConvNeXt, ResNet, ...) use timm's ``features_only`` pyramid.

Weights never come from a hub: ``pretrained=False`` unless a LOCAL weight file is named, which is
loaded through timm's own adapter (classifier dropped, input channels adapted).
"""
from __future__ import annotations

import contextlib
import logging
import math
from pathlib import Path
from typing import Any

import timm
import torch
import torch.nn.functional as F
from torch import nn

from physdepth.errors import UserError

# Module names of timm's plain (single-scale) vision transformers.
_VIT_MODULES = ("timm.models.vision_transformer", "timm.models.deit")


def pad_to_multiple(x: torch.Tensor, multiple: int = 32) -> tuple[torch.Tensor, tuple[int, int]]:
    """Pad (replicate) the bottom / right of ``x`` so H and W are multiples of ``multiple``.

    Returns the padded tensor and the original (H, W), so callers can crop back.
    """
    h, w = x.shape[-2:]
    ph, pw = (-h) % multiple, (-w) % multiple
    if ph or pw:
        x = F.pad(x, (0, pw, 0, ph), mode="replicate")
    return x, (h, w)


def crop_to(x: torch.Tensor, size: tuple[int, int], scale: int = 1) -> torch.Tensor:
    """Crop a map of a padded input back to the original ``size`` seen at ``1/scale`` resolution
    (ceil, so a 100-pixel side at scale 8 keeps 13 pixels)."""
    h, w = math.ceil(size[0] / scale), math.ceil(size[1] / scale)
    return x[..., :h, :w]


def is_classifier_key(name: str, key: str) -> bool:
    """Whether ``key`` of timm model ``name``'s state dict belongs to its classifier head."""
    heads = timm.models.get_pretrained_cfg_value(name, "classifier") or ()
    heads = (heads,) if isinstance(heads, str) else tuple(heads)
    return any(key == h or key.startswith(h + ".") for h in heads)


def create_timm(name: str, weights: str | None = None, **kwargs: Any) -> nn.Module:
    """Create a timm model, random-initialised or from a LOCAL weight file.

    Args:
        name: timm model name.
        weights: path of a .safetensors / .pth state dict, or None for random weights.
        **kwargs: passed to ``timm.create_model`` (e.g. ``in_chans``, ``features_only``).

    Raises:
        UserError: unknown model name, missing weight file, or a file that does not fit.
    """
    if not timm.is_model(name):
        raise UserError(f"unknown timm model {name!r} (see timm.list_models())")
    if weights is None:
        return timm.create_model(name, pretrained=False, **kwargs)
    path = Path(weights).expanduser()
    # Checked here: timm would otherwise fall back to the hub (offline: a confusing message).
    if not path.is_file():
        raise UserError(f"{path}: weight file for {name} not found")
    try:
        with _missing_keys_log() as missing:
            model = timm.create_model(name, pretrained=True,
                                      pretrained_cfg_overlay=dict(file=str(path)), **kwargs)
    except (RuntimeError, ValueError, KeyError, OSError) as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise UserError(f"{path}: cannot load weights into {name} ({first[:200]})") from exc
    # A dropped / re-initialised classifier is expected; any other missing tensor is not.
    missing = [k for k in missing if not is_classifier_key(name, k)]
    if missing:
        raise UserError(f"{path}: not weights of {name} ({len(missing)} tensors missing, e.g. "
                        f"{', '.join(missing[:3])})")
    return model


class _MissingKeys(logging.Handler):
    """Collects the keys that timm reports missing after a (non-strict) pretrained load."""

    def __init__(self) -> None:
        super().__init__(logging.INFO)
        self.keys: list[str] = []

    def emit(self, record: logging.LogRecord) -> None:
        msg = record.getMessage()
        if msg.startswith("Missing keys ("):
            self.keys += msg[len("Missing keys ("):msg.index(")")].split(", ")


@contextlib.contextmanager
def _missing_keys_log():
    """timm loads non-strictly when the classifier is dropped and only logs missing keys, so a
    wrong file would silently leave random weights: listen to that log (quietly) instead."""
    logger = logging.getLogger("timm.models._builder")
    handler, level, propagate = _MissingKeys(), logger.level, logger.propagate
    logger.addHandler(handler)
    logger.setLevel(logging.INFO)
    logger.propagate = False
    try:
        yield handler.keys
    finally:
        logger.removeHandler(handler)
        logger.setLevel(level)
        logger.propagate = propagate


def _is_vit(name: str) -> bool:
    if not timm.is_model(name):
        raise UserError(f"unknown timm model {name!r} (see timm.list_models())")
    return timm.models.model_entrypoint(name).__module__ in _VIT_MODULES


class _Normalise(nn.Module):
    """Subtract the backbone's mean and divide by its std (buffers are not saved: they come
    from the timm pretrained config)."""

    def __init__(self, mean: tuple[float, ...], std: tuple[float, ...]) -> None:
        super().__init__()
        self.register_buffer("mean", torch.tensor(mean).view(1, -1, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(std).view(1, -1, 1, 1), persistent=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return (x - self.mean) / self.std


def _norm_stats(model: nn.Module) -> tuple[tuple[float, ...], tuple[float, ...]]:
    cfg = getattr(model, "pretrained_cfg", None) or {}
    return tuple(cfg.get("mean", (0.485, 0.456, 0.406))), tuple(cfg.get("std", (0.229, 0.224, 0.225)))


def _resample(in_stride: int, out_stride: int, channels: int) -> nn.Module:
    """Change a map's stride by a power of two (DPT reassemble): transposed conv up, conv down."""
    if out_stride == in_stride:
        return nn.Identity()
    if out_stride < in_stride:
        k = in_stride // out_stride
        return nn.ConvTranspose2d(channels, channels, kernel_size=k, stride=k)
    k = out_stride // in_stride
    return nn.Conv2d(channels, channels, kernel_size=3, stride=k, padding=1)


class ViTEncoder(nn.Module):
    """A plain ViT turned into a 4-level pyramid (strides 4, 8, 16 + the encoder output).

    Args:
        name: timm ViT name, e.g. ``vit_tiny_patch16_224`` (any input size: dynamic_img_size).
        weights: optional local weight file.
        skip_channels: channels of the reassembled stride-4, -8, -16 maps.
    """

    def __init__(self, name: str, weights: str | None = None,
                 skip_channels: tuple[int, int, int] = (64, 128, 256)) -> None:
        super().__init__()
        vit = create_timm(name, weights, num_classes=0, dynamic_img_size=True)
        depth = len(vit.blocks)
        self.indices = [max(depth * k // 4 - 1, 0) for k in (1, 2, 3, 4)]
        # The final norm and head would be unused parameters (DDP) after forward_intermediates.
        vit.prune_intermediate_layers(self.indices, prune_norm=True, prune_head=True)
        self.backbone = vit
        self.normalise = _Normalise(*_norm_stats(vit))
        patch = int(vit.patch_embed.patch_size[0])
        dim = int(vit.embed_dim)
        self.reassemble = nn.ModuleList(
            nn.Sequential(nn.Conv2d(dim, c, kernel_size=1), _resample(patch, s, c))
            for c, s in zip(skip_channels, (4, 8, 16)))
        self.channels = [*skip_channels, dim]
        self.strides = [4, 8, 16, patch]

    def forward(self, image: torch.Tensor) -> list[torch.Tensor]:
        """image (B,3,H,W) in [0,1] -> [stride-4, stride-8, stride-16 maps, encoder output]."""
        maps = self.backbone.forward_intermediates(
            self.normalise(image), indices=self.indices, output_fmt="NCHW", intermediates_only=True)
        skips = [block(m) for block, m in zip(self.reassemble, maps[:3])]
        return [*skips, maps[3]]


class HierarchicalEncoder(nn.Module):
    """A hierarchical CNN (ConvNeXt, ResNet, ...) through timm's ``features_only`` pyramid at
    strides 4, 8, 16, 32."""

    def __init__(self, name: str, weights: str | None = None) -> None:
        super().__init__()
        self.backbone = create_timm(name, weights, features_only=True)
        reductions = list(self.backbone.feature_info.reduction())
        # Keep the stride-4..32 levels (a ResNet also returns stride 2; its layers stay in use).
        self.keep = [reductions.index(s) for s in (4, 8, 16, 32) if s in reductions]
        if len(self.keep) != 4:
            raise UserError(f"encoder {name!r}: needs feature maps at strides 4, 8, 16, 32 "
                            f"(has {reductions})")
        self.normalise = _Normalise(*_norm_stats(self.backbone))
        channels = list(self.backbone.feature_info.channels())
        self.channels = [channels[i] for i in self.keep]
        self.strides = [4, 8, 16, 32]

    def forward(self, image: torch.Tensor) -> list[torch.Tensor]:
        """image (B,3,H,W) in [0,1] -> feature maps at strides 4, 8, 16, 32."""
        feats = self.backbone(self.normalise(image))
        return [feats[i] for i in self.keep]


def build_encoder(name: str, weights: str | None = None,
                  skip_channels: tuple[int, int, int] = (64, 128, 256)) -> nn.Module:
    """The encoder for a timm name: a ViT pyramid or a ``features_only`` CNN pyramid."""
    if _is_vit(name):
        return ViTEncoder(name, weights, skip_channels)
    return HierarchicalEncoder(name, weights)


class UniDepthNeck(nn.Module):
    """UniDepth-style neck: flatten the encoder output, LayerNorm, Linear to ``out_dim``, reshape
    to the token grid, then bilinear resize to the bottleneck size."""

    def __init__(self, in_dim: int, out_dim: int) -> None:
        super().__init__()
        self.norm = nn.LayerNorm(in_dim)
        self.proj = nn.Linear(in_dim, out_dim)

    def forward(self, feat: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
        """feat (B,C,h,w) -> (B,out_dim,*size)."""
        b, _, h, w = feat.shape
        tokens = self.proj(self.norm(feat.flatten(2).transpose(1, 2)))
        grid = tokens.transpose(1, 2).reshape(b, -1, h, w)
        if (h, w) != tuple(size):
            grid = F.interpolate(grid, size=size, mode="bilinear", align_corners=False)
        return grid
