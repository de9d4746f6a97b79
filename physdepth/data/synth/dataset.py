"""The built-in synthetic adverse-condition driving world (the default data of every command).

Procedural streets (road, lane markings, kerbs, sidewalks, facades with gaps, parked cars, poles,
street lamps) are ray cast for a camera driving at 5–15 m/s (10 Hz) with small yaw / pitch
motion, and rendered in linear radiance under day / night / fog / rain (and night-fog,
night-rain) lighting with Beer–Lambert extinction, airlight, glare, rain and a noisy 8-bit
sensor (see synth/render.py for the physics). Ground truth is z-depth in metres (0 = sky).
That street canyon is the default scene type; ``scenes=`` adds open roads, bends and slopes,
intersections and tunnels with moving traffic and a camera drawn per sequence
(synth/scenes/, synth/camera.py).

Determinism: a scene is a pure function of (scene type, seed, split, index); the sensor noise
and rain of a frame also depend on the condition and the frame. Train / val / test use disjoint
seed streams. With several scene types, sample i is of type ``scenes[i % len(scenes)]``.

Folder writer split assignment (write_synthetic): whole sequences go to one split each (no scene
is shared between splits), about 70 % train / 10 % val / 20 % test with at least one sequence per
split when there are enough; every split file lists the frames 1 … M−2 of its sequences (the
frames with both neighbours). With fewer sequences than splits, splits share sequences (a smoke
test setting; a warning is logged).
"""
from __future__ import annotations

import json
import logging
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from physdepth.data.readers.folder import (write_calib, write_frame, write_moving, write_sequence_meta,
                                           write_split)
from physdepth.data.sample import make_sample
from physdepth.data.synth.cache import DEFAULT_MAX_GB, RenderCache, RenderedSample
from physdepth.data.synth.render import (CONDITIONS, Condition, get_condition, glare, rain_streaks, sensor, shade,
                           splat_emitters)
from physdepth.data.synth.camera import FIXED
from physdepth.data.synth.scene import Street, cast_rays, intrinsics, make_street, make_trajectory
from physdepth.data.synth.scenes import SCENE_TYPES, OpenScene, check_camera, open_scene, parse_scenes
from physdepth.data.synth.scenes.frames import render_open
from physdepth.errors import UserError
from physdepth.files.atomic import write_atomic

log = logging.getLogger(__name__)

SPLITS = {"train": 1, "val": 2, "test": 3}
_WRITER_STREAM = 4
CONDITION_NAMES = tuple(CONDITIONS)
__all__ = ["SyntheticDataset", "render_frames", "render_sequence", "write_synthetic", "intrinsics",
           "CONDITIONS", "CONDITION_NAMES", "Condition", "get_condition", "Frames", "SCENE_TYPES",
           "parse_scenes", "scene_metadata"]


@dataclass
class Frames:
    """A rendered clip. rgb / rgb_clean: (F, H, W, 3) float32 in [0, 1] (8-bit levels), the
    second without sensor noise; radiance: (F, H, W, 3) linear, after glare (before the sensor);
    depth: (F, H, W) z-depth metres, 0 = sky; poses: (F, 4, 4) camera-to-world; K: (3, 3);
    distances: (F,) metres from frame i−1 to i; moving: (F, H, W) bool, pixels on moving
    vehicles (all False in the canyon); exposure: (F,) radiance at full scale per frame."""
    rgb: np.ndarray
    rgb_clean: np.ndarray | None
    radiance: np.ndarray
    depth: np.ndarray
    poses: np.ndarray
    K: np.ndarray
    distances: np.ndarray
    moving: np.ndarray | None = None
    exposure: np.ndarray | None = None


def _check_size(height: int, width: int) -> None:
    for name, v in (("height", height), ("width", width)):
        if not isinstance(v, (int, np.integer)) or v < 8:
            raise UserError(f"synthetic {name} must be an integer of at least 8, got {v!r}")


def render_frames(street: Street, poses: np.ndarray, height: int, width: int,
                  condition: str | Condition = "night", noise_seed: int | tuple = 0,
                  distances: np.ndarray | None = None, noise: bool = True, clean: bool = True) -> Frames:
    """Render frames of `street` seen from camera-to-world `poses` (F, 4, 4).

    Returns both the noisy and the noise-free sensor image of every frame (the rain streaks and
    noise are drawn from `noise_seed` and the frame number). With noise=False, rgb = rgb_clean;
    with clean=False the noise-free image is skipped (rgb_clean is then None; saves time).
    """
    _check_size(height, width)
    cond = get_condition(condition)
    K = intrinsics(height, width)
    seed = tuple(np.atleast_1d(noise_seed).tolist())
    rgb, clean_list, rad, depth = [], [], [], []
    for f, c2w in enumerate(poses):
        hits = cast_rays(street, c2w, K, height, width)
        d = np.where(np.isfinite(hits.t), hits.t, 0.0).reshape(height, width)
        img = shade(street, hits, c2w, K, cond)
        img = splat_emitters(img, d, street, c2w, K, cond)
        rng = np.random.default_rng(np.random.SeedSequence(seed + (f,)))
        img = rain_streaks(img, cond, rng)
        img = glare(img, cond).astype(np.float32)
        clean_f = sensor(img, cond, None) if (clean or not noise) else None
        rgb.append(sensor(img, cond, rng) if noise else clean_f)
        clean_list.append(clean_f)
        rad.append(img)
        depth.append(d.astype(np.float32))
    if distances is None:
        distances = np.r_[np.nan, np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1)]
    return Frames(np.stack(rgb), np.stack(clean_list) if clean else None, np.stack(rad), np.stack(depth), np.asarray(poses),
                  K.astype(np.float32), np.asarray(distances, dtype=np.float64))


def scene_for(seed_words: tuple, n_frames: int) -> tuple[Street, np.ndarray, np.ndarray]:
    """A street and a camera path of n_frames, both a pure function of seed_words."""
    rng = np.random.default_rng(np.random.SeedSequence(list(seed_words)))
    poses, dist = make_trajectory(rng, n_frames, z0=rng.uniform(0.0, 50.0))
    street = make_street(rng, float(poses[0, 2, 3]), float(poses[-1, 2, 3]))
    return street, poses, dist


def render_sequence(condition: str = "night", n_frames: int = 3, height: int = 96, width: int = 320,
                    seed: int = 0, split: str = "train", index: int = 0, noise: bool = True,
                    scene: str = "canyon", camera: str = "vary", effects: bool = True) -> Frames:
    """Render the clip of (scene, seed, split, index): the scene depends on those, not on the
    condition. ``effects=False`` renders an open scene through an ideal camera (no motion blur,
    lens drops, vignetting or auto-exposure; its focal length and height are kept)."""
    cond = get_condition(condition)
    code = _split_code(split)
    if _scene_name(scene) == "canyon":
        street, poses, dist = scene_for((seed, code, index), n_frames)
        fr = render_frames(street, poses, height, width, cond, (seed, code, index, _cond_code(cond.name)),
                           dist, noise)
        fr.moving = np.zeros(fr.depth.shape, bool)
        fr.exposure = np.full(n_frames, cond.exposure)
        return fr
    sc = open_scene(scene, (seed, code, index), n_frames, camera)
    return _open_frames(sc, list(range(n_frames)), height, width, cond,
                        (seed, code, index, _cond_code(cond.name)), noise, True, effects)


def _scene_name(scene: str) -> str:
    names = parse_scenes(scene)
    if len(names) != 1:
        raise UserError(f"one scene type expected here, got scenes={scene!r}")
    return names[0]


def _open_frames(sc: OpenScene, frames: list[int], height: int, width: int, cond: Condition,
                 noise_seed: tuple, noise: bool = True, clean: bool = True, effects: bool = True,
                 exposure_before: float | None = None) -> Frames:
    """Frames ``frames`` of an open scene, as Frames (poses and distances of those frames)."""
    _check_size(height, width)
    r = render_open(sc, frames, height, width, cond, noise_seed, noise, clean, effects, exposure_before)
    K = sc.camera.K(height, width).astype(np.float32)
    return Frames(r.rgb, r.rgb_clean, r.radiance, r.depth, sc.poses[frames], K, sc.distances[frames],
                  r.moving, r.exposure)


def scene_metadata(sc: OpenScene | None, exposure: np.ndarray | None = None,
                   scene: str = "canyon") -> dict:
    """What a sequence's camera and world were (for analysis): the scene type, the camera
    (focal length / width, mounting height, auto-exposure, vignetting, motion blur, lens drops),
    the exposure of every frame and the traffic."""
    if sc is None:
        meta = {"scene": scene, "camera": FIXED.as_dict(), "vehicles": 0, "moving_vehicles": 0}
    else:
        meta = {"scene": sc.world.kind, "camera": sc.camera.as_dict(), "vehicles": len(sc.world.traffic),
                "moving_vehicles": int(sum(bool(v.speed != 0) for v in sc.world.traffic))}
    if exposure is not None:
        meta["exposure"] = [float(e) for e in exposure]
    return meta


def _split_code(split: str) -> int:
    if split not in SPLITS:
        raise UserError(f"unknown synthetic split {split!r}; known: {', '.join(SPLITS)}")
    return SPLITS[split]


def _cond_code(name: str) -> int:
    return CONDITION_NAMES.index(name) if name in CONDITION_NAMES else 99


class SyntheticDataset(torch.utils.data.Dataset):
    """Samples of the synthetic world rendered on the fly (docs/interfaces.md sample dict).

    Sample i is a fresh street: target frame t and sources [t−1, t+1] (with_sources), K at
    (height, width), distance = [metres t−1→t, metres t→t+1], depth = z-depth GT (0 = sky).
    Holds only plain values, so it pickles into DataLoader workers; every item is built lazily.

    ``cache_dir``: keep rendered samples on disk there and read them back instead of rendering
    again (physdepth/data/synth/cache.py: bit-identical, atomic, bounded by ``cache_max_gb``);
    None (the default): render every time.

    ``scenes``: the scene types, ``"canyon"`` (the default), ``"rural+canyon"``, ``"mix"`` (all)
    or a list; sample i is of type ``scenes[i % len(scenes)]`` and the canyon's samples are the
    same whatever else is mixed in. ``camera``: ``"vary"`` (a camera drawn per sequence of the
    open scene types) or ``"fixed"`` (the canyon's camera for every type). Every sample carries
    a ``moving`` mask (1, H, W) bool; ``metadata(i)`` tells its scene and camera.
    """

    def __init__(self, condition: str = "night", split: str = "train", num_samples: int = 1000,
                 height: int = 96, width: int = 320, seed: int = 0, with_sources: bool = True,
                 cache_dir: str | os.PathLike | None = None, cache_max_gb: float = DEFAULT_MAX_GB,
                 scenes: str | list[str] | tuple[str, ...] = "canyon", camera: str = "vary"):
        get_condition(condition)
        _split_code(split)
        _check_size(height, width)
        if not isinstance(num_samples, (int, np.integer)) or num_samples < 1:
            raise UserError(f"synthetic num_samples must be a positive integer, got {num_samples!r}")
        self.condition, self.split, self.num_samples = condition, split, int(num_samples)
        self.height, self.width, self.seed, self.with_sources = height, width, int(seed), with_sources
        self.scenes = parse_scenes(scenes)
        self.camera = check_camera(camera)
        self.cache = RenderCache(cache_dir, cache_max_gb) if cache_dir is not None else None

    def scene_of(self, index: int) -> str:
        """The scene type of sample ``index``."""
        return self.scenes[int(index) % len(self.scenes)]

    def metadata(self, index: int) -> dict:
        """Scene type, camera and traffic of sample ``index`` (scene_metadata) and the exposures
        of its frames (t−1, t, t+1 with sources, else t)."""
        scene = self.scene_of(index)
        if scene == "canyon":
            return scene_metadata(None, None, scene)
        sc = self._open(index)
        frames = [0, 1, 2] if self.with_sources else [1]
        fr = _open_frames(sc, frames, self.height, self.width, get_condition(self.condition),
                          self._noise_seed(index), clean=False)
        return scene_metadata(sc, fr.exposure)

    def _open(self, index: int) -> OpenScene:
        return open_scene(self.scene_of(index), (self.seed, _split_code(self.split), int(index)), 3, self.camera)

    def _noise_seed(self, index: int) -> tuple:
        return (self.seed, _split_code(self.split), int(index), _cond_code(self.condition))

    def __len__(self) -> int:
        return self.num_samples

    def __getitem__(self, index: int) -> dict:
        if not 0 <= index < self.num_samples:
            raise IndexError(f"synthetic sample {index} out of range (0 … {self.num_samples - 1})")
        if self.cache is None:
            return self._sample(self._render(index), index)
        # Everything the pixels depend on besides the world's version (a new render parameter
        # must join this key).
        key = dict(condition=self.condition, split=self.split, seed=self.seed, height=self.height,
                   width=self.width, frames=3 if self.with_sources else 1, scenes="+".join(self.scenes),
                   camera=self.camera)
        path = self.cache.path(key, index)
        rendered = self.cache.load(path, self.height, self.width, 2 if self.with_sources else 0)
        if rendered is None:
            rendered = self._render(index)
            self.cache.store(path, rendered)
        return self._sample(rendered, index)

    def _render(self, index: int) -> RenderedSample:
        """Render sample ``index``: target, sources t−1 / t+1 (with_sources), GT, K, distances."""
        if self.scene_of(index) != "canyon":
            return self._render_open(index)
        code = _split_code(self.split)
        street, poses, dist = scene_for((self.seed, code, int(index)), 3)
        if not self.with_sources:
            poses, dist = poses[1:2], dist[1:2]
        fr = render_frames(street, poses, self.height, self.width, self.condition,
                           (self.seed, code, int(index), _cond_code(self.condition)), dist, clean=False)
        still = np.zeros((self.height, self.width), bool)      # the canyon's world is static
        if self.with_sources:
            return RenderedSample(fr.rgb[1], np.stack([fr.rgb[0], fr.rgb[2]]), fr.depth[1], fr.K,
                                  np.array([dist[1], dist[2]], dtype=np.float64), still)
        return RenderedSample(fr.rgb[0], np.zeros((0, self.height, self.width, 3), np.float32),
                              fr.depth[0], fr.K, np.zeros(0, np.float64), still)

    def _render_open(self, index: int) -> RenderedSample:
        sc = self._open(index)
        cond = get_condition(self.condition)
        if self.with_sources:
            fr = _open_frames(sc, [0, 1, 2], self.height, self.width, cond, self._noise_seed(index), clean=False)
            return RenderedSample(fr.rgb[1], np.stack([fr.rgb[0], fr.rgb[2]]), fr.depth[1], fr.K,
                                  np.array([sc.distances[1], sc.distances[2]], dtype=np.float64), fr.moving[1])
        fr = _open_frames(sc, [1], self.height, self.width, cond, self._noise_seed(index), clean=False)
        return RenderedSample(fr.rgb[0], np.zeros((0, self.height, self.width, 3), np.float32),
                              fr.depth[0], fr.K, np.zeros(0, np.float64), fr.moving[0])

    def _sample(self, r: RenderedSample, index: int) -> dict:
        scene = self.scene_of(index)
        name = f"synth-{self.split}/{index:06d}" if scene == "canyon" else f"synth-{self.split}/{scene}-{index:06d}"
        return make_sample(r.image, list(r.sources), r.K, [float(d) for d in r.distance], r.depth,
                           self.condition, name, moving=r.moving)


def assign_splits(n_sequences: int, splits: tuple[str, ...]) -> dict[str, list[int]]:
    """Whole sequences per split (~70/10/20 train/val/test, other names equal shares)."""
    weight = {"train": 0.7, "val": 0.1, "test": 0.2}
    if n_sequences < len(splits):
        log.warning("synthetic: %d sequences for %d splits; splits share sequences", n_sequences, len(splits))
        return {s: list(range(n_sequences)) for s in splits}
    w = np.array([weight.get(s, 1.0) for s in splits], dtype=float)
    counts = np.maximum(1, np.floor(w / w.sum() * n_sequences)).astype(int)
    while counts.sum() > n_sequences:
        counts[np.argmax(counts)] -= 1
    counts[int(np.argmax(w))] += n_sequences - counts.sum()   # remainder to the largest share
    out, start = {}, 0
    for s, c in zip(splits, counts):
        out[s] = list(range(start, start + c))
        start += c
    return out


def _write_sequence(root: Path, s: int, frames: int, height: int, width: int, condition: str,
                    seed: int, scene: str = "canyon", camera: str = "vary") -> int:
    """Render and write clip ``s`` (its own random streams: any order, any process)."""
    cond = get_condition(condition)
    if scene != "canyon":
        return _write_open_sequence(root, s, frames, height, width, cond, seed, scene, camera)
    street, poses, dist = scene_for((seed, _WRITER_STREAM, s), frames)
    seq = f"seq{s:03d}"
    for f in range(frames):        # one frame at a time keeps memory flat for long clips
        fr = render_frames(street, poses[f:f + 1], height, width, cond,
                           (seed, _WRITER_STREAM, s, _cond_code(cond.name), f), clean=False)
        write_frame(root, seq, f, fr.rgb[0], fr.depth[0])
    write_sequence_meta(root, seq, [float(d) for d in dist], cond.name)
    return frames


def _write_open_sequence(root: Path, s: int, frames: int, height: int, width: int, cond: Condition,
                         seed: int, scene: str, camera: str) -> int:
    """An open scene's clip: frames, moving masks, its own calib.json (K per sequence) and
    meta.json (scene_metadata); auto-exposure carries from frame to frame."""
    sc = open_scene(scene, (seed, _WRITER_STREAM, s), frames, camera)
    seq = f"seq{s:03d}"
    state, exposures = None, []
    for f in range(frames):        # one frame at a time keeps memory flat for long clips
        fr = _open_frames(sc, [f], height, width, cond, (seed, _WRITER_STREAM, s, _cond_code(cond.name)),
                          clean=False, exposure_before=state)
        state = float(fr.exposure[0]) if sc.camera.auto_exposure else None
        exposures.append(float(fr.exposure[0]))
        write_frame(root, seq, f, fr.rgb[0], fr.depth[0])
        write_moving(root, seq, f, fr.moving[0])
    write_sequence_meta(root, seq, [float(d) for d in sc.distances], cond.name)
    write_calib(root / seq / "calib.json", sc.camera.K(height, width))
    meta = json.dumps(scene_metadata(sc, np.array(exposures)), indent=1)
    write_atomic(root / seq / "meta.json", lambda p: p.write_text(meta))
    return frames


def write_synthetic(out: str | Path, condition: str = "night", sequences: int = 4, frames: int = 10,
                    width: int = 320, height: int = 96, seed: int = 0,
                    splits: tuple[str, ...] = ("train", "val", "test"), progress: bool = True,
                    workers: int = 1, scenes: str | list[str] | tuple[str, ...] = "canyon",
                    camera: str = "vary") -> Path:
    """Render `sequences` clips of `frames` frames and write them in the generic folder format
    (calib.json, <split>.txt, seqNNN/rgb, seqNNN/depth, seqNNN/speed.txt, seqNNN/condition.txt).
    ``workers`` > 1 renders clips in that many processes; the files are the same either way.
    Clip s is of scene type ``scenes[s % len(scenes)]``; the open types add seqNNN/calib.json
    (their own K), seqNNN/moving/ (1-bit PNG masks of the moving vehicles) and seqNNN/meta.json
    (scene_metadata)."""
    from tqdm import tqdm

    names = parse_scenes(scenes)
    check_camera(camera)
    cond = get_condition(condition)
    _check_size(height, width)
    for name, v, low in (("sequences", sequences, 1), ("frames", frames, 3), ("workers", workers, 1)):
        if not isinstance(v, (int, np.integer)) or v < low:
            raise UserError(f"synthetic {name} must be an integer of at least {low}, got {v!r}")
    if not splits or len(set(splits)) != len(splits) or not all(isinstance(s, str) and s.strip() and s.isidentifier() for s in splits):
        raise UserError(f"synthetic splits must be distinct simple names, got {splits!r}")
    root = Path(out)
    if root.exists() and not root.is_dir():
        raise UserError(f"{root}: exists and is not a directory")
    root.mkdir(parents=True, exist_ok=True)
    write_calib(root / "calib.json", intrinsics(height, width))
    bar = tqdm(total=sequences * frames, desc=f"synth {cond.name}", unit="frame", disable=not progress)
    args = [(root, s, frames, height, width, cond.name, seed, names[s % len(names)], camera)
            for s in range(sequences)]
    if workers == 1:
        for a in args:
            bar.update(_write_sequence(*a))
    else:
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor
        # spawn: a fresh interpreter per worker, safe beside torch's threads in this process
        with ProcessPoolExecutor(max_workers=min(workers, sequences),
                                 mp_context=multiprocessing.get_context("spawn")) as pool:
            for done in pool.map(_write_sequence, *zip(*args)):
                bar.update(done)
    bar.close()
    for split, seqs in assign_splits(sequences, tuple(splits)).items():
        write_split(root, split, [(f"seq{s:03d}", f) for s in seqs for f in range(1, frames - 1)])
    return root
