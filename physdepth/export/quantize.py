"""int8 quantization of a PhysDepth ONNX export (ONNX Runtime static QDQ), calibrated on frames of
the built-in synthetic world, with a depth-error check against the fp32 model.

    physdepth export --checkpoint runs/x --out model-int8.onnx --quantize int8
    physdepth export --checkpoint model.onnx --out model-int8.onnx --quantize int8

What is quantized and why (measured on the day-pretrained tiny at 192x640, 4 held-out synthetic
frames, an AVX-512 Xeon without VNNI; bench/bench_runtime.py measures a model's int8 rows):

* Weights int8 per output channel, activations uint8 per tensor (MinMax over the calibration
  frames), QDQ format so ONNX Runtime fuses QLinearConv and OpenVINO reads the same file.
* ``reduce_range`` (7-bit weights): x86 CPUs without VNNI multiply u8 x s8 pairs into int16 with
  saturation; with 8-bit weights the p95 depth error was 26 %, with 7-bit 6 %.
* The depth network's tail (the last convolution, the sigmoid and the disparity -> depth map)
  stays fp32: an 8-bit sigmoid has steps of 1/255, which near zero disparity (far depth) is tens
  of per cent of the depth.
* The bottleneck (neck, attention) and the upsampling decoder stay fp32 too: quantizing them
  doubled the median error (0.8 % kept fp32, 1.7 % quantized) for ~10 % less time (one
  noisy measurement). Nodes are found by the module scopes the PyTorch exporter records; a
  graph without them keeps only the tail in fp32, and the measured error decides as always.

Dynamic quantization is not offered: on that CPU its ConvInteger kernels ran the tiny model ~10x
slower than fp32 (median error 0.9 %), so it is no runtime improvement.
"""
from __future__ import annotations

import ast
import contextlib
import json
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from physdepth.data.synth.dataset import render_sequence
from physdepth.errors import UserError
from physdepth.files.atomic import move_into_place, temp_beside
from physdepth.runtime.onnxruntime import INPUT_NAME, META_QUANT, META_SIZE, SessionRunner

INT8_MAX_MEDIAN_REL = 0.02      # the bound: median |int8 - fp32| / fp32 depth on held-out frames
QUANT_MODES = ("int8",)
# Calibration and parity frames: disjoint splits (val / test) of the synthetic world, every
# lighting the model is meant for, so night activations set the ranges as much as day ones.
CALIBRATION_CONDITIONS = ("day", "night", "fog", "rain", "night-fog", "night-rain")
PARITY_CONDITIONS = ("day", "night", "fog", "night-rain")
CALIBRATION_SEED, PARITY_SEED = 11, 12
# Module names (exporter scopes) whose nodes stay fp32; see the module docstring.
FP32_SCOPES = frozenset({"decoder", "neck", "attention"})


def synthetic_frames(height: int, width: int, count: int, split: str, seed: int,
                     conditions: tuple[str, ...]) -> np.ndarray:
    """(count, 3, H, W) float32 RGB in [0, 1]: one noisy frame of a fresh street per item,
    cycling through ``conditions``."""
    frames = []
    for i in range(count):
        clip = render_sequence(conditions[i % len(conditions)], 1, max(8, height), max(8, width),
                               seed=seed, split=split, index=i)
        rgb = torch.from_numpy(clip.rgb[0]).permute(2, 0, 1)[None]
        if tuple(rgb.shape[-2:]) != (height, width):   # sizes under 8 px: the renderer's minimum
            rgb = torch.nn.functional.interpolate(rgb, size=(height, width), mode="area")
        frames.append(rgb[0].numpy())
    return np.ascontiguousarray(np.stack(frames), dtype=np.float32)


@dataclass
class DepthError:
    """Relative depth error |candidate - reference| / reference over all pixels of some frames."""

    median: float
    p95: float
    max: float
    spread: float   # median |reference - median(reference)| / reference: a constant's error

    @classmethod
    def measure(cls, reference: np.ndarray, candidate: np.ndarray) -> DepthError:
        ref = np.asarray(reference, dtype=np.float64)
        got = np.asarray(candidate, dtype=np.float64)
        if got.shape != ref.shape:
            raise UserError(f"depth parity: output shape {got.shape} != reference {ref.shape}")
        if not np.isfinite(got).all():
            return cls(float("inf"), float("inf"), float("inf"), 0.0)
        den = np.maximum(np.abs(ref), 1e-6)
        rel = np.abs(got - ref) / den
        per_image = ref.reshape(ref.shape[0], -1)
        const = np.median(per_image, axis=1, keepdims=True)
        spread = np.abs(per_image - const) / np.maximum(np.abs(per_image), 1e-6)
        return cls(float(np.median(rel)), float(np.percentile(rel, 95)), float(rel.max()),
                   float(np.median(spread)))

    def to_dict(self) -> dict[str, float]:
        return {"median_rel": self.median, "p95_rel": self.p95, "max_rel": self.max,
                "reference_spread": self.spread}

    def __str__(self) -> str:
        return (f"median {100 * self.median:.2f} %, p95 {100 * self.p95:.1f} %, max "
                f"{100 * self.max:.0f} % (a constant depth would be off by {100 * self.spread:.0f} %)")


@dataclass
class QuantizeReport:
    """What a quantization did and how far its depth lies from the fp32 reference."""

    path: Path
    mode: str
    reference: str                  # what the error is measured against
    error: DepthError
    calibration_frames: int
    parity_frames: int
    fp32_nodes: int                 # nodes kept in fp32 (tail + decoder scopes)
    seconds: float = 0.0
    size_bytes: int = 0
    checks: list[str] = field(default_factory=list)

    def __str__(self) -> str:
        return "\n".join([
            f"quantized {self.path} ({self.mode}, {self.size_bytes / 1e6:.1f} MB, "
            f"{self.seconds:.1f} s): static QDQ, per-channel 7-bit weights, {self.fp32_nodes} "
            "nodes kept fp32 (decoder, bottleneck, depth tail)",
            f"calibrated on {self.calibration_frames} synthetic frames; depth error against "
            f"{self.reference} on {self.parity_frames} held-out synthetic frames: {self.error} "
            f"(limit: median {100 * INT8_MAX_MEDIAN_REL:g} %)",
            *self.checks])


def _scopes(node) -> list[str]:
    """The module scopes the torch exporter recorded on a node ([] when absent)."""
    for prop in node.metadata_props:
        if prop.key == "pkg.torch.onnx.name_scopes":
            try:
                value = ast.literal_eval(prop.value)
            except (ValueError, SyntaxError):
                return []
            return [str(v) for v in value] if isinstance(value, (list, tuple)) else []
    return []


def fp32_nodes(model) -> list[str]:
    """Names of the nodes to keep in fp32: every node between the graph's outputs and the last
    convolution on each path (that convolution included), and the nodes of the FP32_SCOPES
    modules."""
    producer = {out: node for node in model.graph.node for out in node.output}
    keep: dict[str, None] = {}
    stack = [out.name for out in model.graph.output]
    while stack:
        node = producer.get(stack.pop())
        if node is None or node.name in keep:
            continue
        keep[node.name] = None
        if node.op_type != "Conv":
            stack.extend(node.input)
    for node in model.graph.node:
        if any(FP32_SCOPES.intersection(scope.split(".")) for scope in _scopes(node)[:-1]):
            keep[node.name] = None
    return list(keep)


class _Calibration:
    """ONNX Runtime's CalibrationDataReader protocol over a stack of frames, one at a time
    (a static export takes batch 1; a dynamic one any)."""

    def __init__(self, frames: np.ndarray, input_name: str):
        self.frames, self.input_name, self.index = frames, input_name, 0

    def get_next(self) -> dict[str, np.ndarray] | None:
        if self.index >= len(self.frames):
            return None
        self.index += 1
        return {self.input_name: self.frames[self.index - 1:self.index]}

    def rewind(self) -> None:
        self.index = 0


def _run_batched(fn: Callable[[torch.Tensor], torch.Tensor], frames: np.ndarray) -> np.ndarray:
    """fn on each frame (batch 1, which every export accepts), stacked."""
    with torch.inference_mode():
        return np.concatenate([fn(torch.from_numpy(frames[i:i + 1])).float().numpy()
                               for i in range(len(frames))])


@contextlib.contextmanager
def _quiet_root_logger():
    """ONNX Runtime's quantizer logs one root-logger warning per norm weight it skips (dozens a
    model) and a pre-processing hint: noise to a user whose result is checked below anyway."""
    root = logging.getLogger()
    level = root.level
    root.setLevel(logging.ERROR)
    try:
        yield
    finally:
        root.setLevel(level)


def quantize_onnx(fp32_path: str | Path, out_path: str | Path,
                  reference: Callable[[torch.Tensor], torch.Tensor] | None = None,
                  reference_name: str = "", mode: str = "int8",
                  calibration_frames: int = 8, parity_frames: int = 4) -> QuantizeReport:
    """Quantize a PhysDepth ONNX export to int8 and check its depth against ``reference``.

    Args:
        fp32_path: a `physdepth export` file (its metadata is copied, plus the quantization's).
        out_path: the .onnx file to write (atomically: temp file, check, rename).
        reference: images (B,3,H,W) -> depth (B,1,H,W) at the export size, e.g. the PyTorch
            model; default: the fp32 file run with ONNX Runtime.
        reference_name: how the report names the reference.
        mode: ``int8`` (static QDQ; the only mode, see the module docstring).
        calibration_frames, parity_frames: synthetic frames (val / test split) at the export size.

    Raises:
        UserError: unreadable input, bad arguments, or a median relative depth error above
            INT8_MAX_MEDIAN_REL (nothing is written then).
    """
    import onnx
    from onnxruntime.quantization import CalibrationMethod, QuantFormat, QuantType, quantize_static

    start = time.perf_counter()
    if mode not in QUANT_MODES:
        raise UserError(f"--quantize {mode}: expected one of {', '.join(QUANT_MODES)}")
    if calibration_frames < 1 or parity_frames < 1:
        raise UserError(f"calibration frames {calibration_frames}, parity frames {parity_frames}: "
                        "need at least 1 of each")
    fp32_path, out_path = Path(fp32_path), Path(out_path)
    try:
        model = onnx.load(str(fp32_path))
    except Exception as exc:  # noqa: BLE001 (protobuf raises its own types)
        raise UserError(f"{fp32_path}: not a readable ONNX model ({str(exc).splitlines()[0][:160]})") from None
    meta = {p.key: p.value for p in model.metadata_props}
    if META_SIZE not in meta:
        raise UserError(f"{fp32_path}: not a PhysDepth ONNX export (no {META_SIZE}); "
                        "export it with `physdepth export` first")
    if META_QUANT in meta:
        raise UserError(f"{fp32_path}: already quantized ({json.loads(meta[META_QUANT])['mode']}); "
                        "quantize the fp32 export")
    height, width = (int(v) for v in json.loads(meta[META_SIZE]))
    # An export written with --no-optimize keeps Linear weights behind Transpose nodes (so they
    # would stay float) and twice the nodes (ONNX Runtime's quantizer is quadratic in them); the
    # exporter's own optimiser fixes both, keeps the module scopes, and is a no-op (~1 s) on an
    # optimised export.
    from onnxscript import optimizer
    model = optimizer.optimize(model)
    if reference is None:
        reference = SessionRunner(fp32_path, threads=torch.get_num_threads())
        reference_name = reference_name or f"the fp32 ONNX file {fp32_path.name}"
    calib = synthetic_frames(height, width, calibration_frames, "val", CALIBRATION_SEED,
                             CALIBRATION_CONDITIONS)
    check = synthetic_frames(height, width, parity_frames, "test", PARITY_SEED, PARITY_CONDITIONS)
    keep = fp32_nodes(model)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    # Not the name export_onnx gives its fp32 temp file, which may be this function's input.
    tmp = temp_beside(out_path, "int8tmp")
    try:
        with _quiet_root_logger():
            quantize_static(model, str(tmp), _Calibration(calib, INPUT_NAME),
                            quant_format=QuantFormat.QDQ, per_channel=True, reduce_range=True,
                            activation_type=QuantType.QUInt8, weight_type=QuantType.QInt8,
                            calibrate_method=CalibrationMethod.MinMax, nodes_to_exclude=keep,
                            extra_options={"ActivationSymmetric": False, "WeightSymmetric": True})
        error = DepthError.measure(_run_batched(reference, check),
                                   _run_batched(SessionRunner(tmp, torch.get_num_threads()), check))
        if not error.median <= INT8_MAX_MEDIAN_REL:
            raise UserError(f"{out_path}: not written: int8 depth differs from {reference_name} by "
                            f"{100 * error.median:.2f} % median relative error (limit "
                            f"{100 * INT8_MAX_MEDIAN_REL:g} %); keep the fp32 export")
        quantized = onnx.load(str(tmp))
        info = {"mode": mode, "method": "static QDQ, per-channel reduce-range int8 weights, uint8 "
                "activations (MinMax)", "calibration_frames": calibration_frames,
                "fp32_nodes": len(keep), "reference": reference_name, **error.to_dict()}
        del quantized.metadata_props[:]
        for key, value in {**meta, META_QUANT: json.dumps(info)}.items():
            quantized.metadata_props.add(key=key, value=value)
        onnx.save(quantized, str(tmp))
        move_into_place(tmp, out_path)
    finally:
        tmp.unlink(missing_ok=True)
    return QuantizeReport(out_path, mode, reference_name, error, calibration_frames, parity_frames,
                          len(keep), time.perf_counter() - start, out_path.stat().st_size)
