"""Fuzzing the losses: random and degenerate inputs give finite values and finite gradients.

Degenerate images (black, saturated, constant, pure noise), extreme depths, μ near 0, f(R) on
its clamps and unknown (NaN) distances are where a log, a division or a sqrt would blow up.
"""
from __future__ import annotations

import math

import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from physdepth.config import LossConfig, ModelConfig
from physdepth.losses import (compute_losses, photometric_loss, rca_loss, smoothness_loss, ssim,
                              velocity_loss)
from physdepth.physics.attenuation import rca_depth
from physdepth.physics.attenuation import FORMS

FUZZ = settings(max_examples=12, deadline=None, derandomize=True,
                suppress_health_check=[HealthCheck.too_slow])
KINDS = ("black", "saturated", "constant", "noise", "random", "checker")


def image(kind: str, shape: tuple[int, ...], seed: int) -> torch.Tensor:
    """A degenerate or random image batch in [0, 1]."""
    g = torch.Generator().manual_seed(seed)
    if kind == "black":
        return torch.zeros(shape)
    if kind == "saturated":
        return torch.ones(shape)
    if kind == "constant":
        return torch.full(shape, float(torch.rand(1, generator=g)))
    if kind == "noise":
        return (torch.rand(shape, generator=g) > 0.5).float()
    if kind == "checker":
        h, w = shape[-2:]
        board = ((torch.arange(h)[:, None] + torch.arange(w)[None]) % 2).float()
        return board.expand(shape).clone()
    return torch.rand(shape, generator=g)


def finite(*tensors: torch.Tensor | None) -> bool:
    return all(t is None or bool(torch.isfinite(t).all()) for t in tensors)


def leaf(t: torch.Tensor) -> torch.Tensor:
    return t.detach().clone().requires_grad_(True)


@FUZZ
@given(kt=st.sampled_from(KINDS), ks=st.sampled_from(KINDS), seed=st.integers(0, 2**16),
       automask=st.booleans(), alpha=st.sampled_from([0.0, 0.85, 1.0]))
def test_photometric_and_ssim_are_finite(kt, ks, seed, automask, alpha):
    b, s, c, h, w = 2, 2, 1, 8, 12
    target = leaf(image(kt, (b, c, h, w), seed))
    warped = leaf(image(ks, (b, s, c, h, w), seed + 1))
    sources = image(ks, (b, s, c, h, w), seed + 2)
    valid = torch.rand(b, s, 1, h, w, generator=torch.Generator().manual_seed(seed)) > 0.3
    result = photometric_loss(target, warped, sources, valid=valid, alpha=alpha, automask=automask)
    result.loss.backward()
    assert finite(result.loss, result.error, target.grad, warped.grad)
    assert 0.0 <= float(result.loss) <= 1.0 + 1e-6
    value = ssim(target.detach(), warped.detach()[:, 0])
    assert finite(value) and float(value.abs().max()) <= 1.0 + 1e-5


def test_photometric_with_no_valid_pixel_is_zero_not_nan():
    target = leaf(torch.rand(1, 1, 6, 6))
    warped = leaf(torch.rand(1, 2, 1, 6, 6))
    result = photometric_loss(target, warped, automask=False, valid=torch.zeros(1, 2, 1, 6, 6, dtype=torch.bool))
    result.loss.backward()
    assert float(result.loss) == 0.0 and finite(target.grad, warped.grad)


@FUZZ
@given(form=st.sampled_from(FORMS), f=st.sampled_from([0.0, 1e-9, 1e-3, 0.5, 1.0, 1.5]),
       mu=st.sampled_from([0.0, 1e-12, 1e-6, 0.05, 10.0, 1e6]),
       lam=st.sampled_from([-50.0, 0.0, 1.0, 50.0]), airlight=st.sampled_from([1e-3, 0.5, 1.0]),
       seed=st.integers(0, 2**16))
def test_rca_depth_and_loss_are_finite(form, f, mu, lam, airlight, seed):
    g = torch.Generator().manual_seed(seed)
    shape = (2, 1, 5, 7)
    f_r = leaf(torch.where(torch.rand(shape, generator=g) > 0.5, torch.full(shape, f), torch.rand(shape, generator=g)))
    mu_t = leaf(torch.full(shape, mu))
    lam_t = leaf(torch.full(shape, lam))
    a = torch.full((2, 1, 1, 1), airlight)     # the koschmieder form's airlight (ignored by the others)
    d_r = rca_depth(f_r, mu_t, lam_t, form=form, max_depth=80.0, airlight=a)
    assert finite(d_r) and float(d_r.min()) >= 1e-3 - 1e-9 and float(d_r.max()) <= 80.0 + 1e-4
    d_es = leaf(torch.rand(shape, generator=g) * 1e3 + 1e-6)
    valid = (f_r > 1e-3) & (f_r < 1.0)
    loss = rca_loss(d_r, d_es, valid, detach_target=False) + rca_loss(d_r, d_es)
    loss.backward()
    assert finite(loss, f_r.grad, mu_t.grad, lam_t.grad, d_es.grad)


@FUZZ
@given(scale=st.sampled_from([0.0, 1e-8, 1.0, 1e4]), unknown=st.floats(0.0, 1.0),
       dist=st.sampled_from([0.0, 1e-6, 1.0, 1e3]), seed=st.integers(0, 2**16))
def test_velocity_loss_is_finite(scale, unknown, dist, seed):
    g = torch.Generator().manual_seed(seed)
    translation = leaf(torch.randn(3, 2, 3, generator=g) * scale)
    distance = torch.full((3, 2), dist)
    distance[torch.rand(3, 2, generator=g) < unknown] = math.nan
    distance[0, 0] = math.inf
    loss = velocity_loss(translation, distance)
    loss.backward()
    assert finite(loss, translation.grad)


def test_velocity_loss_all_unknown_is_zero_with_gradient():
    translation = leaf(torch.zeros(2, 2, 3))
    loss = velocity_loss(translation, torch.full((2, 2), math.nan))
    loss.backward()
    assert float(loss) == 0.0 and finite(translation.grad)


@FUZZ
@given(kind=st.sampled_from(KINDS), depth=st.sampled_from(["tiny", "huge", "constant", "random", "mixed"]),
       scale=st.integers(0, 3), seed=st.integers(0, 2**16))
def test_smoothness_is_finite(kind, depth, scale, seed):
    g = torch.Generator().manual_seed(seed)
    shape = (2, 1, 8, 10)
    values = {"tiny": torch.full(shape, 1e-7), "huge": torch.full(shape, 1e7), "constant": torch.ones(shape),
              "random": torch.rand(shape, generator=g) + 1e-3,
              "mixed": torch.where(torch.rand(shape, generator=g) > 0.5, torch.full(shape, 1e-7), torch.full(shape, 1e7))}
    disp = leaf(1.0 / values[depth])
    loss = smoothness_loss(disp, image(kind, (2, 3, 8, 10), seed), scale)
    loss.backward()
    assert finite(loss, disp.grad)


# ------------------------------------------------------------------ the whole objective
@pytest.fixture(scope="module")
def tiny_model():
    from physdepth.models.physdepth import create_model
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # the shared CI box: intra-op threads only contend here
    torch.manual_seed(0)
    yield create_model("tiny").train()
    torch.set_num_threads(threads)


@pytest.mark.parametrize("kind", KINDS)
def test_compute_losses_on_real_model_output_is_finite(tiny_model, kind):
    """Degenerate frames through the real tiny model, pose net and every loss term: finite loss
    and finite gradients on every parameter."""
    b, h, w = 2, 32, 64
    img = image(kind, (b, 3, h, w), 1)
    sources = image(kind, (b, 2, 3, h, w), 2)
    K = torch.tensor([[40.0, 0, w / 2], [0, 40.0, h / 2], [0, 0, 1]]).expand(b, 3, 3).clone()
    batch = {"image": img, "sources": sources, "K": K,
             "distance": torch.tensor([[math.nan, 0.0], [1.0, math.nan]])}
    tiny_model.zero_grad()
    output = tiny_model(img)
    axisangle, translation = tiny_model.pose(img, sources)
    cfg = ModelConfig()
    result = compute_losses(batch, output, axisangle, translation, LossConfig(),
                            min_depth=cfg.min_depth, max_depth=cfg.max_depth)
    result["loss"].backward()
    assert finite(result["loss"], *result["terms"].values())
    assert {"photometric", "rca", "velocity", "smoothness"} <= set(result["terms"])
    grads = [p.grad for p in tiny_model.parameters() if p.grad is not None]
    assert grads and finite(*grads)


def test_compute_losses_with_extreme_depths_and_mu(tiny_model):
    """Hand-made outputs at the clamps: depth 1e-9 / 1e9, μ at 0, f(R) at 0 and 1."""
    from physdepth.models.output import DepthOutput
    b, h, w = 1, 16, 24
    depth = leaf(torch.where(torch.rand(b, 1, h, w) > 0.5, torch.full((b, 1, h, w), 1e-9), torch.full((b, 1, h, w), 1e9)))
    f_r = torch.zeros(b, 1, h, w)
    f_r[..., ::2] = 1.0
    mu = torch.zeros(b, 1, h, w)
    d_r = rca_depth(f_r, mu, torch.zeros_like(mu))
    output = DepthOutput(depth=depth, depths=[depth], disparities=[1.0 / depth.clamp(min=1e-12)],
                         d_r=d_r, f_r=f_r, mu=mu, lam=torch.zeros_like(mu))
    batch = {"image": torch.zeros(b, 3, h, w), "sources": torch.ones(b, 2, 3, h, w),
             "K": torch.tensor([[[20.0, 0, 12], [0, 20.0, 8], [0, 0, 1]]]),
             "distance": torch.tensor([[math.nan, math.nan]])}
    result = compute_losses(batch, output, leaf(torch.zeros(b, 2, 3)), leaf(torch.zeros(b, 2, 3)), LossConfig())
    result["loss"].backward()
    assert finite(result["loss"], depth.grad)
