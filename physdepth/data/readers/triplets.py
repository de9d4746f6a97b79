"""Shared machinery of the real-dataset readers (KITTI, RobotCar, nuScenes).

- split files: numbered lines, `#` comments, `-----` chunk separators, errors as `file:line`;
- frame entries (target, sources t−1 / t+1, intrinsics, distances, ground-truth key);
- the view: optional centre crop, resize to the training size, K kept consistent, ground truth
  cropped by the same box at its native resolution;
- skip accounting (`skipped`, one warning per dataset).

Every file a sample needs is checked when the dataset is built, so a missing file is reported
with the split line that names it, before any DataLoader worker starts.
"""
from __future__ import annotations

import logging
import math
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from physdepth.config import excerpt, show
from physdepth.data.sample import clean_depth, make_sample
from physdepth.data.transforms import center_crop_box, crop_intrinsics, resize_with_K, scale_intrinsics
from physdepth.errors import DataError
from physdepth.files.images import load_rgb

log = logging.getLogger(__name__)

CHUNK_BREAK = "-----"
SPLITS = ("train", "val", "test")
# Longest name a list file may give (a file name's limit, NAME_MAX): a longer one can only fail,
# and the file system says so with an OSError from every is_file() check.
MAX_NAME_BYTES = 255


def check_names(tokens: Sequence[str], where: str) -> None:
    """Refuse (DataError at `where`) a list-file token longer than MAX_NAME_BYTES."""
    for token in tokens:
        if len(token.encode("utf-8", "surrogatepass")) > MAX_NAME_BYTES:
            raise DataError(f"{where}: name {excerpt(repr(token), 60)} is longer than {MAX_NAME_BYTES} bytes")


@dataclass(frozen=True)
class Line:
    """One meaningful line of a list file: its tokens and where it came from."""

    path: Path
    lineno: int
    tokens: tuple[str, ...]

    @property
    def where(self) -> str:
        return f"{self.path}:{self.lineno}"

    @property
    def text(self) -> str:
        """The line for messages (shortened to 120 characters)."""
        return excerpt(" ".join(self.tokens), 120)


def read_chunks(path: Path, what: str = "split file") -> tuple[list[list[Line]], int]:
    """Read a list file into chunks of lines.

    Text after `#` is a comment (a line that is only a comment counts as commented out); blank
    lines are ignored; a line starting with `-----` ends a chunk (neighbours never cross it).
    Returns (chunks, number of commented-out lines).
    """
    path = Path(path)
    if not path.is_file():
        raise DataError(f"{path}: {what} not found")
    try:
        text = path.read_text()
    except UnicodeDecodeError as exc:
        raise DataError(f"{path}: {what} is not a text file ({exc})") from None
    chunks: list[list[Line]] = [[]]
    commented = 0
    for lineno, raw in enumerate(text.splitlines(), 1):
        stripped = raw.strip()
        if stripped.startswith(CHUNK_BREAK):
            chunks.append([])
            continue
        body = stripped.split("#", 1)[0].split()
        if not body:
            commented += stripped.startswith("#")
            continue
        check_names(body, f"{path}:{lineno}")
        chunks[-1].append(Line(path, lineno, tuple(body)))
    return [c for c in chunks if c], commented


def read_lines(path: Path, what: str = "split file") -> tuple[list[Line], int]:
    """Like read_chunks, flattened (for lists without chunk structure)."""
    chunks, commented = read_chunks(path, what)
    return [line for chunk in chunks for line in chunk], commented


def parse_size(value: Any, what: str) -> tuple[int, int] | None:
    """A (width, height) option from a tuple/list, 'WxH' string, or None / 'none'."""
    if value is None or (isinstance(value, str) and value.lower() in ("", "none", "off")):
        return None
    if isinstance(value, str):
        parts = value.lower().replace(",", "x").split("x")
    else:
        parts = list(value) if isinstance(value, Sequence) else [value]
    try:
        w, h = (int(p) for p in parts)
    except (TypeError, ValueError, OverflowError):
        raise DataError(f"{what}: expected WIDTHxHEIGHT (e.g. 1152x640) or none, got {show(value)}") from None
    if w <= 0 or h <= 0:
        raise DataError(f"{what}: width and height must be positive, got {show(w)}x{show(h)}")
    return w, h


def number(value: Any, what: str, positive: bool = False) -> float:
    """A numeric reader option (`min_distance=`, `max_depth=`) as a float; DataError naming it
    when it is not a number (or, with `positive`, not a positive finite one)."""
    try:
        out = float(value)
    except (TypeError, ValueError, OverflowError):
        raise DataError(f"{what}={excerpt(repr(value), 80)}: expected a number") from None
    if positive and not 0 < out < math.inf:
        raise DataError(f"{what}={out}: expected a positive number")
    return out


def check_K(K: np.ndarray, where: str) -> np.ndarray:
    """A 3×3 (or 4×4 / 3×4 homogeneous) intrinsics array → float32 3×3, refusing bad focal lengths."""
    try:
        K = np.asarray(K)
        if K.dtype.kind not in "biuf":  # strings, dates, records, complex, objects
            raise TypeError(K.dtype)
        K = K.astype(np.float64)
    except (TypeError, ValueError) as exc:
        raise DataError(f"{where}: intrinsics must be a 3x3 matrix of numbers, got {excerpt(str(exc), 80)}") from None
    if K.ndim != 2 or K.shape[0] < 3 or K.shape[1] < 3:
        raise DataError(f"{where}: intrinsics must be a 3x3 matrix, got shape {K.shape}")
    with np.errstate(over="ignore"):  # beyond float32: inf, refused below
        K = K[:3, :3].astype(np.float32)
    if not np.isfinite(K).all() or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise DataError(f"{where}: intrinsics need positive finite focal lengths, got fx={K[0, 0]}, fy={K[1, 1]}")
    return K


@dataclass(frozen=True)
class Entry:
    """One sample to serve. `K_size` = (width, height) the intrinsics belong to (None: the
    stored image size); `depth` is a reader-specific key for `load_depth`."""

    target: Path
    sources: tuple[Path, ...]
    K: np.ndarray
    name: str
    condition: str
    distance: tuple[float, ...] = ()
    depth: Any = None
    K_size: tuple[int, int] | None = None
    where: str = ""


def resolve_crop(height: int, width: int, crop: tuple[int, int] | None,
                 native: tuple[int, int] | None, where: str) -> tuple[int, int, int, int] | None:
    """Centre-crop box (top, left, crop_h, crop_w) for an image of height × width, or None.

    `crop` = (w, h) is given at the dataset's native resolution `native` = (w, h). Images stored
    smaller with the native aspect ratio get the crop scaled by the same factor; images that
    already have the crop's aspect ratio and are no larger than it are taken as pre-cropped.
    """
    if crop is None:
        return None
    cw, ch = crop

    def same_aspect(a: tuple[int, int], b: tuple[int, int]) -> bool:
        return abs(a[0] / a[1] - b[0] / b[1]) < 0.01 * (b[0] / b[1])

    if native is not None and (width, height) != native and width < native[0] \
            and same_aspect((width, height), native):
        s = width / native[0]
        cw, ch = max(1, round(cw * s)), max(1, round(ch * s))
    elif width <= cw and height <= ch and same_aspect((width, height), (cw, ch)):
        return None
    if cw > width or ch > height:
        raise DataError(f"{where}: crop {cw}x{ch} is larger than the image {width}x{height} "
                        "(pass crop=none or crop=WxH)")
    top, left = center_crop_box(height, width, ch, cw)
    return top, left, ch, cw


def crop_depth(depth: np.ndarray, box: tuple[int, int, int, int] | None,
               image_hw: tuple[int, int]) -> np.ndarray:
    """Crop ground truth by the image's crop box, mapped to the GT's own resolution."""
    if box is None:
        return depth
    top, left, ch, cw = box
    gh, gw = depth.shape
    sy, sx = gh / image_hw[0], gw / image_hw[1]
    t, l = round(top * sy), round(left * sx)
    return np.ascontiguousarray(depth[t:t + round(ch * sy), l:l + round(cw * sx)])


class SkipLog:
    """Counts skipped split entries by reason and reports them in one warning."""

    def __init__(self) -> None:
        self.reasons: Counter[str] = Counter()

    def add(self, reason: str, n: int = 1) -> None:
        if n:
            self.reasons[reason] += n

    @property
    def total(self) -> int:
        return sum(self.reasons.values())

    def warn(self, where: str, kept: int) -> None:
        if self.total:
            detail = ", ".join(f"{n} {r}" for r, n in sorted(self.reasons.items()))
            log.warning("%s: skipped %d entries (%s); %d kept", where, self.total, detail, kept)


def check_split(split: str) -> str:
    if split not in SPLITS:
        raise DataError(f"split {split!r}: expected one of {', '.join(SPLITS)}")
    return split


def collate_samples(batch: list[dict]) -> dict:
    """Default collate, except that ground-truth maps of different sizes (KITTI's dates differ
    by a few pixels) stay a list of (1, Hg, Wg) tensors instead of failing to stack."""
    from torch.utils.data import default_collate
    if not all(isinstance(s, dict) and "depth" in s for s in batch):
        return default_collate(batch)
    common = set.intersection(*(set(s) for s in batch))
    if any(len(s) != len(common) for s in batch):   # an optional key (``moving``) some samples lack
        batch = [{k: v for k, v in s.items() if k in common} for s in batch]
    shapes = {tuple(s["depth"].shape) for s in batch}
    if len(shapes) == 1:
        return default_collate(batch)
    out = default_collate([{k: v for k, v in s.items() if k != "depth"} for s in batch])
    out["depth"] = [s["depth"] for s in batch]
    return out


class TripletDataset(torch.utils.data.Dataset):
    """Base of the real-data readers: serves `self.entries` as sample dicts (docs/interfaces.md).

    Subclasses fill `self.entries` and may override `load_depth(entry)`. Per sample: read
    target (and sources), scale K to the stored size, centre crop (box from `resolve_crop`),
    resize to (height, width) with K following, crop the GT by the same box.
    """

    EVAL_PROTOCOL: dict[str, Any] = {}
    # for DataLoader(collate_fn=...): batches samples whose GT sizes differ (KITTI's dates)
    collate_fn = staticmethod(collate_samples)

    def __init__(self, height: int, width: int, with_sources: bool,
                 crop: tuple[int, int] | None = None, native_size: tuple[int, int] | None = None):
        if int(height) <= 0 or int(width) <= 0:
            raise DataError(f"image size must be positive, got {width}x{height}")
        self.height, self.width = int(height), int(width)
        self.with_sources = bool(with_sources)
        self.crop = crop
        self.native_size = native_size
        self.entries: list[Entry] = []
        self.skips = SkipLog()

    @property
    def skipped(self) -> int:
        """How many split entries were left out (commented, static, no neighbours, …)."""
        return self.skips.total

    def _finish(self, where: str) -> None:
        self.skips.warn(where, len(self.entries))
        # Where only some entries have GT, the others get empty maps of the same (native) size,
        # so default collate can batch them; a set without any GT keeps small (H, W) zeros.
        self.partial_gt = any(e.depth is not None for e in self.entries)
        if not self.entries:
            detail = ", ".join(f"{n} {r}" for r, n in self.skips.reasons.items()) or "empty"
            raise DataError(f"{where}: no usable samples ({detail})")

    def __len__(self) -> int:
        return len(self.entries)

    def load_depth(self, entry: Entry) -> np.ndarray | None:
        """Ground truth (metres, 0 = none) at its native resolution, before the crop."""
        return None

    def _view(self, image: np.ndarray, K: np.ndarray,
              box: tuple[int, int, int, int] | None) -> tuple[np.ndarray, np.ndarray]:
        if box is not None:
            top, left, ch, cw = box
            image = image[top:top + ch, left:left + cw]
            K = crop_intrinsics(K, left, top)
        return resize_with_K(image, K, self.height, self.width)

    def __getitem__(self, index: int) -> dict:
        e = self.entries[index]
        image = load_rgb(e.target)
        h0, w0 = image.shape[:2]
        K = e.K
        if e.K_size is not None and e.K_size != (w0, h0):
            K = scale_intrinsics(K, w0 / e.K_size[0], h0 / e.K_size[1])
        box = resolve_crop(h0, w0, self.crop, self.native_size, str(e.target))
        image, K_out = self._view(image, K, box)
        sources = []
        for p in e.sources:
            src = load_rgb(p)
            if src.shape[:2] != (h0, w0):
                raise DataError(f"{p}: size {src.shape[1]}x{src.shape[0]} differs from its target "
                                f"{e.target} ({w0}x{h0})")
            sources.append(self._view(src, K, box)[0])
        depth = self.load_depth(e)
        if depth is not None:
            depth = crop_depth(clean_depth(depth, e.where or str(e.target)), box, (h0, w0))
        elif getattr(self, "partial_gt", False):
            depth = np.zeros((box[2], box[3]) if box else (h0, w0), dtype=np.float32)
        distance = list(e.distance) if sources else []
        if len(distance) != len(sources):
            distance = [math.nan] * len(sources)
        return make_sample(image, sources, K_out, distance, depth, e.condition, e.name)


def load_npy(path: Path, where: str) -> np.ndarray:
    """np.load without pickles, errors naming the file."""
    try:
        return np.load(path, allow_pickle=False)
    except FileNotFoundError:
        raise DataError(f"{where}: {path} not found") from None
    except (OSError, ValueError) as exc:
        raise DataError(f"{path}: cannot read .npy ({exc})") from None


def neighbour_triplets(chunk: Sequence[Any]) -> list[tuple[Any, Any, Any] | None]:
    """For each element of a chunk, (prev, cur, next) or None at the chunk ends."""
    out: list[tuple[Any, Any, Any] | None] = []
    for i, cur in enumerate(chunk):
        out.append((chunk[i - 1], cur, chunk[i + 1]) if 0 < i < len(chunk) - 1 else None)
    return out


def is_static(distance: Sequence[float], min_distance: float) -> bool:
    """True when a known travelled distance to a source is below `min_distance` metres."""
    return any(math.isfinite(d) and d < min_distance for d in distance)

