"""The Red Channel Attenuation (RCA) loss: L2 between d_R (physdepth.physics.attenuation) and the
decoder depth, over the pixels where the term can teach anything."""
from __future__ import annotations

import torch

from physdepth.constants import MAX_DEPTH
from physdepth.errors import UserError
from physdepth.physics.attenuation import DEPTH_FLOOR, FR_EPS


def rca_loss(d_r: torch.Tensor, d_es: torch.Tensor, valid: torch.Tensor | None = None,
             max_depth: float = MAX_DEPTH, detach_target: bool = True, normalise: bool = True) -> torch.Tensor:
    """L2 between the RCA depth d_R and the decoder depth d_ES over valid pixels.

    Args:
        d_r: (B, 1, H, W) depth from :func:`rca_depth` (PPM branch).
        d_es: (B, 1, H, W) base-decoder depth.
        valid: optional bool mask broadcastable to d_r.
        max_depth: both depths are divided by it when ``normalise`` (keeps the term O(1)).
        detach_target: stop the gradient into d_ES (RCA supervises the PPM, as the paper says).
        normalise: divide by max_depth.

    Returns:
        scalar mean squared error; 0 (still connected to the graph) without valid pixels.
    """
    if d_r.shape != d_es.shape:
        raise UserError(f"rca_loss: d_r {tuple(d_r.shape)} and d_es {tuple(d_es.shape)} differ in shape")
    target = d_es.detach() if detach_target else d_es
    scale = 1.0 / max_depth if normalise else 1.0
    sq = ((d_r - target) * scale) ** 2
    if valid is None:
        return sq.mean()
    weight = valid.expand_as(sq).to(sq.dtype)
    return (sq * weight).sum() / weight.sum().clamp(min=1.0)


def rca_valid(d_r: torch.Tensor, f_r: torch.Tensor | None, max_depth: float = MAX_DEPTH) -> torch.Tensor:
    """Pixels where the RCA term can teach anything: f(R) off its clamp (not black, not
    saturated) and d_R strictly inside (DEPTH_FLOOR, max_depth). On either clamp the gradient is
    zero, so such pixels would only dilute the mean."""
    valid = (d_r > DEPTH_FLOOR * (1 + 1e-4)) & (d_r < max_depth * (1 - 1e-5))
    if f_r is not None:
        valid = valid & (f_r > FR_EPS) & (f_r < 1.0)
    return valid
