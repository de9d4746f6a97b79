"""KITTI raw in the Monodepth2 layout (Eigen / Eigen-Zhou splits).

    ROOT/DATE/calib_cam_to_cam.txt                       P_rect_02 / P_rect_03, S_rect_02 / S_rect_03
    ROOT/DATE/DATE_drive_XXXX_sync/image_02/data/%010d.{png,jpg}   left colour camera ('l')
    ROOT/DATE/DATE_drive_XXXX_sync/image_03/data/%010d.{png,jpg}   right colour camera ('r')
    ROOT/DATE/DATE_drive_XXXX_sync/oxts/data/%010d.txt   optional: GPS/IMU, 30 numbers per file
    ROOT/DATE/DATE_drive_XXXX_sync/oxts/timestamps.txt   optional: one timestamp per frame
    ROOT/splits/<split>_files.txt                        lines 'DATE/DATE_drive_XXXX_sync FRAME l|r'
        (Monodepth2's own places are also found: splits/eigen_zhou/{train,val}_files.txt,
         splits/eigen/test_files.txt; or pass split_file=PATH)
    ground truth (test): gt_depths.npz next to the split file (key 'data', one map per test line,
         in test-file order, as Monodepth2's export_gt_depth.py writes it), or the improved
         split's 16-bit PNGs (metres × 256) DRIVE/proj_depth/groundtruth/image_02/%010d.png
         under ROOT/DATE/ or under gt_root (ROOT of the KITTI depth download, with or without
         its train/ and val/ folders).

Travelled distance: OXTS fields 8, 9, 10 (0-based) are the forward, leftward and upward
velocities (m/s); the distance between frames a and a+1 is the mean of their speeds times the
timestamp difference (trapezoid rule). Without OXTS files the distance is NaN.
"""
from __future__ import annotations

import math
import re
import zipfile
from datetime import datetime
from pathlib import Path
from typing import Any

import numpy as np

from physdepth.config import excerpt, show
from physdepth.constants import MAX_DEPTH
from physdepth.data.readers.folder import read_depth_png
from physdepth.data.readers.triplets import (Entry, Line, TripletDataset, check_K, check_split, is_static, number, parse_size,
                       read_lines)
from physdepth.data.sample import clean_depth
from physdepth.errors import DataError
from physdepth.files.safe_pickle import NPY_ERRORS, load_npz_array

SIDES = {"l": "image_02", "r": "image_03", "2": "image_02", "3": "image_03"}
IMAGE_EXTS = (".png", ".jpg", ".jpeg")
_FRAME = re.compile(r"[0-9]{1,18}")   # ASCII digits: str.isdigit() also says yes to '²'
MAX_CALIB_SIZE = 100_000              # S_rect_0X: an image side in pixels
_M2_SPLITS = {"train": "eigen_zhou/train_files.txt", "val": "eigen_zhou/val_files.txt",
              "test": "eigen/test_files.txt"}


def read_calib_file(path: Path) -> dict[str, np.ndarray]:
    """calib_cam_to_cam.txt → {key: float array}; non-numeric entries (calib_time) are dropped."""
    if not path.is_file():
        raise DataError(f"{path}: KITTI calibration file not found")
    out: dict[str, np.ndarray] = {}
    try:
        text = path.read_text()
    except UnicodeDecodeError as exc:
        raise DataError(f"{path}: KITTI calibration file is not a text file ({excerpt(str(exc), 120)})") from None
    for line in text.splitlines():
        if ":" not in line:
            continue
        key, value = line.split(":", 1)
        try:
            out[key.strip()] = np.array([float(v) for v in value.split()], dtype=np.float64)
        except ValueError:
            continue
    return out


def camera_intrinsics(calib: dict[str, np.ndarray], cam: str, path: Path) -> tuple[np.ndarray, tuple[int, int] | None]:
    """K (3×3, pixels) of rectified camera `cam` ('02' / '03') and the (w, h) it belongs to."""
    p = calib.get(f"P_rect_{cam}")
    if p is None or p.size != 12:
        raise DataError(f"{path}: missing or malformed P_rect_{cam} (need 12 numbers)")
    K = check_K(p.reshape(3, 4), f"{path} P_rect_{cam}")
    s = calib.get(f"S_rect_{cam}")
    size = None
    if s is not None and s.size == 2:
        if not (np.isfinite(s).all() and (s >= 1).all() and (s <= MAX_CALIB_SIZE).all()):
            raise DataError(f"{path}: S_rect_{cam} must be the image width and height in pixels "
                            f"(1 to {MAX_CALIB_SIZE}), got {show(s.tolist())}")
        size = (int(round(s[0])), int(round(s[1])))
    return K, size


def parse_timestamp(text: str) -> tuple[int, float]:
    """'2011-09-26 13:02:25.964389445' → (day number, seconds since midnight). Kept apart so
    differences keep their nanosecond digits (seconds since year 1 would lose them in a float)."""
    date, clock = text.strip().split(" ")
    hh, mm, ss = clock.split(":")
    try:
        seconds = int(hh) * 3600.0 + int(mm) * 60.0 + float(ss)
    except OverflowError:
        seconds = math.inf
    if not math.isfinite(seconds):
        raise ValueError(f"time {clock!r} is not finite")
    return datetime.strptime(date, "%Y-%m-%d").toordinal(), seconds


def read_oxts_speed(path: Path) -> float:
    """Speed (m/s) from one OXTS file: norm of (vf, vl, vu) at fields 8, 9, 10."""
    try:
        values = [float(v) for v in path.read_text().split()]
    except ValueError:  # UnicodeDecodeError too
        raise DataError(f"{path}:1: OXTS line must hold 30 numbers") from None
    if len(values) < 11:
        raise DataError(f"{path}:1: OXTS line has {len(values)} numbers, need at least 11")
    speed = math.hypot(values[8], values[9], values[10])  # no overflow on the way (1e200 ** 2)
    if not math.isfinite(speed):
        raise DataError(f"{path}:1: OXTS velocities (fields 8-10) must be finite, got {values[8:11]}")
    return speed


def npz_length(path: Path, key: str = "data") -> int:
    """Number of maps stored under `key` in an .npz, read from the array header only."""
    try:
        with zipfile.ZipFile(path) as zf, zf.open(f"{key}.npy") as f:
            version = np.lib.format.read_magic(f)
            read = (np.lib.format.read_array_header_1_0 if version == (1, 0)
                    else np.lib.format.read_array_header_2_0)
            shape = read(f)[0]
    except KeyError:
        raise DataError(f"{path}: no array named {key!r} (Monodepth2 stores the maps under 'data')") from None
    except (OSError, *NPY_ERRORS) as exc:
        raise DataError(f"{path}: not a readable .npz ({excerpt(str(exc), 160)})") from None
    if not shape:
        raise DataError(f"{path}: {key!r} is a scalar, expected one depth map per test image")
    if any(d < 0 for d in shape):
        raise DataError(f"{path}: {key!r} has the shape {show(shape)}, with a negative size")
    return int(shape[0])


class KittiDataset(TripletDataset):
    """KITTI raw (Monodepth2 layout); see the module docstring for the files it reads.

    Options: `split_file` (default ROOT/splits/<split>_files.txt, then Monodepth2's places),
    `gt` = auto (test: gt_depths.npz if present, else PNGs where present; train / val: PNGs
    where present) | npz | png | none, `gt_depths` (.npz path), `gt_root` (improved-GT tree),
    `min_distance` (metres; training triplets whose OXTS distance to a source is below it are
    static and skipped), `crop` (WxH centre crop, default none), `condition` (default day).
    """

    EVAL_PROTOCOL = dict(max_depth=MAX_DEPTH, min_depth=1e-3, crop="garg", median_scaling=True,
                         gt_source="Eigen test split, projected Velodyne (gt_depths.npz)")

    def __init__(self, root: str | Path, split: str = "train", height: int = 192, width: int = 640,
                 with_sources: bool = True, *, split_file: str | Path | None = None,
                 gt: str = "auto", gt_depths: str | Path | None = None, gt_root: str | Path | None = None,
                 min_distance: float = 0.01, crop: Any = None, condition: str = "day",
                 max_depth: float = MAX_DEPTH):
        super().__init__(height, width, with_sources, crop=parse_size(crop, "crop"))
        self.root = Path(root)
        if not self.root.is_dir():
            raise DataError(f"{self.root}: KITTI folder not found")
        self.split = check_split(split)
        if gt not in ("auto", "npz", "png", "none"):
            raise DataError(f"gt={show(gt)}: expected auto, npz, png or none")
        self.split_file = self._find_split_file(split_file)
        self.gt_root = Path(gt_root) if gt_root else self.root
        self.min_distance = number(min_distance, "min_distance")
        self.condition = condition
        self._calib: dict[tuple[str, str], tuple[np.ndarray, tuple[int, int] | None]] = {}
        self._times: dict[Path, list[float] | None] = {}
        self._speed: dict[Path, float | None] = {}
        self._npz_maps: Any = None

        lines, commented = read_lines(self.split_file)
        self.skips.add("commented out", commented)
        self.npz_path = self._choose_npz(gt, gt_depths, lines)
        self.gt_mode = "npz" if self.npz_path else gt
        for index, line in enumerate(lines):
            self._add_entry(index, line)
        self._finish(str(self.split_file))
        self.eval_protocol = dict(self.EVAL_PROTOCOL, max_depth=number(max_depth, "max_depth", positive=True),
                                  crop="garg" if self.gt_mode == "npz" else None,
                                  gt_source=self._gt_source())

    # ------------------------------------------------------------------ construction helpers
    def _find_split_file(self, split_file: str | Path | None) -> Path:
        if split_file:
            path = Path(split_file)
            return path if path.is_absolute() or path.is_file() else self.root / path
        candidates = [self.root / "splits" / f"{self.split}_files.txt",
                      self.root / "splits" / _M2_SPLITS[self.split]]
        for c in candidates:
            if c.is_file():
                return c
        raise DataError(f"{candidates[0]}: KITTI split file not found (also looked for "
                        f"{candidates[1]}; pass split_file=PATH)")

    def _choose_npz(self, gt: str, gt_depths: str | Path | None, lines: list[Line]) -> Path | None:
        if gt in ("png", "none") or (gt == "auto" and self.split != "test"):
            return None  # Monodepth2's gt_depths.npz belongs to the (Eigen) test split
        path = Path(gt_depths) if gt_depths else self.split_file.parent / "gt_depths.npz"
        if not path.is_file():
            if gt == "npz":
                raise DataError(f"{path}: ground-truth file not found (export it with Monodepth2's "
                                "export_gt_depth.py, or pass gt_depths=PATH)")
            return None
        n = npz_length(path)
        if n != len(lines):
            raise DataError(f"{path}: holds {n} depth maps but {self.split_file} lists {len(lines)} "
                            "frames (the maps must follow the split file line by line)")
        return path

    def _gt_png(self, date: str, drive: str, cam: str, frame: int) -> Path | None:
        rel = Path(drive) / "proj_depth" / "groundtruth" / cam / f"{frame:010d}.png"
        for base in (self.gt_root / date, self.gt_root, self.gt_root / "train", self.gt_root / "val"):
            if (base / rel).is_file():
                return base / rel
        return None

    def _image(self, drive_dir: Path, cam: str, frame: int) -> Path | None:
        for ext in IMAGE_EXTS:
            p = drive_dir / cam / "data" / f"{frame:010d}{ext}"
            if p.is_file():
                return p
        return None

    def _parse(self, line: Line) -> tuple[str, str, int, str]:
        t = line.tokens
        ok = len(t) in (2, 3) and t[0].count("/") == 1 and _FRAME.fullmatch(t[1]) \
            and (len(t) == 2 or t[2] in SIDES)
        if not ok:
            raise DataError(f"{line.where}: expected 'DATE/DATE_drive_XXXX_sync FRAME l|r', got {line.text!r}")
        date, drive = t[0].split("/")
        return date, drive, int(t[1]), SIDES[t[2] if len(t) == 3 else "l"]

    def _intrinsics(self, date: str, cam: str) -> tuple[np.ndarray, tuple[int, int] | None]:
        if (date, cam) not in self._calib:
            path = self.root / date / "calib_cam_to_cam.txt"
            self._calib[(date, cam)] = camera_intrinsics(read_calib_file(path), cam[-2:], path)
        return self._calib[(date, cam)]

    def _timestamps(self, drive_dir: Path) -> list[float] | None:
        if drive_dir not in self._times:
            path = drive_dir / "oxts" / "timestamps.txt"
            times = None
            if path.is_file():
                times = []
                first: tuple[int, float] | None = None
                try:
                    lines = path.read_text().splitlines()
                except UnicodeDecodeError as exc:
                    raise DataError(f"{path}: not a text file ({excerpt(str(exc), 120)})") from None
                for lineno, text in enumerate(lines, 1):
                    if not text.strip():
                        continue
                    try:
                        day, sec = parse_timestamp(text)
                    except ValueError:
                        raise DataError(f"{path}:{lineno}: expected 'YYYY-MM-DD hh:mm:ss.fffffffff', "
                                        f"got {show(text.strip())}") from None
                    first = first or (day, sec)
                    times.append((day - first[0]) * 86400.0 + sec - first[1])
            self._times[drive_dir] = times
        return self._times[drive_dir]

    def _speed_at(self, drive_dir: Path, frame: int) -> float | None:
        path = drive_dir / "oxts" / "data" / f"{frame:010d}.txt"
        if path not in self._speed:
            self._speed[path] = read_oxts_speed(path) if path.is_file() else None
        return self._speed[path]

    def distance(self, drive_dir: Path, a: int, b: int) -> float:
        """Metres travelled between frames a and b = a ± 1 (trapezoid of OXTS speeds); NaN if unknown."""
        times = self._timestamps(drive_dir)
        va, vb = self._speed_at(drive_dir, a), self._speed_at(drive_dir, b)
        if times is None or va is None or vb is None or max(a, b) >= len(times) or min(a, b) < 0:
            return math.nan
        return 0.5 * (va + vb) * abs(times[b] - times[a])

    def _add_entry(self, index: int, line: Line) -> None:
        date, drive, frame, cam = self._parse(line)
        drive_dir = self.root / date / drive
        target = self._image(drive_dir, cam, frame)
        if target is None:
            raise DataError(f"{line.where}: image {drive_dir / cam / 'data' / f'{frame:010d}.png'} "
                            "(or .jpg) not found")
        K, K_size = self._intrinsics(date, cam)
        sources: tuple[Path, ...] = ()
        distance: tuple[float, ...] = ()
        if self.with_sources:
            prev, nxt = self._image(drive_dir, cam, frame - 1), self._image(drive_dir, cam, frame + 1)
            if prev is None or nxt is None:
                self.skips.add("without both neighbours")
                return
            sources = (prev, nxt)
            distance = (self.distance(drive_dir, frame - 1, frame), self.distance(drive_dir, frame, frame + 1))
            if is_static(distance, self.min_distance):
                self.skips.add("static (OXTS)")
                return
        depth: Any = None
        if self.npz_path is not None:
            depth = index
        elif self.gt_mode in ("auto", "png"):
            depth = self._gt_png(date, drive, cam, frame)
            if depth is None and self.gt_mode == "png":
                raise DataError(f"{line.where}: ground truth {drive}/proj_depth/groundtruth/{cam}/"
                                f"{frame:010d}.png not found under {self.gt_root}")
        self.entries.append(Entry(target, sources, K, f"{drive}/{cam}/{frame:010d}", self.condition,
                                  distance, depth, K_size, line.where))

    def _gt_source(self) -> str:
        if self.gt_mode == "npz":
            return f"Eigen projected Velodyne ({self.npz_path.name})"
        if any(isinstance(e.depth, Path) for e in self.entries):
            return "improved KITTI depth (proj_depth/groundtruth PNGs)"
        return "none"

    # ---------------------------------------------------------------------- per sample
    def load_depth(self, entry: Entry) -> np.ndarray | None:
        if entry.depth is None:
            return None
        if isinstance(entry.depth, Path):
            return read_depth_png(entry.depth)
        if self._npz_maps is None:  # loaded once per process (each DataLoader worker has its own)
            # Monodepth2 writes ragged maps as an object array, which needs pickle to load:
            # read it with an Unpickler that can build numpy arrays and nothing else.
            self._npz_maps = load_npz_array(self.npz_path, "data")
        where = f"{self.npz_path}: map {entry.depth} of 'data'"
        try:
            with np.errstate(over="ignore"):  # beyond float32: inf, which clean_depth drops
                return clean_depth(np.asarray(self._npz_maps[entry.depth], dtype=np.float32), where)
        except (TypeError, ValueError) as exc:  # an object array may hold strings, dicts, ...
            raise DataError(f"{where} is not a depth map ({excerpt(str(exc), 120)})") from None
