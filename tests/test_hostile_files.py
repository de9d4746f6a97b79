"""Hostile files and careless paths: each is refused with one short line before it costs memory.

Every hostile file is crafted here, small on disk: deeply nested or oversized configs inside
weight files, zip bombs dressed as a Lightning `.ckpt` or a KITTI gt_depths.npz, safetensors
headers that lie about their sizes, YAML alias bombs, a crafted `last.ckpt` given to
`--resume`, and a run whose pretrained part files have moved since it was trained.
"""
from __future__ import annotations

import io
import json
import os
import re
import struct
import tracemalloc
import zipfile
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import save_file

from physdepth.models import checkpoint as ckpt_mod
from physdepth.models.checkpoint import (MAX_CKPT_RATIO, check_resume_checkpoint, load_model,
                                         save_weights)
from physdepth.constants import CONFIG_KEY
from physdepth.files.safetensors import read_safetensors_header
from physdepth.cli import main
from physdepth.config import (MAX_IMAGE_SIDE, MAX_YAML_NODES, Config, ConfigError, apply_overrides,
                              config_from_dict, load_config)
from physdepth.errors import DataError, UserError
from physdepth.models.weights import load_depth_head_weights
from physdepth.files.safe_pickle import MAX_NPZ_RATIO, load_npz_array
from physdepth.training.module import _weights_only, fit  # imports Lightning once, at collection

pytestmark = pytest.mark.usefixtures("one_thread")   # tests/conftest.py

# timm's test backbones in the tiny preset's structure: builds in a fraction of a second
SMALL_MODEL = dict(encoder="test_resnet", ppm_encoder="test_convnext", neck_dim=32,
                   decoder_channels=[8, 8, 16, 16, 32], attention_heads=2, pose_variant="short")


def _one_line(exc: BaseException, *parts: str, limit: int = 400) -> str:
    message = str(exc)
    assert len(message.splitlines()) == 1 and len(message) <= limit, message[:500]
    for part in parts:
        assert part in message, (part, message)
    return message


def _small_cfg(**model) -> Config:
    cfg = Config()
    for key, value in {**SMALL_MODEL, **model}.items():
        setattr(cfg.model, key, value)
    return cfg


def _st_with_config(path: Path, config_json: str) -> Path:
    save_file({"w": torch.zeros(2)}, str(path), metadata={CONFIG_KEY: config_json, "format": "physdepth"})
    return path


def _raw_safetensors(path: Path, header: dict, data: bytes) -> Path:
    blob = json.dumps(header).encode()
    path.write_bytes(struct.pack("<Q", len(blob)) + blob + data)
    return path


@pytest.fixture
def no_tensor_loading(monkeypatch):
    """Fail the test if any weight bytes are loaded: the refusal must come before."""
    import safetensors.torch as st

    def forbidden(*a, **k):
        raise AssertionError("tensors were loaded before the file was refused")

    monkeypatch.setattr(st, "load_file", forbidden)
    monkeypatch.setattr(torch, "load", forbidden)


# ----------------------------------------------------------------- row 1: nested config
def test_config_nesting_200000_levels_in_safetensors_is_one_line(tmp_path, no_tensor_loading):
    path = _st_with_config(tmp_path / "deep.safetensors", "[" * 200_000 + "]" * 200_000)
    with pytest.raises(UserError) as info:
        load_model(path)
    _one_line(info.value, "deep.safetensors", "nests too deeply")


def test_config_nesting_that_json_parses_is_refused_by_the_typed_config(tmp_path, no_tensor_loading):
    nested: object = 1
    for _ in range(500):  # json parses 500 levels; repr / asdict / validation must not walk them
        nested = [nested]
    path = _st_with_config(tmp_path / "deep500.safetensors", json.dumps({"model": {"decoder_channels": nested}}))
    with pytest.raises(UserError) as info:
        load_model(path)
    _one_line(info.value, "deep500.safetensors", "nested more than")
    with pytest.raises(ConfigError, match="nested more than"):
        config_from_dict({"train": {"lr": nested}})


# ----------------------------------------------------------------- row 2: sizes
def test_huge_input_size_in_weights_config_is_refused_before_building(tmp_path, monkeypatch,
                                                                       no_tensor_loading):
    import physdepth.models.build as build
    monkeypatch.setattr(build, "build_model", lambda cfg: pytest.fail("a model was built"))
    path = _st_with_config(tmp_path / "huge.safetensors",
                           json.dumps({"data": {"height": 100_000, "width": 100_000}}))
    with pytest.raises(UserError) as info:
        load_model(path)
    _one_line(info.value, "huge.safetensors", "data.height=100000", f"at most {MAX_IMAGE_SIDE}")


@pytest.mark.parametrize("key", ["data.height", "data.width", "data.batch_size", "model.neck_dim"])
def test_size_bounds_hold_for_every_way_a_config_is_built(key, tmp_path):
    section, name = key.split(".")
    limit = MAX_IMAGE_SIDE if section == "data" and name != "batch_size" else None
    too_big = (limit or 10_000) + 1
    if limit:
        assert getattr(apply_overrides(Config(), [f"{key}={limit}"]), section).__dict__[name] == limit
    with pytest.raises(ConfigError, match=rf"{name}={too_big}: must be at most"):
        apply_overrides(Config(), [f"{key}={too_big}"])
    with pytest.raises(ConfigError, match=rf"{name}=0: must be positive"):
        config_from_dict({section: {name: 0}})
    (tmp_path / "c.yaml").write_text(f"{section}:\n  {name}: {too_big}\n")
    with pytest.raises(ConfigError, match=rf"c.yaml: {section}.{name}={too_big}: must be at most"):
        load_config(tmp_path / "c.yaml")
    with pytest.raises(ConfigError, match="decoder_channels=.*must be at most"):
        config_from_dict({"model": {"decoder_channels": [8, 8, 16, 16, 10**6]}})


def test_cli_train_refuses_huge_size_before_writing(tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["train", "--out", str(out), "--height", "100000", "--width", "100000", "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err and "data.height=100000" in err and len(err.strip().splitlines()) == 1
    assert not out.exists()


# ----------------------------------------------------------------- row 3: .ckpt zip bombs
def _deflate_copy(src: Path, dst: Path) -> Path:
    """The same torch.save archive, its members deflated (torch itself stores them)."""
    with zipfile.ZipFile(src) as zin, zipfile.ZipFile(dst, "w", zipfile.ZIP_DEFLATED, compresslevel=9) as zout:
        for info in zin.infolist():
            zout.writestr(info.filename, zin.read(info.filename))
    return dst


def test_deflated_ckpt_bomb_is_refused_before_torch_load(tmp_path, monkeypatch):
    plain = tmp_path / "plain.ckpt"
    torch.save({"hyper_parameters": {}, "state_dict": {"model.x": torch.zeros(2 << 20)}}, plain)  # 8 MiB
    bomb = _deflate_copy(plain, tmp_path / "bomb.ckpt")
    plain.unlink()
    assert bomb.stat().st_size < 64 << 10
    # the danger is real: torch inflates deflated members (and allocates their declared size)
    assert torch.load(bomb, weights_only=True)["state_dict"]["model.x"].numel() == 2 << 20
    monkeypatch.setattr(torch, "load", lambda *a, **k: pytest.fail("torch.load ran on a bomb"))
    with pytest.raises(UserError) as info:
        load_model(bomb)
    _one_line(info.value, "bomb.ckpt", "zip bomb", f"{MAX_CKPT_RATIO}x")


def test_ckpt_members_over_the_size_caps_are_refused(tmp_path, monkeypatch, no_tensor_loading):
    path = tmp_path / "big.ckpt"
    with zipfile.ZipFile(path, "w") as zf:  # stored, as torch writes: ratio 1
        zf.writestr("big/data.pkl", b"\x80\x02}q\x00.")
        zf.writestr("big/data/0", bytes(300 << 10))
        zf.writestr("big/data/1", bytes(300 << 10))
    monkeypatch.setattr(ckpt_mod, "MAX_CKPT_BYTES", 400 << 10)
    with pytest.raises(UserError) as info:  # each member fits, the total does not
        load_model(path)
    _one_line(info.value, "big.ckpt", "members total", "over the cap")
    monkeypatch.setattr(ckpt_mod, "MAX_CKPT_BYTES", 200 << 10)
    with pytest.raises(UserError) as info:
        load_model(path)
    _one_line(info.value, "big.ckpt", "'big/data/0'", "over the cap")


def test_ckpt_that_is_not_a_zip_never_reaches_torch_load(tmp_path, no_tensor_loading):
    path = tmp_path / "legacy.ckpt"
    path.write_bytes(b"\x80\x02}q\x00." + os.urandom(64))
    with pytest.raises(UserError) as info:
        load_model(path)
    _one_line(info.value, "legacy.ckpt", "not a readable checkpoint")


# ----------------------------------------------------------------- row 3: safetensors headers
def test_safetensors_header_matches_the_library_on_a_good_file(tmp_path):
    path = tmp_path / "ok.safetensors"
    save_file({"a": torch.zeros(3, 4), "b": torch.ones(5, dtype=torch.int64)}, str(path),
              metadata={"k": "v"})
    metadata, tensors = read_safetensors_header(path)
    assert metadata == {"k": "v"}
    assert {k: (v["dtype"], v["shape"]) for k, v in tensors.items()} == {"a": ("F32", [3, 4]), "b": ("I64", [5])}


@pytest.mark.parametrize("case", ["shape-lies", "over-tensor-cap", "over-total-cap", "padded", "header-length"])
def test_safetensors_declared_sizes_are_checked_before_loading(case, tmp_path, no_tensor_loading):
    path = tmp_path / f"{case}.safetensors"
    meta = {"__metadata__": {CONFIG_KEY: "{}"}}
    caps = {}
    if case == "shape-lies":  # a 40 GB tensor announced over 16 bytes
        _raw_safetensors(path, {**meta, "w": {"dtype": "F32", "shape": [100_000, 100_000],
                                              "data_offsets": [0, 16]}}, bytes(16))
        expect = "data range 16"
    elif case in ("over-tensor-cap", "over-total-cap"):
        _raw_safetensors(path, {**meta, "a": {"dtype": "F32", "shape": [256], "data_offsets": [0, 1024]},
                                "b": {"dtype": "F32", "shape": [256], "data_offsets": [1024, 2048]}},
                         bytes(2048))
        caps = dict(max_tensor=512) if case == "over-tensor-cap" else dict(max_total=1536)
        expect = "over the cap of 512 for one tensor" if case == "over-tensor-cap" else "total 2048 bytes"
    elif case == "padded":
        _raw_safetensors(path, {**meta, "w": {"dtype": "F32", "shape": [4], "data_offsets": [0, 16]}},
                         bytes(16 + 4096))
        expect = "not a readable safetensors file (its header declares"
    else:
        path.write_bytes(struct.pack("<Q", 10**12) + b"{}")
        expect = "not a readable safetensors file (header length"
    with pytest.raises(UserError) as info:
        read_safetensors_header(path, **caps)
    _one_line(info.value, path.name, expect)
    if not caps:  # the model loaders go through the same check
        with pytest.raises(UserError, match=re.escape(expect)):
            load_model(path)
        with pytest.raises(UserError, match=re.escape(expect)):
            load_depth_head_weights(torch.nn.Module(), path)


# ----------------------------------------------------------------- row 4: npz bombs
def _npz_bomb(path: Path, zeros: int, descr: str = "<f4", shape: tuple | None = None) -> Path:
    """A gt_depths.npz whose 'data' member inflates `zeros` bytes of zeros from ~zeros/1000."""
    header = io.BytesIO()
    np.lib.format.write_array_header_1_0(
        header, {"descr": descr, "fortran_order": False, "shape": shape or (zeros // 4,)})
    with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED) as zf, zf.open("data.npy", "w") as member:
        member.write(header.getvalue())
        chunk = bytes(1 << 20)
        for _ in range(zeros >> 20):
            member.write(chunk)
    return path


def test_npz_deflate_bomb_is_refused_before_its_memory_is_taken(tmp_path):
    path = _npz_bomb(tmp_path / "gt_depths.npz", 32 << 20)  # 32 MiB of zeros in ~32 KB
    assert path.stat().st_size < 100 << 10
    tracemalloc.start()
    try:
        with pytest.raises(DataError) as info:
            load_npz_array(path, "data")
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    _one_line(info.value, "gt_depths.npz[data]", "zip bomb", f"{MAX_NPZ_RATIO}x")
    assert peak < 4 << 20, peak  # numpy's buffers are traced: nothing near 32 MiB was taken


def test_npz_plain_header_over_the_cap_is_refused_unallocated(tmp_path):
    path = tmp_path / "gt.npz"
    header = io.BytesIO()
    np.lib.format.write_array_header_1_0(header, {"descr": "<f4", "fortran_order": False,
                                                  "shape": (100_000, 100_000)})
    with zipfile.ZipFile(path, "w") as zf:
        zf.writestr("data.npy", header.getvalue() + bytes(64))
    with pytest.raises(DataError) as info:
        load_npz_array(path, "data", max_bytes=1 << 20)
    _one_line(info.value, "gt.npz[data]", "(100000, 100000)", "over the cap")
    with pytest.raises(DataError, match="over the cap of 192"):  # default: the member's own size
        load_npz_array(path, "data")


def test_npz_object_pickle_is_read_under_a_running_cap(tmp_path):
    maps = np.empty(2, dtype=object)
    maps[0], maps[1] = np.zeros((256, 256), np.float32), np.ones((256, 256), np.float32)  # 512 KiB
    np.savez(tmp_path / "gt.npz", data=maps)
    with pytest.raises(DataError) as info:
        load_npz_array(tmp_path / "gt.npz", "data", max_bytes=300 << 10)
    _one_line(info.value, "gt.npz[data]")
    out = load_npz_array(tmp_path / "gt.npz", "data")
    assert out.dtype == object and float(out[1].sum()) == 256 * 256


@pytest.mark.parametrize("order", ["C", "F"])
def test_npz_plain_arrays_stream_exactly(order, tmp_path):
    arr = np.asarray(np.random.default_rng(0).random((3, 5, 7)), order=order).astype(np.float32, order=order)
    np.savez_compressed(tmp_path / "a.npz", data=arr)
    out = load_npz_array(tmp_path / "a.npz", "data")
    np.testing.assert_array_equal(out, arr)


# ----------------------------------------------------------------- row 5: YAML alias bombs
def _alias_bomb(levels: int = 9) -> str:
    lines = ["model:", "  decoder_channels:", "  - &a0 [1, 1, 1, 1, 1, 1, 1, 1, 1]"]
    for i in range(1, levels):
        lines.append(f"  - &a{i} [" + ", ".join([f"*a{i - 1}"] * 9) + "]")
    return "\n".join(lines) + "\n"


def test_yaml_alias_bomb_is_refused_before_expanding(tmp_path):
    text = _alias_bomb()  # 9**9 = 387 million values once expanded
    assert len(text.encode()) < 500
    (tmp_path / "bomb.yaml").write_text(text)
    with pytest.raises(ConfigError) as info:
        load_config(tmp_path / "bomb.yaml")
    _one_line(info.value, "bomb.yaml", f"more than {MAX_YAML_NODES} values", "alias", limit=250)


def test_yaml_anchors_that_stay_small_still_load(tmp_path):
    (tmp_path / "ok.yaml").write_text("model:\n  decoder_channels: &ch [16, 24, 48, 64, 96]\n"
                                      "  neck_dim: &n 64\ndata:\n  height: *n\n")
    cfg = load_config(tmp_path / "ok.yaml")
    assert cfg.model.decoder_channels == [16, 24, 48, 64, 96] and cfg.data.height == 64


@pytest.mark.parametrize("text", ["model: [" + "x, " * 3_000 + "\n",
                                  "model:\n  encoder: 'unclosed" + "y" * 20_000 + "\n",
                                  "[" * 1_500 + "]" * 1_500 + "\n",
                                  "model:\n  decoder_channels: " + "[" * 100 + "]" * 100 + "\n"],
                         ids=["long-flow", "long-scalar", "deep-yaml", "deep-value"])
def test_every_yaml_error_is_a_short_line(text, tmp_path):
    (tmp_path / "bad.yaml").write_text(text)
    with pytest.raises(ConfigError) as info:
        load_config(tmp_path / "bad.yaml")
    _one_line(info.value, "bad.yaml", limit=320)


def test_wrong_type_messages_quote_a_bounded_excerpt():
    big = [["x" * 1000] * 50] * 50  # shared rows, as YAML aliases build them: a 2.5 MB repr
    with pytest.raises(ConfigError) as info:
        config_from_dict({"model": {"decoder_channels": big}})
    _one_line(info.value, "decoder_channels", "expected a list of integers", limit=250)
    shared = [[[1] * 1000] * 1000] * 1000  # 10**9 values once walked, 3 KB of objects
    with pytest.raises(ConfigError) as info:
        config_from_dict({"model": {"decoder_channels": shared}})
    _one_line(info.value, f"more than {MAX_YAML_NODES} values")
    with pytest.raises(ConfigError) as info:
        config_from_dict({"model": {"k" * 100_000: 1}})
    _one_line(info.value, "unknown key", limit=600)


def test_oversized_config_file_is_refused_unread(tmp_path):
    path = tmp_path / "big.yaml"
    path.write_text("# pad\n" * 200_000)
    with pytest.raises(ConfigError, match="too large for a config file"):
        load_config(path)


# ----------------------------------------------------------------- row 6: --resume
class _Payload:
    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def _run_with_last(tmp_path: Path, content: object) -> Path:
    run = tmp_path / "run"
    (run / "checkpoints").mkdir(parents=True)
    torch.save(content, run / "checkpoints" / "last.ckpt")
    return run


def test_cli_resume_refuses_crafted_last_ckpt_before_writing(tmp_path, capsys):
    marker = tmp_path / "MARKER"
    run = _run_with_last(tmp_path, {"hyper_parameters": {CONFIG_KEY: {}}, "state_dict": {},
                                    "x": _Payload(marker)})
    before = sorted(p.relative_to(run) for p in run.rglob("*"))
    assert main(["train", "--resume", "--out", str(run), "--no-progress", "--no-eval",
                 "--height", "32", "--width", "64", "data.train_samples=2"]) == 2
    err = capsys.readouterr().err
    lines = [ln for ln in err.splitlines() if "error:" in ln]
    assert "Traceback" not in err and len(lines) == 1 and "last.ckpt" in lines[0] and "run code" in lines[0]
    assert not marker.exists()
    assert sorted(p.relative_to(run) for p in run.rglob("*")) == before  # no config.yaml, no logs/


@pytest.mark.parametrize("case", ["foreign", "no-optimizer", "other-model", "bad-config"])
def test_fit_resume_refuses_bad_checkpoints_first(case, tmp_path):
    from physdepth.models.build import build_model
    cfg = _small_cfg()
    state = {f"model.{k}": v for k, v in build_model(cfg).state_dict().items()}
    good = {"hyper_parameters": {CONFIG_KEY: cfg.to_dict()}, "state_dict": state,
            "optimizer_states": [{}], "global_step": 2}
    content, expect = {
        "foreign": (torch.nn.Linear(2, 2).state_dict(), "not a PhysDepth checkpoint"),
        "no-optimizer": ({**good, "optimizer_states": None}, "not a resumable training checkpoint"),
        "other-model": (good, "do not match preset"),
        "bad-config": ({**good, "hyper_parameters": {CONFIG_KEY: {"data": {"width": 10**6}}}},
                       "at most"),
    }[case]
    run = _run_with_last(tmp_path, content)
    run_cfg = _small_cfg(neck_dim=48) if case == "other-model" else cfg
    with pytest.raises(UserError) as info:
        fit(run_cfg, run, resume=True, progress=False)
    _one_line(info.value, "last.ckpt", expect, limit=500)
    assert sorted(p.name for p in run.iterdir()) == ["checkpoints"]
    if case == "other-model":
        check_resume_checkpoint(run / "checkpoints" / "last.ckpt", cfg)  # the run's own model fits


def test_every_torch_load_in_physdepth_says_weights_only_true():
    root = Path(__file__).resolve().parents[1] / "physdepth"
    calls = []
    for py in root.rglob("*.py"):
        text = py.read_text()
        for m in re.finditer(r"torch\.load\(", text):
            depth, i = 1, m.end()
            while depth and i < len(text):
                depth += {"(": 1, ")": -1}.get(text[i], 0)
                i += 1
            calls.append((py.name, text[m.start():i]))
    calls = [(name, c) for name, c in calls if not c.startswith("torch.load(weights_only")]
    assert calls, "no torch.load found: the check itself is broken"
    for name, call in calls:
        assert "weights_only=True" in call, (name, call)


def test_trainer_fit_is_asked_for_weights_only():
    class New:
        def fit(self, model, ckpt_path=None, weights_only=None): ...

    class Old:
        def fit(self, model, ckpt_path=None): ...

    assert _weights_only(New()) == {"weights_only": True}
    assert _weights_only(Old()) == {}
    import lightning as L
    if "weights_only" in __import__("inspect").signature(L.Trainer.fit).parameters:
        assert _weights_only(L.Trainer(logger=False, enable_checkpointing=False,
                                       enable_progress_bar=False)) == {"weights_only": True}


# ----------------------------------------------------------------- row 7: moved part files
def test_run_from_pretrain_weights_loads_after_its_part_files_moved(tmp_path):
    from physdepth.models.build import build_model
    cfg = _small_cfg()
    model = build_model(cfg)
    cfg.model.encoder_weights = str(tmp_path / "moved" / "encoder.safetensors")
    cfg.model.decoder_weights = str(tmp_path / "moved" / "decoder.safetensors")
    cfg.model.ppm_weights = str(tmp_path / "moved" / "ppm.safetensors")
    save_weights(model, cfg, tmp_path / "model.safetensors")
    loaded, loaded_cfg = load_model(tmp_path / "model.safetensors")
    assert loaded_cfg.model.decoder_weights is None and loaded_cfg.model.encoder_weights is None
    assert all(torch.equal(v, model.state_dict()[k]) for k, v in loaded.state_dict().items())


# ----------------------------------------------------------------- row 8: the readers' leftovers
def test_dataset_readers_open_only_the_documented_formats(tmp_path, monkeypatch):
    """load_rgb (every dataset reader's image loader) goes through video.check_image_format: an
    EPS or GIF, whatever its name, is refused before PIL's decoder for it (EPS runs Ghostscript)
    sees it; depth ground truth is read as PNG or not at all."""
    from PIL import EpsImagePlugin, Image

    from physdepth.data.readers.folder import read_depth_png
    from physdepth.files.images import load_rgb
    calls = []
    monkeypatch.setattr(EpsImagePlugin, "Ghostscript", lambda *a, **k: calls.append(a))
    rgb = np.full((16, 16, 3), 90, np.uint8)
    for name, fmt in (("eps.png", "EPS"), ("anim.png", "GIF"), ("pic.jpg", "EPS")):
        Image.fromarray(rgb).save(tmp_path / name, format=fmt)
        with pytest.raises(DataError) as info:
            load_rgb(tmp_path / name)
        _one_line(info.value, name, "not a PNG, JPEG, BMP, TIFF or WebP")
    assert calls == []
    Image.fromarray(rgb).save(tmp_path / "ok.webp", format="WEBP")
    assert load_rgb(tmp_path / "ok.webp").shape == (16, 16, 3)
    Image.fromarray(np.full((16, 16), 512, np.uint16)).save(tmp_path / "000001.png", format="TIFF")
    with pytest.raises(DataError) as info:
        read_depth_png(tmp_path / "000001.png")
    _one_line(info.value, "000001.png", "cannot decode depth PNG")
    Image.fromarray(np.full((16, 16), 512, np.uint16)).save(tmp_path / "000002.png", format="PNG")
    assert float(read_depth_png(tmp_path / "000002.png").max()) == 2.0


@pytest.mark.parametrize("meta", [{"physdepth_config": "[" * 100_000, "physdepth_input_size": "[64, 64]"},
                                  {"physdepth_config": "{}", "physdepth_input_size": "[Infinity, 64]"}],
                         ids=["deep-config", "infinite-size"])
def test_onnx_metadata_that_json_cannot_take_is_one_line(meta, tmp_path):
    from physdepth.runtime.onnxruntime import read_metadata
    with pytest.raises(UserError) as info:
        read_metadata(tmp_path / "m.onnx", meta)
    _one_line(info.value, "m.onnx", "unreadable PhysDepth metadata")


def test_data_spec_options_are_read_with_the_bounded_yaml_loader(tmp_path):
    """A --data option is YAML (crop=[1152, 640], max_depth=40), read by the config's loader:
    an alias bomb (no commas needed) stays text, which the reader then refuses as a value."""
    from physdepth.data.registry import _typed, build_dataset
    lines = ["- &a0 x"]
    for i in range(1, 9):
        lines += [f"- &a{i}", *[f"  - *a{i - 1}"] * 9]   # 9**8 values once expanded, in 600 bytes
    bomb = "\n".join(lines) + "\n"
    assert "," not in bomb and _typed(bomb) == bomb
    assert _typed("[1152, 640]") == [1152, 640] and _typed("none") == "none" and _typed("40") == 40
    with pytest.raises(UserError) as info:
        build_dataset(f"nuscenes:{tmp_path},crop={bomb}", "test", 32, 64, with_sources=False)
    _one_line(info.value, "crop: expected WIDTHxHEIGHT")


def test_output_paths_behind_symlinks_leading_out_are_refused(tmp_path):
    """The atomic writer (and predict's move of its staged outputs) never writes through a
    symlink under the output folder that points outside it; links that stay inside are fine."""
    from physdepth.cli.commands.predict import _check_targets
    from physdepth.files.atomic import atomic_path, check_no_symlink_escape, write_json_atomic
    out, outside = tmp_path / "out", tmp_path / "elsewhere"
    (out / "inner").mkdir(parents=True)
    outside.mkdir()
    (outside / "victim.json").write_text("keep")
    (out / "metrics.json").symlink_to(outside / "victim.json")
    (out / "sub").symlink_to(outside, target_is_directory=True)
    (out / "alias").symlink_to(out / "inner", target_is_directory=True)
    with pytest.raises(UserError) as info:
        write_json_atomic(out / "metrics.json", {"a": 1})
    _one_line(info.value, "metrics.json", "symbolic link", "not followed")
    with pytest.raises(UserError) as info:
        with atomic_path(out / "sub" / "study.json", root=out) as tmp:
            tmp.write_text("{}")
    _one_line(info.value, "sub", "symbolic link", "outside --out")
    with pytest.raises(UserError) as info:
        _check_targets(out, [Path("sub/a_depth.npy")])
    _one_line(info.value, "sub", "outside --out")
    assert (outside / "victim.json").read_text() == "keep"
    assert sorted(p.name for p in outside.iterdir()) == ["victim.json"]
    check_no_symlink_escape(out, out / "alias" / "a_depth.npy")     # a link inside --out
    _check_targets(out, [Path("alias/a_depth.npy"), Path("new/b_depth.npy")])
    with atomic_path(out / "alias" / "ok.json", root=out) as tmp:
        tmp.write_text("{}")
    assert (out / "inner" / "ok.json").read_text() == "{}"
