"""Images and video for inference: camera photos read the way they are meant to be seen (EXIF
orientation applied), video read and written frame by frame (constant memory on long clips),
and depth colour maps with a fixed range so that a depth video does not flicker.
"""
from __future__ import annotations

import os
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .errors import DataError, UserError

VIDEO_MODES = ("side-by-side", "depth", "none")
# The still-image formats the project reads (README: PNG, JPEG, BMP, TIFF, WebP; MPO is the
# multi-picture JPEG many phone cameras write). PIL is only ever asked for these: its other
# ~40 decoders (EPS runs Ghostscript, for one) are attack surface nobody here needs.
IMAGE_FORMATS = ("PNG", "JPEG", "MPO", "BMP", "TIFF", "WEBP")
IMAGE_FORMAT_NAMES = "PNG, JPEG, BMP, TIFF or WebP"
# EXIF orientation tag values → the numpy operation on an (H, W, C) array that shows the image
# upright (the same as PIL.ImageOps.exif_transpose).
_ORIENT = {
    2: lambda a: a[:, ::-1],
    3: lambda a: a[::-1, ::-1],
    4: lambda a: a[::-1],
    5: lambda a: a.transpose(1, 0, 2),
    6: lambda a: np.rot90(a, -1),
    7: lambda a: a[::-1, ::-1].transpose(1, 0, 2),
    8: lambda a: np.rot90(a, 1),
}


def exif_orientation(path: str | Path) -> int:
    """The EXIF orientation tag of an image file (1 = upright or none)."""
    from PIL import Image
    try:
        with Image.open(path, formats=_registered_formats()) as img:
            return int(img.getexif().get(0x0112, 1) or 1)
    except Exception:  # noqa: BLE001 (no / broken EXIF: upright)
        return 1


def check_image_format(path: str | Path) -> None:
    """Refuse (DataError naming the file) a file that none of IMAGE_FORMATS recognises, before
    any other PIL decoder sees it. A missing or empty file is left to `load_rgb`'s messages."""
    from PIL import Image, UnidentifiedImageError
    path = Path(path)
    if not path.is_file() or path.stat().st_size == 0:
        return
    try:
        with Image.open(path, formats=_registered_formats()):
            pass
    except UnidentifiedImageError:
        raise DataError(f"{path}: cannot decode image (not a {IMAGE_FORMAT_NAMES} file; other "
                        "formats are not read)") from None
    except Image.DecompressionBombError:
        pass  # load_rgb refuses it with its size message
    except (OSError, SyntaxError, ValueError) as exc:
        raise DataError(f"{path}: cannot decode image ({str(exc).splitlines()[0] if str(exc) else type(exc).__name__})") from None


def _registered_formats() -> list[str]:
    """IMAGE_FORMATS that this PIL build can open. Image.open(formats=...) raises KeyError for a
    name whose plugin is not registered yet (MPO, WEBP before Image.init()), or not built in."""
    from PIL import Image
    Image.init()  # registers every plugin; only the ones named below are ever asked to open
    return [f for f in IMAGE_FORMATS if f in Image.OPEN]


def read_image(path: str | Path) -> np.ndarray:
    """An image file as uint8 RGB (H, W, 3), upright (EXIF orientation applied).

    Only IMAGE_FORMATS are read (checked from the content, not the name); decoding, size limits
    and conversions (grayscale, palette, RGBA, 16-bit) are those of
    `physdepth.data.sample.load_rgb`; an unreadable file raises DataError naming it."""
    from .data.sample import load_rgb
    check_image_format(path)
    rgb = load_rgb(path)
    op = _ORIENT.get(exif_orientation(path))
    if op is not None:
        rgb = op(rgb)
    return np.ascontiguousarray((rgb * 255 + 0.5).astype(np.uint8))


# --------------------------------------------------------------------------- colour maps
def inverse_depth_range(depth: np.ndarray, percentile: float = 95.0) -> tuple[float, float]:
    """(lo, hi) of inverse depth used by `colorize_fixed` (as viz.colorize_depth computes it)."""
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


def side_by_side(rgb: np.ndarray, depth_rgb: np.ndarray) -> np.ndarray:
    """RGB frame and its depth colour map next to each other (same height)."""
    return np.concatenate([rgb, depth_rgb], axis=1)


# --------------------------------------------------------------------------- video in
def check_frame_size(path: str | Path, frame: np.ndarray, index: int) -> None:
    """The still images' pixel limit (physdepth.data.sample.MAX_PIXELS) for one video frame."""
    from .data import sample
    h, w = frame.shape[:2]
    if w * h > sample.MAX_PIXELS:
        raise UserError(f"{path}: frame {index} is {w}x{h} ({w * h / 1e6:.1f} MP), above the "
                        f"{sample.MAX_PIXELS / 1e6:g} MP limit (physdepth.data.sample.MAX_PIXELS); "
                        "downscale the video first")


@dataclass
class VideoInfo:
    frames: int          # as the container reports it (0 when unknown)
    fps: float
    width: int
    height: int


def probe_video(path: str | Path) -> VideoInfo:
    """Frame count, frame rate and size of a video; UserError when OpenCV cannot decode it."""
    import cv2
    path = Path(path)
    if not path.is_file():
        raise UserError(f"{path}: video not found")
    cap = cv2.VideoCapture(str(path))
    try:
        ok, frame = cap.read() if cap.isOpened() else (False, None)
        if not ok:
            raise UserError(f"{path}: cannot decode video (not a video, or a codec OpenCV lacks)")
        check_frame_size(path, frame, 0)
        fps = float(cap.get(cv2.CAP_PROP_FPS) or 0.0)
        count = int(cap.get(cv2.CAP_PROP_FRAME_COUNT) or 0)
        return VideoInfo(max(count, 0), fps if 0 < fps < 1000 else 25.0, frame.shape[1], frame.shape[0])
    finally:
        cap.release()


def iter_video(path: str | Path, every: int = 1) -> Iterator[tuple[int, np.ndarray]]:
    """(frame index, RGB uint8 frame) for every `every`-th frame, decoded one at a time.

    Every decoded frame (skipped ones too: they cost the same memory) is held to the still
    images' pixel limit before it is yielded: a clip may change resolution after frame 0."""
    import cv2
    path = Path(path)
    cap = cv2.VideoCapture(str(path))
    ok, frame = cap.read() if cap.isOpened() else (False, None)
    if not ok:
        cap.release()
        raise UserError(f"{path}: cannot decode video (not a video, or a codec OpenCV lacks)")
    index = 0
    try:
        while ok:
            check_frame_size(path, frame, index)
            if index % every == 0:
                yield index, cv2.cvtColor(frame, cv2.COLOR_BGR2RGB)
            ok, frame = cap.read()
            index += 1
    finally:
        cap.release()


# --------------------------------------------------------------------------- video out
class DepthVideoWriter:
    """Writes an MP4 (MPEG-4 part 2, 'mp4v', which OpenCV reads everywhere) frame by frame.

    The file appears at `path` only on `close()` after success (written under a temporary name
    in the same folder); `abort()` or an exception inside a ``with`` block removes it.
    mode ``side-by-side``: RGB | depth colour map; ``depth``: the colour map alone. The colour
    range (inverse depth) is fixed from the first frame so the video does not flicker."""

    def __init__(self, path: str | Path, fps: float, mode: str = "side-by-side"):
        if mode not in ("side-by-side", "depth"):
            raise UserError(f"--video-out {mode!r}: expected side-by-side, depth or none")
        self.path, self.fps, self.mode = Path(path), float(fps), mode
        self.tmp = self.path.with_name(f".{self.path.stem}.tmp{os.getpid()}.mp4")
        self.writer = None
        self.range: tuple[float, float] | None = None
        self.count = 0

    def write(self, rgb: np.ndarray, depth: np.ndarray) -> None:
        import cv2
        if self.range is None:
            self.range = inverse_depth_range(depth)
        colour = colorize_fixed(depth, *self.range)
        frame = side_by_side(rgb, colour) if self.mode == "side-by-side" else colour
        h, w = frame.shape[:2]
        if self.writer is None:
            self.size = (w - w % 2, h - h % 2)   # even sizes: what most MP4 players expect
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self.writer = cv2.VideoWriter(str(self.tmp), cv2.VideoWriter_fourcc(*"mp4v"),
                                          self.fps, self.size)
            if not self.writer.isOpened():
                raise UserError(f"{self.path}: OpenCV cannot write MP4 video here")
        if (w - w % 2, h - h % 2) != self.size:   # a resolution change inside the clip
            frame = cv2.resize(frame, self.size, interpolation=cv2.INTER_AREA)
        self.writer.write(cv2.cvtColor(np.ascontiguousarray(frame[:self.size[1], :self.size[0]]),
                                       cv2.COLOR_RGB2BGR))
        self.count += 1

    def close(self) -> Path | None:
        if self.writer is None:
            return None
        self.writer.release()
        self.writer = None
        try:
            from .io import check_regular_target
            check_regular_target(self.path)  # never swap a device / FIFO for the video
        except UserError:
            self.tmp.unlink(missing_ok=True)
            raise
        os.replace(self.tmp, self.path)
        return self.path

    def abort(self) -> None:
        if self.writer is not None:
            self.writer.release()
            self.writer = None
        self.tmp.unlink(missing_ok=True)

    def __enter__(self) -> DepthVideoWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()


def to_browser_mp4(path: str | Path) -> Path:
    """Re-encode an MP4 to H.264 (playable in browsers) with the ffmpeg binary of the
    `imageio-ffmpeg` package (or ffmpeg on PATH) when one is available; else return the file
    unchanged."""
    import shutil
    import subprocess
    path = Path(path)
    exe = None
    try:
        import imageio_ffmpeg
        exe = imageio_ffmpeg.get_ffmpeg_exe()
    except Exception:  # noqa: BLE001 (not installed / no binary)
        exe = shutil.which("ffmpeg")
    if not exe:
        return path
    out = path.with_name(path.stem + "_h264.mp4")
    cmd = [exe, "-y", "-loglevel", "error", "-i", str(path), "-c:v", "libx264", "-pix_fmt", "yuv420p",
           "-preset", "veryfast", "-movflags", "+faststart", str(out)]
    try:
        subprocess.run(cmd, check=True, capture_output=True, timeout=600)
    except (subprocess.SubprocessError, OSError):
        out.unlink(missing_ok=True)
        return path
    return out


__all__ = ["read_image", "check_image_format", "check_frame_size", "IMAGE_FORMATS", "exif_orientation", "colorize_fixed", "inverse_depth_range", "side_by_side",
           "probe_video", "iter_video", "DepthVideoWriter", "to_browser_mp4", "VideoInfo",
           "VIDEO_MODES", "DataError"]
