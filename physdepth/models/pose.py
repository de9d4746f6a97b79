"""Pose network (SfMLearner, supp. "Pose Estimation CNN").

Each (target, source) pair is stacked along channels (the red channel by default, so 2 input
channels) and mapped to 6 numbers: axis-angle rotation and translation of the motion from the
target to the source. Stride-2 convolutions with ReLU, a 1x1 convolution to 6 channels with no
activation (zero weights and a forward-motion bias, so the untrained net predicts no rotation
and INIT_FORWARD metres straight ahead for every pair), a global mean, and output scales of
0.01 for rotation (SfMLearner / Monodepth2) and 1 for translation (metres).
``variant="short"`` is the paper's shortened net: 2 convolutions + 1x1.
"""
from __future__ import annotations

import math

import torch
from torch import nn

from physdepth.errors import UserError
from physdepth.models.ppm import channel_indices

VARIANTS = {
    # (channels, kernel) of each stride-2 convolution
    "sfmlearner": [(16, 7), (32, 5), (64, 3), (128, 3), (256, 3), (256, 3), (256, 3)],
    "short": [(16, 7), (32, 5)],
}
ROTATION_SCALE = 0.01      # SfMLearner / Monodepth2: near-identity rotations at the start
# Translations are in metres from the start (the velocity term supervises their length): with
# Monodepth2's 0.01 the pose head needs thousands of Adam steps to reach ~1 m a frame, and the
# depth meanwhile collapses onto its 0.1 m floor (measured: BENCHMARKS.md, training recipe).
TRANSLATION_SCALE = 1.0
# The untrained net predicts this forward motion (metres, earlier frame -> later frame). From
# zero, Adam's first steps move every translation output by about lr whatever its gradient, so
# the direction starts near (1, 1, 1)/sqrt(3); the velocity term then lengthens it along that
# direction and the depth map escapes to its ceiling (measured: BENCHMARKS.md, training recipe).
INIT_FORWARD = 0.5


class PoseNet(nn.Module):
    """SfMLearner pose CNN on channel-stacked frame pairs.

    Args:
        channels: channel set used from each RGB frame (R, G, B, RG, RB, GB, RGB).
        variant: "sfmlearner" (7 convolutions) or "short" (2 convolutions).
    """

    def __init__(self, channels: str = "R", variant: str = "sfmlearner",
                 translation_scale: float = TRANSLATION_SCALE,
                 init_forward: float = INIT_FORWARD) -> None:
        super().__init__()
        if not translation_scale > 0:
            raise UserError(f"pose_translation_scale={translation_scale}: must be > 0")
        if not math.isfinite(init_forward):
            raise UserError(f"pose_init_forward={init_forward}: must be a finite number of metres")
        self.translation_scale = float(translation_scale)
        self.index = channel_indices(channels, "pose_channels")
        if variant not in VARIANTS:
            raise UserError(f"pose_variant={variant!r}: must be one of {', '.join(VARIANTS)}")
        layers: list[nn.Module] = []
        cin = 2 * len(self.index)
        for cout, k in VARIANTS[variant]:
            layers += [nn.Conv2d(cin, cout, k, stride=2, padding=k // 2), nn.ReLU(inplace=True)]
            cin = cout
        head = nn.Conv2d(cin, 6, 1)
        # Zero weights: every pair starts from the same motion, no rotation and `init_forward`
        # metres straight ahead. The velocity term lengthens a translation along its current
        # direction (d|t|/dt = t/|t|), so the start must already point forward: a random head
        # or a zero one (see INIT_FORWARD) gets inflated sideways.
        nn.init.zeros_(head.weight)
        nn.init.zeros_(head.bias)
        with torch.no_grad():
            # Forward motion moves scene points towards the camera: z decreases by the distance.
            head.bias[5] = -float(init_forward) / self.translation_scale
        layers.append(head)
        self.net = nn.Sequential(*layers)

    def forward(self, target: torch.Tensor, sources: torch.Tensor,
                earlier: list[bool] | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """target (B,3,H,W), sources (B,S,3,H,W), RGB in [0,1] ->
        (axisangle (B,S,3), translation (B,S,3)), motion target -> each source.

        As in Monodepth2, every pair is fed in temporal order (earlier frame first), so the
        network always estimates forward motion; for a source that precedes the target the
        estimate (source -> target) is inverted. `earlier[s]` says whether source s precedes
        the target; by default, with the library's [t-1, t+1] sources, the first one does."""
        if target.dim() != 4 or sources.dim() != 5 or sources.shape[0] != target.shape[0] \
                or sources.shape[2:] != target.shape[1:]:
            raise UserError(f"pose: expected target (B,3,H,W) and sources (B,S,3,H,W), got "
                            f"{tuple(target.shape)} and {tuple(sources.shape)}")
        b, s = sources.shape[:2]
        if earlier is None:
            earlier = [True, False] if s == 2 else [False] * s
        flip = torch.tensor(earlier, dtype=torch.bool, device=target.device).view(1, s, 1, 1, 1)
        tgt = target[:, self.index].unsqueeze(1).expand(b, s, -1, -1, -1)
        src = sources[:, :, self.index]
        first, second = torch.where(flip, src, tgt), torch.where(flip, tgt, src)
        pairs = torch.cat([first, second], 2).flatten(0, 1)
        out = self.net((pairs - 0.45) / 0.225).mean((2, 3))
        axisangle, translation = out.view(b, s, 6).split(3, dim=-1)
        axisangle, translation = axisangle * ROTATION_SCALE, translation * self.translation_scale
        inv_axis, inv_trans = invert_pose(axisangle, translation)
        f = flip.view(1, s, 1)
        return torch.where(f, inv_axis, axisangle), torch.where(f, inv_trans, translation)


def invert_pose(axisangle: torch.Tensor, translation: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The inverse rigid motion in the same parameters: R' = R^T (axis-angle −ω), t' = −R^T t."""
    from kornia.geometry.conversions import axis_angle_to_rotation_matrix
    shape = axisangle.shape
    rot = axis_angle_to_rotation_matrix(axisangle.reshape(-1, 3)).view(*shape[:-1], 3, 3)
    inv_t = -(rot.transpose(-1, -2) @ translation.unsqueeze(-1)).squeeze(-1)
    return -axisangle, inv_t
