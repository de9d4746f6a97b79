"""Weights shipped in the package (physdepth.models.zoo): checked by checksum, resolved by name,
and `train.start` filling the weight files a run begins from."""
from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from physdepth.config import Config, apply_preset
from physdepth.errors import UserError
from physdepth.models import zoo
from physdepth.models.build import build_model
from physdepth.models.weights import timm_state_dict


def _fake_shipped(root: Path) -> Path:
    """A SHIPPED folder with one start `s/` of two files and its SHA256SUMS."""
    (root / "s").mkdir(parents=True)
    (root / "s" / "pretrain.json").write_text(json.dumps({"files": {"encoder_weights": "enc.bin"}}))
    (root / "s" / "enc.bin").write_bytes(b"weights")
    lines = [f"{zoo.sha256_file(root / 's' / n)}  s/{n}" for n in ("enc.bin", "pretrain.json")]
    (root / zoo.SUMS).write_text("# test\n" + "\n".join(lines) + "\n")
    return root


@pytest.fixture
def fake(tmp_path, monkeypatch):
    root = _fake_shipped(tmp_path / "shipped")
    monkeypatch.setattr(zoo, "SHIPPED", root)
    monkeypatch.setitem(zoo.STARTS, "fake-start", zoo.Shipped("fake-start", "s", "tiny", "test"))
    zoo._verified.cache_clear()
    yield root
    zoo._verified.cache_clear()


def test_a_shipped_start_resolves_by_name_and_for_auto_only_for_its_preset(fake) -> None:
    assert zoo.start_folder("fake-start", "tiny") == fake / "s"
    assert zoo.start_folder("auto", "tiny") == fake / "s"
    assert zoo.start_folder("auto", "vitb32") is None       # no shipped start for that preset
    assert zoo.start_folder("none", "tiny") is None
    with pytest.raises(UserError, match="a start for preset tiny, but the run's preset is lite"):
        zoo.start_folder("fake-start", "lite")


def test_auto_skips_the_start_when_the_run_changed_a_part_it_holds() -> None:
    from physdepth.config import apply_overrides
    cfg = apply_overrides(Config(), ["train.start=auto"])
    assert zoo.with_start(cfg)[1] is not None                      # lite as it ships: the day start
    for change in ("model.encoder=resnet18", "model.neck_dim=64", "model.ppm_encoder=convnext_pico"):
        other = apply_overrides(Config(), ["train.start=auto", change])
        assert zoo.with_start(other) == (other, None), change   # another network: from scratch


@pytest.mark.parametrize("damage", ["edit", "delete", "no-sums"])
def test_a_damaged_shipped_file_is_refused_naming_it(fake, damage: str) -> None:
    target = fake / "s" / "enc.bin"
    if damage == "edit":
        target.write_bytes(b"weightz")
    elif damage == "delete":
        target.unlink()
    else:
        (fake / zoo.SUMS).unlink()
    with pytest.raises(UserError) as info:
        zoo.start_folder("fake-start", "tiny")
    msg = str(info.value)
    assert "\n" not in msg and "reinstall" in msg
    assert (zoo.SUMS if damage == "no-sums" else "enc.bin") in msg


def test_unknown_start_is_refused_in_one_line(tmp_path) -> None:
    with pytest.raises(UserError, match="not auto, none, a shipped start") as info:
        zoo.start_folder(str(tmp_path / "nothing-here"), "lite")
    assert "\n" not in str(info.value)


def test_with_start_fills_only_the_unset_weight_fields_and_records_their_sums(fake) -> None:
    cfg = apply_preset(Config(), "tiny")
    cfg.train.start = "fake-start"
    resolved, record = zoo.with_start(cfg)
    assert resolved.model.encoder_weights == str((fake / "s" / "enc.bin").resolve())
    assert record == {"start": "fake-start", "folder": str(fake / "s"),
                      "sha256": {"encoder_weights": zoo.sha256_file(fake / "s" / "enc.bin")}}
    assert cfg.model.encoder_weights is None                   # the caller's config is untouched
    assert zoo.with_start(resolved) == (resolved, record)      # resolving twice changes nothing
    cfg.model.encoder_weights = "/my/own.safetensors"          # an explicit file wins
    resolved, record = zoo.with_start(cfg)
    assert resolved.model.encoder_weights == "/my/own.safetensors" and record["sha256"] == {}
    cfg.train.start = "none"
    assert zoo.with_start(cfg) == (cfg, None)


def test_the_shipped_lite_start_builds_lite_with_its_weights() -> None:
    """The real shipped files: checksums match, and a lite model built from train.start=auto
    holds the start's encoder and PPM weights."""
    cfg = Config()
    cfg.train.start = "auto"
    resolved, record = zoo.with_start(cfg)
    assert record["start"] == "auto" and set(record["sha256"]) == {"encoder_weights", "decoder_weights",
                                                                    "ppm_weights"}
    model = build_model(resolved)
    saved = load_file(resolved.model.encoder_weights)
    mine = timm_state_dict(model.encoder.backbone, resolved.model.encoder, 3)
    # the backbone's own tensors (timm_state_dict fills the rest of the plain model, e.g. its
    # head conv, with fresh values)
    shared = list(mine)[:len(model.encoder.backbone.state_dict())]
    assert len(shared) > 20 and all(k in saved for k in shared)
    for k in shared:
        torch.testing.assert_close(mine[k], saved[k].to(mine[k].dtype), rtol=0, atol=0)
    fresh = build_model(dataclasses.replace(resolved, model=dataclasses.replace(
        resolved.model, encoder_weights=None, decoder_weights=None, ppm_weights=None)))
    assert any(not torch.equal(a, b) for a, b in zip(fresh.encoder.state_dict().values(),
                                                     model.encoder.state_dict().values()))
