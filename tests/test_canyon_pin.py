"""The street canyon's samples are pinned: other experiments run on them, so no change to the
synthetic world may move one bit of them (issue 28: new scene types are added beside it).

The hashes were taken at 9ea1f6b, before the scene types were added. A float's last bit can
depend on NumPy's SIMD dispatch and the OpenCV build (physdepth/data/synth/cache.py keys on
them for the same reason), so the exact hashes are checked where that environment is the one
they were taken in; elsewhere a stored 16×48 reference sample is compared within one 8-bit level.
"""
from __future__ import annotations

import hashlib
import platform
from pathlib import Path

import cv2
import numpy as np
import torch

from physdepth.data.synth import render as synth_render
from physdepth.data.synth.cache import _numpy_cpu_features
from physdepth.data.synth.dataset import SyntheticDataset, render_sequence, write_synthetic

REFERENCE = Path(__file__).parent / "data" / "canyon_night_train1_16x48.npz"
# sha256 of repr((numpy, cv2, machine, SIMD features)) of the machine the hashes come from
PINNED_ENV = "ec2744cbb9e5"
PINNED = {"day": "f1ad053702bb3cf3", "night": "e4d5d300ff5be1ab", "fog": "afe6a4bffbe0da21",
          "rain": "e251c7b4f2e4b91d", "night-fog": "8c968e606bb48ddb", "night-rain": "c167127524e62fcb"}
PINNED_EVAL = "646bf7fe1e197dd2"           # night, test split, sample 2, without sources
PINNED_SEQUENCE = "a82c58f8c2644ceb"       # render_sequence("fog", 2 frames, val, index 3)
PINNED_WRITER = "12942bf38273a8ad"         # write_synthetic: every file of a small night-rain set


def _env() -> str:
    fingerprint = repr((np.__version__, cv2.__version__, platform.machine(), _numpy_cpu_features()))
    return hashlib.sha256(fingerprint.encode()).hexdigest()[:12]


def _hash(sample: dict) -> str:
    d = hashlib.sha256()
    for k in ("image", "sources", "K", "distance", "depth"):
        d.update(k.encode())
        d.update(sample[k].numpy().tobytes())
    return d.hexdigest()[:16]


def test_the_world_version_is_unchanged():
    assert synth_render.WORLD_VERSION == 1


def test_canyon_samples_are_bit_identical_to_before_the_scene_types():
    if _env() != PINNED_ENV:
        ref = np.load(REFERENCE)
        s = SyntheticDataset("night", split="train", num_samples=2, height=16, width=48)[1]
        rgb = torch.cat([s["image"][None], s["sources"]]).numpy() * 255
        assert np.abs(rgb - ref["rgb"]).max() <= 1 and (np.abs(rgb - ref["rgb"]) > 0.5).mean() < 0.01
        assert np.allclose(s["depth"][0].numpy(), ref["depth"], rtol=1e-6, atol=1e-6)
        assert np.array_equal(s["K"].numpy(), ref["K"])
        assert np.allclose(s["distance"].numpy(), ref["distance"], rtol=1e-9)
        return
    got = {c: _hash(SyntheticDataset(c, split="train", num_samples=2, height=32, width=96)[1]) for c in PINNED}
    assert got == PINNED
    explicit = SyntheticDataset("night", split="train", num_samples=2, height=32, width=96, scenes="canyon")
    assert _hash(explicit[1]) == PINNED["night"]
    ev = SyntheticDataset("night", split="test", num_samples=3, height=32, width=96, with_sources=False)
    assert _hash(ev[2]) == PINNED_EVAL
    fr = render_sequence("fog", n_frames=2, height=32, width=96, split="val", index=3)
    d = hashlib.sha256()
    for a in (fr.rgb, fr.rgb_clean, fr.radiance, fr.depth, fr.poses, fr.K, fr.distances):
        d.update(np.ascontiguousarray(a).tobytes())
    assert d.hexdigest()[:16] == PINNED_SEQUENCE


def test_the_canyon_writer_writes_the_same_files(tmp_path):
    if _env() != PINNED_ENV:
        return
    root = write_synthetic(tmp_path / "w", condition="night-rain", sequences=2, frames=3, width=48, height=16,
                           seed=3, progress=False)
    d = hashlib.sha256()
    for p in sorted(root.rglob("*")):
        if p.is_file():
            d.update(str(p.relative_to(root)).encode())
            d.update(p.read_bytes())
    assert d.hexdigest()[:16] == PINNED_WRITER       # and no file added (the moving masks are the open types')


def test_the_reference_file_is_the_pinned_sample_here():
    if _env() != PINNED_ENV:
        return
    ref = np.load(REFERENCE)
    s = SyntheticDataset("night", split="train", num_samples=2, height=16, width=48)[1]
    rgb = np.round(torch.cat([s["image"][None], s["sources"]]).numpy() * 255).astype(np.uint8)
    assert np.array_equal(rgb, ref["rgb"]) and np.array_equal(s["depth"][0].numpy(), ref["depth"])
