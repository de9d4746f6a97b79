"""The PyTorch predictor of a trained checkpoint (made by `physdepth.load`, physdepth.runtime.load).

A Predictor is also a plain callable images (B,3,H,W) in [0,1] → depth (B,1,H,W) metres, which
is what evaluation and the attenuation study take.

    predictor = physdepth.load("runs/physdepth", device="auto", precision="bf16")

``device``: ``cpu``, ``cuda`` (``cuda:N``) or ``auto`` (CUDA when available). ``precision``:
``fp32``, ``bf16`` or ``fp16``, run under ``torch.autocast`` (on the CPU too; fp16 on the CPU
works but is slow). Outputs are always float32. An exported .onnx file (fp32 or int8) loads the
same way, run with ONNX Runtime or, with ``runtime="openvino"``, OpenVINO.
"""
from __future__ import annotations

from contextlib import nullcontext

import torch

from physdepth.errors import UserError
from physdepth.runtime.base import PredictorBase, _as_batch, resize_back, resize_to


PRECISIONS = {"fp32": torch.float32, "bf16": torch.bfloat16, "fp16": torch.float16}
DEVICES = ("auto", "cpu", "cuda")


def resolve_device(device: str | torch.device | None) -> str:
    """``auto`` → ``cuda`` when a CUDA GPU is visible, else ``cpu``; ``cuda`` without a GPU is
    refused with a UserError (one line)."""
    name = str(device if device is not None else "cpu").strip().lower()
    if name == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if name == "cpu":
        return "cpu"
    if name == "cuda" or name.startswith("cuda:"):
        if not torch.cuda.is_available():
            raise UserError(f"device {name!r}: no CUDA GPU is available here "
                            "(torch.cuda.is_available() is False); use --device cpu or auto")
        if ":" in name:
            try:
                index = int(name.split(":", 1)[1])
            except ValueError:
                raise UserError(f"device {name!r}: expected cuda or cuda:N") from None
            if not 0 <= index < torch.cuda.device_count():
                raise UserError(f"device {name!r}: only {torch.cuda.device_count()} CUDA device(s)")
        return name
    raise UserError(f"device {name!r}: expected one of cpu, cuda, cuda:N, auto")


def check_precision(precision: str | None) -> str:
    name = str(precision or "fp32").strip().lower()
    if name not in PRECISIONS:
        raise UserError(f"precision {precision!r}: expected one of {', '.join(PRECISIONS)}")
    return name


class Predictor(PredictorBase):
    """A trained PhysDepth model ready for inference.

    Inputs of any size are resized to the training size (`input_size`) and the depth is resized
    back, since the depth network was trained at that size and its intrinsics.
    `metric` tells whether depth is metric (trained with velocity supervision) or relative
    (up to scale: use median scaling against ground truth).
    """

    def __init__(self, model: torch.nn.Module, cfg, name: str = "physdepth", device: str = "cpu",
                 precision: str = "fp32"):
        self.device = resolve_device(device)
        self.precision = check_precision(precision)
        self.model = model.to(self.device).eval()
        self.runtime = "torch"
        self.cfg = cfg
        self.name = name
        self.input_size = (cfg.data.height, cfg.data.width)
        self.metric = cfg.loss.velocity > 0

    # ------------------------------------------------------------------ running the network
    def _autocast(self):
        if self.precision == "fp32":
            return nullcontext()
        device_type = "cuda" if self.device.startswith("cuda") else "cpu"
        return torch.autocast(device_type, dtype=PRECISIONS[self.precision])

    def _forward(self, images: torch.Tensor):
        """The model's output at the training size for images (B,3,H,W) of any size."""
        with torch.inference_mode(), self._autocast():
            return self.model(resize_to(images.to(self.device, torch.float32), self.input_size))

    @property
    def has_physics(self) -> bool:
        """Whether the model has a Physical Prior Module with RCA outputs (so its output carries
        d_R; a PPM trained without the RCA term gives features only)."""
        ppm = getattr(self.model, "ppm", None)
        return ppm is not None and getattr(ppm, "rca_outputs", True)

    def __call__(self, images: torch.Tensor) -> torch.Tensor:
        own = tuple(images.shape[-2:])
        return resize_back(self._forward(images).depth.float(), own).cpu()

    def depth_and_physics(self, images: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        """(depth, d_R), both (B,1,H,W) float32 at the images' own size, from one forward pass;
        d_R is None for a model without a PPM."""
        own = tuple(images.shape[-2:])
        out = self._forward(images)
        d_r = None if out.d_r is None else resize_back(out.d_r.float(), own).cpu()
        return resize_back(out.depth.float(), own).cpu(), d_r

    def full_output(self, image):
        """The model's whole typed output (depth, scales, PPM maps) at the training size."""
        batch, _ = _as_batch(image)
        return self._forward(batch)

    def physics_predictor(self) -> PhysicsPredictor:
        """The PPM's physical depth d_R as a predictor: images (B,3,H,W) → d_R (B,1,H,W) metres,
        resized like depth, with the same `input_size`; `name` is ``"<name> d_R"`` and `metric`
        is True (d_R comes from the Beer–Lambert law in metres). Raises UserError when the model
        has no PPM."""
        if not self.has_physics:
            raise UserError(f"model {self.name}: has no Physical Prior Module, so no d_R map "
                            "(trained with model.use_ppm=false or a host without the plug-in)")
        return PhysicsPredictor(self)


class PhysicsPredictor(PredictorBase):
    """d_R of a Predictor's PPM with the PredictorBase interface (see Predictor.physics_predictor)."""

    def __init__(self, parent: Predictor):
        self.parent = parent
        self.name = f"{parent.name} d_R"
        self.input_size = parent.input_size
        self.metric = True
        self.device = parent.device

    def __call__(self, images: torch.Tensor) -> torch.Tensor:
        _, d_r = self.parent.depth_and_physics(images)
        if d_r is None:
            raise UserError(f"model {self.parent.name}: its output carries no d_R map")
        return d_r
