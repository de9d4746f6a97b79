"""Video for inference: read and written frame by frame (constant memory on long clips), each
depth frame coloured with the first frame's range (files.depthmaps) so that the video does not
flicker."""
from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from physdepth.errors import UserError
from physdepth.files import images
from physdepth.files.atomic import move_into_place, temp_beside
from physdepth.files.depthmaps import colorize_fixed, inverse_depth_range

VIDEO_MODES = ("side-by-side", "depth", "none")
def side_by_side(rgb: np.ndarray, depth_rgb: np.ndarray) -> np.ndarray:
    """RGB frame and its depth colour map next to each other (same height)."""
    return np.concatenate([rgb, depth_rgb], axis=1)


# --------------------------------------------------------------------------- video in
def check_frame_size(path: str | Path, frame: np.ndarray, index: int) -> None:
    """The still images' pixel limit (physdepth.files.images.MAX_PIXELS) for one video frame."""
    h, w = frame.shape[:2]
    if w * h > images.MAX_PIXELS:
        raise UserError(f"{path}: frame {index} is {w}x{h} ({w * h / 1e6:.1f} MP), above the "
                        f"{images.MAX_PIXELS / 1e6:g} MP limit (physdepth.files.images.MAX_PIXELS); "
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
        self.tmp = temp_beside(self.path)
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
            return move_into_place(self.tmp, self.path)  # never swaps a device / FIFO for the video
        except UserError:
            self.tmp.unlink(missing_ok=True)
            raise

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
