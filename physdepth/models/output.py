"""The typed output of the PhysDepth depth network."""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import torch

from physdepth.models.encoders import crop_to
from physdepth.physics.attenuation import rca_depth
from physdepth.physics.dark_channel import rca_airlight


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
        airlight: (B,1,1,1) airlight A in the space of f(R), NIGHT_AIRLIGHT on a night frame
            (RCA form ``koschmieder`` only; physdepth.physics.dark_channel.rca_airlight).
    """

    depth: torch.Tensor
    depths: list[torch.Tensor] = field(default_factory=list)
    disparities: list[torch.Tensor] = field(default_factory=list)
    d_r: torch.Tensor | None = None
    f_r: torch.Tensor | None = None
    mu: torch.Tensor | None = None
    lam: torch.Tensor | None = None
    red: torch.Tensor | None = None
    airlight: torch.Tensor | None = None


def attach_physics(out: DepthOutput, ppm: Any, image: torch.Tensor, channels: list[int],
                   form: str, g: float, max_depth: float) -> DepthOutput:
    """Fill ``out``'s PPM fields from a PPMOutput (maps cropped to the image size) and compute
    d_R with the RCA form; a PPM built without RCA outputs fills ``red`` only."""
    size = tuple(image.shape[-2:])
    out.red = crop_to(ppm.red, size)
    if ppm.f_r is None:
        return out
    out.f_r, out.mu, out.lam = (crop_to(t, size) for t in (ppm.f_r, ppm.mu, ppm.lam))
    if form == "koschmieder":
        # A in the space of f(R) (not raw RGB), fixed at night (physdepth.physics.dark_channel.rca_airlight)
        out.airlight = rca_airlight(image, out.f_r)
    out.d_r = rca_depth(out.f_r, out.mu, out.lam, g=g, form=form, max_depth=max_depth,
                        airlight=out.airlight)
    return out
