"""The sample structure every dataset yields, and the helpers that build it consistently."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from PIL import Image

from ..errors import DataError


# Images above this many pixels are refused (read from the header, before decoding): a
# 16 MP float32 RGB copy already takes 190 MB, and the network works at training size anyway.
MAX_PIXELS = 16_000_000


def load_rgb(path: str | Path) -> np.ndarray:
    """Read an image file as float32 RGB (H, W, 3) in [0, 1].

    Grayscale, palette, RGBA (alpha dropped) and 16-bit images are converted (the file's
    content decides the format, not its extension); only the documented formats are opened
    (physdepth.video.IMAGE_FORMATS: PNG, JPEG, BMP, TIFF, WebP); unreadable, empty, other
    formats, smaller than 8×8 or larger than MAX_PIXELS files raise DataError naming the file.
    """
    path = Path(path)
    if not path.is_file():
        raise DataError(f"{path}: image file not found")
    if path.stat().st_size == 0:
        raise DataError(f"{path}: image file is empty (0 bytes)")
    from ..video import check_image_format
    check_image_format(path)  # only the documented formats (README): no other PIL decoder sees the file
    try:
        with Image.open(path) as img:
            w, h = img.size
            if w * h > MAX_PIXELS:  # from the header, before decoding: refuse instead of swapping
                raise DataError(f"{path}: image is {w}x{h} ({w * h / 1e6:.1f} MP), above the "
                                f"{MAX_PIXELS / 1e6:g} MP limit (physdepth.data.sample.MAX_PIXELS); "
                                "downscale it first")
            img.load()
            if img.mode in ("I;16", "I;16B", "I;16L", "I", "F"):
                # 16-bit / 32-bit grayscale: scale by the range the values use (float TIFFs
                # usually hold [0, 1]; convert("RGB") would truncate them to black).
                arr = np.nan_to_num(np.asarray(img, dtype=np.float32))
                peak = float(arr.max()) if arr.size else 0.0
                arr = arr / (65535.0 if peak > 255 else 255.0 if peak > 1 else 1.0)
                arr = np.repeat(arr[..., None], 3, axis=2)
            else:
                arr = np.asarray(img.convert("RGB"), dtype=np.float32) / 255.0
    except (OSError, SyntaxError, ValueError, Image.DecompressionBombError) as exc:
        raise DataError(f"{path}: cannot decode image ({str(exc).splitlines()[0] if str(exc) else type(exc).__name__})") from None
    if arr.shape[0] < 8 or arr.shape[1] < 8:
        raise DataError(f"{path}: image is too small ({arr.shape[1]}x{arr.shape[0]}, need at least 8x8)")
    return np.clip(arr, 0.0, 1.0)


def to_chw(image: np.ndarray) -> torch.Tensor:
    """(H, W, 3) float array → (3, H, W) float32 tensor."""
    return torch.from_numpy(np.ascontiguousarray(image.transpose(2, 0, 1))).float()


def clean_depth(depth: np.ndarray, where: str) -> np.ndarray:
    """Make ground truth usable: NaN, Inf and negative values become 0 (= no ground truth)."""
    depth = np.asarray(depth, dtype=np.float32)
    if depth.ndim == 3 and depth.shape[0] == 1:
        depth = depth[0]
    if depth.ndim != 2:
        raise DataError(f"{where}: ground truth depth must be 2-D, got shape {depth.shape}")
    bad = ~np.isfinite(depth) | (depth < 0)
    if bad.any():
        depth = np.where(bad, 0.0, depth).astype(np.float32)
    return depth


def make_sample(image: np.ndarray, sources: list[np.ndarray], K: np.ndarray,
                distance: list[float] | None = None, depth: np.ndarray | None = None,
                condition: str = "unknown", name: str = "") -> dict:
    """Assemble the sample dict of docs/interfaces.md from numpy arrays (already resized)."""
    h, w = image.shape[:2]
    n_src = len(sources)
    if distance is None:
        distance = [float("nan")] * n_src
    if depth is None:
        depth_t = torch.zeros(1, h, w)
    else:
        depth_t = torch.from_numpy(np.ascontiguousarray(depth, dtype=np.float32))[None]
    src = (torch.stack([to_chw(s) for s in sources]) if n_src
           else torch.zeros(0, 3, h, w))
    return {
        "image": to_chw(image),
        "sources": src,
        "K": torch.as_tensor(np.asarray(K, dtype=np.float32)),
        "distance": torch.tensor(distance, dtype=torch.float32).reshape(n_src),
        "depth": depth_t,
        "has_depth": torch.tensor(bool((depth_t > 0).any())),
        "condition": condition,
        "name": name,
    }
