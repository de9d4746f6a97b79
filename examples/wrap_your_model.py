"""Wrap your own depth network with PhysDepth's Physical Prior Module and losses.

Copy this file and replace ``MyDepthNet`` with your model. It shows both ways to plug in:

* fusion  — your model exposes ``encode`` / ``decode`` and its decoder takes extra skip
  features; the PPM's stride-8/16/32 maps are concatenated into it (the paper's way);
* refine  — your model is a black box image -> depth (here: frozen, as if pretrained); a light
  head fuses its depth with the PPM features and outputs refined depth (identical at start).

Each is trained for a few steps on the built-in synthetic night world with the library's
losses (photometric + RCA + velocity + smoothness), printing the loss.

    python examples/wrap_your_model.py [--steps 20] [--height 64] [--width 128]
"""
from __future__ import annotations

import argparse
import itertools
import time

import torch
import torch.nn.functional as F
from torch import nn

from physdepth.config import LossConfig
from physdepth.data.synth.dataset import SyntheticDataset
from physdepth.losses.objective import compute_losses
from physdepth.models.hosts import widen_input
from physdepth.models.pose import PoseNet
from physdepth.models.ppm import PhysicalPriorModule
from physdepth.models.plugin import FusionPlugin, RefinePlugin

MIN_DEPTH, MAX_DEPTH = 0.1, 80.0


def conv_gn(cin: int, cout: int, stride: int = 1) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, 3, stride, 1), nn.GroupNorm(4, cout), nn.SiLU())


class MyDepthNet(nn.Module):
    """Stand-in for *your* model: a 5-stage encoder (strides 2..32) and a decoder that merges
    encoder skips. What makes it a fusion host is marked "FUSION HOST"."""

    # FUSION HOST: the strides at which decode() can take extra features.
    extra_skip_strides = (8, 16, 32)
    min_depth, max_depth = MIN_DEPTH, MAX_DEPTH      # optional; read by the plug-ins

    def __init__(self, widths: tuple[int, ...] = (16, 24, 32, 48, 64)) -> None:
        super().__init__()
        self.widths = widths
        self.stages = nn.ModuleList(conv_gn(a, b, 2) for a, b in zip((3,) + widths[:-1], widths))
        # merge[k] consumes stride 2^(k+1): the upsampled map (+ the encoder skip there).
        self.bottom = conv_gn(widths[4], widths[4])                            # stride 32
        self.merge = nn.ModuleList(conv_gn(widths[k + 1] + widths[k], widths[k])
                                   for k in range(4))                           # strides 2..16
        self.head = nn.Conv2d(widths[0], 1, 3, padding=1)
        self.extra_skip_channels: dict[int, int] = {}

    def _consumer(self, stride: int) -> tuple[nn.Sequential, int]:
        """The block that reads the map of `stride`, and its input channels without extras."""
        if stride == 32:
            return self.bottom, self.widths[4]
        k = stride.bit_length() - 2
        return self.merge[k], self.widths[k + 1] + self.widths[k]

    # FUSION HOST: called once by FusionPlugin with the PPM's {stride: channels}.
    def enable_extra_skips(self, channels: dict[int, int]) -> None:
        for stride, ch in channels.items():
            block, base = self._consumer(stride)
            block[0] = widen_input(block[0], base, ch)   # zero weights on the new inputs
        self.extra_skip_channels = dict(channels)

    # FUSION HOST: image (H, W multiples of 32) -> feature maps.
    def encode(self, image: torch.Tensor) -> list[torch.Tensor]:
        feats, x = [], (image - 0.45) / 0.225
        for stage in self.stages:
            x = stage(x)
            feats.append(x)
        return feats

    # FUSION HOST: features + {stride: extra map} -> depth(s) in metres, full resolution first.
    def decode(self, feats: list[torch.Tensor], extra: dict[int, torch.Tensor] | None = None):
        extra = extra or {}
        with_extra = (lambda s, *maps: torch.cat([*maps, extra[s]], 1) if s in extra
                      else torch.cat(maps, 1))
        x = self.bottom(with_extra(32, feats[4]))
        for k in range(3, -1, -1):                       # strides 16, 8, 4, 2
            x = F.interpolate(x, scale_factor=2.0, mode="nearest")
            x = self.merge[k](with_extra(2 ** (k + 1), x, feats[k]))
        x = F.interpolate(x, scale_factor=2.0, mode="bilinear", align_corners=False)
        disparity = 1.0 / MIN_DEPTH * torch.sigmoid(self.head(x)) + 1.0 / MAX_DEPTH
        return 1.0 / disparity

    # The black-box view used by RefinePlugin: image -> depth (B,1,H,W).
    def forward(self, image: torch.Tensor) -> torch.Tensor:
        return self.decode(self.encode(image))


def train(model: nn.Module, data: SyntheticDataset, steps: int, batch_size: int,
          label: str) -> None:
    """A few Adam steps with the PhysDepth objective; prints the loss."""
    loader = torch.utils.data.DataLoader(data, batch_size=batch_size, shuffle=True, drop_last=True)
    batches = itertools.cycle(list(loader))              # render once, reuse
    params = [p for p in model.parameters() if p.requires_grad]
    print(f"{label}: {sum(p.numel() for p in params) / 1e6:.2f} M trainable parameters")
    opt = torch.optim.Adam(params, lr=2e-4)
    loss_cfg = LossConfig()                              # photometric + RCA + velocity + smoothness
    start = time.perf_counter()
    for step in range(1, steps + 1):
        batch = next(batches)
        out = model(batch["image"])                      # DepthOutput: depth, d_r, f_r, mu, lam, ...
        axisangle, translation = model.pose(batch["image"], batch["sources"])
        result = compute_losses(batch, out, axisangle, translation, loss_cfg,
                                min_depth=MIN_DEPTH, max_depth=MAX_DEPTH)
        opt.zero_grad()
        result["loss"].backward()
        opt.step()
        if step == 1 or step % 5 == 0 or step == steps:
            terms = "  ".join(f"{k} {float(result['terms'][k]):.4f}"
                              for k in ("photometric", "rca", "velocity") if k in result["terms"])
            print(f"  step {step:3d}  loss {result['loss'].item():.4f}  ({terms})")
    print(f"  {(time.perf_counter() - start) / steps:.2f} s/step")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=20)
    parser.add_argument("--batch-size", type=int, default=4)
    parser.add_argument("--height", type=int, default=64)
    parser.add_argument("--width", type=int, default=128)
    parser.add_argument("--condition", default="night")
    args = parser.parse_args()
    torch.manual_seed(0)
    data = SyntheticDataset(args.condition, "train", num_samples=4 * args.batch_size,
                            height=args.height, width=args.width)

    # 1. Fusion: the PPM's features go into your decoder; your network trains with it.
    fused = FusionPlugin(MyDepthNet(), ppm=PhysicalPriorModule(), pose_net=PoseNet())
    train(fused, data, args.steps, args.batch_size, "fusion (MyDepthNet + PPM in its decoder)")

    # 2. Refinement: your network is a black box (frozen here, as a pretrained model would be);
    #    only the PPM, the refinement head and the pose net train.
    black_box = MyDepthNet()
    refined = RefinePlugin(black_box, ppm=PhysicalPriorModule(), pose_net=PoseNet(),
                           train_host=False)
    image = data[0]["image"][None]
    with torch.no_grad():
        same = torch.equal(refined(image).depth, black_box(image))
    print(f"refine: output equals the host's before training: {same}")
    train(refined, data, args.steps, args.batch_size, "refine (frozen MyDepthNet + PPM head)")


if __name__ == "__main__":
    main()
