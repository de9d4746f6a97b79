"""The generic folder format (docs/datasets.md): reader and writer.

    ROOT/calib.json                 {"fx":…, "fy":…, "cx":…, "cy":…}  pixels, for the stored size
    ROOT/<split>.txt                lines "<sequence> <frame>"
    ROOT/<sequence>/rgb/<frame:06d>.png     8-bit RGB
    ROOT/<sequence>/depth/<frame:06d>.png   16-bit PNG, metres × 256, 0 = no ground truth
    ROOT/<sequence>/speed.txt       optional: distance travelled since the previous frame (metres),
                                    one value per line (line i = frame i) or "frame value" pairs
    ROOT/<sequence>/calib.json      optional per-sequence override
    ROOT/<sequence>/condition.txt   optional: day / night / fog / rain (our addition)
    ROOT/<sequence>/moving/<frame:06d>.png  optional: 1-bit mask of pixels on moving objects
                                    (our addition; the sample's ``moving`` key, for analysis)
    ROOT/<sequence>/meta.json       optional: how a synthetic sequence was made (not read)
"""
from __future__ import annotations

import json
import logging
import math
import re
from pathlib import Path

import numpy as np
import torch
from PIL import Image

from physdepth.config import excerpt, show
from physdepth.data.readers.triplets import check_names
from physdepth.data.sample import clean_depth, make_sample
from physdepth.data.transforms import resize_with_K
from physdepth.errors import DataError
from physdepth.files.atomic import write_atomic
from physdepth.files.images import load_rgb

log = logging.getLogger(__name__)
IMAGE_EXTS = (".png", ".jpg", ".jpeg")
_FRAME = re.compile(r"-?[0-9]{1,18}")   # ASCII digits: str.isdigit() also says yes to '²'


def _read_text(path: Path, what: str) -> str:
    """A small text file's content; DataError naming it when it is not UTF-8 text."""
    try:
        return path.read_text()
    except UnicodeDecodeError as exc:
        raise DataError(f"{path}: {what} is not a text file ({excerpt(str(exc), 120)})") from None


def read_calib(path: Path) -> np.ndarray:
    """Read calib.json into a 3×3 K; refuses missing keys and non-positive focal lengths."""
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise DataError(f"{path}: calibration file not found") from None
    except RecursionError:
        raise DataError(f"{path}: not valid JSON (nested too deeply)") from None
    except ValueError as exc:  # JSONDecodeError, UnicodeDecodeError, an integer of 5000 digits
        raise DataError(f"{path}: not valid JSON ({excerpt(str(exc), 120)})") from None
    except OSError as exc:
        raise DataError(f"{path}: cannot read calibration file ({exc.strerror or exc})") from None
    if not isinstance(data, dict):
        raise DataError(f"{path}: expected an object with fx, fy, cx, cy")
    try:
        fx, fy, cx, cy = (float(data[k]) for k in ("fx", "fy", "cx", "cy"))
    except KeyError as exc:
        raise DataError(f"{path}: missing key {exc.args[0]!r} (need fx, fy, cx, cy)") from None
    except (TypeError, ValueError, OverflowError):
        raise DataError(f"{path}: fx, fy, cx, cy must be numbers") from None
    with np.errstate(over="ignore"):  # checked in float32, as it is used: 1e-84 is 0 there, 1e39 inf
        K = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]], dtype=np.float32)
    if not np.isfinite(K).all() or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise DataError(f"{path}: focal lengths must be positive and finite and fx, fy, cx, cy within "
                        f"float32 (fx={fx}, fy={fy}, cx={cx}, cy={cy})")
    return K


def _png_array(path: Path, what: str) -> np.ndarray:
    """The pixels of a PNG (PIL reads it as a PNG or not at all); DataError naming ``what``."""
    try:
        with Image.open(path, formats=["PNG"]) as img:
            return np.asarray(img)
    except (OSError, SyntaxError, ValueError) as exc:
        raise DataError(f"{path}: cannot decode {what} PNG ({exc})") from exc


def read_depth_png(path: Path) -> np.ndarray:
    """16-bit PNG (metres × 256, 0 = none) → float32 metres; PIL reads it as a PNG or not at all."""
    arr = _png_array(path, "depth")
    if arr.dtype not in (np.uint16, np.int32, np.uint32, np.int64):
        raise DataError(f"{path}: depth PNG must be 16-bit (metres × 256), got {arr.dtype}")
    return clean_depth(arr.astype(np.float32) / 256.0, str(path))


def read_moving_png(path: Path) -> np.ndarray:
    """A moving mask PNG → (H, W) bool (any non-zero pixel is moving)."""
    arr = _png_array(path, "moving-mask")
    if arr.ndim != 2:
        raise DataError(f"{path}: a moving mask must be a single-channel PNG, got shape {arr.shape}")
    return arr != 0


def read_speed(path: Path) -> dict[int, float]:
    """speed.txt → {frame: metres since previous frame}; NaN = unknown, a negative or infinite
    distance is refused."""
    out: dict[int, float] = {}
    for lineno, line in enumerate(_read_text(path, "speed file").splitlines(), 1):
        parts = line.split("#", 1)[0].split()
        if not parts:
            continue
        try:
            if len(parts) == 1:
                frame, distance = len(out), float(parts[0])
            elif len(parts) == 2:
                frame, distance = int(parts[0]), float(parts[1])
            else:
                raise ValueError
        except ValueError:
            raise DataError(f"{path}:{lineno}: expected 'metres' or 'frame metres', got {show(line.strip())}") from None
        if math.isinf(distance) or distance < 0:
            raise DataError(f"{path}:{lineno}: distance {distance} m: must be a finite number of metres "
                            ">= 0 (or nan: unknown)")
        out[frame] = distance
    return out


def read_split(path: Path) -> list[tuple[str, int]]:
    """<split>.txt → [(sequence, frame)]; blank lines and '#' comments are skipped."""
    if not path.is_file():
        raise DataError(f"{path}: split file not found")
    entries = []
    for lineno, line in enumerate(_read_text(path, "split file").splitlines(), 1):
        parts = line.split("#", 1)[0].split()
        if not parts:
            continue
        if len(parts) != 2 or not _FRAME.fullmatch(parts[1]):
            raise DataError(f"{path}:{lineno}: expected '<sequence> <frame>', got {show(line.strip())}")
        check_names(parts[:1], f"{path}:{lineno}")
        entries.append((parts[0], int(parts[1])))
    if not entries:
        raise DataError(f"{path}: split file lists no frames")
    return entries


def _find_image(seq_dir: Path, frame: int) -> Path | None:
    for ext in IMAGE_EXTS:
        p = seq_dir / "rgb" / f"{frame:06d}{ext}"
        if p.is_file():
            return p
    return None


class FolderDataset(torch.utils.data.Dataset):
    """Reads the generic folder format; samples are resized to (height, width) with K scaled.

    With `with_sources=True` (training) each sample needs frames t−1 and t+1: entries without
    both neighbours are skipped and counted (`self.skipped`); otherwise (evaluation) sources are
    not loaded. A split line naming a missing image is an error naming the file and line.
    """

    def __init__(self, root: str | Path, split: str = "train", height: int = 96, width: int = 320,
                 with_sources: bool = True, condition: str | None = None):
        self.root = Path(root)
        if not self.root.is_dir():
            raise DataError(f"{self.root}: data folder not found")
        self.height, self.width, self.with_sources = height, width, with_sources
        split_path = self.root / f"{split}.txt"
        self.entries: list[tuple[str, int, Path, list[Path]]] = []
        self.skipped = 0
        self._calib: dict[str, np.ndarray] = {}
        self._speed: dict[str, dict[int, float]] = {}
        self._condition: dict[str, str] = {}
        for lineno, (seq, frame) in enumerate(read_split(split_path), 1):
            seq_dir = self.root / seq
            img = _find_image(seq_dir, frame)
            if img is None:
                raise DataError(f"{split_path}: line {lineno} names {seq} {frame}, but "
                                f"{seq_dir / 'rgb' / f'{frame:06d}.png'} does not exist")
            sources = []
            if with_sources:
                sources = [_find_image(seq_dir, frame - 1), _find_image(seq_dir, frame + 1)]
                if None in sources:
                    self.skipped += 1
                    continue
            self._load_sequence_meta(seq, condition)
            self.entries.append((seq, frame, img, sources))
        if self.skipped:
            log.warning("%s: skipped %d of %d frames without both neighbours (t-1, t+1)",
                        split_path, self.skipped, self.skipped + len(self.entries))
        if not self.entries:
            raise DataError(f"{split_path}: no usable frames (all {self.skipped} lack neighbours)")

    def _load_sequence_meta(self, seq: str, condition: str | None) -> None:
        if seq in self._calib:
            return
        seq_dir = self.root / seq
        own = seq_dir / "calib.json"
        self._calib[seq] = read_calib(own if own.is_file() else self.root / "calib.json")
        speed = seq_dir / "speed.txt"
        self._speed[seq] = read_speed(speed) if speed.is_file() else {}
        cond = seq_dir / "condition.txt"
        self._condition[seq] = condition or (cond.read_text().strip() if cond.is_file() else "unknown")

    def __len__(self) -> int:
        return len(self.entries)

    def _beside(self, seq: str, folder: str, frame: int, read, size: tuple[int, int],
                what: str) -> np.ndarray | None:
        """The frame's optional array in ``seq/folder/`` (depth, moving mask), checked to have its
        image's size (an error names it ``what``); None when the file is absent."""
        path = self.root / seq / folder / f"{frame:06d}.png"
        if not path.is_file():
            return None
        array = read(path)
        if array.shape != size:
            raise DataError(f"{path}: {what} size {array.shape[1]}x{array.shape[0]} differs from its image "
                            f"({size[1]}x{size[0]})")
        return array

    def __getitem__(self, index: int) -> dict:
        seq, frame, img_path, src_paths = self.entries[index]
        image = load_rgb(img_path)
        h0, w0 = image.shape[:2]
        image, K = resize_with_K(image, self._calib[seq], self.height, self.width)
        sources = []
        for p in src_paths:
            src = load_rgb(p)
            if src.shape[:2] != (h0, w0):
                raise DataError(f"{p}: size {src.shape[1]}x{src.shape[0]} differs from {img_path} ({w0}x{h0})")
            sources.append(resize_with_K(src, K, self.height, self.width)[0])
        speed = self._speed[seq]
        distance = [speed.get(frame, math.nan), speed.get(frame + 1, math.nan)] if src_paths else []
        depth = self._beside(seq, "depth", frame, read_depth_png, (h0, w0), "depth")
        moving = self._beside(seq, "moving", frame, read_moving_png, (h0, w0), "mask")
        if moving is not None:  # nearest neighbour: a mask stays a mask
            moving = np.asarray(Image.fromarray(moving).resize((self.width, self.height), Image.NEAREST))
        return make_sample(image, sources, K, distance, depth, self._condition[seq], f"{seq}/{frame:06d}",
                           moving=moving)


# ----------------------------------------------------------------------------------- writer
def write_calib(path: str | Path, K: np.ndarray) -> None:
    """Write K as calib.json (fx, fy, cx, cy)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    data = {"fx": float(K[0, 0]), "fy": float(K[1, 1]), "cx": float(K[0, 2]), "cy": float(K[1, 2])}
    write_atomic(path, lambda p: p.write_text(json.dumps(data, indent=1)))


def write_frame(root: str | Path, sequence: str, frame: int, rgb: np.ndarray,
                depth: np.ndarray | None = None) -> None:
    """Write one frame: rgb (H, W, 3) uint8 or float in [0, 1]; depth metres (0 / inf = none)."""
    seq_dir = Path(root) / sequence
    (seq_dir / "rgb").mkdir(parents=True, exist_ok=True)
    if rgb.dtype != np.uint8:
        rgb = np.clip(rgb * 255.0 + 0.5, 0, 255).astype(np.uint8)
    write_atomic(seq_dir / "rgb" / f"{frame:06d}.png", lambda p: Image.fromarray(rgb).save(p, format="PNG"))
    if depth is not None:
        (seq_dir / "depth").mkdir(exist_ok=True)
        d = np.where(np.isfinite(depth) & (depth > 0), depth, 0.0)
        d16 = np.clip(np.round(d * 256.0), 0, 65535).astype(np.uint16)
        write_atomic(seq_dir / "depth" / f"{frame:06d}.png",
                     lambda p: Image.fromarray(d16).save(p, format="PNG"))


def write_moving(root: str | Path, sequence: str, frame: int, mask: np.ndarray) -> None:
    """Write a frame's moving mask (H, W) bool as a 1-bit PNG under <sequence>/moving/."""
    seq_dir = Path(root) / sequence / "moving"
    seq_dir.mkdir(parents=True, exist_ok=True)
    img = Image.fromarray(np.asarray(mask, bool))
    write_atomic(seq_dir / f"{frame:06d}.png", lambda p: img.save(p, format="PNG"))


def write_sequence_meta(root: str | Path, sequence: str, distances: list[float],
                        condition: str | None = None) -> None:
    """speed.txt (line i = metres travelled from frame i−1 to frame i) and condition.txt."""
    seq_dir = Path(root) / sequence
    seq_dir.mkdir(parents=True, exist_ok=True)
    text = "".join(f"{i} {d:.6f}\n" for i, d in enumerate(distances))
    write_atomic(seq_dir / "speed.txt", lambda p: p.write_text(text))
    if condition:
        write_atomic(seq_dir / "condition.txt", lambda p: p.write_text(condition + "\n"))


def write_split(root: str | Path, split: str, entries: list[tuple[str, int]]) -> None:
    """Write <split>.txt with '<sequence> <frame>' lines."""
    path = Path(root) / f"{split}.txt"
    path.parent.mkdir(parents=True, exist_ok=True)
    write_atomic(path, lambda p: p.write_text("".join(f"{s} {f}\n" for s, f in entries)))
