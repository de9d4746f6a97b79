"""data.flip: training mirrors half the samples left-right, the intrinsics following the pixels."""
import pytest
import torch
import torch.nn.functional as F

import physdepth.training.module as train_mod
from physdepth.config import Config, apply_overrides
from physdepth.data.synth.dataset import SyntheticDataset
from physdepth.data.transforms import hflip_batch
from physdepth.geometry import pose_vec_to_matrix, warp

H, W = 40, 64


def _batch(b: int = 2) -> dict:
    g = torch.Generator().manual_seed(0)
    image = F.interpolate(torch.rand(b, 3, H // 4, W // 4, generator=g), size=(H, W), mode="bilinear")
    K = torch.tensor([[50.0, 0.0, 20.0], [0.0, 50.0, 17.0], [0.0, 0.0, 1.0]]).expand(b, 3, 3).clone()
    return {"image": image, "sources": image[:, None].roll(3, -1).repeat(1, 2, 1, 1, 1), "K": K,
            "depth": 2.0 + torch.rand(b, 1, H // 2, W // 2, generator=g), "distance": torch.ones(b, 2),
            "name": [f"s{i}" for i in range(b)]}


def test_flip_mirrors_pixels_and_moves_the_principal_point():
    batch = _batch()
    out = hflip_batch(batch, torch.tensor([False, True]))
    assert torch.equal(out["image"][0], batch["image"][0]) and torch.equal(out["K"][0], batch["K"][0])
    assert torch.equal(out["image"][1], batch["image"][1].flip(-1))
    assert torch.equal(out["sources"][1], batch["sources"][1].flip(-1))
    assert torch.equal(out["depth"][1], batch["depth"][1].flip(-1))      # GT at its own size
    assert out["K"][1, 0, 2].item() == W - 1 - 20.0 and out["K"][1, 1, 2].item() == 17.0
    assert out["K"][1, 0, 0].item() == 50.0 and torch.equal(out["distance"], batch["distance"])
    assert batch["K"][1, 0, 2].item() == 20.0                            # input not modified
    listed = hflip_batch(dict(batch, depth=list(batch["depth"])), torch.tensor([True, False]))
    assert torch.equal(listed["depth"][0], batch["depth"][0].flip(-1))
    assert torch.equal(listed["depth"][1], batch["depth"][1])


def test_flipped_scene_warps_like_the_mirrored_scene():
    """The flipped frames with the flipped K and the mirrored motion M·T·M (M = diag(−1, 1, 1))
    warp exactly into the flipped warp of the original: cx → W − 1 − cx is the convention of
    physdepth.geometry (cx → W − cx would shift the warp by a pixel)."""
    batch = _batch(1)
    depth = F.interpolate(batch["depth"], size=(H, W), mode="bilinear")
    T = pose_vec_to_matrix(torch.tensor([[0.01, -0.03, 0.02]]), torch.tensor([[0.2, -0.05, 0.3]]))
    src = batch["sources"][:, 0]
    warped, valid = warp(src, depth, T, batch["K"])
    f = hflip_batch(dict(batch, depth=depth), torch.tensor([True]))
    M = torch.diag(torch.tensor([-1.0, 1.0, 1.0, 1.0]))
    warped_f, valid_f = warp(f["sources"][:, 0], f["depth"], M @ T @ M, f["K"])
    inside = valid[0, 0] & valid.flip(-1)[0, 0]
    assert inside.float().mean() > 0.8
    assert torch.equal(valid_f, valid.flip(-1))
    assert (warped_f - warped.flip(-1))[0][:, inside].abs().max() < 1e-4
    wrong = dict(f, K=f["K"].clone())
    wrong["K"][0, 0, 2] += 1.0                                           # cx → W − cx
    warped_w, _ = warp(f["sources"][:, 0], f["depth"], M @ T @ M, wrong["K"])
    assert (warped_w - warped.flip(-1))[0][:, inside].abs().max() > 1e-2


@pytest.mark.parametrize("flip", [True, False])
def test_training_step_flips_half_the_samples_only_when_asked(flip, monkeypatch):
    torch.set_num_threads(1)
    torch.manual_seed(0)
    cfg = apply_overrides(Config(), ["data.height=64", "data.width=128", f"data.flip={str(flip).lower()}"])
    module = train_mod.PhysDepthModule(cfg.to_dict())
    module.log = module.log_dict = lambda *a, **k: None
    data = SyntheticDataset("night", "train", 2, 64, 128)
    batch = torch.utils.data.default_collate([data[i] for i in range(2)])
    seen = []
    monkeypatch.setattr(train_mod, "compute_losses",
                        lambda b, *a, **k: seen.append(b) or {"loss": torch.tensor(1.0), "terms": {}})
    for step in range(6):
        module.training_step(batch, step)
    flipped = []
    for b in seen:
        for i in range(2):
            same = torch.equal(b["image"][i], batch["image"][i])
            mirrored = torch.equal(b["image"][i], batch["image"][i].flip(-1))
            assert same or mirrored
            if mirrored:   # everything the losses read moved together
                assert torch.equal(b["sources"][i], batch["sources"][i].flip(-1))
                assert b["K"][i, 0, 2] == pytest.approx(127 - batch["K"][i, 0, 2].item())
            else:
                assert torch.equal(b["K"][i], batch["K"][i])
            flipped.append(mirrored)
    assert (0 < sum(flipped) < len(flipped)) if flip else not any(flipped)
