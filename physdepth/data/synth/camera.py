"""The camera of a synthetic sequence: focal length, mounting height, auto-exposure and lens effects.

The canyon keeps its one camera (``FIXED``: f = 0.58·width, 1.5 m, a fixed exposure per
condition, no lens effects), so its samples do not change. The other scene types draw a camera
per sequence (``draw_camera``), independent of the condition, so a scene seen under two
conditions is seen through the same camera:

* focal length 0.45–0.75 × width (horizontal field of view 67–96°), mounting height 1.25–1.95 m;
* auto-exposure (most sequences): the exposure meters each frame's radiance and moves half-way
  (in log) towards it every frame, within 1/8 … 8 × the condition's exposure;
* vignetting (half the sequences): the light falls by ``vignetting`` at the image corners, as
  1 − k·r² (r = 1 at a corner);
* motion blur (half): the exposure lasts ``blur`` seconds, during which the camera moves; every
  pixel is averaged along its own flow (true depth and pose), so near surfaces smear more;
* drops on the lens (rain conditions only, most rain sequences): blurred discs of the scene.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, field

import cv2
import numpy as np

from physdepth.data.synth.render import Condition

AE_RANGE = 8.0                  # auto-exposure stays within 1/8 … 8 × the condition's exposure
AE_RATE = 0.5                   # share (in log) of the way to the metered exposure moved per frame
# Metered luminance (below) per unit of exposure that auto-exposure aims at, per condition: the
# median over canyon frames (val 0-3, 48x160) under the condition's fixed exposure, so a scene as
# bright as the canyon keeps about the canyon's exposure and look (fog stays bright).
AE_KEYS = {"day": 0.14, "night": 0.12, "fog": 0.40, "rain": 0.29, "night-fog": 0.15, "night-rain": 0.20}
AE_KEY_OTHER = 0.14
BLUR_STEPS = 3                  # samples along each pixel's flow


@dataclass(frozen=True)
class Camera:
    """Intrinsics, mounting and sensor behaviour of one sequence's camera (all recorded)."""
    focal: float = 0.58          # focal length / image width
    height: float = 1.5          # mounting height above the road (m)
    auto_exposure: bool = False
    vignetting: float = 0.0      # relative light loss at the corners (0: none)
    blur: float = 0.0            # exposure time (s) for motion blur (0: none)
    drops: tuple = field(default=())   # lens drops (x, y, radius) as fractions of the width (rain only)

    def K(self, height: int, width: int) -> np.ndarray:
        """Pinhole K at (height, width), principal point at the centre (the canyon's convention)."""
        f = self.focal * width
        return np.array([[f, 0, width / 2.0], [0, f, height / 2.0], [0, 0, 1]], dtype=np.float64)

    def as_dict(self) -> dict:
        """Plain values for the sequence's metadata."""
        d = asdict(self)
        d["drops"] = [list(map(float, x)) for x in self.drops]
        return d


FIXED = Camera()


def draw_camera(rng: np.random.Generator) -> Camera:
    """A sequence's camera; every value is drawn whatever is used, so each draw is stable."""
    focal = rng.uniform(0.45, 0.75)
    height = rng.uniform(1.25, 1.95)
    ae = rng.random() < 0.75
    vig = rng.uniform(0.15, 0.45) if rng.random() < 0.5 else 0.0
    blur = rng.uniform(0.004, 0.03) if rng.random() < 0.5 else 0.0
    n = int(rng.integers(3, 12))
    drops = tuple((float(x), float(y), float(r)) for x, y, r in
                  zip(rng.uniform(0, 1, n), rng.uniform(0, 0.3, n), rng.uniform(0.012, 0.04, n)))
    use_drops = rng.random() < 0.7
    return Camera(float(focal), float(height), bool(ae), float(vig), float(blur), drops if use_drops else ())


def metered(radiance: np.ndarray, cond: Condition) -> float:
    """Mean luminance of a frame, each pixel clipped at twice the condition's full scale (so a
    few lamps do not decide the exposure), centre-weighted."""
    h, w = radiance.shape[:2]
    lum = radiance @ np.array([0.3, 0.59, 0.11], np.float32)
    yy, xx = np.meshgrid(np.linspace(-1, 1, h), np.linspace(-1, 1, w), indexing="ij")
    weight = np.exp(-(xx ** 2 + yy ** 2))
    return float((np.minimum(lum, 2.0 * cond.exposure) * weight).sum() / weight.sum())


def auto_exposure(radiance: np.ndarray, cond: Condition, previous: float | None) -> float:
    """The exposure (radiance at full scale) of a frame: from the previous frame's towards the
    metered one (the first frame of a clip starts adapted)."""
    key = AE_KEYS.get(cond.name, AE_KEY_OTHER)
    target = np.clip(metered(radiance, cond) / key, cond.exposure / AE_RANGE, cond.exposure * AE_RANGE)
    if previous is None:
        return float(target)
    return float(np.exp((1 - AE_RATE) * np.log(previous) + AE_RATE * np.log(target)))


def vignette(image: np.ndarray, strength: float) -> np.ndarray:
    """Multiply by 1 − k·r², r the distance from the centre, 1 at the corners."""
    if strength <= 0:
        return image
    h, w = image.shape[:2]
    yy, xx = np.meshgrid((np.arange(h) + 0.5 - h / 2) / (h / 2), (np.arange(w) + 0.5 - w / 2) / (w / 2), indexing="ij")
    fall = 1.0 - strength * (xx ** 2 + yy ** 2) / 2.0
    return (image * fall[..., None]).astype(np.float32)


def lens_drops(image: np.ndarray, drops: tuple) -> np.ndarray:
    """Water drops on the lens: out-of-focus discs showing a blurred, dimmed image of the scene
    around them (a drop is a small lens that gathers light from a wide cone)."""
    if not drops:
        return image
    h, w = image.shape[:2]
    img = image.astype(np.float32)
    blurred = cv2.GaussianBlur(img, (0, 0), max(1.0, 0.02 * w), borderType=cv2.BORDER_REFLECT)
    cover = np.zeros((h, w), np.float32)
    for x, y, r in drops:                      # each disc only within its bounding box
        cx, cy, rad = x * w, y * w, max(r * w, 0.5)
        r0, r1 = max(int(cy - rad) - 1, 0), min(int(cy + rad) + 2, h)
        c0, c1 = max(int(cx - rad) - 1, 0), min(int(cx + rad) + 2, w)
        if r1 <= r0 or c1 <= c0:
            continue
        yy, xx = np.mgrid[r0:r1, c0:c1].astype(np.float32) + 0.5
        rr = np.hypot(xx - cx, yy - cy) / rad
        cover[r0:r1, c0:c1] = np.maximum(cover[r0:r1, c0:c1], np.clip((1.0 - rr) * 3.0, 0.0, 1.0))
    return img * (1 - cover[..., None]) + cover[..., None] * blurred * 0.9


def motion_blur(image: np.ndarray, depth: np.ndarray, c2w: np.ndarray, c2w_before: np.ndarray,
                K: np.ndarray, share: float) -> np.ndarray:
    """Average each pixel along the path its scene point takes in the image while the camera
    moves from ``share`` of the way back towards ``c2w_before`` to ``c2w`` (true depth; sky at
    infinity moves with the rotation only)."""
    if share <= 0:
        return image
    h, w = depth.shape
    jj, ii = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    rays = np.stack([jj, ii, np.ones_like(jj)], -1) @ np.linalg.inv(K).T
    far = depth <= 0
    pts = rays * np.where(far, 1.0, depth)[..., None]
    step = np.linalg.inv(c2w_before) @ c2w                     # now → before
    acc = np.zeros_like(image, dtype=np.float32)
    for k in range(BLUR_STEPS):
        s = share * k / max(BLUR_STEPS - 1, 1)
        rot = _slerp_rot(step[:3, :3], s)
        trans = step[:3, 3] * s
        cam = pts @ rot.T + np.where(far[..., None], 0.0, trans)
        u = K[0, 0] * cam[..., 0] / cam[..., 2] + K[0, 2] - 0.5
        v = K[1, 1] * cam[..., 1] / cam[..., 2] + K[1, 2] - 0.5
        # the frame's own image sampled where each pixel's point was s of the way back: a blur
        # along every pixel's flow line (exact for flows that vary slowly across the image)
        acc += cv2.remap(image.astype(np.float32), u.astype(np.float32), v.astype(np.float32),
                         cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return acc / BLUR_STEPS


def _slerp_rot(r: np.ndarray, s: float) -> np.ndarray:
    """The rotation ``s`` of the way from identity to ``r`` (axis-angle scaled)."""
    vec, _ = cv2.Rodrigues(r)
    out, _ = cv2.Rodrigues(vec * s)
    return out
