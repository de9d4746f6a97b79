"""Tiny fake datasets in the real on-disk layouts of KITTI (Monodepth2), RobotCar and nuScenes (RNW).

Every image encodes which file it is: channel 0 = 10·frame + 5 (frame = index in its sequence),
channel 1 = a per-camera / per-scene tag, channel 2 = column index (mod 256). Ground truth
follows `gt_pattern`, so tests can check both which files were read and where the crop fell. Each builder returns the
root it wrote; the constants below say what a reader must make of the splits.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
from PIL import Image

# --- KITTI -------------------------------------------------------------------------------
KITTI_DATE = "2011_09_26"
KITTI_DRIVE = "2011_09_26_drive_0001_sync"
KITTI_FRAMES = 8
KITTI_SPEED = [10.0] * 5 + [0.0, 0.0, 10.0]       # m/s per frame (OXTS vf); frames 5, 6 stand still
KITTI_DT = 0.1                                     # s between frames
KITTI_K = {"image_02": (100.0, 100.0, 64.0, 20.0), "image_03": (100.0, 100.0, 62.5, 19.0)}  # fx fy cx cy
KITTI_TAG = {"image_02": 100, "image_03": 200}
# train split lines (frame, side): usable unless listed in the comments
KITTI_TRAIN = [(1, "l"), (2, "l"), (3, "r"), (4, "l"),
               (6, "l"),   # static: 5→6 and 6→7 involve the stopped frames 5 / 6
               (7, "l"),   # last frame: no t+1
               (0, "r")]   # first frame: no t−1
KITTI_TRAIN_USABLE = [(1, "l"), (2, "l"), (3, "r"), (4, "l")]
KITTI_TEST = [1, 3, 5]     # left-camera frames of the test split; gt_depths.npz follows this order


def gt_pattern(height: int, width: int, frame: int) -> np.ndarray:
    """Ground truth (metres) that tells position and frame apart; every third pixel has none.
    Multiples of 1/4 m, so 16-bit PNGs (metres × 256) store it exactly."""
    r, c = np.mgrid[0:height, 0:width].astype(np.float32)
    depth = 1.0 + frame + 0.25 * c + 0.5 * r
    depth[((r + c) % 3) == 0] = 0.0
    return depth.astype(np.float32)


def frame_image(height: int, width: int, frame: int, tag: int) -> np.ndarray:
    """uint8 RGB image whose pixels encode (frame, tag); a column ramp in channel 2 shows the crop."""
    img = np.empty((height, width, 3), dtype=np.uint8)
    img[..., 0] = 10 * frame + 5
    img[..., 1] = tag
    img[..., 2] = (np.arange(width) % 256)[None, :]
    return img


def _save(path: Path, arr: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    options = {"quality": 100} if path.suffix == ".jpg" else {}
    Image.fromarray(arr).save(path, **options)


def _save_depth_png(path: Path, depth: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(np.round(depth * 256.0).astype(np.uint16)).save(path)


def make_kitti(root: str | Path, size: tuple[int, int] = (128, 40), calib_size: tuple[int, int] | None = None,
               ext: str = ".png", oxts: bool = True) -> Path:
    """Write a one-drive KITTI raw tree (Monodepth2 layout) with splits, OXTS, calibration,
    gt_depths.npz for the test split and improved-GT PNGs (image_02) for every frame.

    size = (w, h) of the stored images; calib_size = (w, h) the calibration is written for
    (S_rect_0X, default = size), to exercise the scaling of K to the image size."""
    root = Path(root)
    w, h = size
    cw, ch = calib_size or size
    sx, sy = cw / 128.0, ch / 40.0   # KITTI_K is for 128×40
    drive = root / KITTI_DATE / KITTI_DRIVE
    lines = ["calib_time: 09-Jan-2012 13:57:47", "corner_dist: 9.950000e-02"]
    for cam, (fx, fy, cx, cy) in KITTI_K.items():
        n = cam[-2:]
        P = [fx * sx, 0, cx * sx, -54.0 * (n == "03"), 0, fy * sy, cy * sy, 0, 0, 0, 1, 0]
        lines += [f"S_rect_{n}: {cw:e} {ch:e}", f"P_rect_{n}: " + " ".join(f"{v:e}" for v in P)]
        for f in range(KITTI_FRAMES):
            _save(drive / cam / "data" / f"{f:010d}{ext}", frame_image(h, w, f, KITTI_TAG[cam]))
    (root / KITTI_DATE / "calib_cam_to_cam.txt").write_text("\n".join(lines) + "\n")
    if oxts:
        (drive / "oxts" / "data").mkdir(parents=True, exist_ok=True)
        stamps = []
        for f in range(KITTI_FRAMES):
            fields = [49.0, 8.4, 110.0, 0.0, 0.0, 1.0, 0.0, 0.0, KITTI_SPEED[f], 0.0, 0.0] + [0.0] * 19
            (drive / "oxts" / "data" / f"{f:010d}.txt").write_text(" ".join(f"{v:.6f}" for v in fields) + "\n")
            t = 25.0 + f * KITTI_DT
            stamps.append(f"2011-09-26 13:02:{t:012.9f}")
        (drive / "oxts" / "timestamps.txt").write_text("\n".join(stamps) + "\n")
    for f in range(KITTI_FRAMES):
        _save_depth_png(drive / "proj_depth" / "groundtruth" / "image_02" / f"{f:010d}.png", gt_pattern(h, w, f))
    splits = root / "splits"
    splits.mkdir(parents=True, exist_ok=True)
    rows = [f"{KITTI_DATE}/{KITTI_DRIVE} {f} {s}" for f, s in KITTI_TRAIN]
    rows.insert(2, f"# {KITTI_DATE}/{KITTI_DRIVE} 5 l")
    (splits / "train_files.txt").write_text("\n".join(rows) + "\n")
    (splits / "val_files.txt").write_text(f"{KITTI_DATE}/{KITTI_DRIVE} 2 l\n{KITTI_DATE}/{KITTI_DRIVE} 3 l\n")
    (splits / "test_files.txt").write_text("".join(f"{KITTI_DATE}/{KITTI_DRIVE} {f:010d} l\n" for f in KITTI_TEST))
    maps = np.empty(len(KITTI_TEST), dtype=object)   # ragged object array, as Monodepth2 writes it
    for i, f in enumerate(KITTI_TEST):
        maps[i] = gt_pattern(h, w, f)
    np.savez_compressed(splits / "gt_depths.npz", data=maps)
    return root


# Monodepth2's Eigen test split spans 375×1242, 375×1241, 376×1241 and 370×1226 (w, h below):
# the test frames of make_kitti_mixed_sizes are stored at these sizes, scaled down ~10×.
KITTI_MIXED_SIZES = {1: (128, 40), 3: (127, 41), 5: (126, 39)}


def make_kitti_mixed_sizes(root: str | Path) -> Path:
    """make_kitti, with the left test images and their gt_depths.npz maps at the different native
    sizes of KITTI_MIXED_SIZES (one frame per size), as in the real Eigen test split."""
    root = make_kitti(root)
    drive = root / KITTI_DATE / KITTI_DRIVE
    maps = np.empty(len(KITTI_TEST), dtype=object)
    for i, f in enumerate(KITTI_TEST):
        w, h = KITTI_MIXED_SIZES[f]
        _save(drive / "image_02" / "data" / f"{f:010d}.png", frame_image(h, w, f, KITTI_TAG["image_02"]))
        maps[i] = gt_pattern(h, w, f)
    np.savez_compressed(root / "splits" / "gt_depths.npz", data=maps)
    return root


# --- RobotCar ------------------------------------------------------------------------------
RC_SCENE = "2014-12-16-18-44-24"
RC_T0 = 1418756721000000
RC_DT = 62500                      # µs between frames (16 Hz)
RC_FRAMES = 10
RC_STEP = 0.5                      # metres per frame in vo.csv, except frame 7 → 8 (0: standing)
RC_TRAIN_USABLE = [1, 2, 6]        # chunk [0..3] (4 commented out), chunk [5..9], 7 & 8 static
RC_TEST = [1, 3, 7]
RC_TAG = 60


def rc_ts(i: int) -> int:
    """Timestamp of RobotCar fixture frame i."""
    return RC_T0 + i * RC_DT


def rc_K(width: int, height: int) -> np.ndarray:
    """The fixture's intrinsics for a stored image of width × height."""
    s = width / 160.0
    return np.array([[123.0 * s, 0, 81.5 * s], [0, 123.0 * s, 58.25 * height / 120.0], [0, 0, 1]])


def make_robotcar(root: str | Path, size: tuple[int, int] = (160, 120), frames: int = RC_FRAMES,
                  vo: bool = True) -> Path:
    """Write ROOT/2014-12-16-18-44-24 in the RNW layout (rgb/, depth/, intrinsic.npy, splits),
    the RobotCar SDK vo/vo.csv and an md4all-style triplet split ROOT/splits/<scene>_train_stride_1.txt.
    size = (w, h); the real camera gives 1280×960."""
    root = Path(root)
    scene = root / RC_SCENE
    w, h = size
    for i in range(frames):
        _save(scene / "rgb" / f"{rc_ts(i)}.png", frame_image(h, w, i, RC_TAG))
    for i in RC_TEST:
        if i < frames:
            (scene / "depth").mkdir(parents=True, exist_ok=True)
            np.save(scene / "depth" / f"{rc_ts(i)}_depth.npy", gt_pattern(h, w, i))
    np.save(scene / "intrinsic.npy", rc_K(w, h))
    if frames >= RC_FRAMES:
        train = [str(rc_ts(0)), str(rc_ts(1)), f"{rc_ts(2)} 1", str(rc_ts(3)), f"# {rc_ts(4)}", "-----"]
        train += [str(rc_ts(i)) for i in range(5, 10)]
        (scene / "train_split.txt").write_text("\n".join(train) + "\n")
        (scene / "test_split.txt").write_text(f"{rc_ts(1)}\n# {rc_ts(2)}\n{rc_ts(3)}\n-----\n{rc_ts(7)}\n")
    else:
        (scene / "test_split.txt").write_text("".join(f"{rc_ts(i)}\n" for i in RC_TEST if i < frames))
        (scene / "train_split.txt").write_text("".join(f"{rc_ts(i)}\n" for i in range(frames)))
    if vo:
        rows = ["source_timestamp,destination_timestamp,x,y,z,roll,pitch,yaw"]
        for i in range(frames - 1):
            step = 0.0 if i == 7 else RC_STEP
            rows.append(f"{rc_ts(i + 1)},{rc_ts(i)},{step * 0.6:.6f},{step * 0.8:.6f},0.0,0.0,0.0,0.001")
        (scene / "vo").mkdir(parents=True, exist_ok=True)
        (scene / "vo" / "vo.csv").write_text("\n".join(rows) + "\n")
    (root / "splits").mkdir(parents=True, exist_ok=True)
    (root / "splits" / f"{RC_SCENE}_train_stride_1.txt").write_text(
        "".join(f"{rc_ts(i - 1)} {rc_ts(i)} {rc_ts(i + 1)}\n" for i in range(1, min(frames, 5) - 1)))
    return root


# --- nuScenes ------------------------------------------------------------------------------
NS_SCENES = {"scene-0001": 5, "scene-0002": 3, "scene-day": 3}   # frames per clip
NS_NIGHT_TRAIN = ["scene-0001", "scene-0002"]
NS_NIGHT_USABLE = {"scene-0001": [1, 2, 3], "scene-0002": [1]}
NS_TEST = ["night_000", "night_001"]                              # + one commented item
NS_SIZE = (160, 90)               # sequences: 16:9 like the 1600×900 camera
NS_TEST_SIZE = (192, 96)          # test colour images already cropped (2:1)
NS_GT_SIZE = (96, 48)             # test GT at half the test image resolution


def ns_K(width: int, height: int) -> np.ndarray:
    """The fixture's sequence intrinsics at width × height."""
    s = width / 1600.0
    return np.array([[1266.0 * s, 0, 816.0 * s], [0, 1266.0 * s, 491.0 * height / 900.0], [0, 0, 1]])


def make_nuscenes(root: str | Path) -> Path:
    """Write an RNW-style nuScenes tree: sequences/<scene>/{file_list.txt,intrinsic.npy,*.jpg},
    splits/{night,day}_{train,test}_split.txt, test/color/*.jpg, test/gt/*.npy."""
    root = Path(root)
    w, h = NS_SIZE
    for s_idx, (scene, n) in enumerate(NS_SCENES.items()):
        d = root / "sequences" / scene
        names = [f"n008__CAM_FRONT__{1532621809112404 + 83000 * i}.jpg" for i in range(n)]
        for i, name in enumerate(names):
            _save(d / name, frame_image(h, w, i, 40 + 60 * s_idx))
        np.save(d / "intrinsic.npy", ns_K(w, h))
        (d / "file_list.txt").write_text("\n".join(reversed(names)) + "\n")   # readers sort by name
    splits = root / "splits"
    splits.mkdir(parents=True, exist_ok=True)
    (splits / "night_train_split.txt").write_text(f"{NS_NIGHT_TRAIN[0]}\n# scene-missing\n{NS_NIGHT_TRAIN[1]}\n")
    (splits / "day_train_split.txt").write_text("scene-day\n")
    (splits / "night_test_split.txt").write_text(f"{NS_TEST[0]}\n# night_999\n{NS_TEST[1]}\n")
    (splits / "day_test_split.txt").write_text(f"{NS_TEST[0]}\n")
    tw, th = NS_TEST_SIZE
    gw, gh = NS_GT_SIZE
    for i, item in enumerate(NS_TEST):
        _save(root / "test" / "color" / f"{item}.jpg", frame_image(th, tw, i, 250))
        (root / "test" / "gt").mkdir(parents=True, exist_ok=True)
        np.save(root / "test" / "gt" / f"{item}.npy", gt_pattern(gh, gw, i))
    return root
