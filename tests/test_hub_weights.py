"""``model.encoder_weights=timm`` / ``model.ppm_weights=timm``: timm's pretrained weights through
huggingface_hub's cache, offline.

No test reaches a network. Each lays out a Hugging Face hub cache under ``tmp_path`` in the
layout huggingface_hub writes and reads (``models--timm--<name>/refs/main`` holding the commit,
``snapshots/<commit>/model.safetensors`` a link to ``blobs/<sha256>``: see
``huggingface_hub.file_download``), holding a timm state dict that the test draws, with
``HF_HUB_OFFLINE=1`` and ``HF_HUB_CACHE`` pointing at it. The real loading path then runs —
timm's pretrained config names the repository, ``hf_hub_download`` resolves the file from the
cache, timm loads and adapts it — and the tests compare the loaded weights with those written.
timm's ``test_*`` models keep it cheap.
"""
from __future__ import annotations

import hashlib
import os
from pathlib import Path

import huggingface_hub
import pytest
import timm
import torch
from safetensors.torch import save_file

from physdepth.errors import UserError
from physdepth.models.encoders import (HUB_WEIGHTS, HierarchicalEncoder, create_timm,
                                       hub_cache_dir, hub_offline)
from physdepth.models.ppm import PhysicalPriorModule

pytestmark = pytest.mark.usefixtures("one_thread")   # tests/conftest.py

COMMIT = "0123456789abcdef0123456789abcdef01234567"   # any 40-hex commit id


def drawn_state(name: str, seed: int) -> dict[str, torch.Tensor]:
    """A plain timm model's state dict with every float tensor drawn from ``seed`` (the
    "known fill": neither timm's initialisation nor any other seed gives it)."""
    g = torch.Generator().manual_seed(seed)
    state = timm.create_model(name, pretrained=False).state_dict()
    return {k: (torch.randn(v.shape, generator=g) if v.is_floating_point() else v).contiguous()
            for k, v in state.items()}


def lay_out_cache(cache: Path, repo: str, state: dict[str, torch.Tensor]) -> Path:
    """Write ``state`` as ``repo``'s model.safetensors in huggingface_hub's cache layout."""
    folder = cache / ("models--" + repo.replace("/", "--"))
    (folder / "blobs").mkdir(parents=True)
    tmp = folder / "blobs" / "incoming"
    save_file(state, str(tmp))
    blob = folder / "blobs" / hashlib.sha256(tmp.read_bytes()).hexdigest()
    tmp.rename(blob)
    snapshot = folder / "snapshots" / COMMIT
    snapshot.mkdir(parents=True)
    (snapshot / "model.safetensors").symlink_to(os.path.relpath(blob, snapshot))
    (folder / "refs").mkdir()
    (folder / "refs" / "main").write_text(COMMIT)
    return snapshot / "model.safetensors"


@pytest.fixture
def offline_cache(tmp_path, monkeypatch) -> Path:
    """An empty hub cache, HF_HUB_OFFLINE=1, HF_HOME and HF_HUB_CACHE under tmp_path.
    huggingface_hub's own offline switch (read at its import) is set too, so that even a wrong
    code path could not reach the network."""
    cache = tmp_path / "hub"
    cache.mkdir()
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    monkeypatch.setenv("HF_HOME", str(tmp_path / "hf_home"))
    monkeypatch.setenv("HF_HUB_CACHE", str(cache))
    monkeypatch.setattr(huggingface_hub.constants, "HF_HUB_OFFLINE", True)
    return cache


def repo_of(name: str) -> str:
    return timm.models.get_pretrained_cfg(name).hf_hub_id


def feature_pairs(features: torch.nn.Module, name: str, in_chans: int = 3):
    """(features_only tensor, plain-model key) pairs: timm keeps the order, flattens names."""
    plain = timm.create_model(name, pretrained=False, in_chans=in_chans).state_dict()
    return list(zip(features.state_dict().values(), plain))


def test_cache_and_offline_switch_are_read_when_called(tmp_path, monkeypatch) -> None:
    """huggingface_hub reads HF_HUB_CACHE / HF_HUB_OFFLINE once, at import; the hub path reads
    them when it runs, so a value set later (a test, a notebook) counts."""
    monkeypatch.setattr(huggingface_hub.constants, "HF_HUB_OFFLINE", False)
    monkeypatch.delenv("TRANSFORMERS_OFFLINE", raising=False)
    monkeypatch.setenv("HF_HUB_OFFLINE", "0")
    assert not hub_offline()
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    assert hub_offline()
    monkeypatch.delenv("HF_HUB_CACHE", raising=False)
    monkeypatch.delenv("HUGGINGFACE_HUB_CACHE", raising=False)
    monkeypatch.setenv("HF_HOME", str(tmp_path / "home"))
    assert hub_cache_dir() == tmp_path / "home" / "hub"
    monkeypatch.setenv("HF_HUB_CACHE", str(tmp_path / "elsewhere"))
    assert hub_cache_dir() == tmp_path / "elsewhere"


def test_encoder_weights_timm_load_the_cached_hub_file(offline_cache) -> None:
    name = "test_resnet"
    written = drawn_state(name, seed=7)
    lay_out_cache(offline_cache, repo_of(name), written)
    enc = HierarchicalEncoder(name, HUB_WEIGHTS)
    pairs = feature_pairs(enc.backbone, name)
    assert len(pairs) > 50
    for tensor, key in pairs:
        assert torch.equal(tensor, written[key]), key
    fresh = HierarchicalEncoder(name)                 # no opt-in: timm's random initialisation
    assert not torch.equal(next(fresh.backbone.parameters()), next(enc.backbone.parameters()))


def test_ppm_weights_timm_adapt_the_rgb_stem_to_the_channels_it_sees(offline_cache) -> None:
    """The PPM's ConvNeXt sees 1 (R) or 2 channels; the hub's weights are RGB. One channel:
    timm sums the stem's three kernels. Two: each channel gets its own kernel x 1.5 (timm
    alone would give any pair the R and G kernels)."""
    name = "test_convnext"
    written = drawn_state(name, seed=11)
    lay_out_cache(offline_cache, repo_of(name), written)
    stem = written["stem.0.weight"]
    assert stem.shape[1] == 3
    red = PhysicalPriorModule(name, weights=HUB_WEIGHTS, channels="R")
    torch.testing.assert_close(red.backbone.stem_0.weight, stem.sum(1, keepdim=True))
    for tensor, key in feature_pairs(red.backbone, name, in_chans=1)[2:]:   # past the stem conv
        assert torch.equal(tensor, written[key]), key
    for channels, index in (("RG", [0, 1]), ("GB", [1, 2]), ("RB", [0, 2])):
        ppm = PhysicalPriorModule(name, weights=HUB_WEIGHTS, channels=channels)
        torch.testing.assert_close(ppm.backbone.stem_0.weight, stem[:, index] * 1.5,
                                   msg=f"stem for {channels}")
    rgb = PhysicalPriorModule(name, weights=HUB_WEIGHTS, channels="RGB")
    assert torch.equal(rgb.backbone.stem_0.weight, stem)


def test_offline_without_a_cache_refuses_on_one_line_naming_the_local_file(offline_cache) -> None:
    with pytest.raises(UserError) as err:
        PhysicalPriorModule("test_convnext", weights=HUB_WEIGHTS)
    msg = str(err.value)
    assert "\n" not in msg
    assert msg.startswith("model.ppm_weights=timm: the pretrained weights of test_convnext "
                          f"({repo_of('test_convnext')}) are not in the Hugging Face cache")
    assert "HF_HUB_OFFLINE=1" in msg and str(offline_cache) in msg
    assert msg.endswith("give a local file: model.ppm_weights=PATH.safetensors")


def test_without_the_opt_in_nothing_asks_the_hub(offline_cache, monkeypatch, tmp_path) -> None:
    """Random weights, and a saved model whose config says timm (its weights are in the file),
    never call the hub."""
    from physdepth.models.checkpoint import load_model, save_weights
    from physdepth.config import Config
    from physdepth.models.physdepth import PhysDepth

    def no_hub(*args, **kwargs):
        raise AssertionError("the hub was asked")
    monkeypatch.setattr(huggingface_hub, "hf_hub_download", no_hub)
    monkeypatch.setattr(huggingface_hub.file_download, "hf_hub_download", no_hub)
    create_timm("test_resnet", None, features_only=True)
    cfg = Config()
    for key, value in dict(encoder="test_resnet", ppm_encoder="test_convnext", neck_dim=32,
                           decoder_channels=[8, 8, 16, 16, 32], attention_heads=2,
                           pose_variant="short").items():
        setattr(cfg.model, key, value)
    model = PhysDepth(cfg.model)
    cfg.model.encoder_weights = cfg.model.ppm_weights = HUB_WEIGHTS
    save_weights(model, cfg, tmp_path / "model.safetensors")
    loaded, _ = load_model(tmp_path / "model.safetensors")
    for ours, theirs in zip(loaded.state_dict().values(), model.state_dict().values()):
        assert torch.equal(ours, theirs)


def test_cli_train_offline_refuses_with_exit_2_and_one_line(offline_cache, tmp_path, capsys) -> None:
    """`physdepth train ... model.encoder_weights=timm` (the CLI's main, in-process as in
    test_bad_input): exit 2, one line on stderr, nothing written."""
    from physdepth.cli import main
    run = tmp_path / "run"
    code = main(["train", "--out", str(run), "--max-steps", "1", "model.encoder_weights=timm"])
    err = capsys.readouterr().err
    assert code == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("physdepth train: error: model.encoder_weights=timm: the pretrained "
                               "weights of mobilenetv4_conv_small (timm/mobilenetv4_conv_small.")
    assert "HF_HUB_OFFLINE=1" in lines[0]
    assert lines[0].endswith("model.encoder_weights=PATH.safetensors")
    assert not run.exists()
