"""Photometric reprojection loss (Monodepth2): SSIM + L1, per-pixel minimum, auto-masking.

The SSIM is Monodepth2's box-filter version (reflection padding, 3×3 average, C1 = 0.01²,
C2 = 0.03²), not kornia's Gaussian-window SSIM: the field's published numbers use this one.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F

from physdepth.errors import UserError

SSIM_C1 = 0.01 ** 2
SSIM_C2 = 0.03 ** 2
CHANNELS = {"R": (0,), "G": (1,), "B": (2,), "RG": (0, 1), "RB": (0, 2), "GB": (1, 2),
            "RGB": (0, 1, 2)}
# Value given to a (source, pixel) pair that may not be used, so the minimum ignores it.
_EXCLUDED = 1e4


def select_channels(images: torch.Tensor, channels: str = "R", dim: int = -3) -> torch.Tensor:
    """Keep the named colour channels of RGB images.

    Args:
        images: tensor with 3 RGB channels along ``dim`` (dim 1 of (B, 3, H, W) and dim −3 of
            (B, S, 3, H, W) are both the default −3 for 4-D and 5-D inputs).
        channels: one of R, G, B, RG, RB, GB, RGB (case-insensitive).
        dim: the channel dimension.

    Returns:
        the images restricted to those channels, in RGB order, channel dimension kept.
    """
    key = str(channels).upper()
    if key not in CHANNELS:
        raise UserError(f"unknown channel set {channels!r} (known: {', '.join(CHANNELS)})")
    if images.shape[dim] != 3:
        raise UserError(f"expected 3 RGB channels in dimension {dim}, got shape {tuple(images.shape)}")
    if key == "RGB":
        return images
    index = torch.tensor(CHANNELS[key], device=images.device)
    return images.index_select(dim, index)


def ssim(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """Per-pixel SSIM index of two (B, C, H, W) images with a 3×3 box window (Monodepth2)."""
    x = F.pad(x, (1, 1, 1, 1), mode="reflect")
    y = F.pad(y, (1, 1, 1, 1), mode="reflect")
    mu_x = F.avg_pool2d(x, 3, 1)
    mu_y = F.avg_pool2d(y, 3, 1)
    # Variances from E[x²] − E[x]² can be a rounding error below 0; clamp them.
    sigma_x = (F.avg_pool2d(x * x, 3, 1) - mu_x * mu_x).clamp(min=0)
    sigma_y = (F.avg_pool2d(y * y, 3, 1) - mu_y * mu_y).clamp(min=0)
    sigma_xy = F.avg_pool2d(x * y, 3, 1) - mu_x * mu_y
    num = (2 * mu_x * mu_y + SSIM_C1) * (2 * sigma_xy + SSIM_C2)
    den = (mu_x * mu_x + mu_y * mu_y + SSIM_C1) * (sigma_x + sigma_y + SSIM_C2)
    return num / den


def reprojection_error(pred: torch.Tensor, target: torch.Tensor, alpha: float = 0.85) -> torch.Tensor:
    """α/2·(1 − SSIM) + (1 − α)·|pred − target|, averaged over channels → (B, 1, H, W).

    Half-precision inputs are computed in float32 (SSIM's E[x²] − E[x]² needs it)."""
    if pred.dtype in (torch.float16, torch.bfloat16) or target.dtype in (torch.float16, torch.bfloat16):
        pred, target = pred.float(), target.float()
    l1 = (pred - target).abs().mean(1, keepdim=True)
    dssim = ((1 - ssim(pred, target)) / 2).clamp(0, 1).mean(1, keepdim=True)
    return alpha * dssim + (1 - alpha) * l1


# Scale of the automask's tie-break noise (Monodepth2): far below any real error difference.
TIE_BREAK_NOISE = 1e-5


def tie_break_noise(like: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
    """The automask's tie-break noise for the identity errors ``like``: N(0, 1e-5²) per pixel.

    Drawn from ``generator`` (training passes the step's own ``automask`` stream, so the noise
    of a step does not depend on which modules or augmentations drew before it; the generator
    must live on ``like``'s device), or, without one, from torch's global RNG."""
    if generator is None:
        return torch.randn_like(like) * TIE_BREAK_NOISE
    return torch.randn(like.shape, generator=generator, device=like.device,
                       dtype=like.dtype) * TIE_BREAK_NOISE


@dataclass
class PhotometricResult:
    """Outcome of :func:`photometric_loss`.

    loss: scalar mean of the per-pixel minimum over the counted pixels.
    error: (B, 1, H, W) per-pixel minimum error.
    automask: (B, 1, H, W) bool, True where a warped source beats every unwarped source (the
        pixel moves, so it is kept); None when auto-masking is off.
    counted: (B, 1, H, W) bool, pixels that enter the mean.
    """

    loss: torch.Tensor
    error: torch.Tensor
    automask: torch.Tensor | None
    counted: torch.Tensor


def photometric_loss(target: torch.Tensor, warped: torch.Tensor, sources: torch.Tensor | None = None,
                     valid: torch.Tensor | None = None, alpha: float = 0.85,
                     automask: bool = True, identity: torch.Tensor | None = None,
                     noise_generator: torch.Generator | None = None) -> PhotometricResult:
    """Minimum reprojection loss over source frames with auto-masking of static pixels.

    Args:
        target: (B, C, H, W) target frame.
        warped: (B, S, C, H, W) sources warped into the target view.
        sources: (B, S, C, H, W) unwarped sources; needed when ``automask``.
        valid: optional (B, S, 1, H, W) bool; a warped source is not used where False (a pixel
            with no usable candidate is left out of the mean).
        alpha: SSIM weight (0.85 in Monodepth2).
        automask: compete against the identity reprojection of the unwarped sources, so
            pixels that do not move relative to the camera (static scene, same-speed cars,
            repeated frames) are ignored.
        identity: optional precomputed (B, S, H, W) reprojection error of the unwarped sources
            (saves recomputing it at every scale); noise is still added here.
        noise_generator: where the tie-break noise is drawn from (:func:`tie_break_noise`).
    """
    if warped.dim() != 5 or warped.shape[0] != target.shape[0] or warped.shape[2:] != target.shape[1:]:
        raise UserError(f"photometric_loss: warped {tuple(warped.shape)} does not match target "
                        f"{tuple(target.shape)} as (B, S, C, H, W)")
    batch, num_src = warped.shape[:2]
    tgt = target.unsqueeze(1).expand_as(warped).flatten(0, 1)
    reproj = reprojection_error(warped.flatten(0, 1), tgt, alpha).view(batch, num_src, *target.shape[2:])
    if valid is not None:
        reproj = torch.where(valid.view_as(reproj), reproj, torch.full_like(reproj, _EXCLUDED))
    candidates = reproj
    if automask:
        if identity is None:
            if sources is None:
                raise UserError("photometric_loss: automask needs the unwarped sources")
            identity = reprojection_error(sources.flatten(0, 1), tgt, alpha).view_as(reproj)
        # Tiny noise breaks exact ties (e.g. textureless regions) as in Monodepth2.
        identity = identity + tie_break_noise(identity, noise_generator)
        candidates = torch.cat([identity, reproj], dim=1)
    error, index = candidates.min(dim=1, keepdim=True)
    mask = (index >= num_src) if automask else None
    counted = error < _EXCLUDED / 2
    weight = counted.to(error.dtype)
    loss = (error * weight).sum() / weight.sum().clamp(min=1.0)
    return PhotometricResult(loss=loss, error=error, automask=mask, counted=counted)
