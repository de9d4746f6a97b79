"""Resize, crop and flip that keep the intrinsics consistent with the pixels."""
from __future__ import annotations

from typing import Any

import numpy as np
from PIL import Image


def resize_image(image: np.ndarray, height: int, width: int) -> np.ndarray:
    """Bilinear (antialiased) resize of an (H, W, 3) float image."""
    if image.shape[0] == height and image.shape[1] == width:
        return image
    pil = Image.fromarray(np.clip(image * 255.0 + 0.5, 0, 255).astype(np.uint8))
    return np.asarray(pil.resize((width, height), Image.BILINEAR), dtype=np.float32) / 255.0


def scale_intrinsics(K: np.ndarray, sx: float, sy: float) -> np.ndarray:
    """Intrinsics after scaling the image by (sx, sy) (pixel-corner convention)."""
    K = np.array(K, dtype=np.float32, copy=True)
    K[0, 0] *= sx
    K[0, 2] *= sx
    K[1, 1] *= sy
    K[1, 2] *= sy
    return K


def crop_intrinsics(K: np.ndarray, left: int, top: int) -> np.ndarray:
    """Intrinsics after cropping `left` columns and `top` rows off the image."""
    K = np.array(K, dtype=np.float32, copy=True)
    K[0, 2] -= left
    K[1, 2] -= top
    return K


def center_crop_box(height: int, width: int, crop_h: int, crop_w: int) -> tuple[int, int]:
    """(top, left) of a centred crop; refuses a crop larger than the image."""
    if crop_h > height or crop_w > width:
        raise ValueError(f"crop {crop_w}x{crop_h} is larger than the image {width}x{height}")
    return (height - crop_h) // 2, (width - crop_w) // 2


def resize_with_K(image: np.ndarray, K: np.ndarray, height: int, width: int) -> tuple[np.ndarray, np.ndarray]:
    """Resize an image to (height, width) and scale K to match."""
    h, w = image.shape[:2]
    return resize_image(image, height, width), scale_intrinsics(K, width / w, height / h)


def hflip_batch(batch: dict, which: Any) -> dict:
    """Mirror the samples ``which`` (bool (B,)) of a collated training batch left-right.

    Image, sources, ground truth and the moving mask are flipped along the width; the
    intrinsics follow: with pixel centres at integer coordinates (physdepth.geometry), column u
    goes to W − 1 − u, so cx → W − 1 − cx (and a skew changes sign). The scene is then the mirror image of a real one,
    still consistent for self-supervision: the pose net sees mirrored motion. Distances,
    names and conditions are unchanged. Returns a new dict; the input batch is not modified.
    """
    import torch

    which = torch.as_tensor(which, dtype=torch.bool).cpu()
    if not bool(which.any()):
        return batch
    out = dict(batch)
    w = batch["image"].shape[-1]
    idx = which.nonzero().flatten().to(batch["image"].device)

    def flip(x: torch.Tensor) -> torch.Tensor:
        x = x.clone()
        x[idx] = x[idx].flip(-1)
        return x

    out["image"] = flip(batch["image"])
    if isinstance(batch.get("sources"), torch.Tensor) and batch["sources"].numel():
        out["sources"] = flip(batch["sources"])
    depth = batch.get("depth")
    if isinstance(depth, torch.Tensor):
        out["depth"] = flip(depth)
    elif isinstance(depth, (list, tuple)):  # native GT sizes that differ (collate_samples)
        out["depth"] = [d.flip(-1) if bool(f) else d for d, f in zip(depth, which.tolist())]
    if isinstance(batch.get("moving"), torch.Tensor):
        out["moving"] = flip(batch["moving"])
    if isinstance(batch.get("K"), torch.Tensor):
        K = batch["K"].clone()
        K[idx, 0, 2] = (w - 1) - K[idx, 0, 2]
        K[idx, 0, 1] = -K[idx, 0, 1]
        out["K"] = K
    return out
