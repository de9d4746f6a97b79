"""The physical prior can carry physics: RCA at the default cannot fit an arbitrary depth, every
RCA parameter learns, the gradient can reach the depth, the clamp leaves the mask, the
Koschmieder inversion recovers fog depth, and the dark-channel prior is a usable reference."""
from __future__ import annotations

import logging
import math

import pytest
import torch
import torch.nn.functional as F

from physdepth.models.build import build_model, rca_is_inert
from physdepth.config import Config, apply_overrides
from physdepth.errors import UserError
from physdepth.losses.objective import compute_losses
from physdepth.losses.rca import rca_loss, rca_valid
from physdepth.physics.attenuation import DEPTH_FLOOR, attenuation_forward, rca_depth
from physdepth.models.ppm import PhysicalPriorModule
from physdepth.physics.dark_channel import DarkChannelPrior, dark_channel_depth, estimate_airlight


def _smooth_depth(h: int, w: int, seed: int = 0) -> torch.Tensor:
    """A random smooth depth map in [5, 40] m: coarse noise, bilinearly upsampled."""
    g = torch.Generator().manual_seed(seed)
    coarse = torch.rand(1, 1, 4, 6, generator=g)
    return 5.0 + 35.0 * F.interpolate(coarse, size=(h, w), mode="bilinear", align_corners=False)


def _fit_d_r(ppm: PhysicalPriorModule, image: torch.Tensor, target: torch.Tensor,
             steps: int = 120) -> float:
    """Train f(R), μ, λ (the backbone frozen) so that d_R matches `target`; the final mean
    relative error."""
    for p in ppm.backbone.parameters():
        p.requires_grad_(False)
    opt = torch.optim.Adam([p for p in ppm.parameters() if p.requires_grad], lr=1e-2)
    for _ in range(steps):
        out = ppm(image)
        loss = ((rca_depth(out.f_r, out.mu, out.lam) - target) / target).abs().mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    return float(loss.detach())


def test_default_rca_cannot_fit_an_arbitrary_depth_but_per_pixel_lambda_can() -> None:
    """A red texture that says nothing about a random smooth depth: a physical d_R (a global
    function of the local radiance) cannot match it, and at the default (global μ, λ, local
    f(R), pinned: the trunk head sees scene context) training stays near the best constant map.
    Per-pixel λ, or the old default (per-pixel
    μ, λ and the wide f(R) head), fits it closely: that term carried nothing physical."""
    torch.manual_seed(0)
    h, w = 32, 96
    target = _smooth_depth(h, w)
    image = (torch.rand(1, 1, h, w) * 0.5 + 0.2).expand(1, 3, h, w).clone()
    best_constant = float(((target - target.median()) / target).abs().mean())
    default = _fit_d_r(PhysicalPriorModule(fr_head="local"), image, target)
    assert default > 0.8 * best_constant
    for kwargs in (dict(lambda_mode="pixel", fr_head="local"),
                   dict(mu_mode="pixel", lambda_mode="pixel", fr_head="wide")):
        torch.manual_seed(0)
        assert _fit_d_r(PhysicalPriorModule(**kwargs), image, target) < 0.25 * default, kwargs


def test_local_f_r_sees_only_a_few_pixels() -> None:
    """Changing R more than 2 pixels away leaves f(R) untouched at the local head."""
    ppm = PhysicalPriorModule(fr_head="local")
    with torch.no_grad():
        for p in ppm.local.residual.parameters():
            p.normal_(0, 0.5)                            # a trained-looking, non-zero residual
    a = torch.rand(1, 3, 32, 64)
    b = a.clone()
    b[:, 0, :, 40:] = torch.rand(32, 24)                 # change the right part only
    fa, fb = ppm(a).f_r, ppm(b).f_r
    assert torch.equal(fa[..., :37], fb[..., :37])      # columns >= 3 px from the change
    assert not torch.equal(fa[..., 38:], fb[..., 38:])


def _batch(b: int = 2, h: int = 32, w: int = 96) -> dict:
    torch.manual_seed(1)
    image = torch.rand(b, 3, h, w) * 0.6 + 0.2
    K = torch.tensor([[50.0, 0, w / 2], [0, 50.0, h / 2], [0, 0, 1]]).expand(b, 3, 3).clone()
    return {"image": image, "sources": image[:, None].repeat(1, 2, 1, 1, 1), "K": K,
            "distance": torch.full((b, 2), 0.8)}


def _rca_grads(overrides: list[str], schedule: bool = False) -> dict[str, torch.Tensor | None]:
    """Gradients of the RCA term alone, after one Adam step (at the exact start the layers
    behind a zero-initialised output conv have a zero gradient by construction); ``schedule``:
    the loss settings of each step as training applies them (`loss_config_at`)."""
    from physdepth.losses.objective import loss_config_at
    cfg = apply_overrides(Config(), ["loss.photometric=0", "loss.velocity=0", "loss.smoothness=0",
                                     *overrides])
    model = build_model(cfg)
    batch = _batch()
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    for step in range(2):
        opt.zero_grad(set_to_none=True)
        loss_cfg = loss_config_at(cfg.loss, step) if schedule else cfg.loss
        compute_losses(batch, model(batch["image"]), None, None, loss_cfg)["loss"].backward()
        opt.step()
    return {n: p.grad for n, p in model.named_parameters()}


def test_every_rca_parameter_receives_a_gradient_at_the_local_head() -> None:
    """The local head ("strict radiance"); the trunk default: tests/test_fr_trunk.py."""
    grads = _rca_grads(["model.fr_head=local"])
    rca = {n: g for n, g in grads.items() if n.startswith("ppm.") and not n.startswith("ppm.backbone")}
    assert set(rca) >= {"ppm.mu_scalar.value", "ppm.lam_scalar.value", "ppm.local.gamma_raw",
                        "ppm.local.residual.2.weight"}
    for name, g in rca.items():
        assert g is not None and float(g.abs().sum()) > 0, name
    # Detached: nothing the depth depends on is trained by RCA — not the decoder, the encoder,
    # nor the PPM backbone whose features the decoder fuses (f(R) reads R, not those features).
    depth_path = [g for n, g in grads.items() if n.startswith(("decoder.", "encoder.", "ppm.backbone."))]
    assert all(g is None or float(g.abs().sum()) == 0 for g in depth_path)


def _train_steps(overrides: list[str], start: dict[str, torch.Tensor] | None = None,
                 steps: int = 3) -> tuple[torch.nn.Module, torch.Tensor]:
    """Build (the shared weights copied from `start` when given), then `steps` Adam steps of
    the full objective on one batch: the model and its depth on that batch."""
    cfg = apply_overrides(Config(), overrides)
    torch.manual_seed(0)
    model = build_model(cfg)
    if start is not None:
        missing = model.load_state_dict(start, strict=False).missing_keys
        assert all(k.startswith(("ppm.local", "ppm.mu_scalar", "ppm.lam_scalar")) for k in missing), missing
    batch = _batch()
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    for _ in range(steps):
        out = model(batch["image"])
        axisangle, translation = model.pose(batch["image"], batch["sources"])
        loss = compute_losses(batch, out, axisangle, translation, cfg.loss)["loss"]
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
    with torch.no_grad():
        return model, model(batch["image"]).depth


def test_detached_rca_trains_the_same_depth_network_as_ppm_alone() -> None:
    """At the local f(R) head, PhysDepth (detached) and +PPM differ in the RCA term alone. From the same weights, the
    detached term leaves the depth training untouched, to the bit; attached, it moves the depth.
    So a detached row's depth gain over base is the PPM's (the rows' starts still differ: the
    RCA heads are drawn from the same random stream before the decoder)."""
    local = "model.fr_head=local"        # with the trunk f(R) (default) detached RCA trains the PPM
    start = {k: v.clone() for k, v in _train_steps(["loss.rca=0"], steps=0)[0].state_dict().items()}
    ppm, depth_ppm = _train_steps(["loss.rca=0"], start)
    detached, depth_detached = _train_steps([local, "loss.rca=1.0", "loss.rca_detach_target=true"], start)
    _, depth_attached = _train_steps([local, "loss.rca=1.0", "loss.rca_detach_target=false"], start)
    shared = dict(ppm.named_parameters())
    for name, p in detached.named_parameters():
        if name in shared:
            assert torch.equal(p, shared[name]), name
    assert torch.equal(depth_detached, depth_ppm)
    assert not torch.equal(depth_attached, depth_ppm)


def test_rca_attaches_to_the_depth_at_its_step_and_weight() -> None:
    from physdepth.losses.objective import loss_config_at
    loss = apply_overrides(Config(), ["loss.rca_attach_after=500", "loss.rca_attach_weight=0.1"]).loss
    before, after = loss_config_at(loss, 499), loss_config_at(loss, 500)
    assert (before.rca_detach_target, before.rca) == (True, 1.0)
    assert (after.rca_detach_target, after.rca) == (False, 0.1)
    assert loss_config_at(Config().loss, 10 ** 6) == Config().loss          # default: never attaches
    # At the switch the RCA gradient reaches the decoder's depth head; before it, it does not.
    grads = _rca_grads(["loss.rca_attach_after=0", "loss.rca_detach_target=true"], schedule=True)
    assert any(g is not None and float(g.abs().sum()) > 0
               for n, g in grads.items() if n.startswith("decoder.heads"))
    with pytest.raises(UserError, match="rca_attach_weight"):
        build_model(apply_overrides(Config(), ["loss.rca_attach_weight=-1"]))


def test_attached_rca_reaches_the_decoder_depth() -> None:
    grads = _rca_grads(["loss.rca_detach_target=false"])
    decoder = [g for n, g in grads.items() if n.startswith("decoder.heads")]
    assert any(g is not None and float(g.abs().sum()) > 0 for g in decoder)


def test_ppm_without_rca_has_no_parameter_left_without_gradient() -> None:
    """+PPM (RCA off): only features are built, and every PPM parameter gets a gradient from the
    depth through the decoder fusion (DDP needs no find_unused_parameters)."""
    cfg = apply_overrides(Config(), ["loss.rca=0"])
    model = build_model(cfg)
    out = model(_batch()["image"])
    assert out.d_r is None and out.f_r is None
    out.depth.mean().backward()
    missing = [n for n, p in model.named_parameters() if n.startswith("ppm.") and p.grad is None]
    assert missing == []


def test_inert_rca_configuration_is_warned(caplog) -> None:
    inert = apply_overrides(Config(), ["model.ppm_input=r", "model.mu_mode=fixed", "model.lambda_mode=fixed"])
    with caplog.at_level(logging.WARNING, logger="physdepth.models.build"):
        model = build_model(inert)
    assert rca_is_inert(inert, model)
    assert "no trainable parameter" in caplog.text
    assert list(n for n, p in model.ppm.named_parameters() if not n.startswith("backbone")) == []
    caplog.clear()
    attached = apply_overrides(Config(), ["model.ppm_input=r", "model.mu_mode=fixed",
                                          "model.lambda_mode=fixed", "loss.rca_detach_target=false"])
    with caplog.at_level(logging.WARNING, logger="physdepth.models.build"):
        assert not rca_is_inert(attached, build_model(attached))
    assert "no trainable parameter" not in caplog.text


def test_legacy_mu_lambda_key_sets_both_modes() -> None:
    cfg = apply_overrides(Config(), ["model.mu_lambda=pixel"])
    assert (cfg.model.mu_mode, cfg.model.lambda_mode) == ("pixel", "pixel")
    assert (Config().model.mu_mode, Config().model.lambda_mode, Config().model.fr_head) == \
        ("global", "global", "trunk")


def test_pixels_on_the_d_r_clamp_leave_the_mask() -> None:
    f_r = torch.tensor([[[[1e-3 + 1e-4, 0.02, 0.5, 0.999]]]])
    d_r = rca_depth(f_r, 0.05, 1.0, max_depth=80.0)
    valid = rca_valid(d_r, f_r, 80.0)
    assert d_r[0, 0, 0, 0] == 80.0 and d_r[0, 0, 0, 1] == 80.0      # too dark: on the ceiling
    assert valid.tolist() == [[[[False, False, True, True]]]]
    # The masked loss ignores the clamped pixels: a huge error there changes nothing.
    d_es = torch.tensor([[[[1.0, 1.0, 20.0, 8.0]]]])
    ref = rca_loss(d_r, d_es, valid)
    d_es2 = d_es.clone()
    d_es2[..., :2] = 0.1
    assert float(rca_loss(d_r, d_es2, valid)) == pytest.approx(float(ref))
    low = rca_depth(torch.ones(1, 1, 1, 1), 0.05, -5.0)
    assert float(low) == pytest.approx(DEPTH_FLOOR) and not rca_valid(low, None).any()


def test_koschmieder_inversion_recovers_the_depth_of_a_synthetic_fog_frame() -> None:
    """A fog frame I = J·t + A(1 − t), t = e^(−βd), J = I0 (uniform surface), with a strip of
    sky at 1 km: the airlight is estimated from the frame alone and the inversion gives d."""
    beta, lam, g, a_true = 0.04, 0.3, 1.3938, 0.8
    h, w = 48, 120
    depth = _smooth_depth(h, w, seed=3)
    depth[..., :8, :] = 1000.0                                            # sky
    i0 = math.exp(g * lam - 1.0)
    red = attenuation_forward(depth, beta, lam, g, form="koschmieder", airlight=a_true)
    image = red.expand(1, 3, h, w).clone()
    airlight = estimate_airlight(image)[:, :1]
    assert float(airlight) == pytest.approx(a_true, abs=1e-3)
    d_r = rca_depth(red, beta, lam, g, form="koschmieder", max_depth=80.0, airlight=airlight)
    ground = depth[..., 8:, :]
    rel = ((d_r[..., 8:, :] - ground) / ground).abs()
    assert float(rel.median()) < 0.01 and float(rel.max()) < 0.05
    assert bool((d_r[..., :8, :] == 80.0).all())                         # sky: beyond the cap
    assert i0 < a_true                                                    # the foggy case: objects darker than A
    # Plain Beer–Lambert on the same frame is badly off: the airlight matters.
    plain = rca_depth(red, beta, lam, g, form="exp", max_depth=80.0)
    assert float(((plain[..., 8:, :] - ground) / ground).abs().median()) > 0.3


def test_koschmieder_model_output_carries_the_airlight_of_f_r_and_the_night_airlight() -> None:
    """A is read in the space of f(R) (where the image's dark channel is brightest), so it follows
    f(R)'s tone; on a night frame it is the paper's fixed 0.1, not the lamps."""
    from physdepth.physics.dark_channel import NIGHT_AIRLIGHT, NIGHT_MEAN, rca_airlight
    cfg = apply_overrides(Config(), ["loss.rca_form=koschmieder"])
    model = build_model(cfg)
    day = torch.rand(2, 3, 32, 64) * 0.5 + 0.3                          # mean 0.55: not night
    day[:, :, :4, :8] = torch.tensor([0.9, 0.8, 0.85]).view(3, 1, 1)     # a hazy patch: A's pixels
    out = model(day)
    assert out.airlight.shape == (2, 1, 1, 1) and bool(torch.isfinite(out.d_r).all())
    torch.testing.assert_close(out.airlight, torch.full((2, 1, 1, 1), 0.9))   # f(R) = R at init
    with torch.no_grad():
        model.ppm.trunk.out.bias.fill_(-0.2)                             # f(R) = R − 0.2
    torch.testing.assert_close(model(day).airlight, torch.full((2, 1, 1, 1), 0.7))
    night = day * 0.2                                                    # mean 0.11
    night[:, :, 10:16, 30:36] = 1.0                                      # a lamp
    assert float(night.mean()) < NIGHT_MEAN < float(day.mean())
    assert float(estimate_airlight(night)[0, 0]) == pytest.approx(1.0)   # the lamp, by the old rule
    assert torch.equal(rca_airlight(night, night[:, :1]), torch.full((2, 1, 1, 1), NIGHT_AIRLIGHT))


def test_dark_channel_prior_depth_orders_a_hazy_scene() -> None:
    """On a hazy frame of coloured surfaces (one channel dark, as the prior assumes) the
    dark-channel depth is monotone in the true depth."""
    torch.manual_seed(0)
    h, w = 60, 150
    depth = _smooth_depth(h, w, seed=5)
    j = torch.rand(1, 3, h, w) * 0.5 + 0.3
    j[:, 2] = 0.02                                                        # dark blue channel
    t = torch.exp(-0.05 * depth)
    image = j * t + 0.9 * (1 - t)
    dcp = DarkChannelPrior()
    est = dcp(image)
    assert est.shape == (1, 1, h, w) and not dcp.metric
    x, y = est.flatten().log(), depth.flatten().log()
    corr = float(torch.corrcoef(torch.stack([x, y]))[0, 1])
    assert corr > 0.9
    assert bool((dark_channel_depth(torch.zeros(1, 3, 8, 8)) > 0).all())


def test_pretrain_writes_weights_that_load_into_base_and_ppm(tmp_path) -> None:
    from safetensors.torch import load_file

    from physdepth.config import ModelConfig
    from physdepth.training.pretrain import PretrainBudget, pretrain, pretrained_overrides
    summary = pretrain(tmp_path, ModelConfig(), PretrainBudget(steps=3, height=32, width=64,
                                                               batch_size=2, val_images=2),
                       progress=False)
    assert summary["day_val_abs_rel_after"]["ppm"] > 0 and summary["cpu_seconds"] > 0
    overrides = pretrained_overrides(tmp_path)
    physdepth = build_model(apply_overrides(Config(), overrides))
    base = build_model(apply_overrides(Config(), [*overrides, "model.use_ppm=false", "loss.rca=0"]))
    enc = load_file(str(tmp_path / "encoder.safetensors"))
    ppm = load_file(str(tmp_path / "ppm.safetensors"))
    # Every tensor the built backbones hold is the file's (timm layout, any encoder: the
    # features-only names map to the plain model's first keys; the head stays the file's own).
    from physdepth.models.weights import timm_state_dict
    cfg = Config().model

    def holds(backbone, name: str, in_chans: int, file: dict) -> bool:
        mapped = timm_state_dict(backbone, name, in_chans)
        keys = list(mapped)[:len(backbone.state_dict())]
        return len(keys) > 10 and all(torch.equal(mapped[k], file[k]) for k in keys)
    assert holds(physdepth.encoder.backbone, cfg.encoder, 3, enc)
    assert holds(base.encoder.backbone, cfg.encoder, 3, enc)
    assert holds(physdepth.ppm.backbone, cfg.ppm_encoder, len(cfg.ppm_channels), ppm)
    # No random classifier is stored: the files hold what was trained (and what timm needs).
    import timm
    for name, file in ((cfg.encoder, enc), (cfg.ppm_encoder, ppm)):
        head = timm.models.get_pretrained_cfg_value(name, "classifier")
        assert head and not any(k.startswith(head + ".") for k in file), name
    # The PPM fusion starts at zero: PhysDepth from the start predicts what the base does.
    x = torch.rand(1, 3, 32, 64)
    torch.testing.assert_close(physdepth.eval()(x).depth, base.eval()(x).depth, rtol=1e-4, atol=1e-4)


def _save_run(tmp_path, overrides: list[str]):
    from physdepth.models.checkpoint import save_weights
    cfg = apply_overrides(Config(), ["data.height=32", "data.width=64", *overrides])
    torch.manual_seed(0)
    run = tmp_path / "run"
    run.mkdir()
    save_weights(build_model(cfg), cfg, run / "model.safetensors")
    return run


def test_evaluate_prints_d_r_metrics_and_runs_the_dark_channel_reference(tmp_path, capsys) -> None:
    import json

    from physdepth.cli import main
    from physdepth.data.synth.dataset import write_synthetic
    from physdepth.evaluation.metrics import depth_metrics
    from physdepth.runtime.load import load
    data = write_synthetic(tmp_path / "fog", condition="fog", sequences=3, frames=4, width=64,
                           height=32, progress=False)
    run = _save_run(tmp_path, [])
    out = tmp_path / "eval.json"
    assert main(["evaluate", "--checkpoint", str(run), "--data", f"folder:{data}", "--no-progress",
                 "--json", str(out)]) == 0
    assert "d_R (the PPM's Beer–Lambert depth" in capsys.readouterr().out
    saved = json.loads(out.read_text())
    # d_R's numbers are those of the model's own d_R map, scored independently here.
    from physdepth.data.readers.folder import FolderDataset
    ds = FolderDataset(data, "test", 32, 64, with_sources=False)
    phys = load(run).physics_predictor()
    values = [depth_metrics(phys(s["image"][None])[0, 0].numpy(), s["depth"][0].numpy()) for s in ds]
    values = [v["abs_rel"] for v in values if v is not None]
    assert saved["d_r"]["mean"]["abs_rel"] == pytest.approx(sum(values) / len(values), rel=1e-4)
    assert saved["d_r"]["mean"]["abs_rel"] != pytest.approx(saved["mean"]["abs_rel"])

    dcp_json = tmp_path / "dcp.json"
    assert main(["evaluate", "--model", "dcp", "--data", f"folder:{data}", "--height", "32",
                 "--width", "64", "--no-progress", "--json", str(dcp_json)]) == 0
    dcp = json.loads(dcp_json.read_text())["mean"]
    assert 0 < dcp["abs_rel"] < 1.5 and "d_r" not in json.loads(dcp_json.read_text())
    assert main(["evaluate", "--model", "dcp", "--data", f"folder:{data}", "--no-median-scaling",
                 "--height", "32", "--width", "64", "--no-progress"]) == 2
    assert main(["evaluate", "--checkpoint", str(run), "--model", "dcp",
                 "--data", f"folder:{data}"]) == 2                          # both: refused


def test_study_takes_the_dark_channel_reference(tmp_path) -> None:
    import json

    from physdepth.cli import main
    from physdepth.data.synth.dataset import write_synthetic
    data = write_synthetic(tmp_path / "night", condition="night", sequences=3, frames=4, width=64,
                           height=32, progress=False)
    assert main(["study", "--model", "dcp", "--data", f"folder:{data}", "--height", "32", "--width", "64",
                 "--max-images", "2", "--betas", "0,0.05", "--no-progress", "--out", str(tmp_path / "s")]) == 0
    study = json.loads((tmp_path / "s" / "study.json").read_text())
    assert list(study["models"]) == ["dcp"] and study["betas"] == [0.0, 0.05]
    dcp = study["models"]["dcp"]
    proto = study["protocol"]
    assert proto["median_scaling"] and dcp["n_images"] == 2 and len(dcp["per_image"]) == 2

    # Every per-level number is the dark-channel-prior depth of that image attenuated here by
    # hand (I·t + A·(1 − t), t = exp(−β·D), holes at the hole depth), scored under the protocol.
    import numpy as np

    from physdepth.data.readers.folder import FolderDataset
    from physdepth.evaluation.metrics import depth_metrics
    ds = FolderDataset(data, "test", 32, 64, with_sources=False)
    airlight = torch.tensor(study["airlight"], dtype=torch.float32).view(3, 1, 1)
    assert study["airlight"] == pytest.approx([0.1, 0.1, 0.1])
    for i, row in enumerate(dcp["per_image"]):
        sample = ds[i]
        image, gt = sample["image"].float(), sample["depth"].float()
        assert row["name"] == sample["name"] and gt.shape[-2:] == image.shape[-2:]
        hole_filled = torch.where(gt > 0, gt, torch.full_like(gt, float(study["hole_depth"])))
        by_hand, constant = [], None
        for beta in study["betas"]:
            t = torch.exp(-beta * hole_filled)
            hazy = image * t + airlight * (1 - t)
            pred = dark_channel_depth(hazy[None].clamp(0, 1))[0, 0].numpy()
            m = depth_metrics(pred, gt[0].numpy(), proto["min_depth"], proto["max_depth"],
                              median_scaling=True, crop=proto["crop"])
            by_hand.append(m["abs_rel"])
            constant = depth_metrics(np.ones_like(pred), gt[0].numpy(), proto["min_depth"],
                                     proto["max_depth"], median_scaling=True, crop=proto["crop"])["abs_rel"]
        assert all(math.isfinite(e) and e > 0 for e in row["abs_rel"]), row   # (DCP is poor at night)
        assert row["abs_rel"] == pytest.approx(by_hand, rel=1e-5), (row["abs_rel"], by_hand)
        # Not a constant map: a flat depth scores the same at every β (and has no ρ); DCP does not.
        assert all(abs(e - constant) > 1e-3 for e in row["abs_rel"]), (row["abs_rel"], constant)
        assert abs(by_hand[1] - by_hand[0]) > 1e-4
        assert row["rho"] == pytest.approx(1.0 if by_hand[1] > by_hand[0] else -1.0)   # two levels: ±1
    curve = np.mean([r["abs_rel"] for r in dcp["per_image"]], axis=0)
    assert dcp["curve"] == pytest.approx(curve.tolist(), rel=1e-9)
    assert dcp["score"] == pytest.approx(np.mean([r["rho"] for r in dcp["per_image"]]))
    assert dcp["n_scored"] == 2 and dcp["skipped_constant"] == 0


def test_koschmieder_rows_start_with_most_of_a_fog_frame_in_the_rca_mask() -> None:
    """At λ = 1 the start's I0 = 1.48 lies above any airlight and nearly no pixel inverts (the
    first fog run trained on an empty mask); the ablation's Koschmieder rows start I0 below A."""
    from physdepth.experiments.ablation import ROWS
    from physdepth.data.synth.dataset import SyntheticDataset
    row = next(r for r in ROWS if "Koschmieder" in r.label and "attached" in r.label)
    ds = SyntheticDataset("fog", "train", num_samples=4, height=64, width=128, seed=3, with_sources=False)
    x = torch.stack([ds[i]["image"] for i in range(4)])
    fractions = {}
    for name, overrides in (("row", list(row.overrides)), ("lambda=1", ["loss.rca_form=koschmieder"])):
        model = build_model(apply_overrides(Config(), overrides)).eval()
        with torch.no_grad():
            out = model(x)
        fractions[name] = float(rca_valid(out.d_r, out.f_r).float().mean())
    assert fractions["row"] > 0.5 and fractions["lambda=1"] < 0.1, fractions
