"""`physdepth predict`: depth for images, folders and video files."""
from __future__ import annotations

import argparse
import logging
import math
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from ..errors import DataError, UserError

log = logging.getLogger(__name__)

IMAGE_EXTS = {".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp"}
VIDEO_EXTS = {".mp4", ".avi", ".mov", ".mkv", ".webm", ".m4v"}


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--checkpoint", required=True, help="run directory, .safetensors, .ckpt or .onnx")
    p.add_argument("inputs", nargs="+", metavar="INPUT", help="images, folders of images, or video files")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--ply", action="store_true", help="also write a .ply point cloud per frame")
    p.add_argument("--intrinsics", help="fx,fy,cx,cy in pixels of the input image (for --ply); "
                   "default: from --fov")
    p.add_argument("--fov", type=float, default=60.0, help="horizontal field of view in degrees when "
                   "--intrinsics is not given (default 60)")
    p.add_argument("--every", type=int, default=1, help="video: predict every N-th frame")


def _frames(inputs: list[str], every: int, skipped: list[str] | None = None) -> Iterator[tuple[str, np.ndarray]]:
    """(output stem, RGB uint8 frame) for every image and video frame, in order.

    An unreadable image inside a folder is skipped with a warning and its message appended to
    `skipped` (one bad file must not stop a long run); a named image that cannot be read is an
    error (run() checks named images before anything is written)."""
    from ..data.sample import load_rgb
    for item in inputs:
        path = Path(item)
        if path.is_dir():
            files = sorted(f for f in path.iterdir() if f.suffix.lower() in IMAGE_EXTS)
            if not files:
                raise UserError(f"{path}: folder has no images ({', '.join(sorted(IMAGE_EXTS))})")
            for f in files:
                try:
                    rgb = load_rgb(f)
                except DataError as exc:
                    log.warning("skipped: %s", exc)
                    if skipped is not None:
                        skipped.append(str(exc))
                    continue
                yield f"{path.name}/{f.stem}", (rgb * 255 + 0.5).astype(np.uint8)
        elif path.suffix.lower() in VIDEO_EXTS:
            yield from _video_frames(path, every)
        elif path.is_file():
            yield path.stem, (load_rgb(path) * 255 + 0.5).astype(np.uint8)
        else:
            raise UserError(f"{path}: input not found")


def _video_frames(path: Path, every: int) -> Iterator[tuple[str, np.ndarray]]:
    import cv2
    if not path.is_file():
        raise UserError(f"{path}: video not found")
    cap = cv2.VideoCapture(str(path))
    ok, frame = cap.read() if cap.isOpened() else (False, None)
    if not ok:
        cap.release()
        raise UserError(f"{path}: cannot decode video (not a video, or a codec OpenCV lacks)")
    index = 0
    try:
        while ok:
            if index % every == 0:
                yield f"{path.stem}/{index:06d}", cv2.cvtColor(frame, cv2.COLOR_BGR2RGB)
            ok, frame = cap.read()
            index += 1
    finally:
        cap.release()


def _intrinsics(args: argparse.Namespace, h: int, w: int) -> np.ndarray:
    if args.intrinsics:
        try:
            fx, fy, cx, cy = (float(v) for v in args.intrinsics.split(","))
        except ValueError:
            raise UserError(f"--intrinsics {args.intrinsics!r}: expected four numbers fx,fy,cx,cy") from None
        if fx <= 0 or fy <= 0:
            raise UserError(f"--intrinsics {args.intrinsics!r}: focal lengths must be positive")
    else:
        if not 1 < args.fov < 179:
            raise UserError(f"--fov {args.fov}: must be between 1 and 179 degrees")
        fx = fy = (w / 2) / math.tan(math.radians(args.fov) / 2)
        cx, cy = w / 2, h / 2
    return np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]], dtype=np.float32)


def run(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from ..inference import load
    from ..viz import save_depth_outputs
    if args.every < 1:
        raise UserError(f"--every {args.every}: must be at least 1")
    from ..data.sample import load_rgb
    if args.intrinsics or args.ply:
        _intrinsics(args, 1, 1)  # refuse malformed --intrinsics / --fov before any work
    for item in args.inputs:  # refuse before writing anything
        if not Path(item).exists():
            raise UserError(f"{item}: input not found")
    predictor = load(args.checkpoint)
    for item in args.inputs:  # a named image that cannot be read is refused before any output
        path = Path(item)
        if path.is_file() and path.suffix.lower() not in VIDEO_EXTS:
            load_rgb(path)
    out = Path(args.out)
    scale = "metric (velocity-supervised, metres)" if predictor.metric else \
        "relative (up to scale: align with median scaling)"
    print(f"physdepth predict: model {predictor.name}, depth is {scale}")
    count = 0
    K_used = None
    skipped: list[str] = []
    for stem, rgb in tqdm(_frames(args.inputs, args.every, skipped), desc="predict", unit="frame",
                          disable=None):
        depth = predictor.predict(rgb)
        K = _intrinsics(args, *depth.shape) if args.ply else None
        K_used = K if K is not None else K_used
        save_depth_outputs(out / stem, depth, rgb, K)
        count += 1
    if skipped:
        if not count:
            raise UserError(f"no readable image among the inputs ({len(skipped)} skipped; first: {skipped[0]})")
        print(f"skipped {len(skipped)} unreadable image(s) in folders (named in the warnings above)")
    print(f"wrote {count} frame(s) to {out}/ (<name>_depth.png colour map, _depth.npy float32 metres, "
          f"_depth16.png uint16 metres×256{', .ply point cloud' if args.ply else ''})")
    if K_used is not None:
        print(f"point-cloud intrinsics: fx={K_used[0,0]:.2f} fy={K_used[1,1]:.2f} cx={K_used[0,2]:.2f} cy={K_used[1,2]:.2f}")
    return 0
