"""The scene types beyond the canyon (physdepth/data/synth/scenes/): exact z-depth, warp
consistency with the true depth and pose on static pixels, Beer–Lambert slopes on their real
geometry, the moving mask, the camera per sequence, determinism, the spec parser and the folder
writer. Small images and few frames: the whole module is a few seconds of CPU."""
from __future__ import annotations

import json
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from physdepth.data.readers.folder import FolderDataset, read_calib
from physdepth.data.readers.triplets import collate_samples
from physdepth.data.registry import build_dataset
from physdepth.data.synth.camera import AE_RANGE, Camera, auto_exposure, lens_drops, vignette
from physdepth.data.synth.dataset import SyntheticDataset, render_sequence, write_synthetic
from physdepth.data.synth.render import CONDITIONS, Condition
from physdepth.data.synth.scene import intrinsics
from physdepth.data.synth.scenes import SCENE_TYPES, open_scene, parse_scenes
from physdepth.data.synth.scenes.shading import shade
from physdepth.data.synth.scenes.world import GROUND, SIGNAL, cast_world, classify_ground, moving_mask
from physdepth.errors import UserError

sys.path.insert(0, str(Path(__file__).parent))
from test_synthetic import _warp  # noqa: E402

OPEN = ("rural", "curve", "intersection", "tunnel")
H, W = 32, 96


def test_the_scene_types_and_the_default():
    assert SCENE_TYPES == ("canyon",) + OPEN
    assert SyntheticDataset("night", num_samples=1, height=H, width=W).scenes == ("canyon",)
    assert parse_scenes("rural+canyon") == ("rural", "canyon") and parse_scenes("mix") == SCENE_TYPES


@pytest.mark.parametrize("bad", ["desert", "rural+desert", " ", "mix+snow"])
def test_an_unknown_scene_type_is_one_line_naming_it(bad):
    with pytest.raises(UserError) as err:
        build_dataset(f"synth:night,scenes={bad}", "train", H, W)
    msg = str(err.value)
    assert "\n" not in msg and "--data" in msg and "known: canyon, rural, curve, intersection, tunnel" in msg
    name = bad.split("+")[-1].strip()
    assert (f"{name!r}" in msg) if name else ("at least one" in msg)


def test_the_spec_takes_scenes_and_camera_and_refuses_other_options():
    ds = build_dataset("synth:night,scenes=rural+canyon,camera=fixed", "train", H, W, num_samples=4)
    assert ds.scenes == ("rural", "canyon") and ds.camera == "fixed"
    assert build_dataset("synth:fog,scenes=mix", "val", H, W).scenes == SCENE_TYPES
    with pytest.raises(UserError, match=r"unknown synthetic option 'lens'.*scenes, camera"):
        build_dataset("synth:night,lens=1", "train", H, W)
    with pytest.raises(UserError, match=r"unknown synthetic camera 'wide'"):
        build_dataset("synth:night,camera=wide", "train", H, W)


def _same(a: dict, b: dict) -> bool:
    return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) if isinstance(a[k], torch.Tensor) else a[k] == b[k]
                                        for k in a)


def test_every_type_is_a_pure_function_of_its_key_and_the_mix_keeps_the_canyon():
    mix = SyntheticDataset("night", num_samples=5, height=H, width=W, scenes="mix")
    again = SyntheticDataset("night", num_samples=5, height=H, width=W, scenes="mix")
    samples = [mix[i] for i in range(5)]
    assert [mix.scene_of(i) for i in range(5)] == list(SCENE_TYPES)
    assert _same(samples[3], again[3])                                  # bit-identical, every key
    assert samples[0]["name"] == "synth-train/000000" and samples[3]["name"] == "synth-train/intersection-000003"
    assert _same(samples[0], SyntheticDataset("night", num_samples=5, height=H, width=W)[0])
    # the same key of one type, whatever the mix around it
    assert _same(samples[1], SyntheticDataset("night", num_samples=5, height=H, width=W, scenes="rural")[1])
    depths = [s["depth"] for s in samples]
    assert all(not torch.equal(depths[i], depths[j]) for i in range(5) for j in range(i))
    # the scene does not depend on the condition, only its light does
    fog = SyntheticDataset("fog", num_samples=5, height=H, width=W, scenes="mix")[2]
    assert torch.equal(fog["depth"], samples[2]["depth"]) and not torch.equal(fog["image"], samples[2]["image"])
    assert all(s["moving"].shape == (1, H, W) and s["moving"].dtype == torch.bool for s in samples)
    assert not samples[0]["moving"].any()                               # the canyon is static
    batch = collate_samples(samples)
    assert batch["moving"].shape == (5, 1, H, W)


DAY_NO_GLARE = replace(CONDITIONS["day"], glare=())     # lens glare is no part of the scene
WARP_INDEX = {"rural": 2, "curve": 2, "intersection": 1, "tunnel": 2}


@pytest.mark.parametrize("scene", OPEN)
def test_warp_with_true_depth_and_pose_reproduces_static_pixels(scene):
    h, w = 48, 144
    fr = render_sequence(DAY_NO_GLARE, n_frames=3, height=h, width=w, split="val", index=WARP_INDEX[scene],
                         noise=False, scene=scene, effects=False)
    K = fr.K.astype(np.float64)
    T = np.linalg.inv(fr.poses[2]) @ fr.poses[0]            # target (frame 0) → source (frame 2)
    assert np.linalg.norm(T[:3, 3]) > 0.8

    def error(depth, **kw):
        warped, valid = _warp(fr.rgb[2], depth, K, T, **kw)
        moved, _ = _warp(fr.moving[2][..., None].repeat(3, -1).astype(np.float32), depth, K, T, **kw)
        static = valid & ~fr.moving[0] & (moved[..., 0] == 0)     # neither end on a moving vehicle
        assert static.mean() > 0.3
        return np.abs(warped - fr.rgb[0]).mean(-1)[static].mean()

    true = error(fr.depth[0])
    assert true < 0.03
    assert np.abs(fr.rgb[2] - fr.rgb[0]).mean() > 1.5 * true      # the frames really differ
    for wrong in (fr.depth[0] * 2.0, fr.depth[0] * 0.6, np.where(fr.depth[0] > 0, 20.0, 0.0)):
        assert error(wrong) > 1.2 * true
    # geometry alone: the points of frame 0 land where frame 2 sees them, at the depth it sees
    jj, ii = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    cam = (np.stack([jj, ii, np.ones_like(jj)], -1) @ np.linalg.inv(K).T) * fr.depth[0][..., None]
    cam = cam @ T[:3, :3].T + T[:3, 3]
    u, v = K[0, 0] * cam[..., 0] / cam[..., 2] + K[0, 2], K[1, 1] * cam[..., 1] / cam[..., 2] + K[1, 2]
    ok = (fr.depth[0] > 0) & ~fr.moving[0] & (u > 0) & (u < w) & (v > 0) & (v < h)
    seen = fr.depth[2][v[ok].astype(int), u[ok].astype(int)]
    assert np.median(np.abs(seen - cam[..., 2][ok]) / cam[..., 2][ok]) < 0.02


@pytest.mark.parametrize("scene", OPEN)
def test_depth_is_exact_z_on_the_ground_and_the_roadside(scene):
    sc = open_scene(scene, (0, 3, 1), 3)
    K = sc.camera.K(24, 72)
    boxes = sc.world.boxes_at(0.0)
    hits = cast_world(sc.world, boxes, sc.poses[0], K, 24, 72)
    p = hits.points
    ground = np.isin(hits.mat, np.unique(classify_ground(sc.world, p[:, 0], p[:, 2])))
    ground &= np.isfinite(hits.t) & (np.abs(hits.normal[:, 1]) > 0.9)
    assert ground.mean() > 0.1
    assert np.allclose(p[ground, 1], sc.world.ground_y(p[ground, 2]), atol=1e-6)
    # t is the z-depth in the camera frame (rays with unit camera z)
    cam = (p[np.isfinite(hits.t)] - sc.poses[0][:3, 3]) @ sc.poses[0][:3, :3]
    assert np.allclose(cam[:, 2], hits.t[np.isfinite(hits.t)], rtol=1e-9)
    ell = sc.world.offset(p[:, 0], p[:, 2])
    for mat in {s.mat for s in sc.world.laterals}:      # a road-side surface's hits lie on it
        on = np.isfinite(hits.t) & (hits.mat == mat) & (hits.idx < 0)
        gap = np.min([np.abs(ell[on] - s.offset) for s in sc.world.laterals if s.mat == mat], axis=0)
        assert np.all(gap < 1e-6)
    assert GROUND not in hits.mat


def _no_lights(scene: str):
    sc = open_scene(scene, (0, 3, 2), 3)
    sc.world.own_lamps, sc.world.lamps, sc.world.traffic = [], np.zeros((0, 3)), []
    return sc


@pytest.mark.parametrize("scene", OPEN)
def test_ln_intensity_falls_at_minus_beta_on_the_real_geometry(scene):
    sc = _no_lights(scene)
    w, K = sc.world, sc.camera.K(16, 48)
    boxes = w.boxes_at(0.0)
    hits = cast_world(w, boxes, sc.poses[0], K, 16, 48)
    dist = hits.t * np.linalg.norm(hits.dirs, axis=1)
    ok = np.isfinite(hits.t) & (hits.mat != SIGNAL)
    clear = Condition("clear", ambient=(1.0, 1.0, 1.0))
    hazy = replace(clear, beta_rayleigh=0.01, beta_fog=0.02)
    ratio = np.log(shade(w, boxes, hits, sc.poses[0], K, hazy).reshape(-1, 3)[ok]
                   / shade(w, boxes, hits, sc.poses[0], K, clear).reshape(-1, 3)[ok])
    for c in range(3):      # uniform light: only the viewing path attenuates, slope −β_c
        assert np.polyfit(dist[ok], ratio[:, c], 1)[0] == pytest.approx(-hazy.beta[c], rel=1e-3)
    flash = replace(clear, ambient=(0.0, 0.0, 0.0), headlight_intensity=100.0, headlight_offsets=((0.0, 0.0, 0.0),),
                    headlight_spread=(1e3, 1e3), headlight_tilt=0.0)
    lit = ok & (shade(w, boxes, hits, sc.poses[0], K, flash).reshape(-1, 3)[:, 1] > 1e-6)
    ratio = np.log(shade(w, boxes, hits, sc.poses[0], K, replace(flash, beta_fog=0.02)).reshape(-1, 3)[lit]
                   / shade(w, boxes, hits, sc.poses[0], K, flash).reshape(-1, 3)[lit])
    assert np.polyfit(dist[lit], ratio[:, 1], 1)[0] == pytest.approx(-2 * 0.02, rel=1e-3)   # out and back


def _with_traffic(scene: str):
    """The first clip of this type whose middle frame shows moving vehicles."""
    for index in range(30):
        sc = open_scene(scene, (0, 3, index), 3, "fixed")
        boxes = sc.world.boxes_at(0.1)
        hits = cast_world(sc.world, boxes, sc.poses[1], intrinsics(24, 72), 24, 72)
        if moving_mask(hits, boxes).sum() >= 6:
            return sc, boxes, hits
    raise AssertionError(f"no {scene} clip with visible traffic")


@pytest.mark.parametrize("scene", OPEN)
def test_the_moving_mask_is_exactly_where_the_traffic_is(scene):
    sc, boxes, hits = _with_traffic(scene)
    mask = moving_mask(hits, boxes)
    still = replace(sc.world, traffic=[v for v in sc.world.traffic if v.speed == 0])
    empty = cast_world(still, still.boxes_at(0.1), sc.poses[1], intrinsics(24, 72), 24, 72)
    nearer = (hits.t < empty.t).reshape(mask.shape)        # where removing the traffic changes the depth
    assert np.array_equal(mask, nearer)
    assert not moving_mask(empty, still.boxes_at(0.1)).any()
    moving = [v for v in sc.world.traffic if v.speed != 0]
    a, b = sc.world.boxes_at(0.0), sc.world.boxes_at(0.1)   # each vehicle moved its speed × 0.1 s
    step = np.linalg.norm(b.centre[b.moving] - a.centre[a.moving], axis=1)
    assert np.allclose(step, [abs(v.speed) * 0.1 for v in moving], rtol=0.05)


def test_the_sample_carries_the_target_frames_moving_mask():
    scene = "intersection"
    for index in range(30):
        fr = render_sequence("night", n_frames=3, height=24, width=72, split="test", index=index, scene=scene,
                             camera="fixed")
        if fr.moving[1].sum() >= 6:
            break
    ds = SyntheticDataset("night", split="test", num_samples=index + 1, height=24, width=72, scenes=scene,
                          camera="fixed")
    assert torch.equal(ds[index]["moving"][0], torch.from_numpy(fr.moving[1])) and fr.moving[1].sum() >= 6
    assert torch.equal(ds[index]["image"], torch.from_numpy(fr.rgb[1].transpose(2, 0, 1).copy()))


def test_a_camera_per_sequence_recorded_and_the_fixed_one():
    cams = [open_scene("rural", (0, 1, i), 3).camera for i in range(8)]
    assert len({c.focal for c in cams}) == 8 and all(0.45 <= c.focal <= 0.75 and 1.25 <= c.height <= 1.95 for c in cams)
    ds = SyntheticDataset("night", num_samples=3, height=H, width=W, scenes="curve")
    assert torch.allclose(ds[2]["K"], torch.tensor(Camera(ds.metadata(2)["camera"]["focal"]).K(H, W), dtype=torch.float32))
    fixed = SyntheticDataset("night", num_samples=3, height=H, width=W, scenes="curve", camera="fixed")
    assert torch.allclose(fixed[2]["K"], torch.tensor(intrinsics(H, W), dtype=torch.float32))
    meta = ds.metadata(2)
    assert meta["scene"] == "curve" and len(meta["exposure"]) == 3 and set(meta["camera"]) == {
        "focal", "height", "auto_exposure", "vignetting", "blur", "drops"}
    # the camera rides at its mounting height above the road (axle average of the ground)
    sc = open_scene("curve", (0, 1, 2), 3)
    z = sc.poses[:, 2, 3]
    above = 0.5 * (sc.world.ground_y(z - 1.4) + sc.world.ground_y(z + 1.4)) - sc.poses[:, 1, 3]
    assert np.allclose(above, sc.camera.height, atol=0.05)


def test_auto_exposure_adapts_over_a_clip_within_its_range():
    cond = CONDITIONS["night"]
    dark, bright = np.full((8, 8, 3), 1e-4, np.float32), np.full((8, 8, 3), 0.01, np.float32)
    first = auto_exposure(bright, cond, None)
    steps = [first]
    for _ in range(6):
        steps.append(auto_exposure(dark, cond, steps[-1]))
    assert all(b < a for a, b in zip(steps, steps[1:]))                  # adapting, frame by frame
    assert steps[1] > auto_exposure(dark, cond, None) and steps[-1] >= cond.exposure / AE_RANGE
    assert auto_exposure(np.full((8, 8, 3), 1e3, np.float32), cond, None) == pytest.approx(cond.exposure * AE_RANGE)
    # a tunnel clip with auto-exposure records an exposure per frame
    index = next(i for i in range(20) if open_scene("tunnel", (0, 1, i), 3).camera.auto_exposure)
    meta = SyntheticDataset("day", num_samples=index + 1, height=16, width=48, scenes="tunnel").metadata(index)
    base = CONDITIONS["day"].exposure
    assert len(meta["exposure"]) == 3 and meta["camera"]["auto_exposure"]
    assert all(base / AE_RANGE <= e <= base * AE_RANGE for e in meta["exposure"])


def test_lens_effects_do_what_their_parameters_say():
    flat = np.ones((20, 40, 3), np.float32)
    v = vignette(flat, 0.3)
    assert v[10, 20, 0] == pytest.approx(1.0, abs=0.01) and v[0, 0, 0] == pytest.approx(0.7, abs=0.03)
    assert np.array_equal(vignette(flat, 0.0), flat)
    edge = np.zeros((20, 40, 3), np.float32)
    edge[:, 20:] = 1.0
    wet = lens_drops(edge, ((0.5, 0.25, 0.1),))                          # a drop on the edge blurs it
    assert 0.1 < wet[10, 19, 0] < 0.9 and np.array_equal(wet[:, :5], edge[:, :5])


def test_the_writer_stores_k_masks_and_metadata_per_sequence(tmp_path):
    root = write_synthetic(tmp_path / "w", condition="night", sequences=2, frames=3, width=48, height=16,
                           seed=1, progress=False, scenes="rural+tunnel", splits=("train",))
    for s, scene in ((0, "rural"), (1, "tunnel")):
        seq = root / f"seq{s:03d}"
        meta = json.loads((seq / "meta.json").read_text())
        assert meta["scene"] == scene and len(meta["exposure"]) == 3
        assert np.allclose(read_calib(seq / "calib.json")[0, 0], meta["camera"]["focal"] * 48, rtol=1e-5)
        assert sorted(p.name for p in (seq / "moving").iterdir()) == ["000000.png", "000001.png", "000002.png"]
    ds = FolderDataset(root, "train", height=16, width=48)
    sample = ds[0]
    assert sample["moving"].shape == (1, 16, 48) and sample["moving"].dtype == torch.bool
    assert not np.allclose(ds[0]["K"].numpy(), ds[1]["K"].numpy())     # K per sequence


def test_metadata_is_plain_json_when_the_traffic_speeds_are_numpy_values():
    # Intersection (seed 2) draws some speeds as numpy floats: the count of moving vehicles was
    # a numpy int then, and json.dumps of the metadata failed inside write_synthetic.
    from physdepth.data.synth.dataset import scene_metadata
    sc = open_scene("intersection", (2, 0, 0), 3, "vary")
    assert any(isinstance(v.speed, np.floating) for v in sc.world.traffic)
    meta = json.loads(json.dumps(scene_metadata(sc)))
    assert meta["moving_vehicles"] == sum(v.speed != 0 for v in sc.world.traffic) > 0
    assert type(scene_metadata(sc)["moving_vehicles"]) is int
