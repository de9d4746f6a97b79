"""The on-disk cache of rendered synthetic samples (physdepth/data/synth/cache.py).

A cached sample is bit-identical to a fresh render and a second dataset reads it instead of
rendering (renders counted); the key separates what changes the pixels (the world's version
too); the size bound evicts the least recently used files; a corrupted file is rendered again
and replaced; two DataLoader workers writing one key leave one complete file; `physdepth cache
info | clear` show and empty it and refuse a folder that is not a cache; the default location
follows PHYSDEPTH_CACHE_DIR / XDG_CACHE_HOME. Every cache here lives under tmp_path.
"""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest
import torch

import physdepth.data.synth.dataset as synthetic
from physdepth.cli import main
from physdepth.data.synth import cache as render_cache, render as synth_render
from physdepth.data.synth.cache import (default_cache_dir, resolve_cache_dir, usage,
                                         world_version)
from physdepth.data.synth.dataset import SyntheticDataset
from physdepth.errors import UserError

H, W = 32, 96


def dataset(cache: Path | None, **kw) -> SyntheticDataset:
    args = dict(condition="night", split="train", num_samples=6, height=H, width=W, seed=0)
    return SyntheticDataset(**{**args, **kw}, cache_dir=cache)


@pytest.fixture
def renders(monkeypatch) -> list[int]:
    """Counts calls of the renderer (one per sample rendered)."""
    calls: list[int] = []
    real = synthetic.render_frames

    def counting(*a, **k):
        calls.append(1)
        return real(*a, **k)
    monkeypatch.setattr(synthetic, "render_frames", counting)
    return calls


@pytest.fixture(scope="module")
def fresh0() -> dict:
    """Sample 0 rendered without a cache."""
    return dataset(None)[0]


def same_sample(a: dict, b: dict) -> bool:
    assert a.keys() == b.keys()
    for k in a:
        if isinstance(a[k], torch.Tensor):
            if a[k].dtype != b[k].dtype or not torch.equal(a[k], b[k]):
                return False
        elif a[k] != b[k]:
            return False
    return True


def files(root: Path) -> list[Path]:
    return sorted(p for p in root.rglob("*") if p.is_file() and p.name != render_cache.TAG_NAME)


@pytest.mark.parametrize("with_sources", [True, False])
def test_a_cached_sample_is_the_fresh_render_and_is_read_not_rendered(tmp_path, renders, with_sources):
    fresh = [dataset(None, with_sources=with_sources)[i] for i in (0, 3)]
    assert len(renders) == 2
    first = dataset(tmp_path, with_sources=with_sources)
    assert all(same_sample(first[i], f) for i, f in zip((0, 3), fresh))     # rendered, stored
    assert len(renders) == 4 and len(files(tmp_path)) == 2
    again = dataset(tmp_path, with_sources=with_sources)                    # a later run
    got = [again[i] for i in (0, 3)]
    assert len(renders) == 4                                                 # read, not rendered
    assert all(same_sample(g, f) for g, f in zip(got, fresh))
    stored = np.load(files(tmp_path)[0])
    assert stored["image"].dtype == np.uint8                                 # 8-bit levels, exact
    assert (tmp_path / render_cache.TAG_NAME).is_file()


def test_the_key_holds_everything_the_pixels_depend_on(tmp_path, renders, monkeypatch):
    dataset(tmp_path)[0]
    for other in (dict(seed=1), dict(condition="fog"), dict(split="val"), dict(height=H + 8),
                  dict(width=W + 8), dict(with_sources=False)):
        before = len(renders)
        sample = dataset(tmp_path, **other)[0]
        assert len(renders) == before + 1, other                             # a miss: rendered
        if "seed" in other:
            assert same_sample(sample, dataset(None, **other)[0])
    assert len(files(tmp_path)) == 7
    # Another world (a bumped WORLD_VERSION or other render code) reads nothing of this one.
    monkeypatch.setattr(synth_render, "WORLD_VERSION", synth_render.WORLD_VERSION + 1)
    world_version.cache_clear()
    try:
        before = len(renders)
        dataset(tmp_path)[0]
        assert len(renders) == before + 1
        assert len(usage(tmp_path)["worlds"]) == 2
    finally:
        monkeypatch.undo()
        world_version.cache_clear()


def test_the_size_bound_evicts_the_least_recently_used(tmp_path):
    data = dataset(tmp_path)
    data[0]
    size = files(tmp_path)[0].stat().st_size
    bounded = SyntheticDataset("night", "train", 6, H, W, cache_dir=tmp_path,
                               cache_max_gb=3.5 * size / 1e9)
    for i in (1, 2):
        bounded[i]
    paths = {i: bounded.cache.path(dict(condition="night", split="train", seed=0, height=H, width=W,
                                        frames=3), i) for i in range(6)}
    for age, i in ((300, 0), (200, 1), (100, 2)):             # 0 oldest, then 1, then 2
        os.utime(paths[i], (paths[i].stat().st_mtime - age,) * 2)
    bounded[0]                                                 # a read makes 0 the most recent
    bounded[3]                                                 # 4 files > 3.5: evict down to 80 %
    assert usage(tmp_path)["bytes"] <= 0.8 * 3.5 * size
    assert not paths[1].exists() and not paths[2].exists()    # the least recently used went
    assert paths[0].exists() and paths[3].exists()
    with pytest.raises(UserError, match="data.cache_max_gb=0"):
        SyntheticDataset("night", cache_dir=tmp_path, cache_max_gb=0)


@pytest.mark.parametrize("damage", ["truncated", "garbage", "empty", "wrong shape"])
def test_a_corrupted_file_is_rendered_again_and_replaced(tmp_path, renders, damage, fresh0):
    fresh = fresh0
    dataset(tmp_path)[0]
    path = files(tmp_path)[0]
    data = path.read_bytes()
    if damage == "truncated":
        path.write_bytes(data[:len(data) // 2])
    elif damage == "garbage":
        path.write_bytes(os.urandom(len(data)))
    elif damage == "empty":
        path.write_bytes(b"")
    else:   # a readable file that is not a sample of this size
        np.savez(path, image=np.zeros((8, 8, 3), np.uint8), sources=np.zeros((2, 8, 8, 3), np.uint8),
                 depth=np.zeros((8, 8), np.float32), K=np.eye(3, dtype=np.float32),
                 distance=np.zeros(2))
    before = len(renders)
    assert same_sample(dataset(tmp_path)[0], fresh)
    assert len(renders) == before + 1                          # rendered again ...
    assert same_sample(dataset(tmp_path)[0], fresh)
    assert len(renders) == before + 1                          # ... and the file replaced
    assert files(tmp_path) == [path]


def test_two_workers_writing_one_key_leave_one_complete_file(tmp_path):
    data = dataset(tmp_path)
    loader = torch.utils.data.DataLoader(data, batch_size=None, sampler=[1, 1, 1, 1], num_workers=2)
    got = list(loader)
    fresh = dataset(None)[1]
    assert len(got) == 4 and all(same_sample(g, fresh) for g in got)
    assert [p.name for p in files(tmp_path)] == ["000001.npz"]   # no temporary file left
    assert same_sample(dataset(tmp_path)[1], fresh)


def test_cache_info_and_clear(tmp_path, capsys):
    cache = tmp_path / "cache"
    for i in range(2):
        dataset(cache)[i]
    assert main(["cache", "info", "--dir", str(cache)]) == 0
    out = capsys.readouterr().out
    assert "2 files" in out and world_version() in out and "a render cache" in out
    assert main(["cache", "clear", "--dir", str(cache)]) == 0
    assert "removed 2 files" in capsys.readouterr().out
    assert files(cache) == [] and usage(cache)["files"] == 0
    # A folder that is not a cache is never emptied (a mistyped --dir).
    other = tmp_path / "mine"
    (other / "v1-0123456789ab").mkdir(parents=True)
    (other / "v1-0123456789ab" / "keep.npz").write_bytes(b"x")
    assert main(["cache", "clear", "--dir", str(other)]) == 2
    assert "not a PhysDepth render cache" in capsys.readouterr().err
    assert (other / "v1-0123456789ab" / "keep.npz").is_file()


def test_the_default_location(tmp_path, monkeypatch):
    monkeypatch.delenv("PHYSDEPTH_CACHE_DIR", raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert default_cache_dir() == tmp_path / "xdg" / "physdepth" / "render"
    monkeypatch.setenv("XDG_CACHE_HOME", "relative/path")                 # ignored (XDG spec)
    assert default_cache_dir() == Path.home() / ".cache" / "physdepth" / "render"
    monkeypatch.setenv("PHYSDEPTH_CACHE_DIR", str(tmp_path / "own"))
    assert resolve_cache_dir(None) == tmp_path / "own"
    assert resolve_cache_dir("") is None
    assert resolve_cache_dir(str(tmp_path / "x")) == tmp_path / "x"
