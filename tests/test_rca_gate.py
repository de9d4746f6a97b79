"""The gated attach of RCA (loss.rca_gate, loss.rca_gate_min, loss.rca_scale_invariant).

After the detached warm-up, RCA's pull on the network's depth d_ES is weighted per image by the
Spearman agreement of d_R and d_ES; the detached part that trains the PPM is never gated.
"""
from __future__ import annotations

import dataclasses
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from physdepth.models.build import build_model
from physdepth.config import Config, ConfigError, LossConfig, apply_overrides
from physdepth.losses.objective import compute_losses, loss_config_at
from physdepth.losses.rca import median_scale, rca_depth_loss, rca_gate, spearman_per_image
from physdepth.models.physdepth import model_config

pytestmark = pytest.mark.usefixtures("one_thread")   # tests/conftest.py

H, W = 32, 64
RCA_ONLY = dict(photometric=0.0, velocity=0.0, smoothness=0.0)
GATED = dict(RCA_ONLY, rca_attach_after=0, rca_attach_weight=0.5, rca_gate="spearman", rca_gate_min=0.5)


def _case(d_r_of, b: int = 2, seed: int = 0):
    """A decoder depth d_ES and a d_R = d_r_of(d_ES) (plus a path from a PPM parameter), every
    pixel RCA-valid (f(R) inside (F_EPS, 1), d_R inside the clamps)."""
    g = torch.Generator().manual_seed(seed)
    depth = (5 + 20 * torch.rand(b, 1, H, W, generator=g)).requires_grad_()
    ppm_param = torch.ones((), requires_grad=True)         # stands in for the PPM's weights
    d_r = d_r_of(depth.detach()) * ppm_param
    red = 0.2 + 0.5 * torch.rand(b, 1, H, W, generator=g)
    out = SimpleNamespace(depth=depth, depths=[depth], disparities=None, d_r=d_r, f_r=red + 0.1, red=red)
    return {"image": torch.rand(b, 3, H, W, generator=g)}, out, ppm_param


def _grads(case, cfg: LossConfig, step: int = 0):
    batch, out, ppm_param = case
    result = compute_losses(batch, out, None, None, loss_config_at(cfg, step))
    g_depth, g_ppm = torch.autograd.grad(result["loss"], [out.depth, ppm_param], allow_unused=True,
                                          retain_graph=True)   # a case serves several configs
    return g_depth, g_ppm, result


def _zero_or_none(grad) -> bool:
    return grad is None or bool((grad == 0).all())


def test_a_shut_gate_gives_the_depth_no_rca_gradient_but_the_ppm_one() -> None:
    case = _case(lambda d: 60.0 - 2.0 * d)                 # d_R anti-correlated with d_ES: rho = -1
    g_depth, g_ppm, result = _grads(case, LossConfig(**GATED))
    assert _zero_or_none(g_depth)
    assert g_ppm is not None and g_ppm.abs() > 0
    assert result["terms"]["rca_gate"] == 0
    assert result["terms"]["rca_spearman"].item() == pytest.approx(-1.0)
    # the ungated attach of before does pull on the depth in the same case
    g_plain, _, _ = _grads(case, LossConfig(**{**GATED, "rca_gate": "none"}))
    assert g_plain.abs().sum() > 0


def test_an_open_gate_pulls_on_the_depth_as_the_plain_attach_does() -> None:
    case = _case(lambda d: 2.0 * d.sqrt() + 1.0)           # monotone in d_ES: rho = 1, gate 1
    g_depth, g_ppm, result = _grads(case, LossConfig(**GATED))
    assert result["terms"]["rca_gate"].item() == pytest.approx(1.0)
    assert g_depth is not None and g_depth.abs().sum() > 0 and g_ppm.abs() > 0
    # gate 1: the depth's gradient is the attached rca_loss's, at the attach weight
    g_attached, _, _ = _grads(case, LossConfig(**{**GATED, "rca_gate": "none", "rca_attach_weight": 0.5}))
    torch.testing.assert_close(g_depth, g_attached)
    # the PPM part keeps loss.rca (1.0), not the attach weight (0.5): the split's point
    _, g_ppm_detached, _ = _grads(case, LossConfig(**RCA_ONLY))
    torch.testing.assert_close(g_ppm, g_ppm_detached)


def test_gate_is_per_image() -> None:
    def mixed(d):
        return torch.cat([60.0 - 2.0 * d[:1], 2.0 * d[1:]])   # image 0 disagrees, image 1 agrees
    g_depth, _, result = _grads(_case(mixed), LossConfig(**GATED))
    assert _zero_or_none(g_depth[0]) and g_depth[1].abs().sum() > 0
    assert result["terms"]["rca_gate"].item() == pytest.approx(0.5)


def test_gate_ramps_linearly_from_gate_min_to_one() -> None:
    g = torch.Generator().manual_seed(3)
    a = torch.rand(4, 1, 8, 8, generator=g)
    b = a + torch.linspace(0.0, 2.0, 4).view(4, 1, 1, 1) * torch.rand(4, 1, 8, 8, generator=g)
    gate, rho = rca_gate(a, b, None, "spearman", 0.2)
    expected = ((rho - 0.2) / 0.8).clamp(0, 1)
    torch.testing.assert_close(gate, expected)
    assert gate[0] == 1 and rho[0] == pytest.approx(1.0)
    few = torch.zeros_like(a, dtype=torch.bool)
    few[..., 0, :3] = True                                  # 3 valid pixels: no evidence
    assert (rca_gate(a, b, few, "spearman", 0.2)[0] == 0).all()
    assert (rca_gate(a, b, None, "open", 0.2)[0] == 1).all()


def _average_ranks(x: np.ndarray) -> np.ndarray:
    """Ranks 0..n-1 with tied values sharing the mean of their ranks (NumPy, independent of the
    torch implementation under test)."""
    ranks = np.empty(len(x))
    ranks[np.argsort(x, kind="stable")] = np.arange(len(x))
    for value in np.unique(x):
        ranks[x == value] = ranks[x == value].mean()
    return ranks


def _spearman_reference(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.corrcoef(_average_ranks(a), _average_ranks(b))[0, 1])


def test_spearman_matches_a_rank_reference_on_random_data_with_a_mask_and_ties() -> None:
    # scipy.stats.spearmanr gives 0.8696565534786727 for this pair (one tie in the second)
    assert _spearman_reference(np.array([1, 2, 3, 4, 5, 6.0]), np.array([2, 1, 4, 3, 6, 6.0])) == \
        pytest.approx(0.8696565534786727, abs=1e-12)
    rng = np.random.default_rng(0)
    a = rng.random((3, 1, 12, 20))
    b = a ** 2 + 0.3 * rng.random((3, 1, 12, 20))
    b[2] = np.round(b[2] * 4) / 4                           # many ties: average ranks
    valid = rng.random((3, 1, 12, 20)) > 0.3
    got = spearman_per_image(torch.from_numpy(a), torch.from_numpy(b), torch.from_numpy(valid))
    for i in range(3):
        m = valid[i].ravel()
        want = _spearman_reference(a[i].ravel()[m], b[i].ravel()[m])
        assert got[i].item() == pytest.approx(want, abs=1e-12)


def test_scale_invariant_loss_ignores_the_scale_of_d_r_and_the_plain_one_does_not() -> None:
    g = torch.Generator().manual_seed(1)
    d_es = (5 + 20 * torch.rand(2, 1, H, W, generator=g)).requires_grad_()
    d_r = 3 + 30 * torch.rand(2, 1, H, W, generator=g)
    for c in (0.25, 4.0):                                   # powers of 2: the alignment is exact
        torch.testing.assert_close(rca_depth_loss(c * d_r, d_es, scale_invariant=True),
                                   rca_depth_loss(d_r, d_es, scale_invariant=True))
        assert not torch.isclose(rca_depth_loss(c * d_r, d_es), rca_depth_loss(d_r, d_es))
    # aligned: the median ratio of the aligned d_R to d_ES is 1
    aligned = d_r * median_scale(d_r, d_es)
    torch.testing.assert_close(median_scale(aligned, d_es).flatten(), torch.ones(2), atol=1e-5, rtol=0)
    # and in the objective, with the gate open: the depth's gradient does not see the scale
    cfg = LossConfig(**{**GATED, "rca_gate": "open", "rca_scale_invariant": True})
    grads = []
    for c in (1.0, 4.0):
        case = _case(lambda d: c * (0.5 * d + 3.0))
        grads.append(_grads(case, cfg)[0])
    torch.testing.assert_close(grads[0], grads[1])


def test_scale_invariant_single_attached_term_too() -> None:
    cfg = LossConfig(**{**RCA_ONLY, "rca_detach_target": False, "rca_scale_invariant": True})
    values = [compute_losses(*_case(lambda d: c * (0.5 * d + 3.0))[:2], None, None, cfg)["terms"]["rca"]
              for c in (1.0, 4.0)]
    torch.testing.assert_close(values[0], values[1])


def test_before_attach_after_the_gate_changes_nothing() -> None:
    case = _case(lambda d: 2.0 * d + 1.0)
    warm = dict(RCA_ONLY, rca_attach_after=10)
    for step in (0, 9):
        plain = _grads(case, LossConfig(**warm), step)
        for gate in ("open", "spearman"):
            gated = _grads(case, LossConfig(**warm, rca_gate=gate, rca_scale_invariant=True), step)
            assert gated[0] is None and plain[0] is None             # d_ES detached
            assert torch.equal(gated[1], plain[1])
            assert torch.equal(gated[2]["loss"], plain[2]["loss"])
            assert "rca_gate" not in gated[2]["terms"]
    assert _grads(case, LossConfig(**warm, rca_gate="spearman"), 10)[0].abs().sum() > 0


@pytest.mark.parametrize("override, message", [
    ("loss.rca_gate=always", "must be one of none, open, spearman"),
    ("loss.rca_gate_min=1", r"in \[-1, 1\)"),
    ("loss.rca_gate_min=-1.5", r"in \[-1, 1\)"),
    ("loss.rca_scale_invariant=maybe", "expected true/false"),
])
def test_bad_gate_values_are_refused(override: str, message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        apply_overrides(Config(), [override])


# ---------------------------------------------------------------- a short training check
SMALL_MODEL = dict(encoder="test_resnet", ppm_encoder="test_convnext", neck_dim=32,
                   decoder_channels=[8, 8, 16, 16, 32], attention_heads=2, pose_variant="short")


def _train_two_steps(loss: LossConfig, start: dict | None) -> tuple[torch.Tensor, list[float], dict]:
    """Two Adam steps of the RCA term alone on one fixed batch from the state ``start``; the
    depth afterwards and the gate each step logged."""
    cfg = Config()
    cfg.model = model_config("tiny", **SMALL_MODEL)
    torch.manual_seed(0)
    model = build_model(cfg)
    if start is not None:
        model.load_state_dict(start)
    start = {k: v.clone() for k, v in model.state_dict().items()}
    g = torch.Generator().manual_seed(2)
    image = 0.2 + 0.6 * torch.rand(2, 3, H, W, generator=g)
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    gates = []
    for step in range(2):
        opt.zero_grad()
        result = compute_losses({"image": image}, model(image), None, None, loss_config_at(loss, step))
        result["loss"].backward()
        opt.step()
        gates.append(float(result["terms"].get("rca_gate", float("nan"))))
    model.eval()
    with torch.no_grad():
        return model(image).depth, gates, start


def test_two_training_steps_gated_attach_moves_the_depth_off_the_detached_run() -> None:
    detached, _, start = _train_two_steps(LossConfig(**RCA_ONLY), None)
    # gate_min = -1: the gate is (rho + 1) / 2, open for any rho > -1
    opened, gates, _ = _train_two_steps(LossConfig(**{**GATED, "rca_gate_min": -1.0}), start)
    assert all(gt > 0 for gt in gates)
    assert not torch.allclose(opened, detached, rtol=0, atol=1e-6)
    # a shut gate (no rho reaches 0.9999) trains exactly as the detached run does
    shut, gates, _ = _train_two_steps(LossConfig(**{**GATED, "rca_gate_min": 0.9999}), start)
    assert gates == [0.0, 0.0]
    assert torch.equal(shut, detached)


def test_gate_fields_are_config_fields_with_documented_defaults() -> None:
    loss = LossConfig()
    assert (loss.rca_gate, loss.rca_gate_min, loss.rca_scale_invariant) == ("none", 0.5, False)
    cfg = apply_overrides(Config(), ["loss.rca_gate=spearman", "loss.rca_gate_min=0.3",
                                     "loss.rca_scale_invariant=true"])
    assert dataclasses.asdict(cfg.loss)["rca_gate"] == "spearman" and cfg.loss.rca_gate_min == 0.3
