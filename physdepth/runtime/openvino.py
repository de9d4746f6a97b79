"""A `physdepth export` file run with OpenVINO: ``physdepth.load("model.onnx", runtime="openvino")``.

The .onnx file is the one artefact (fp32 or int8, with its PhysDepth metadata); OpenVINO reads it
directly, so there is no second export format. The optional extra ``physdepth[openvino]``
installs OpenVINO (wheel ~60 MB, ~180 MB installed).

Settings, and why:
* the graph's height and width are fixed to the export size (every input is resized to it, as
  with ONNX Runtime), the batch stays dynamic when the export's is: OpenVINO then plans static
  spatial shapes;
* ``INFERENCE_PRECISION_HINT=f32``: on CPUs with AMX / avx512_bf16 OpenVINO's default is bf16,
  which would change the depth without the user asking; an int8 file keeps its int8 parts;
* ``PERFORMANCE_HINT=LATENCY``, one stream, ``threads`` inference threads.
Only ``Core.read_model`` and ``compile_model`` are used (no conversion tool, no telemetry).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from physdepth.errors import UserError
from physdepth.runtime.base import PredictorBase, run_at_size, run_in_batches
from physdepth.runtime.onnxruntime import read_metadata
from physdepth.signals import keep_alternate_signal_stack


def _openvino():
    try:
        import openvino
    except ImportError:
        raise UserError("runtime openvino: OpenVINO is not installed "
                        "(pip install 'physdepth[openvino]' or pip install openvino)") from None
    return openvino


def _metadata(path: Path) -> dict[str, str]:
    """The file's metadata_props, read without OpenVINO (whose ONNX reader does not expose them)."""
    import onnx
    try:
        model = onnx.load(str(path), load_external_data=False)
    except Exception as exc:  # noqa: BLE001 (protobuf raises its own types)
        raise UserError(f"{path}: not a readable ONNX model "
                        f"({str(exc).strip().splitlines()[0][:160]})") from None
    return {p.key: p.value for p in model.metadata_props}


class OpenVinoPredictor(PredictorBase):
    """An exported PhysDepth model run with OpenVINO on the CPU, with the Predictor interface.

    ``predictor(images (B,3,H,W) in [0,1]) -> depth (B,1,H,W)`` metres (torch, CPU), images
    resized to ``input_size`` and depth back, as `physdepth.runtime.onnxruntime.OnnxPredictor` does.
    """

    def __init__(self, path: str | Path, threads: int | None = None, device: str = "cpu"):
        path = Path(path)
        if not path.is_file():
            raise UserError(f"{path}: ONNX model not found")
        if not str(device).startswith("cpu"):
            raise UserError(f"{path}: runtime openvino runs on the CPU here (device {device}); "
                            "use --device cpu, or the onnxruntime runtime for CUDA")
        ov = _openvino()
        meta = read_metadata(path, _metadata(path))
        self.path = path
        self.cfg, self.input_size, self.metric = meta.cfg, meta.input_size, meta.metric
        self.dynamic, self.name, self.quantization = meta.dynamic, meta.name, meta.quantization
        self.precision, self.device, self.runtime = meta.precision, "cpu", "openvino"
        core = ov.Core()
        try:
            model = core.read_model(str(path))
        except Exception as exc:  # noqa: BLE001 (OpenVINO raises RuntimeError subclasses)
            raise UserError(f"{path}: OpenVINO cannot read it "
                            f"({str(exc).strip().splitlines()[0][:160]})") from None
        shape = model.input(0).get_partial_shape()
        self.fixed_batch = shape[0].get_length() if shape[0].is_static else None
        h, w = self.input_size
        model.reshape({model.input(0): ov.PartialShape([self.fixed_batch or -1, 3, h, w])})
        self.threads = int(threads or torch.get_num_threads())
        config = {"INFERENCE_PRECISION_HINT": "f32", "PERFORMANCE_HINT": "LATENCY",
                  "NUM_STREAMS": 1, "INFERENCE_NUM_THREADS": self.threads}
        # OpenVINO's CPU plugin swaps the thread's alternate signal stack when it compiles and
        # when its objects go away, and can leave an unmapped one behind: the next signal then
        # kills the process (physdepth/signals.py). Both steps keep the stack the thread had.
        with keep_alternate_signal_stack():
            self._core = core
            self.compiled = core.compile_model(model, "CPU", config)
            self.request = self.compiled.create_infer_request()

    def close(self) -> None:
        """Release the OpenVINO objects now (also done when the predictor is garbage-collected),
        leaving the thread's alternate signal stack as it was."""
        with keep_alternate_signal_stack():
            for name in ("request", "compiled", "_core"):
                self.__dict__.pop(name, None)

    def __del__(self) -> None:
        if "compiled" in self.__dict__ and keep_alternate_signal_stack is not None:
            self.close()

    def _run(self, images: torch.Tensor) -> torch.Tensor:
        """The network at the export size: (B,3,h,w) -> (B,1,h,w); a fixed-batch graph runs in
        chunks, the last one padded."""
        x = images.detach().to("cpu", torch.float32).contiguous().numpy()

        def run(batch: np.ndarray) -> np.ndarray:   # a copy: the request reuses its buffer
            return np.array(self.request.infer({0: batch})[self.compiled.output(0)], dtype=np.float32)
        return torch.from_numpy(run_in_batches(run, x, self.fixed_batch))

    def __call__(self, images: torch.Tensor) -> torch.Tensor:
        return run_at_size(self._run, images.to("cpu", torch.float32), self.input_size)
