"""Readers of KITTI, RobotCar and nuScenes on tiny fixtures written in the real layouts."""
from __future__ import annotations

import logging
import math
import sys

import numpy as np
import pytest
import torch

from physdepth.data.readers.kitti import KittiDataset
from physdepth.data.readers.nuscenes import NOMINAL_K, NuScenesDataset, lidar_depth_map, quaternion_matrix, rigid
from physdepth.data.readers.robotcar import RobotCarDataset
from physdepth.data.readers.triplets import crop_depth, read_chunks, resolve_crop
from physdepth.errors import DataError, UserError

from fixtures_datasets import (KITTI_DATE, KITTI_DRIVE, KITTI_TAG, KITTI_TEST, KITTI_TRAIN_USABLE, NS_GT_SIZE,
                               NS_NIGHT_USABLE, NS_TEST, NS_TEST_SIZE, RC_SCENE, RC_TEST, RC_TRAIN_USABLE,
                               gt_pattern, make_kitti, make_nuscenes, make_robotcar, rc_ts)

SIDE = {"l": "image_02", "r": "image_03"}


def frame_of(img: torch.Tensor) -> int:
    """Frame index encoded in channel 0 (10·frame + 5)."""
    return int(round((float(img[0].mean()) * 255 - 5) / 10))


def tag_of(img: torch.Tensor) -> int:
    return int(round(float(img[1].mean()) * 255))


@pytest.fixture(scope="module")
def kitti(tmp_path_factory):
    return make_kitti(tmp_path_factory.mktemp("kitti"))


@pytest.fixture(scope="module")
def robotcar(tmp_path_factory):
    return make_robotcar(tmp_path_factory.mktemp("robotcar"))


@pytest.fixture(scope="module")
def nuscenes(tmp_path_factory):
    return make_nuscenes(tmp_path_factory.mktemp("nuscenes"))


# ----------------------------------------------------------------------------------- KITTI
def test_kitti_train_reads_the_right_frames_and_skips(kitti, caplog):
    with caplog.at_level(logging.WARNING):
        ds = KittiDataset(kitti, "train", height=20, width=64)
    assert [(int(e.name[-10:]), e.name.split("/")[1]) for e in ds.entries] == \
        [(f, SIDE[s]) for f, s in KITTI_TRAIN_USABLE]
    assert ds.skipped == 4 and ds.skips.reasons == {"commented out": 1, "static (OXTS)": 1,
                                                   "without both neighbours": 2}
    assert len([r for r in caplog.records if r.levelno == logging.WARNING]) == 1
    for (frame, side), i in zip(KITTI_TRAIN_USABLE, range(len(ds))):
        s = ds[i]
        assert s["image"].shape == (3, 20, 64) and s["sources"].shape == (2, 3, 20, 64)
        assert frame_of(s["image"]) == frame
        assert [frame_of(x) for x in s["sources"]] == [frame - 1, frame + 1]
        assert tag_of(s["image"]) == KITTI_TAG[SIDE[side]]
        assert s["condition"] == "day" and s["name"] == f"{KITTI_DRIVE}/{SIDE[side]}/{frame:010d}"
    # OXTS: 10 m/s for 0.1 s, and the trapezoid into the stop after frame 4
    np.testing.assert_allclose(ds[0]["distance"], [1.0, 1.0], rtol=1e-5)
    np.testing.assert_allclose(ds[3]["distance"], [1.0, 0.5], rtol=1e-5)


def test_kitti_intrinsics_scaled_to_image_then_crop_and_resize(tmp_path):
    root = make_kitti(tmp_path, size=(128, 40), calib_size=(256, 80))   # calibration at twice the size
    ds = KittiDataset(root, "val", height=20, width=64)
    K = ds[0]["K"].numpy()
    np.testing.assert_allclose(K, [[50, 0, 32], [0, 50, 10], [0, 0, 1]], rtol=1e-6)
    ds = KittiDataset(root, "train", height=16, width=48, crop=(96, 32))
    s = ds[2]                                        # frame 3, right camera: cx 62.5, cy 19
    assert tag_of(s["image"]) == KITTI_TAG["image_03"]
    # crop 96×32 from 128×40: left 16, top 4; then × 0.5
    np.testing.assert_allclose(s["K"].numpy(), [[50, 0, (62.5 - 16) / 2], [0, 50, (19 - 4) / 2], [0, 0, 1]],
                               rtol=1e-6)
    # improved GT exists for image_02 only: an empty map here, of the same native size after
    # the crop as the frames that have GT, so batches can mix them
    assert s["depth"].shape == (1, 32, 96) and not bool(s["has_depth"])
    np.testing.assert_array_equal(ds[1]["depth"][0].numpy(), gt_pattern(40, 128, 2)[4:36, 16:112])


def test_kitti_test_ground_truth_npz_and_png(kitti):
    ds = KittiDataset(kitti, "test", height=20, width=64, with_sources=False)
    assert len(ds) == len(KITTI_TEST) and ds.eval_protocol["crop"] == "garg"
    assert KittiDataset.EVAL_PROTOCOL["max_depth"] == 80.0
    for i, frame in enumerate(KITTI_TEST):
        s = ds[i]
        assert s["sources"].shape == (0, 3, 20, 64) and s["distance"].shape == (0,)
        assert frame_of(s["image"]) == frame and bool(s["has_depth"])
        np.testing.assert_array_equal(s["depth"][0].numpy(), gt_pattern(40, 128, frame))
    png = KittiDataset(kitti, "test", height=20, width=64, with_sources=False, gt="png")
    assert png.eval_protocol["crop"] is None
    for i in range(len(png)):
        np.testing.assert_array_equal(png[i]["depth"].numpy(), ds[i]["depth"].numpy())


def test_kitti_jpg_and_no_oxts(tmp_path):
    root = make_kitti(tmp_path, ext=".jpg", oxts=False)
    ds = KittiDataset(root, "train", height=20, width=64, gt="none")
    # without OXTS nothing is known to be static: frame 6 is kept, its distances are unknown
    assert ds.skips.reasons == {"commented out": 1, "without both neighbours": 2}
    s = ds[4]
    assert frame_of(s["image"]) == 6 and torch.isnan(s["distance"]).all()
    assert not bool(s["has_depth"])


def test_kitti_errors_name_file_and_line(tmp_path):
    root = make_kitti(tmp_path)
    split = root / "splits" / "train_files.txt"
    lines = split.read_text().splitlines()
    split.write_text("\n".join(lines[:3] + [f"{KITTI_DATE}/{KITTI_DRIVE} 99 l"] + lines[3:]) + "\n")
    with pytest.raises(DataError, match=rf"train_files.txt:4: image .*0000000099.png"):
        KittiDataset(root, "train")
    split.write_text("\n".join(lines[:1] + [f"{KITTI_DRIVE} 3 x"]) + "\n")
    with pytest.raises(DataError, match=r"train_files.txt:2: expected 'DATE/"):
        KittiDataset(root, "train")
    (root / "splits" / "test_files.txt").write_text(f"{KITTI_DATE}/{KITTI_DRIVE} 1 l\n")
    with pytest.raises(DataError, match=r"gt_depths.npz: holds 3 depth maps but .* lists 1"):
        KittiDataset(root, "test", with_sources=False)
    (root / KITTI_DATE / "calib_cam_to_cam.txt").unlink()
    with pytest.raises(DataError, match=r"calib_cam_to_cam.txt: KITTI calibration file not found"):
        KittiDataset(root, "val")
    with pytest.raises(DataError, match=r"KITTI split file not found"):
        KittiDataset(tmp_path / KITTI_DATE, "train")


# -------------------------------------------------------------------------------- RobotCar
def test_robotcar_chunks_comments_and_static_frames(robotcar):
    ds = RobotCarDataset(robotcar, "train", height=40, width=72)
    assert [e.name for e in ds.entries] == [f"{RC_SCENE}/{rc_ts(i)}" for i in RC_TRAIN_USABLE]
    assert ds.skips.reasons == {"commented out": 1, "without both neighbours (chunk ends)": 4,
                                "static (odometry)": 2}
    for i, frame in enumerate(RC_TRAIN_USABLE):
        s = ds[i]
        assert frame_of(s["image"]) == frame and s["condition"] == "night"
        # frame 2's t+1 is 3 (4 is commented out); chunks never mix (6's t−1 is 5)
        assert [frame_of(x) for x in s["sources"]] == [frame - 1, frame + 1]
        np.testing.assert_allclose(s["distance"], [0.5, 0.5], rtol=1e-5)


def test_robotcar_intrinsics_crop_and_resize(robotcar):
    s = RobotCarDataset(robotcar, "train", height=40, width=72)[0]
    # K at 160×120: fx 123, cx 81.5, cy 58.25; crop 1152×640 at 1280×960 → 144×80 here
    # (top 20, left 8); resize × 0.5
    np.testing.assert_allclose(s["K"].numpy(), [[61.5, 0, 36.75], [0, 61.5, 19.125], [0, 0, 1]], rtol=1e-6)
    paper = RobotCarDataset(robotcar, "train", height=84, width=144, crop="1152x672")[0]
    np.testing.assert_allclose(paper["K"].numpy()[:2, 2], [81.5 - 8, 58.25 - 18], rtol=1e-6)


def test_robotcar_ground_truth_aligned_with_image(robotcar):
    ds = RobotCarDataset(robotcar, "test", height=80, width=144, with_sources=False)
    assert [e.name for e in ds.entries] == [f"{RC_SCENE}/{rc_ts(i)}" for i in RC_TEST]
    assert ds.skipped == 1 and ds.eval_protocol["max_depth"] == 50.0
    for i, frame in enumerate(RC_TEST):
        s = ds[i]
        # the image column ramp and the GT both start at column 8 of the stored frame
        np.testing.assert_allclose(s["image"][2, 0].numpy() * 255, np.arange(8, 152), atol=0.01)
        np.testing.assert_array_equal(s["depth"][0].numpy(), gt_pattern(120, 160, frame)[20:100, 8:152])
    assert RobotCarDataset(robotcar, "test", 80, 144, False, max_depth=40).eval_protocol["max_depth"] == 40.0
    with pytest.raises(DataError, match="40, 50, 60 or 80"):
        RobotCarDataset(robotcar, "test", 80, 144, False, max_depth=45)


def test_robotcar_real_size_default_crop(tmp_path):
    root = make_robotcar(tmp_path, size=(1280, 960), frames=2)
    s = RobotCarDataset(root, "test", height=320, width=576, with_sources=False)[0]
    assert s["image"].shape == (3, 320, 576) and s["depth"].shape == (1, 640, 1152)
    np.testing.assert_array_equal(s["depth"][0, :5, :5].numpy(), gt_pattern(960, 1280, 1)[160:165, 64:69])
    K0 = np.load(root / RC_SCENE / "intrinsic.npy")
    np.testing.assert_allclose(s["K"][0, 2].item(), (K0[0, 2] - 64) / 2, rtol=1e-6)


def test_robotcar_md4all_triplets_and_no_odometry(robotcar, tmp_path):
    ds = RobotCarDataset(robotcar, "train", 40, 72, split_file=robotcar / "splits" / f"{RC_SCENE}_train_stride_1.txt")
    assert [frame_of(ds[i]["image"]) for i in range(len(ds))] == [1, 2, 3]
    assert [frame_of(x) for x in ds[2]["sources"]] == [2, 4]
    root = make_robotcar(tmp_path, vo=False)
    ds = RobotCarDataset(root, "train", 40, 72)
    assert [frame_of(ds[i]["image"]) for i in range(len(ds))] == [1, 2, 6, 7, 8]
    assert torch.isnan(ds[0]["distance"]).all()


def test_robotcar_errors_name_file_and_line(tmp_path):
    root = make_robotcar(tmp_path)
    split = root / RC_SCENE / "train_split.txt"
    (root / RC_SCENE / "rgb" / f"{rc_ts(6)}.png").unlink()
    with pytest.raises(DataError, match=rf"train_split.txt:8: image .*{rc_ts(6)}.png not found"):
        RobotCarDataset(root, "train")
    split.write_text(f"{rc_ts(0)}\n{rc_ts(1)}\n12ab34\n")
    with pytest.raises(DataError, match=r"train_split.txt:3: expected a timestamp"):
        RobotCarDataset(root, "train")
    (root / RC_SCENE / "depth" / f"{rc_ts(3)}_depth.npy").unlink()
    with pytest.raises(DataError, match=rf"test_split.txt:3: ground truth .*{rc_ts(3)}_depth.npy not found"):
        RobotCarDataset(root, "test", with_sources=False)
    with pytest.raises(DataError, match="val_split.txt: RobotCar split file not found"):
        RobotCarDataset(root, "val")


# -------------------------------------------------------------------------------- nuScenes
def test_nuscenes_sequences_frames_and_intrinsics(nuscenes):
    ds = NuScenesDataset(nuscenes, "train", height=32, width=64)
    got = [(e.name.split("/")[0], frame_of(ds[i]["image"])) for i, e in enumerate(ds.entries)]
    assert got == [(sc, f) for sc, fs in NS_NIGHT_USABLE.items() for f in fs]
    assert ds.skips.reasons == {"commented out": 1, "without both neighbours (clip ends)": 4}
    s = ds[1]
    assert [frame_of(x) for x in s["sources"]] == [1, 3] and tag_of(s["image"]) == 40
    assert tag_of(ds[3]["image"]) == 100 and torch.isnan(s["distance"]).all()
    # K at 160×90: fx 126.6, cx 81.6, cy 49.1; crop 1536×768 at 1600×900 → 154×77 (left 3, top 6)
    sx, sy = 64 / 154, 32 / 77
    np.testing.assert_allclose(s["K"].numpy(), [[126.6 * sx, 0, 78.6 * sx], [0, 126.6 * sy, 43.1 * sy], [0, 0, 1]],
                               rtol=1e-5)
    day = NuScenesDataset(nuscenes, "train", 32, 64, condition="day")
    assert len(day) == 1 and day[0]["condition"] == "day" and tag_of(day[0]["image"]) == 160


def test_nuscenes_test_set_ground_truth(nuscenes):
    ds = NuScenesDataset(nuscenes, "test", height=48, width=96, with_sources=False)
    assert [e.name for e in ds.entries] == [f"test/{n}" for n in NS_TEST] and ds.skipped == 1
    for i in range(len(ds)):
        s = ds[i]
        assert frame_of(s["image"]) == i and s["condition"] == "night"
        # test colour is already 2:1 (no crop); GT keeps its own half resolution
        np.testing.assert_array_equal(s["depth"][0].numpy(), gt_pattern(NS_GT_SIZE[1], NS_GT_SIZE[0], i))
    K = ds[0]["K"].numpy()   # no test/intrinsic.npy: the nominal K, scaled 192×96 → 96×48
    np.testing.assert_allclose(K[0, 0], NOMINAL_K[0, 0] * NS_TEST_SIZE[0] / 1600 / 2, rtol=1e-5)
    assert ds.eval_protocol["max_depth"] == 80.0
    with pytest.raises(DataError, match="with_sources=False"):
        NuScenesDataset(nuscenes, "test", 48, 96)


def test_nuscenes_errors_name_file_and_line(tmp_path):
    root = make_nuscenes(tmp_path)
    (root / "splits" / "night_train_split.txt").write_text("scene-0001\nscene-0009\n")
    with pytest.raises(DataError, match=r"night_train_split.txt:2: scene folder .*scene-0009 not found"):
        NuScenesDataset(root, "train")
    fl = root / "sequences" / "scene-0001" / "file_list.txt"
    fl.write_text(fl.read_text() + "missing.jpg\n")
    with pytest.raises(DataError, match=r"file_list.txt:6: image .*missing.jpg not found"):
        NuScenesDataset(root, "train")
    (root / "test" / "gt" / f"{NS_TEST[1]}.npy").unlink()
    with pytest.raises(DataError, match=rf"night_test_split.txt:3: ground truth .*{NS_TEST[1]}.npy"):
        NuScenesDataset(root, "test", with_sources=False)
    with pytest.raises(DataError, match="condition='fog'"):
        NuScenesDataset(root, "train", condition="fog")


def test_nuscenes_lidar_projection_geometry():
    K = np.array([[100.0, 0, 32], [0, 100.0, 16], [0, 0, 1]])
    # LiDAR x forward, y left, z up → camera z forward, x right, y down
    R = np.array([[0, -1, 0], [0, 0, -1], [1, 0, 0]], dtype=float)
    T = np.eye(4)
    T[:3, :3] = R
    pts = np.array([[10.0, 0, 0], [20.0, 0, 0], [10.0, -1.0, 0], [-5.0, 0, 0], [10.0, 50.0, 0]])
    d = lidar_depth_map(pts, T, K, (64, 32))
    assert d[16, 32] == 10.0                       # nearer of the two on the optical axis wins
    assert d[16, 42] == 10.0                       # 1 m to the right at 10 m → 10 px right
    assert (d > 0).sum() == 2                      # behind the camera / outside the image: none
    np.testing.assert_allclose(quaternion_matrix([np.cos(np.pi / 4), 0, 0, np.sin(np.pi / 4)]),
                               [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-12)
    np.testing.assert_allclose(rigid([1, 0, 0, 0], [1, 2, 3])[:3, 3], [1, 2, 3])


def test_nuscenes_devkit_missing_is_a_user_error(tmp_path, monkeypatch):
    from physdepth.data.readers.nuscenes import NuScenesDevkitDataset
    monkeypatch.setitem(sys.modules, "nuscenes", None)   # import fails even where it is installed
    with pytest.raises(UserError, match=r"pip install physdepth\[nuscenes\]"):
        NuScenesDevkitDataset(tmp_path, "train")


# ------------------------------------------------------------------------------- shared
def test_crop_rules_and_gt_crop_at_other_resolution(tmp_path):
    assert resolve_crop(960, 1280, (1152, 640), (1280, 960), "x") == (160, 64, 640, 1152)
    assert resolve_crop(120, 160, (1152, 640), (1280, 960), "x") == (20, 8, 80, 144)
    assert resolve_crop(384, 768, (1536, 768), (1600, 900), "x") is None        # already cropped
    assert resolve_crop(900, 1600, None, (1600, 900), "x") is None
    with pytest.raises(DataError, match="img.png: crop 1536x768 is larger than the image 1200x500"):
        resolve_crop(500, 1200, (1536, 768), (1600, 900), "img.png")
    gt = gt_pattern(60, 80, 0)
    np.testing.assert_array_equal(crop_depth(gt, (20, 8, 80, 144), (120, 160)), gt[10:50, 4:76])
    p = tmp_path / "s.txt"
    p.write_text("a\n# b\n\nc x\n-----\nd\n")
    chunks, commented = read_chunks(p)
    assert commented == 1 and [[(l.lineno, l.tokens) for l in c] for c in chunks] == \
        [[(1, ("a",)), (4, ("c", "x"))], [(6, ("d",))]]


@pytest.mark.parametrize("workers", [0, 2])
def test_default_collate_with_workers(kitti, robotcar, nuscenes, workers):
    for ds in (KittiDataset(kitti, "train", 20, 64), RobotCarDataset(robotcar, "train", 40, 72),
               NuScenesDataset(nuscenes, "train", 32, 64), KittiDataset(kitti, "test", 20, 64, False)):
        loader = torch.utils.data.DataLoader(ds, batch_size=2, num_workers=workers)
        batches = list(loader)
        assert sum(len(b["name"]) for b in batches) == len(ds)
        b = batches[0]
        assert b["image"].shape[:2] == (2, 3) and b["K"].shape == (2, 3, 3)
        assert b["distance"].shape == (2, b["sources"].shape[1]) and b["has_depth"].dtype == torch.bool
        assert math.isfinite(float(b["image"].sum()))


def test_collate_keeps_ground_truth_of_different_sizes_as_a_list():
    from physdepth.data.sample import make_sample
    from physdepth.data.readers.triplets import collate_samples
    img = np.zeros((8, 16, 3), np.float32)
    a = make_sample(img, [], np.eye(3), depth=np.ones((375, 1242), np.float32), name="a")
    b = make_sample(img, [], np.eye(3), depth=np.ones((370, 1224), np.float32), name="b")
    batch = collate_samples([a, b])
    assert batch["image"].shape == (2, 3, 8, 16) and batch["name"] == ["a", "b"]
    assert [tuple(d.shape) for d in batch["depth"]] == [(1, 375, 1242), (1, 370, 1224)]
    assert collate_samples([a, a])["depth"].shape == (2, 1, 375, 1242)
