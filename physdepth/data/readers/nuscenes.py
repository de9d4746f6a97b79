"""nuScenes night / rain / day.

1. RNW-style prepared layout (`NuScenesDataset`, what `--data nuscenes:DIR` reads):

    ROOT/sequences/<scene>/file_list.txt   image file names of the clip, one per line (sorted = time order)
    ROOT/sequences/<scene>/intrinsic.npy   3×3 K for the stored image size of the clip
    ROOT/sequences/<scene>/<image files>
    ROOT/splits/<cond>_train_split.txt     scene folders, one per line (cond = day / night / rain)
    ROOT/splits/<cond>_val_split.txt       optional, same form
    ROOT/splits/<cond>_test_split.txt      test items, one per line
    ROOT/test/color/<item>.jpg             test images (.png also accepted)
    ROOT/test/gt/<item>.npy                LiDAR ground truth for the test image (metres, 0 = none);
                                           same framing as the colour image, any resolution
    ROOT/test/intrinsic.npy                optional (the test split carries no intrinsics in RNW;
                                           without it K is the nominal CAM_FRONT one, which only
                                           matters for training, not for the metrics)

   Images are centre-cropped 1536×768 at the native 1600×900 (scaled for images stored smaller
   at 16:9; images already at 2:1 are taken as cropped) and resized to (height, width). The
   prepared layout has no ego poses: the travelled distance is NaN and no static frame is
   detected.

2. Straight from the nuScenes release through nuscenes-devkit (`NuScenesDevkitDataset`, optional
   extra `pip install physdepth[nuscenes]`, imported lazily): CAM_FRONT key frames of scenes
   whose description mentions night / rain (day = neither), neighbours = the previous / next
   CAM_FRONT sweeps, ground truth = LIDAR_TOP projected into the image, distance = ego-pose
   displacement. Splits: official train / val scenes; test = val (the test set has no public
   annotations). Only the geometry helpers of this path are tested here (no devkit installed).
"""
from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from physdepth.config import show
from physdepth.constants import MAX_DEPTH
from physdepth.data.readers.triplets import (Entry, Line, TripletDataset, check_K, check_split, is_static, load_npy,
                       neighbour_triplets, number, parse_size, read_lines)
from physdepth.errors import DataError, UserError

NATIVE_SIZE = (1600, 900)
MAX_DEPTHS = (40.0, 50.0, 60.0, 80.0)
CONDITIONS = ("day", "night", "rain")
# CAM_FRONT intrinsics of the nuScenes release at 1600×900 (calibrated_sensor table; the cameras
# of the fleet differ by about 1 %), used only when a test set ships no intrinsics.
NOMINAL_K = np.array([[1266.417, 0.0, 816.267], [0.0, 1266.417, 491.507], [0.0, 0.0, 1.0]], dtype=np.float32)
_PROTOCOL = dict(max_depth=MAX_DEPTH, min_depth=1e-3, crop=None, median_scaling=True,
                 gt_source="LIDAR_TOP projected into CAM_FRONT, centre crop 1536x768")


def _check_condition(condition: str) -> str:
    if condition not in CONDITIONS:
        raise DataError(f"condition={show(condition)}: expected one of {', '.join(CONDITIONS)}")
    return condition


def _check_max_depth(max_depth: float) -> float:
    if number(max_depth, "max_depth") not in MAX_DEPTHS:
        raise DataError(f"max_depth={show(max_depth)}: nuScenes protocols use 40, 50, 60 or 80 m")
    return float(max_depth)


class NuScenesDataset(TripletDataset):
    """nuScenes in the RNW-style prepared layout; see the module docstring.

    Options: `condition` (night / day / rain: picks splits/<condition>_<split>_split.txt),
    `split_file`, `crop` (WxH at 1600×900, default 1536x768; none to disable), `max_depth`.
    """

    EVAL_PROTOCOL = _PROTOCOL

    def __init__(self, root: str | Path, split: str = "train", height: int = 384, width: int = 768,
                 with_sources: bool = True, *, condition: str = "night",
                 split_file: str | Path | None = None, crop: Any = (1536, 768),
                 max_depth: float = MAX_DEPTH):
        super().__init__(height, width, with_sources, crop=parse_size(crop, "crop"), native_size=NATIVE_SIZE)
        self.root = Path(root)
        if not self.root.is_dir():
            raise DataError(f"{self.root}: nuScenes folder not found")
        self.split = check_split(split)
        self.condition = _check_condition(condition)
        self.split_file = Path(split_file) if split_file else \
            self.root / "splits" / f"{condition}_{self.split}_split.txt"
        lines, commented = read_lines(self.split_file)
        self.skips.add("commented out", commented)
        if self.split == "test":
            self._add_test(lines)
        else:
            for line in lines:
                self._add_scene(line)
        self._finish(str(self.split_file))
        crop_txt = f"{self.crop[0]}x{self.crop[1]}" if self.crop else "none"
        self.eval_protocol = dict(self.EVAL_PROTOCOL, max_depth=_check_max_depth(max_depth),
                                  gt_source=f"LIDAR_TOP projected (test/gt/*.npy), centre crop {crop_txt}")

    def _add_scene(self, line: Line) -> None:
        if len(line.tokens) != 1:
            raise DataError(f"{line.where}: expected one scene folder name, got {line.text!r}")
        scene = line.tokens[0]
        scene_dir = self.root / "sequences" / scene
        if not scene_dir.is_dir():
            raise DataError(f"{line.where}: scene folder {scene_dir} not found")
        k_path = scene_dir / "intrinsic.npy"
        if not k_path.is_file():
            raise DataError(f"{line.where}: intrinsics {k_path} not found")
        K = check_K(load_npy(k_path, line.where), str(k_path))
        frames, commented = read_lines(scene_dir / "file_list.txt", "frame list")
        self.skips.add("commented out", commented)
        frames = sorted(frames, key=lambda f: f.tokens[0])
        for fl in frames:
            if len(fl.tokens) != 1:
                raise DataError(f"{fl.where}: expected one image file name, got {fl.text!r}")
            if not (scene_dir / fl.tokens[0]).is_file():
                raise DataError(f"{fl.where}: image {scene_dir / fl.tokens[0]} not found")
        for fl, trip in zip(frames, neighbour_triplets(frames)):
            sources: tuple[Path, ...] = ()
            if self.with_sources:
                if trip is None:
                    self.skips.add("without both neighbours (clip ends)")
                    continue
                sources = (scene_dir / trip[0].tokens[0], scene_dir / trip[2].tokens[0])
            name = f"{scene}/{Path(fl.tokens[0]).stem}"
            self.entries.append(Entry(scene_dir / fl.tokens[0], sources, K, name, self.condition,
                                      (math.nan,) * len(sources), None, None, fl.where))

    def _add_test(self, lines: list[Line]) -> None:
        if self.with_sources:
            raise DataError(f"{self.split_file}: the nuScenes test set (test/color) has single frames "
                            "without neighbours; load it with with_sources=False (evaluation)")
        k_path = self.root / "test" / "intrinsic.npy"
        K, K_size = (check_K(load_npy(k_path, str(k_path)), str(k_path)), None) if k_path.is_file() \
            else (NOMINAL_K, NATIVE_SIZE)
        for line in lines:
            if len(line.tokens) != 1:
                raise DataError(f"{line.where}: expected one test item name, got {line.text!r}")
            item = line.tokens[0]
            color = next((p for ext in (".jpg", ".png", ".jpeg")
                          if (p := self.root / "test" / "color" / f"{item}{ext}").is_file()), None)
            if color is None:
                raise DataError(f"{line.where}: test image {self.root / 'test' / 'color' / (item + '.jpg')} not found")
            gt = self.root / "test" / "gt" / f"{item}.npy"
            if not gt.is_file():
                raise DataError(f"{line.where}: ground truth {gt} not found")
            self.entries.append(Entry(color, (), K, f"test/{item}", self.condition, (), gt, K_size, line.where))

    def load_depth(self, entry: Entry) -> np.ndarray | None:
        return None if entry.depth is None else load_npy(entry.depth, entry.where)


# ------------------------------------------------------------------ nuscenes-devkit path
def quaternion_matrix(q: Any) -> np.ndarray:
    """Rotation matrix of a unit quaternion given as (w, x, y, z), nuScenes' order."""
    w, x, y, z = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def rigid(rotation: Any, translation: Any) -> np.ndarray:
    """4×4 transform of a nuScenes record (child → parent frame)."""
    T = np.eye(4)
    T[:3, :3] = quaternion_matrix(rotation)
    T[:3, 3] = np.asarray(translation, dtype=np.float64)
    return T


def lidar_depth_map(points: np.ndarray, T_cam_lidar: np.ndarray, K: np.ndarray,
                    size: tuple[int, int], min_depth: float = 1e-3) -> np.ndarray:
    """Project LiDAR points (N, 3) into a (h, w) depth map (metres, 0 = none); nearest point wins."""
    w, h = size
    pts = (T_cam_lidar[:3, :3] @ points.T + T_cam_lidar[:3, 3:4])
    z = pts[2]
    front = z > min_depth
    uvw = np.asarray(K, dtype=np.float64) @ pts[:, front]
    u = np.floor(uvw[0] / uvw[2]).astype(np.int64)
    v = np.floor(uvw[1] / uvw[2]).astype(np.int64)
    z = z[front]
    inside = (u >= 0) & (u < w) & (v >= 0) & (v < h)
    u, v, z = u[inside], v[inside], z[inside]
    depth = np.zeros((h, w), dtype=np.float32)
    order = np.argsort(-z)  # far first, so nearer points overwrite them
    depth[v[order], u[order]] = z[order]
    return depth


def _devkit() -> tuple[Any, Any]:
    try:
        from nuscenes.nuscenes import NuScenes
        from nuscenes.utils.splits import create_splits_scenes
    except ImportError:
        raise UserError("reading the nuScenes release directly needs nuscenes-devkit: "
                        "pip install physdepth[nuscenes]") from None
    return NuScenes, create_splits_scenes


def scene_condition(description: str) -> str:
    """night / rain / day from a nuScenes scene description (md4all's rule: night wins over rain)."""
    d = description.lower()
    return "night" if "night" in d else "rain" if "rain" in d else "day"


class NuScenesDevkitDataset(TripletDataset):
    """CAM_FRONT key frames of the nuScenes release (needs nuscenes-devkit); see the module docstring.

    All devkit look-ups happen here at construction; samples only read files, so DataLoader
    workers need no devkit tables. Not tested without the devkit.
    """

    EVAL_PROTOCOL = dict(_PROTOCOL, gt_source="LIDAR_TOP projected into CAM_FRONT (devkit)")

    def __init__(self, root: str | Path, split: str = "train", height: int = 384, width: int = 768,
                 with_sources: bool = True, *, condition: str = "night", version: str = "v1.0-trainval",
                 crop: Any = (1536, 768), max_depth: float = MAX_DEPTH, min_distance: float = 0.01):
        super().__init__(height, width, with_sources, crop=parse_size(crop, "crop"), native_size=NATIVE_SIZE)
        NuScenes, create_splits_scenes = _devkit()
        self.split = check_split(split)
        self.condition = _check_condition(condition)
        self.min_distance = float(min_distance)
        nusc = NuScenes(version=version, dataroot=str(root), verbose=False)
        prefix = "mini_" if version.endswith("mini") else ""
        wanted = set(create_splits_scenes()[prefix + ("train" if split == "train" else "val")])
        for scene in nusc.scene:
            if scene["name"] in wanted and scene_condition(scene["description"]) == condition:
                self._add_scene(nusc, scene)
        self._finish(f"{root} ({version}, {condition} {split})")
        self.eval_protocol = dict(self.EVAL_PROTOCOL, max_depth=_check_max_depth(max_depth))

    @staticmethod
    def _pose(nusc: Any, sd: dict) -> tuple[np.ndarray, np.ndarray]:
        """(T_global_ego, T_ego_sensor) at the time of a sample_data record."""
        ego = nusc.get("ego_pose", sd["ego_pose_token"])
        cs = nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
        return rigid(ego["rotation"], ego["translation"]), rigid(cs["rotation"], cs["translation"])

    def _add_scene(self, nusc: Any, scene: dict) -> None:
        token = scene["first_sample_token"]
        while token:
            sample = nusc.get("sample", token)
            token = sample["next"]
            cam = nusc.get("sample_data", sample["data"]["CAM_FRONT"])
            lidar = nusc.get("sample_data", sample["data"]["LIDAR_TOP"])
            sources: tuple[Path, ...] = ()
            distance: tuple[float, ...] = ()
            if self.with_sources:
                if not cam["prev"] or not cam["next"]:
                    self.skips.add("without both neighbours (scene ends)")
                    continue
                prev, nxt = nusc.get("sample_data", cam["prev"]), nusc.get("sample_data", cam["next"])
                sources = tuple(Path(nusc.dataroot) / s["filename"] for s in (prev, nxt))
                here = self._pose(nusc, cam)[0][:3, 3]
                distance = tuple(float(np.linalg.norm(self._pose(nusc, s)[0][:3, 3] - here)) for s in (prev, nxt))
                if is_static(distance, self.min_distance):
                    self.skips.add("static (ego pose)")
                    continue
            g_ego_cam, ego_cam = self._pose(nusc, cam)
            g_ego_lid, ego_lid = self._pose(nusc, lidar)
            T_cam_lidar = np.linalg.inv(g_ego_cam @ ego_cam) @ g_ego_lid @ ego_lid
            K = check_K(nusc.get("calibrated_sensor", cam["calibrated_sensor_token"])["camera_intrinsic"],
                        cam["filename"])
            size = (int(cam["width"]), int(cam["height"]))
            depth = (Path(nusc.dataroot) / lidar["filename"], T_cam_lidar, K, size)
            self.entries.append(Entry(Path(nusc.dataroot) / cam["filename"], sources, K,
                                      f"{scene['name']}/{sample['token']}", self.condition,
                                      distance, depth, size, cam["filename"]))

    def load_depth(self, entry: Entry) -> np.ndarray | None:
        path, T, K, size = entry.depth
        try:  # LidarPointCloud.from_file's format: float32 (x, y, z, intensity, ring) per point
            points = np.fromfile(path, dtype=np.float32).reshape(-1, 5)[:, :3].astype(np.float64)
        except (OSError, ValueError) as exc:
            raise DataError(f"{path}: cannot read LIDAR_TOP point cloud ({exc})") from None
        return lidar_depth_map(points, T, K, size)
