"""Weak velocity supervision (PackNet-SfM, as the paper's supplement uses it): the predicted translation length
should equal the distance travelled, which fixes the metric scale."""
from __future__ import annotations

import torch

from physdepth.errors import UserError


def velocity_loss(translation: torch.Tensor, distance: torch.Tensor) -> torch.Tensor:
    """Mean | ‖t̂‖₂ − distance | over the (batch, source) entries whose distance is known.

    Args:
        translation: (B, S, 3) predicted target→source translations.
        distance: (B, S) metres travelled between target and each source; NaN/Inf = unknown.

    Returns:
        scalar loss; 0 (connected to the graph, so backward works) when no distance is known.
    """
    if translation.shape[-1] != 3 or translation.shape[:-1] != distance.shape:
        raise UserError(f"velocity_loss: translation {tuple(translation.shape)} must be (B, S, 3) "
                        f"and distance {tuple(distance.shape)} (B, S)")
    # vector_norm has a zero (not NaN) gradient at t = 0.
    length = torch.linalg.vector_norm(translation, dim=-1)
    known = torch.isfinite(distance)
    target = torch.where(known, distance, torch.zeros_like(distance)).to(length.dtype)
    error = (length - target).abs() * known.to(length.dtype)
    return error.sum() / known.sum().clamp(min=1).to(length.dtype)
