"""Running a `physdepth export` file with ONNX Runtime: ``physdepth.load("model.onnx")``.

The file's ``metadata_props`` hold the physdepth config, the input size, the metric flag and, for
an int8 file, the quantization record (written by physdepth.export); this module reads them back.
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import torch

from physdepth.config import Config, ConfigError, config_from_dict
from physdepth.constants import CONFIG_KEY
from physdepth.errors import UserError
from physdepth.runtime.base import PredictorBase, run_at_size, run_in_batches

META_CONFIG = CONFIG_KEY
META_SIZE = "physdepth_input_size"
META_METRIC = "physdepth_metric"
META_NAME = "physdepth_name"
META_DYNAMIC = "physdepth_dynamic"
META_QUANT = "physdepth_quantization"
INPUT_NAME, OUTPUT_NAME = "images", "depth"


class SessionRunner:
    """An ONNX Runtime session as a torch callable (B,3,H,W) → (B,1,H,W), at the given size.

    A static graph takes a fixed batch: larger batches run in chunks, the last one padded."""

    def __init__(self, path: Path, threads: int | None = None,
                 providers: list[str] | None = None):
        import onnxruntime as ort
        options = ort.SessionOptions()
        # ORT_ENABLE_ALL is ONNX Runtime's default; set here so the fusions that an int8 (QDQ)
        # graph needs to run as QLinearConv cannot be lost to a changed default.
        options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        if threads:
            options.intra_op_num_threads = int(threads)
            options.inter_op_num_threads = 1
        options.log_severity_level = 3
        try:
            self.session = ort.InferenceSession(str(path), sess_options=options,
                                                providers=providers or ort.get_available_providers())
        except Exception as exc:  # noqa: BLE001 (onnxruntime raises its own exception types)
            raise UserError(f"{path}: not a readable ONNX model "
                            f"({str(exc).strip().splitlines()[0][:160]})") from None
        shape = self.session.get_inputs()[0].shape
        self.fixed_batch = shape[0] if isinstance(shape[0], int) else None

    def __call__(self, images: torch.Tensor) -> torch.Tensor:
        x = images.detach().to("cpu", torch.float32).contiguous().numpy()
        run = lambda batch: self.session.run(None, {INPUT_NAME: batch})[0]  # noqa: E731
        return torch.from_numpy(run_in_batches(run, x, self.fixed_batch))


@dataclass
class ExportMetadata:
    """What `physdepth export` stores in a file's metadata_props, parsed."""

    cfg: Config
    input_size: tuple[int, int]
    metric: bool
    dynamic: bool
    name: str
    quantization: dict | None     # the int8 file's record (mode, measured error), None for fp32

    @property
    def precision(self) -> str:
        return str(self.quantization.get("mode", "int8")) if self.quantization else "fp32"


def read_metadata(path: Path, meta: dict[str, str]) -> ExportMetadata:
    """Parse a file's PhysDepth metadata; UserError (naming ``path``) when absent or broken."""
    if META_CONFIG not in meta or META_SIZE not in meta:
        raise UserError(f"{path}: not a PhysDepth ONNX export (no {META_CONFIG} / {META_SIZE} "
                        "in its metadata; export with `physdepth export`)")
    try:
        cfg = config_from_dict(json.loads(meta[META_CONFIG]), where=f"{path} (config)")
        h, w = json.loads(meta[META_SIZE])
        quant = json.loads(meta[META_QUANT]) if META_QUANT in meta else None
        return ExportMetadata(cfg, (int(h), int(w)), bool(json.loads(meta.get(META_METRIC, "false"))),
                              bool(json.loads(meta.get(META_DYNAMIC, "false"))),
                              meta.get(META_NAME) or path.stem,
                              quant if isinstance(quant, dict) or quant is None else {"mode": "int8"})
    except RecursionError:  # json.loads of "[[[[..." nested 100 000 deep
        raise UserError(f"{path}: unreadable PhysDepth metadata (nested too deeply)") from None
    except (ConfigError, ValueError, TypeError, OverflowError) as exc:  # OverflowError: int(Infinity)
        raise UserError(f"{path}: unreadable PhysDepth metadata ({exc})") from None


class OnnxPredictor(PredictorBase):
    """An exported PhysDepth model run with ONNX Runtime, with the Predictor interface.

    ``predictor(images (B,3,H,W) in [0,1]) -> depth (B,1,H,W)`` metres (torch, CPU);
    ``predictor.predict(image)`` → (H, W) float32 for numpy / PIL / tensor images.
    Inputs are resized to ``input_size`` (the export size) and depth is resized back, as
    `physdepth.runtime.pytorch.Predictor` does.
    """

    def __init__(self, path: str | Path, threads: int | None = None,
                 providers: list[str] | None = None, device: str = "cpu"):
        path = Path(path)
        if not path.is_file():
            raise UserError(f"{path}: ONNX model not found")
        self.path = path
        if providers is None and str(device).startswith("cuda"):
            import onnxruntime as ort
            if "CUDAExecutionProvider" not in ort.get_available_providers():
                raise UserError(f"{path}: device {device}: this onnxruntime has no CUDA provider "
                                "(install onnxruntime-gpu, or use --device cpu)")
            providers = ["CUDAExecutionProvider", "CPUExecutionProvider"]
        elif providers is None:
            providers = ["CPUExecutionProvider"]
        self.runner = SessionRunner(path, threads or torch.get_num_threads(), providers)
        meta = read_metadata(path, self.runner.session.get_modelmeta().custom_metadata_map)
        self.cfg, self.input_size, self.metric = meta.cfg, meta.input_size, meta.metric
        self.dynamic, self.name, self.quantization = meta.dynamic, meta.name, meta.quantization
        self.device = "cuda" if "CUDAExecutionProvider" in providers else "cpu"
        self.precision = meta.precision     # "int8" for a quantized file
        self.runtime = "onnxruntime"

    def __call__(self, images: torch.Tensor) -> torch.Tensor:
        return run_at_size(self.runner, images.to("cpu", torch.float32), self.input_size).float()
