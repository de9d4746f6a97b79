"""Depth outputs people can look at and numbers they can use: colour maps, raw metres, point clouds.
Every file is written under a temporary name and renamed when complete."""
from __future__ import annotations

from pathlib import Path

import numpy as np
from PIL import Image

from physdepth.files.atomic import write_atomic


def inverse_depth_range(depth: np.ndarray, percentile: float = 95.0) -> tuple[float, float]:
    """(lo, hi) of inverse depth for `colorize_fixed`: the nearest point and the ``percentile``."""
    depth = np.asarray(depth, dtype=np.float32)
    valid = np.isfinite(depth) & (depth > 0)
    if not valid.any():
        return 0.0, 1.0
    inv = 1.0 / depth[valid]
    return float(inv.min()), float(np.percentile(inv, percentile))


def colorize_fixed(depth: np.ndarray, lo: float, hi: float, cmap: str = "magma") -> np.ndarray:
    """Colour map of inverse depth (near = bright) with a fixed range, (H, W) → (H, W, 3) uint8."""
    from matplotlib import colormaps
    depth = np.asarray(depth, dtype=np.float32)
    valid = np.isfinite(depth) & (depth > 0)
    inv = np.zeros_like(depth)
    inv[valid] = 1.0 / depth[valid]
    norm = np.clip((inv - lo) / max(hi - lo, 1e-8), 0, 1)
    rgb = (colormaps[cmap](norm)[..., :3] * 255).astype(np.uint8)
    rgb[~valid] = 0
    return rgb


def colorize_depth(depth: np.ndarray, vmax_percentile: float = 95.0) -> np.ndarray:
    """Magma colour map of inverse depth (near = bright), (H, W) metres → (H, W, 3) uint8, its
    range from this map (:func:`inverse_depth_range`)."""
    return colorize_fixed(depth, *inverse_depth_range(depth, vmax_percentile))


def save_png(path: str | Path, array: np.ndarray) -> None:
    """Write an image array (uint8 RGB or uint16 gray) as PNG atomically."""
    write_atomic(Path(path), lambda p: Image.fromarray(array).save(p, format="PNG"))


def save_depth_outputs(stem: str | Path, depth: np.ndarray, rgb: np.ndarray | None = None,
                       K: np.ndarray | None = None) -> list[Path]:
    """Write `<stem>_depth.png` (colour map), `<stem>_depth.npy` (float32 metres),
    `<stem>_depth16.png` (uint16 metres × 256) and, when K is given, `<stem>.ply`."""
    stem = Path(stem)
    depth = np.asarray(depth, dtype=np.float32)
    paths = [stem.with_name(stem.name + "_depth.png"), stem.with_name(stem.name + "_depth.npy"),
             stem.with_name(stem.name + "_depth16.png")]
    save_png(paths[0], colorize_depth(depth))
    write_atomic(paths[1], lambda p: np.save(open(p, "wb"), depth))
    save_png(paths[2], np.clip(np.round(depth * 256.0), 0, 65535).astype(np.uint16))
    if K is not None:
        paths.append(stem.with_name(stem.name + ".ply"))
        write_ply(paths[-1], depth, K, rgb)
    return paths


def depth_to_points(depth: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Back-project a z-depth map with intrinsics K into camera-frame points (N, 3), x right,
    y down, z forward; pixels without depth are dropped."""
    h, w = depth.shape
    v, u = np.mgrid[0:h, 0:w].astype(np.float32)
    z = depth
    x = (u - K[0, 2]) / K[0, 0] * z
    y = (v - K[1, 2]) / K[1, 1] * z
    pts = np.stack([x, y, z], axis=-1).reshape(-1, 3)
    return pts[(np.isfinite(z) & (z > 0)).reshape(-1)]


def write_ply(path: str | Path, depth: np.ndarray, K: np.ndarray, rgb: np.ndarray | None = None) -> None:
    """Binary little-endian PLY point cloud of a depth map (coloured when rgb (H, W, 3) uint8 is given)."""
    valid = (np.isfinite(depth) & (depth > 0)).reshape(-1)
    pts = depth_to_points(depth, K).astype("<f4")
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    if rgb is not None:
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    data = np.empty(len(pts), dtype=fields)
    data["x"], data["y"], data["z"] = pts[:, 0], pts[:, 1], pts[:, 2]
    if rgb is not None:
        cols = rgb.reshape(-1, 3)[valid]
        data["red"], data["green"], data["blue"] = cols[:, 0], cols[:, 1], cols[:, 2]
    props = "".join(f"property {'float' if t == '<f4' else 'uchar'} {n}\n" for n, t in fields)
    header = (f"ply\nformat binary_little_endian 1.0\ncomment physdepth fx={K[0,0]:.3f} fy={K[1,1]:.3f} "
              f"cx={K[0,2]:.3f} cy={K[1,2]:.3f}\nelement vertex {len(data)}\n{props}end_header\n")

    def write(p: Path) -> None:
        with open(p, "wb") as f:
            f.write(header.encode("ascii"))
            f.write(data.tobytes())
    write_atomic(Path(path), write)
