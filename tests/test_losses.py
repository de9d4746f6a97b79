"""Losses: physics of RCA, photometric view synthesis, auto-masking, velocity, smoothness, sum."""
from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest
import torch
import torch.nn.functional as F

import physdepth.losses.objective as objective
from physdepth.config import LossConfig
from physdepth.errors import UserError
from physdepth.geometry import pose_vec_to_matrix, warp
from physdepth.losses import (compute_losses, photometric_loss, rca_loss, reprojection_error,
                              select_channels, smoothness_loss, ssim, velocity_loss)
from physdepth.physics.attenuation import attenuation_forward, rca_depth
from physdepth.physics.attenuation import LINEAR_AB, MU_REF, QUADRATIC_ABC

G = 1.3938


# --------------------------------------------------------------------------- synthetic scene
def _texture(points: torch.Tensor) -> torch.Tensor:
    x, y = points[..., 0], points[..., 1]
    return (0.5 + 0.18 * torch.sin(7.0 * x + 1.0) + 0.15 * torch.sin(9.0 * y + 0.3)
            + 0.1 * torch.sin(5.0 * (x + y))).clamp(0, 1)


def plane_scene(height: int = 48, width: int = 64):
    """A textured slanted plane seen from two cameras, both rendered analytically (float64).

    Returns target (1,3,H,W), source (1,3,H,W), target depth (1,1,H,W), axisangle and
    translation (1,3) of the target→source motion, K (1,3,3).
    """
    dt = torch.float64
    K = torch.tensor([[50.0, 0, (width - 1) / 2], [0, 50.0, (height - 1) / 2], [0, 0, 1]], dtype=dt)
    normal, offset = torch.tensor([0.0, -0.25, 1.0], dtype=dt), 5.0  # plane n·P = offset
    aa = torch.tensor([[0.01, -0.02, 0.005]], dtype=dt)
    t = torch.tensor([[0.3, 0.05, 0.2]], dtype=dt)
    T = pose_vec_to_matrix(aa, t)[0]
    R, tr = T[:3, :3], T[:3, 3]
    v, u = torch.meshgrid(torch.arange(height, dtype=dt), torch.arange(width, dtype=dt), indexing="ij")
    rays = torch.stack([u, v, torch.ones_like(u)], -1) @ torch.linalg.inv(K).T  # z = 1
    depth = offset / (rays @ normal)
    target = _texture(rays * depth[..., None])
    # Source camera: centre C = −Rᵀt, ray directions Rᵀ·K⁻¹p, both in the target frame.
    centre = -R.T @ tr
    dirs = rays @ R
    along = (offset - normal @ centre) / (dirs @ normal)
    source = _texture(centre + along[..., None] * dirs)
    as_img = lambda x: x[None, None].expand(1, 3, height, width).float().contiguous()  # noqa: E731
    return (as_img(target), as_img(source), depth[None, None].float(), aa.float(), t.float(),
            K[None].float())


def _photometric_at(depth_scale: float, **kw) -> float:
    target, source, depth, aa, t, K = plane_scene()
    warped, valid = warp(source, depth * depth_scale, pose_vec_to_matrix(aa, t), K)
    return photometric_loss(target, warped[:, None], source[:, None], valid=valid[:, None], **kw).loss.item()


# --------------------------------------------------------------------------- RCA
def _physical_inputs(form: str, n: int = 500):
    """Random depth, μ and radiance f ∈ [0.01, 0.95]; λ then follows from the forward model."""
    torch.manual_seed(0)
    d = torch.rand(n, dtype=torch.float64) * 75 + 2
    mu = torch.rand(n, dtype=torch.float64) * 0.15 + 0.01
    f = torch.rand(n, dtype=torch.float64) * 0.94 + 0.01
    transmission = attenuation_forward(d, mu, 1.0 / G, G, form)  # I0 = 1
    lam = (torch.log(f / transmission) + 1) / G                  # I0 = f / transmission
    return d, mu, lam


@pytest.mark.parametrize("form", ["exp", "linear", "quadratic"])
def test_rca_depth_inverts_its_forward_model(form):
    d, mu, lam = _physical_inputs(form)
    f_r = attenuation_forward(d, mu, lam, G, form)
    assert (f_r > 1e-4).all() and (f_r <= 1).all()
    assert torch.allclose(rca_depth(f_r, mu, lam, G, form, max_depth=80.0), d, rtol=1e-6)


def test_rca_exponential_is_the_papers_equation():
    # d_R = −ln f/μ + (gλ − 1)/μ : f = e⁻¹, μ = 0.1, gλ − 1 = 0.5 → d = 10 + 5.
    lam = torch.tensor(1.5 / G)
    assert rca_depth(torch.tensor(math.exp(-1)), torch.tensor(0.1), lam, G, "exp").item() == pytest.approx(15.0, rel=1e-5)
    # Brighter red means nearer (less attenuated), for every form.
    f = torch.linspace(0.05, 0.9, 20)
    for form in ("exp", "linear", "quadratic"):
        depth = rca_depth(f, 0.05, 0.0, G, form, max_depth=1e6)
        assert (depth[1:] <= depth[:-1]).all(), form


def test_linear_and_quadratic_use_the_paper_constants_at_reference_mu():
    d, lam = torch.tensor([3.0, 30.0]), torch.tensor(0.4)
    i0 = math.exp(G * 0.4 - 1)
    a, b = LINEAR_AB
    # The paper's I0 / (a·d + b) with I0 scaled by b: all three forms start at I(0) = I0.
    assert torch.allclose(attenuation_forward(d, MU_REF, lam, G, "linear"), i0 * b / (a * d + b))
    for form in ("exp", "linear", "quadratic"):
        assert torch.allclose(attenuation_forward(torch.zeros(1), MU_REF, lam, G, form), torch.tensor(i0))
        # At the untrained lambda = 1, mid radiances invert to depths inside the 80 m range.
        d_r = rca_depth(torch.tensor([0.3, 0.6]), MU_REF, 1.0, G, form, max_depth=80.0)
        assert (d_r < 80.0).all() and (d_r > 1.0).all(), form
    a, b, c = QUADRATIC_ABC
    assert torch.allclose(attenuation_forward(d, MU_REF, lam, G, "quadratic"), i0 / (a * d * d + b * d + c))


@pytest.mark.parametrize("form", ["exp", "linear", "quadratic"])
def test_rca_depth_is_finite_and_clamped_on_extreme_inputs(form):
    f_r = torch.tensor([0.0, -1.0, 1e-12, 0.5, 1.0, 3.0], requires_grad=True)
    mu = torch.tensor([0.0, 1e-9, 0.05, -1.0, 50.0, 0.05], requires_grad=True)
    lam = torch.tensor([100.0, -100.0, 0.0, 1.0, 0.0, 1e4], requires_grad=True)
    depth = rca_depth(f_r, mu, lam, G, form, max_depth=80.0)
    assert torch.isfinite(depth).all() and (depth > 0).all() and (depth <= 80.0).all()
    depth.sum().backward()
    for p in (f_r, mu, lam):
        assert torch.isfinite(p.grad).all()


def test_rca_depth_rejects_unknown_form():
    with pytest.raises(UserError):
        rca_depth(torch.rand(3), 0.05, 0.0, G, "cubic")


def test_rca_loss_value_mask_and_detach():
    d_r = torch.full((1, 1, 2, 2), 18.0, requires_grad=True)
    d_es = torch.full((1, 1, 2, 2), 10.0, requires_grad=True)
    loss = rca_loss(d_r, d_es, max_depth=80.0)
    assert loss.item() == pytest.approx((8 / 80) ** 2)
    loss.backward()
    assert d_es.grad is None and d_r.grad.abs().sum() > 0
    assert rca_loss(d_r, d_es, normalise=False).item() == pytest.approx(64.0)
    assert rca_loss(d_r, d_es, detach_target=False).requires_grad
    valid = torch.tensor([[[[True, False], [False, False]]]])
    other = d_r.detach().clone()
    other[0, 0, 1, 1] = 1000.0  # ignored pixel
    assert rca_loss(other, d_es, valid).item() == pytest.approx((8 / 80) ** 2)
    none = rca_loss(d_r, d_es, torch.zeros_like(valid))
    assert none.item() == 0.0 and none.requires_grad


# --------------------------------------------------------------------------- photometric
def test_ssim_is_the_box_filter_version():
    torch.manual_seed(0)
    x, y = torch.rand(1, 1, 6, 7), torch.rand(1, 1, 6, 7)
    assert torch.allclose(ssim(x, x), torch.ones_like(x), atol=1e-5)
    # Reference for an interior pixel: plain statistics over its 3×3 neighbourhood.
    px, py = x[0, 0, 2:5, 3:6].flatten(), y[0, 0, 2:5, 3:6].flatten()
    mx, my = px.mean(), py.mean()
    vx, vy = (px * px).mean() - mx ** 2, (py * py).mean() - my ** 2
    cxy = (px * py).mean() - mx * my
    c1, c2 = 0.01 ** 2, 0.03 ** 2
    ref = (2 * mx * my + c1) * (2 * cxy + c2) / ((mx ** 2 + my ** 2 + c1) * (vx + vy + c2))
    assert ssim(x, y)[0, 0, 3, 4].item() == pytest.approx(ref.item(), abs=1e-5)


def test_reprojection_error_combines_ssim_and_l1():
    # float64: in float32, E[x²] − E[x]² leaves a ~1e-8 variance that shows at the 1e-5 level.
    a = torch.full((1, 3, 5, 5), 0.2, dtype=torch.float64)
    b = torch.full((1, 3, 5, 5), 0.6, dtype=torch.float64)
    assert reprojection_error(a, a).abs().max() < 1e-9
    # Constant images: SSIM depends on the means only; L1 = 0.4.
    s = (2 * 0.2 * 0.6 + 1e-4) / (0.04 + 0.36 + 1e-4)
    expected = 0.85 * (1 - s) / 2 + 0.15 * 0.4
    assert torch.allclose(reprojection_error(a, b), torch.full((1, 1, 5, 5), expected, dtype=torch.float64), atol=1e-9)


def test_photometric_loss_is_zero_for_true_depth_and_pose():
    true = _photometric_at(1.0)
    assert true < 0.01
    assert _photometric_at(1.5) > 10 * true
    assert _photometric_at(0.7) > 10 * true


def test_min_over_sources_ignores_an_occluded_source():
    target, source, depth, aa, t, K = plane_scene()
    warped, _ = warp(source, depth, pose_vec_to_matrix(aa, t), K)
    junk = torch.rand_like(warped)
    both = torch.stack([warped, junk], 1)
    one = photometric_loss(target, warped[:, None], automask=False).loss
    assert photometric_loss(target, both, automask=False).loss == pytest.approx(one.item(), abs=1e-6)


def test_automask_selects_static_pixels():
    target, source, depth, aa, t, K = plane_scene()
    warped, _ = warp(source, depth, pose_vec_to_matrix(aa, t), K)
    # Source 0 is the target itself (static camera / repeated frame); its "warped" version has
    # moved, so the identity error wins there and those pixels are masked out.
    static = target.clone()
    moved, _ = warp(static, depth, pose_vec_to_matrix(aa, t), K)
    res = photometric_loss(target, moved[:, None], static[:, None], automask=True)
    assert res.automask.float().mean() < 0.05
    assert res.loss.item() < 1e-3
    # A truly moving source warped with the true geometry is kept almost everywhere.
    res = photometric_loss(target, warped[:, None], source[:, None], automask=True)
    assert res.automask.float().mean() > 0.9
    assert photometric_loss(target, warped[:, None], automask=False).automask is None


def test_select_channels():
    images = torch.arange(3.0).view(1, 3, 1, 1).expand(2, 3, 4, 4)
    assert select_channels(images, "R").shape == (2, 1, 4, 4)
    assert select_channels(images, "r")[0, 0, 0, 0] == 0
    assert select_channels(images, "RB")[0, :, 0, 0].tolist() == [0.0, 2.0]
    assert select_channels(images, "GB")[0, :, 0, 0].tolist() == [1.0, 2.0]
    stacked = images[:, None].expand(2, 2, 3, 4, 4)
    assert select_channels(stacked, "G")[:, :, 0].eq(1).all()
    assert select_channels(images.permute(0, 2, 3, 1), "B", dim=-1).eq(2).all()
    with pytest.raises(UserError):
        select_channels(images, "X")


# --------------------------------------------------------------------------- velocity, smoothness
def test_velocity_loss_zero_for_true_length_and_ignores_unknown():
    t = torch.tensor([[[3.0, 4.0, 0.0], [0.0, 0.0, -2.0]]], requires_grad=True)
    assert velocity_loss(t, torch.tensor([[5.0, 2.0]])).item() == pytest.approx(0.0, abs=1e-7)
    assert velocity_loss(t, torch.tensor([[4.0, float("nan")]])).item() == pytest.approx(1.0)
    none = velocity_loss(t, torch.full((1, 2), float("nan")))
    none.backward()
    assert none.item() == 0.0 and torch.isfinite(t.grad).all()
    zero = torch.zeros(1, 2, 3, requires_grad=True)
    velocity_loss(zero, torch.ones(1, 2)).backward()
    assert torch.isfinite(zero.grad).all()


def test_smoothness_constant_disparity_scale_invariance_and_edges():
    torch.manual_seed(0)
    image = torch.rand(2, 3, 8, 10)
    assert smoothness_loss(torch.full((2, 1, 8, 10), 0.3), image).item() == 0.0
    disp = torch.rand(2, 1, 8, 10) + 0.1
    base = smoothness_loss(disp, image)
    assert smoothness_loss(5 * disp, image).item() == pytest.approx(base.item(), rel=1e-5)
    assert smoothness_loss(disp, image, scale=2).item() == pytest.approx(base.item() / 4, rel=1e-6)
    # A disparity step on an image edge costs less than the same step on a flat image.
    step = torch.ones(1, 1, 8, 10)
    step[..., 5:] = 2.0
    edge = torch.zeros(1, 3, 8, 10)
    edge[..., 5:] = 1.0
    assert smoothness_loss(step, edge) < 0.5 * smoothness_loss(step, torch.zeros_like(edge))


# --------------------------------------------------------------------------- objective
def _fake_output(depth: torch.Tensor, with_ppm: bool = True, num_scales: int = 3):
    depths = [depth if i == 0 else F.interpolate(depth, scale_factor=0.5 ** i, mode="bilinear",
                                                 align_corners=False) for i in range(num_scales)]
    out = SimpleNamespace(depth=depths[0], depths=depths, disparities=[1 / d for d in depths],
                          d_r=None, f_r=None, mu=None, lam=None)
    if with_ppm:
        out.f_r = torch.rand_like(depth).clamp(0.01, 1.0)
        out.mu = torch.full_like(depth, 0.05)
        out.lam = torch.full_like(depth, 0.5)
        out.d_r = rca_depth(out.f_r, out.mu, out.lam)
    return out


def _scene_batch(depth_scale: float = 1.0):
    target, source, depth, aa, t, K = plane_scene()
    batch = {"image": target, "sources": source[:, None], "K": K,
             "distance": torch.linalg.vector_norm(t, dim=-1)[:, None]}
    d = (depth * depth_scale).requires_grad_(True)
    return batch, _fake_output(d), aa[:, None], t[:, None], d


def test_compute_losses_terms_weights_and_physics():
    cfg = LossConfig(photometric_channels="RGB")
    batch, out, aa, t, _ = _scene_batch()
    res = compute_losses(batch, out, aa, t, cfg)
    terms = res["terms"]
    assert {"photometric", "rca", "velocity", "smoothness", "automask_fraction",
            "warp_valid_fraction", "rca_valid_fraction"} <= set(terms)
    assert terms["velocity"].item() == pytest.approx(0.0, abs=1e-6)  # true translation length
    expected = sum(getattr(cfg, k) * terms[k] for k in ("photometric", "rca", "velocity", "smoothness"))
    assert res["loss"].item() == pytest.approx(expected.item(), rel=1e-5)
    wrong = compute_losses(*_scene_batch(1.5)[:4], cfg)["terms"]["photometric"]
    assert wrong > 3 * terms["photometric"]


def test_compute_losses_skips_zero_weight_and_missing_terms(monkeypatch):
    def boom(*args, **kwargs):
        raise AssertionError("a skipped term was computed")

    batch, out, aa, t, _ = _scene_batch()
    for name, fn in (("rca", "rca_loss"), ("velocity", "velocity_loss"),
                     ("smoothness", "smoothness_term"), ("photometric", "photometric_term")):
        with monkeypatch.context() as m:
            m.setattr(objective, fn, boom)
            res = compute_losses(batch, out, aa, t, LossConfig(**{name: 0.0}))
            assert name not in res["terms"]
    # No PPM → no RCA; no sources → no photometric and no velocity.
    res = compute_losses(batch, _fake_output(out.depth.detach(), with_ppm=False), aa, t, LossConfig())
    assert "rca" not in res["terms"]
    eval_batch = dict(batch, sources=torch.zeros(1, 0, 3, 48, 64), distance=torch.zeros(1, 0))
    res = compute_losses(eval_batch, out, aa[:, :0], t[:, :0], LossConfig())
    assert set(res["terms"]) & {"photometric", "velocity"} == set()
    cfg = LossConfig(photometric=0, rca=0, velocity=0, smoothness=0)
    res = compute_losses(batch, out, aa, t, cfg)
    assert res["loss"].item() == 0.0 and res["loss"].requires_grad


@pytest.mark.parametrize("kind", ["black", "saturated", "constant", "noise"])
def test_compute_losses_finite_on_degenerate_images(kind):
    torch.manual_seed(0)
    shape = (2, 3, 32, 48)
    image = {"black": torch.zeros(shape), "saturated": torch.ones(shape),
             "constant": torch.full(shape, 0.37), "noise": torch.rand(shape)}[kind]
    sources = image[:, None].repeat(1, 2, 1, 1, 1)
    if kind == "noise":
        sources = torch.rand_like(sources)
    K = torch.tensor([[30.0, 0, 23.5], [0, 30.0, 15.5], [0, 0, 1]]).expand(2, 3, 3)
    raw = torch.zeros(2, 1, 32, 48, requires_grad=True)
    depth = 1 / (10 * torch.sigmoid(raw) + 0.0125)
    out = _fake_output(depth)
    red = image[:, :1]
    out.f_r = red.clamp(1e-6, 1.0)  # the PPM at initialisation: f(R) = R
    out.d_r = rca_depth(out.f_r, out.mu, out.lam)
    aa = torch.zeros(2, 2, 3, requires_grad=True)
    t = torch.tensor([[[0.0, 0.0, 0.5], [0.0, 0.0, -0.5]]]).repeat(2, 1, 1).requires_grad_(True)
    batch = {"image": image, "sources": sources, "K": K, "distance": torch.tensor([[0.5, float("nan")]] * 2)}
    res = compute_losses(batch, out, aa, t, LossConfig(rca_detach_target=False))
    assert torch.isfinite(res["loss"])
    assert all(torch.isfinite(v) for v in res["terms"].values())
    res["loss"].backward()
    for p in (raw, aa, t):
        assert torch.isfinite(p.grad).all()


def test_compute_losses_rejects_bad_batch():
    batch, out, aa, t, _ = _scene_batch()
    with pytest.raises(UserError):
        compute_losses(dict(batch, sources=batch["sources"][..., :10]), out, aa, t, LossConfig())


def test_out_of_view_masking_changes_only_out_of_view_pixels(monkeypatch):
    """loss.mask_out_of_view: where the warp leaves the source frame the warped candidate is
    dropped (the pixel falls back to the identity candidate of the automask); every in-view
    pixel's error is exactly that of the unmasked loss, and the term is the mean of those maps."""
    import physdepth.losses.objective as objective

    batch, out, aa, t, _ = _scene_batch()
    calls: list[tuple] = []
    real = objective.photometric_loss

    def spy(*args, **kwargs):
        result = real(*args, **kwargs)
        calls.append((kwargs.get("valid"), result))
        return result

    monkeypatch.setattr(objective, "photometric_loss", spy)
    torch.manual_seed(0)   # the same automask tie-break noise in both runs
    plain = compute_losses(batch, out, aa, t, LossConfig(photometric_channels="RGB", mask_out_of_view=False))["terms"]
    plain_calls, calls[:] = list(calls), []
    torch.manual_seed(0)
    masked = compute_losses(batch, out, aa, t, LossConfig(photometric_channels="RGB", mask_out_of_view=True))["terms"]
    assert len(calls) == len(plain_calls) == len(out.disparities)
    assert 0.9 < masked["warp_valid_fraction"] < 1.0
    for (valid, m), (none, p) in zip(calls, plain_calls):
        assert none is None and valid is not None
        inside = valid.all(dim=1)                            # (B, 1, H, W): in view of every source
        assert not inside.all()
        assert torch.equal(m.error[inside], p.error[inside])
        assert (m.error[~inside] >= p.error[~inside]).all()  # only candidates were removed
        assert not torch.equal(m.error, p.error)
    per_scale = [m.error[m.counted].sum() / m.counted.sum() for _, m in calls]
    assert masked["photometric"].item() == pytest.approx(torch.stack(per_scale).mean().item(), rel=1e-6)
    assert masked["photometric"].item() != plain["photometric"].item()


def test_compute_losses_under_bf16_autocast_matches_float32():
    cfg = LossConfig(photometric_channels="RGB")
    batch, out, aa, t, _ = _scene_batch()
    terms_fp32 = compute_losses(batch, out, aa, t, cfg)["terms"]
    ref = terms_fp32["photometric"]
    half = _fake_output(out.depth.detach().bfloat16())
    with torch.autocast("cpu", dtype=torch.bfloat16):
        res = compute_losses(batch, half, aa.bfloat16(), t.bfloat16(), cfg)
    assert res["loss"].dtype == torch.float32 and torch.isfinite(res["loss"])
    # bf16 keeps 8 bits of mantissa (0.4 %): the depth it warps with moves the photometric term
    # by 0.65 % on this scene; 2 % allows for that and still catches a term computed differently
    # (a depth 1.5x off gives several times this loss, see test_compute_losses_terms_weights_and_physics).
    assert res["terms"]["photometric"].item() == pytest.approx(ref.item(), rel=0.02)
    assert res["terms"]["smoothness"].item() == pytest.approx(terms_fp32["smoothness"].item(), rel=5e-3)
    assert res["terms"]["warp_valid_fraction"].item() == terms_fp32["warp_valid_fraction"].item()


# --------------------------------------------------------------------------- mutation-tested details
def test_rca_fidelity_adds_exactly_its_weight_times_mean_abs_f_minus_red():
    """loss.rca_fidelity > 0 adds w·mean|f(R) − mean_c(red)| (f(R) kept near the radiance R):
    the total changes by exactly that, computed here by hand from the output's f_r and red."""
    torch.manual_seed(0)
    batch, out, aa, t, _ = _scene_batch()
    out.red = torch.rand(1, 3, 48, 64)                       # (B, C, H, W): averaged over C
    base_cfg = LossConfig(photometric=0.0, velocity=0.0, smoothness=0.0)
    base = compute_losses(batch, out, aa, t, base_cfg)
    assert "rca_fidelity" not in base["terms"]               # weight 0: not computed
    w = 0.7
    res = compute_losses(batch, out, aa, t, LossConfig(photometric=0.0, velocity=0.0, smoothness=0.0,
                                                       rca_fidelity=w))
    f = out.f_r.detach().numpy().astype(np.float64)[0, 0]           # (H, W)
    r = out.red.numpy().astype(np.float64)[0]                         # (3, H, W)
    by_hand = float(np.mean(np.abs(f - (r[0] + r[1] + r[2]) / 3)))
    assert by_hand > 0.05                                    # a real gap, not a vanishing term
    assert res["terms"]["rca_fidelity"].item() == pytest.approx(by_hand, rel=1e-5)
    assert res["loss"].item() - base["loss"].item() == pytest.approx(w * by_hand, rel=1e-4)
    assert res["loss"].item() == pytest.approx(res["terms"]["rca"].item() + w * by_hand, rel=1e-5)
    # The term pulls f(R) towards R: its gradient on f(R) is w·sign(f − R̄)/N.
    f_r = out.f_r.clone().requires_grad_(True)
    out.f_r = f_r
    compute_losses(batch, out, aa, t, LossConfig(photometric=0.0, velocity=0.0, smoothness=0.0, rca=1e-12,
                                                 rca_fidelity=w))["loss"].backward()
    expected = w * torch.sign(f_r.detach() - out.red.mean(1, keepdim=True)) / f_r.numel()
    assert torch.allclose(f_r.grad, expected, atol=1e-9)


def test_photometric_term_clamps_disparity_to_the_depth_range():
    """Disparities beyond [1/max_depth, 1/min_depth] warp as the range's ends: the term equals
    that of the clamped disparity, and that of a warp done here by hand at the clamped depth;
    without the clamp this scene's loss would be measurably different."""
    target, source, depth, aa, t, K = plane_scene()
    lo, hi = 4.75, 5.3                                      # the plane spans 4.47 … 5.67 m
    assert (depth < lo).float().mean() > 0.2 and (depth > hi).float().mean() > 0.2
    disp = 1.0 / depth
    cfg = LossConfig(photometric_channels="RGB", mask_out_of_view=False)   # as by_hand: no mask

    def term(d):
        torch.manual_seed(0)                                 # the same automask tie-break noise
        value, _ = objective.photometric_term(target, source[:, None], K, [d], aa[:, None], t[:, None],
                                              cfg, min_depth=lo, max_depth=hi)
        return value.item()

    def by_hand(depth_map):
        warped, _ = warp(source, depth_map, pose_vec_to_matrix(aa, t), K)
        torch.manual_seed(0)
        return photometric_loss(target, warped[:, None], source[:, None], automask=True).loss.item()

    clamped_depth = depth.clamp(lo, hi)
    assert term(disp) == pytest.approx(term(disp.clamp(1 / hi, 1 / lo)), rel=1e-6)
    assert term(disp) == pytest.approx(by_hand(clamped_depth), rel=1e-5)
    assert abs(by_hand(depth) - by_hand(clamped_depth)) > 0.2 * by_hand(clamped_depth)


def test_rca_valid_leaves_out_radiance_on_its_clamps():
    """rca_valid: f(R) on the PPM's clamp (FR_EPS, black) or at 1 (saturated) teaches nothing, nor
    does d_R on its floor or ceiling; the RCA term is the mean over the rest only."""
    from physdepth.losses.rca import rca_valid
    from physdepth.physics.attenuation import DEPTH_FLOOR, FR_EPS
    d_r = torch.tensor([[[[20.0, 20.0, 20.0, 20.0, DEPTH_FLOOR, 80.0]]]])
    f_r = torch.tensor([[[[0.5, FR_EPS, 1.0, 0.3, 0.5, 0.5]]]])
    expected = torch.tensor([[[[True, False, False, True, False, False]]]])
    assert torch.equal(rca_valid(d_r, f_r, 80.0), expected)
    assert torch.equal(rca_valid(d_r, None, 80.0), torch.tensor([[[[True] * 4 + [False, False]]]]))
    # Through the objective: saturated / black pixels with a wildly wrong d_R do not count.
    depth = torch.full((1, 1, 1, 6), 10.0)
    out = SimpleNamespace(depth=depth, depths=[depth], disparities=[1 / depth], d_r=d_r, f_r=f_r,
                          mu=None, lam=None)
    batch = {"image": torch.rand(1, 3, 1, 6)}
    res = compute_losses(batch, out, None, None, LossConfig(velocity=0.0, smoothness=0.0))
    assert res["terms"]["rca_valid_fraction"].item() == pytest.approx(2 / 6)
    assert res["terms"]["rca"].item() == pytest.approx((10 / 80) ** 2, rel=1e-6)   # |20 − 10| / 80


def test_automask_tie_break_noise_is_tiny():
    """The tie-break noise only breaks exact ties: a warped source that beats the unwarped one by
    1e-3 wins at every pixel, and the loss is that warped error to within 1e-5."""
    torch.manual_seed(0)
    target = torch.rand(2, 3, 32, 40)
    warped = (target[:, None] + 0.05 * torch.randn(2, 2, 3, 32, 40)).clamp(0, 1)
    reproj = torch.stack([reprojection_error(warped[:, s], target) for s in range(2)], 1)[:, :, 0]
    identity = reproj + 1e-3                                  # (B, S, H, W): just worse everywhere
    torch.manual_seed(1)
    res = photometric_loss(target, warped, identity=identity, automask=True)
    assert res.automask.all()
    best = reproj.min(dim=1, keepdim=True).values
    assert torch.allclose(res.error, best, atol=1e-6)
    assert res.loss.item() == pytest.approx(best.mean().item(), abs=1e-6)
    # An exact tie is broken by the noise, either way, but the error stays the tied value.
    torch.manual_seed(2)
    tie = photometric_loss(target, warped[:, :1], identity=reproj[:, :1].clone(), automask=True)
    assert 0.3 < tie.automask.float().mean().item() < 0.7
    assert (tie.error - reproj[:, :1]).abs().max().item() < 1e-4
