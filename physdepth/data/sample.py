"""The sample structure every dataset yields, and the helpers that build it consistently."""
from __future__ import annotations


import numpy as np
import torch

from physdepth.errors import DataError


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
                condition: str = "unknown", name: str = "", moving: np.ndarray | None = None) -> dict:
    """Assemble the sample dict of docs/interfaces.md from numpy arrays (already resized).
    ``moving`` (H, W) bool, where the data knows it (the synthetic world), adds the key
    ``moving``: pixels on moving objects, for analysis (no loss reads it)."""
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
    sample = {
        "image": to_chw(image),
        "sources": src,
        "K": torch.as_tensor(np.asarray(K, dtype=np.float32)),
        "distance": torch.tensor(distance, dtype=torch.float32).reshape(n_src),
        "depth": depth_t,
        "has_depth": torch.tensor(bool((depth_t > 0).any())),
        "condition": condition,
        "name": name,
    }
    if moving is not None:
        sample["moving"] = torch.from_numpy(np.array(moving, dtype=bool))[None]     # a writable copy
    return sample
