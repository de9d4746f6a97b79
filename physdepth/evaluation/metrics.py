"""Eigen et al. depth metrics under the Monodepth2 evaluation protocol.

Per image: pixels with ``min_depth < gt < max_depth`` (and inside the crop, if any) count; with
median scaling the prediction is multiplied by ``median(gt) / median(pred)`` over those pixels;
then the prediction is clipped to ``[min_depth, max_depth]`` and the seven metrics are computed.
Callers average the per-image values over images (not over pixels).

Everything is computed in float64 so results match a NumPy reference to rounding.
"""
from __future__ import annotations

from typing import Any

import numpy as np
import torch

from physdepth.constants import MAX_DEPTH
from physdepth.errors import UserError

METRIC_NAMES: tuple[str, ...] = ("abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3")
CROPS: tuple[str, ...] = ("garg", "eigen")

# Fractions of (height, height, width, width): rows [top, bottom), cols [left, right).
_CROP_FRACTIONS = {
    # Garg et al. ECCV 2016 crop, used by Monodepth2 for KITTI Eigen.
    "garg": (0.40810811, 0.99189189, 0.03594771, 0.96405229),
    # The crop Godard et al. found to reproduce Eigen et al. NIPS 2014.
    "eigen": (0.3324324, 0.91351351, 0.0359477, 0.96405229),
}


def _as_2d(x: Any, what: str) -> torch.Tensor:
    """numpy or torch, (H, W) or (1, H, W) → float64 tensor (H, W) on the CPU."""
    t = torch.as_tensor(np.asarray(x) if not isinstance(x, torch.Tensor) else x)
    t = t.detach().to("cpu", torch.float64)
    if t.ndim == 3 and t.shape[0] == 1:
        t = t[0]
    if t.ndim != 2:
        raise UserError(f"depth_metrics: {what} must be (H, W) or (1, H, W), got shape {tuple(t.shape)}")
    return t


def crop_mask(height: int, width: int, crop: str | None) -> torch.Tensor | None:
    """Boolean (H, W) mask of the evaluation crop, or None for no crop."""
    if crop is None:
        return None
    if crop not in _CROP_FRACTIONS:
        raise UserError(f"crop: unknown crop {crop!r} (choose from {', '.join(CROPS)} or none)")
    top, bottom, left, right = _CROP_FRACTIONS[crop]
    mask = torch.zeros(height, width, dtype=torch.bool)
    # int() truncates like NumPy's astype(np.int32) on these positive values.
    mask[int(top * height):int(bottom * height), int(left * width):int(right * width)] = True
    return mask


def valid_mask(gt: torch.Tensor, min_depth: float, max_depth: float,
               crop: str | None = None) -> torch.Tensor:
    """Pixels that count: finite ground truth strictly inside (min_depth, max_depth), in the crop."""
    mask = torch.isfinite(gt) & (gt > min_depth) & (gt < max_depth)
    cmask = crop_mask(gt.shape[-2], gt.shape[-1], crop)
    return mask if cmask is None else mask & cmask


def _median(x: torch.Tensor) -> torch.Tensor:
    """NumPy-style median along the last dim (mean of the two middle values for even counts;
    torch.median would return the lower one)."""
    s = x.sort(dim=-1).values
    n = s.shape[-1]
    return 0.5 * (s[..., (n - 1) // 2] + s[..., n // 2])


def _errors(pred: torch.Tensor, gt: torch.Tensor, min_depth: float, max_depth: float,
            median_scaling: bool) -> dict[str, torch.Tensor]:
    """Metrics of N predictions (N, M) against one set of valid ground-truth pixels (M,)."""
    if not torch.isfinite(pred).all():
        bad = int((~torch.isfinite(pred)).sum())
        raise UserError(f"depth_metrics: prediction has {bad} NaN/Inf values where ground truth exists")
    # A depth model should never answer <= 0; treat such pixels as the nearest allowed depth so the
    # median ratio stays finite (positive predictions are untouched: exact Monodepth2 semantics).
    pred = torch.where(pred > 0, pred, torch.full_like(pred, min_depth))
    if median_scaling:
        ratio = _median(gt) / _median(pred)
        pred = pred * ratio[:, None]
    else:
        ratio = torch.ones(pred.shape[0], dtype=pred.dtype)
    pred = pred.clamp(min_depth, max_depth)
    gt = gt.expand_as(pred)
    thresh = torch.maximum(gt / pred, pred / gt)
    diff = gt - pred
    return {
        "abs_rel": (diff.abs() / gt).mean(-1),
        "sq_rel": (diff ** 2 / gt).mean(-1),
        "rmse": (diff ** 2).mean(-1).sqrt(),
        "rmse_log": ((gt.log() - pred.log()) ** 2).mean(-1).sqrt(),
        "a1": (thresh < 1.25).double().mean(-1),
        "a2": (thresh < 1.25 ** 2).double().mean(-1),
        "a3": (thresh < 1.25 ** 3).double().mean(-1),
        "ratio": ratio,
    }


def _check_range(min_depth: float, max_depth: float) -> None:
    # min_depth = 0 would clip predictions to 0: log(0) and gt / 0 in the metrics.
    if not (np.isfinite(min_depth) and np.isfinite(max_depth) and 0 < min_depth < max_depth):
        raise UserError(f"depth range: need 0 < min_depth < max_depth, got {min_depth} and {max_depth}")


def depth_metrics_many(preds: Any, gt: Any, min_depth: float = 1e-3, max_depth: float = MAX_DEPTH,
                       median_scaling: bool = True, crop: str | None = None) -> list[dict] | None:
    """Metrics of several predictions (N, H, W) or (N, 1, H, W) of the SAME ground truth.

    Each prediction is treated exactly as ``depth_metrics`` would treat it alone (own median
    ratio); sharing the valid mask makes this one vectorised pass. Returns one dict per
    prediction, or None when the ground truth has no valid pixel.
    """
    _check_range(min_depth, max_depth)
    g = _as_2d(gt, "gt")
    p = torch.as_tensor(np.asarray(preds) if not isinstance(preds, torch.Tensor) else preds)
    p = p.detach().to("cpu", torch.float64)
    if p.ndim == 4 and p.shape[1] == 1:
        p = p[:, 0]
    if p.ndim != 3 or p.shape[-2:] != g.shape:
        raise UserError(f"depth_metrics: predictions of shape {tuple(p.shape)} do not match "
                        f"ground truth {tuple(g.shape)} (need (N, H, W) at the ground-truth size)")
    mask = valid_mask(g, min_depth, max_depth, crop)
    if not mask.any():
        return None
    errs = _errors(p[:, mask], g[mask], min_depth, max_depth, median_scaling)
    n_valid = int(mask.sum())
    return [{k: float(v[i]) for k, v in errs.items()} | {"n_valid": n_valid}
            for i in range(p.shape[0])]


def depth_metrics(pred: Any, gt: Any, min_depth: float = 1e-3, max_depth: float = MAX_DEPTH,
                  median_scaling: bool = True, crop: str | None = None) -> dict | None:
    """Eigen metrics of one predicted depth map against its ground truth (Monodepth2 protocol).

    ``pred`` and ``gt`` are (H, W) or (1, H, W), numpy or torch, metres, the same size; gt 0 / NaN
    means no ground truth. Returns ``abs_rel, sq_rel, rmse, rmse_log, a1, a2, a3``, the
    median-scaling ``ratio`` applied (1.0 without scaling) and ``n_valid``; or None when no pixel
    is valid (the caller counts the image as skipped).
    """
    p = _as_2d(pred, "pred")
    out = depth_metrics_many(p[None], gt, min_depth, max_depth, median_scaling, crop)
    return None if out is None else out[0]
