"""f(R) from the PPM's trunk (``model.fr_head=trunk``, the default): the paper's mechanism.

f(R) is the last stage's feature upsampled, a residual on R. So RCA's gradient reaches the
ConvNeXt, and one step of RCA changes the features the decoder fuses and hence the depth, even
with d_ES detached. The local head (``fr_head=local``) is the control: there the same step
leaves the depth unchanged to the bit, which shows the comparison can tell the two apart.
"""
from __future__ import annotations

import dataclasses

import torch

from physdepth.models.build import build_model
from physdepth.config import Config, apply_overrides
from physdepth.losses.objective import compute_losses
from physdepth.models.ppm import F_EPS, _TrunkHead

_RCA_ONLY = ["loss.photometric=0", "loss.velocity=0", "loss.smoothness=0"]


def _batch(b: int = 1, h: int = 32, w: int = 64) -> dict:
    g = torch.Generator().manual_seed(1)
    image = torch.rand(b, 3, h, w, generator=g) * 0.6 + 0.2
    K = torch.tensor([[40.0, 0, w / 2], [0, 40.0, h / 2], [0, 0, 1]]).expand(b, 3, 3).clone()
    return {"image": image, "sources": image[:, None].flip(-1), "K": K,
            "distance": torch.full((b, 1), 0.8)}


def _build(overrides: list[str]) -> tuple[Config, torch.nn.Module]:
    cfg = apply_overrides(Config(), overrides)
    torch.manual_seed(0)
    return cfg, build_model(cfg)


def _rca_step(model: torch.nn.Module, cfg: Config, batch: dict) -> None:
    """One Adam step of the RCA term alone: moves the zero-initialised last conv of f(R)'s
    residual off zero (at the exact start it passes no gradient upstream)."""
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    loss_cfg = dataclasses.replace(cfg.loss, photometric=0.0, velocity=0.0, smoothness=0.0)
    compute_losses(batch, model(batch["image"]), None, None, loss_cfg)["loss"].backward()
    opt.step()


def test_trunk_is_the_default_and_f_r_equals_r_at_init() -> None:
    cfg, model = _build([])
    assert cfg.model.fr_head == "trunk"
    assert isinstance(model.ppm.trunk, _TrunkHead) and model.ppm.local is None and model.ppm.head is None
    assert model.ppm.physics_parameters() == [model.ppm.mu_scalar.value, model.ppm.lam_scalar.value]
    image = _batch()["image"]
    out = model(image)
    assert torch.equal(out.f_r, image[:, :1].clamp(F_EPS, 1.0))
    assert out.mu.unique().numel() == 1 and out.lam.unique().numel() == 1      # global μ, λ


def test_rca_gradient_reaches_the_convnext_trunk() -> None:
    cfg, model = _build(_RCA_ONLY)
    assert cfg.loss.rca_detach_target                                          # d_ES detached
    batch = _batch()
    _rca_step(model, cfg, batch)
    model.zero_grad(set_to_none=True)
    compute_losses(batch, model(batch["image"]), None, None, cfg.loss)["loss"].backward()
    head = {n: p.grad for n, p in model.ppm.trunk.named_parameters()}
    assert head and all(g is not None and float(g.abs().sum()) > 0 for g in head.values()), head.keys()
    stages = {n: p.grad for n, p in model.ppm.backbone.named_parameters() if "stages" in n}
    assert stages and all(g is not None for g in stages.values())
    names = {n.split(".")[0] for n in stages}
    assert len(names) == 3, names                       # the three stages that reach strides 8-32
    for stage in names:                                 # every stage's weights learn from RCA
        assert sum(float(g.abs().sum()) for n, g in stages.items()
                   if n.startswith(stage + ".") and n.endswith("weight")) > 0, stage
    # The decoder itself gets nothing: d_ES is detached, RCA acts through the fused features only.
    assert all(p.grad is None or float(p.grad.abs().sum()) == 0
               for n, p in model.named_parameters() if n.startswith(("decoder.", "encoder.")))


def _step_from(start: dict, cfg: Config, model: torch.nn.Module, batch: dict,
               rca: float) -> tuple[list[torch.Tensor], torch.Tensor]:
    """From ``start``, one Adam step of RCA at weight ``rca`` plus the smoothness term (which
    moves the depth network either way; the photometric term is left out for speed): the PPM
    features the decoder fuses, and the depth, after it."""
    model.load_state_dict(start)
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    loss_cfg = dataclasses.replace(cfg.loss, rca=rca, photometric=0.0, velocity=0.0, smoothness=1.0)
    loss = compute_losses(batch, model(batch["image"]), None, None, loss_cfg)["loss"]
    opt.zero_grad(set_to_none=True)
    loss.backward()
    opt.step()
    with torch.no_grad():
        return model.ppm(batch["image"]).features, model(batch["image"]).depth


def model_depth(state: dict, model: torch.nn.Module, batch: dict) -> torch.Tensor:
    model.load_state_dict(state)
    with torch.no_grad():
        return model(batch["image"]).depth


def test_one_rca_step_changes_fused_features_and_depth_with_trunk_not_with_local() -> None:
    batch = _batch()
    for head, moves in (("trunk", True), ("local", False)):
        cfg, model = _build([f"model.fr_head={head}"])
        _rca_step(model, cfg, batch)
        start = {k: v.clone() for k, v in model.state_dict().items()}
        feats1, depth1 = _step_from(start, cfg, model, batch, rca=1.0)
        feats0, depth0 = _step_from(start, cfg, model, batch, rca=0.0)
        assert not torch.equal(depth0, model_depth(start, model, batch))       # the step did move it
        same_feats = all(torch.equal(a, b) for a, b in zip(feats1, feats0))
        assert same_feats is not moves, head
        assert torch.equal(depth1, depth0) is not moves, head
