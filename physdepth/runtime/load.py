"""One obvious inference call: `physdepth.load(path).predict(image)`, whatever the file.

    predictor = physdepth.load("runs/physdepth", device="auto", precision="bf16")

A run directory or a `.safetensors` / `.ckpt` file runs with PyTorch (physdepth.runtime.pytorch);
an exported .onnx file (fp32 or int8) with ONNX Runtime or, with ``runtime="openvino"``, OpenVINO.
"""
from __future__ import annotations

from pathlib import Path

from physdepth.errors import UserError
from physdepth.models.checkpoint import load_model
from physdepth.models import zoo
from physdepth.models.reparam import fold_reparameterizable
from physdepth.runtime.base import PredictorBase
from physdepth.runtime.onnxruntime import OnnxPredictor
from physdepth.runtime.openvino import OpenVinoPredictor
from physdepth.runtime.pytorch import Predictor, check_precision, resolve_device

RUNTIMES = ("auto", "torch", "onnxruntime", "openvino")


def check_runtime(runtime: str | None, path: Path) -> str:
    """``auto`` / None → ``torch`` for checkpoints, ``onnxruntime`` for .onnx files; an ONNX
    runtime asked for a checkpoint is refused (export it first)."""
    onnx_file = path.suffix == ".onnx"
    name = str(runtime or "auto").strip().lower()
    if name not in RUNTIMES:
        raise UserError(f"runtime {runtime!r}: expected one of {', '.join(RUNTIMES)}")
    if name == "auto":
        return "onnxruntime" if onnx_file else "torch"
    if onnx_file and name == "torch":
        raise UserError(f"{path}: an ONNX file runs with runtime onnxruntime or openvino, not torch")
    if not onnx_file and name != "torch":
        raise UserError(f"{path}: runtime {name} runs exported .onnx files; export the checkpoint "
                        "first (physdepth export --checkpoint ... --out model.onnx)")
    return name


def load(path: str | Path, device: str = "cpu", precision: str = "fp32",
         runtime: str | None = None) -> PredictorBase:
    """Load a trained model from a run directory, a `.safetensors` / `.ckpt` file, an
    exported `.onnx` file (fp32 or int8, run with ONNX Runtime or OpenVINO), or the name of a
    model shipped with the package (``physdepth-lite-synth``: docs/model_card.md).

    device: ``cpu`` (default), ``cuda`` / ``cuda:N`` or ``auto``; precision: ``fp32``, ``bf16``
    or ``fp16`` (autocast; PyTorch checkpoints only: an ONNX file runs at the precision it was
    exported with, ``predictor.precision`` says which). runtime: ``auto`` (default: PyTorch for
    checkpoints, ONNX Runtime for .onnx), ``onnxruntime`` or ``openvino`` (.onnx files, CPU;
    needs the ``openvino`` extra)."""
    shipped = zoo.model_file(str(path))   # a shipped model's name, e.g. physdepth-lite-synth
    label = str(path) if shipped is not None else None
    path = Path(shipped or path)
    runtime = check_runtime(runtime, path)
    if runtime == "openvino" and str(device).strip().lower() == "auto":
        device = "cpu"    # OpenVINO runs on the CPU here: auto must not pick a visible GPU
    device = resolve_device(device)
    precision = check_precision(precision)
    if path.suffix == ".onnx":
        if precision != "fp32":
            raise UserError(f"{path}: ONNX models run at the precision they were exported with "
                            f"(precision {precision} is autocast for PyTorch checkpoints; for int8 "
                            "use physdepth export --quantize int8)")
        if runtime == "openvino":
            return OpenVinoPredictor(path, device=device)
        return OnnxPredictor(path, device=device)
    model, cfg = load_model(path)
    model = fold_reparameterizable(model)      # RepViT / FastViT / MobileOne: one conv per block
    name = path.parent.name if path.name in ("model.safetensors", "last.ckpt") else path.stem
    if path.is_dir():
        name = path.name
    return Predictor(model, cfg, name=label or name, device=device, precision=precision)
