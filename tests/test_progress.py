"""Every long command shows progress and ends by naming what it wrote; bf16 on a CPU without
native bf16 warns.

Each command runs through the CLI's ``main`` in-process. What would train is replaced by a stub
that saves an UNTRAINED tiny model with ``physdepth.models.checkpoint.save_weights`` (train's ``fit``,
pretrain's ``pretrain``, ablate's per-row training and data rendering), and export's exporter by
one that returns a real report: the command layer around it — its progress bar and its closing
lines — runs as it does for real. evaluate, study and predict run for real on the tiny model at
32x64. Bars go to stderr (tqdm); predict's bars show only on a terminal, so its stderr is a fake
terminal here.
"""
from __future__ import annotations

import contextlib
import io
import json
import logging
from pathlib import Path

import numpy as np
import pytest
import torch

import physdepth.training.module as train_mod
from physdepth.models.checkpoint import save_weights
from physdepth.cli import main
from physdepth.config import Config, apply_overrides
from physdepth.models.physdepth import PhysDepth

pytestmark = pytest.mark.usefixtures("one_thread")   # tests/conftest.py

H, W = 32, 64
# The tiny preset's structure on timm's test backbones and the short pose net (as in
# tests/test_config_fields.py): milliseconds a forward pass.
SMALL = ["model.encoder=test_resnet", "model.ppm_encoder=test_convnext", "model.neck_dim=32",
         "model.decoder_channels=[8,8,16,16,32]", "model.attention_heads=2",
         "model.pose_variant=short", f"data.height={H}", f"data.width={W}"]


def small_config(*overrides: str) -> Config:
    return apply_overrides(Config(), [*SMALL, *overrides])


def save_untrained(cfg: Config, path: Path) -> Path:
    torch.manual_seed(0)
    save_weights(PhysDepth(cfg.model).eval(), cfg, path, extra={"global_step": "0"})
    return path


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory) -> Path:
    return save_untrained(small_config(), tmp_path_factory.mktemp("ckpt") / "model.safetensors")


class _Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


def cli(*argv: str, tty: bool = False) -> tuple[int, list[str], str]:
    """(exit code, stdout lines, stderr) of `physdepth ARGV...`."""
    out, err = io.StringIO(), (_Terminal() if tty else io.StringIO())
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = main(list(argv))
    assert code == 0, err.getvalue()
    return code, out.getvalue().strip().splitlines(), err.getvalue()


def test_train_names_the_weights_then_the_metrics_and_predictions(tmp_path, monkeypatch) -> None:
    def fit(cfg, run_dir, resume=False, progress=True):      # an untrained model, no steps
        trainer = train_mod.make_trainer(cfg, Path(run_dir), progress)
        assert progress and trainer.progress_bar_callback is not None   # Lightning's bar
        return save_untrained(cfg, Path(run_dir) / "model.safetensors")
    monkeypatch.setattr(train_mod, "fit", fit)
    run = tmp_path / "run"
    _, lines, err = cli("train", "--out", str(run), "--max-steps", "1", *SMALL,
                        "data.test_samples=2", "train.predictions_to_write=1")
    assert f"weights: {run / 'model.safetensors'}" in lines
    assert lines[-1].startswith(f"metrics: {run / 'metrics.json'}  predictions: {run / 'predictions'}/")
    assert (run / "metrics.json").is_file() and len(list((run / "predictions").glob("*.png"))) == 1
    assert "evaluate" in err and "2/2" in err                   # the test split's bar


def test_evaluate_and_study_end_with_the_files_they_wrote(checkpoint, tmp_path) -> None:
    result = tmp_path / "eval.json"
    _, lines, err = cli("evaluate", "--checkpoint", str(checkpoint), "--data", "synth:night",
                        "--max-images", "2", "--height", str(H), "--width", str(W),
                        "--json", str(result))
    assert lines[-1] == f"wrote {result}" and json.loads(result.read_text())["d_r"]
    name = checkpoint.parent.name                               # the depth's bar, then d_R's
    assert f"evaluate {name}: 100%" in err and f"evaluate {name} d_R: 100%" in err
    study = tmp_path / "study"
    _, lines, err = cli("study", "--checkpoint", str(checkpoint), "--data", "synth:night",
                        "--max-images", "1", "--height", str(H), "--width", str(W),
                        "--betas", "0,0.05", "--out", str(study))
    assert lines[-1] == f"wrote {study / 'study.json'} and {study / 'study.png'}"
    assert "attenuation study" in err and (study / "study.png").is_file()


def test_predict_images_and_video_show_bars_and_name_their_outputs(checkpoint, tmp_path) -> None:
    import cv2
    from PIL import Image
    rng = np.random.default_rng(0)
    images = []
    for i in range(2):                  # named one by one, as a shell glob names them
        images.append(tmp_path / f"img{i}.png")
        Image.fromarray(rng.integers(0, 255, (H, W, 3), dtype=np.uint8)).save(images[-1])
    clip = tmp_path / "clip.mp4"
    writer = cv2.VideoWriter(str(clip), cv2.VideoWriter_fourcc(*"mp4v"), 10.0, (W, H))
    for i in range(3):
        writer.write(rng.integers(0, 255, (H, W, 3), dtype=np.uint8))
    writer.release()
    out = tmp_path / "out"
    _, lines, err = cli("predict", "--checkpoint", str(checkpoint), *map(str, images), str(clip),
                        "--out", str(out), tty=True)
    assert "images: 100%" in err and "2/2" in err               # the images' shared bar
    assert "clip.mp4: 100%" in err and "3/3" in err              # the video's
    assert any(line.startswith(f"wrote 5 frame(s) to {out}/") for line in lines)
    assert lines[-1] == f"wrote {out / 'clip_depth.mp4'} (3 frames, side-by-side)"
    assert (out / "clip_depth.mp4").is_file() and (out / "img0_depth.npy").is_file()


def test_export_quantize_shows_elapsed_time_and_names_the_file(checkpoint, tmp_path, monkeypatch) -> None:
    """The exporter stands in: tracing, exporting, calibrating take a minute (test_export.py
    runs them); the command's elapsed-time line and closing lines are what is checked."""
    import physdepth.export.onnx as export_mod
    from physdepth.export.quantize import DepthError, QuantizeReport
    target = tmp_path / "model-int8.onnx"

    def export_onnx(checkpoint_or_model, out_path, *args, **kwargs):
        assert kwargs["quantize"] == "int8"
        Path(out_path).write_bytes(b"onnx")
        quant = QuantizeReport(Path(out_path), "int8", "the fp32 PyTorch model",
                               DepthError(0.004, 0.02, 0.05, 0.3), 8, 4, 12, 1.0, 4)
        return export_mod.ExportReport(Path(out_path), H, W, True, 18, 1e-4, 1e-5, [], 2.0, 4,
                                       quantization=quant, fp32_size_bytes=8)
    monkeypatch.setattr(export_mod, "export_onnx", export_onnx)
    _, lines, err = cli("export", "--checkpoint", str(checkpoint), "--out", str(target),
                        "--quantize", "int8")
    assert f"exporting {checkpoint} to model-int8.onnx (trace, ONNX export, parity check, int8 " \
           "calibration): 00:0" in err
    assert any(line.startswith(f"quantized {target} (int8") for line in lines)
    assert lines[-1].startswith(f"use it like a checkpoint: physdepth predict --checkpoint {target} ")


def test_pretrain_names_its_weight_files(tmp_path, monkeypatch) -> None:
    import physdepth.training.pretrain as pretrain_mod
    from physdepth.files.atomic import write_json_atomic
    files = {"encoder_weights": "encoder.safetensors", "decoder_weights": "decoder.safetensors",
             "ppm_weights": "ppm.safetensors"}

    def pretrain(out, cfg, budget, progress=True):
        assert progress                                          # its tqdm bar is on
        summary = {"files": files, "wall_seconds": 1.0, "cpu_seconds": 1.0,
                   "day_val_abs_rel_before": {"base": 0.5, "ppm": 0.6},
                   "day_val_abs_rel_after": {"base": 0.4, "ppm": 0.5}}
        write_json_atomic(Path(out) / "pretrain.json", summary)
        return summary
    monkeypatch.setattr(pretrain_mod, "pretrain", pretrain)
    out = tmp_path / "start"
    _, lines, _ = cli("pretrain", "--out", str(out), "--steps", "1")
    assert lines[-1] == (f"wrote encoder.safetensors, decoder.safetensors, ppm.safetensors and "
                         f"pretrain.json to {out}/")


def test_ablate_counts_its_runs_and_names_what_it_wrote(tmp_path, monkeypatch) -> None:
    import physdepth.experiments.ablation as ablate_mod
    metrics = {"abs_rel": 0.3, "sq_rel": 2.0, "rmse": 6.0, "a1": 0.5}
    monkeypatch.setattr(ablate_mod, "prepare_data", lambda out, condition, budget: out / condition)
    monkeypatch.setattr(ablate_mod, "constant_reference", lambda root, budget: dict(metrics))
    monkeypatch.setattr(ablate_mod, "dcp_reference", lambda root, budget: dict(metrics))

    def run_row(row, seed, root, run_dir, budget, threads):   # a finished training's result
        return {"row": row.key, "table": row.table, "label": row.label, "condition": row.condition,
                "seed": seed, "train_seconds": 1.0, "val": dict(metrics), "test": dict(metrics),
                "study": {"score": 0.1}}
    monkeypatch.setattr(ablate_mod, "run_row", run_row)
    out = tmp_path / "abl"
    _, lines, err = cli("ablate", "--out", str(out), "--rows", "night:main:base,night:main:+PPM",
                        "--steps", "1")
    assert "  done night:main:base seed 0: test abs_rel 0.3000 (0 s)" in lines
    assert "ablation: 100%" in err and "2/2" in err
    assert lines[-1] == f"wrote {out / 'ablation.json'} and 2 finished run(s) under {out / 'runs'}/"


def test_bf16_on_a_cpu_without_native_bf16_warns_once(monkeypatch, caplog, tmp_path) -> None:
    monkeypatch.setattr(train_mod, "_BF16_WARNED", False)
    monkeypatch.setattr(train_mod, "cpu_has_native_bf16", lambda: False)
    caplog.set_level(logging.WARNING, logger="physdepth.training.module")
    cfg = small_config("train.precision=bf16-mixed", "train.accelerator=cpu")
    train_mod.make_trainer(cfg, tmp_path)
    train_mod.make_trainer(cfg, tmp_path)
    warned = [r.getMessage() for r in caplog.records if "native bf16" in r.getMessage()]
    assert len(warned) == 1 and "train.precision=bf16-mixed" in warned[0] and "9.5x" in warned[0]
    monkeypatch.setattr(train_mod, "_BF16_WARNED", False)
    assert not train_mod.warn_if_slow_bf16("32-true", "cpu")
    assert not train_mod.warn_if_slow_bf16("bf16-true", "gpu")
    monkeypatch.setattr(train_mod, "cpu_has_native_bf16", lambda: True)
    assert not train_mod.warn_if_slow_bf16("bf16-true", "cpu")
    monkeypatch.setattr(train_mod, "cpu_has_native_bf16", lambda: False)
    assert train_mod.warn_if_slow_bf16("bf16-true", "cpu")


def test_native_bf16_is_what_torch_reports(monkeypatch) -> None:
    monkeypatch.setattr(torch.cpu, "_is_avx512_bf16_supported", lambda: True, raising=False)
    assert train_mod.cpu_has_native_bf16()
    monkeypatch.setattr(torch.cpu, "_is_avx512_bf16_supported", lambda: False, raising=False)
    monkeypatch.setattr(torch.cpu, "_is_amx_tile_supported", lambda: True, raising=False)
    assert train_mod.cpu_has_native_bf16()
