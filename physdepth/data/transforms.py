"""Resize and crop that keep the intrinsics consistent with the pixels."""
from __future__ import annotations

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
