"""The model shipped in the package (physdepth-lite-synth): found by name, the default of
predict / evaluate / study / demo, and a model that has learned depth on its world."""
from __future__ import annotations

import json

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from PIL import Image

from physdepth.cli import main
from physdepth.data import registry
from physdepth.models import zoo
from physdepth.runtime.load import load
from numpy_reference import reference_metrics

pytestmark = pytest.mark.usefixtures("one_thread")   # tests/conftest.py
NAME = zoo.DEFAULT_MODEL


def test_the_shipped_model_loads_by_name_checked_and_small() -> None:
    path = zoo.model_file(NAME)
    assert path.is_file() and path.stat().st_size <= 15e6            # the budget: 15 MB
    assert zoo.read_sums(zoo.SHIPPED / zoo.SUMS)[path.name] == zoo.sha256_file(path)
    predictor = load(NAME)
    assert predictor.name == NAME and predictor.cfg.model.preset == "lite"


def test_it_beats_a_constant_map_on_night_fog_and_rain_test_images() -> None:
    """Median-scaled AbsRel on 4 test streets a condition (the main job's split, 320x96) against
    a constant map's, both from the NumPy reference metric: the shipped weights hold depth (the
    model card's figures, on 32 streets and every condition: docs/model_card.md)."""
    predictor = load(NAME)
    for cond in ("night", "fog", "rain"):
        ds = registry.build_dataset(f"synth:{cond}", "test", 96, 320, with_sources=False, num_samples=4)
        ours, flat = [], []
        for i in range(len(ds)):
            sample = ds[i]
            gt = sample["depth"][0].numpy()
            with torch.no_grad():
                pred = F.interpolate(predictor(sample["image"][None]), size=gt.shape, mode="bilinear",
                                     align_corners=False)[0, 0].numpy()
            ours.append(reference_metrics(pred, gt, 1e-3, 80.0, None)["abs_rel"])
            flat.append(reference_metrics(np.ones_like(gt), gt, 1e-3, 80.0, None)["abs_rel"])
        assert np.mean(ours) < np.mean(flat), (cond, ours, flat)


def test_predict_without_a_checkpoint_uses_the_shipped_model(tmp_path, capsys) -> None:
    rng = np.random.default_rng(0)
    Image.fromarray(rng.integers(0, 255, (64, 96, 3), dtype=np.uint8)).save(tmp_path / "photo.png")
    assert main(["predict", str(tmp_path / "photo.png"), "--out", str(tmp_path / "d")]) == 0
    depth = np.load(tmp_path / "d" / "photo_depth.npy")
    assert depth.shape == (64, 96) and np.isfinite(depth).all() and (depth > 0).all()
    expected = load(NAME).predict(np.asarray(Image.open(tmp_path / "photo.png")))
    np.testing.assert_allclose(depth, expected, rtol=1e-5)


def test_evaluate_and_study_default_to_the_shipped_model(tmp_path) -> None:
    args = ["--data", "synth:fog", "--max-images", "2", "--height", "32", "--width", "96", "--no-progress"]
    assert main(["evaluate", *args, "--json", str(tmp_path / "e.json")]) == 0
    assert json.loads((tmp_path / "e.json").read_text())["model"] == NAME
    assert main(["study", *args, "--betas", "0,0.05", "--out", str(tmp_path / "s")]) == 0
    assert NAME in json.loads((tmp_path / "s" / "study.json").read_text())["models"]
