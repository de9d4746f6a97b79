"""timm-backed base encoders behind one interface, and the UniDepth-style neck.

Every encoder maps an RGB image in [0, 1] of shape (B, 3, H, W) (H, W multiples of 32) to a list
of feature maps; ``encoder.channels`` and ``encoder.strides`` describe them. The first three maps
are the decoder skips at strides 4, 8, 16; the last one is the encoder output that the neck
turns into the stride-32 bottleneck (its native stride is 16 for a ViT-*/16, 32 otherwise).

* ViTs (``vit_*``, ``deit_*``) are single-scale: four intermediate token maps are taken and the
  first three are resampled DPT-style ("reassemble": 1x1 projection, then transposed
  convolution up to strides 4 / 8 / 16, or a strided convolution down).
* Hierarchical CNNs (ConvNeXt, ResNet, ...) use timm's ``features_only`` pyramid.

Weights are random (``pretrained=False``) unless a LOCAL weight file is named, or ``timm``
(:data:`HUB_WEIGHTS`, the explicit opt-in): timm's pretrained weights of that model from the
Hugging Face hub, downloaded once by huggingface_hub into its cache (``HF_HUB_CACHE`` /
``HF_HOME``) and read from there afterwards, nothing fetched under ``HF_HUB_OFFLINE=1``. Either
file is loaded through timm's own adapter (classifier dropped, input channels adapted).
"""
from __future__ import annotations

import contextlib
import logging
import math
import os
from pathlib import Path
from typing import Any

import timm
import torch
import torch.nn.functional as F
from torch import nn

from physdepth.errors import UserError

# Module names of timm's plain (single-scale) vision transformers.
_VIT_MODULES = ("timm.models.vision_transformer", "timm.models.deit")

# The value of model.encoder_weights / model.ppm_weights that asks for timm's pretrained weights
# from the Hugging Face hub (a local file named "timm" is ./timm).
HUB_WEIGHTS = "timm"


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


def _env_flag(name: str) -> bool:
    return os.environ.get(name, "").strip().upper() in {"1", "ON", "YES", "TRUE"}


def hub_offline() -> bool:
    """Whether the Hugging Face hub is off limits: ``HF_HUB_OFFLINE`` (or ``TRANSFORMERS_OFFLINE``)
    read now, as well as at huggingface_hub's import (it reads the variable only then)."""
    from huggingface_hub import constants
    return _env_flag("HF_HUB_OFFLINE") or _env_flag("TRANSFORMERS_OFFLINE") or bool(constants.HF_HUB_OFFLINE)


def hub_cache_dir() -> Path:
    """The Hugging Face hub cache, resolved now as huggingface_hub resolves it at import:
    ``HF_HUB_CACHE``, else ``HUGGINGFACE_HUB_CACHE``, else ``HF_HOME``/hub, else
    ``XDG_CACHE_HOME``/huggingface/hub, else ~/.cache/huggingface/hub."""
    env = os.environ
    folder = env.get("HF_HUB_CACHE") or env.get("HUGGINGFACE_HUB_CACHE")
    if not folder:
        home = env.get("HF_HOME") or os.path.join(
            env.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache"), "huggingface")
        folder = os.path.join(home, "hub")
    return Path(os.path.expandvars(os.path.expanduser(folder)))


def hub_weights_file(name: str, option: str = "model.encoder_weights") -> Path:
    """The local path of timm's pretrained weights of ``name`` (``resnet18``, or with a tag:
    ``resnet18.a1_in1k``) in the Hugging Face cache, downloaded there first if missing.

    The repository is the one timm's pretrained config names (``timm/resnet18.a1_in1k``); only
    its safetensors file is used (no pickle from the network). With ``HF_HUB_OFFLINE=1`` only the
    cache is read. ``option`` names the config key in messages.

    Raises:
        UserError: timm has no hub weights for ``name``; not cached and the hub is offline or
            unreachable (one line naming the local-file alternative); any other hub error.
    """
    if not timm.is_model(name):
        raise UserError(f"unknown timm model {name!r} (see timm.list_models())")
    local = f"give a local file: {option}=PATH.safetensors"
    cfg = timm.models.get_pretrained_cfg(name)
    if cfg is None or not cfg.hf_hub_id:
        raise UserError(f"{option}=timm: timm has no Hugging Face hub weights for {name}; {local}")
    repo, _, revision = cfg.hf_hub_id.partition("@")
    filename = cfg.hf_hub_filename or "model.safetensors"
    if not filename.endswith(".safetensors"):
        raise UserError(f"{option}=timm: the hub weights of {name} ({repo}/{filename}) are not a "
                        f"safetensors file; {local}")
    from huggingface_hub import hf_hub_download
    from huggingface_hub.errors import LocalEntryNotFoundError, OfflineModeIsEnabled
    cache, offline = hub_cache_dir(), hub_offline()
    try:
        path = hf_hub_download(repo, filename, revision=revision or None, cache_dir=str(cache),
                               local_files_only=offline, library_name="timm",
                               library_version=timm.__version__)
    except (LocalEntryNotFoundError, OfflineModeIsEnabled):
        state = "offline (HF_HUB_OFFLINE=1)" if offline else "unreachable"
        raise UserError(f"{option}=timm: the pretrained weights of {name} ({repo}) are not in the "
                        f"Hugging Face cache ({cache}) and the hub is {state}; download them once "
                        f"with network, or {local}") from None
    except Exception as exc:  # noqa: BLE001 - hub / HTTP errors of many types: one line each
        first = (str(exc).strip().splitlines() or [type(exc).__name__])[0]
        raise UserError(f"{option}=timm: cannot get the pretrained weights of {name} ({repo}/"
                        f"{filename}) from the Hugging Face hub ({first[:160]}); {local}") from None
    return Path(path)


def fetch_hub_weights(model_cfg: Any) -> list[Path]:
    """Fetch now (or find in the cache) the hub weights that a ``ModelConfig`` asks for with
    ``model.encoder_weights=timm`` / ``model.ppm_weights=timm``, so that a command refuses
    before it writes anything. Returns the local files."""
    # The shipped host (model.host=resnet18) is named by its timm model.
    wanted = [(model_cfg.host or model_cfg.encoder, "model.encoder_weights", model_cfg.encoder_weights),
              (model_cfg.ppm_encoder, "model.ppm_weights", model_cfg.ppm_weights if model_cfg.use_ppm else None)]
    return [hub_weights_file(name, option) for name, option, value in wanted if value == HUB_WEIGHTS]


def create_timm(name: str, weights: str | None = None, *, option: str = "model.encoder_weights",
                channels: list[int] | None = None, **kwargs: Any) -> nn.Module:
    """Create a timm model, random-initialised, from a LOCAL weight file, or from timm's hub
    weights (``weights="timm"``, see :func:`hub_weights_file`).

    Args:
        name: timm model name.
        weights: path of a .safetensors / .pth state dict, ``"timm"``, or None for random weights.
        option: the config key that named ``weights`` (for messages).
        channels: the RGB indices the model's input holds when ``in_chans`` < 3 (the PPM's
            channel set): a 3-channel stem is adapted to exactly those channels.
        **kwargs: passed to ``timm.create_model`` (e.g. ``in_chans``, ``features_only``).

    Raises:
        UserError: unknown model name, missing weight file, or a file that does not fit.
    """
    if not timm.is_model(name):
        raise UserError(f"unknown timm model {name!r} (see timm.list_models())")
    if weights is None:
        return timm.create_model(name, pretrained=False, **kwargs)
    if weights == HUB_WEIGHTS:
        path = hub_weights_file(name, option)
        label = f"{option}=timm ({path})"
    else:
        path = Path(weights).expanduser()
        label = str(path)
        # Checked here: timm would otherwise fall back to the hub (offline: a confusing message).
        if not path.is_file():
            raise UserError(f"{path}: weight file for {name} not found")
    try:
        with _missing_keys_log() as missing:
            model = timm.create_model(name, pretrained=True,
                                      pretrained_cfg_overlay=dict(file=str(path)), **kwargs)
    except (RuntimeError, ValueError, KeyError, OSError) as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise UserError(f"{label}: cannot load weights into {name} ({first[:200]})") from exc
    # A dropped / re-initialised classifier is expected; any other missing tensor is not.
    missing = [k for k in missing if not is_classifier_key(name, k)]
    if missing:
        raise UserError(f"{label}: not weights of {name} ({len(missing)} tensors missing, e.g. "
                        f"{', '.join(missing[:3])})")
    _stem_to_channels(model, name, path, channels)
    return model


def _stem_to_channels(model: nn.Module, name: str, path: Path, channels: list[int] | None) -> None:
    """timm adapts a 3-channel stem to one input channel by summing its kernels (right for any
    single channel) and to two by keeping the first two kernels, R and G, times 1.5: for the
    sets R+B and G+B give the stem the kernels of the channels its input holds, times 1.5."""
    if channels is None or len(channels) != 2 or list(channels) == [0, 1]:
        return
    convs = timm.models.get_pretrained_cfg_value(name, "first_conv") or ()
    state = None
    for conv in (convs,) if isinstance(convs, str) else convs:
        for module_name in (conv, conv.replace(".", "_", 1)):     # features_only flattens stem.0
            try:
                module = model.get_submodule(module_name)
            except AttributeError:
                continue
            state = timm.models.load_state_dict(str(path)) if state is None else state
            source = state.get(f"{conv}.weight")
            if source is not None and source.dim() == 4 and source.shape[1] == 3:
                with torch.no_grad():
                    module.weight.copy_(source[:, list(channels)] * (3 / len(channels)))
            break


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
