"""Training-free scattering physics: the dark channel, airlight, and dark-channel-prior depth.

He, Sun and Tang (CVPR 2009) observe that in haze-free outdoor images most local patches have
some pixel that is dark in at least one colour channel. Under the Koschmieder model
I = J·t + A·(1 − t), t = exp(−β·d), the dark channel of I/A is then ≈ 1 − t, so

    t̂ = 1 − ω · min_patch min_c I_c / A_c,         d̂ = −ln t̂ / β̂.

β is unknown from one image, so the depth is relative (scored with median scaling). The airlight
A is read where the dark channel is brightest (the most haze-opaque pixels, He et al. 2009). This
gives the RCA Koschmieder form its A (:func:`rca_airlight`: read in the space of f(R), fixed at
night), and anyone a physics reference with no learned weight.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F

DCP_OMEGA = 0.95        # keep a little haze (He et al.): depth stays finite at the brightest pixel
DCP_T_MIN = 0.05        # transmission floor: d̂ ≤ −ln(0.05) ≈ 3 / β̂
AIRLIGHT_TOP = 0.001    # share of brightest dark-channel pixels that vote for A
NIGHT_AIRLIGHT = 0.1    # the paper's study airlight (a dark A: night), RCA's A on a night frame
# A frame whose mean brightness (mean of R, G, B over the image) is below this is a night frame.
# Measured on the synthetic world (64×128, 6 frames each): night 0.27–0.31, day 0.35–0.43,
# night-fog 0.34–0.37, rain 0.49–0.54, fog 0.59–0.63; real night frames (RobotCar) are darker.
NIGHT_MEAN = 0.32


def patch_size(height: int, width: int) -> int:
    """An odd patch side for the dark channel: 15 px at 600 px (the paper's), scaled to the image
    and at least 3."""
    side = max(3, int(round(15 * min(height, width) / 600)))
    return side + 1 - side % 2


def dark_channel(image: torch.Tensor, patch: int | None = None) -> torch.Tensor:
    """Minimum over colour channels and a square patch: (B,C,H,W) -> (B,1,H,W)."""
    patch = patch or patch_size(*image.shape[-2:])
    low = image.amin(dim=1, keepdim=True)
    return -F.max_pool2d(-low, patch, stride=1, padding=patch // 2)


@torch.no_grad()
def estimate_airlight(image: torch.Tensor, patch: int | None = None,
                      top: float = AIRLIGHT_TOP, values: torch.Tensor | None = None) -> torch.Tensor:
    """Per-image airlight A (B,C,1,1): the mean colour of the pixels whose dark channel is in the
    top ``top`` share of the image (at least one pixel). ``values`` (B,C',H,W): read A from these
    maps at those pixels instead (e.g. f(R)), giving (B,C',1,1)."""
    b, _, h, w = image.shape
    source = image if values is None else values
    c = source.shape[1]
    dark = dark_channel(image, patch).flatten(1)
    k = max(1, int(round(top * h * w)))
    idx = dark.topk(k, dim=1).indices                           # (B, k)
    pixels = source.flatten(2).gather(2, idx[:, None].expand(b, c, k))
    return pixels.mean(dim=2).view(b, c, 1, 1).clamp(1e-3, 1.0)


def is_night(image: torch.Tensor, night_mean: float = NIGHT_MEAN) -> torch.Tensor:
    """(B,) bool: frames whose mean brightness is below ``night_mean`` (see NIGHT_MEAN)."""
    return image.flatten(1).mean(1) < night_mean


@torch.no_grad()
def rca_airlight(image: torch.Tensor, f_r: torch.Tensor, night_mean: float = NIGHT_MEAN) -> torch.Tensor:
    """The airlight (B,1,1,1) of RCA's Koschmieder form, in the space of f(R): the mean of f(R)
    where the image's dark channel is brightest. f(R) is what the inversion compares with A, and
    once f(R) is tone-mapped, A read from raw RGB would sit on another scale. On a night frame
    (:func:`is_night`) A is the paper's fixed NIGHT_AIRLIGHT: there the brightest dark-channel
    pixels are the lamps, not the air. Detached: A is an estimate, not something to train."""
    a = estimate_airlight(image, values=f_r.detach())
    night = is_night(image, night_mean).view(-1, 1, 1, 1)
    return torch.where(night, torch.full_like(a, NIGHT_AIRLIGHT), a)


@torch.no_grad()
def dark_channel_depth(image: torch.Tensor, omega: float = DCP_OMEGA, t_min: float = DCP_T_MIN,
                       beta: float = 1.0) -> torch.Tensor:
    """Dark-channel-prior depth (B,1,H,W) of RGB images (B,3,H,W) in [0, 1]: −ln t̂ / β, relative
    (β unknown; 1 by default) and strictly positive."""
    airlight = estimate_airlight(image)
    t = 1.0 - omega * dark_channel(image / airlight)
    return (-torch.log(t.clamp(t_min, 1.0)) / beta).clamp(min=1e-3)


class DarkChannelPrior:
    """The dark-channel prior as a depth "model": a callable images (B,3,H,W) -> depth (B,1,H,W),
    like a trained Predictor, for `physdepth evaluate --model dcp` and the study. Not metric:
    score it with median scaling."""

    name = "dcp"
    metric = False
    input_size = None

    def __call__(self, images: torch.Tensor) -> torch.Tensor:
        return dark_channel_depth(images.float().clamp(0, 1))


@torch.no_grad()
def scene_airlight(image: torch.Tensor, night_mean: float = NIGHT_MEAN) -> torch.Tensor:
    """The airlight (B,3,1,1) of an RGB frame (B,3,H,W) in [0, 1], for adding haze to it (Model B):
    the frame's own estimate (:func:`estimate_airlight`: the bright haze of a fog frame), and on a
    night frame (:func:`is_night`) the paper's NIGHT_AIRLIGHT, as the brightest dark-channel
    pixels there are lamps, not the air."""
    a = estimate_airlight(image)
    night = is_night(image, night_mean).view(-1, 1, 1, 1)
    return torch.where(night, torch.full_like(a, NIGHT_AIRLIGHT), a)
