"""The tiny model, trained a few dozen steps on one synthetic sample, lowers its photometric loss
substantially: model, pose, warping and losses are wired so that gradients improve the fit."""
import torch

from physdepth.config import LossConfig
from physdepth.data.synth.dataset import SyntheticDataset
from physdepth.losses.objective import compute_losses
from physdepth.models import create_model


def test_tiny_overfits_one_sample():
    torch.set_num_threads(1)
    torch.manual_seed(0)
    # 32x64 and the fused Adam: half the CPU of 64x128 with the default (for-loop) Adam, whose
    # step over tiny's 17.8 M parameters cost as much as the backward pass. The loss ratio after
    # 60 steps is the same (0.656 here against 0.669 at 64x128; the limit is 0.75).
    batch = torch.utils.data.default_collate([SyntheticDataset("day", "train", 1, 32, 64)[0]])
    model = create_model("tiny")
    cfg = LossConfig()
    opt = torch.optim.Adam(model.parameters(), lr=5e-4, fused=True)
    history = []
    for _ in range(60):
        out = model(batch["image"])
        axisangle, translation = model.pose(batch["image"], batch["sources"])
        result = compute_losses(batch, out, axisangle, translation, cfg)
        opt.zero_grad()
        result["loss"].backward()
        opt.step()
        history.append(float(result["terms"]["photometric"]))
    first, last = sum(history[:3]) / 3, sum(history[-3:]) / 3
    # The forward pose start already explains much of the motion (0.067 against 0.126 from
    # the identity), so the margin left to fit is smaller than from a zero start.
    assert last < 0.75 * first, history
