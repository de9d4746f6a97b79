"""Red Channel Attenuation (RCA): depth from attenuated radiance, and its loss.

Forward models, all in terms of the optical depth τ = (μ/μ_ref)·d and I0 = exp(gλ − 1):

* ``exp``       (Beer–Lambert, the paper's eq. rca loss r and c)  I = I0·exp(−μ·d)
* ``linear``    (supp. eq. linear, I0 rescaled by b, see below)      I = I0·b / (a·τ + b)
* ``quadratic`` (supp. eq. quadratic)                              I = I0 / (a·τ² + b·τ + c)
* ``koschmieder`` (beyond the paper: fog adds airlight A)          I = I0·t + A·(1 − t), t = exp(−μ·d)

The Koschmieder form is Beer–Lambert plus the light that the air itself scatters towards the
camera (Koschmieder 1924; the model of the study, SPEC §3). A is estimated per image in the
space of f(R): f(R)'s mean at the brightest dark-channel pixels; on a night frame it is the
paper's fixed 0.1, as the brightest pixels there are lamps (physdepth.physics.rca_airlight).
Where f(R) lies on the far side of A from I0 no distance explains it, and d_R goes to the clamp
(and leaves the RCA mask).

How μ enters the two ablation forms is our decision (the paper gives them with fixed a, b, c
only): the distance is scaled by μ/μ_ref, μ_ref = 0.05 m⁻¹ (the default fixed μ). So the
paper's constants hold exactly at μ = μ_ref, a larger μ means stronger attenuation in every form,
and the PPM's μ head receives a gradient in all three. For ``exp`` the scaling is the identity
(μ·d = μ_ref·τ), so one rule covers all forms.

The linear form is the paper's I0 / (a·τ + b) with I0 scaled by b, so that, like the other two,
it starts at I(0) = I0. As λ (hence I0) is learned per pixel this is the same family of curves,
but the paper's normalisation puts I(0) at 20·I0: at the untrained λ = 1 every radiance then
inverts to d_R beyond the depth ceiling, the clamp leaves the RCA term without a gradient, and
the row trains exactly like +PPM (measured: BENCHMARKS.md, attenuation table).

Inverses (d_R) are computed in the log domain or in a cancellation-free form and clamped to
(0, max_depth]; no input produces NaN or Inf.
"""
from __future__ import annotations

import math

import torch

from physdepth.errors import UserError

FORMS = ("exp", "linear", "quadratic", "koschmieder")
G_DEFAULT = 1.3938
MU_REF = 0.05                      # m⁻¹; μ at which the paper's a, b, c apply
LINEAR_AB = (0.0095, 0.05)         # supp. eq. linear
QUADRATIC_ABC = (0.0095, 0.05, 1.0)  # supp. eq. quadratic
FR_EPS = 1e-3                      # f(R) floor = the PPM's clamp (models/ppm.py F_EPS)
MU_EPS = 1e-6
DEPTH_FLOOR = 1e-3                 # d_R lower clamp, metres
_LOG_RATIO_MAX = 30.0              # exp(30) ~ 1e13: finite, far beyond any max depth


def _check_form(form: str) -> str:
    if form not in FORMS:
        raise UserError(f"unknown RCA form {form!r} (known: {', '.join(FORMS)})")
    return form


def _log_i0(lam: torch.Tensor | float, g: float) -> torch.Tensor | float:
    """ln I0 = gλ − 1 (the paper's spherical-Gaussian model of I0, eq. sg)."""
    return g * lam - 1.0


def attenuation_forward(d: torch.Tensor, mu: torch.Tensor | float, lam: torch.Tensor | float,
                        g: float = G_DEFAULT, form: str = "exp", mu_ref: float = MU_REF,
                        airlight: torch.Tensor | float | None = None) -> torch.Tensor:
    """Radiance I observed at distance d under the chosen attenuation model (see module doc).

    Args:
        d: distances in metres (any shape).
        mu: attenuation coefficient(s) μ > 0, broadcastable to d.
        lam: λ of I0 = exp(gλ − 1), broadcastable to d.
        g: the SG constant g.
        form: exp | linear | quadratic | koschmieder.
        mu_ref: μ at which the linear/quadratic constants hold.
        airlight: A of the koschmieder form, broadcastable to d (required there).
    """
    _check_form(form)
    i0 = torch.exp(torch.as_tensor(_log_i0(lam, g), dtype=d.dtype, device=d.device))
    if form == "exp":
        return i0 * torch.exp(-mu * d)
    if form == "koschmieder":
        t = torch.exp(-mu * d)
        return i0 * t + _require_airlight(airlight) * (1.0 - t)
    tau = d * mu / mu_ref
    if form == "linear":
        a, b = LINEAR_AB
        return i0 * b / (a * tau + b)
    a, b, c = QUADRATIC_ABC
    return i0 / (a * tau * tau + b * tau + c)


def _require_airlight(airlight):
    if airlight is None:
        raise UserError("RCA form 'koschmieder' needs the airlight A (estimate it with "
                        "physdepth.physics.rca_airlight)")
    return airlight


def rca_depth(f_r: torch.Tensor, mu: torch.Tensor | float, lam: torch.Tensor | float,
              g: float = G_DEFAULT, form: str = "exp", max_depth: float = 80.0,
              mu_ref: float = MU_REF, airlight: torch.Tensor | float | None = None) -> torch.Tensor:
    """Invert the attenuation model: the depth d_R at which radiance f(R) is observed.

    ``exp``: d_R = −ln f(R)/μ + (gλ − 1)/μ (eq. rca loss r and c).
    ``linear``/``quadratic``: solve for τ with Q = I0/f(R), then d = τ·μ_ref/μ (positive root for
    the quadratic, in the form 2(Q − c)/(b + √(b² + 4a(Q − c))) that has no cancellation and a
    denominator ≥ b).
    ``koschmieder``: t = (f(R) − A)/(I0 − A), d_R = −ln t / μ (no t in (0, 1] → the clamp).

    Args:
        f_r: radiance in (0, 1]; clamped to [FR_EPS, 1].
        mu: μ, clamped to ≥ MU_EPS.
        lam, g, form: as in :func:`attenuation_forward`.
        max_depth: upper clamp of d_R.
        airlight: A (e.g. (B,1,1,1)) for the koschmieder form.

    Returns:
        d_R, clamped to [DEPTH_FLOOR, max_depth], never NaN/Inf for finite inputs.
    """
    _check_form(form)
    f = f_r.clamp(FR_EPS, 1.0)
    mu_t = torch.as_tensor(mu, dtype=f.dtype, device=f.device).clamp(min=MU_EPS)
    if form == "koschmieder":
        a = torch.as_tensor(_require_airlight(airlight), dtype=f.dtype, device=f.device)
        i0 = torch.exp(torch.as_tensor(_log_i0(lam, g), dtype=f.dtype, device=f.device))
        gap = i0 - a
        # Keep the denominator away from 0 with its own sign; a ratio <= 0 has no distance.
        gap = torch.where(gap >= 0, gap.clamp(min=1e-4), gap.clamp(max=-1e-4))
        t = ((f - a) / gap).clamp(min=math.exp(-_LOG_RATIO_MAX), max=1.0)
        depth = -torch.log(t) / mu_t
        depth = torch.nan_to_num(depth, nan=max_depth, posinf=max_depth, neginf=DEPTH_FLOOR)
        return depth.clamp(DEPTH_FLOOR, max_depth)
    log_q = _log_i0(lam, g) - torch.log(f)  # ln(I0 / f)
    if form == "exp":
        depth = log_q / mu_t
    else:
        q = torch.exp(log_q.clamp(max=_LOG_RATIO_MAX))
        if form == "linear":
            a, b = LINEAR_AB
            tau = b * (q - 1.0) / a
        else:
            a, b, c = QUADRATIC_ABC
            disc = (b * b + 4 * a * (q - c)).clamp(min=0.0)
            tau = 2 * (q - c) / (b + torch.sqrt(disc + 1e-12))
        depth = tau * mu_ref / mu_t
    # Non-finite intermediate values (e.g. μ clamped to eps) become the far limit.
    depth = torch.nan_to_num(depth, nan=max_depth, posinf=max_depth, neginf=DEPTH_FLOOR)
    return depth.clamp(DEPTH_FLOOR, max_depth)


def rca_loss(d_r: torch.Tensor, d_es: torch.Tensor, valid: torch.Tensor | None = None,
             max_depth: float = 80.0, detach_target: bool = True, normalise: bool = True) -> torch.Tensor:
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


def rca_valid(d_r: torch.Tensor, f_r: torch.Tensor | None, max_depth: float = 80.0) -> torch.Tensor:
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
