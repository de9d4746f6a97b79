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


# --------------------------------------------------------------------------- the gated attach
# (beyond the paper) Once attached, RCA's pull on d_ES is weighted per image by how well d_R
# already agrees with d_ES; the detached part that trains the PPM is never gated.
GATES = ("none", "open", "spearman")
GATE_MIN_PIXELS = 16               # fewer valid pixels than this: no evidence, gate 0


def _average_ranks(x: torch.Tensor) -> torch.Tensor:
    """1-based ranks of a 1-D tensor, ties sharing their mean rank (as scipy.stats.rankdata)."""
    values, inverse, counts = torch.unique(x, sorted=True, return_inverse=True, return_counts=True)
    last = counts.cumsum(0).to(x.dtype)                     # rank of each distinct value's last copy
    return (last - (counts.to(x.dtype) - 1) / 2)[inverse]


@torch.no_grad()
def spearman_per_image(a: torch.Tensor, b: torch.Tensor, valid: torch.Tensor | None = None,
                       min_pixels: int = GATE_MIN_PIXELS) -> torch.Tensor:
    """Spearman rank correlation of ``a`` and ``b`` (B, 1, H, W) per image over ``valid`` pixels.

    Returns (B,) float (no gradient): NaN for an image with fewer than ``min_pixels`` valid
    pixels or a constant map (no ranking to agree with)."""
    out = torch.full((a.shape[0],), float("nan"), dtype=torch.float64, device=a.device)
    mask = torch.ones_like(a, dtype=torch.bool) if valid is None else valid.expand_as(a)
    for i in range(a.shape[0]):
        m = mask[i].flatten()
        if int(m.sum()) < min_pixels:
            continue
        ra = _average_ranks(a[i].flatten()[m].double())
        rb = _average_ranks(b[i].flatten()[m].double())
        ra, rb = ra - ra.mean(), rb - rb.mean()
        denom = torch.sqrt((ra * ra).sum() * (rb * rb).sum())
        if denom > 0:
            out[i] = (ra * rb).sum() / denom
    return out.to(a.dtype)


@torch.no_grad()
def rca_gate(d_r: torch.Tensor, d_es: torch.Tensor, valid: torch.Tensor | None, rule: str = "spearman",
             gate_min: float = 0.5) -> tuple[torch.Tensor, torch.Tensor | None]:
    """Per-image weight (B,) in [0, 1] of the attached RCA term, and the agreement it read.

    ``open``: 1 for every image. ``spearman``: ρ = Spearman(d_R, d_ES) over valid pixels, gate =
    clamp((ρ − gate_min) / (1 − gate_min), 0, 1): shut where d_R does not even order the scene
    like the depth does (at or below gate_min), fully open only where it orders it exactly
    (ρ = 1), linear between. An image without a ρ (too few valid pixels) gets 0.

    Returns (gate, ρ or None)."""
    if rule not in GATES or rule == "none":
        raise UserError(f"rca_gate: rule must be open or spearman, got {rule!r}")
    if rule == "open":
        return torch.ones(d_r.shape[0], dtype=d_r.dtype, device=d_r.device), None
    rho = spearman_per_image(d_r, d_es, valid)
    gate = ((rho - gate_min) / (1.0 - gate_min)).clamp(0.0, 1.0)
    return torch.nan_to_num(gate, nan=0.0), rho


@torch.no_grad()
def median_scale(d_r: torch.Tensor, d_es: torch.Tensor, valid: torch.Tensor | None = None) -> torch.Tensor:
    """(B, 1, 1, 1) per-image median of d_ES / d_R over valid pixels (1 where none): the factor
    that puts d_R on d_ES's scale. Detached, so aligning moves no scale parameter."""
    ratio = d_es.detach() / d_r.detach().clamp(min=DEPTH_FLOOR)
    mask = torch.ones_like(ratio, dtype=torch.bool) if valid is None else valid.expand_as(ratio)
    scale = torch.ones(ratio.shape[0], dtype=ratio.dtype, device=ratio.device)
    for i in range(ratio.shape[0]):
        values = ratio[i][mask[i]]
        if values.numel():
            scale[i] = values.median()
    return scale.view(-1, 1, 1, 1)


def rca_depth_loss(d_r: torch.Tensor, d_es: torch.Tensor, valid: torch.Tensor | None = None,
                   gate: torch.Tensor | None = None, max_depth: float = 80.0, normalise: bool = True,
                   scale_invariant: bool = False) -> torch.Tensor:
    """The attached half of RCA: L2 of d_ES against the detached d_R, each image's pixels
    weighted by its ``gate`` (B,), normalised by all valid pixels as :func:`rca_loss` is, so that
    gate ≡ 1 gives d_ES exactly the attached rca_loss's gradient. Gradient into d_ES only.

    ``scale_invariant``: d_R is first multiplied by :func:`median_scale`, so the term pulls on
    the shape of d_ES, not on the scale the velocity loss gives it (and d_R·c scores as d_R)."""
    if d_r.shape != d_es.shape:
        raise UserError(f"rca_depth_loss: d_r {tuple(d_r.shape)} and d_es {tuple(d_es.shape)} differ in shape")
    target = d_r.detach()
    if scale_invariant:
        target = target * median_scale(target, d_es, valid)
    scale = 1.0 / max_depth if normalise else 1.0
    sq = ((target - d_es) * scale) ** 2
    weight = torch.ones_like(sq) if valid is None else valid.expand_as(sq).to(sq.dtype)
    total = weight.sum().clamp(min=1.0)
    if gate is not None:
        weight = weight * gate.to(sq.dtype).view(-1, 1, 1, 1)
    return (sq * weight).sum() / total


def rca_loss_aligned(d_r: torch.Tensor, d_es: torch.Tensor, valid: torch.Tensor | None = None,
                     max_depth: float = 80.0, normalise: bool = True) -> torch.Tensor:
    """:func:`rca_loss` attached, after d_R is put on d_ES's scale (:func:`median_scale`): the
    single attached term of ``loss.rca_gate=none`` with ``loss.rca_scale_invariant``. The scale
    factor is detached, so the PPM's μ is still pulled, but only by what is left of the scale gap
    after the median alignment (the L2 optimum's scale against the median's)."""
    return rca_loss(d_r * median_scale(d_r, d_es, valid), d_es, valid, max_depth=max_depth,
                    detach_target=False, normalise=normalise)
