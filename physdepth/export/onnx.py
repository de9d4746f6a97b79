"""ONNX export of the depth network, with a parity check against PyTorch.

The exported graph takes images (B,3,H,W) float32 in [0,1] and returns depth (B,1,H,W) in
metres, nothing else. The physdepth config, the input size and the metric flag are stored in the
model's ``metadata_props`` so that `physdepth.load("model.onnx")` gives a Predictor-like object
usable by `predict`, `evaluate` and `study` (physdepth.runtime.onnxruntime).
``export_onnx(..., quantize="int8")`` writes an int8 file instead (physdepth.export.quantize);
``physdepth.load(path, runtime="openvino")`` runs either file with OpenVINO
(physdepth.runtime.openvino).
"""
from __future__ import annotations

import json
import logging
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import torch
import torch.nn.functional as F
from torch import nn

from physdepth.config import Config
from physdepth.constants import STRIDE
from physdepth.errors import UserError
from physdepth.export.quantize import QUANT_MODES, QuantizeReport, quantize_onnx
from physdepth.files.atomic import move_into_place, temp_beside
from physdepth.models.checkpoint import load_model
from physdepth.models.reparam import fold_reparameterizable, has_reparameterizable
from physdepth.runtime.onnxruntime import (INPUT_NAME, META_CONFIG, META_DYNAMIC, META_METRIC, META_NAME,
                                          META_SIZE, OUTPUT_NAME, SessionRunner)

log = logging.getLogger(__name__)

MAX_REL_ERROR = 1e-3        # parity bound between ONNX Runtime and PyTorch depth


class DepthOnly(nn.Module):
    """Wraps a PhysDepth model so the graph maps images to depth only.

    Padding to a multiple of 32 happens here, arithmetically (pad by ceil(H / 32) * 32 - H, which is
    0 for multiples), so the exported graph has no data-dependent branch: the model's own
    ``if ph or pw`` padding would be traced for the example size only and break other sizes.
    """

    def __init__(self, model: nn.Module):
        super().__init__()
        self.model = model

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        h, w = images.shape[-2:]
        # Round up with floor division, not `(STRIDE - h % STRIDE) % STRIDE`: the exporter carries
        # every later size as an expression in h, and nested Mod makes the dynamic-shape
        # export ~2x slower (92 s against 51 s for the test model).
        pad_h = (h + STRIDE - 1) // STRIDE * STRIDE - h
        pad_w = (w + STRIDE - 1) // STRIDE * STRIDE - w
        padded = F.pad(images, (0, pad_w, 0, pad_h), mode="replicate")
        return self.model(padded).depth[..., :h, :w]


@dataclass
class ExportReport:
    """What an export did and how closely ONNX Runtime matches PyTorch (and, for an int8
    export, how far the quantized file lies from PyTorch: ``quantization``)."""

    path: Path
    height: int
    width: int
    dynamic: bool
    opset: int
    max_abs_error: float            # metres, over all parity images and sizes
    max_rel_error: float            # |onnx - torch| / torch, max over pixels
    checks: list[str] = field(default_factory=list)   # one line per parity check
    seconds: float = 0.0
    size_bytes: int = 0
    note: str = ""
    quantization: QuantizeReport | None = None
    fp32_size_bytes: int = 0

    def __str__(self) -> str:
        what = (f"exported {self.path} ({self.size_bytes / 1e6:.1f} MB" if self.quantization is None
                else f"exported the fp32 graph ({self.fp32_size_bytes / 1e6:.1f} MB")
        lines = [f"{what}, opset {self.opset}, {self.seconds:.1f} s)",
                 f"input size {self.height}x{self.width}; H/W/batch "
                 + ("dynamic" if self.dynamic else "static (fixed size and batch 1)"),
                 *(f"  parity {c}" for c in self.checks),
                 f"max abs depth error {self.max_abs_error:.3g} m, max relative error "
                 f"{self.max_rel_error:.3g} (limit {MAX_REL_ERROR:g})"]
        if self.quantization is not None:
            lines.append(str(self.quantization))
        if self.note:
            lines.append(f"note: {self.note}")
        return "\n".join(lines)


def synthetic_looking_image(height: int, width: int, seed: int = 0) -> torch.Tensor:
    """A (3,H,W) night-road-like image: dark sky gradient, lit road with lane marks, boxes, noise.

    Parity on a structured image catches errors that random noise hides (e.g. in the decoder's
    upsampling of smooth regions)."""
    g = torch.Generator().manual_seed(seed)
    y = torch.linspace(0, 1, height)[:, None].expand(height, width)
    x = torch.linspace(-1, 1, width)[None, :].expand(height, width)
    sky = 0.05 + 0.1 * (1 - y)
    road = (y > 0.55).float() * (0.15 + 0.35 * (y - 0.55))
    lane = ((x.abs() - 0.05 * (1 - y)).abs() < 0.01).float() * (y > 0.55).float() * 0.6
    img = torch.stack([sky + road + lane, 0.8 * (sky + road) + lane, 0.6 * sky + 0.7 * road + lane])
    for _ in range(4):   # a few "cars" / "buildings" with a light-source glow
        h0, w0 = int(torch.randint(0, max(1, height // 2), (1,), generator=g)), \
            int(torch.randint(0, max(1, width - width // 6), (1,), generator=g))
        img[:, h0:h0 + height // 4, w0:w0 + width // 8] = torch.rand(3, 1, 1, generator=g) * 0.5
    img = img + 0.02 * torch.randn(3, height, width, generator=g)
    return img.clamp(0, 1)


def _metadata(cfg: Config, height: int, width: int, name: str, dynamic: bool) -> dict[str, str]:
    return {META_CONFIG: json.dumps(cfg.to_dict()), META_SIZE: json.dumps([height, width]),
            META_METRIC: json.dumps(bool(cfg.loss.velocity > 0)), META_NAME: name,
            META_DYNAMIC: json.dumps(dynamic)}


def _resolve_model(checkpoint_or_model, cfg: Config | None) -> tuple[nn.Module, Config, str]:
    """A (model, run config, name) from a checkpoint path or an in-memory model; re-parameterisable
    encoders come folded (an in-memory model is copied first, so the caller's stays trainable)."""
    import copy

    if isinstance(checkpoint_or_model, nn.Module) and has_reparameterizable(checkpoint_or_model):
        checkpoint_or_model = fold_reparameterizable(copy.deepcopy(checkpoint_or_model))
    if isinstance(checkpoint_or_model, nn.Module):
        model = checkpoint_or_model
        if cfg is None:   # an in-memory PhysDepth: its ModelConfig, the default rest
            cfg = Config()
            if getattr(model, "cfg", None) is not None:
                cfg.model = model.cfg
        return model.eval(), cfg, getattr(cfg.model, "preset", "physdepth")
    path = Path(checkpoint_or_model)
    model, loaded = load_model(path)
    model = fold_reparameterizable(model)
    name = path.name if path.is_dir() else path.stem
    if path.name in ("model.safetensors", "last.ckpt"):
        name = path.parent.name if path.name == "model.safetensors" else path.parent.parent.name
    return model, cfg or loaded, name


def _torch_export(wrapper: nn.Module, height: int, width: int, dynamic: bool, opset: int,
                  optimize: bool):
    """Run the dynamo exporter; dynamic H/W/batch with a batch-2 example (a size-1 example dim
    would be specialised to 1)."""
    example = torch.rand(2 if dynamic else 1, 3, height, width)
    kwargs = {}
    if dynamic:
        from torch.export import Dim
        kwargs["dynamic_shapes"] = ({0: Dim("batch", min=1, max=1024),
                                     2: Dim("height", min=STRIDE, max=8192),
                                     3: Dim("width", min=STRIDE, max=8192)},)
    return torch.onnx.export(wrapper, (example,), None, dynamo=True, opset_version=opset,
                             input_names=[INPUT_NAME], output_names=[OUTPUT_NAME],
                             external_data=False, optimize=optimize, verbose=False, **kwargs)


def parity(reference: Callable[[torch.Tensor], torch.Tensor],
           candidate: Callable[[torch.Tensor], torch.Tensor],
           images: torch.Tensor) -> tuple[float, float]:
    """(max abs error, max relative error) of candidate(images) against reference(images)."""
    with torch.inference_mode():
        ref = reference(images).float()
    got = candidate(images).float()
    if got.shape != ref.shape:
        raise UserError(f"ONNX parity: output shape {tuple(got.shape)} != PyTorch {tuple(ref.shape)}")
    if not bool(torch.isfinite(got).all()):
        return float("inf"), float("inf")
    diff = (got - ref).abs()
    return float(diff.max()), float((diff / ref.abs().clamp(min=1e-6)).max())


def _parity_images(height: int, width: int) -> torch.Tensor:
    """A random and a synthetic-looking image, stacked (B=2)."""
    rand = torch.rand(3, height, width, generator=torch.Generator().manual_seed(1))
    return torch.stack([rand, synthetic_looking_image(height, width)])


def _check(wrapper: nn.Module, session_path: Path, height: int, width: int,
           dynamic: bool) -> tuple[float, float, list[str]]:
    """Parity at the export size and, for a dynamic graph, at an odd size (exercises padding)."""
    runner = SessionRunner(session_path, threads=torch.get_num_threads())
    sizes = [(height, width)]
    if dynamic:
        sizes.append((max(STRIDE, height // 2 + 5), max(STRIDE, width // 2 + 7)))
    worst_abs, worst_rel, lines = 0.0, 0.0, []
    for h, w in sizes:
        a, r = parity(wrapper, runner, _parity_images(h, w))
        lines.append(f"{h}x{w} (random + synthetic-looking image): max abs {a:.3g} m, max rel {r:.3g}")
        worst_abs, worst_rel = max(worst_abs, a), max(worst_rel, r)
    return worst_abs, worst_rel, lines


def export_onnx(checkpoint_or_model, out_path: str | Path, height: int | None = None,
                width: int | None = None, dynamic: bool = True, opset: int = 18,
                cfg: Config | None = None, optimize: bool = True, quantize: str | None = None,
                calibration_frames: int = 8) -> ExportReport:
    """Export a PhysDepth model (checkpoint path, run dir, or nn.Module) to one ONNX file.

    Args:
        checkpoint_or_model: run directory / .safetensors / .ckpt, or a PhysDepth module.
        out_path: the .onnx file to write (atomically: temp file, parity check, rename).
        height, width: export / inference size (default: the config's training size).
        dynamic: dynamic batch, H and W; if the dynamic export fails, a static one is written
            and the report says so.
        opset: ONNX opset version.
        cfg: the run config of an in-memory model (stored in the file's metadata).
        optimize: run the ONNX graph optimiser of the exporter.
        quantize: ``"int8"`` writes the int8 file (physdepth.export.quantize.quantize_onnx) of the
            checked fp32 graph instead, its depth checked against the PyTorch model.
        calibration_frames: synthetic frames that calibrate the int8 ranges.

    Raises:
        UserError: unreadable checkpoint, bad size, parity worse than 1e-3 relative, or an int8
            median relative depth error above 2 %.
    """
    start = time.perf_counter()
    model, cfg, name = _resolve_model(checkpoint_or_model, cfg)
    height = int(height if height is not None else cfg.data.height)
    width = int(width if width is not None else cfg.data.width)
    if height < 1 or width < 1:
        raise UserError(f"export size {height}x{width}: height and width must be positive")
    out_path = Path(out_path)
    if out_path.suffix != ".onnx":
        raise UserError(f"{out_path}: the output file must end in .onnx")
    if quantize is not None and quantize not in QUANT_MODES:
        raise UserError(f"quantize {quantize!r}: expected one of {', '.join(QUANT_MODES)}")
    out_path.parent.mkdir(parents=True, exist_ok=True)
    wrapper = DepthOnly(model.cpu().float().eval()).eval()
    tmp = temp_beside(out_path)
    note = ""
    try:
        try:
            program = _torch_export(wrapper, height, width, dynamic, opset, optimize)
        except Exception as exc:  # noqa: BLE001 (any exporter failure: fall back to static)
            if not dynamic:
                raise UserError(f"ONNX export failed: {str(exc).splitlines()[0][:200]}") from exc
            note = f"dynamic export failed ({type(exc).__name__}); exported static instead"
            log.warning(note)
            dynamic = False
            program = _torch_export(wrapper, height, width, False, opset, optimize)
        program.model.metadata_props.update(_metadata(cfg, height, width, name, dynamic))
        program.save(str(tmp), external_data=False)
        max_abs, max_rel, checks = _check(wrapper, tmp, height, width, dynamic)
        if not max_rel <= MAX_REL_ERROR:
            raise UserError(f"{out_path}: not written: ONNX Runtime depth differs from PyTorch by "
                            f"{max_rel:.3g} relative (limit {MAX_REL_ERROR:g}; {max_abs:.3g} m abs)")
        fp32_size = tmp.stat().st_size
        quantized = None
        if quantize is not None:   # the int8 file's depth is checked against PyTorch itself
            quantized = quantize_onnx(tmp, out_path, wrapper, "the fp32 PyTorch model", quantize,
                                      calibration_frames)
        else:
            move_into_place(tmp, out_path)
    finally:
        tmp.unlink(missing_ok=True)
    return ExportReport(out_path, height, width, dynamic, opset, max_abs, max_rel, checks,
                        time.perf_counter() - start, out_path.stat().st_size, note, quantized,
                        fp32_size)
