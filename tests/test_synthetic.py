"""The synthetic world: sample contract, determinism, physics of image formation, geometry of
the ground truth, and the folder writer round trip."""
from __future__ import annotations

import argparse
import pickle
from dataclasses import replace

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from physdepth.cli.commands import synth as synth_cmd
from physdepth.data.readers.folder import FolderDataset, read_split
from physdepth.data.synth.render import CONDITIONS, Condition, RAYLEIGH_RATIO, shade
from physdepth.data.synth.scene import POLE, Boxes, cast_rays, intrinsics, make_street
from physdepth.data.synth.dataset import (SyntheticDataset, render_frames, render_sequence, scene_for,
                                      write_synthetic)
from physdepth.errors import UserError

H, W = 32, 96


def test_unknown_condition_is_refused_with_the_known_ones():
    with pytest.raises(UserError, match=r"'snow'.*day.*night.*fog.*rain"):
        SyntheticDataset("snow")
    with pytest.raises(UserError, match="split"):
        SyntheticDataset("night", split="dev")
    with pytest.raises(UserError, match="width"):
        SyntheticDataset("night", width=0)


def test_sample_follows_the_contract_and_survives_a_worker_process():
    ds = SyntheticDataset("night", num_samples=2, height=H, width=W)
    s = ds[0]
    assert s["image"].shape == (3, H, W) and s["sources"].shape == (2, 3, H, W)
    assert s["image"].dtype == torch.float32 and 0 <= s["image"].min() and s["image"].max() <= 1
    assert torch.allclose(s["K"], torch.tensor(intrinsics(H, W), dtype=torch.float32))
    assert s["depth"].shape == (1, H, W) and bool(s["has_depth"])
    assert (s["depth"][0, 0] == 0).any(), "sky at the top of the image has no ground truth"
    assert torch.all((s["distance"] > 0.35) & (s["distance"] < 1.7)), s["distance"]   # 4–16 m/s at 10 Hz
    assert s["condition"] == "night" and s["name"] == "synth-train/000000"
    pickle.loads(pickle.dumps(ds))
    batch = next(iter(torch.utils.data.DataLoader(ds, batch_size=2, num_workers=1)))
    assert torch.equal(batch["image"][0], s["image"])
    eval_set = SyntheticDataset("fog", num_samples=1, height=H, width=W, with_sources=False)
    assert eval_set[0]["sources"].shape == (0, 3, H, W) and eval_set[0]["distance"].numel() == 0


def test_deterministic_per_condition_split_index():
    a = SyntheticDataset("rain", split="val", num_samples=3, height=H, width=W)
    b = SyntheticDataset("rain", split="val", num_samples=3, height=H, width=W)
    assert torch.equal(a[1]["image"], b[1]["image"]) and torch.equal(a[1]["depth"], b[1]["depth"])
    test = SyntheticDataset("rain", split="test", num_samples=3, height=H, width=W)
    assert not torch.equal(a[1]["depth"], test[1]["depth"]), "splits must use different scenes"
    assert not torch.equal(a[1]["depth"], a[2]["depth"])
    # the street depends on (split, index) only; lighting changes with the condition
    day = SyntheticDataset("day", split="val", num_samples=3, height=H, width=W)
    assert torch.equal(a[1]["depth"], day[1]["depth"]) and not torch.equal(a[1]["image"], day[1]["image"])


def _linear(img: np.ndarray, gamma: float) -> np.ndarray:
    return img.astype(np.float64) ** gamma


def test_night_red_channel_has_higher_snr_than_blue():
    cond = CONDITIONS["night"]
    fr = render_sequence("night", n_frames=1, height=64, width=192, split="test", index=1)
    noisy, clean = _linear(fr.rgb[0], cond.gamma), _linear(fr.rgb_clean[0], cond.gamma)
    snr = []
    for c in range(3):
        ok = (clean[..., c] > 0) & (clean[..., c] < 0.95) & (fr.depth[0] > 0)
        snr.append(clean[..., c][ok].mean() / (noisy[..., c][ok] - clean[..., c][ok]).std())
    assert snr[0] > 1.5 * snr[2], snr
    # the noise is real: the noisy and clean renders differ, the clean one is reproducible
    assert np.abs(fr.rgb[0] - fr.rgb_clean[0]).mean() > 1 / 255
    again = render_sequence("night", n_frames=1, height=64, width=192, split="test", index=1)
    assert np.array_equal(again.rgb_clean, fr.rgb_clean)


def test_rayleigh_channel_ratios_plus_neutral_fog():
    for cond in CONDITIONS.values():
        rayleigh = cond.beta - cond.beta_fog
        assert np.allclose(rayleigh, cond.beta_rayleigh * (550.0 / np.array([650.0, 550.0, 450.0])) ** 4)
    assert RAYLEIGH_RATIO[2] / RAYLEIGH_RATIO[0] == pytest.approx((650 / 450) ** 4)
    assert CONDITIONS["fog"].beta_fog > 10 * CONDITIONS["day"].beta_fog


def _wall_scene(distance: float):
    """A uniform grey wall facing the camera, `distance` metres ahead of it."""
    street = make_street(np.random.default_rng(0), 0.0, 10.0)
    wall = Boxes(np.array([[-30.0, -30.0, distance]]), np.array([[30.0, 1.4, distance + 1.0]]),
                 np.array([POLE]), np.array([[0.4, 0.4, 0.4]], np.float32), np.array([False]))
    return replace(street, boxes=wall, lamps=np.zeros((0, 3)), z_end=1e4)


def _wall_radiance(cond: Condition, distances, size=(16, 16)):
    K = intrinsics(*size)
    out, depths = [], []
    for d in distances:
        st = _wall_scene(d)
        hits = cast_rays(st, np.eye(4), K, *size)
        rad = shade(st, hits, np.eye(4), K, cond)
        out.append(rad[size[0] // 2 - 1, size[1] // 2 - 1])    # a near-axial pixel
        depths.append(np.where(hits.mat == POLE, hits.t, np.nan).reshape(size))
    return np.array(out), depths


def test_ln_intensity_falls_linearly_with_distance_at_minus_beta():
    base = Condition("test", ambient=(1.0, 1.0, 1.0), beta_rayleigh=0.01, beta_fog=0.02)
    d = np.array([5.0, 10.0, 20.0, 40.0, 60.0])
    rad, depths = _wall_radiance(base, d)
    # uniform (distance-free) illumination: only the camera path attenuates, slope −β_c
    ray = np.linalg.norm(np.linalg.inv(intrinsics(16, 16)) @ [7.5, 7.5, 1.0])
    for c in range(3):
        slope = np.polyfit(d * ray, np.log(rad[:, c]), 1)[0]
        assert slope == pytest.approx(-base.beta[c], rel=1e-3)
    assert -np.polyfit(d, np.log(rad[:, 2]), 1)[0] > -np.polyfit(d, np.log(rad[:, 0]), 1)[0]
    # ground truth is z-depth: the whole fronto-parallel wall has depth d, corners included
    for dist, depth in zip(d, depths):
        wall = np.isfinite(depth)
        assert wall[7, 7] and (dist > 5 or (wall.mean() > 0.5 and wall[0, 0] and wall[0, -1]))
        assert np.allclose(depth[wall], dist, atol=1e-6)
    # a light riding with the camera: extinction on the way out and back, ln(I·r²) slope −2β_c
    flash = replace(base, ambient=(0.0, 0.0, 0.0), headlight_intensity=100.0,
                    headlight_offsets=((0.0, 0.0, 0.0),), headlight_spread=(1e3, 1e3), headlight_tilt=0.0)
    rad, _ = _wall_radiance(flash, d)
    r = d * ray
    for c in range(3):
        slope = np.polyfit(r, np.log(rad[:, c] * r ** 2), 1)[0]
        assert slope == pytest.approx(-2 * flash.beta[c], rel=1e-2)
    # airlight: with a grey atmosphere the far wall fades towards A
    fog = replace(base, airlight=(0.3, 0.3, 0.3), beta_fog=0.2)
    rad, _ = _wall_radiance(fog, [5.0, 80.0])
    assert np.allclose(rad[1], 0.3, atol=1e-3) and not np.allclose(rad[0], 0.3, atol=1e-2)


def _warp(src: np.ndarray, depth: np.ndarray, K: np.ndarray, T_t_to_s: np.ndarray, as_range: bool = False):
    """Sample `src` (H, W, 3) at the projections of frame-t pixels (pixel centres j+0.5, i+0.5)."""
    h, w = depth.shape
    jj, ii = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    rays = np.stack([jj, ii, np.ones_like(jj)], -1) @ np.linalg.inv(K).T
    if as_range:
        rays = rays / np.linalg.norm(rays, axis=-1, keepdims=True)
    pts = rays * depth[..., None]
    cam = pts @ T_t_to_s[:3, :3].T + T_t_to_s[:3, 3]
    uv = cam @ K.T
    u, v = uv[..., 0] / uv[..., 2], uv[..., 1] / uv[..., 2]
    grid = torch.tensor(np.stack([u / w * 2 - 1, v / h * 2 - 1], -1), dtype=torch.float32)[None]
    img = torch.tensor(src.transpose(2, 0, 1), dtype=torch.float32)[None]
    out = F.grid_sample(img, grid, mode="bilinear", padding_mode="zeros", align_corners=False)
    valid = (u > 1) & (u < w - 1) & (v > 1) & (v < h - 1) & (depth > 0)
    return out[0].numpy().transpose(1, 2, 0), valid


def test_reprojection_with_true_depth_and_pose_reproduces_the_frame():
    # day light is static (sun + sky), so the world is Lambertian-consistent between frames;
    # frames t and t+2 give a baseline of ~2.7 m
    fr = render_sequence("day", n_frames=3, height=64, width=192, split="val", index=5, noise=False)
    K = intrinsics(64, 192)
    T = np.linalg.inv(fr.poses[2]) @ fr.poses[0]            # target (frame 0) → source (frame 2)
    step = np.linalg.inv(fr.poses[1]) @ fr.poses[0]
    assert np.linalg.norm(step[:3, 3]) == pytest.approx(fr.distances[1], rel=1e-9)

    def error(depth, **kw):
        warped, valid = _warp(fr.rgb[2], depth, K, T, **kw)
        assert valid.mean() > 0.4
        return np.abs(warped - fr.rgb[0]).mean(-1)[valid].mean()

    true = error(fr.depth[0])
    assert true < 0.025
    assert np.abs(fr.rgb[2] - fr.rgb[0]).mean() > 1.8 * true      # the frames really differ
    for wrong in (fr.depth[0] * 2.0, fr.depth[0] * 0.6, np.where(fr.depth[0] > 0, 20.0, 0.0)):
        assert error(wrong) > 1.8 * true
    assert error(fr.depth[0], as_range=True) > 1.3 * true     # GT is z-depth, not range


def test_folder_round_trip(tmp_path):
    root = write_synthetic(tmp_path / "fog", condition="fog", sequences=3, frames=4, width=64, height=32,
                           seed=5, progress=False)
    splits = {s: read_split(root / f"{s}.txt") for s in ("train", "val", "test")}
    seqs = {s: {q for q, _ in e} for s, e in splits.items()}
    assert not (seqs["train"] & seqs["val"]) and not (seqs["train"] & seqs["test"]) and not (seqs["val"] & seqs["test"])
    assert all(f in (1, 2) for e in splits.values() for _, f in e)
    ds = FolderDataset(root, "train", height=32, width=64)
    assert len(ds) == 2 * len(seqs["train"])
    s = ds[0]
    seq, frame = s["name"].split("/")
    street, poses, dist = scene_for((5, 4, int(seq[3:])), 4)
    ref = render_frames(street, poses[int(frame):int(frame) + 1], 32, 64, "fog", noise=False)
    assert np.allclose(s["K"].numpy(), intrinsics(32, 64), atol=1e-4)
    assert np.abs(s["depth"][0].numpy() - ref.depth[0]).max() <= 1 / 256 + 1e-6
    assert np.allclose(s["distance"].numpy(), dist[int(frame):int(frame) + 2], atol=1e-5)
    assert s["condition"] == "fog"
    # the stored 8-bit image is the noisy render of the same frame
    assert np.abs(s["image"].numpy().transpose(1, 2, 0) - ref.rgb_clean[0]).mean() < 0.03


def test_writer_in_parallel_writes_the_same_files(tmp_path):
    kw = dict(condition="night", sequences=3, frames=3, width=48, height=16, seed=2, progress=False)
    one = write_synthetic(tmp_path / "one", **kw)
    two = write_synthetic(tmp_path / "two", workers=2, **kw)
    files = sorted(p.relative_to(one) for p in one.rglob("*") if p.is_file())
    assert len(files) > 3 * 3 * 2 and files == sorted(p.relative_to(two) for p in two.rglob("*") if p.is_file())
    assert all((one / f).read_bytes() == (two / f).read_bytes() for f in files)


def test_writer_refuses_bad_values(tmp_path):
    for kw in ({"frames": 2}, {"sequences": 0}, {"width": 0}, {"height": -4}, {"condition": "hail"},
               {"splits": ()}, {"workers": 0}):
        with pytest.raises(UserError):
            write_synthetic(tmp_path / "x", progress=False, **kw)
    (tmp_path / "file").write_text("")
    with pytest.raises(UserError, match="not a directory"):
        write_synthetic(tmp_path / "file", progress=False)


def test_synth_command(tmp_path, capsys):
    parser = argparse.ArgumentParser()
    synth_cmd.add_arguments(parser)
    args = parser.parse_args(["--out", str(tmp_path / "d"), "--condition", "night-rain", "--sequences", "1",
                              "--frames", "3", "--width", "48", "--height", "16", "--no-progress"])
    assert synth_cmd.run(args) == 0
    assert (tmp_path / "d" / "seq000" / "depth" / "000002.png").is_file()
    assert "night-rain" in (tmp_path / "d" / "seq000" / "condition.txt").read_text()
    assert "wrote" in capsys.readouterr().out
    with pytest.raises(UserError, match="snow"):
        synth_cmd.run(parser.parse_args(["--out", str(tmp_path / "e"), "--condition", "snow"]))
