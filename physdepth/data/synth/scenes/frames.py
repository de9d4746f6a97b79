"""Rendering an open scene's frames: cast, shade, emitters, then the camera (motion blur, rain,
lens drops, glare, vignetting, auto-exposure) and the sensor, with a moving mask per frame."""
from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from physdepth.data.synth.camera import auto_exposure, lens_drops, motion_blur, vignette
from physdepth.data.synth.render import Condition, glare, rain_streaks, sensor, splat_points
from physdepth.data.synth.scene import FRAME_DT
from physdepth.data.synth.scenes import OpenScene
from physdepth.data.synth.scenes.shading import daylight, emitters, shade
from physdepth.data.synth.scenes.world import cast_world, moving_mask


@dataclass
class Rendered:
    """Per frame (F, ...): noisy and noise-free 8-bit RGB, radiance after the lens, z-depth
    (0 = sky), the moving mask and the exposure used (radiance at full scale)."""
    rgb: np.ndarray
    rgb_clean: np.ndarray | None
    radiance: np.ndarray
    depth: np.ndarray
    moving: np.ndarray
    exposure: np.ndarray


def render_open(scene: OpenScene, frames: list[int], height: int, width: int, cond: Condition,
                noise_seed: tuple, noise: bool = True, clean: bool = True, effects: bool = True,
                exposure_before: float | None = None) -> Rendered:
    """Render frames ``frames`` (indices into scene.poses, increasing) of an open scene.

    Traffic is placed at each frame's time (index × 0.1 s). The noise of frame f comes from
    ``noise_seed + (f,)``. ``effects=False`` renders through an ideal camera (no motion blur,
    lens drops, vignetting or auto-exposure: the condition's exposure). Auto-exposure carries
    from frame to frame in ``frames`` (``exposure_before``: the state before the first).
    """
    cam = scene.camera
    K = cam.K(height, width)
    rgb, clean_list, rad, depth, moving, exposure = [], [], [], [], [], []
    state = exposure_before
    for f in frames:
        c2w = scene.poses[f]
        boxes = scene.world.boxes_at(f * FRAME_DT)
        hits = cast_world(scene.world, boxes, c2w, K, height, width)
        d = np.where(np.isfinite(hits.t), hits.t, 0.0).reshape(height, width)
        img = shade(scene.world, boxes, hits, c2w, K, cond)
        img = splat_points(img, d, *emitters(scene.world, boxes, c2w, cond), c2w, K, cond)
        rng = np.random.default_rng(np.random.SeedSequence(tuple(noise_seed) + (f,)))
        if effects and cam.blur > 0:
            before = scene.poses[f - 1] if f > 0 else scene.pose_before
            img = motion_blur(img, d, c2w, before, K, cam.blur / FRAME_DT)
        if daylight(scene.world, c2w[None, :3, 3])[0] > 0.5:     # no rain falls under a tunnel's roof
            img = rain_streaks(img, cond, rng)
        if effects and cond.rain > 0:
            img = lens_drops(img, cam.drops)
        img = glare(img, cond).astype(np.float32)
        if effects:
            img = vignette(img, cam.vignetting)
        expo = cond.exposure
        if effects and cam.auto_exposure:
            expo = state = auto_exposure(img, cond, state)
        cf = cond if expo == cond.exposure else replace(cond, exposure=expo)
        clean_f = sensor(img, cf, None) if (clean or not noise) else None
        rgb.append(sensor(img, cf, rng) if noise else clean_f)
        clean_list.append(clean_f)
        rad.append(img)
        depth.append(d.astype(np.float32))
        moving.append(moving_mask(hits, boxes))
        exposure.append(expo)
    return Rendered(np.stack(rgb), np.stack(clean_list) if clean else None, np.stack(rad), np.stack(depth),
                    np.stack(moving), np.array(exposure))
