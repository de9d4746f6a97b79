"""What every depth predictor shares (PyTorch and ONNX Runtime alike): turning user images into a
batch, running a network at its own input size, and the `PredictorBase` interface.

Every predictor of physdepth.runtime builds on this module.
"""
from __future__ import annotations

from collections.abc import Callable

import numpy as np
import torch
import torch.nn.functional as F

from physdepth.errors import UserError


def _as_batch(image) -> tuple[torch.Tensor, bool]:
    """numpy (H,W,3) uint8/float, PIL image, or tensor (3,H,W)/(B,3,H,W) → (B,3,H,W) float.

    Also takes a numpy batch (B,H,W,3). Grayscale arrays (H,W) are repeated to three channels."""
    single = True
    if hasattr(image, "convert") and not isinstance(image, (np.ndarray, torch.Tensor)):
        image = np.asarray(image.convert("RGB"))
    if isinstance(image, np.ndarray):
        if image.ndim == 2:
            image = np.repeat(image[..., None], 3, axis=2)
        if image.ndim == 4 and image.shape[3] in (3, 4):
            scale = _scale(image.dtype)
            batch = torch.from_numpy(np.ascontiguousarray(image[..., :3], dtype=np.float32) / scale)
            return batch.permute(0, 3, 1, 2).clamp(0, 1), False
        if image.ndim != 3 or image.shape[2] not in (3, 4):
            raise UserError(f"image: expected (H, W, 3) array, got shape {image.shape}")
        image = torch.from_numpy(np.ascontiguousarray(image[..., :3], dtype=np.float32) / _scale(image.dtype))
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


def _scale(dtype) -> float:
    return 255.0 if dtype == np.uint8 else (65535.0 if dtype == np.uint16 else 1.0)


def resize_to(images: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """Images (B,C,H,W) resized to `size` (bilinear, antialiased when shrinking); unchanged when
    already at that size."""
    if tuple(images.shape[-2:]) == tuple(size):
        return images
    return F.interpolate(images, size=tuple(size), mode="bilinear", align_corners=False, antialias=True)


def resize_back(maps: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """Network output maps (B,C,h,w) resized (bilinear) to the images' own `size`."""
    if tuple(maps.shape[-2:]) == tuple(size):
        return maps
    return F.interpolate(maps, size=tuple(size), mode="bilinear", align_corners=False)


def run_at_size(run, images: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """Run `run` (images at `size` → depth) on images of any size: the images are resized to
    `size` (antialiased) and the depth back to the images' own size (bilinear)."""
    own = tuple(images.shape[-2:])
    return resize_back(run(resize_to(images, size)), own)


class PredictorBase:
    """What every predictor offers: `__call__` on batches, `predict` on one image, `name`,
    `input_size` (H, W) and `metric`."""

    input_size: tuple[int, int]
    name: str = "predictor"
    metric: bool = False

    def __call__(self, images: torch.Tensor) -> torch.Tensor:  # pragma: no cover - interface
        raise NotImplementedError

    def predict(self, image) -> np.ndarray:
        """Depth in metres (H, W) float32 for one image (numpy, PIL or tensor); a batch gives (B, H, W)."""
        batch, single = _as_batch(image)
        depth = self(batch)[:, 0].float().numpy()
        return depth[0] if single else depth


def run_in_batches(run: Callable[[np.ndarray], np.ndarray], x: np.ndarray,
                   fixed_batch: int | None) -> np.ndarray:
    """``run`` over the batch ``x``; a graph with a fixed batch size runs in chunks of that size,
    the last one padded with copies of its last frame (and the padding cut off again)."""
    if fixed_batch is None:
        return run(x)
    outs = []
    for i in range(0, x.shape[0], fixed_batch):
        chunk = x[i:i + fixed_batch]
        n = chunk.shape[0]
        if n < fixed_batch:
            chunk = np.concatenate([chunk, np.repeat(chunk[-1:], fixed_batch - n, axis=0)])
        outs.append(run(chunk)[:n])
    return np.concatenate(outs)
