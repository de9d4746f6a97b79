"""Edge-aware smoothness of mean-normalised disparity (Godard et al. 2017, Monodepth2).

kornia's ``inverse_depth_smoothness_loss`` computes exactly Monodepth2's ``get_smooth_loss``
(|∂d|·exp(−mean_c |∂I|), mean over x plus mean over y), so it is used as is; the mean
normalisation and the 1/2^scale weight are Monodepth2's and are added here.
"""
from __future__ import annotations

import torch
from kornia.losses import inverse_depth_smoothness_loss

from physdepth.errors import UserError


def smoothness_loss(disparity: torch.Tensor, image: torch.Tensor, scale: int = 0) -> torch.Tensor:
    """Edge-aware smoothness of one disparity map, divided by 2**scale.

    Args:
        disparity: (B, 1, h, w) disparity (1/depth) at this scale.
        image: (B, C, h, w) image at the same size (weights only; no gradient needed).
        scale: the scale index i (map at 1/2^i resolution).

    Returns:
        scalar loss; 0 for a constant disparity whatever the image.
    """
    if disparity.shape[-2:] != image.shape[-2:]:
        raise UserError(f"smoothness_loss: disparity {tuple(disparity.shape)} and image "
                        f"{tuple(image.shape)} must have the same height and width")
    # Mean normalisation removes the scale of disparity, so the loss cannot shrink by
    # pushing the whole scene far away.
    mean = disparity.mean(dim=(2, 3), keepdim=True)
    norm = disparity / (mean + 1e-7)
    return inverse_depth_smoothness_loss(norm, image.to(norm.dtype)) / (2 ** scale)
