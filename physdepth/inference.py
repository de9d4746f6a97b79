"""One obvious inference call: `physdepth.load(path).predict(image)`.

A Predictor is also a plain callable images (B,3,H,W) in [0,1] → depth (B,1,H,W) metres, which
is what evaluation and the attenuation study take.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from .errors import UserError


def _as_batch(image) -> tuple[torch.Tensor, bool]:
    """numpy (H,W,3) uint8/float, PIL image, or tensor (3,H,W)/(B,3,H,W) → (B,3,H,W) float."""
    single = True
    if hasattr(image, "convert") and not isinstance(image, (np.ndarray, torch.Tensor)):
        image = np.asarray(image.convert("RGB"))
    if isinstance(image, np.ndarray):
        if image.ndim == 2:
            image = np.repeat(image[..., None], 3, axis=2)
        if image.ndim != 3 or image.shape[2] not in (3, 4):
            raise UserError(f"image: expected (H, W, 3) array, got shape {image.shape}")
        scale = 255.0 if image.dtype == np.uint8 else (65535.0 if image.dtype == np.uint16 else 1.0)
        image = torch.from_numpy(np.ascontiguousarray(image[..., :3], dtype=np.float32) / scale)
        image = image.permute(2, 0, 1)
    if not isinstance(image, torch.Tensor):
        raise UserError(f"image: unsupported type {type(image).__name__}")
    if image.ndim == 4:
        single = False
    elif image.ndim == 3:
        image = image[None]
    else:
        raise UserError(f"image: expected 3 or 4 dimensions, got shape {tuple(image.shape)}")
    if image.shape[1] != 3:
        raise UserError(f"image: expected 3 channels, got {image.shape[1]}")
    return image.float().clamp(0, 1), single


def run_at_size(run, images: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """Run `run` (images at `size` → depth) on images of any size: the images are resized to
    `size` (antialiased) and the depth back to the images' own size (bilinear)."""
    own = tuple(images.shape[-2:])
    if own != tuple(size):
        images = F.interpolate(images, size=size, mode="bilinear", align_corners=False, antialias=True)
    depth = run(images)
    if own != tuple(size):
        depth = F.interpolate(depth, size=own, mode="bilinear", align_corners=False)
    return depth


class PredictorBase:
    """What every predictor offers: `__call__` on batches, `predict` on one image, `name`,
    `input_size` (H, W) and `metric`."""

    input_size: tuple[int, int]

    def __call__(self, images: torch.Tensor) -> torch.Tensor:  # pragma: no cover - interface
        raise NotImplementedError

    def predict(self, image) -> np.ndarray:
        """Depth in metres (H, W) float32 for one image (numpy, PIL or tensor); a batch gives (B, H, W)."""
        batch, single = _as_batch(image)
        depth = self(batch)[:, 0].numpy()
        return depth[0] if single else depth


class Predictor(PredictorBase):
    """A trained PhysDepth model ready for inference.

    Inputs of any size are resized to the training size (`input_size`) and the depth is resized
    back, since the depth network was trained at that size and its intrinsics.
    `metric` tells whether depth is metric (trained with velocity supervision) or relative
    (up to scale: use median scaling against ground truth).
    """

    def __init__(self, model: torch.nn.Module, cfg, name: str = "physdepth", device: str = "cpu"):
        self.model = model.to(device).eval()
        self.cfg = cfg
        self.name = name
        self.device = device
        self.input_size = (cfg.data.height, cfg.data.width)
        self.metric = cfg.loss.velocity > 0

    @torch.inference_mode()
    def __call__(self, images: torch.Tensor) -> torch.Tensor:
        images = images.to(self.device, torch.float32)
        return run_at_size(lambda x: self.model(x).depth, images, self.input_size).float().cpu()

    def full_output(self, image):
        """The model's whole typed output (depth, scales, PPM maps) at the training size."""
        batch, _ = _as_batch(image)
        batch = F.interpolate(batch, size=self.input_size, mode="bilinear", align_corners=False)
        with torch.inference_mode():
            return self.model(batch.to(self.device))


def load(path: str | Path, device: str = "cpu") -> Predictor:
    """Load a trained model from a run directory, a `.safetensors` / `.ckpt` file, or an
    exported `.onnx` file (run with ONNX Runtime)."""
    path = Path(path)
    if path.suffix == ".onnx":
        from .export import OnnxPredictor
        return OnnxPredictor(path)
    from .checkpoint import load_model
    model, cfg = load_model(path)
    name = path.parent.name if path.name in ("model.safetensors", "last.ckpt") else path.stem
    if path.is_dir():
        name = path.name
    return Predictor(model, cfg, name=name, device=device)
