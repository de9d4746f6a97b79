"""Every field of physdepth.config.Config changes what PhysDepth does.

For each field a test sets a value other than the one it is compared with (usually the default)
and asserts the specific difference it makes: a model output, a state-dict shape or value, a
loss value or term, a dataset sample, what ``make_trainer`` / the LightningModule builds. A test
names the fields it shows with ``@covers(...)``; a field that cannot be shown cheaply is listed
in FIELDS_WITHOUT_BEHAVIOUR_TEST with the reason, and ``test_every_field_is_tested_or_listed``
fails for a field that is neither (a new field needs one or the other).

Kept cheap: timm's ``test_*`` backbones, the short pose net, 32x64 images, one or two synthetic
samples shared by module-scoped fixtures; no training, no download, no subprocess.

An older, weaker guard stays as an extra: an AST scan that every field's name is at least read
somewhere in physdepth/ (``test_every_config_field_is_read``).
"""
from __future__ import annotations

import ast
import copy
import dataclasses
import json
import math
import os
import random
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from torch import nn
import torch.nn.functional as F

import physdepth
import physdepth.training.module as train_mod
from physdepth.models.build import build_model
from physdepth.config import Config, LossConfig, TrainConfig, apply_overrides, config_from_dict
from physdepth.data.synth.dataset import SyntheticDataset, intrinsics
from physdepth.data.transforms import hflip_batch
from physdepth.data.readers.triplets import collate_samples
from physdepth.losses.objective import compute_losses, loss_config_at
from physdepth.losses.photometric import ssim
from physdepth.physics.attenuation import G_DEFAULT, attenuate, rca_depth
from physdepth.physics.dark_channel import scene_airlight
from physdepth.models.encoders import HierarchicalEncoder, ViTEncoder
from physdepth.models.physdepth import PhysDepth, model_config
from physdepth.models.ppm import F_EPS, _softplus_inverse, _WideHead
from physdepth.models.weights import depth_head_state, save_part_weights, timm_state_dict
from global_state import restored_global_state

pytestmark = pytest.mark.usefixtures("one_thread")   # tests/conftest.py

H, W = 32, 64
# The tiny preset's structure (ResNet pyramid + ConvNeXt PPM + neck, attention, decoder) on timm's
# test backbones; the short pose net (the full one takes ~25x longer to build).
SMALL_MODEL = dict(encoder="test_resnet", ppm_encoder="test_convnext", neck_dim=32,
                   decoder_channels=[8, 8, 16, 16, 32], attention_heads=2, pose_variant="short")
PPM_CHANNELS = [32, 48, 64]          # test_convnext stages 2-4 (strides 8, 16, 32)
ENCODER_CHANNELS = [32, 48, 192, 96]  # test_resnet at strides 4, 8, 16, 32

SECTIONS = tuple(f.name for f in dataclasses.fields(Config))
ALL_FIELDS = {f"{s}.{f.name}" for s in SECTIONS for f in dataclasses.fields(getattr(Config(), s))}

# field -> the tests that show what it changes (filled by @covers at import time)
COVERED: dict[str, list[str]] = {}

# field -> why no test shows its effect (keep this short and honest; a field that does nothing
# goes here as "BUG: ..."). Empty today: every field has a behaviour test below. Two fields are
# silently ignored in one mode (with model.host set): see the strict xfails near the end.
FIELDS_WITHOUT_BEHAVIOUR_TEST: dict[str, str] = {}


def covers(*fields: str):
    """Register the decorated test as the behaviour test of ``fields``."""
    def mark(fn):
        for name in fields:
            COVERED.setdefault(name, []).append(fn.__name__)
        return fn
    return mark


# --------------------------------------------------------------------------- helpers & fixtures
def small_config(*overrides: str, **model) -> Config:
    """Config() with the small model (plus ``model`` field overrides) at HxW, then the
    ``section.key=value`` overrides."""
    cfg = Config()
    cfg.model = model_config("tiny", **{**SMALL_MODEL, **model})
    cfg.data.height, cfg.data.width = H, W
    return apply_overrides(cfg, list(overrides))


def build(*overrides: str, seed: int = 0, **model) -> nn.Module:
    """build_model of small_config(...), random weights drawn from ``seed``."""
    torch.manual_seed(seed)
    return build_model(small_config(*overrides, **model))


_NETWORKS: dict[str, nn.Module] = {}


def network(cfg: Config, seed: int | None = None) -> nn.Module:
    """build_model(cfg, seed) (seed None: from torch's RNG at seed 0), built once per distinct
    model + loss section and seed: the data and other train fields do not change the network,
    and building it is what costs."""
    key = json.dumps([dataclasses.asdict(cfg.model), dataclasses.asdict(cfg.loss), seed])
    if key not in _NETWORKS:
        with torch.random.fork_rng(devices=[]):   # whether it was cached must not show outside
            torch.manual_seed(0)
            _NETWORKS[key] = build_model(cfg, seed=seed)
    return _NETWORKS[key]


def lit(*overrides: str) -> train_mod.PhysDepthModule:
    """The training LightningModule of small_config(*overrides) (its network from network()),
    logging switched off."""
    cfg = small_config(*overrides)
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(train_mod, "build_model", network)
        module = train_mod.PhysDepthModule(cfg.to_dict())
    module.log = module.log_dict = lambda *a, **k: None
    return module


def trainer(cfg: Config, run_dir: Path, progress: bool = False):
    return train_mod.make_trainer(cfg, run_dir, progress=progress)


def with_trainer(module: train_mod.PhysDepthModule, run_dir: Path) -> train_mod.PhysDepthModule:
    """Attach the Trainer of the module's config (what train_dataloader reads: world size, rank)."""
    module.trainer = trainer(module.cfg, run_dir)
    return module


def forward(model: nn.Module, image: torch.Tensor):
    with torch.no_grad():
        return model(image)


def pose(model: nn.Module, image: torch.Tensor, sources: torch.Tensor):
    with torch.no_grad():
        return model.pose(image, sources)


def same_weights(a: nn.Module, b: nn.Module) -> bool:
    """Equal parameters (not buffers: a forward in training mode moves BatchNorm statistics)."""
    pa, pb = dict(a.named_parameters()), dict(b.named_parameters())
    return pa.keys() == pb.keys() and all(torch.equal(pa[k], pb[k]) for k in pa)


def n_params(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


@pytest.fixture(autouse=True)
def _restore_global_state():
    """Put back what make_trainer and fit change in the process (tests/global_state.py), after each test."""
    with restored_global_state():
        yield


@pytest.fixture(scope="module")
def samples():
    """Two synthetic night samples (target, sources t-1 / t+1, K, distances, GT) at HxW."""
    data = SyntheticDataset("night", "train", 2, H, W)
    return [data[0], data[1]]


@pytest.fixture(scope="module")
def batch(samples):
    return collate_samples(samples[:1])


@pytest.fixture(scope="module")
def image(batch):
    return batch["image"]


@pytest.fixture(scope="module")
def base():
    """The comparison model: SMALL_MODEL with every other field at its default."""
    return build()


@pytest.fixture(scope="module")
def base_out(base, image):
    return forward(base, image)


@pytest.fixture(scope="module")
def base_lit():
    return lit()


# ============================================================================ model
@covers("model.preset")
def test_preset_sets_the_model_fields_of_a_config_it_is_read_into():
    lite = Config().model
    assert (lite.preset, lite.encoder, lite.decoder_block, lite.ppm_resolution) == \
        ("lite", "mobilenetv4_conv_small", "dw", "half")
    tiny = config_from_dict({"model": {"preset": "tiny"}}).model
    assert (tiny.preset, tiny.encoder, tiny.decoder_block, tiny.ppm_resolution) == \
        ("tiny", "resnet18", "conv", "full")
    big = apply_overrides(Config(), ["model.preset=vitb32"]).model
    assert (big.encoder, big.neck_dim, big.decoder_channels, big.ppm_encoder) == \
        ("vit_base_patch32_224", 1024, [32, 64, 128, 256, 512], "convnext_tiny")
    # Fields saved beside the preset (a checkpoint's config) win over it; the rest follow it, and
    # the built network with them: 3x3 convolutions (tiny) instead of depthwise ones (lite).
    own = {**SMALL_MODEL, "ppm_resolution": "full"}
    torch.manual_seed(0)
    as_tiny = build_model(config_from_dict({"model": {"preset": "tiny", **own}}))
    torch.manual_seed(0)
    as_lite = build_model(config_from_dict({"model": own}))
    assert as_tiny.encoder.channels == as_lite.encoder.channels == ENCODER_CHANNELS
    assert len(as_tiny.decoder.up_convs[0]) == 2 and len(as_lite.decoder.up_convs[0]) == 3


@covers("model.encoder")
def test_encoder_picks_the_base_backbone(base, base_out, image):
    vit = build(encoder="test_vit")
    assert isinstance(base.encoder, HierarchicalEncoder) and base.encoder.channels == ENCODER_CHANNELS
    # a ViT: its token map (64 wide, stride 16) reassembled into the decoder's skip widths
    assert isinstance(vit.encoder, ViTEncoder)
    assert vit.encoder.channels == [16, 16, 32, 64] and vit.encoder.strides == [4, 8, 16, 16]
    assert "encoder.backbone.patch_embed.proj.weight" in vit.state_dict()
    assert (base.neck.proj.in_features, vit.neck.proj.in_features) == (96, 64)
    out = forward(vit, image)
    assert out.depth.shape == base_out.depth.shape == (1, 1, H, W)
    assert not torch.allclose(out.depth, base_out.depth)


@covers("model.encoder_weights")
def test_encoder_weights_load_the_base_backbone_from_a_local_file(tmp_path, base):
    donor = build(seed=1)
    path = save_part_weights(timm_state_dict(donor.encoder.backbone, "test_resnet", 3),
                        tmp_path / "encoder.safetensors")        # `physdepth pretrain`'s format
    loaded = build(encoder_weights=str(path))                    # seed 0, as `base`
    assert same_weights(loaded.encoder, donor.encoder)
    assert not same_weights(base.encoder, donor.encoder)
    assert same_weights(loaded.decoder, base.decoder)              # only the encoder came from it


@covers("model.decoder_weights")
def test_decoder_weights_load_neck_attention_and_decoder_from_a_local_file(tmp_path, base):
    donor = build(seed=1)
    path = save_part_weights(depth_head_state(donor), tmp_path / "decoder.safetensors")
    loaded = build(decoder_weights=str(path))
    for part in ("neck", "attention", "decoder"):
        assert same_weights(getattr(loaded, part), getattr(donor, part)), part
        assert not same_weights(getattr(base, part), getattr(donor, part)), part
    assert same_weights(loaded.encoder, base.encoder) and same_weights(loaded.ppm, base.ppm)


@covers("model.neck_dim")
def test_neck_dim_sets_the_bottleneck_width(base):
    narrow = build(neck_dim=16)
    assert base.neck.proj.weight.shape == (32, 96) and narrow.neck.proj.weight.shape == (16, 96)
    assert narrow.attention.qkv.weight.shape == (48, 16)
    # the decoder's first convolution takes the neck plus the PPM's stride-32 features
    assert base.decoder.up_convs[0][0].in_channels == 32 + PPM_CHANNELS[-1]
    assert narrow.decoder.up_convs[0][0].in_channels == 16 + PPM_CHANNELS[-1]


@covers("model.decoder_channels")
def test_decoder_channels_set_the_decoder_widths(base, image):
    narrow = build(decoder_channels=[4, 8, 16, 16, 32])
    assert [h.in_channels for h in base.decoder.heads] == [8, 8, 16, 16]
    assert [h.in_channels for h in narrow.decoder.heads] == [4, 8, 16, 16]
    assert narrow.decoder.merge_convs[-1][0].out_channels == 4
    assert forward(narrow, image).depth.shape == (1, 1, H, W)


@covers("model.decoder_block")
def test_decoder_block_dw_makes_the_convolutions_depthwise_separable(base):
    dw = build(decoder_block="dw")
    conv, sep = base.decoder.up_convs[0], dw.decoder.up_convs[0]
    assert [type(m) for m in conv] == [nn.Conv2d, nn.ELU] and conv[0].kernel_size == (3, 3)
    assert [type(m) for m in sep] == [nn.Conv2d, nn.Conv2d, nn.ELU]
    assert sep[0].kernel_size == (1, 1) and sep[1].groups == sep[1].out_channels == conv[0].out_channels
    assert n_params(dw.decoder) < 0.5 * n_params(base.decoder)


@covers("model.attention_heads")
def test_attention_heads_split_the_same_weights_differently(base, base_out, image):
    four = build(attention_heads=4)
    assert (base.attention.heads, four.attention.heads) == (2, 4)
    four.load_state_dict(base.state_dict())          # same tensors: only the split differs
    x = torch.randn(1, 32, 2, 4, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        a, b = base.attention(x), four.attention(x)
    assert (a - b).abs().max() > 1e-3
    assert not torch.equal(forward(four, image).depth, base_out.depth)


@covers("model.num_scales")
def test_num_scales_sets_the_number_of_depth_outputs(base_out, image):
    assert [tuple(d.shape[-2:]) for d in base_out.depths] == [(32, 64), (16, 32), (8, 16), (4, 8)]
    two = build(num_scales=2)
    out = forward(two, image)
    assert [tuple(d.shape[-2:]) for d in out.depths] == [(32, 64), (16, 32)]
    assert len(out.disparities) == len(two.decoder.heads) == 2


@covers("model.use_ppm")
def test_use_ppm_false_is_the_base_network_alone(base, base_out, image):
    plain = build(use_ppm=False)
    out = forward(plain, image)
    assert plain.ppm is None and out.d_r is None and out.f_r is None and out.red is None
    assert base_out.d_r is not None and base_out.f_r is not None
    assert not any(k.startswith("ppm.") for k in plain.state_dict())
    assert any(k.startswith("ppm.") for k in base.state_dict())
    # no PPM features concatenated into the decoder
    assert base.decoder.up_convs[0][0].in_channels - plain.decoder.up_convs[0][0].in_channels == PPM_CHANNELS[-1]


@covers("model.input_channels")
def test_input_channels_r_makes_the_depth_blind_to_green_and_blue(base, base_out, image):
    other = image.clone()
    other[:, 1:] = torch.rand(other[:, 1:].shape, generator=torch.Generator().manual_seed(0))
    assert not torch.allclose(forward(base, other).depth, base_out.depth)
    red = build(input_channels="R")
    assert red.input_mask.flatten().tolist() == [1.0, 0.0, 0.0]
    assert torch.equal(forward(red, other).depth, forward(red, image).depth)


@covers("model.ppm_encoder")
def test_ppm_encoder_picks_the_ppm_backbone(base):
    other = build(ppm_encoder="test_convnext2")
    assert base.ppm.feature_channels == PPM_CHANNELS and other.ppm.feature_channels == [64, 96, 128]
    assert other.decoder.up_convs[0][0].in_channels == 32 + 128


@covers("model.ppm_weights")
def test_ppm_weights_load_the_ppm_backbone_from_a_local_file(tmp_path, base):
    donor = build(seed=1)
    path = save_part_weights(timm_state_dict(donor.ppm.backbone, "test_convnext", 1),
                        tmp_path / "ppm.safetensors")
    loaded = build(ppm_weights=str(path))
    assert same_weights(loaded.ppm.backbone, donor.ppm.backbone)
    assert not same_weights(base.ppm.backbone, donor.ppm.backbone)
    assert same_weights(loaded.encoder, base.encoder)


@covers("model.ppm_channels")
def test_ppm_channels_choose_what_the_ppm_sees(base, base_out, image):
    rg = build(ppm_channels="RG")
    out = forward(rg, image)
    assert base.ppm.backbone.stem_0.weight.shape[1] == 1 and rg.ppm.backbone.stem_0.weight.shape[1] == 2
    assert base_out.red.shape[1] == 1 and out.red.shape[1] == 2
    # f(R) starts as the radiance of the chosen channels (their mean for a pair)
    torch.testing.assert_close(base_out.f_r, image[:, :1].clamp(F_EPS, 1))
    torch.testing.assert_close(out.f_r, image[:, :2].mean(1, keepdim=True).clamp(F_EPS, 1))


@covers("model.ppm_resolution")
def test_ppm_resolution_half_runs_earlier_stages_on_the_pooled_channel(base, image):
    half = build(ppm_resolution="half")
    assert (base.ppm.input_stride, half.ppm.input_stride) == (1, 2)
    assert half.ppm.feature_channels == [24, 32, 48]                 # stages 1-3, not 2-4
    with torch.no_grad():
        full_feats, half_feats = base.ppm(image).features, half.ppm(image).features
    # the same image strides 8, 16, 32 either way
    assert [f.shape[-2:] for f in full_feats] == [f.shape[-2:] for f in half_feats] == \
        [(4, 8), (2, 4), (1, 2)]


@covers("model.ppm_input")
def test_ppm_input_r_makes_f_of_r_the_raw_red_channel(base, image):
    raw = build(ppm_input="r")
    assert raw.ppm.trunk is None and base.ppm.trunk is not None
    assert len(raw.ppm.physics_parameters()) == len(base.ppm.physics_parameters()) == 2   # μ, λ
    assert torch.equal(forward(raw, image).f_r, image[:, :1].clamp(F_EPS, 1))
    # the learned f(R) moves with its parameters (the trunk residual's last conv, +0.1 here); raw R cannot
    moved = copy.deepcopy(base)
    with torch.no_grad():
        moved.ppm.trunk.out.bias.fill_(0.1)
    torch.testing.assert_close(forward(moved, image).f_r, (image[:, :1] + 0.1).clamp(F_EPS, 1))


@covers("model.fr_head")
def test_fr_head_trunk_local_wide_predict_the_f_of_r_residual(base, image):
    # trunk (default): f(R) = R at init, a residual from the last stage (tests/test_fr_trunk.py)
    assert base.ppm.head is None and base.ppm.local is None and base.ppm.trunk is not None
    assert torch.equal(forward(base, image).f_r, image[:, :1].clamp(F_EPS, 1))
    # local: a tone curve (gamma = 2 here) and a 5x5 residual on R, no trunk head
    local = build(fr_head="local")
    assert local.ppm.trunk is None and len(local.ppm.physics_parameters()) == 3   # μ, λ, γ
    with torch.no_grad():
        local.ppm.local.gamma_raw.fill_(_softplus_inverse(2.0))
    torch.testing.assert_close(forward(local, image).f_r, image[:, :1].clamp(F_EPS, 1) ** 2)
    wide = build(fr_head="wide")
    assert wide.ppm.local is None and wide.ppm.trunk is None and isinstance(wide.ppm.head, _WideHead)
    assert wide.ppm.head.out.out_channels == 1
    with torch.no_grad():
        wide.ppm.head.out.bias.fill_(0.1)            # a residual of +0.1 everywhere
    torch.testing.assert_close(forward(wide, image).f_r, (image[:, :1] + 0.1).clamp(F_EPS, 1))


def _spread_head(model: nn.Module) -> nn.Module:
    """Random weights in the PPM's wide head, so a per-pixel map varies across the image."""
    with torch.no_grad():
        nn.init.normal_(model.ppm.head.out.weight, std=0.5, generator=torch.Generator().manual_seed(0))
    return model


@covers("model.mu_mode")
def test_mu_mode_fixed_global_pixel(base, base_out, image):
    names = lambda m: {n for n, _ in m.ppm.named_parameters()}           # noqa: E731
    fixed, pixel = build(mu_mode="fixed"), build(mu_mode="pixel")
    assert "mu_scalar.value" in names(base)                              # global: one learnable scalar
    assert fixed.ppm.mu_scalar is None and len(fixed.ppm.physics_parameters()) == 1
    assert not any(n.startswith("head.") for n in names(fixed))
    assert pixel.ppm.mu_scalar is None and pixel.ppm.head.out.out_channels == 1
    torch.testing.assert_close(forward(fixed, image).mu, torch.full_like(base_out.mu, 0.05))
    assert torch.unique(base_out.mu).numel() == 1                      # one value everywhere
    assert forward(_spread_head(pixel), image).mu.std() > 1e-3          # a map, not a scalar


@covers("model.lambda_mode")
def test_lambda_mode_fixed_global_pixel(base, base_out, image):
    names = lambda m: {n for n, _ in m.ppm.named_parameters()}           # noqa: E731
    fixed, pixel = build(lambda_mode="fixed"), build(lambda_mode="pixel")
    assert "lam_scalar.value" in names(base)
    assert fixed.ppm.lam_scalar is None and len(fixed.ppm.physics_parameters()) == 1
    assert pixel.ppm.lam_scalar is None and pixel.ppm.head.out.out_channels == 1
    torch.testing.assert_close(forward(fixed, image).lam, torch.ones_like(base_out.lam))
    assert torch.unique(base_out.lam).numel() == 1
    assert forward(_spread_head(pixel), image).lam.std() > 1e-3


def _unclamped(d_r: torch.Tensor, max_depth: float = 80.0, margin: float = 0.0) -> torch.Tensor:
    inside = (d_r > 1e-2) & (d_r < max_depth - margin)
    assert inside.float().mean() > 0.3          # enough of the night image to compare
    return inside


@covers("model.fixed_mu")
def test_fixed_mu_sets_mu_and_d_r_scales_as_one_over_mu(base_out, image):
    out = forward(build(fixed_mu=0.2), image)
    torch.testing.assert_close(base_out.mu, torch.full_like(base_out.mu, 0.05))
    torch.testing.assert_close(out.mu, torch.full_like(out.mu, 0.2))
    inside = _unclamped(base_out.d_r)
    # d_R = (g*lambda - 1 - ln f(R)) / mu
    torch.testing.assert_close(out.d_r[inside] * 0.2, base_out.d_r[inside] * 0.05, rtol=1e-4, atol=1e-4)


@covers("model.fixed_lambda")
def test_fixed_lambda_sets_lambda_and_shifts_d_r_by_g_delta_lambda_over_mu(base_out, image):
    out = forward(build(fixed_lambda=1.5), image)
    torch.testing.assert_close(out.lam, torch.full_like(out.lam, 1.5))
    inside = _unclamped(base_out.d_r, margin=15.0)
    shift = out.d_r[inside] - base_out.d_r[inside]
    torch.testing.assert_close(shift, torch.full_like(shift, G_DEFAULT * 0.5 / 0.05), rtol=0, atol=1e-3)


@covers("model.pose_variant")
def test_pose_variant_sets_the_pose_network_depth(base):
    full = build(pose_variant="sfmlearner")
    convs = lambda m: [c for c in m.pose_net.net if isinstance(c, nn.Conv2d)]  # noqa: E731
    assert [c.out_channels for c in convs(base)] == [16, 32, 6]
    assert [c.out_channels for c in convs(full)] == [16, 32, 64, 128, 256, 256, 256, 6]
    assert n_params(full.pose_net) > 50 * n_params(base.pose_net)


def _random_pose_head(model: nn.Module) -> nn.Module:
    model = copy.deepcopy(model)
    with torch.no_grad():
        nn.init.normal_(model.pose_net.net[-1].weight, std=0.1, generator=torch.Generator().manual_seed(0))
    return model


@covers("model.pose_channels")
def test_pose_channels_choose_what_the_pose_net_sees(base, batch):
    rgb = build(pose_channels="RGB")
    assert base.pose_net.net[0].in_channels == 2 and rgb.pose_net.net[0].in_channels == 6
    target, sources = batch["image"], batch["sources"]
    g = torch.Generator().manual_seed(1)
    other_t, other_s = target.clone(), sources.clone()
    other_t[:, 1:] = torch.rand(other_t[:, 1:].shape, generator=g)
    other_s[:, :, 1:] = torch.rand(other_s[:, :, 1:].shape, generator=g)
    red_net, rgb_net = _random_pose_head(base), _random_pose_head(rgb)
    for a, b in zip(pose(red_net, target, sources), pose(red_net, other_t, other_s)):
        assert torch.equal(a, b)                           # green and blue are not seen
    moved = [(a - b).abs().max() for a, b in zip(pose(rgb_net, target, sources), pose(rgb_net, other_t, other_s))]
    assert min(moved) > 1e-4


@covers("model.pose_translation_scale")
def test_pose_translation_scale_scales_the_translation_of_the_same_weights(base, batch):
    scaled = build(pose_translation_scale=2.0)
    # the untrained head is scaled back so both start at pose_init_forward metres
    assert base.pose_net.net[-1].bias[5].item() == pytest.approx(-0.5)
    assert scaled.pose_net.net[-1].bias[5].item() == pytest.approx(-0.25)
    tuned = _random_pose_head(base)
    scaled.load_state_dict(tuned.state_dict())
    rot1, trans1 = pose(tuned, batch["image"], batch["sources"])
    rot2, trans2 = pose(scaled, batch["image"], batch["sources"])
    assert rot1.abs().max() > 0 and trans1.abs().max() > 0
    torch.testing.assert_close(rot2, rot1)
    torch.testing.assert_close(trans2, 2.0 * trans1)


@covers("model.pose_init_forward")
def test_pose_init_forward_is_the_untrained_forward_motion(base, batch):
    far = build(pose_init_forward=1.5)
    for model, metres in ((base, 0.5), (far, 1.5)):
        rot, trans = pose(model, batch["image"], batch["sources"])
        assert torch.equal(rot, torch.zeros_like(rot))
        # t-1 -> t: forward (z decreases) by `metres`; the earlier source's motion is inverted
        torch.testing.assert_close(trans, torch.tensor([[[0.0, 0.0, metres], [0.0, 0.0, -metres]]]))


@pytest.fixture(scope="module")
def fusion():
    return build(host="resnet18")


@covers("model.host")
def test_host_plugs_the_ppm_into_a_monodepth2_resnet18(fusion, base, image):
    from physdepth.models.hosts import Monodepth2ResNet18
    from physdepth.models.plugin import FusionPlugin
    assert isinstance(base, PhysDepth)
    assert isinstance(fusion, FusionPlugin) and isinstance(fusion.host, Monodepth2ResNet18)
    assert any(k.startswith("host.encoder.layer4.") for k in fusion.state_dict())
    assert not any(k.startswith("host.") for k in base.state_dict())
    out = forward(fusion, image)
    assert out.depth.shape == (1, 1, H, W) and len(out.depths) == 4 and out.d_r is not None


@covers("model.plugin_mode")
def test_plugin_mode_refine_puts_a_residual_head_on_the_host_depth(fusion, image):
    from physdepth.models.plugin import FusionPlugin, RefinePlugin
    refine = build(host="resnet18", plugin_mode="refine")
    assert isinstance(fusion, FusionPlugin) and isinstance(refine, RefinePlugin)
    assert "head.out.weight" in refine.state_dict() and "head.out.weight" not in fusion.state_dict()
    # the refined host has one depth head (the head reads only its full-resolution depth)
    assert len(fusion.host.decoder.dispconv) == 4 and len(refine.host.decoder.dispconv) == 1
    out = forward(refine, image)
    with torch.no_grad():
        host = refine.host_depth(image)
    assert torch.equal(out.depth, host)              # zero residual at init: the host exactly
    assert len(out.depths) == 4


@covers("model.min_depth")
def test_min_depth_sets_alpha_of_the_disparity_of_the_same_weights(base, base_out, image):
    near = build(min_depth=0.5)
    near.load_state_dict(base.state_dict())
    out = forward(near, image)
    beta = 1.0 / 80.0
    # disparity = sigmoid(x) / min_depth + 1 / max_depth
    for a, b in zip(base_out.disparities, out.disparities):
        torch.testing.assert_close(b - beta, (a - beta) * (0.1 / 0.5), rtol=1e-5, atol=1e-6)
    assert out.depth.min() > 1.0 / (2.0 + beta) - 1e-6


@covers("model.max_depth")
def test_max_depth_sets_beta_of_the_disparity_and_caps_d_r(base, base_out, image):
    near = build(max_depth=40.0)
    near.load_state_dict(base.state_dict())
    out = forward(near, image)
    for a, b in zip(base_out.disparities, out.disparities):
        torch.testing.assert_close(b - 1.0 / 40.0, a - 1.0 / 80.0, rtol=1e-5, atol=1e-6)
    assert base_out.d_r.max() > 40.0 and out.d_r.max() <= 40.0


@covers("model.init_depth")
def test_init_depth_is_the_untrained_depth(base, base_out, image):
    near, unset = build(init_depth=3.0), build(init_depth=None)
    for model, out, metres in ((base, base_out, 10.0), (near, forward(near, image), 3.0)):
        p = (1.0 / metres - 1.0 / 80.0) / 10.0
        for head in model.decoder.heads:
            assert head.bias.item() == pytest.approx(math.log(p / (1.0 - p)), rel=1e-5)
        assert out.depth.median().item() == pytest.approx(metres, rel=0.15)
    # None: PyTorch's default bias, sigmoid(~0), about 2 x min_depth
    assert forward(unset, image).depth.median().item() < 0.5


# ============================================================================ loss
@pytest.fixture(scope="module")
def loss_inputs(batch, base, base_out):
    rot, trans = pose(base, batch["image"], batch["sources"])
    return batch, base_out, rot, trans


def losses(inputs, cfg: LossConfig | None = None, **fields):
    batch, out, rot, trans = inputs
    torch.manual_seed(0)                               # the automask's tie-break noise
    return compute_losses(batch, out, rot, trans, cfg or LossConfig(**fields))


WEIGHTS = ("photometric", "rca", "velocity", "smoothness")


@covers(*(f"loss.{w}" for w in WEIGHTS))
@pytest.mark.parametrize("term", WEIGHTS)
def test_a_loss_weight_scales_its_term_and_zero_skips_it(term, loss_inputs):
    w = getattr(LossConfig(), term)
    ref, heavy, off = losses(loss_inputs), losses(loss_inputs, **{term: 3.0}), losses(loss_inputs, **{term: 0.0})
    value = ref["terms"][term].item()
    assert value > 0 and heavy["terms"][term].item() == value
    assert (heavy["loss"] - ref["loss"]).item() == pytest.approx((3.0 - w) * value, rel=1e-4, abs=1e-6)
    assert term not in off["terms"]
    assert (ref["loss"] - off["loss"]).item() == pytest.approx(w * value, rel=1e-4, abs=1e-6)


@covers("loss.rca")
def test_rca_zero_builds_the_ppm_without_its_rca_outputs(base, base_out, image):
    no_rca = build("loss.rca=0")
    out = forward(no_rca, image)
    assert out.f_r is None and out.d_r is None and out.red is not None and base_out.d_r is not None
    assert no_rca.ppm.trunk is None and no_rca.ppm.physics_parameters() == []
    assert len(base.ppm.physics_parameters()) == 2


@covers("loss.photometric_channels")
def test_photometric_channels_choose_the_colour_compared(loss_inputs):
    batch, out, rot, trans = loss_inputs
    red = losses(loss_inputs)["terms"]["photometric"].item()
    green = losses(loss_inputs, photometric_channels="G")["terms"]["photometric"].item()
    assert green != pytest.approx(red, rel=1e-3)
    # G compared = R compared on frames whose red channel is their green one
    swapped = dict(batch, image=batch["image"].clone(), sources=batch["sources"].clone())
    swapped["image"][:, 0] = batch["image"][:, 1]
    swapped["sources"][:, :, 0] = batch["sources"][:, :, 1]
    assert losses((swapped, out, rot, trans))["terms"]["photometric"].item() == pytest.approx(green, rel=1e-6)


PHOTOMETRIC_ONLY = dict(rca=0.0, velocity=0.0, smoothness=0.0)


def _flat_scene(sources: list[torch.Tensor], translation: list[list[float]]):
    """A textured target at a constant 10 m, the given source frames and motions (no rotation)."""
    target = _texture(0)
    depth = torch.full((1, 1, H, W), 10.0)
    batch = {"image": target, "sources": torch.stack(sources, 1),
             "K": torch.as_tensor(intrinsics(H, W))[None], "distance": torch.ones(1, len(sources))}
    out = SimpleNamespace(depth=depth, depths=[depth], disparities=[1.0 / depth], d_r=None)
    return batch, out, torch.zeros(1, len(sources), 3), torch.tensor([translation])


def _texture(seed: int) -> torch.Tensor:
    return 0.2 + 0.6 * torch.rand(1, 3, H, W, generator=torch.Generator().manual_seed(seed))


@covers("loss.ssim_alpha")
def test_ssim_alpha_weighs_dssim_against_l1():
    target = _texture(0)
    brighter = target + 0.1                # L1 = 0.1 exactly; DSSIM small but not 0
    scene = _flat_scene([brighter, brighter], [[0.0, 0.0, 0.0]] * 2)   # no motion: warp = identity
    dssim = ((1 - ssim(brighter[:, :1], target[:, :1])) / 2).clamp(0, 1).mean().item()
    assert 1e-3 < dssim < 0.05
    for alpha in (0.85, 0.5, 0.0):
        term = losses(scene, LossConfig(**PHOTOMETRIC_ONLY, automask=False, ssim_alpha=alpha))
        assert term["terms"]["photometric"].item() == pytest.approx(alpha * dssim + (1 - alpha) * 0.1, abs=1e-5)


@covers("loss.automask")
def test_automask_ignores_pixels_that_do_not_move(batch):
    target = _texture(0)
    # the frames are identical, the pose says the camera moved 0.5 m
    scene = _flat_scene([target, target], [[0.0, 0.0, 0.5], [0.0, 0.0, -0.5]])
    masked = losses(scene, LossConfig(**PHOTOMETRIC_ONLY))
    unmasked = losses(scene, LossConfig(**PHOTOMETRIC_ONLY, automask=False))
    assert abs(masked["terms"]["photometric"].item()) < 1e-4          # the identity wins: 0 + noise
    assert masked["terms"]["automask_fraction"].item() > 0.9
    assert unmasked["terms"]["photometric"].item() > 0.02
    assert "automask_fraction" not in unmasked["terms"]


@covers("loss.mask_out_of_view")
def test_mask_out_of_view_leaves_out_samples_that_land_outside_the_source():
    target = _texture(0)
    # source 0: the target 0.1 brighter, no motion; source 1: a 1 km side step, every warped pixel
    # lands outside it (border-padded values of another texture)
    scene = _flat_scene([target + 0.1, _texture(1)], [[0.0, 0.0, 0.0], [1000.0, 0.0, 0.0]])
    cfg = dict(PHOTOMETRIC_ONLY, automask=False, ssim_alpha=0.0)       # pure L1
    kept = losses(scene, LossConfig(**cfg, mask_out_of_view=False))["terms"]
    masked = losses(scene, LossConfig(**cfg))["terms"]               # the default
    assert kept["warp_valid_fraction"].item() == masked["warp_valid_fraction"].item() == 0.5
    assert masked["photometric"].item() == pytest.approx(0.1, abs=1e-5)   # source 0 alone
    assert kept["photometric"].item() < 0.1 - 5e-3        # out-of-view samples won the minimum


@covers("loss.photometric_resolution")
def test_photometric_resolution_scale_takes_each_scales_error_at_that_scales_size():
    target = _texture(0)
    source = torch.roll(target, 4, dims=-1)            # source(u + 4 px) = target(u): a side step
    tx = 4 * 10.0 / float(intrinsics(H, W)[0, 0])      # of 4 px at the scene's 10 m
    batch, out, rot, trans = _flat_scene([source], [[tx, 0.0, 0.0]])
    half = torch.full((1, 1, H // 2, W // 2), 14.0)      # a coarse scale 1.4x too far
    out.depths, out.disparities = [out.depth, half], [1.0 / out.depth, 1.0 / half]
    cfg = dict(PHOTOMETRIC_ONLY, automask=False, ssim_alpha=0.0)       # out-of-view masked: the default
    scaled = losses((batch, out, rot, trans), LossConfig(**cfg, photometric_resolution="scale"))
    upsampled = losses((batch, out, rot, trans), LossConfig(**cfg))
    # The same two errors by hand: full size at 10 m, and the images halved (2x2 means) with
    # K halved, at 14 m, each as its own single-scale loss.
    fine = SimpleNamespace(depth=out.depth, depths=[out.depth], disparities=[1.0 / out.depth], d_r=None)
    coarse_batch = {"image": F.avg_pool2d(batch["image"], 2),
                    "sources": F.avg_pool2d(batch["sources"].flatten(0, 1), 2)[:, None],
                    "K": batch["K"] * torch.tensor([[0.5], [0.5], [1.0]]), "distance": batch["distance"]}
    coarse = SimpleNamespace(depth=half, depths=[half], disparities=[1.0 / half], d_r=None)
    at_full = losses((batch, fine, rot, trans), LossConfig(**cfg))["terms"]["photometric"].item()
    at_half = losses((coarse_batch, coarse, rot, trans), LossConfig(**cfg))["terms"]["photometric"].item()
    assert at_full < 1e-5                              # the true depth and motion: the images agree
    assert at_half > 0.05                              # 1.4x too far: a 1.1 px miss at half size
    assert scaled["terms"]["photometric"].item() == pytest.approx((at_full + at_half) / 2, abs=1e-6)
    # full (the default) takes the coarse depth's error at full size: another number
    assert abs(upsampled["terms"]["photometric"].item() - scaled["terms"]["photometric"].item()) > 1e-3
    # at the true depth the halved K puts the 2 px step where the halved source has it
    out.depths, out.disparities = [out.depth, half / 1.4], [1.0 / out.depth, 1.4 / half]
    assert losses((batch, out, rot, trans), LossConfig(**cfg, photometric_resolution="scale"))[
        "terms"]["photometric"].item() < 1e-5


@covers("loss.rca_form")
def test_rca_form_chooses_the_attenuation_model_of_d_r(base, base_out, image):
    linear = build("loss.rca_form=linear")
    out = forward(linear, image)
    assert (base.rca_form, linear.rca_form) == ("exp", "linear")
    for o, form in ((base_out, "exp"), (out, "linear")):
        torch.testing.assert_close(o.d_r, rca_depth(o.f_r, o.mu, o.lam, g=G_DEFAULT, form=form, max_depth=80.0))
    assert (out.d_r - base_out.d_r).abs().max() > 1.0


@covers("loss.g")
def test_g_shifts_d_r_by_delta_g_lambda_over_mu(base_out, image):
    model = build("loss.g=1.5")
    assert model.rca_g == 1.5
    out = forward(model, image)
    inside = _unclamped(base_out.d_r, margin=3.0)
    shift = out.d_r[inside] - base_out.d_r[inside]
    torch.testing.assert_close(shift, torch.full_like(shift, (1.5 - G_DEFAULT) * 1.0 / 0.05), rtol=0, atol=1e-3)


RCA_ONLY = dict(photometric=0.0, velocity=0.0, smoothness=0.0)


def _rca_case():
    """A decoder depth that takes gradients, a d_R and f(R) = R + 0.1 (all pixels valid)."""
    g = torch.Generator().manual_seed(0)
    depth = (5 + 20 * torch.rand(1, 1, H, W, generator=g)).requires_grad_()
    d_r = (5 + 20 * torch.rand(1, 1, H, W, generator=g)).requires_grad_()
    red = 0.2 + 0.5 * torch.rand(1, 1, H, W, generator=g)
    f_r = (red + 0.1).requires_grad_()
    out = SimpleNamespace(depth=depth, depths=[depth], disparities=None, d_r=d_r, f_r=f_r, red=red)
    return {"image": torch.rand(1, 3, H, W, generator=g)}, out


def _rca(case, cfg: LossConfig):
    batch, out = case
    return compute_losses(batch, out, None, None, cfg)


def _depth_grad(case, cfg: LossConfig):
    (grad,) = torch.autograd.grad(_rca(case, cfg)["loss"], case[1].depth, allow_unused=True)
    return grad


@covers("loss.rca_detach_target")
def test_rca_detach_target_false_lets_the_rca_gradient_reach_the_depth():
    case = _rca_case()
    _, out = case
    assert _depth_grad(case, LossConfig(**RCA_ONLY)) is None
    grad = _depth_grad(case, LossConfig(**RCA_ONLY, rca_detach_target=False))
    # d/dd mean(((d_r - d) / 80)^2) = 2 (d - d_r) / (80^2 N)
    expected = 2 * (out.depth - out.d_r).detach() / (80.0 ** 2 * out.depth.numel())
    torch.testing.assert_close(grad, expected)


@covers("loss.rca_attach_after")
def test_rca_attach_after_attaches_the_depth_from_that_step_on():
    case = _rca_case()
    cfg = LossConfig(**RCA_ONLY, rca_attach_after=5)
    assert _depth_grad(case, loss_config_at(cfg, 4)) is None
    assert _depth_grad(case, loss_config_at(cfg, 5)).abs().sum() > 0
    assert _depth_grad(case, loss_config_at(LossConfig(**RCA_ONLY), 10 ** 6)) is None   # -1: never


@covers("loss.rca_attach_weight")
def test_rca_attach_weight_is_the_rca_weight_once_attached():
    case = _rca_case()
    cfg = LossConfig(**RCA_ONLY, rca_attach_after=5, rca_attach_weight=3.0)
    before, after = _rca(case, loss_config_at(cfg, 4)), _rca(case, loss_config_at(cfg, 5))
    term = before["terms"]["rca"].item()
    assert before["loss"].item() == pytest.approx(1.0 * term, rel=1e-6)
    assert after["loss"].item() == pytest.approx(3.0 * term, rel=1e-6)
    unset = _rca(case, loss_config_at(LossConfig(**RCA_ONLY, rca_attach_after=5), 5))   # None: loss.rca
    assert unset["loss"].item() == pytest.approx(1.0 * term, rel=1e-6)


@covers("loss.rca_gate", "loss.rca_gate_min")
def test_rca_gate_weights_the_attached_depth_pull_by_rank_agreement():
    case = _rca_case()          # d_R and d_ES independent: rho near 0
    _, out = case
    attach = dict(RCA_ONLY, rca_attach_after=0, rca_attach_weight=1.0)
    plain = _depth_grad(case, loss_config_at(LossConfig(**attach), 0))
    opened = _depth_grad(case, loss_config_at(LossConfig(**attach, rca_gate="open"), 0))
    torch.testing.assert_close(opened, plain)
    shut = _depth_grad(case, loss_config_at(LossConfig(**attach, rca_gate="spearman"), 0))    # min 0.5
    assert shut is None or bool((shut == 0).all())
    low = _depth_grad(case, loss_config_at(LossConfig(**attach, rca_gate="spearman", rca_gate_min=-1.0), 0))
    from physdepth.losses.rca import spearman_per_image
    rho = spearman_per_image(out.d_r, out.depth).item()
    torch.testing.assert_close(low, plain * (rho + 1) / 2)


@covers("loss.rca_scale_invariant")
def test_rca_scale_invariant_compares_the_attached_depth_with_a_median_aligned_d_r():
    case = _rca_case()
    _, out = case
    attached = dict(RCA_ONLY, rca_detach_target=False)
    plain = _rca(case, LossConfig(**attached))["terms"]["rca"]
    aligned = _rca(case, LossConfig(**attached, rca_scale_invariant=True))["terms"]["rca"]
    ratio = (out.depth / out.d_r).detach().flatten().median()
    want = (((out.d_r * ratio - out.depth) / 80.0) ** 2).mean()
    torch.testing.assert_close(aligned, want.detach())
    assert not torch.isclose(aligned, plain)


@covers("loss.rca_fidelity")
def test_rca_fidelity_adds_the_weighted_distance_of_f_of_r_from_r():
    case = _rca_case()
    ref = _rca(case, LossConfig(**RCA_ONLY))
    fid = _rca(case, LossConfig(**RCA_ONLY, rca_fidelity=2.0))
    assert "rca_fidelity" not in ref["terms"]
    assert fid["terms"]["rca_fidelity"].item() == pytest.approx(0.1, abs=1e-6)   # f(R) = R + 0.1
    assert (fid["loss"] - ref["loss"]).item() == pytest.approx(2.0 * 0.1, abs=1e-6)
    # its gradient pulls f(R) back towards R: 2.0 * sign(f(R) - R) / N on every pixel
    (grad,) = torch.autograd.grad(fid["loss"] - ref["loss"], case[1].f_r)
    torch.testing.assert_close(grad, torch.full_like(grad, 2.0 / grad.numel()))


@covers("loss.rca_normalise")
def test_rca_normalise_divides_the_depths_by_max_depth():
    case = _rca_case()
    norm = _rca(case, LossConfig(**RCA_ONLY))["terms"]["rca"].item()
    raw = _rca(case, LossConfig(**RCA_ONLY, rca_normalise=False))["terms"]["rca"].item()
    assert raw == pytest.approx(norm * 80.0 ** 2, rel=1e-5)


# ============================================================================ data
@covers("data.spec")
def test_spec_picks_the_data(base_lit, samples):
    assert base_lit._dataset("train", True, 1).condition == "night"
    night_sample = samples[0]                    # = the default module's first training sample
    fog_sample = lit("data.spec=synth:fog")._dataset("train", True, 1)[0]
    assert (night_sample["condition"], fog_sample["condition"]) == ("night", "fog")
    assert torch.equal(night_sample["depth"], fog_sample["depth"])        # the same street ...
    assert (night_sample["image"] - fog_sample["image"]).abs().mean() > 0.05   # ... in fog


@covers("data.height", "data.width")
@pytest.mark.parametrize("field, size", [("height", (24, W)), ("width", (H, 48))])
def test_height_and_width_set_the_sample_size(field, size, samples):
    value = size[0] if field == "height" else size[1]
    sample = lit(f"data.{field}={value}")._dataset("train", True, 1)[0]
    assert samples[0]["image"].shape == (3, H, W)
    assert sample["image"].shape == (3, *size) and sample["sources"].shape == (2, 3, *size)
    assert sample["depth"].shape == (1, *size)
    np.testing.assert_allclose(sample["K"].numpy(), intrinsics(*size), rtol=1e-6)


@covers("data.batch_size")
def test_batch_size_sets_the_loaders_and_the_validation_batches(tmp_path, base_lit):
    default = with_trainer(base_lit, tmp_path)
    three = with_trainer(lit("data.batch_size=3"), tmp_path)
    assert (default.train_dataloader().batch_size, three.train_dataloader().batch_size) == (4, 3)
    assert len(three.train_dataloader().sampler) == 1000 * 3         # max_steps batches
    assert three.val_dataloader().batch_size == 3
    assert (default.trainer.limit_val_batches, three.trainer.limit_val_batches) == (16, 22)   # ceil(64 / bs)


@covers("data.num_workers")
def test_num_workers_sets_the_train_loaders_workers(tmp_path, base_lit):
    assert with_trainer(base_lit, tmp_path).train_dataloader().num_workers == 1
    assert with_trainer(lit("data.num_workers=0"), tmp_path).train_dataloader().num_workers == 0


@covers("data.train_samples")
def test_train_samples_sets_the_training_set_the_sampler_draws_from(tmp_path, base_lit):
    assert len(with_trainer(base_lit, tmp_path).train_dataloader().dataset) == 4000
    loader = with_trainer(lit("data.train_samples=5", "train.max_steps=3"), tmp_path).train_dataloader()
    order = list(loader.sampler)
    assert len(loader.dataset) == 5 and len(order) == 12
    assert sorted(order[:5]) == sorted(order[5:10]) == list(range(5))   # a reshuffle per pass


@covers("data.val_samples")
def test_val_samples_sets_the_validation_set(tmp_path, base_lit):
    assert len(base_lit.val_dataloader().dataset) == 64
    three = lit("data.val_samples=3")
    assert len(three.val_dataloader().dataset) == 3
    assert trainer(three.cfg, tmp_path).limit_val_batches == 1              # ceil(3 / 4)


@pytest.fixture(scope="module")
def weights_file(tmp_path_factory):
    from physdepth.models.checkpoint import save_weights as save_run
    cfg = small_config()
    path = tmp_path_factory.mktemp("run") / "model.safetensors"
    torch.manual_seed(0)
    save_run(build_model(cfg), cfg, path)
    return path


@covers("data.test_samples", "train.predictions_to_write")
def test_test_samples_and_predictions_to_write_shape_the_final_evaluation(tmp_path, capsys):
    from physdepth.models.checkpoint import save_weights as save_run
    from physdepth.cli.commands.train import evaluate_run
    cfg = small_config("data.test_samples=2", "train.predictions_to_write=1")
    torch.manual_seed(0)
    save_run(build_model(cfg), cfg, tmp_path / "model.safetensors")
    summary = evaluate_run(tmp_path, cfg)
    capsys.readouterr()
    # 2 test images scored, not the default 64; 1 picture written, not min(4, 2)
    assert (Config().data.test_samples, Config().train.predictions_to_write) == (64, 4)
    assert summary["count"] == 2 and summary["skipped"] == 0
    assert len(list((tmp_path / "predictions").glob("*.png"))) == 1


def _attenuated(batch: dict, max_beta: float, seed: int = 0) -> torch.Tensor:
    """What Model B's network input should be: the target frame attenuated with beta drawn as
    the module draws it (torch.rand(B) * max_beta from the step's own stream: train.seed,
    "attenuation", step 0, rank 0), holes at the protocol's 80 m."""
    from physdepth.rng import stream_generator
    from physdepth.physics.attenuation import attenuate
    betas = torch.rand(batch["image"].shape[0], generator=stream_generator(seed, "attenuation", 0, 0))
    betas = betas.mul(max_beta).tolist()
    return torch.stack([attenuate(img, d, b, max_depth=80.0)
                        for img, d, b in zip(batch["image"], batch["depth"], betas)]).clamp(0, 1)


def _network_input(module, batch: dict) -> torch.Tensor:
    torch.manual_seed(1)      # the global RNG's state must not matter (the draw has its own stream)
    return module._network_input(batch)


# The attenuation of the records before Model B's fix (ground-truth depth, A = 0.1), whose draws
# _attenuated reproduces; the defaults (own depth, the frame's airlight) are shown further down.
OLD_MODEL_B = ("data.augment_depth=gt", "data.augment_airlight=dark")


@covers("data.augment_attenuation")
def test_augment_attenuation_shows_the_network_a_hazier_frame(base_lit, batch):
    assert _network_input(base_lit, batch) is batch["image"]
    got = _network_input(lit("data.augment_attenuation=true", *OLD_MODEL_B), batch)
    assert torch.equal(got, _attenuated(batch, 0.05))
    assert (got - batch["image"]).abs().mean() > 1e-2


@covers("data.augment_max_beta")
def test_augment_max_beta_scales_the_attenuation(batch):
    module = lit("data.augment_attenuation=true", "data.augment_max_beta=0.5", *OLD_MODEL_B)
    got = _network_input(module, batch)
    assert torch.equal(got, _attenuated(batch, 0.5))
    weak = _attenuated(batch, 0.05)
    assert (got - batch["image"]).abs().mean() > 2 * (weak - batch["image"]).abs().mean()
    clear = _network_input(lit("data.augment_attenuation=true", "data.augment_max_beta=0.0"), batch)
    torch.testing.assert_close(clear, batch["image"])


@covers("data.augment_depth")
def test_augment_depth_model_thickens_the_air_with_the_networks_own_depth(batch):
    module = lit("data.augment_attenuation=true", "data.augment_airlight=dark")
    with torch.no_grad():
        own = module.model(batch["image"]).depth
    from physdepth.rng import stream_generator
    beta = torch.rand(1, generator=stream_generator(0, "attenuation", 0, 0)).mul(0.05).tolist()
    want = torch.stack([attenuate_like_study(img, d, b) for img, d, b in zip(batch["image"], own, beta)])
    assert torch.equal(_network_input(module, batch), want.clamp(0, 1))
    gt = lit("data.augment_attenuation=true", *OLD_MODEL_B)
    assert torch.equal(_network_input(gt, batch), _attenuated(batch, 0.05))
    assert not torch.equal(want.clamp(0, 1), _attenuated(batch, 0.05))


def attenuate_like_study(img, depth, beta, airlight=(0.1, 0.1, 0.1)):
    return attenuate(img, depth, beta, airlight=airlight, max_depth=80.0)


@covers("data.augment_airlight")
def test_augment_airlight_estimate_uses_the_frames_own_airlight(batch):
    hazy = lit("data.augment_attenuation=true", "data.augment_max_beta=1000")
    dark = lit("data.augment_attenuation=true", "data.augment_max_beta=1000", "data.augment_airlight=dark")
    # air thick enough to hide the scene: the network sees the airlight (night frame here: 0.1
    # either way, so a fog-bright frame is made by brightening the night one)
    bright = {**batch, "image": (batch["image"] * 0.3 + 0.7)}
    a = scene_airlight(bright["image"])
    assert (a > 0.5).all()
    torch.testing.assert_close(_network_input(hazy, bright), a.expand_as(bright["image"]), atol=1e-4, rtol=0)
    torch.testing.assert_close(_network_input(dark, bright), torch.full_like(bright["image"], 0.1),
                               atol=1e-4, rtol=0)


@covers("data.flip")
def test_flip_mirrors_the_samples_the_flip_stream_picks(samples):
    from physdepth.rng import stream_generator
    batch = collate_samples(samples)
    which = torch.rand(2, generator=stream_generator(0, "flip", 0, 0)) < 0.5   # train.seed 0, step 0
    assert which.tolist() == [True, False]
    seen = {}
    for flip in (True, False):
        module = lit(f"data.flip={str(flip).lower()}")
        real = module._network_input

        def spy(b, real=real, flip=flip):
            seen[flip] = b["image"]
            return real(b)
        module._network_input = spy
        torch.manual_seed(0)
        module.training_step(batch, 0)
    assert torch.equal(seen[True], hflip_batch(batch, which)["image"])
    assert torch.equal(seen[True][1], batch["image"][1]) and not torch.equal(seen[True][0], batch["image"][0])
    assert torch.equal(seen[False], batch["image"])


@covers("data.cache_dir", "data.cache_max_gb")
def test_cache_dir_and_cache_max_gb_keep_rendered_samples_on_disk(tmp_path, monkeypatch, samples):
    from physdepth.errors import UserError
    monkeypatch.setenv("PHYSDEPTH_CACHE_DIR", str(tmp_path / "default"))

    def npz(root: Path) -> int:
        return len(list(root.rglob("*.npz")))
    default = lit()._dataset("train", True, 2)
    assert same_sample_dict(default[0], samples[0]) and npz(tmp_path / "default") == 1
    own = lit(f"data.cache_dir={tmp_path / 'own'}")._dataset("train", True, 2)
    own[0], own[1]
    assert npz(tmp_path / "own") == 2 and npz(tmp_path / "default") == 1
    assert same_sample_dict(own[0], samples[0])                       # read back, bit for bit
    tiny = lit(f"data.cache_dir={tmp_path / 'tiny'}", "data.cache_max_gb=1e-9")._dataset("train", True, 2)
    tiny[0], tiny[1]
    assert npz(tmp_path / "tiny") == 0                                # past the bound: evicted
    off = lit("data.cache_dir=")._dataset("train", True, 2)
    assert off.cache is None and same_sample_dict(off[0], samples[0])
    with pytest.raises(UserError, match="data.cache_max_gb=-1"):
        lit("data.cache_max_gb=-1")._dataset("train", True, 2)


def same_sample_dict(a: dict, b: dict) -> bool:
    return a.keys() == b.keys() and all(
        torch.equal(a[k], b[k]) if isinstance(a[k], torch.Tensor) else a[k] == b[k] for k in a)


# ============================================================================ train
@covers("train.lr")
def test_lr_is_the_rate_of_the_network_weights(base_lit):
    assert base_lit.configure_optimizers()["optimizer"].param_groups[0]["lr"] == 4e-4
    groups = lit("train.lr=1e-3").configure_optimizers()["optimizer"].param_groups
    assert groups[0]["lr"] == 1e-3 and groups[1]["lr"] == 1e-2
    assert len(groups[0]["params"]) > 100


@covers("train.physics_lr")
def test_physics_lr_is_the_rate_of_the_rca_scalars(base_lit):
    physics = {id(p) for p in base_lit.model.ppm.physics_parameters()}
    default = base_lit.configure_optimizers()["optimizer"].param_groups
    assert {id(p) for p in default[1]["params"]} == physics and default[1]["lr"] == 1e-2
    groups = lit("train.physics_lr=0.5").configure_optimizers()["optimizer"].param_groups
    assert groups[1]["lr"] == 0.5 and groups[0]["lr"] == 4e-4


@covers("train.max_steps")
def test_max_steps_ends_the_run_and_sizes_the_sampler(tmp_path, base_lit):
    assert trainer(small_config(), tmp_path).max_steps == 1000
    module = with_trainer(lit("train.max_steps=7"), tmp_path)
    assert module.trainer.max_steps == 7
    assert module.trainer.val_check_interval == 7                  # min(max_steps, 10 x 100)
    assert len(module.train_dataloader().sampler) == 7 * 4


@covers("train.seed")
def test_seed_picks_the_scenes_and_the_data_order(tmp_path, samples):
    seeded = lit("train.seed=1", "data.train_samples=8")
    a, b = samples[0], seeded._dataset("train", True, 1)[0]
    assert not torch.equal(a["depth"], b["depth"])                   # another street
    loader = with_trainer(seeded, tmp_path).train_dataloader()
    from physdepth.rng import stream_seed
    expected = torch.randperm(8, generator=torch.Generator().manual_seed(stream_seed(1, "data_order", 0))).tolist()
    assert list(loader.sampler)[:8] == expected
    assert loader.generator.initial_seed() == 1000


class _NoTraining:
    """Stands in for the Lightning Trainer in fit(): everything before and after the training."""

    is_global_zero = True
    global_step = 0

    def fit(self, module, ckpt_path=None):
        pass


@covers("train.threads", "train.seed")
def test_threads_and_seed_are_set_up_by_fit(tmp_path, monkeypatch):
    calls = []
    monkeypatch.setattr(torch, "set_num_threads", calls.append)    # record, do not change threads
    monkeypatch.setattr(train_mod, "make_trainer", lambda cfg, run_dir, progress: _NoTraining())
    monkeypatch.setattr(train_mod, "build_model", network)
    train_mod.fit(small_config(), tmp_path / "default", progress=False)
    assert calls == [] and torch.initial_seed() == 0                # 0: torch's own thread count
    train_mod.fit(small_config("train.threads=2", "train.seed=7"), tmp_path / "set", progress=False)
    assert calls == [2] and torch.initial_seed() == 7


@covers("train.deterministic")
def test_deterministic_switches_torchs_deterministic_algorithms(tmp_path):
    trainer(small_config(), tmp_path)
    assert torch.are_deterministic_algorithms_enabled() and torch.is_deterministic_algorithms_warn_only_enabled()
    trainer(small_config("train.deterministic=false"), tmp_path)
    assert not torch.are_deterministic_algorithms_enabled()


@covers("train.checkpoint_every")
def test_checkpoint_every_sets_the_checkpoint_interval(tmp_path):
    default, every7 = trainer(small_config(), tmp_path), trainer(small_config("train.checkpoint_every=7"), tmp_path)
    assert (default.checkpoint_callback._every_n_train_steps, every7.checkpoint_callback._every_n_train_steps) == (100, 7)
    assert (default.val_check_interval, every7.val_check_interval) == (1000, 70)  # val_every 0: 10x


@covers("train.val_every")
def test_val_every_sets_the_validation_interval(tmp_path):
    assert trainer(small_config(), tmp_path).val_check_interval == 1000
    assert trainer(small_config("train.val_every=5"), tmp_path).val_check_interval == 5


@covers("train.log_every")
def test_log_every_sets_logging_and_the_progress_bar(tmp_path):
    default = trainer(small_config(), tmp_path, progress=True)
    three = trainer(small_config("train.log_every=3"), tmp_path, progress=True)
    assert (default.log_every_n_steps, three.log_every_n_steps) == (10, 3)
    assert (default.progress_bar_callback.refresh_rate, three.progress_bar_callback.refresh_rate) == (10, 3)


@covers("train.precision")
def test_precision_sets_the_trainers_precision(tmp_path):
    from lightning.pytorch.plugins.precision import MixedPrecision
    default = trainer(small_config(), tmp_path)
    bf16 = trainer(small_config("train.precision=bf16-mixed"), tmp_path)
    assert (default.precision, bf16.precision) == ("32-true", "bf16-mixed")
    assert isinstance(bf16.precision_plugin, MixedPrecision) and not isinstance(default.precision_plugin, MixedPrecision)


@covers("train.accelerator")
def test_accelerator_reaches_lightning(tmp_path):
    from lightning.fabric.utilities.exceptions import MisconfigurationException
    from lightning.pytorch.accelerators import CPUAccelerator, CUDAAccelerator
    assert isinstance(trainer(small_config("train.accelerator=cpu"), tmp_path).accelerator, CPUAccelerator)
    if torch.cuda.is_available():
        assert isinstance(trainer(small_config(), tmp_path).accelerator, CUDAAccelerator)
    else:
        # "auto" is the CPU on this machine; asking for a GPU is refused by Lightning
        assert isinstance(trainer(small_config(), tmp_path).accelerator, CPUAccelerator)
        with pytest.raises(MisconfigurationException, match="gpu"):
            trainer(small_config("train.accelerator=gpu"), tmp_path)


@covers("train.devices")
def test_devices_sets_the_process_count_and_the_samplers_world(tmp_path):
    one = with_trainer(lit("train.accelerator=cpu"), tmp_path)
    two = with_trainer(lit("train.accelerator=cpu", "train.devices=2"), tmp_path)   # a string, as on the CLI
    assert (one.trainer.num_devices, two.trainer.num_devices) == (1, 2)
    sampler = two.train_dataloader().sampler
    assert (one.train_dataloader().sampler.world, sampler.world, sampler.total) == (1, 2, 1000 * 4 * 2)


@covers("train.strategy")
def test_strategy_reaches_lightning(tmp_path):
    from lightning.pytorch.strategies import DDPStrategy, SingleDeviceStrategy
    assert isinstance(trainer(small_config(), tmp_path).strategy, SingleDeviceStrategy)
    assert isinstance(trainer(small_config("train.strategy=ddp"), tmp_path).strategy, DDPStrategy)


@covers("train.num_nodes")
def test_num_nodes_sets_the_world_size(tmp_path):
    one = trainer(small_config(), tmp_path)
    two = with_trainer(lit("train.num_nodes=2"), tmp_path)
    assert (one.num_nodes, one.world_size) == (1, 1)
    assert (two.trainer.num_nodes, two.trainer.world_size) == (2, 2)
    assert two.train_dataloader().sampler.world == 2


@covers("train.max_nonfinite")
def test_max_nonfinite_stops_after_that_many_nonfinite_losses_in_a_row(batch, monkeypatch):
    monkeypatch.setattr(train_mod, "compute_losses",
                        lambda *a, **k: {"loss": torch.tensor(float("nan")), "terms": {}})
    default, two = lit("data.flip=false"), lit("data.flip=false", "train.max_nonfinite=2")
    default.nonfinite_in_row = 3                                     # 3 skipped steps already
    assert default.training_step(batch, 3) is None                   # the 4th: skipped too
    with pytest.raises(train_mod.NonFiniteLossError, match="5 non-finite losses in a row"):
        default.training_step(batch, 4)
    assert two.training_step(batch, 0) is None
    with pytest.raises(train_mod.NonFiniteLossError, match="2 non-finite losses in a row"):
        two.training_step(batch, 1)


@covers("train.eval_max_depth")
def test_eval_max_depth_caps_the_validation_metric(base_lit):
    gt = torch.linspace(1.0, 100.0, H * W).view(1, H, W)
    pred = torch.where(gt > 50, 2 * gt, gt)            # wrong only beyond 50 m
    _, default = base_lit._val_abs_rel(pred, gt)
    _, capped = lit("train.eval_max_depth=50")._val_abs_rel(pred, gt)
    assert capped == pytest.approx(0.0, abs=1e-6) and default > 0.05


def _lrs(module: train_mod.PhysDepthModule, steps: int) -> list[float]:
    """The network group's LR at steps 0..steps-1, from the scheduler the module builds."""
    built = module.configure_optimizers()
    optimizer, scheduler = built["optimizer"], built["lr_scheduler"]["scheduler"]
    seen = []
    for _ in range(steps):
        seen.append(optimizer.param_groups[0]["lr"])
        optimizer.step()
        scheduler.step()
    return seen


@covers("train.schedule")
def test_schedule_decays_the_lr_over_max_steps(base_lit):
    lr = TrainConfig().lr
    assert _lrs(lit("train.max_steps=3"), 3) == [lr] * 3                        # constant
    step = _lrs(lit("train.max_steps=3", "train.schedule=step"), 3)             # x0.1 from step 2
    assert step == pytest.approx([lr, lr, lr / 10])
    cosine = _lrs(lit("train.max_steps=3", "train.schedule=cosine"), 3)
    assert cosine == pytest.approx([lr, lr * 0.55, lr / 10])


@covers("train.warmup_steps")
def test_warmup_steps_ramp_the_lr_up_linearly(base_lit):
    assert _lrs(lit("train.max_steps=4", "train.warmup_steps=2"), 4) == pytest.approx([TrainConfig().lr * f for f in (0.5, 1, 1, 1)])


@covers("train.lr_final_ratio")
def test_lr_final_ratio_is_the_last_steps_fraction_of_lr(base_lit):
    for ratio in (0.1, 0.5):
        cosine = _lrs(lit("train.max_steps=3", "train.schedule=cosine", f"train.lr_final_ratio={ratio}"), 3)
        assert cosine[-1] == pytest.approx(TrainConfig().lr * ratio)


@covers("train.start")
def test_start_changes_the_weights_a_run_begins_from():
    """auto (lite's shipped day start) against none, same draw: another depth at step 0."""
    from physdepth.models import zoo
    depths = []
    for start in ("none", "auto"):
        cfg = apply_overrides(Config(), [f"train.start={start}", f"data.height={H}", f"data.width={W}"])
        resolved, record = zoo.with_start(cfg)
        assert (record is None) == (start == "none")
        torch.manual_seed(0)
        with torch.no_grad():
            depths.append(build_model(resolved).eval()(torch.full((1, 3, H, W), 0.3)).depth)
    assert not torch.allclose(depths[0], depths[1], rtol=0.05)


@covers("train.ema_decay")
def test_ema_decay_averages_the_weights_after_every_optimiser_step():
    plain = lit("train.ema_decay=0", "train.select=last")
    assert plain.ema is None and plain.eval_model() is plain.model
    module = lit("train.ema_decay=0.5")
    module.model = copy.deepcopy(module.model)          # lit()'s network is shared: step a copy
    assert module.eval_model() is module.ema.module     # what validation scores
    before = {k: v.clone() for k, v in module.ema.module.state_dict().items()}
    params = [p for p in module.model.parameters() if p.requires_grad]
    sgd = torch.optim.SGD(params, lr=1.0)

    def closure():
        for p in params:
            p.grad = torch.ones_like(p)
        return torch.zeros(())
    module.optimizer_step(0, 0, sgd, closure)            # each weight moves by -1
    rate = min(0.5, 1 / 10)                              # the first update's: (1 + 0) / (10 + 0)
    name = next(k for k, p in module.model.named_parameters() if p.requires_grad)
    after = module.ema.module.state_dict()[name]
    torch.testing.assert_close(after, before[name] - (1 - rate))
    assert int(module.ema.updates) == 1


@covers("train.select")
def test_select_picks_the_weights_model_safetensors_holds():
    last = lit("train.select=last")
    state, record = last.selected_weights()                              # last: the trained weights
    assert record == {"mode": "last", "step": 0, "val_abs_rel": None}
    assert all(torch.equal(state[k], v) for k, v in last.model.state_dict().items())
    best = lit("train.select=best")
    best.model = copy.deepcopy(best.model)
    best._val_scores = [0.3, 0.5]                       # one validation's per-image abs_rel
    best._record_validation()
    scored = {k: v.clone() for k, v in best.model.state_dict().items()}
    with torch.no_grad():
        next(best.model.parameters()).add_(1.0)         # trained on after the best validation
    state, record = best.selected_weights()
    assert record == {"mode": "best", "step": 0, "val_abs_rel": pytest.approx(0.4)}
    assert all(torch.equal(state[k], v) for k, v in scored.items())
    assert not all(torch.equal(state[k], v) for k, v in best.model.state_dict().items())
    ema = lit("train.select=ema", "train.ema_decay=0.5")
    ema.model = copy.deepcopy(ema.model)
    with torch.no_grad():
        next(ema.model.parameters()).add_(1.0)          # the trained weights moved, the EMA not yet
    state, record = ema.selected_weights()
    assert record["mode"] == "ema" and record["decay"] == 0.5 and record["updates"] == 0
    assert all(torch.equal(state[k], v) for k, v in ema.ema.module.state_dict().items())
    assert not all(torch.equal(state[k], v) for k, v in ema.model.state_dict().items())


# ============================================================================ a plugged host
# Settings once silently ignored with model.host set: the host honours the first, and refuses the
# second in one line.
@pytest.mark.parametrize("use_ppm", [False, True], ids=["host alone", "host + plug-in"])
def test_input_channels_reach_a_plugged_host(image, use_ppm):
    other = image.clone()
    other[:, 1:] = torch.rand(other[:, 1:].shape, generator=torch.Generator().manual_seed(0))
    rgb = build(host="resnet18", use_ppm=use_ppm)
    red = build(host="resnet18", input_channels="R", use_ppm=use_ppm)
    # only the input differs: the same weights under the same state-dict keys
    assert red.state_dict().keys() == rgb.state_dict().keys()
    assert all(torch.equal(a, b) for a, b in zip(red.state_dict().values(), rgb.state_dict().values()))
    assert not torch.allclose(forward(rgb, other).depth, forward(rgb, image).depth)
    assert torch.equal(forward(red, other).depth, forward(red, image).depth)


def test_decoder_weights_are_refused_with_a_plugged_host(tmp_path):
    from physdepth.errors import UserError
    path = save_part_weights(depth_head_state(build(seed=1)), tmp_path / "decoder.safetensors")
    for value in (path, tmp_path / "missing.safetensors"):
        with pytest.raises(UserError, match=r"model.decoder_weights=.*keeps its own decoder"):
            build(host="resnet18", decoder_weights=str(value))


def test_a_start_gives_a_plugged_host_its_encoder_and_ppm_not_the_depth_head(tmp_path):
    from physdepth.experiments.ablation import Budget, Row, start_overrides
    from physdepth.models.zoo import with_start
    files = {"encoder_weights": "encoder.safetensors", "decoder_weights": "decoder.safetensors",
             "ppm_weights": "ppm.safetensors"}
    for name in files.values():
        (tmp_path / name).write_bytes(b"x")
    (tmp_path / "pretrain.json").write_text(json.dumps({"files": files}))
    cfg = small_config()
    cfg.train.start = str(tmp_path)
    native, _ = with_start(cfg)
    assert native.model.decoder_weights == str((tmp_path / "decoder.safetensors").resolve())
    cfg.model.host = "resnet18"
    hosted, record = with_start(cfg)
    assert hosted.model.decoder_weights is None and set(record["sha256"]) == {"encoder_weights", "ppm_weights"}
    assert hosted.model.encoder_weights == native.model.encoder_weights
    budget = Budget(pretrained=str(tmp_path))
    plain = start_overrides(Row("main", "base", ()), budget)
    plugged = start_overrides(Row("plugin", "host", ("model.host=resnet18",)), budget)
    assert any(o.startswith("model.decoder_weights=") for o in plain)
    assert plugged == [o for o in plain if not o.startswith("model.decoder_weights=")] and len(plugged) == 2


# ============================================================================ completeness
def test_every_field_is_tested_or_listed():
    covered, listed = set(COVERED), set(FIELDS_WITHOUT_BEHAVIOUR_TEST)
    missing = sorted(ALL_FIELDS - covered - listed)
    assert not missing, (f"config field(s) {', '.join(missing)} have no behaviour test: add a test "
                         "marked @covers(...) or list them in FIELDS_WITHOUT_BEHAVIOUR_TEST with the reason")
    assert covered <= ALL_FIELDS, f"@covers names unknown fields: {sorted(covered - ALL_FIELDS)}"
    assert listed <= ALL_FIELDS, f"listed fields that do not exist: {sorted(listed - ALL_FIELDS)}"
    assert not covered & listed, f"both tested and listed: {sorted(covered & listed)}"
    assert all(reason.strip() for reason in FIELDS_WITHOUT_BEHAVIOUR_TEST.values())
    tests = {name for name, fn in globals().items() if name.startswith("test_") and callable(fn)}
    assert {t for names in COVERED.values() for t in names} <= tests


# ============================================================================ the AST guard
# A read is an attribute load `X.field` in the code of physdepth/ (not config.py itself, not in a
# comment or string, not a method call `x.flip(...)`, not an assignment target) whose receiver X
# is a config object: a name `cfg` / `config` / `*_cfg`, a section (`….model`, `….loss`, `….data`,
# `….train`) or the sections' local aliases `m`, `d`, `t` (`d, t = cfg.data, cfg.train`); or
# `getattr(X, "field"…)` with such an X.
PACKAGE = Path(physdepth.__file__).parent
ALIASES = {"cfg", "config", "m", "d", "t", *SECTIONS}


def _receiver(node: ast.expr) -> str | None:
    if isinstance(node, ast.Attribute):
        return node.attr
    if isinstance(node, ast.Name):
        return node.id
    return None


def _is_config(name: str | None) -> bool:
    return name is not None and (name in ALIASES or name.endswith("_cfg"))


def config_reads(source: str) -> set[str]:
    """Attribute names read from config-like receivers in one module's source."""
    called: set[int] = set()
    loads: list[ast.Attribute] = []
    reads = set()
    for n in ast.walk(ast.parse(source)):
        if isinstance(n, ast.Attribute) and isinstance(n.ctx, ast.Load) and _is_config(_receiver(n.value)):
            loads.append(n)
        elif isinstance(n, ast.Call):
            called.add(id(n.func))
            if (isinstance(n.func, ast.Name) and n.func.id == "getattr" and len(n.args) >= 2
                    and isinstance(n.args[1], ast.Constant) and isinstance(n.args[1].value, str)
                    and _is_config(_receiver(n.args[0]))):
                reads.add(n.args[1].value)
    return reads | {n.attr for n in loads if id(n) not in called}


def test_the_scan_sees_reads_and_ignores_what_is_not_one():
    src = '''
d, t = cfg.data, cfg.train
a = d.height + t.lr + self.cfg.loss.g + getattr(cfg.model, "init_depth", None)
b = image.flip(-1)                 # a method call, not data.flip
cfg.model.use_ppm = True           # a write
c = other.batch_size               # not a config receiver
"cfg.data.spec"                    # a string
'''
    assert config_reads(src) == {"data", "train", "loss", "model", "height", "lr", "g", "init_depth"}


def test_every_config_field_is_read():
    reads: set[str] = set()
    for path in PACKAGE.rglob("*.py"):
        if path != PACKAGE / "config.py":
            reads |= config_reads(path.read_text())
    unread = sorted(f for f in ALL_FIELDS if f.split(".", 1)[1] not in reads)
    assert not unread, f"config field(s) that nothing in physdepth/ reads: {', '.join(unread)}"
