"""Eigen metrics and `evaluate` against values computed by hand (Monodepth2 protocol)."""
from __future__ import annotations

import argparse
import json
import math

import numpy as np
import pytest
import torch

from physdepth.errors import UserError
from physdepth.evaluation import Protocol, depth_metrics, depth_metrics_many, evaluate, format_table
from physdepth.evaluation.metrics import crop_mask

# 2×3 example. GT: 0 = no ground truth, 100 > the 80 m cap: only 2, 4, 8, 5 count.
GT = np.array([[2.0, 4.0, 0.0], [8.0, 100.0, 5.0]])
PRED = np.array([[1.0, 2.0, 9.0], [5.0, 3.0, 100.0]])
G = [2.0, 4.0, 8.0, 5.0]  # valid GT, row-major


def _by_hand(p: list[float], g: list[float]) -> dict[str, float]:
    """The seven metrics written out term by term for four pixels."""
    n = len(g)
    ratios = [max(gi / pi, pi / gi) for gi, pi in zip(g, p)]
    return {
        "abs_rel": sum(abs(gi - pi) / gi for gi, pi in zip(g, p)) / n,
        "sq_rel": sum((gi - pi) ** 2 / gi for gi, pi in zip(g, p)) / n,
        "rmse": math.sqrt(sum((gi - pi) ** 2 for gi, pi in zip(g, p)) / n),
        "rmse_log": math.sqrt(sum(math.log(gi / pi) ** 2 for gi, pi in zip(g, p)) / n),
        "a1": sum(r < 1.25 for r in ratios) / n,
        "a2": sum(r < 1.25 ** 2 for r in ratios) / n,
        "a3": sum(r < 1.25 ** 3 for r in ratios) / n,
    }


def test_median_scaling_and_cap_by_hand():
    # median(GT 2,4,5,8) = 4.5; median(pred 1,2,5,100) = 3.5 (means of the middle pairs);
    # ratio 9/7; the scaled 100·9/7 = 128.6 is clipped to the 80 m cap.
    m = depth_metrics(PRED, GT, min_depth=1e-3, max_depth=80.0, median_scaling=True)
    assert m["ratio"] == pytest.approx(9 / 7)
    expected = _by_hand([9 / 7, 18 / 7, 45 / 7, 80.0], G)
    assert expected["abs_rel"] == pytest.approx((5 / 14 + 5 / 14 + 11 / 56 + 15) / 4)
    assert (expected["a1"], expected["a2"], expected["a3"]) == (0.25, 0.75, 0.75)
    for k, v in expected.items():
        assert m[k] == pytest.approx(v, rel=1e-12), k
    assert m["n_valid"] == 4


def test_no_median_scaling_by_hand():
    m = depth_metrics(torch.tensor(PRED)[None], torch.tensor(GT)[None], max_depth=80.0,
                      median_scaling=False)
    assert m["ratio"] == 1.0
    assert m["abs_rel"] == pytest.approx((1 / 2 + 2 / 4 + 3 / 8 + 75 / 5) / 4)  # 100 → 80
    for k, v in _by_hand([1.0, 2.0, 5.0, 80.0], G).items():
        assert m[k] == pytest.approx(v, rel=1e-12), k


def test_lower_cap_changes_the_valid_set():
    # max 6 m: GT 8 drops out; valid GT 2, 4, 5 with pred 1, 2, 100 (clipped to 6).
    m = depth_metrics(PRED, GT, max_depth=6.0, median_scaling=False)
    assert m["n_valid"] == 3
    assert m["abs_rel"] == pytest.approx((1 / 2 + 2 / 4 + 1 / 5) / 3)


def _monodepth2_reference(pred, gt, lo, hi, crop=None):
    """Independent NumPy transcription of the Monodepth2 protocol for random cross-checks."""
    mask = (gt > lo) & (gt < hi)
    if crop is not None:
        h, w = gt.shape
        c = np.array([0.40810811 * h, 0.99189189 * h, 0.03594771 * w, 0.96405229 * w]).astype(np.int32)
        cm = np.zeros_like(mask)
        cm[c[0]:c[1], c[2]:c[3]] = True
        mask &= cm
    p, g = pred[mask], gt[mask]
    p = p * np.median(g) / np.median(p)
    p = np.clip(p, lo, hi)
    th = np.maximum(g / p, p / g)
    return {"abs_rel": np.mean(np.abs(g - p) / g), "sq_rel": np.mean((g - p) ** 2 / g),
            "rmse": np.sqrt(np.mean((g - p) ** 2)),
            "rmse_log": np.sqrt(np.mean((np.log(g) - np.log(p)) ** 2)),
            "a1": np.mean(th < 1.25), "a2": np.mean(th < 1.25 ** 2), "a3": np.mean(th < 1.25 ** 3)}


@pytest.mark.parametrize("crop", [None, "garg"])
def test_matches_numpy_reference_on_random_maps(crop):
    rng = np.random.default_rng(0)
    gt = rng.uniform(0.5, 90, (37, 50)) * (rng.random((37, 50)) > 0.3)
    pred = rng.uniform(0.05, 30, (37, 50)).astype(np.float32)
    m = depth_metrics(pred, gt, 1e-3, 80.0, crop=crop)
    ref = _monodepth2_reference(pred.astype(np.float64), gt, 1e-3, 80.0, crop)
    for k, v in ref.items():
        assert m[k] == pytest.approx(v, rel=1e-9), k


def test_crop_excludes_pixels_outside():
    h, w = 37, 100
    mask = crop_mask(h, w, "garg")
    assert mask.sum() == (36 - 15) * (96 - 3)  # int(0.408·37)=15 … int(0.992·37)=36; cols 3 … 96
    gt = np.full((h, w), 10.0)
    pred = np.full((h, w), 10.0)
    pred[0, 0] = 1000.0  # wrong, but outside the Garg crop
    assert depth_metrics(pred, gt, crop="garg", median_scaling=False)["abs_rel"] == 0.0
    assert depth_metrics(pred, gt, median_scaling=False)["abs_rel"] > 0.0
    assert crop_mask(h, w, "eigen").sum() < h * w
    with pytest.raises(UserError, match="crop"):
        depth_metrics(pred, gt, crop="middle")


def test_no_valid_pixel_returns_none_and_bad_input_raises():
    assert depth_metrics(np.ones((4, 4)), np.zeros((4, 4))) is None
    assert depth_metrics(np.ones((4, 4)), np.full((4, 4), 90.0)) is None  # all beyond the cap
    with pytest.raises(UserError, match="shape"):
        depth_metrics(np.ones((4, 5)), np.ones((4, 4)))
    with pytest.raises(UserError, match="NaN"):
        depth_metrics(np.full((4, 4), np.nan), np.ones((4, 4)))
    with pytest.raises(UserError, match="min_depth"):
        depth_metrics(np.ones((4, 4)), np.ones((4, 4)), min_depth=5, max_depth=1)


def test_many_predictions_match_one_at_a_time():
    rng = np.random.default_rng(1)
    gt = rng.uniform(1, 50, (1, 9, 11))
    preds = rng.uniform(1, 50, (5, 1, 9, 11))
    many = depth_metrics_many(preds, gt)
    for i in range(5):
        one = depth_metrics(preds[i], gt)
        assert many[i] == pytest.approx(one, rel=1e-12)


# ---------------------------------------------------------------- evaluate
def _sample(depth, pred_value, name, condition="night", has_depth=None):
    """A sample whose image encodes the prediction: channel 0 = pred / 100 (see `_decoder`)."""
    depth = torch.as_tensor(depth, dtype=torch.float32)[None]
    h, w = 4, 6
    image = torch.zeros(3, h, w)
    image[0] = torch.as_tensor(pred_value, dtype=torch.float32) / 100.0
    has = bool((depth > 0).any()) if has_depth is None else has_depth
    return {"image": image, "depth": depth, "has_depth": torch.tensor(has),
            "condition": condition, "name": name}


def _decoder(images):
    """A 'model' that reads its answer from the image: depth = 100 · red."""
    return images[:, :1] * 100.0


def test_evaluate_averages_per_image_not_per_pixel():
    # Image A: 1 valid pixel, AbsRel 0.5. Image B: 23 valid pixels, AbsRel 0.
    gt_a = torch.zeros(4, 6)
    gt_a[0, 0] = 10.0
    gt_b = torch.full((4, 6), 10.0)
    gt_b[3, 5] = 0.0
    data = [_sample(gt_a, 15.0, "a", "night"), _sample(gt_b, 10.0, "b", "day"),
            _sample(torch.zeros(4, 6), 10.0, "c", "day")]  # no GT → skipped
    proto = Protocol(median_scaling=False, dataset="handmade")
    res = evaluate(_decoder, data, proto, batch_size=2, progress=False)
    assert res.count == 2 and len(res.skipped) == 1 and res.skipped[0]["name"] == "c"
    assert res.mean["abs_rel"] == pytest.approx(0.25)  # per pixel it would be 0.5/24
    assert res.per_condition["night"]["abs_rel"] == pytest.approx(0.5)
    assert res.per_condition["day"]["abs_rel"] == pytest.approx(0.0)
    table = format_table(res)
    assert proto.describe() in table and "night" in table and "day" in table
    assert "no scaling" in proto.describe() and "80 m" in proto.describe()
    d = json.loads(json.dumps(res.to_dict()))
    assert d["protocol"]["median_scaling"] is False and d["skipped"] == 1


def test_evaluate_resizes_prediction_to_gt_size_and_reports_ratios():
    gt = torch.full((8, 12), 20.0)  # GT twice the image size: prediction is resized to it
    data = [_sample(gt, 5.0, "x")]
    res = evaluate(_decoder, data, Protocol(), progress=False)
    assert res.per_image[0]["n_valid"] == 96
    assert res.mean["abs_rel"] == pytest.approx(0.0, abs=1e-6)
    assert res.ratio_stats["median"] == pytest.approx(4.0)


def test_evaluate_accepts_numpy_and_rejects_wrong_shapes():
    data = [_sample(torch.full((4, 6), 10.0), 10.0, "x")]
    res = evaluate(lambda x: _decoder(x).numpy(), data, Protocol(median_scaling=False),
                   progress=False)
    assert res.mean["abs_rel"] == pytest.approx(0.0, abs=1e-6)

    def wrong(images):
        return images  # (B, 3, H, W): three channels, not one

    wrong.name = "rgb-echo"
    with pytest.raises(UserError, match=r"rgb-echo.*\(1, 3, 4, 6\)"):
        evaluate(wrong, data, Protocol(), progress=False)


def test_evaluate_without_any_ground_truth_is_an_error():
    data = [_sample(torch.zeros(4, 6), 1.0, "x"), _sample(torch.zeros(4, 6), 1.0, "y")]
    with pytest.raises(UserError, match="no ground-truth depth"):
        evaluate(_decoder, data, Protocol(dataset="folder:/x"), progress=False)


def test_protocol_validates():
    with pytest.raises(UserError, match="depth range"):
        Protocol(min_depth=10, max_depth=5)
    with pytest.raises(UserError, match="crop"):
        Protocol(crop="centre")


def test_evaluate_command_prints_table_and_writes_json(tmp_path, monkeypatch, capsys):
    import physdepth.data.registry as registry
    import physdepth.runtime.load as inference
    from physdepth.cli.commands import evaluate as cmd

    data = [_sample(torch.full((4, 6), 10.0), 12.0, f"s{i}", "night") for i in range(3)]

    class FakePredictor:
        name, input_size = "fake", (4, 6)

        def __call__(self, images):
            return _decoder(images)

    monkeypatch.setattr(inference, "load", lambda path: FakePredictor())
    monkeypatch.setattr(registry, "build_dataset", lambda spec, split, h, w, with_sources: data)
    parser = argparse.ArgumentParser()
    cmd.add_arguments(parser)
    out = tmp_path / "res" / "eval.json"
    args = parser.parse_args(["--checkpoint", "x", "--data", "synth:night", "--max-depth", "50",
                              "--no-median-scaling", "--json", str(out), "--no-progress"])
    assert cmd.run(args) == 0
    text = capsys.readouterr().out
    assert "protocol:" in text and "0.001-50 m" in text
    result = json.loads(out.read_text())
    assert result["count"] == 3 and result["mean"]["abs_rel"] == pytest.approx(0.2, rel=1e-6)
    assert result["protocol"]["max_depth"] == 50 and result["protocol"]["dataset"] == "synth:night"
    assert [p.name for p in out.parent.iterdir()] == ["eval.json"]  # no temp file left


def _bilinear_upsample_by_hand(a: np.ndarray, h: int, w: int) -> np.ndarray:
    """Half-pixel-centre bilinear resize (torch's align_corners=False), written out: output pixel
    i samples the input at (i + 0.5)·H_in/H − 0.5, clamped to the first / last row."""
    hi, wi = a.shape
    out = np.empty((h, w))
    for i in range(h):
        y = min(max((i + 0.5) * hi / h - 0.5, 0.0), hi - 1)
        y0 = int(math.floor(y))
        y1, fy = min(y0 + 1, hi - 1), y - y0
        for j in range(w):
            x = min(max((j + 0.5) * wi / w - 0.5, 0.0), wi - 1)
            x0 = int(math.floor(x))
            x1, fx = min(x0 + 1, wi - 1), x - x0
            out[i, j] = ((1 - fy) * ((1 - fx) * a[y0, x0] + fx * a[y0, x1])
                         + fy * ((1 - fx) * a[y1, x0] + fx * a[y1, x1]))
    return out


def test_evaluate_resizes_bilinearly_to_the_gt_size():
    """A 4×6 prediction scored on 8×12 ground truth is upsampled bilinearly (Monodepth2): GT equal
    to the hand-computed bilinear upsampling of a ramp scores 0; the nearest-neighbour upsampling
    of the same ramp would be off by a quarter step at every other column."""
    from physdepth.evaluation.evaluate import resize_to
    r, c = np.mgrid[0:4, 0:6]
    pred = 10.0 + 2.0 * c + 1.5 * r                                   # metres, 10 … 24.5
    gt = _bilinear_upsample_by_hand(pred, 8, 12)
    # The ramp's bilinear upsampling, in closed form: 10 + 2·clamp(j/2 − 1/4) + 1.5·clamp(i/2 − 1/4).
    i, j = np.mgrid[0:8, 0:12]
    assert np.allclose(gt, 10 + 2 * np.clip(j / 2 - 0.25, 0, 5) + 1.5 * np.clip(i / 2 - 0.25, 0, 3))
    resized = resize_to(torch.tensor(pred, dtype=torch.float64)[None, None], (8, 12))
    assert np.allclose(resized[0, 0].numpy(), gt, atol=1e-12)
    data = [_sample(torch.tensor(gt), torch.tensor(pred), "ramp")]
    res = evaluate(_decoder, data, Protocol(median_scaling=False), progress=False)
    assert res.per_image[0]["n_valid"] == 96
    assert res.mean["abs_rel"] == pytest.approx(0.0, abs=1e-6)
    assert res.mean["rmse"] == pytest.approx(0.0, abs=1e-4)
    nearest = np.kron(pred, np.ones((2, 2)))
    assert np.mean(np.abs(nearest - gt) / gt) > 0.01                  # what a nearest resize would score
    # The study scores at GT size the same way (Protocol.score).
    scored = Protocol(median_scaling=False).score(torch.tensor(pred, dtype=torch.float32)[None, None],
                                                  torch.tensor(gt, dtype=torch.float32)[None])
    assert scored[0]["abs_rel"] == pytest.approx(0.0, abs=1e-6)
