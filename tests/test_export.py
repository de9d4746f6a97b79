"""ONNX export: parity with PyTorch, the ONNX Runtime predictor, metadata and the CLI; the int8
file (`--quantize int8`) and the OpenVINO runtime (skipped when OpenVINO is not installed).

The dynamo export takes ~20-40 s, so it runs once per module (through the CLI) on a small model
trained for a few steps (so its depth varies across the image and an error bound in per cent
means something); every test reads that one file, and the int8 tests one int8 file made from it."""
from __future__ import annotations

import gc
import json

import numpy as np
import pytest
import torch

from physdepth.models.checkpoint import load_model, save_weights
from physdepth.cli import main
from physdepth.config import Config
from physdepth.errors import UserError
from physdepth.export.onnx import DepthOnly, parity, synthetic_looking_image
from physdepth.runtime.onnxruntime import META_CONFIG, META_SIZE, OnnxPredictor
from physdepth.runtime.pytorch import Predictor
from physdepth.runtime.load import load
from physdepth.models.physdepth import PhysDepth, model_config
from physdepth.export.quantize import INT8_MAX_MEDIAN_REL, DepthError, synthetic_frames
from physdepth.runtime.onnxruntime import META_QUANT
from physdepth.signals import alternate_stack, is_mapped

H, W = 64, 96
pytestmark = pytest.mark.usefixtures("one_thread")   # tests/conftest.py


def _small_config() -> Config:
    cfg = Config()
    # timm's test_* backbones keep the graph small; the structure (ResNet + ConvNeXt PPM + neck,
    # attention, decoder) is tiny's.
    cfg.model = model_config("tiny", encoder="test_resnet", ppm_encoder="test_convnext", neck_dim=32,
                             decoder_channels=[8, 8, 16, 16, 32], attention_heads=2)
    cfg.data.height, cfg.data.width = H, W
    return cfg


def _briefly_trained(cfg: Config, steps: int = 30) -> PhysDepth:
    """A PhysDepth fitted for a few Adam steps to the ground-truth depth of four synthetic frames
    (log-depth L1). Untrained, the heads predict ~10 m everywhere, so any runtime would match
    it to a fraction of a per cent; trained, the depth spans metres to tens of metres."""
    from physdepth.data.synth.dataset import render_sequence
    torch.manual_seed(0)
    model = PhysDepth(cfg.model).train()
    clips = [render_sequence(c, 1, H, W, seed=3, split="train", index=i)
             for i, c in enumerate(["day", "night", "fog", "day"])]
    images = torch.from_numpy(np.stack([c.rgb[0] for c in clips])).permute(0, 3, 1, 2)
    gt = torch.from_numpy(np.stack([c.depth[0] for c in clips]))[:, None]
    valid = gt > 0                                  # 0 = sky, no ground truth
    params = [p for n, p in model.named_parameters() if not n.startswith("pose_net")]
    opt = torch.optim.Adam(params, lr=3e-3)
    for _ in range(steps):
        depth = model(images).depth
        loss = (depth[valid].log() - gt[valid].log()).abs().mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    return model.eval()


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    """(checkpoint, onnx path, cfg, CLI stdout) of one export through `physdepth export`."""
    tmp = tmp_path_factory.mktemp("export")
    cfg = _small_config()
    save_weights(_briefly_trained(cfg), cfg, tmp / "run" / "model.safetensors")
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
    assert json.loads(props[META_CONFIG])["model"]["encoder"] == "test_resnet"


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


# ----------------------------------------------------------------------------- int8 (--quantize)
def _cli(argv: list[str]) -> tuple[int, str, str]:
    import contextlib
    import io
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = main(argv)
    return code, out.getvalue(), err.getvalue()


@pytest.fixture(scope="module")
def quantized(exported):
    """(int8 path, CLI stdout): the module's fp32 export quantized through the CLI."""
    _, out, _, _ = exported
    q = out.with_name("model-int8.onnx")
    code, stdout, err = _cli(["export", "--checkpoint", str(out), "--out", str(q),
                              "--quantize", "int8", "--calibration-frames", "4"])
    assert code == 0, err
    return q, stdout


def _held_out_frames() -> torch.Tensor:
    """Synthetic frames that neither calibration (val, seed 11) nor the export's own check
    (test, seed 12) saw."""
    return torch.from_numpy(synthetic_frames(H, W, 4, "test", 21, ("night", "day", "fog", "rain")))


def test_int8_depth_error_bound_against_pytorch_fp32(exported, quantized):
    ckpt, out, _, _ = exported
    q, stdout = quantized
    assert "median" in stdout and "limit: median 2 %" in stdout
    images = _held_out_frames()
    ref = load(ckpt)(images).numpy()
    got = load(q)(images).numpy()
    error = DepthError.measure(ref, got)
    assert error.median <= INT8_MAX_MEDIAN_REL, error
    # The bound means something: a constant depth (the median) would miss by far more, and the
    # int8 depth is not the fp32 one (something was quantized).
    assert error.spread >= 5 * INT8_MAX_MEDIAN_REL, error
    assert error.median > 1e-5, error
    import onnx
    graph = onnx.load(str(q)).graph
    ops = {n.op_type for n in graph.node}
    assert {"QuantizeLinear", "DequantizeLinear"} <= ops
    int8_weights = [t for t in graph.initializer if t.data_type == onnx.TensorProto.INT8]
    assert int8_weights and q.stat().st_size < out.stat().st_size


def test_int8_file_keeps_metadata_and_loads_like_fp32(exported, quantized):
    _, out, cfg, _ = exported
    q, _ = quantized
    fp32, int8 = load(out), load(q)
    assert isinstance(int8, OnnxPredictor)
    assert int8.cfg.to_dict() == fp32.cfg.to_dict() == cfg.to_dict()
    assert (int8.input_size, int8.metric, int8.name, int8.dynamic) == \
        (fp32.input_size, fp32.metric, fp32.name, fp32.dynamic)
    assert fp32.precision == "fp32" and int8.precision == "int8"
    assert int8.quantization["mode"] == "int8"
    assert int8.quantization["median_rel"] <= INT8_MAX_MEDIAN_REL
    import onnx
    props = {p.key: p.value for p in onnx.load(str(q)).metadata_props}
    assert json.loads(props[META_QUANT])["calibration_frames"] == 4
    # Any size and batch, like the fp32 file (the graph stays dynamic).
    depth = int8(torch.rand(3, 3, 50, 130))
    assert depth.shape == (3, 1, 50, 130) and torch.isfinite(depth).all()


def test_int8_refusals(exported, quantized, tmp_path):
    ckpt, out, _, _ = exported
    q, _ = quantized
    code, _, err = _cli(["export", "--checkpoint", str(q), "--out", str(tmp_path / "again.onnx"),
                         "--quantize", "int8"])
    assert code == 2 and "already quantized" in err and "Traceback" not in err
    code, _, err = _cli(["export", "--checkpoint", str(out), "--out", str(tmp_path / "x.onnx")])
    assert code == 2 and "--quantize int8" in err
    code, _, err = _cli(["export", "--checkpoint", str(out), "--out", str(out), "--quantize", "int8"])
    assert code == 2 and "overwrite" in err
    code, _, err = _cli(["export", "--checkpoint", str(out), "--out", str(tmp_path / "y.onnx"),
                         "--quantize", "int8", "--height", "32"])
    assert code == 2 and "--height" in err
    code, _, err = _cli(["export", "--checkpoint", str(ckpt), "--out", str(tmp_path / "z.onnx"),
                         "--quantize", "int8", "--calibration-frames", "0"])
    assert code == 2 and "--calibration-frames" in err
    assert not list(tmp_path.iterdir())
    with pytest.raises(UserError, match="precision"):
        load(q, precision="bf16")


def test_onnx_runtime_session_uses_full_graph_optimisation(exported):
    import onnxruntime as ort
    session = OnnxPredictor(exported[1]).runner.session
    level = session.get_session_options().graph_optimization_level
    assert level == ort.GraphOptimizationLevel.ORT_ENABLE_ALL


# ----------------------------------------------------------------------------- OpenVINO runtime
# (median, max) relative depth error of OpenVINO fp32 against PyTorch: measured 1e-7 / 1e-6 on
# this model and 8e-7 / 1.8e-5 on the day-pretrained tiny at 192x640 (a ViT encoder measured
# 3e-4 / 4.9e-3: OpenVINO's attention / GELU kernels are less exact than ONNX Runtime's).
OV_FP32_BOUND = (1e-4, 1e-3)

def test_runtime_option_values(exported, monkeypatch):
    ckpt, out, _, _ = exported
    with pytest.raises(UserError, match="export the checkpoint first"):
        load(ckpt, runtime="openvino")
    with pytest.raises(UserError, match="not torch"):
        load(out, runtime="torch")
    with pytest.raises(UserError, match="runtime 'tvm'"):
        load(out, runtime="tvm")
    assert load(ckpt, runtime="torch").runtime == "torch"
    assert load(out, runtime="onnxruntime").runtime == "onnxruntime"
    import sys
    monkeypatch.setitem(sys.modules, "openvino", None)     # as if it were not installed
    with pytest.raises(UserError, match="OpenVINO is not installed"):
        load(out, runtime="openvino")


def test_openvino_matches_pytorch(exported, quantized):
    pytest.importorskip("openvino")
    from physdepth.runtime.openvino import OpenVinoPredictor
    ckpt, out, cfg, _ = exported
    stack_before = alternate_stack()
    torch_pred = load(ckpt)
    ov_pred = load(out, runtime="openvino")
    assert isinstance(ov_pred, OpenVinoPredictor) and ov_pred.runtime == "openvino"
    assert (ov_pred.input_size, ov_pred.name, ov_pred.precision) == ((H, W), "run", "fp32")
    assert ov_pred.cfg.to_dict() == cfg.to_dict()
    images = _held_out_frames()
    error = DepthError.measure(torch_pred(images).numpy(), ov_pred(images).numpy())
    assert error.median <= OV_FP32_BOUND[0] and error.max <= OV_FP32_BOUND[1], error
    other = torch.rand(3, 3, 50, 130)                   # another size and batch: resized
    assert ov_pred(other).shape == (3, 1, 50, 130)
    assert parity(torch_pred, ov_pred, other)[1] <= OV_FP32_BOUND[1]
    assert ov_pred.predict(np.zeros((30, 40, 3), np.uint8)).shape == (30, 40)
    # The int8 file runs in OpenVINO too, within the same bound.
    ov_int8 = load(quantized[0], runtime="openvino")
    assert ov_int8.precision == "int8"
    error = DepthError.measure(torch_pred(images).numpy(), ov_int8(images).numpy())
    assert error.median <= INT8_MAX_MEDIAN_REL, error
    with pytest.raises(UserError, match="CPU"):
        OpenVinoPredictor(out, device="cuda")
    # Two OpenVINO models released in the order they were made leave this thread's alternate
    # signal stack as it was (unkept, OpenVINO leaves an unmapped one: tests/test_signals.py).
    del ov_pred, ov_int8
    gc.collect()
    assert alternate_stack() == stack_before and is_mapped(stack_before[0])


def test_predict_cli_runs_openvino(exported, tmp_path):
    pytest.importorskip("openvino")
    from PIL import Image
    _, out, _, _ = exported
    img = tmp_path / "a.png"
    Image.fromarray((np.random.default_rng(0).random((40, 70, 3)) * 255).astype(np.uint8)).save(img)
    code, stdout, err = _cli(["predict", "--checkpoint", str(out), str(img), "--out",
                              str(tmp_path / "o"), "--runtime", "openvino"])
    assert code == 0, err
    assert "openvino" in stdout
    depth = np.load(tmp_path / "o" / "a_depth.npy")
    np.testing.assert_allclose(depth, load(out).predict(np.asarray(Image.open(img))), rtol=1e-3)
