"""Model B fixed (data.augment_depth, data.augment_airlight): the attenuation the depth network
sees uses its own detached depth, never the ground truth, and the frame's own airlight."""
from __future__ import annotations

import pytest
import torch

import physdepth.training.module as train_mod
from physdepth.config import Config, apply_overrides
from physdepth.data.synth.dataset import SyntheticDataset
from physdepth.data.readers.triplets import collate_samples
from physdepth.models.physdepth import model_config
from physdepth.physics.dark_channel import NIGHT_AIRLIGHT, scene_airlight
from physdepth.physics.attenuation import attenuate

pytestmark = pytest.mark.usefixtures("one_thread")   # tests/conftest.py

H, W = 32, 64
SMALL_MODEL = dict(encoder="test_resnet", ppm_encoder="test_convnext", neck_dim=32,
                   decoder_channels=[8, 8, 16, 16, 32], attention_heads=2, pose_variant="short")


def _module(*overrides: str) -> train_mod.PhysDepthModule:
    cfg = Config()
    cfg.model = model_config("tiny", **SMALL_MODEL)
    cfg.data.height, cfg.data.width = H, W
    apply_overrides(cfg, ["data.augment_attenuation=true", *overrides])
    torch.manual_seed(0)
    return train_mod.PhysDepthModule(cfg.to_dict())


@pytest.fixture(scope="module")
def frames() -> dict[str, dict]:
    """A two-sample batch per condition, each sample with ground truth."""
    return {c: collate_samples([s for s in (SyntheticDataset(c, "train", 2, H, W)[i] for i in range(2))])
            for c in ("night", "fog")}


def _with_depth(batch: dict, depth: torch.Tensor) -> dict:
    return {**batch, "depth": depth}


def test_model_b_does_not_read_the_ground_truth(frames) -> None:
    batch = frames["fog"]
    assert bool(batch["has_depth"].all())
    module = _module()
    garbage = [torch.full_like(batch["depth"], -7.0), torch.rand_like(batch["depth"]) * 1e4,
               torch.full_like(batch["depth"], float("nan"))]
    seen = module._network_input(batch)
    for bad in garbage:
        assert torch.equal(module._network_input(_with_depth(batch, bad)), seen)
    # it is the network's own detached depth that thickens the air
    with torch.no_grad():
        own = module.model(batch["image"]).depth
    assert not torch.equal(seen, batch["image"])
    # and the old setting (kept for the records before the fix) does read it: the test can tell
    old = _module("data.augment_depth=gt")
    assert not torch.equal(old._network_input(batch), old._network_input(_with_depth(batch, garbage[1])))
    assert own.shape == batch["depth"].shape[:1] + (1, H, W)


def test_the_airlight_is_bright_in_fog_and_the_papers_at_night(frames) -> None:
    fog = scene_airlight(frames["fog"]["image"])
    night = scene_airlight(frames["night"]["image"])
    assert fog.shape == (2, 3, 1, 1) and (fog > 0.5).all()
    assert (night == NIGHT_AIRLIGHT).all()
    # Model B uses it: in air thick enough to hide everything (beta = 10/m over metres of
    # depth) the network sees the airlight itself
    for cond, expected in (("fog", fog), ("night", night)):
        seen = _module("data.augment_max_beta=1000")._network_input(frames[cond])
        beta = torch.rand(2, generator=_module().stream("attenuation")) * 1000
        assert (beta > 10).all()
        torch.testing.assert_close(seen, expected.expand_as(seen), atol=1e-4, rtol=0)
    # the setting of before: 0.1 in fog too
    dark = _module("data.augment_max_beta=1000", "data.augment_airlight=dark")._network_input(frames["fog"])
    torch.testing.assert_close(dark, torch.full_like(dark, 0.1), atol=1e-4, rtol=0)


@pytest.mark.parametrize("cond", ["fog", "night"])
def test_attenuated_frame_stays_in_range_and_moves_towards_the_airlight(frames, cond) -> None:
    batch = frames[cond]
    airlight = scene_airlight(batch["image"])
    depth = batch["depth"].clamp(min=1.0)
    gaps = []
    for beta in (0.0, 0.02, 0.1, 0.5):
        out = torch.stack([attenuate(img, d, beta, airlight=a.flatten().tolist())
                           for img, d, a in zip(batch["image"], depth, airlight)])
        assert out.min() >= 0 and out.max() <= 1
        gaps.append((out - airlight).abs())
    assert torch.equal(gaps[0], (batch["image"] - airlight).abs())
    for near, far in zip(gaps, gaps[1:]):
        assert (far <= near + 1e-6).all() and far.mean() < near.mean()
    # darker towards a dark airlight (night), brighter towards a bright one (fog), on average
    thick = torch.stack([attenuate(img, d, 0.5, airlight=a.flatten().tolist())
                         for img, d, a in zip(batch["image"], depth, airlight)])
    moved = (thick - batch["image"]).mean()
    assert (moved > 0) if cond == "fog" else (moved < 0)


@pytest.mark.parametrize("override, message", [
    ("data.augment_depth=truth", "must be one of model, gt"),
    ("data.augment_airlight=bright", "must be one of estimate, dark"),
])
def test_bad_model_b_values_are_refused(override: str, message: str) -> None:
    from physdepth.config import ConfigError
    with pytest.raises(ConfigError, match=message):
        apply_overrides(Config(), [override])
