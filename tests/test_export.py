"""ONNX export: parity with PyTorch, the ONNX Runtime predictor, metadata and the CLI.

The dynamo export takes ~20-40 s, so it runs once per module (through the CLI) on a small
random-weight model; every test reads that one file."""
from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from physdepth.checkpoint import load_model, save_weights
from physdepth.cli import main
from physdepth.config import Config
from physdepth.errors import UserError
from physdepth.export import (META_CONFIG, META_SIZE, DepthOnly, OnnxPredictor, parity,
                              synthetic_looking_image)
from physdepth.inference import Predictor, load
from physdepth.models.physdepth import PhysDepth, model_config

H, W = 64, 96


def _small_config() -> Config:
    cfg = Config()
    # timm's test_* backbones keep the graph small; the structure (ViT + PPM + decoder) is tiny's.
    cfg.model = model_config("tiny", encoder="test_vit", ppm_encoder="test_convnext", neck_dim=32,
                             decoder_channels=[8, 8, 16, 16, 32], attention_heads=2)
    cfg.data.height, cfg.data.width = H, W
    return cfg


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    """(checkpoint, onnx path, cfg, CLI stdout) of one export through `physdepth export`."""
    torch.manual_seed(0)
    tmp = tmp_path_factory.mktemp("export")
    cfg = _small_config()
    save_weights(PhysDepth(cfg.model).eval(), cfg, tmp / "run" / "model.safetensors")
    out = tmp / "model.onnx"
    import contextlib
    import io
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        code = main(["export", "--checkpoint", str(tmp / "run"), "--out", str(out),
                     "--no-optimize"])
    assert code == 0
    return tmp / "run", out, cfg, buf.getvalue()


def test_cli_writes_one_file_and_reports_parity(exported):
    _, out, _, stdout = exported
    assert out.is_file()
    # One self-contained file: no external-data side file, no temp file left behind.
    assert sorted(p.name for p in out.parent.iterdir() if p.is_file()) == ["model.onnx"]
    assert "max abs depth error" in stdout and "max relative error" in stdout
    assert f"input size {H}x{W}" in stdout and "dynamic" in stdout


def test_onnx_matches_pytorch(exported):
    ckpt, out, _, _ = exported
    model, cfg = load_model(ckpt)
    torch_pred, onnx_pred = Predictor(model, cfg), OnnxPredictor(out)
    images = torch.stack([torch.rand(3, H, W), synthetic_looking_image(H, W)])
    abs_err, rel_err = parity(torch_pred, onnx_pred, images)
    assert rel_err <= 1e-3 and abs_err < 1e-2
    # Another input size goes through the same resize as the PyTorch predictor.
    other = torch.rand(3, 3, 50, 130)
    depth = onnx_pred(other)
    assert depth.shape == (3, 1, 50, 130)
    assert parity(torch_pred, onnx_pred, other)[1] <= 1e-3


def test_dynamic_graph_handles_other_batch_and_odd_sizes(exported):
    ckpt, out, _, _ = exported
    model, _ = load_model(ckpt)
    runner = OnnxPredictor(out).runner          # the raw session: no resizing
    images = torch.rand(3, 3, 37, 70)           # not multiples of 32: exercises the padding
    got = runner(images)
    assert got.shape == (3, 1, 37, 70)
    abs_err, rel_err = parity(DepthOnly(model.eval()), runner, images)
    assert rel_err <= 1e-3
    # The wrapper's arithmetic padding equals the model's own padding.
    with torch.inference_mode():
        assert torch.allclose(DepthOnly(model)(images), model(images).depth, rtol=1e-5, atol=1e-6)


def test_load_routes_onnx_and_predict_gives_metres(exported):
    _, out, cfg, _ = exported
    predictor = load(out)
    assert isinstance(predictor, OnnxPredictor)
    rgb = (np.random.default_rng(0).random((40, 70, 3)) * 255).astype(np.uint8)
    depth = predictor.predict(rgb)
    assert depth.shape == (40, 70) and depth.dtype == np.float32
    assert cfg.model.min_depth <= depth.min() and depth.max() <= cfg.model.max_depth


def test_metadata_round_trip(exported):
    _, out, cfg, _ = exported
    predictor = OnnxPredictor(out)
    assert predictor.cfg.to_dict() == cfg.to_dict()
    assert predictor.input_size == (H, W)
    assert predictor.metric is (cfg.loss.velocity > 0)
    assert predictor.name == "run"
    import onnx
    props = {p.key: p.value for p in onnx.load(str(out)).metadata_props}
    assert json.loads(props[META_SIZE]) == [H, W]
    assert json.loads(props[META_CONFIG])["model"]["encoder"] == "test_vit"


def test_parity_measures_relative_error():
    images = torch.rand(2, 3, 8, 8)
    ref = lambda x: x[:, :1] * 10 + 1            # noqa: E731 (depth-like, >= 1)
    abs_err, rel_err = parity(ref, lambda x: ref(x) * 1.01, images)
    assert rel_err == pytest.approx(0.01, rel=1e-3)
    assert abs_err == pytest.approx(float((ref(images) * 0.01).max()), rel=1e-3)
    assert parity(ref, lambda x: ref(x) * float("nan"), images) == (float("inf"), float("inf"))


def test_bad_inputs_are_user_errors(tmp_path, capsys):
    bad = tmp_path / "bad.safetensors"
    bad.write_bytes(b"not weights")
    assert main(["export", "--checkpoint", str(bad), "--out", str(tmp_path / "m.onnx")]) == 2
    assert "bad.safetensors" in capsys.readouterr().err
    assert not (tmp_path / "m.onnx").exists()
    with pytest.raises(UserError, match="not found"):
        OnnxPredictor(tmp_path / "missing.onnx")
    (tmp_path / "junk.onnx").write_bytes(b"junk")
    with pytest.raises(UserError, match="not a readable ONNX model"):
        load(tmp_path / "junk.onnx")
    # A valid ONNX file that another program wrote (no PhysDepth metadata).
    import onnx
    from onnx import TensorProto, helper
    graph = helper.make_graph([helper.make_node("Identity", ["images"], ["depth"])], "g",
                              [helper.make_tensor_value_info("images", TensorProto.FLOAT, [1])],
                              [helper.make_tensor_value_info("depth", TensorProto.FLOAT, [1])])
    onnx.save(helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)]),
              str(tmp_path / "other.onnx"))
    with pytest.raises(UserError, match="not a PhysDepth ONNX export"):
        OnnxPredictor(tmp_path / "other.onnx")
