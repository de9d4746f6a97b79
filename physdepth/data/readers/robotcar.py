"""Oxford RobotCar (night: 2014-12-16-18-44-24; day: 2014-12-09-13-21-02), RNW-style prepared layout.

    ROOT/<scene>/rgb/<timestamp>.png          debayered, undistorted RGB (stereo/left/ is also searched)
    ROOT/<scene>/depth/<timestamp>_depth.npy  LiDAR ground truth at the stored image size (metres, 0 = none)
    ROOT/<scene>/intrinsic.npy                3×3 K for the stored image size
    ROOT/<scene>/train_split.txt, test_split.txt (val_split.txt if you make one)
        one timestamp per line (a second column is ignored); '#' comments a line out;
        a line '-----' separates chunks: neighbours t−1 / t+1 are the previous / next listed
        lines of the same chunk, never across a separator.
        Lines of three timestamps 'prev cur next' (md4all's *_train_stride_1.txt) name the
        triplet directly; pass such a file as split_file=PATH.
    ROOT/<scene>/vo/vo.csv                    optional: the RobotCar SDK visual odometry
        (source_timestamp, destination_timestamp, x, y, z, roll, pitch, yaw per consecutive
        frame pair); the distance between two frames is the summed |(x, y, z)| along the chain.
        Without it the distance is NaN.

ROOT may also be the scene folder itself. Images are centre-cropped (default 1152×640 as RNW;
the paper's 1152×672 via crop=1152x672) at the native 1280×960 — proportionally smaller for
images stored at a smaller size with the same 4:3 aspect — then resized to (height, width).
"""
from __future__ import annotations

import csv
import math
import re
from pathlib import Path
from typing import Any

import numpy as np

from physdepth.config import excerpt, show
from physdepth.data.readers.triplets import (Entry, Line, TripletDataset, check_K, check_split, is_static, load_npy,
                       neighbour_triplets, number, parse_size, read_chunks)
from physdepth.errors import DataError

NIGHT_SCENE = "2014-12-16-18-44-24"
DAY_SCENE = "2014-12-09-13-21-02"
NATIVE_SIZE = (1280, 960)
MAX_DEPTHS = (40.0, 50.0, 60.0, 80.0)
_TIMESTAMP = re.compile(r"[0-9]{1,20}")   # ASCII digits: str.isdigit() also says yes to '²'


class VisualOdometry:
    """Path length along the RobotCar vo.csv chain: distance(a, b) between any two timestamps
    of one unbroken run of consecutive relative poses."""

    def __init__(self, path: Path):
        self.path = path
        self.cum: dict[int, tuple[int, float]] = {}  # timestamp → (run id, metres since run start)
        rows = []
        lineno = 0
        try:
            with path.open(newline="") as f:
                for lineno, row in enumerate(csv.reader(f), 1):
                    if not row or row[0].strip().startswith("source"):
                        continue
                    try:
                        a, b = int(row[0]), int(row[1])
                        step = math.hypot(*(float(v) for v in row[2:5])) if len(row) >= 5 else math.nan
                        if not math.isfinite(step):
                            raise ValueError
                    except (ValueError, IndexError):
                        raise DataError(f"{path}:{lineno}: expected 'source_timestamp,destination_timestamp,"
                                        f"x,y,z,roll,pitch,yaw' (finite numbers), got {show(','.join(row))}") from None
                    rows.append((min(a, b), max(a, b), step))
        except (UnicodeDecodeError, csv.Error) as exc:
            raise DataError(f"{path}:{lineno + 1}: not a CSV text file ({excerpt(str(exc), 120)})") from None
        run = -1
        for early, late, step in sorted(rows, key=lambda r: r[1]):
            if early not in self.cum:
                run += 1
                self.cum[early] = (run, 0.0)
            r, d = self.cum[early]
            self.cum[late] = (r, d + step)

    def distance(self, a: int, b: int) -> float:
        """Metres between timestamps a and b; NaN when either is unknown or a gap lies between."""
        if a not in self.cum or b not in self.cum or self.cum[a][0] != self.cum[b][0]:
            return math.nan
        return abs(self.cum[b][1] - self.cum[a][1])


def _timestamp(line: Line, token: str) -> int:
    if not _TIMESTAMP.fullmatch(token):
        raise DataError(f"{line.where}: expected a timestamp (digits), got {show(token)} in {line.text!r}")
    return int(token)


class RobotCarDataset(TripletDataset):
    """RobotCar in the RNW layout; see the module docstring.

    Options: `scene` (folder name, default the night scene), `split_file` (default
    <scene>/<split>_split.txt), `crop` (WxH at 1280×960, default 1152x640; none to disable),
    `max_depth` (40 / 50 / 60 / 80 for the protocol), `vo_file`, `min_distance` (metres; with
    odometry, triplets moving less than this to a source are static and skipped), `condition`.
    """

    EVAL_PROTOCOL = dict(max_depth=50.0, min_depth=1e-3, crop=None, median_scaling=True,
                         gt_source="LiDAR depth/*_depth.npy, centre crop 1152x640")

    def __init__(self, root: str | Path, split: str = "train", height: int = 320, width: int = 576,
                 with_sources: bool = True, *, scene: str = NIGHT_SCENE,
                 split_file: str | Path | None = None, crop: Any = (1152, 640),
                 max_depth: float = 50.0, vo_file: str | Path | None = None,
                 min_distance: float = 0.01, condition: str | None = None):
        super().__init__(height, width, with_sources, crop=parse_size(crop, "crop"),
                         native_size=NATIVE_SIZE)
        root = Path(root)
        self.scene_dir = root if (root / "rgb").is_dir() or (root / "intrinsic.npy").is_file() else root / scene
        if not self.scene_dir.is_dir():
            raise DataError(f"{self.scene_dir}: RobotCar scene folder not found (expected ROOT/{scene}/)")
        self.scene = self.scene_dir.name
        self.split = check_split(split)
        if number(max_depth, "max_depth") not in MAX_DEPTHS:
            raise DataError(f"max_depth={show(max_depth)}: RobotCar protocols use 40, 50, 60 or 80 m")
        self.condition = condition or {NIGHT_SCENE: "night", DAY_SCENE: "day"}.get(self.scene, "unknown")
        self.min_distance = number(min_distance, "min_distance")
        k_path = self.scene_dir / "intrinsic.npy"
        if not k_path.is_file():
            raise DataError(f"{k_path}: RobotCar intrinsics not found")
        self.K = check_K(load_npy(k_path, str(k_path)), str(k_path))
        vo_path = Path(vo_file) if vo_file else self.scene_dir / "vo" / "vo.csv"
        self.vo = VisualOdometry(vo_path) if vo_path.is_file() else None
        if vo_file and self.vo is None:
            raise DataError(f"{vo_path}: visual odometry file not found")
        self.split_file = Path(split_file) if split_file else self.scene_dir / f"{self.split}_split.txt"
        if not self.split_file.is_file() and not split_file:
            raise DataError(f"{self.split_file}: RobotCar split file not found (RNW ships train_split.txt "
                            "and test_split.txt; pass split_file=PATH for others)")
        chunks, commented = read_chunks(self.split_file)
        self.skips.add("commented out", commented)
        for chunk in chunks:
            self._add_chunk(chunk)
        self._finish(str(self.split_file))
        crop_txt = f"{self.crop[0]}x{self.crop[1]}" if self.crop else "none"
        self.eval_protocol = dict(self.EVAL_PROTOCOL, max_depth=float(max_depth),
                                  gt_source=f"LiDAR depth/*_depth.npy, centre crop {crop_txt}")

    def _image(self, ts: int) -> Path | None:
        for folder in ("rgb", "stereo/left"):
            p = self.scene_dir / folder / f"{ts}.png"
            if p.is_file():
                return p
        return None

    def _require(self, line: Line, ts: int) -> Path:
        p = self._image(ts)
        if p is None:
            raise DataError(f"{line.where}: image {self.scene_dir / 'rgb' / f'{ts}.png'} not found")
        return p

    def _distance(self, a: int, b: int) -> float:
        return self.vo.distance(a, b) if self.vo is not None else math.nan

    def _add_chunk(self, chunk: list[Line]) -> None:
        single = [line for line in chunk if len(line.tokens) <= 2]
        for line in chunk:
            if len(line.tokens) not in (1, 2, 3):
                raise DataError(f"{line.where}: expected 'timestamp' or 'prev cur next', got {line.text!r}")
        triplets = dict(zip((id(x) for x in single), neighbour_triplets(single)))
        for line in chunk:
            if len(line.tokens) == 3:  # md4all: the line names its own triplet
                prev, cur, nxt = (_timestamp(line, t) for t in line.tokens)
                self._add(line, cur, (prev, nxt))
                continue
            cur = _timestamp(line, line.tokens[0])
            trip = triplets[id(line)]
            nb = (_timestamp(trip[0], trip[0].tokens[0]), _timestamp(trip[2], trip[2].tokens[0])) if trip else None
            self._add(line, cur, nb)

    def _add(self, line: Line, cur: int, neighbours: tuple[int, int] | None) -> None:
        target = self._require(line, cur)
        sources: tuple[Path, ...] = ()
        distance: tuple[float, ...] = ()
        if self.with_sources:
            if neighbours is None:
                self.skips.add("without both neighbours (chunk ends)")
                return
            sources = (self._require(line, neighbours[0]), self._require(line, neighbours[1]))
            distance = (self._distance(neighbours[0], cur), self._distance(cur, neighbours[1]))
            if is_static(distance, self.min_distance):
                self.skips.add("static (odometry)")
                return
        gt = self.scene_dir / "depth" / f"{cur}_depth.npy"
        if not gt.is_file():
            if self.split == "test":
                raise DataError(f"{line.where}: ground truth {gt} not found")
            gt = None
        self.entries.append(Entry(target, sources, self.K, f"{self.scene}/{cur}", self.condition,
                                  distance, gt, None, line.where))

    def load_depth(self, entry: Entry) -> np.ndarray | None:
        return None if entry.depth is None else load_npy(entry.depth, entry.where)
