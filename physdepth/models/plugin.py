"""Plug the Physical Prior Module and its losses into an existing depth model.

Two ways, both returning a model that the trainer and ``compute_losses`` treat exactly like
``PhysDepth`` (``model(image) -> DepthOutput`` with ``d_r``, ``f_r``, ``mu``, ``lam`` filled,
``model.pose(target, sources)``, attributes ``rca_form`` / ``rca_g``):

* :class:`FusionPlugin` — the paper's way. The host exposes its encoder and a decoder that takes
  extra skip features (protocol :class:`FusionHost`); the PPM's stage-2/3/4 maps (strides 8, 16,
  32) are concatenated into the host decoder.
* :class:`RefinePlugin` — the host is a black box image -> depth. A light head at stride 8 fuses
  the host's log-disparity with the PPM features and predicts a residual on log-depth, zero at
  initialisation, so the plugged model starts as the host exactly.

:func:`build_plugged` builds either (or the host alone, ``use_ppm=false``) from a run config.

DDP: every parameter of the depth path is used by every ``forward``; the pose net only by
``pose``; a frozen host has ``requires_grad=False`` (DDP skips it).
"""
from __future__ import annotations

import math
from typing import Any, Callable, Protocol, runtime_checkable

import torch
import torch.nn.functional as F
from torch import nn

from physdepth.constants import MAX_DEPTH, RCA_G, STRIDE
from physdepth.errors import UserError
from physdepth.models.decoder import init_depth_head
from physdepth.models.encoders import crop_to, pad_to_multiple
from physdepth.models.hosts import build_host
from physdepth.models.output import DepthOutput, attach_physics
from physdepth.models.pose import PoseNet
from physdepth.models.ppm import PhysicalPriorModule
from physdepth.rng import seeded

MODES = ("fusion", "refine")


@runtime_checkable
class FusionHost(Protocol):
    """What a host must offer for :class:`FusionPlugin`.

    * ``extra_skip_strides``: the strides at which ``decode`` can take extra features (must
      include the PPM's 8, 16, 32).
    * ``encode(image)``: image (B,3,H,W) RGB in [0,1], H, W multiples of 32 -> list of feature
      maps (whatever the host's decoder wants; the plug-in only passes them on).
    * ``decode(features, extra)``: the encoder maps plus ``extra`` = {stride: (B,C_s,H/s,W/s)} ->
      ``(depths, disparities)``, lists over scales (scale i at stride 2^i, full resolution first;
      depth in metres, disparity = 1/depth). A single depth tensor or a list of depths is also
      accepted.

    The decoder must know the extra channel counts before its weights exist. Either the host has
    ``enable_extra_skips(channels: dict[int, int])`` (the plug-in calls it once with the PPM's
    {stride: channels}; it should widen the first convolution that consumes each stride, ideally
    with zero weights for the new inputs so a trained host keeps its output), or the host was
    built with them and reports them as ``extra_skip_channels: dict[int, int]`` (checked).
    Optional: ``min_depth`` / ``max_depth`` attributes (else 0.1 / 80 m).
    """

    extra_skip_strides: tuple[int, ...]

    def encode(self, image: torch.Tensor) -> list[torch.Tensor]: ...

    def decode(self, features: list[torch.Tensor], extra: dict[int, torch.Tensor] | None = None
               ) -> Any: ...


def _check_image(image: torch.Tensor) -> None:
    if image.dim() != 4 or image.shape[1] != 3:
        raise UserError(f"model input: expected RGB images (B,3,H,W), got {tuple(image.shape)}")


def _depth_range(host: Any, min_depth: float | None, max_depth: float | None) -> tuple[float, float]:
    lo = min_depth if min_depth is not None else float(getattr(host, "min_depth", 0.1))
    hi = max_depth if max_depth is not None else float(getattr(host, "max_depth", MAX_DEPTH))
    if not 0 < lo < hi:
        raise UserError(f"plug-in depth range: need 0 < min_depth < max_depth, got {lo}, {hi}")
    return lo, hi


def pyramid(depth: torch.Tensor, num_scales: int) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
    """(depths, disparities) at strides 1 .. 2^(num_scales-1) from one full-resolution depth:
    disparity is area-averaged (sizes ceil(H/2^i), as PhysDepth's outputs)."""
    size = depth.shape[-2:]
    disp = 1.0 / depth
    disps = [disp]
    for i in range(1, num_scales):
        s = (math.ceil(size[0] / 2 ** i), math.ceil(size[1] / 2 ** i))
        disps.append(F.adaptive_avg_pool2d(disp, s))
    # Scale 0 is the input itself (1/(1/d) is not always d in floating point).
    return [depth] + [1.0 / d for d in disps[1:]], disps


def _as_scales(result: Any, what: str) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
    """Normalise a host result (DepthOutput, (depths, disps), list of depths, depth tensor)."""
    if isinstance(result, DepthOutput):
        depths = result.depths or [result.depth]
        return list(depths), list(result.disparities) or [1.0 / d for d in depths]
    if isinstance(result, torch.Tensor):
        result = [result]
    if isinstance(result, tuple) and len(result) == 2 and isinstance(result[0], (list, tuple)):
        depths, disps = list(result[0]), list(result[1])
    elif isinstance(result, (list, tuple)) and all(isinstance(t, torch.Tensor) for t in result):
        depths = list(result)
        disps = [1.0 / d for d in depths]
    else:
        raise UserError(f"{what}: expected depth (B,1,H,W), a list of depths, (depths, "
                        f"disparities) or a DepthOutput, got {type(result).__name__}")
    if not depths or any(d.dim() != 4 or d.shape[1] != 1 for d in depths):
        raise UserError(f"{what}: depth maps must be (B,1,H,W), got "
                        f"{[tuple(d.shape) for d in depths]}")
    return depths, disps


def _crop_scales(maps: list[torch.Tensor], padded: tuple[int, int],
                 size: tuple[int, int]) -> list[torch.Tensor]:
    """Crop each scale of a padded input back to the input size (its stride from its shape)."""
    return [crop_to(m, size, max(1, round(padded[0] / m.shape[-2]))) for m in maps]


class _PhysicalOutputs(nn.Module):
    """Shared part of both plug-ins: PPM + pose net, the RCA depth and the pose call."""

    def __init__(self, ppm: PhysicalPriorModule | None, pose_net: nn.Module | None,
                 min_depth: float, max_depth: float, rca_form: str = "exp", rca_g: float = RCA_G) -> None:
        super().__init__()
        self.ppm = ppm if ppm is not None else PhysicalPriorModule()
        self.pose_net = pose_net if pose_net is not None else PoseNet()
        self.min_depth, self.max_depth = min_depth, max_depth
        self.rca_form, self.rca_g = rca_form, rca_g

    def _fill_ppm(self, out: DepthOutput, ppm: Any, image: torch.Tensor) -> DepthOutput:
        return attach_physics(out, ppm, image, self.ppm.index, self.rca_form, self.rca_g,
                              self.max_depth)

    def pose(self, target: torch.Tensor,
             sources: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """target (B,3,H,W), sources (B,S,3,H,W) -> (axisangle (B,S,3), translation (B,S,3))."""
        return self.pose_net(target, sources)


class FusionPlugin(_PhysicalOutputs):
    """A fusion host (:class:`FusionHost`) with the PPM's features concatenated into its decoder.

    Args:
        host: the host model (an ``nn.Module`` satisfying :class:`FusionHost`); trained with it.
        ppm: the Physical Prior Module (default: ``PhysicalPriorModule()``, ConvNeXt-atto on R).
        pose_net: the pose network (default: ``PoseNet()``).
        extra_channels: {stride: channels} to announce to the host; default the PPM's
            ``{8: c2, 16: c3, 32: c4}``. Every PPM stride must be present (each PPM stage must
            reach the decoder, else its parameters would get no gradient under DDP).
        min_depth, max_depth: depth range (default: the host's attributes, else 0.1 / 80 m).
    """

    def __init__(self, host: nn.Module, ppm: PhysicalPriorModule | None = None,
                 pose_net: nn.Module | None = None, extra_channels: dict[int, int] | None = None,
                 min_depth: float | None = None, max_depth: float | None = None,
                 rca_form: str = "exp", rca_g: float = RCA_G) -> None:
        if not isinstance(host, nn.Module) or not isinstance(host, FusionHost):
            raise UserError(f"FusionPlugin: host {type(host).__name__} must be an nn.Module with "
                            "encode(), decode(features, extra) and extra_skip_strides "
                            "(physdepth.models.plugin.FusionHost); use RefinePlugin for a black box")
        super().__init__(ppm, pose_net, *_depth_range(host, min_depth, max_depth), rca_form, rca_g)
        self.host = host
        self.extra_channels = self._announce(extra_channels)

    def _announce(self, extra_channels: dict[int, int] | None) -> dict[int, int]:
        ppm_channels = dict(zip(self.ppm.feature_strides, self.ppm.feature_channels))
        wanted = dict(extra_channels) if extra_channels is not None else ppm_channels
        if wanted != ppm_channels:
            raise UserError(f"FusionPlugin: extra_channels {wanted} must match the PPM's features "
                            f"{ppm_channels}")
        missing = sorted(set(wanted) - set(self.host.extra_skip_strides))
        if missing:
            raise UserError(f"FusionPlugin: host {type(self.host).__name__} takes extra skips at "
                            f"strides {list(self.host.extra_skip_strides)}, not {missing}")
        if hasattr(self.host, "enable_extra_skips"):
            self.host.enable_extra_skips(dict(wanted))
        else:
            built = getattr(self.host, "extra_skip_channels", None)
            if built is not None and dict(built) != wanted:
                raise UserError(f"FusionPlugin: host was built for extra skips {dict(built)}, "
                                f"the PPM gives {wanted}")
        return wanted

    def forward(self, image: torch.Tensor) -> DepthOutput:
        """image (B,3,H,W) RGB in [0,1], any size -> DepthOutput with the PPM maps and d_r."""
        _check_image(image)
        padded, size = pad_to_multiple(image, STRIDE)
        features = self.host.encode(padded)
        ppm = self.ppm(padded)
        extra = dict(zip(self.ppm.feature_strides, ppm.features))
        depths, disps = _as_scales(self.host.decode(features, extra), "host.decode")
        psize = tuple(padded.shape[-2:])
        depths, disps = _crop_scales(depths, psize, size), _crop_scales(disps, psize, size)
        return self._fill_ppm(DepthOutput(depth=depths[0], depths=depths, disparities=disps),
                              ppm, image)


class RefineHead(nn.Module):
    """Light refinement head at stride 8: the PPM maps (1x1-reduced, upsampled to stride 8,
    summed) and the host's log-disparity (area-pooled; per-image centred, and absolute /
    ln(max_depth)) -> two 3x3 conv + ELU -> a residual on log-depth (last conv zero-initialised).

    The residual is bounded, r = R·tanh(raw/R) with R = ln(max_depth/min_depth) (the whole
    range), so exp(r) stays finite; tanh(0) = 0 keeps the identity start exact.
    """

    def __init__(self, feature_channels: list[int], min_depth: float, max_depth: float,
                 width: int = 32, stride: int = 8) -> None:
        super().__init__()
        self.stride = stride
        self.log_max = math.log(max_depth)
        self.bound = math.log(max_depth / min_depth)
        self.reduce = nn.ModuleList(nn.Conv2d(c, width, 1) for c in feature_channels)
        self.fuse = nn.Sequential(nn.Conv2d(width + 2, width, 3, padding=1), nn.ELU(inplace=True),
                                  nn.Conv2d(width, width, 3, padding=1), nn.ELU(inplace=True))
        self.out = nn.Conv2d(width, 1, 3, padding=1)
        nn.init.zeros_(self.out.weight)
        nn.init.zeros_(self.out.bias)

    def forward(self, features: list[torch.Tensor], depth: torch.Tensor) -> torch.Tensor:
        """features: PPM maps; depth (B,1,H,W) host depth (H, W multiples of ``stride``) ->
        residual r (B,1,H,W) on log-depth."""
        small = (depth.shape[-2] // self.stride, depth.shape[-1] // self.stride)
        log_disp = F.adaptive_avg_pool2d(-torch.log(depth.clamp(min=1e-6)), small)
        centred = log_disp - log_disp.mean((2, 3), keepdim=True)
        fused = sum(F.interpolate(conv(f), size=small, mode="bilinear", align_corners=False)
                    for conv, f in zip(self.reduce, features))
        raw = self.out(self.fuse(torch.cat([fused, centred, log_disp / self.log_max], 1)))
        r = self.bound * torch.tanh(raw / self.bound)
        return F.interpolate(r, size=depth.shape[-2:], mode="bilinear", align_corners=False)


class RefinePlugin(_PhysicalOutputs):
    """A black-box host image -> depth, refined by a PPM-fed head: depth = host · exp(r).

    Args:
        host: ``nn.Module`` or any callable image (B,3,H,W) in [0,1] -> depth (B,1,H,W) metres
            (or a DepthOutput / anything with ``.depth``). Resized to the input size if needed.
        ppm: the Physical Prior Module (default ``PhysicalPriorModule()``).
        pose_net: the pose network (default ``PoseNet()``).
        train_host: train an ``nn.Module`` host together with the plug-in. With False, or with a
            plain function, the host runs under ``no_grad`` (its parameters frozen, kept in eval
            mode) and only the plug-in trains. A trained host must use all its parameters for
            the depth it returns (DDP; e.g. build a multi-scale host with one scale).
        min_depth, max_depth: depth range (default: the host's attributes, else 0.1 / 80 m).
        num_scales: the refined depth is returned at this many scales (downsampled) for the
            multi-scale losses.
        width: channels of the refinement head.
    """

    def __init__(self, host: Callable[[torch.Tensor], Any] | nn.Module,
                 ppm: PhysicalPriorModule | None = None, pose_net: nn.Module | None = None,
                 train_host: bool = True, min_depth: float | None = None,
                 max_depth: float | None = None, num_scales: int = 4, width: int = 32,
                 rca_form: str = "exp", rca_g: float = RCA_G) -> None:
        if not callable(host):
            raise UserError(f"RefinePlugin: host must be a callable image -> depth, got "
                            f"{type(host).__name__}")
        if not 1 <= num_scales <= 5:
            raise UserError(f"num_scales={num_scales}: must be 1..5")
        super().__init__(ppm, pose_net, *_depth_range(host, min_depth, max_depth), rca_form, rca_g)
        self.num_scales = num_scales
        self.host_trainable = bool(train_host) and isinstance(host, nn.Module)
        if isinstance(host, nn.Module):
            self.host = host
            if not self.host_trainable:
                host.requires_grad_(False)
                host.eval()
        else:
            self._host_fn = host            # not a module: no parameters, not in state_dict
        self.head = RefineHead(self.ppm.feature_channels, self.min_depth, self.max_depth, width)

    def train(self, mode: bool = True) -> "RefinePlugin":
        """As nn.Module.train, but a frozen host stays in eval mode (its BatchNorm statistics
        must not drift while it is not trained)."""
        super().train(mode)
        if isinstance(getattr(self, "host", None), nn.Module) and not self.host_trainable:
            self.host.eval()
        return self

    def host_depth(self, image: torch.Tensor) -> torch.Tensor:
        """The host's depth (B,1,H,W) for ``image``, at the input size."""
        fn = self.host if isinstance(getattr(self, "host", None), nn.Module) else self._host_fn
        if self.host_trainable:
            result = fn(image)
        else:
            with torch.no_grad():
                result = fn(image)
        depth = getattr(result, "depth", result)
        if not isinstance(depth, torch.Tensor) or depth.dim() != 4 or depth.shape[1] != 1 \
                or depth.shape[0] != image.shape[0]:
            got = tuple(depth.shape) if isinstance(depth, torch.Tensor) else type(depth).__name__
            raise UserError(f"RefinePlugin: host must return depth ({image.shape[0]},1,H,W), "
                            f"got {got}")
        if depth.shape[-2:] != image.shape[-2:]:
            depth = F.interpolate(depth, size=image.shape[-2:], mode="bilinear", align_corners=False)
        return depth.to(image.dtype)

    def forward(self, image: torch.Tensor) -> DepthOutput:
        """image (B,3,H,W) RGB in [0,1], any size -> DepthOutput: refined depth at
        ``num_scales`` scales, the PPM maps and d_r. At initialisation depth == host depth."""
        _check_image(image)
        host = self.host_depth(image)
        padded, size = pad_to_multiple(image, STRIDE)
        host_padded, _ = pad_to_multiple(host, STRIDE)
        ppm = self.ppm(padded)
        r = crop_to(self.head(ppm.features, host_padded), size)
        # Multiplying by exp(r) (not exp(log d + r)) keeps d exact where r == 0.
        depths, disps = pyramid(host * torch.exp(r), self.num_scales)
        return self._fill_ppm(DepthOutput(depth=depths[0], depths=depths, disparities=disps),
                              ppm, image)


class HostModel(nn.Module):
    """A host alone (no PPM), with the plug-ins' interface: ``forward -> DepthOutput`` (PPM
    fields None) and ``pose`` — the "host alone" row of the plug-in comparison.

    Args:
        host: ``nn.Module`` image -> depth / (depths, disparities) / DepthOutput.
        pose_net: the pose network (default ``PoseNet()``).
        num_scales: scales built by downsampling when the host returns one depth map.
    """

    def __init__(self, host: nn.Module, pose_net: nn.Module | None = None,
                 num_scales: int = 4) -> None:
        super().__init__()
        self.host = host
        self.pose_net = pose_net if pose_net is not None else PoseNet()
        self.num_scales = num_scales
        self.min_depth, self.max_depth = _depth_range(host, None, None)
        self.rca_form: str = "exp"
        self.rca_g: float = RCA_G

    def forward(self, image: torch.Tensor) -> DepthOutput:
        """image (B,3,H,W) RGB in [0,1] -> DepthOutput of the host."""
        _check_image(image)
        result = self.host(image)
        if isinstance(result, DepthOutput):
            return result
        depths, disps = _as_scales(result, "host")
        if len(depths) == 1:
            depths, disps = pyramid(depths[0], self.num_scales)
        return DepthOutput(depth=depths[0], depths=depths, disparities=disps)

    def pose(self, target: torch.Tensor,
             sources: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """target (B,3,H,W), sources (B,S,3,H,W) -> (axisangle (B,S,3), translation (B,S,3))."""
        return self.pose_net(target, sources)


def build_plugged(cfg: Any, seed: int | None = None) -> nn.Module:
    """The model of a run config whose ``model.host`` is set (``physdepth.config.Config``).

    ``model.host`` picks the host (``resnet18``: :class:`Monodepth2ResNet18`, encoder weights
    from the local file ``model.encoder_weights``, fed ``model.input_channels``; it keeps its
    own decoder, so ``model.decoder_weights`` is refused); ``model.use_ppm=false`` gives the host alone
    (:class:`HostModel`), else ``model.plugin_mode`` = ``fusion`` | ``refine`` plugs in the PPM
    built from the ``model.ppm_*``, ``fr_head``, ``mu_mode`` / ``lambda_mode`` options. The pose net follows
    ``model.pose_*``; the RCA form and g follow ``loss.rca_form`` / ``loss.g``.

    ``seed``: host, pose net, PPM and plug-in layers each from their own stream of that seed
    (physdepth.rng.seeded: the host alone and the host with the PPM start alike); None: torch's
    global RNG.
    """
    m = cfg.model
    if m.use_ppm and m.plugin_mode not in MODES:
        raise UserError(f"model.plugin_mode={m.plugin_mode!r}: must be one of {', '.join(MODES)}")
    if m.decoder_weights:
        raise UserError(f"model.decoder_weights={m.decoder_weights}: a plugged host (model.host={m.host}) "
                        "keeps its own decoder, which PhysDepth's depth-head file does not fit: leave it unset")
    refine = m.use_ppm and m.plugin_mode == "refine"
    # The refinement head reads only the host's full-resolution depth: a host with coarser heads
    # would hold parameters no loss reaches (DDP needs every parameter used).
    with seeded(seed, "host"):
        host = build_host(m.host, m.min_depth, m.max_depth, 1 if refine else m.num_scales,
                          m.encoder_weights, m.input_channels)
    for head in host.decoder.dispconv:
        init_depth_head(head.conv, m.init_depth, m.min_depth, m.max_depth)
    with seeded(seed, "pose_net"):
        pose_net = PoseNet(m.pose_channels, m.pose_variant, m.pose_translation_scale,
                           m.pose_init_forward)
    if not m.use_ppm:
        return HostModel(host, pose_net, m.num_scales)
    with seeded(seed, "ppm"):
        ppm = PhysicalPriorModule.from_config(m, rca_outputs=cfg.loss.rca > 0)
    with seeded(seed, "plugin"):
        if m.plugin_mode == "fusion":
            model: _PhysicalOutputs = FusionPlugin(host, ppm, pose_net, rca_form=cfg.loss.rca_form,
                                                   rca_g=cfg.loss.g)
        else:
            model = RefinePlugin(host, ppm, pose_net, train_host=True, num_scales=m.num_scales,
                                 rca_form=cfg.loss.rca_form, rca_g=cfg.loss.g)
    return model
