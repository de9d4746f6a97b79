"""Train 2 steps and evaluate on each real-dataset fixture through the CLI (`--data kind:DIR`).

The protocol each dataset documents (KITTI: Garg crop, 80 m; RobotCar: 50 m; nuScenes: 80 m) must
reach `evaluate`, and the metrics it reports must equal an independent NumPy computation of the
Eigen metrics from the same predictions and ground truth.
"""
import importlib
import json

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from fixtures_datasets import (KITTI_DATE, KITTI_DRIVE, KITTI_MIXED_SIZES, KITTI_TEST, _save_depth_png,
                               gt_pattern, make_kitti, make_kitti_mixed_sizes, make_nuscenes,
                               make_robotcar)
from numpy_reference import reference_metrics
from physdepth.cli import main

evaluate_mod = importlib.import_module("physdepth.evaluation.evaluate")  # physdepth.evaluation.evaluate is also a function
MAKERS = {"kitti": make_kitti, "robotcar": make_robotcar, "nuscenes": make_nuscenes}
# What each reader documents as its evaluation protocol (min_depth 1e-3 m and median scaling for all).
EXPECTED_PROTOCOL = {"kitti": dict(crop="garg", max_depth=80.0), "robotcar": dict(crop=None, max_depth=50.0),
                     "nuscenes": dict(crop=None, max_depth=80.0)}
@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """kind -> (data root, run dir), each trained 2 steps through the CLI on first use."""
    cache = {}

    def get(kind):
        if kind not in cache:
            torch.set_num_threads(1)
            tmp = tmp_path_factory.mktemp(kind)
            root = MAKERS[kind](tmp / kind)
            run = tmp / "run"
            assert main(["train", "--data", f"{kind}:{root}", "--max-steps", "2", "--height", "64",
                         "--width", "128", "--batch-size", "1", "--out", str(run), "--no-eval",
                         "--no-progress", "data.num_workers=0", "train.checkpoint_every=2",
                         "data.val_samples=1"]) == 0
            ckpt = torch.load(run / "checkpoints" / "last.ckpt", map_location="cpu", weights_only=True)
            assert ckpt["global_step"] == 2
            cache[kind] = root, run
        return cache[kind]
    return get


def _evaluate_cli(spec, run, out, monkeypatch, extra=()):
    """`physdepth evaluate` at its default batch size; returns (JSON result, the Protocol and the
    dataset evaluate() was called with)."""
    seen = {}
    real = evaluate_mod.evaluate

    def spy(predict_fn, dataset, protocol=None, **kwargs):
        seen.update(protocol=protocol, dataset=dataset, kwargs=kwargs)
        return real(predict_fn, dataset, protocol, **kwargs)

    monkeypatch.setattr(importlib.import_module("physdepth.cli.commands.evaluate"), "evaluate", spy)
    assert main(["evaluate", "--checkpoint", str(run), "--data", spec, "--json", str(out),
                 "--no-progress", *extra]) == 0
    return json.loads(out.read_text()), seen


def _check_against_reference(result, dataset, run, protocol):
    """Every per-image row and the means equal the NumPy reference on the same predictions."""
    from physdepth.runtime.load import load
    predictor = load(run)
    rows = {r["name"]: r for r in result["per_image"]}
    assert len(rows) == result["count"] == len(dataset)
    refs = []
    for i in range(len(dataset)):
        sample = dataset[i]
        gt = sample["depth"][0].numpy()
        pred = predictor(sample["image"][None])                              # (1, 1, H, W) at model size
        pred = F.interpolate(pred, size=gt.shape, mode="bilinear", align_corners=False)[0, 0].numpy()
        ref = reference_metrics(pred, gt, protocol.min_depth, protocol.max_depth, protocol.crop)
        row = rows[sample["name"]]
        assert row["n_valid"] == ref["n_valid"] > 0
        for k in ("abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3"):
            assert row[k] == pytest.approx(ref[k], rel=1e-4, abs=1e-6), (sample["name"], k)
        refs.append(ref)
    for k in ("abs_rel", "rmse", "a1"):
        assert result["mean"][k] == pytest.approx(np.mean([r[k] for r in refs]), rel=1e-4, abs=1e-6)


@pytest.mark.parametrize("kind", sorted(MAKERS))
def test_train_two_steps_and_evaluate(kind, runs, tmp_path, monkeypatch):
    root, run = runs(kind)
    result, seen = _evaluate_cli(f"{kind}:{root}", run, tmp_path / "eval.json", monkeypatch)
    protocol = seen["protocol"]
    expected = EXPECTED_PROTOCOL[kind]
    assert (protocol.crop, protocol.max_depth) == (expected["crop"], expected["max_depth"])
    assert protocol.min_depth == 1e-3 and protocol.median_scaling
    assert result["protocol"]["crop"] == expected["crop"] and result["protocol"]["max_depth"] == expected["max_depth"]
    _check_against_reference(result, seen["dataset"], run, protocol)


def test_evaluate_batches_kitti_ground_truth_of_mixed_sizes(runs, tmp_path, monkeypatch):
    """Eigen test maps of different native sizes (375×1242 … 370×1226, scaled) are evaluated at
    the default batch size (4: all three test images in one batch), each at its own size."""
    _, run = runs("kitti")
    root = make_kitti_mixed_sizes(tmp_path / "kitti_mixed")
    result, seen = _evaluate_cli(f"kitti:{root}", run, tmp_path / "eval.json", monkeypatch)
    assert seen["kwargs"]["batch_size"] == 4 and result["count"] == len(KITTI_TEST) == 3
    dataset = seen["dataset"]
    for i, frame in enumerate(KITTI_TEST):
        w, h = KITTI_MIXED_SIZES[frame]
        gt = dataset[i]["depth"][0].numpy()
        assert gt.shape == (h, w)                                  # native size kept
        np.testing.assert_array_equal(gt, gt_pattern(h, w, frame))
    _check_against_reference(result, dataset, run, seen["protocol"])


def test_library_evaluate_and_study_batch_mixed_sizes(tmp_path):
    """The library functions batch mixed-size ground truth by default too."""
    from physdepth.data.readers.kitti import KittiDataset
    from physdepth.evaluation.evaluate import Protocol, evaluate
    from physdepth.evaluation.study import attenuation_study
    root = make_kitti_mixed_sizes(tmp_path / "k")
    data = KittiDataset(root, "test", 64, 128, with_sources=False)
    calls = []

    def constant(images):
        calls.append(images.shape[0])
        return torch.full((images.shape[0], 1, *images.shape[-2:]), 7.0)

    result = evaluate(constant, data, Protocol(crop="garg"), progress=False)
    assert result.count == 3 and calls == [3]          # one batch of three mixed-size maps
    assert sorted(r["n_valid"] for r in result.per_image) == sorted(
        reference_metrics(np.full((h, w), 7.0), gt_pattern(h, w, f), 1e-3, 80.0, "garg")["n_valid"]
        for f, (w, h) in KITTI_MIXED_SIZES.items())
    study = attenuation_study({"const": constant}, data, betas=[0.0, 0.02], protocol=Protocol(crop="garg"),
                              progress=False)
    assert len(study.models["const"].images) == 3


def test_training_batches_kitti_ground_truth_of_mixed_sizes(tmp_path, monkeypatch):
    """KITTI's train ground truth differs in size from date to date: a training batch holding
    two sizes trains, with the maps kept as a list (collate_samples), also with Model B, whose
    attenuation reads the ground truth."""
    import physdepth.training.module as train_mod
    from physdepth.data.readers.kitti import KittiDataset
    root = make_kitti(tmp_path / "k")
    gt_dir = root / KITTI_DATE / KITTI_DRIVE / "proj_depth" / "groundtruth" / "image_02"
    _save_depth_png(gt_dir / f"{2:010d}.png", gt_pattern(20, 64, 2))   # frame 2: half size
    data = KittiDataset(root, "train", 32, 64, with_sources=True)
    assert len({tuple(data[i]["depth"].shape) for i in range(len(data))}) == 2
    seen = []
    real = train_mod.PhysDepthModule._network_input

    def spy(self, batch):
        seen.append(batch["depth"])
        return real(self, batch)

    monkeypatch.setattr(train_mod.PhysDepthModule, "_network_input", spy)
    assert main(["train", "--data", f"kitti:{root}", "--max-steps", "1", "--height", "32", "--width", "64",
                 "--batch-size", str(len(data)), "--out", str(tmp_path / "run"), "--no-eval",
                 "--no-progress", "--threads", "1", "data.num_workers=0", "data.augment_attenuation=true",
                 # gt: the setting whose attenuation reads the ground truth (the default, the
                 # network's own depth, reads none)
                 "data.augment_depth=gt", "train.checkpoint_every=1000", "data.val_samples=1"]) == 0
    assert len(seen) == 1 and isinstance(seen[0], list) and len(seen[0]) == len(data)
    assert {tuple(d.shape) for d in seen[0]} == {tuple(data[i]["depth"].shape) for i in range(len(data))}
