"""View-synthesis geometry: pose vectors, back-projection, projection and warping.

Pixel convention: pixel (u, v) has its centre at integer coordinates u ∈ [0, W−1], v ∈ [0, H−1]
(OpenCV / Monodepth2 / kornia), so the intrinsics K are in those pixel units and sampling uses
``grid_sample(..., align_corners=True)`` with u_norm = 2·u/(W−1) − 1.

All functions work on batched tensors of any batch size; the pixel grid is cached per
(H, W, device, dtype), never per batch size.
"""
from __future__ import annotations

import math
from functools import lru_cache

import numpy as np
import torch
import torch.nn.functional as F
from kornia.geometry.conversions import axis_angle_to_rotation_matrix

from physdepth.errors import UserError

DEPTH_EPS = 1e-3  # projected depths are clamped to at least this (metres) before division


def pose_vec_to_matrix(axisangle: torch.Tensor, translation: torch.Tensor,
                       invert: bool = False) -> torch.Tensor:
    """Turn an axis-angle rotation and a translation into a 4×4 rigid transform.

    Args:
        axisangle: (..., 3) rotation vectors (angle = norm, in radians).
        translation: (..., 3) translations.
        invert: return the inverse transform [Rᵀ | −Rᵀt] instead of [R | t] (Monodepth2's
            ``transformation_from_parameters(..., invert=True)``).

    Returns:
        (..., 4, 4) homogeneous matrices mapping points p ↦ R·p + t (or the inverse).
    """
    if axisangle.shape[-1] != 3 or translation.shape[-1] != 3:
        raise UserError(f"pose vectors must end in 3 values, got axisangle {tuple(axisangle.shape)} "
                        f"and translation {tuple(translation.shape)}")
    lead = torch.broadcast_shapes(axisangle.shape[:-1], translation.shape[:-1])
    aa = axisangle.expand(*lead, 3).reshape(-1, 3)
    t = translation.expand(*lead, 3).reshape(-1, 3, 1)
    rot = axis_angle_to_rotation_matrix(aa)  # (N, 3, 3)
    if invert:
        rot = rot.transpose(1, 2)
        with torch.autocast(device_type=rot.device.type, enabled=False):  # keep full precision
            t = -rot @ t
    bottom = torch.zeros(rot.shape[0], 1, 4, dtype=rot.dtype, device=rot.device)
    bottom[:, 0, 3] = 1.0
    mat = torch.cat([torch.cat([rot, t], dim=2), bottom], dim=1)
    return mat.reshape(*lead, 4, 4)


@lru_cache(maxsize=32)
def _pixel_grid(height: int, width: int, device: torch.device, dtype: torch.dtype) -> torch.Tensor:
    """Homogeneous pixel coordinates (3, H*W): rows u, v, 1 in row-major pixel order."""
    v, u = torch.meshgrid(torch.arange(height, device=device, dtype=dtype),
                          torch.arange(width, device=device, dtype=dtype), indexing="ij")
    return torch.stack([u.reshape(-1), v.reshape(-1), torch.ones_like(u).reshape(-1)], dim=0)


def pixel_grid(height: int, width: int, device: torch.device | str = "cpu",
               dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """Homogeneous pixel grid (3, H*W) of (u, v, 1), cached per size, device and dtype."""
    return _pixel_grid(int(height), int(width), torch.device(device), dtype)


def backproject(depth: torch.Tensor, inv_K: torch.Tensor) -> torch.Tensor:
    """Lift every pixel to a 3-D camera point: P = depth · K⁻¹ · (u, v, 1)ᵀ.

    Args:
        depth: (B, 1, H, W) z-depth in metres.
        inv_K: (B, 3, 3) inverse intrinsics.

    Returns:
        (B, 3, H*W) camera-frame points.
    """
    if depth.dim() != 4 or depth.shape[1] != 1:
        raise UserError(f"depth must be (B, 1, H, W), got {tuple(depth.shape)}")
    batch, _, height, width = depth.shape
    grid = pixel_grid(height, width, depth.device, depth.dtype)
    rays = inv_K.to(depth.dtype) @ grid  # (B, 3, H*W)
    return rays * depth.reshape(batch, 1, -1)


def _transform_and_project(points: torch.Tensor, K: torch.Tensor,
                           T: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Move points by T and project with K; returns (pixels (B, N, 2), raw z (B, N))."""
    cam = T[:, :3, :3] @ points + T[:, :3, 3:4]  # (B, 3, N)
    pix = K @ cam
    z = pix[:, 2]
    # The clamp keeps points behind the camera finite; they are flagged invalid by the caller.
    uv = pix[:, :2] / z.clamp(min=DEPTH_EPS).unsqueeze(1)
    return uv.transpose(1, 2), cam[:, 2]


def project(points: torch.Tensor, K: torch.Tensor, T: torch.Tensor) -> torch.Tensor:
    """Project camera points after a rigid motion: pixels of K·(R·P + t), depth clamped ≥ eps.

    Args:
        points: (B, 3, N) points in the first camera's frame.
        K: (B, 3, 3) intrinsics of the second camera.
        T: (B, 4, 4) transform from the first to the second camera.

    Returns:
        (B, N, 2) pixel coordinates (u, v).
    """
    return _transform_and_project(points, K, T)[0]


def warp(source: torch.Tensor, depth: torch.Tensor, T_target_to_source: torch.Tensor,
         K: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Synthesise the target view by sampling the source frame (inverse warping).

    Each target pixel is back-projected with the target depth, moved into the source frame by
    ``T_target_to_source`` and projected; the source is sampled there bilinearly with border
    padding.

    Args:
        source: (B, C, H, W) source image.
        depth: (B, 1, H, W) depth of the target frame.
        T_target_to_source: (B, 4, 4) maps target-frame points to source-frame points.
        K: (B, 3, 3) intrinsics shared by both frames (pixels at H×W).

    Returns:
        warped (B, C, H, W) and valid (B, 1, H, W) bool: the point is in front of the source
        camera and projects inside the source image.
    """
    if source.dim() != 4 or source.shape[-2:] != depth.shape[-2:]:
        raise UserError(f"warp: source {tuple(source.shape)} and depth {tuple(depth.shape)} "
                        "must be (B, C, H, W) and (B, 1, H, W) of the same size")
    batch, _, height, width = depth.shape
    # Pixel coordinates need float32 at least: bf16 resolves only ~2 px at 320 px width, so
    # the geometry runs outside autocast in full precision.
    dtype = torch.promote_types(depth.dtype, torch.float32)
    with torch.autocast(device_type=depth.device.type, enabled=False):
        depth32, K32 = depth.to(dtype), K.to(dtype)
        points = backproject(depth32, torch.linalg.inv(K32))
        uv, z = _transform_and_project(points, K32, T_target_to_source.to(dtype))
        u, v = uv[..., 0], uv[..., 1]
    # Inside the image = inside the area its pixels cover, [−0.5, W − 0.5] (robust to rounding).
    valid = ((z > DEPTH_EPS) & (u >= -0.5) & (u <= width - 0.5)
             & (v >= -0.5) & (v <= height - 0.5))
    # max(…, 1) keeps 1-pixel-wide images finite.
    norm = torch.stack([2.0 * u / max(width - 1, 1) - 1.0, 2.0 * v / max(height - 1, 1) - 1.0], -1)
    grid = norm.reshape(batch, height, width, 2)
    with torch.autocast(device_type=source.device.type, enabled=False):
        warped = F.grid_sample(source.to(dtype), grid, mode="bilinear", padding_mode="border",
                               align_corners=True)
    return warped.to(source.dtype), valid.reshape(batch, 1, height, width)


def intrinsics_from_fov(width: int, height: int, fov_degrees: float) -> np.ndarray:
    """Pinhole intrinsics K (3, 3) float32 of a ``width`` x ``height`` image whose horizontal
    field of view is ``fov_degrees``: square pixels, the principal point at the centre."""
    f = (width / 2) / math.tan(math.radians(fov_degrees) / 2)
    return np.array([[f, 0, width / 2], [0, f, height / 2], [0, 0, 1]], dtype=np.float32)
