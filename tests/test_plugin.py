"""Tests of the plug-in (physdepth.models.plugin) and the Monodepth2-style ResNet-18 host.

The central claim: the PPM + its losses plug into a depth model they have never seen. The tiny
encoder/decoder below is written here, independent of the library's networks; wrapped in both
modes it trains on one fixed synthetic batch and its loss falls.
"""
from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as F
from torch import nn

from physdepth.config import Config
from physdepth.data.synth.dataset import SyntheticDataset
from physdepth.errors import UserError
from physdepth.losses.objective import compute_losses
from physdepth.models.hosts import Monodepth2ResNet18
from physdepth.models.output import DepthOutput
from physdepth.models.build import build_model as from_config
from physdepth.models.pose import PoseNet
from physdepth.models.ppm import PhysicalPriorModule
from physdepth.models.plugin import FusionHost, FusionPlugin, HostModel, RefinePlugin, build_plugged

PPM_CHANNELS = {8: 80, 16: 160, 32: 320}     # convnext_atto stages 2-4


# ---------------------------------------------------------------- a user's own depth model
def _block(cin: int, cout: int, stride: int = 1) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, 3, stride, 1), nn.BatchNorm2d(cout), nn.ReLU())


class UserDepthNet(nn.Module):
    """A small U-Net a user might have: 5 stride-2 stages, a decoder that concatenates encoder
    skips and (built in, from its constructor) extra skips at strides 8, 16, 32; one sigmoid
    depth head in [0.1, 80] m. Satisfies FusionHost without ``enable_extra_skips``."""

    extra_skip_strides = (8, 16, 32)
    widths = (8, 16, 24, 32, 48)

    def __init__(self, extra_skip_channels: dict[int, int] | None = None) -> None:
        super().__init__()
        self.extra_skip_channels = dict(extra_skip_channels or {})
        w = self.widths
        self.down = nn.ModuleList(_block(cin, cout, 2) for cin, cout in zip((3,) + w[:-1], w))
        self.up = nn.ModuleList()
        cin = w[4] + self.extra_skip_channels.get(32, 0)
        for level in range(4, 0, -1):                      # to strides 16, 8, 4, 2
            stride = 2 ** level
            skip = w[level - 1] + self.extra_skip_channels.get(stride, 0)
            self.up.append(_block(cin + skip, w[level - 1]))
            cin = w[level - 1]
        self.head = nn.Conv2d(cin, 1, 3, padding=1)

    def encode(self, image: torch.Tensor) -> list[torch.Tensor]:
        feats, x = [], image - 0.5
        for stage in self.down:
            x = stage(x)
            feats.append(x)
        return feats

    def decode(self, feats: list[torch.Tensor], extra: dict[int, torch.Tensor] | None = None):
        extra = extra or {}
        x = torch.cat([feats[4]] + ([extra[32]] if 32 in extra else []), 1)
        for n, level in enumerate(range(4, 0, -1)):
            x = F.interpolate(x, scale_factor=2.0, mode="bilinear", align_corners=False)
            stride = 2 ** level
            x = self.up[n](torch.cat([x, feats[level - 1]] + ([extra[stride]] if stride in extra
                                                              else []), 1))
        x = F.interpolate(x, scale_factor=2.0, mode="bilinear", align_corners=False)
        return 1.0 / (10.0 * torch.sigmoid(self.head(x)) + 1.0 / 80.0)     # depth (B,1,H,W)

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        return self.decode(self.encode(image))


# ---------------------------------------------------------------- helpers
pytestmark = pytest.mark.usefixtures("one_thread")   # tests/conftest.py


@pytest.fixture(scope="module")
def batch() -> dict:
    data = SyntheticDataset("night", "train", num_samples=4, height=64, width=128)
    return torch.utils.data.default_collate([data[i] for i in range(len(data))])


def _step(model: nn.Module, batch: dict, cfg: Config) -> dict:
    out = model(batch["image"])
    axisangle, translation = model.pose(batch["image"], batch["sources"])
    return compute_losses(batch, out, axisangle, translation, cfg.loss)


def _train(model: nn.Module, batch: dict, steps: int, lr: float = 1e-3) -> list[dict]:
    cfg = Config()
    params = [p for p in model.parameters() if p.requires_grad]
    opt = torch.optim.Adam(params, lr=lr)
    history = []
    for _ in range(steps):
        result = _step(model, batch, cfg)
        opt.zero_grad()
        result["loss"].backward()
        opt.step()
        history.append({"loss": result["loss"].item(),
                        **{k: float(v) for k, v in result["terms"].items()}})
    return history


def _small_ppm() -> PhysicalPriorModule:
    return PhysicalPriorModule("convnext_atto")


def _assert_physical_output(out: DepthOutput, b: int, h: int, w: int, scales: int = 4) -> None:
    assert isinstance(out, DepthOutput)
    assert out.depth.shape == (b, 1, h, w)
    assert len(out.depths) == len(out.disparities) == scales
    for i, (d, disp) in enumerate(zip(out.depths, out.disparities)):
        assert d.shape == (b, 1, math.ceil(h / 2 ** i), math.ceil(w / 2 ** i))
        assert torch.isfinite(d).all() and (d > 0).all()
        torch.testing.assert_close(disp, 1.0 / d)
    for name in ("d_r", "f_r", "mu", "lam"):
        t = getattr(out, name)
        assert t is not None and t.shape == (b, 1, h, w) and torch.isfinite(t).all(), name
    assert (out.mu > 0).all() and (out.f_r > 0).all() and (out.f_r <= 1).all()
    assert out.d_r.min() > 0 and out.d_r.max() <= 80.0


# ---------------------------------------------------------------- the unseen host trains
@pytest.mark.parametrize("mode", ["fusion", "refine"])
def test_unseen_user_model_trains_in_both_modes(batch: dict, mode: str) -> None:
    torch.manual_seed(0)
    # Small (keeps the test fast on 2 cores) and from the identity motion, so the reprojection
    # error has room to fall within 30 steps (the default forward start explains most of it).
    pose = PoseNet(variant="short", init_forward=0.0)
    if mode == "fusion":
        model: nn.Module = FusionPlugin(UserDepthNet(PPM_CHANNELS), _small_ppm(), pose)
    else:
        model = RefinePlugin(UserDepthNet(), _small_ppm(), pose, train_host=True, num_scales=2)
    history = _train(model, batch, steps=30)
    first, last = history[0], history[-1]
    assert all(math.isfinite(h["loss"]) for h in history)
    assert last["loss"] < 0.8 * first["loss"], [round(h["loss"], 4) for h in history]
    # Not only the RCA term: the self-supervised reprojection error drops too.
    assert min(h["photometric"] for h in history[-5:]) < 0.9 * first["photometric"]
    assert last["rca"] < 0.5 * first["rca"]


def test_user_model_satisfies_protocol() -> None:
    assert isinstance(UserDepthNet(), FusionHost)
    assert isinstance(Monodepth2ResNet18(), FusionHost)


# ---------------------------------------------------------------- refinement
def test_refine_output_equals_host_at_init() -> None:
    torch.manual_seed(1)
    host = UserDepthNet().eval()
    image = torch.rand(2, 3, 64, 96)
    with torch.no_grad():
        expected = host(image)
        for wrapped in (RefinePlugin(host, _small_ppm()), RefinePlugin(lambda x: host(x), _small_ppm()),
                        RefinePlugin(lambda x: DepthOutput(depth=host(x)), _small_ppm())):
            out = wrapped.eval()(image)
            assert torch.equal(out.depth, expected)
            _assert_physical_output(out, 2, 64, 96)
        # Any size (padded to 32 inside, cropped back), a host that is a plain function.
        odd = torch.rand(1, 3, 50, 70)
        def brightness_depth(x):
            return 2.0 + 30.0 * x.mean(1, keepdim=True)
        out = RefinePlugin(brightness_depth, _small_ppm()).eval()(odd)
        assert torch.equal(out.depth, brightness_depth(odd))
        _assert_physical_output(out, 1, 50, 70)


def test_refine_frozen_host_only_plugin_trains(batch: dict) -> None:
    torch.manual_seed(2)
    host = UserDepthNet()
    before = {k: v.clone() for k, v in host.state_dict().items()}
    model = RefinePlugin(host, _small_ppm(), PoseNet(variant="short"), train_host=False,
                         num_scales=2).train()
    assert not host.training                    # BatchNorm statistics of the frozen host stay put
    assert all(not p.requires_grad for p in host.parameters())
    history = _train(model, batch, steps=3)
    for k, v in host.state_dict().items():
        assert torch.equal(v, before[k]), k
    assert model.head.out.weight.abs().sum() > 0   # the zero-initialised residual moved
    assert history[-1]["loss"] < history[0]["loss"]

    fn_model = RefinePlugin(lambda x: host(x), _small_ppm())       # a plain function
    assert not any(k.startswith("host.") for k in fn_model.state_dict())
    out = fn_model(batch["image"][:1])
    out.depth.sum().backward()
    assert all(p.grad is None for p in host.parameters())


def test_refine_rejects_bad_hosts() -> None:
    with pytest.raises(UserError, match="callable"):
        RefinePlugin("not a model", _small_ppm())
    with pytest.raises(UserError, match="depth"):
        RefinePlugin(lambda x: x, _small_ppm())(torch.rand(1, 3, 32, 32))   # (B,3,...) is no depth


# ---------------------------------------------------------------- fusion on the ResNet-18 host
def test_fusion_on_resnet18_outputs_ppm_maps_and_trains_the_ppm(batch: dict) -> None:
    torch.manual_seed(3)
    host = Monodepth2ResNet18().eval()
    image = batch["image"][:2, :, :, :96]
    with torch.no_grad():
        alone = host(image).depth
    model = FusionPlugin(host, _small_ppm(), PoseNet()).eval()
    assert host.extra_skip_channels == PPM_CHANNELS
    out = model(image)
    _assert_physical_output(out, 2, 64, 96)
    # The widened decoder convolutions start with zero weights on the PPM inputs.
    torch.testing.assert_close(out.depth, alone, rtol=1e-5, atol=1e-6)

    model.train()
    sub = {k: (v[:2, ..., :96] if k in ("image", "sources") else v[:2])
           for k, v in batch.items() if isinstance(v, torch.Tensor)}
    result = _step(model, sub, Config())
    result["loss"].backward()
    ppm_grads = [p.grad for p in model.ppm.parameters()]
    assert all(g is not None for g in ppm_grads)
    assert sum(g.abs().sum() for g in ppm_grads) > 0
    widened = host.decoder.upconv1[3].conv.conv.weight      # stride-8 merge conv
    assert widened.shape[1] == 128 + 128 + PPM_CHANNELS[8]   # decoder + encoder + PPM
    assert widened.grad[:, -PPM_CHANNELS[8]:].abs().sum() > 0   # the PPM inputs learn


def test_fusion_rejects_hosts_without_protocol_or_strides() -> None:
    with pytest.raises(UserError, match="FusionHost"):
        FusionPlugin(nn.Conv2d(3, 1, 3), _small_ppm())

    class Coarse(UserDepthNet):
        extra_skip_strides = (8, 16)

    with pytest.raises(UserError, match="32"):
        FusionPlugin(Coarse(), _small_ppm())
    with pytest.raises(UserError, match="built for"):
        FusionPlugin(UserDepthNet({8: 1, 16: 2, 32: 3}), _small_ppm())


# ---------------------------------------------------------------- the ResNet-18 host itself
def test_resnet18_host_alone_at_192x640() -> None:
    torch.manual_seed(4)
    host = Monodepth2ResNet18().eval()
    with torch.no_grad():
        out = host(torch.rand(1, 3, 192, 640))
    assert out.d_r is None and out.f_r is None
    assert [tuple(d.shape[-2:]) for d in out.depths] == [(192, 640), (96, 320), (48, 160), (24, 80)]
    for d, disp in zip(out.depths, out.disparities):
        assert d.min() > 0.0998 and d.max() <= 80.0
        torch.testing.assert_close(disp, 1.0 / d)


def test_resnet18_extra_skips_are_checked_and_keep_output() -> None:
    torch.manual_seed(5)
    host = Monodepth2ResNet18(num_scales=2).eval()
    image = torch.rand(1, 3, 64, 64)
    with torch.no_grad():
        before = host(image).depth
        host.enable_extra_skips({8: 5, 32: 7})
        feats = host.encode(image)
        extra = {8: torch.randn(1, 5, 8, 8), 32: torch.randn(1, 7, 2, 2)}
        torch.testing.assert_close(host.decode(feats, extra)[0][0], before, rtol=1e-5, atol=1e-6)
        with pytest.raises(UserError, match="enabled at"):
            host.decode(feats, {8: extra[8]})
        with pytest.raises(UserError, match="channels"):
            host.decode(feats, {8: torch.randn(1, 4, 8, 8), 32: extra[32]})
        host.enable_extra_skips({})                          # back to the plain host
        torch.testing.assert_close(host(image).depth, before, rtol=1e-5, atol=1e-6)
    with pytest.raises(UserError, match="stride 3"):
        host.enable_extra_skips({3: 4})
    with pytest.raises(UserError, match="multiples of 32"):
        host.encode(torch.rand(1, 3, 40, 64))


def test_resnet18_weights_only_from_a_local_file(tmp_path) -> None:
    from safetensors.torch import save_file
    missing = tmp_path / "nope.safetensors"
    with pytest.raises(UserError, match=str(missing)):
        Monodepth2ResNet18(pretrained_weights=str(missing))
    import timm
    ref = timm.create_model("resnet18", pretrained=False)
    path = tmp_path / "r18.safetensors"
    save_file({k: v.contiguous() for k, v in ref.state_dict().items()}, str(path))
    host = Monodepth2ResNet18(pretrained_weights=str(path))
    assert torch.equal(host.encoder.conv1.weight, ref.conv1.weight)


# ---------------------------------------------------------------- from a run config
@pytest.mark.parametrize("use_ppm,mode", [(True, "fusion"), (True, "refine"),
                                          (False, "fusion"), (False, "refine")])
def test_build_plugged_every_combination_trains(batch: dict, use_ppm: bool, mode: str) -> None:
    torch.manual_seed(6)
    cfg = Config()
    cfg.model.host, cfg.model.plugin_mode, cfg.model.use_ppm = "resnet18", mode, use_ppm
    cfg.model.pose_variant = "short"
    cfg.loss.rca_form, cfg.loss.g = "linear", 1.2
    model = build_plugged(cfg)
    expected = {True: {"fusion": FusionPlugin, "refine": RefinePlugin}[mode], False: HostModel}
    assert type(model) is expected[use_ppm]
    assert type(from_config(cfg)) is type(model)            # the trainer's entry point
    sub = {k: (v[:1] if isinstance(v, torch.Tensor) else v[:1]) for k, v in batch.items()}
    out = model(sub["image"])
    if use_ppm:
        _assert_physical_output(out, 1, 64, 128)
        assert (model.rca_form, model.rca_g) == ("linear", 1.2)
    else:
        assert out.d_r is None and len(out.depths) == 4
    axisangle, translation = model.pose(sub["image"], sub["sources"])
    result = compute_losses(sub, out, axisangle, translation, cfg.loss)
    assert ("rca" in result["terms"]) == use_ppm
    result["loss"].backward()
    # DDP without find_unused_parameters: one forward + pose reaches every trainable parameter.
    unused = [n for n, p in model.named_parameters() if p.requires_grad and p.grad is None]
    assert unused == []
    # A fresh build has the same tensors (what loading a checkpoint of the run relies on).
    build_plugged(cfg).load_state_dict(model.state_dict(), strict=True)


def test_build_plugged_refuses_unknown_host_and_mode() -> None:
    cfg = Config()
    cfg.model.host = "vgg99"
    with pytest.raises(UserError, match="vgg99"):
        build_plugged(cfg)
    cfg.model.host, cfg.model.plugin_mode = "resnet18", "graft"
    with pytest.raises(UserError, match="graft"):
        build_plugged(cfg)
