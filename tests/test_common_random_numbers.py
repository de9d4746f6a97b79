"""Common random numbers: the rows of an ablation at one seed share every random draw they have
in common (physdepth/rng.py).

- Initial weights: the base model (model.use_ppm=false) and the +PPM rows (with and without the
  RCA term, a wide μ head, the detached variant) built by the training module at one seed start
  from bit-identical encoder, neck, attention, decoder (the decoder's fused PPM input channels
  aside, which start at zero) and pose weights; another seed changes them.
- Data and draws of a step: the training dataloader's first batches, the flips, and the
  automask's tie-break noise are the same with and without the PPM and with and without the
  attenuation augmentation (which changes the network's input, not the batch); another seed or
  another step changes them. A training step draws nothing from torch's global RNG.

Small models (timm's test backbones, the short pose net), 32x96 images, no training.
"""
from __future__ import annotations

from types import SimpleNamespace

import pytest
import torch

import physdepth.losses.photometric as photometric
from physdepth.config import Config, apply_overrides
from physdepth.models.physdepth import PhysDepth, model_config
from physdepth.training.module import PhysDepthModule

pytestmark = pytest.mark.usefixtures("one_thread")   # tests/conftest.py

H, W = 32, 96
SMALL_MODEL = dict(encoder="test_resnet", ppm_encoder="test_convnext", neck_dim=32,
                   decoder_channels=[8, 8, 16, 16, 32], attention_heads=2, pose_variant="short")
SHARED = ("encoder", "neck", "attention", "pose_net")    # the same architecture in every row
ROWS = {                                                   # ablation rows (their overrides)
    "base": ["model.use_ppm=false", "loss.rca=0"],
    "ppm": ["loss.rca=0"],                                 # +PPM features, no RCA heads
    "ppm_rca": [],                                         # +PPM +RCA (f(R), μ, λ heads)
    "detached": ["loss.rca_detach_target=false"],          # the same network as ppm_rca
    "mu_pixel": ["model.mu_mode=pixel"],                   # + a wide head on the PPM
}


def config(*overrides: str, seed: int = 0) -> Config:
    cfg = Config()
    cfg.model = model_config("tiny", **SMALL_MODEL)
    cfg.data.height, cfg.data.width, cfg.data.batch_size = H, W, 2
    cfg.data.train_samples, cfg.data.num_workers, cfg.train.max_steps = 6, 0, 3
    return apply_overrides(cfg, [*overrides, f"train.seed={seed}"])


def module(*overrides: str, seed: int = 0) -> PhysDepthModule:
    m = PhysDepthModule(config(*overrides, seed=seed).to_dict())
    m.log = m.log_dict = lambda *a, **k: None
    m._trainer = SimpleNamespace(world_size=1, global_rank=0, global_step=0)   # no Trainer needed
    return m


@pytest.fixture(scope="module")
def rows() -> dict[str, PhysDepthModule]:
    # Built with the global RNG in two different states: a seeded build must not depend on it.
    out = {}
    for i, (name, overrides) in enumerate(ROWS.items()):
        torch.manual_seed(100 + i)
        out[name] = module(*overrides)
    torch.manual_seed(0)
    out["base_seed1"] = module(*ROWS["base"], seed=1)
    return out


def _shares_base(part: dict[str, torch.Tensor], base: dict[str, torch.Tensor]) -> None:
    """Every tensor of ``base`` equals ``part``'s; a tensor with more input channels in ``part``
    (the decoder's fused PPM channels, appended last) holds the base's first and zeros after."""
    assert part.keys() == base.keys()
    for key, ref in base.items():
        got = part[key]
        if got.shape == ref.shape:
            assert torch.equal(got, ref), key
        else:
            n = ref.shape[1]
            assert got.shape[0] == ref.shape[0] and got.shape[2:] == ref.shape[2:], key
            assert got.shape[1] > n, key
            assert torch.equal(got[:, :n], ref), key
            assert not got[:, n:].any(), key


def _state(m: PhysDepthModule, part: str) -> dict[str, torch.Tensor]:
    return getattr(m.model, part).state_dict()


def test_rows_at_one_seed_start_from_the_same_shared_weights(rows):
    base = rows["base"]
    widened = 0
    for name in ("ppm", "ppm_rca", "detached", "mu_pixel"):
        for part in (*SHARED, "decoder"):
            _shares_base(_state(rows[name], part), _state(base, part))
        widened += sum(v.shape != _state(base, "decoder")[k].shape
                       for k, v in _state(rows[name], "decoder").items())
    assert widened == 4 * 3          # the stride-8, -16, -32 fusion layers of each +PPM row
    # The PPM's parts do not shift one another: its backbone is the same with or without the
    # RCA heads, and the f(R) head the same with or without a wide μ head.
    ppm = {n: _state(rows[n], "ppm") for n in ("ppm", "ppm_rca", "detached", "mu_pixel")}
    for name in ("ppm_rca", "mu_pixel"):
        backbone = {k: v for k, v in ppm[name].items() if k.startswith("backbone.")}
        _shares_base(backbone, {k: v for k, v in ppm["ppm"].items() if k.startswith("backbone.")})
    fr_head = {k: v for k, v in ppm["ppm_rca"].items()
               if not k.startswith("backbone.") and k in ppm["mu_pixel"]}
    assert sum(v.dim() == 4 and v.std() > 0 for v in fr_head.values()) >= 1   # drawn convolutions
    assert all(torch.equal(ppm["mu_pixel"][k], v) for k, v in fr_head.items())
    assert ppm["detached"].keys() == ppm["ppm_rca"].keys()
    assert all(torch.equal(ppm["detached"][k], v) for k, v in ppm["ppm_rca"].items())
    # ... and the untrained +PPM network predicts what the base predicts.
    image = torch.rand(1, 3, H, W, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        ref = base.model(image).depth
        torch.testing.assert_close(rows["ppm_rca"].model(image).depth, ref, rtol=1e-5, atol=1e-5)


def test_another_seed_draws_other_weights(rows):
    for part in (*SHARED, "decoder"):
        a, b = _state(rows["base"], part), _state(rows["base_seed1"], part)
        drawn = [k for k, v in a.items() if v.is_floating_point() and v.dim() > 1 and v.std() > 0]
        assert drawn, part
        assert not any(torch.equal(a[k], b[k]) for k in drawn), part


def test_seed_none_keeps_the_global_rngs_construction_order():
    """Library users (create_model, PhysDepth without a seed) get what they always got: every
    weight drawn from torch's global RNG, so torch.manual_seed decides them."""
    cfg = model_config("tiny", **SMALL_MODEL)
    torch.manual_seed(3)
    a = PhysDepth(cfg).state_dict()
    after = torch.get_rng_state()
    torch.manual_seed(3)
    b = PhysDepth(cfg).state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a)
    torch.manual_seed(3)
    fresh = torch.get_rng_state()
    seeded = PhysDepth(cfg, seed=3)
    assert torch.equal(torch.get_rng_state(), fresh)       # a seeded build leaves it alone ...
    assert not torch.equal(fresh, after)                   # ... an unseeded one draws from it
    assert not torch.equal(seeded.state_dict()["pose_net.net.0.weight"], a["pose_net.net.0.weight"])


def _step(m: PhysDepthModule, batch: dict, step: int, seen: dict) -> None:
    """One training step at ``step``, recording the (flipped) batch the module works on, the
    network's input and the automask noise of every scale."""
    m._trainer.global_step = step
    real_input = m._network_input

    def network_input(b):
        seen["batch"] = b["image"]
        seen["input"] = real_input(b)
        return seen["input"]
    noise = seen.setdefault("noise", [])

    def tie_break_noise(like, generator=None, real=photometric.tie_break_noise):
        noise.append(real(like, generator))
        return noise[-1]
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(m, "_network_input", network_input)
        mp.setattr(photometric, "tie_break_noise", tie_break_noise)
        before = torch.get_rng_state()
        with torch.no_grad():
            m.training_step(batch, step)
        assert torch.equal(torch.get_rng_state(), before), "a training step drew from torch's RNG"


def test_batches_flips_and_automask_noise_are_shared_across_rows(rows):
    K = 3
    variants = {"base": rows["base"], "ppm_rca": rows["ppm_rca"],
                "ppm_rca_aug": module("data.augment_attenuation=true"),
                "seed1": rows["base_seed1"]}
    batches = {n: list(m.train_dataloader())[:K] for n, m in variants.items()}
    assert all(len(b) == K for b in batches.values())
    seen = {n: [{} for _ in range(K)] for n in variants}
    for name, m in variants.items():
        for k in range(K):
            _step(m, batches[name][k], k, seen[name][k])
    for k in range(K):
        ref, ref_seen = batches["base"][k], seen["base"][k]
        for name in ("ppm_rca", "ppm_rca_aug"):
            assert batches[name][k]["name"] == ref["name"]                    # the same order
            assert torch.equal(batches[name][k]["image"], ref["image"])        # the same pixels
            assert torch.equal(batches[name][k]["sources"], ref["sources"])
            assert torch.equal(seen[name][k]["batch"], ref_seen["batch"])      # the same flips
            assert len(seen[name][k]["noise"]) == len(ref_seen["noise"]) == 4  # one per scale
            for got, want in zip(seen[name][k]["noise"], ref_seen["noise"]):
                assert torch.equal(got, want)                                  # the same noise
        assert torch.equal(seen["ppm_rca"][k]["input"], ref_seen["batch"])
        # The augmentation changes what the network sees, not the batch it came from.
        assert (seen["ppm_rca_aug"][k]["input"] - ref_seen["batch"]).abs().mean() > 1e-3
    # The flips did something (some sample mirrored at some step), and the draws are the
    # step's own: another step, or another seed, draws other noise and other data.
    assert any(not torch.equal(seen["base"][k]["batch"], batches["base"][k]["image"]) for k in range(K))
    assert not torch.equal(seen["base"][0]["noise"][0], seen["base"][1]["noise"][0])
    for k in range(K):
        assert not torch.equal(seen["seed1"][k]["noise"][0], seen["base"][k]["noise"][0])
        assert not torch.equal(batches["seed1"][k]["image"], batches["base"][k]["image"])
