"""The typed output of the PhysDepth depth network."""
from __future__ import annotations

from dataclasses import dataclass, field

import torch


@dataclass
class DepthOutput:
    """What ``PhysDepth.forward`` returns (a dataclass: DDP finds its tensors).

    Attributes:
        depth: (B,1,H,W) depth in metres at input resolution (= ``depths[0]``).
        depths: per scale i, (B,1,ceil(H/2^i),ceil(W/2^i)) depth in metres; full resolution first.
        disparities: per scale, 1 / depth (in [1/max_depth, 1/min_depth + 1/max_depth)).
        d_r: (B,1,H,W) the RCA depth from f(R), mu, lam (None without PPM).
        f_r: (B,1,H,W) the PPM's f(R) (None without PPM).
        mu: (B,1,H,W) attenuation coefficient, > 0 (None without PPM).
        lam: (B,1,H,W) lambda of I0 = exp(g*lambda - 1) (None without PPM).
        red: (B,C,H,W) the PPM input channels (None without PPM).
    """

    depth: torch.Tensor
    depths: list[torch.Tensor] = field(default_factory=list)
    disparities: list[torch.Tensor] = field(default_factory=list)
    d_r: torch.Tensor | None = None
    f_r: torch.Tensor | None = None
    mu: torch.Tensor | None = None
    lam: torch.Tensor | None = None
    red: torch.Tensor | None = None
