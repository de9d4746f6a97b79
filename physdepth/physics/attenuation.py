"""Attenuation of light with distance: the RCA forward models and their inverse d_R, and the
volumetric scattering of the attenuation study (``attenuate``).

Forward models, all in terms of the optical depth τ = (μ/μ_ref)·d and I0 = exp(gλ − 1):

* ``exp``       (Beer–Lambert, the paper's RCA loss)               I = I0·exp(−μ·d)
* ``linear``    (the paper's supplement, I0 rescaled by b)         I = I0·b / (a·τ + b)
* ``quadratic`` (the paper's supplement)                           I = I0 / (a·τ² + b·τ + c)
* ``koschmieder`` (beyond the paper: fog adds airlight A)          I = I0·t + A·(1 − t), t = exp(−μ·d)

The Koschmieder form is Beer–Lambert plus the light that the air itself scatters towards the
camera (Koschmieder 1924; the model the attenuation study perturbs images with). A is estimated per image in the
space of f(R): f(R)'s mean at the brightest dark-channel pixels; on a night frame it is the
paper's fixed 0.1, as the brightest pixels there are lamps (physdepth.physics.dark_channel.rca_airlight).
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
from typing import Any

import numpy as np
import torch

from physdepth.constants import MAX_DEPTH, RCA_G
from physdepth.errors import UserError

FORMS = ("exp", "linear", "quadratic", "koschmieder")
G_DEFAULT = RCA_G
MU_REF = 0.05                      # m⁻¹; μ at which the paper's a, b, c apply
LINEAR_AB = (0.0095, 0.05)         # the supplement's linear form
QUADRATIC_ABC = (0.0095, 0.05, 1.0)  # the supplement's quadratic form
FR_EPS = 1e-3                      # f(R) floor = the PPM's clamp (models/ppm.py F_EPS)
MU_EPS = 1e-6
DEPTH_FLOOR = 1e-3                 # d_R lower clamp, metres
_LOG_RATIO_MAX = 30.0              # exp(30) ~ 1e13: finite, far beyond any max depth
DEFAULT_AIRLIGHT: tuple[float, float, float] = (0.1, 0.1, 0.1)  # the study's dark airlight A


def _check_form(form: str) -> str:
    if form not in FORMS:
        raise UserError(f"unknown RCA form {form!r} (known: {', '.join(FORMS)})")
    return form


def _log_i0(lam: torch.Tensor | float, g: float) -> torch.Tensor | float:
    """ln I0 = gλ − 1 (the paper's spherical-Gaussian model of I0)."""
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
                        "physdepth.physics.dark_channel.rca_airlight)")
    return airlight


def rca_depth(f_r: torch.Tensor, mu: torch.Tensor | float, lam: torch.Tensor | float,
              g: float = G_DEFAULT, form: str = "exp", max_depth: float = MAX_DEPTH,
              mu_ref: float = MU_REF, airlight: torch.Tensor | float | None = None) -> torch.Tensor:
    """Invert the attenuation model: the depth d_R at which radiance f(R) is observed.

    ``exp``: d_R = −ln f(R)/μ + (gλ − 1)/μ (the paper's RCA loss).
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


# --------------------------------------------------------------------------- scattering
def fill_holes(depth: torch.Tensor, max_depth: float) -> torch.Tensor:
    """Depth with holes (≤ 0 or non-finite: no ground truth) set to ``max_depth`` — holes are
    sky or beyond the sensor's range, i.e. far."""
    return torch.where(torch.isfinite(depth) & (depth > 0), depth,
                       torch.full_like(depth, float(max_depth)))


def attenuate(image: Any, depth: Any, beta: Any, airlight: Any = DEFAULT_AIRLIGHT,
              max_depth: float = MAX_DEPTH) -> Any:
    """Volumetric scattering: I' = I·t + A·(1 − t), t = exp(−β·D).

    ``image`` is (3, H, W) or (B, 3, H, W) in [0, 1]; ``depth`` (H, W), (1, H, W) or (B, 1, H, W)
    metres at the image size, holes (≤ 0, NaN, Inf) taking ``max_depth``. ``beta`` a scalar gives
    the image's shape; a 1-D sequence of L values adds a leading level dimension:
    (L, 3, H, W) or (L, B, 3, H, W). ``airlight`` is one value or three (RGB). NumPy inputs give a
    NumPy output, torch inputs a tensor.
    """
    as_numpy = isinstance(image, np.ndarray)
    img = torch.as_tensor(image).float() if as_numpy else image.float()
    d = torch.as_tensor(np.asarray(depth) if not isinstance(depth, torch.Tensor) else depth)
    d = d.to(img.device, img.dtype)
    if img.ndim not in (3, 4) or img.shape[-3] != 3:
        raise UserError(f"attenuate: image must be (3, H, W) or (B, 3, H, W), got {tuple(img.shape)}")
    if d.ndim == 2:
        d = d[None]
    if d.shape[-2:] != img.shape[-2:] or d.shape[-3] != 1:
        raise UserError(f"attenuate: depth {tuple(d.shape)} does not match image {tuple(img.shape)} "
                        "(need one channel at the image size)")
    d = fill_holes(d, max_depth)
    a = airlight_tensor(airlight).to(img.device, img.dtype).view(3, 1, 1)
    b = torch.as_tensor(np.asarray(beta, dtype=np.float64) if not isinstance(beta, torch.Tensor)
                        else beta).to(img.device, img.dtype)
    if b.ndim > 1:
        raise UserError(f"attenuate: beta must be a scalar or 1-D, got shape {tuple(b.shape)}")
    if not torch.isfinite(b).all() or (b < 0).any():
        raise UserError(f"attenuate: beta must be finite and >= 0, got {b.tolist()}")
    levels = b.reshape(-1, *([1] * img.ndim)) if b.ndim == 1 else b
    t = torch.exp(-levels * d)
    out = img * t + a * (1.0 - t)
    return out.numpy() if as_numpy else out


def airlight_tensor(airlight: Any) -> torch.Tensor:
    a = torch.as_tensor(airlight, dtype=torch.float64).flatten()
    if a.numel() == 1:
        a = a.repeat(3)
    if a.numel() != 3 or not torch.isfinite(a).all() or (a < 0).any() or (a > 1).any():
        raise UserError(f"airlight: need one or three values in [0, 1], got {a.tolist()}")
    return a
