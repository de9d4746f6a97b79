"""Tests of the PhysDepth networks: encoders, PPM, decoder, pose net and the composed model."""
from __future__ import annotations

import math

import pytest
import timm
import torch
import torch.nn.functional as F
from safetensors.torch import save_file

from physdepth.config import PRESETS
from physdepth.errors import UserError
from physdepth.models import (DepthDecoder, PhysDepth, PhysicalPriorModule, PoseNet, ViTEncoder,
                              create_model, depth_range_constants, logits_to_depth, model_config)
from physdepth.models.pose import INIT_FORWARD
from physdepth.models.ppm import CHANNEL_SETS, F_EPS

G = 1.3938
MIN_DEPTH = 1.0 / (10.0 + 0.0125)     # 0.09988 m, the sigmoid -> 1 limit


@pytest.fixture(scope="module")
def tiny() -> PhysDepth:
    torch.manual_seed(0)
    return create_model("tiny").eval()


def _images(b: int, h: int, w: int, seed: int = 0) -> torch.Tensor:
    gen = torch.Generator().manual_seed(seed)
    return 0.02 + 0.96 * torch.rand(b, 3, h, w, generator=gen)


def _check_depth_output(out, b: int, h: int, w: int, num_scales: int = 4) -> None:
    assert out.depth.shape == (b, 1, h, w)
    assert len(out.depths) == len(out.disparities) == num_scales
    for i, (d, disp) in enumerate(zip(out.depths, out.disparities)):
        assert d.shape == (b, 1, math.ceil(h / 2 ** i), math.ceil(w / 2 ** i))
        assert torch.isfinite(d).all()
        assert d.min() > 0.0998 and d.max() <= 80.0
        torch.testing.assert_close(disp, 1.0 / d)
    assert out.depth is out.depths[0]


def test_depth_constants_are_the_papers() -> None:
    alpha, beta = depth_range_constants(0.1, 80.0)
    assert alpha == pytest.approx(10.0) and beta == pytest.approx(0.0125)
    depth, disp = logits_to_depth(torch.tensor([-50.0, 0.0, 50.0]))
    assert depth[0].item() == pytest.approx(80.0)
    assert depth[1].item() == pytest.approx(1 / (5 + 0.0125))
    assert depth[2].item() == pytest.approx(MIN_DEPTH)
    torch.testing.assert_close(disp, 1 / depth)
    with pytest.raises(UserError, match="min_depth"):
        depth_range_constants(80.0, 0.1)


def test_tiny_forward_192x640_and_ppm_at_init(tiny: PhysDepth) -> None:
    x = _images(1, 192, 640)
    with torch.no_grad():
        out = tiny(x)
    _check_depth_output(out, 1, 192, 640)
    # f(R) = R exactly at initialisation, mu and lambda start at the configured values.
    assert torch.equal(out.red, x[:, :1])
    assert torch.equal(out.f_r, x[:, :1])
    assert (out.mu > 0).all()
    torch.testing.assert_close(out.mu, torch.full_like(out.mu, 0.05))
    assert torch.equal(out.lam, torch.ones_like(out.lam))
    # d_R follows the exponential RCA form: -ln f(R)/mu + (g*lambda - 1)/mu, capped at max depth.
    expected = ((-torch.log(out.f_r) + G * out.lam - 1) / out.mu).clamp(max=80.0)
    torch.testing.assert_close(out.d_r, expected)
    assert tiny.cfg.preset == "tiny" and tiny.cfg.encoder == PRESETS["tiny"]["encoder"]


def test_non_divisible_size_is_padded_and_cropped(tiny: PhysDepth) -> None:
    x = _images(1, 100, 330, seed=1)
    with torch.no_grad():
        out = tiny(x)
        padded = tiny(F.pad(x, (0, 22, 0, 28), mode="replicate"))
    _check_depth_output(out, 1, 100, 330)
    assert out.f_r.shape == out.mu.shape == out.d_r.shape == (1, 1, 100, 330)
    # Documented behaviour: the same as running the replicate-padded image and cropping.
    torch.testing.assert_close(out.depth, padded.depth[..., :100, :330])
    torch.testing.assert_close(out.depths[3], padded.depths[3][..., :13, :42])


def test_black_and_saturated_images_give_finite_outputs(tiny: PhysDepth) -> None:
    x = torch.stack([torch.zeros(3, 64, 96), torch.ones(3, 64, 96)])
    with torch.no_grad():
        out = tiny(x)
    for t in (*out.depths, out.d_r, out.f_r, out.mu, out.lam):
        assert torch.isfinite(t).all()
    assert out.f_r[0].min() == F_EPS and out.f_r[1].max() == 1.0
    assert (out.d_r > 0).all()


@pytest.mark.parametrize("preset", [p for p in PRESETS if p not in ("tiny", "lite", "vit-tiny")])
def test_paper_presets_build_and_run(preset: str) -> None:
    torch.manual_seed(0)
    model = create_model(preset).eval()
    assert model.cfg.neck_dim == 1024 and model.neck.proj.out_features == 1024
    with torch.no_grad():
        _check_depth_output(model(_images(1, 64, 96)), 1, 64, 96)
        out = model(_images(1, 40, 70))
    _check_depth_output(out, 1, 40, 70)
    assert out.f_r.shape == (1, 1, 40, 70)


def test_without_ppm_is_the_base_model() -> None:
    base = create_model("tiny", use_ppm=False)
    assert base.ppm is None
    assert not any(name.startswith("ppm.") for name, _ in base.named_parameters())
    with torch.no_grad():
        out = base(_images(2, 64, 96))
    _check_depth_output(out, 2, 64, 96)
    assert out.d_r is None and out.f_r is None and out.mu is None and out.lam is None
    assert out.red is None


def _depth_with_noisy_ppm_features(model: PhysDepth, x: torch.Tensor):
    """The model's output with strong noise added to every PPM feature map, and the clean depth."""
    import dataclasses
    ref = model(x).depth
    handle = model.ppm.register_forward_hook(lambda mod, inp, out: dataclasses.replace(
        out, features=[f + 5.0 * torch.randn_like(f) for f in out.features]))
    try:
        return model(x), ref
    finally:
        handle.remove()


def test_ppm_features_enter_the_decoder_at_zero_weight_and_then_learn() -> None:
    """At initialisation the fused PPM features do not move the depth (the model starts as its
    base), yet the zeroed weights take a gradient, so the fusion is learnt."""
    torch.manual_seed(0)
    model = create_model("tiny").train()
    perturbed, ref = _depth_with_noisy_ppm_features(model, _images(2, 64, 96))
    torch.testing.assert_close(perturbed.depth, ref, rtol=0, atol=0)
    perturbed.depth.mean().backward()
    fused = model.decoder.merge_convs[1][0].weight              # the merge at stride 8
    extra = model.ppm.feature_channels[0]
    assert fused.grad[:, -extra:].abs().sum() > 0


def test_untrained_model_predicts_the_configured_initial_depth() -> None:
    """model.init_depth sets the heads' bias: the untrained depth is near it everywhere (a depth
    at the 0.1 m floor would make the first metric poses' flows leave the image)."""
    torch.manual_seed(0)
    with torch.no_grad():
        depth = create_model("tiny", init_depth=10.0).eval()(_images(1, 64, 96)).depth
    assert 5.0 < float(depth.median()) < 20.0
    with pytest.raises(UserError, match="init_depth=100"):
        create_model("tiny", init_depth=100.0)


def _ppm_names(ppm: PhysicalPriorModule) -> set[str]:
    return {n for n, _ in ppm.named_parameters() if not n.startswith("backbone.")}


def test_mu_and_lambda_modes_are_separate() -> None:
    x = _images(2, 64, 96)
    fixed = PhysicalPriorModule(mu_mode="fixed", lambda_mode="fixed", fixed_mu=0.2, fixed_lambda=0.5)
    out = fixed(x)
    assert torch.equal(out.mu, torch.full((2, 1, 64, 96), 0.2))
    assert torch.equal(out.lam, torch.full((2, 1, 64, 96), 0.5))
    assert not out.mu.requires_grad and not out.lam.requires_grad
    # f(R) at the default: R plus a residual from the trunk (no per-pixel tone curve, no wide head)
    assert fixed.trunk is not None and fixed.head is None and fixed.local is None
    local = PhysicalPriorModule(mu_mode="fixed", lambda_mode="fixed", fr_head="local")
    assert local.head is None and local.local is not None and local.trunk is None   # tone curve + residual

    glob = PhysicalPriorModule(mu_mode="global", lambda_mode="global", fixed_mu=0.2, fixed_lambda=0.5)
    out = glob(x)
    assert {"mu_scalar.value", "lam_scalar.value"} <= _ppm_names(glob)
    torch.testing.assert_close(out.mu, torch.full_like(out.mu, 0.2))
    (out.mu.mean() + out.lam.mean()).backward()
    assert glob.mu_scalar.value.grad is not None
    assert glob.lam_scalar.value.grad.item() == pytest.approx(1.0)

    # One learnable, one fixed: the supplement's two tables vary them one at a time.
    mixed = PhysicalPriorModule(mu_mode="fixed", lambda_mode="global", fixed_mu=0.2)
    assert mixed.mu_scalar is None and mixed.lam_scalar is not None
    out = mixed(x)
    assert not out.mu.requires_grad and out.lam.requires_grad

    pixel = PhysicalPriorModule(mu_mode="pixel", lambda_mode="pixel", fr_head="wide")
    assert pixel.head.out.out_channels == 3 and pixel.mu_scalar is None
    out = pixel(x)
    assert (out.mu > 0).all() and out.mu.requires_grad
    lam_only = PhysicalPriorModule(mu_mode="global", lambda_mode="pixel")
    assert lam_only.head.out.out_channels == 1               # the λ map alone
    torch.testing.assert_close(lam_only(x).lam, torch.ones(2, 1, 64, 96))

    with pytest.raises(UserError, match="mu_mode"):
        PhysicalPriorModule(mu_mode="per-image")
    with pytest.raises(UserError, match="fr_head"):
        PhysicalPriorModule(fr_head="huge")


def test_raw_r_input_and_no_unused_head() -> None:
    ppm = PhysicalPriorModule(input_mode="r", mu_mode="fixed", lambda_mode="fixed")
    assert ppm.head is None and _ppm_names(ppm) == set()
    x = _images(1, 64, 96)
    x[0, 0, :4, :4] = 0.0
    out = ppm(x)
    assert torch.equal(out.f_r, x[:, :1].clamp(F_EPS, 1.0))


@pytest.mark.parametrize("channels", CHANNEL_SETS)
def test_ppm_channel_sets(channels: str) -> None:
    ppm = PhysicalPriorModule(channels=channels)
    x = _images(1, 32, 64)
    out = ppm(x)
    idx = ["RGB".index(c) for c in channels]
    assert ppm.backbone.stem_0.in_channels == len(channels)
    assert torch.equal(out.red, x[:, idx])
    torch.testing.assert_close(out.f_r, x[:, idx].mean(1, keepdim=True))
    assert [f.shape[-1] for f in out.features] == [8, 4, 2]


def test_bad_channel_set_is_a_user_error() -> None:
    with pytest.raises(UserError, match="ppm_channels='NIR'"):
        create_model("tiny", ppm_channels="NIR")


def test_tiny_forward_backward_96x320_every_parameter_gets_a_finite_gradient() -> None:
    torch.manual_seed(0)
    model = create_model("tiny").train()
    x, src = _images(2, 96, 320), _images(2 * 2, 96, 320, seed=3).view(2, 2, 3, 96, 320)
    out = model(x)
    axisangle, translation = model.pose(x, src)
    loss = (sum(d.mean() for d in out.disparities) + out.d_r.mean() / 80 + out.f_r.mean()
            + out.lam.mean() + axisangle.abs().sum() + translation.abs().sum())
    loss.backward()
    missing = [n for n, p in model.named_parameters() if p.grad is None]
    assert missing == []        # DDP-safe: every parameter takes part in forward + pose
    assert all(torch.isfinite(p.grad).all() for p in model.parameters())
    first_encoder_weight = next(model.encoder.parameters())
    assert first_encoder_weight.grad.abs().sum() > 0        # the gradient reaches the encoder stem


@pytest.mark.parametrize("variant,convs", [("sfmlearner", 7), ("short", 2)])
def test_pose_net(variant: str, convs: int) -> None:
    net = PoseNet("R", variant)
    conv_layers = [m for m in net.net if isinstance(m, torch.nn.Conv2d)]
    assert len(conv_layers) == convs + 1 and conv_layers[0].in_channels == 2
    assert conv_layers[-1].kernel_size == (1, 1) and conv_layers[-1].out_channels == 6
    assert not isinstance(net.net[-1], torch.nn.ReLU)     # no activation on the last layer
    axisangle, translation = net(_images(2, 64, 96), _images(6, 64, 96).view(2, 3, 3, 64, 96))
    assert axisangle.shape == translation.shape == (2, 3, 3)
    # Untrained: no rotation and INIT_FORWARD metres straight ahead. Three sources all count as
    # later frames (ahead of the target: scene points come closer, -z).
    assert axisangle.abs().max() == 0
    forward = torch.tensor([0.0, 0.0, INIT_FORWARD])
    torch.testing.assert_close(translation, -forward.expand(2, 3, 3))
    # With [t-1, t+1] the t-1 source is behind the target: points move away from it (+z).
    _, two = net(_images(1, 64, 96), _images(2, 64, 96).unsqueeze(0))
    torch.testing.assert_close(two[0], torch.stack([forward, -forward]))
    assert PoseNet(init_forward=0.0)(_images(1, 64, 96), _images(2, 64, 96).unsqueeze(0))[1].abs().max() == 0
    with pytest.raises(UserError, match="pose_init_forward"):
        PoseNet(init_forward=float("nan"))
    with pytest.raises(UserError, match="sources"):
        net(_images(2, 64, 96), _images(2, 64, 96))
    assert PoseNet("RGB").net[0].in_channels == 6


def test_pose_pairs_are_independent() -> None:
    torch.manual_seed(0)
    net = PoseNet()
    tgt, srcs = _images(1, 64, 96), _images(2, 64, 96, seed=5).unsqueeze(0)
    both = net(tgt, srcs)
    first = net(tgt, srcs[:, :1], earlier=[True])   # the t-1 source alone
    torch.testing.assert_close(both[1][:, :1], first[1])


def test_decoder_works_without_and_with_extra_features() -> None:
    skips = {4: 8, 8: 8, 16: 8}
    feats = {s: torch.rand(1, 8, 64 // s, 96 // s) for s in skips}
    bottleneck = torch.rand(1, 16, 2, 3)
    plain = DepthDecoder(16, skips, None, [4, 4, 8, 8, 8], num_scales=4)
    depths, _ = plain(bottleneck, feats)
    assert [d.shape[-2:] for d in depths] == [(64, 96), (32, 48), (16, 24), (8, 12)]
    extra_ch = {8: 3, 16: 5, 32: 7}
    fused = DepthDecoder(16, skips, extra_ch, [4, 4, 8, 8, 8], num_scales=2)
    extra = {s: torch.rand(1, c, 64 // s, 96 // s) for s, c in extra_ch.items()}
    depths, _ = fused(bottleneck, feats, extra)
    assert len(depths) == 2 and depths[0].shape == (1, 1, 64, 96)
    assert fused.up_convs[0][0].in_channels == 16 + 7


def test_create_model_refuses_unknown_names() -> None:
    with pytest.raises(UserError, match="unknown preset 'vit-huge'"):
        create_model("vit-huge")
    with pytest.raises(UserError, match="use_pmm"):
        create_model("tiny", use_pmm=False)
    cfg = model_config("vitb32", use_ppm=False)
    assert cfg.encoder == "vit_base_patch32_224" and cfg.use_ppm is False


def test_missing_weight_files_name_the_path(tmp_path) -> None:
    missing = tmp_path / "nowhere" / "encoder.safetensors"
    with pytest.raises(UserError, match=str(missing)):
        create_model("tiny", encoder_weights=str(missing))
    with pytest.raises(UserError, match="ppm.safetensors"):
        PhysicalPriorModule(weights=str(tmp_path / "ppm.safetensors"))


def test_local_ppm_weights_load_and_adapt_the_stem(tmp_path) -> None:
    torch.manual_seed(1)
    source = timm.create_model("convnext_atto", pretrained=False)
    path = tmp_path / "convnext_atto.safetensors"
    save_file({k: v.contiguous() for k, v in source.state_dict().items()}, str(path))
    ppm = PhysicalPriorModule("convnext_atto", weights=str(path), channels="R")
    stem = source.stem[0].weight
    # in_chans = 1: timm sums the RGB kernels of the stem.
    torch.testing.assert_close(ppm.backbone.stem_0.weight, stem.sum(1, keepdim=True))
    block = "stages.2.blocks.3.conv_dw.weight"
    assert torch.equal(ppm.backbone.state_dict()[block.replace("stages.", "stages_", 1)],
                       source.state_dict()[block])
    fresh = PhysicalPriorModule("convnext_atto", channels="R")
    assert not torch.equal(fresh.backbone.stem_0.weight, ppm.backbone.stem_0.weight)


def test_local_vit_weights_load(tmp_path) -> None:
    torch.manual_seed(2)
    source = timm.create_model("vit_tiny_patch16_224", pretrained=False)
    path = tmp_path / "vit.safetensors"
    save_file({k: v.contiguous() for k, v in source.state_dict().items()}, str(path))
    enc = ViTEncoder("vit_tiny_patch16_224", weights=str(path))
    assert torch.equal(enc.backbone.patch_embed.proj.weight, source.patch_embed.proj.weight)
    assert torch.equal(enc.backbone.blocks[11].mlp.fc2.weight, source.blocks[11].mlp.fc2.weight)
    bad = tmp_path / "bad.safetensors"
    save_file({"nonsense": torch.zeros(2)}, str(bad))
    with pytest.raises(UserError, match="bad.safetensors"):
        ViTEncoder("vit_tiny_patch16_224", weights=str(bad))


def test_pose_of_an_earlier_source_is_the_inverse_of_the_forward_estimate():
    """Pairs go in temporal order: for the t-1 source the net sees (t-1, t) and the result is
    inverted, so swapping the roles of the frames inverts the motion exactly."""
    import torch

    from physdepth.geometry import pose_vec_to_matrix
    from physdepth.models.pose import PoseNet
    torch.manual_seed(0)
    net = PoseNet("R")
    a, b = torch.rand(1, 3, 64, 96), torch.rand(1, 3, 64, 96)
    ax_f, tr_f = net(a, b[:, None], earlier=[False])      # a -> b, fed as (a, b)
    ax_i, tr_i = net(b, a[:, None], earlier=[True])       # b -> a, fed as (a, b) and inverted
    T_f = pose_vec_to_matrix(ax_f[:, 0], tr_f[:, 0])
    T_i = pose_vec_to_matrix(ax_i[:, 0], tr_i[:, 0])
    assert torch.allclose(T_f @ T_i, torch.eye(4).expand(1, 4, 4), atol=1e-6)


# --- lean options (issue 16): depthwise decoder, PPM on the half-size red channel, folding ---

def _forward_flops(model: torch.nn.Module, x: torch.Tensor, prefix: str = "") -> float:
    from torch.utils.flop_counter import FlopCounterMode
    with torch.inference_mode(), FlopCounterMode(display=False) as counter:
        model(x)
    if not prefix:
        return counter.get_total_flops()
    return sum(sum(c.values()) for k, c in counter.get_flop_counts().items() if k.endswith(prefix))


def test_depthwise_decoder_keeps_the_zero_start_and_cuts_the_work() -> None:
    """decoder_block=dw: the fused PPM channels still start at zero weight (the untrained model
    is its base) and still learn, every parameter gets a gradient, and the decoder does under a
    quarter of the 3x3 decoder's FLOPs."""
    torch.manual_seed(0)
    model = create_model("tiny", decoder_block="dw").train()
    x = _images(2, 64, 96)
    perturbed, ref = _depth_with_noisy_ppm_features(model, x)
    torch.testing.assert_close(perturbed.depth, ref, rtol=0, atol=0)
    out = model(x)
    (sum(d.mean() for d in out.disparities) + out.d_r.mean() / 80 + out.f_r.mean()).backward()
    fused = model.decoder.merge_convs[1][0].weight               # the 1x1 of the stride-8 merge
    assert fused.grad[:, -model.ppm.feature_channels[0]:].abs().sum() > 0
    depth_path = [n for n, p in model.named_parameters() if p.grad is None and not n.startswith("pose_net")]
    assert depth_path == []
    x = _images(1, 96, 320)
    dense = _forward_flops(create_model("tiny").eval(), x, ".decoder")
    assert _forward_flops(model.eval(), x, ".decoder") < 0.25 * dense
    with pytest.raises(UserError, match="decoder_block"):
        create_model("tiny", decoder_block="sep")


def test_half_resolution_ppm_gives_the_same_strides_for_a_fifth_of_the_work() -> None:
    """ppm_resolution=half: stages 1-3 of the ConvNeXt on the 2x2-pooled red channel give
    features at the image's strides 8, 16, 32 (non-multiple sizes too), f(R) stays at full
    resolution, and the PPM costs under a quarter of the full-resolution one."""
    torch.manual_seed(0)
    half = PhysicalPriorModule(resolution="half").eval()
    full = PhysicalPriorModule().eval()
    x = _images(1, 70, 100)
    with torch.no_grad():
        out = half(x)
    assert [tuple(f.shape[-2:]) for f in out.features] == [(12, 16), (6, 8), (3, 4)]
    assert out.f_r.shape == (1, 1, 70, 100)
    torch.testing.assert_close(out.f_r, x[:, :1].clamp(F_EPS, 1.0))   # identity at init
    assert half.feature_channels == [c // 2 for c in full.feature_channels]
    x = _images(1, 96, 320)
    assert _forward_flops(half, x) < 0.25 * _forward_flops(full, x)
    model = create_model("tiny", ppm_resolution="half").eval()
    with torch.no_grad():
        _check_depth_output(model(_images(2, 64, 96)), 2, 64, 96)
    with pytest.raises(UserError, match="ppm_resolution"):
        PhysicalPriorModule(resolution="quarter")


def test_folding_a_reparameterisable_encoder_keeps_the_depth(tmp_path) -> None:
    """A RepViT encoder folded for inference (fold_reparameterizable) computes the same depth
    with fewer parameters, `physdepth.load` of its saved weights runs the folded graph, and a
    ResNet is left untouched."""
    import physdepth
    from physdepth.models.checkpoint import save_weights
    from physdepth.config import Config
    from physdepth.models.reparam import fold_reparameterizable
    torch.manual_seed(0)
    model = create_model("tiny", encoder="repvit_m0_9", use_ppm=False).eval()
    for m in model.modules():            # non-trivial norm statistics, so folding has work to do
        if isinstance(m, torch.nn.BatchNorm2d):
            m.running_mean.uniform_(-0.2, 0.2)
            m.running_var.uniform_(0.5, 1.5)
    x = _images(1, 64, 96)
    with torch.no_grad():
        before = model(x).depth
        n_before = sum(p.numel() for p in model.parameters())
        cfg = Config()
        cfg.model = model.cfg
        save_weights(model, cfg, tmp_path / "model.safetensors")
        loaded = physdepth.load(tmp_path / "model.safetensors")
        folded = fold_reparameterizable(model)
        after = folded(x).depth
    assert sum(p.numel() for p in folded.parameters()) < n_before
    torch.testing.assert_close(after, before, rtol=1e-4, atol=0)
    assert sum(p.numel() for p in loaded.model.parameters()) == sum(p.numel() for p in folded.parameters())
    with torch.no_grad():
        torch.testing.assert_close(loaded.model(x).depth, before, rtol=1e-4, atol=0)
    resnet = create_model("tiny", use_ppm=False).eval()
    assert fold_reparameterizable(resnet) is resnet


def test_a_layer_holding_a_module_named_fuse_is_not_folded(tmp_path) -> None:
    """The wide f(R) head keeps a sub-module called `fuse`; folding must not call it (it did:
    `physdepth.load` of the old-default rows failed), while the RepViT blocks beside it fold."""
    import physdepth
    from physdepth.models.checkpoint import save_weights
    from physdepth.config import Config
    from physdepth.models.reparam import fold_reparameterizable, has_reparameterizable
    torch.manual_seed(0)
    wide = create_model("tiny", fr_head="wide", mu_mode="pixel", lambda_mode="pixel").eval()
    assert any(isinstance(getattr(m, "fuse", None), torch.nn.Module) for m in wide.modules())
    assert not has_reparameterizable(wide)
    x = _images(1, 64, 96)
    cfg = Config()
    cfg.model = wide.cfg
    save_weights(wide, cfg, tmp_path / "model.safetensors")
    with torch.no_grad():
        torch.testing.assert_close(physdepth.load(tmp_path / "model.safetensors").model(x).depth,
                                   wide(x).depth)
    both = create_model("tiny", encoder="repvit_m0_9", fr_head="wide").eval()
    with torch.no_grad():
        before = both(x).depth
        n_before = sum(p.numel() for p in both.parameters())
        folded = fold_reparameterizable(both)
        torch.testing.assert_close(folded(x).depth, before, rtol=1e-4, atol=1e-6)
    assert sum(p.numel() for p in folded.parameters()) < n_before


def test_lite_preset_is_the_lean_combination_and_presets_do_not_leak() -> None:
    """`lite` = MobileNetV4-small base + depthwise decoder + half-size PPM; applying another
    preset afterwards restores that preset's own decoder and PPM resolution."""
    from physdepth.config import Config, apply_preset
    torch.manual_seed(0)
    model = create_model("lite").eval()
    assert model.cfg.decoder_block == "dw" and model.ppm.resolution == "half"
    with torch.no_grad():
        out = model(_images(1, 40, 70))
    _check_depth_output(out, 1, 40, 70)
    assert out.d_r.shape == (1, 1, 40, 70)
    cfg = apply_preset(apply_preset(Config(), "lite"), "tiny")
    assert (cfg.model.encoder, cfg.model.decoder_block, cfg.model.ppm_resolution) == ("resnet18", "conv", "full")
