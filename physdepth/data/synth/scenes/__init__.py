"""The synthetic world's scene types and their names in the ``synth:`` data spec.

``canyon`` is the original street canyon (synth/scene.py, unchanged); the others are open
scenes (synth/scenes/world.py) built by one function each: ``rural`` and ``curve``
(scenes/rural.py), ``intersection`` (scenes/urban.py), ``tunnel`` (scenes/tunnel.py). A scene
is a pure function of (scene type, seed, split, index); the condition only lights it.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np

from physdepth.data.synth.camera import FIXED, Camera, draw_camera
from physdepth.data.synth.scenes.layout import trajectory
from physdepth.data.synth.scenes.rural import curve, rural
from physdepth.data.synth.scenes.tunnel import tunnel
from physdepth.data.synth.scenes.urban import intersection
from physdepth.data.synth.scenes.world import World
from physdepth.errors import UserError

BUILDERS: dict[str, Callable[..., World]] = {"rural": rural, "curve": curve, "intersection": intersection,
                                             "tunnel": tunnel}
SCENE_TYPES: tuple[str, ...] = ("canyon",) + tuple(BUILDERS)
MIX = "mix"                     # every scene type, in SCENE_TYPES order
CAMERAS = ("vary", "fixed")     # a camera drawn per sequence, or the canyon's one camera
_STREAM = 28                    # seed word that separates the open scenes' streams from the canyon's
_CAMERA_STREAM = 1


def parse_scenes(value: str | Sequence[str] | None) -> tuple[str, ...]:
    """``"rural+canyon"`` / ``["rural", "canyon"]`` / ``"mix"`` → the scene types, in the order
    given (repeats weigh a type more). UserError on one line naming an unknown value."""
    known = f"known: {', '.join(SCENE_TYPES)} (join with '+', or {MIX} for all)"
    if value is None or (isinstance(value, str) and not value.strip()):
        raise UserError(f"scenes={value!r}: name at least one scene type; {known}")
    parts = value.split("+") if isinstance(value, str) else list(value)
    names: list[str] = []
    for part in parts:
        name = str(part).strip()
        if name == MIX:
            names += SCENE_TYPES
        elif name in SCENE_TYPES:
            names.append(name)
        else:
            raise UserError(f"unknown synthetic scene type {name!r} in scenes={value!r}; {known}")
    if not names:
        raise UserError(f"scenes={value!r}: name at least one scene type; {known}")
    return tuple(names)


def check_camera(value: str) -> str:
    """A valid camera mode, else UserError naming the value."""
    if value not in CAMERAS:
        raise UserError(f"unknown synthetic camera {value!r}; known: {', '.join(CAMERAS)}")
    return value


@dataclass
class OpenScene:
    """An open scene ready to render: the world, the camera, camera-to-world poses (F, 4, 4), the
    distances (F,) (distance[0]: the step before frame 0) and the pose one frame before frame 0."""
    world: World
    camera: Camera
    poses: np.ndarray
    distances: np.ndarray
    pose_before: np.ndarray


def open_scene(scene: str, seed_words: tuple, n_frames: int, camera: str = "vary") -> OpenScene:
    """Scene type ``scene`` (not the canyon) with a camera path of n_frames, a pure function of
    (scene, seed_words); the camera comes from a stream of its own, so "fixed" changes nothing
    else."""
    words = [int(x) for x in seed_words] + [_STREAM, SCENE_TYPES.index(scene)]
    cam = draw_camera(np.random.default_rng(np.random.SeedSequence(words + [_CAMERA_STREAM]))) \
        if check_camera(camera) == "vary" else FIXED
    rng = np.random.default_rng(np.random.SeedSequence(words))
    speed0, accel, z0 = rng.uniform(5.0, 15.0), rng.uniform(-0.5, 0.5), rng.uniform(0.0, 50.0)
    z_hi = z0 + 1.7 * n_frames + 5.0
    world = BUILDERS[scene](rng, z0, z_hi, cam, speed0)
    poses, dist, before = trajectory(rng, world, cam, n_frames, z0, speed0, accel)
    return OpenScene(world, cam, poses, dist, before)
