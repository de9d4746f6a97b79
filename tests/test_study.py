"""The attenuation-robustness study (Alg. blds): physics, statistics, batching, errors, files."""
from __future__ import annotations

import argparse
import json
import math

import numpy as np
import pytest
import torch

from physdepth.errors import UserError
from physdepth.evaluation import Protocol
from physdepth.files.atomic import atomic_open, write_json_atomic
from physdepth.evaluation.study import (DEFAULT_BETAS, attenuation_study, covariance,
                                        parse_airlight, parse_betas, pearson, plot_study,
                                        validate_betas)
from physdepth.physics.attenuation import attenuate

H, W = 6, 8
GREY = 0.6  # every test image is this grey: the attenuated value then tells t, hence beta


def _scene(i: int, holes: bool = True) -> dict:
    """A sample with GT rising with the row (2 … 40 m); optional holes (0 = no GT)."""
    depth = torch.linspace(2.0, 40.0, H)[:, None].repeat(1, W) * (1 + 0.1 * i)
    if holes:
        depth[0, :3] = 0.0
    return {"image": torch.full((3, H, W), GREY), "depth": depth[None],
            "has_depth": torch.tensor(True), "condition": "night" if i % 2 else "fog",
            "name": f"scene{i}"}


class Oracle:
    """Returns the ground truth of the image it is shown (holes filled with the cap).

    It knows the dataset order; the study feeds one image's levels per call (checked by `calls`).
    """

    name = "oracle"

    def __init__(self, data: list[dict], levels: int):
        self.gts = [d["depth"] for d in data]
        self.levels, self.calls, self.seen = levels, 0, 0

    def gt_for(self, n: int) -> torch.Tensor:
        gt = self.gts[self.seen // self.levels]
        self.seen += n
        return torch.where(gt > 0, gt, torch.tensor(80.0)).expand(n, 1, H, W)

    def __call__(self, images: torch.Tensor) -> torch.Tensor:
        self.calls += 1
        return self.gt_for(images.shape[0]).clone()


class FogReader(Oracle):
    """Knows the GT, reads beta from the haze and answers gt·(1 + k·beta): AbsRel = k·beta."""

    name = "fog-reader"
    k = 4.0

    def __call__(self, images: torch.Tensor) -> torch.Tensor:
        self.calls += 1
        gt = self.gt_for(images.shape[0])
        t = ((images[:, :1] - 0.1) / (GREY - 0.1)).clamp(1e-12, 1.0)  # I' = I·t + A(1 − t)
        beta = (-torch.log(t) / gt).mean(dim=(1, 2, 3), keepdim=True)
        return gt * (1 + self.k * beta)


# ---------------------------------------------------------------- the perturbation
def test_attenuate_beta_zero_is_identity_and_large_beta_is_airlight():
    img = torch.rand(3, H, W)
    depth = torch.rand(1, H, W) * 30 + 1
    assert torch.equal(attenuate(img, depth, 0.0), img)
    foggy = attenuate(img, depth, 20.0, airlight=(0.1, 0.2, 0.3))
    assert torch.allclose(foggy, torch.tensor([0.1, 0.2, 0.3]).view(3, 1, 1).expand(3, H, W), atol=1e-6)


def test_attenuate_values_shapes_and_holes():
    img = torch.full((3, 2, 2), 0.5)
    depth = torch.tensor([[10.0, 0.0], [float("nan"), 20.0]])  # two holes → 80 m
    out = attenuate(img, depth, [0.0, 0.1, 0.05])
    assert out.shape == (3, 3, 2, 2)
    t = math.exp(-1.0)
    assert out[1, 0, 0, 0].item() == pytest.approx(0.5 * t + 0.1 * (1 - t), rel=1e-6)
    t_cap = math.exp(-0.05 * 80.0)
    assert out[2, 0, 0, 1].item() == pytest.approx(0.5 * t_cap + 0.1 * (1 - t_cap), rel=1e-6)
    assert out[2, 0, 1, 0] == out[2, 0, 0, 1]  # NaN and 0 both take the cap
    batch = attenuate(torch.rand(4, 3, H, W), torch.rand(4, 1, H, W) + 1, torch.tensor(DEFAULT_BETAS))
    assert batch.shape == (11, 4, 3, H, W)
    # the farther the pixel or the thicker the air, the closer to the airlight
    levels = attenuate(torch.full((3, 1, 3), 0.9), torch.tensor([[1.0, 10.0, 50.0]]), DEFAULT_BETAS)
    assert (levels[1:] < levels[:-1]).all() and (levels[1:, :, :, 1:] < levels[1:, :, :, :-1]).all()


def test_attenuate_numpy_in_numpy_out_and_errors():
    out = attenuate(np.full((3, 2, 2), 0.5, np.float32), np.full((2, 2), 5.0), 0.1)
    assert isinstance(out, np.ndarray) and out.shape == (3, 2, 2)
    with pytest.raises(UserError, match="does not match"):
        attenuate(torch.rand(3, 4, 4), torch.rand(1, 4, 5), 0.1)
    with pytest.raises(UserError, match="beta"):
        attenuate(torch.rand(3, 4, 4), torch.rand(1, 4, 4), -0.1)
    with pytest.raises(UserError, match="airlight"):
        attenuate(torch.rand(3, 4, 4), torch.rand(1, 4, 4), 0.1, airlight=(0.1, 2.0, 0.1))


# ---------------------------------------------------------------- parameters and statistics
def test_betas_validation_and_parsing():
    assert parse_betas("0,0.005,...,0.05") == list(DEFAULT_BETAS)
    assert parse_betas("0, 0.01,0.03") == [0.0, 0.01, 0.03]
    for bad, why in [("0,a,0.1", "not a number"), ("0,0.02,0.01", "ascending"),
                     ("0.01", "at least 2"), ("0,0.01,...,0.025", "not reached"),
                     ("0,nan", "finite"), ("-0.01,0", ">= 0")]:
        with pytest.raises(UserError, match=f"betas: .*{why}"):
            parse_betas(bad)
    with pytest.raises(UserError, match="betas: must be numbers"):
        validate_betas([0, "x"])
    with pytest.raises(UserError, match="betas: .*ascending"):
        validate_betas([0.0, 0.0])
    assert parse_airlight("0.2") == pytest.approx((0.2, 0.2, 0.2))


def test_pearson_and_covariance():
    b = [0.0, 0.01, 0.02, 0.03]
    assert pearson(b, [1, 3, 5, 7]) == pytest.approx(1.0)
    assert pearson(b, [7, 5, 3, 1]) == pytest.approx(-1.0)
    assert pearson(b, [0.2] * 4) is None
    assert covariance(b, [1, 3, 5, 7]) == pytest.approx(np.cov(b, [1, 3, 5, 7])[0, 1])


# ---------------------------------------------------------------- the study
def test_oracle_scores_zero_everywhere_and_is_skipped_as_constant():
    data = [_scene(i) for i in range(3)]
    oracle = Oracle(data, len(DEFAULT_BETAS))
    res = attenuation_study({"oracle": oracle}, data, DEFAULT_BETAS, protocol=Protocol(),
                            progress=False)
    m = res.models["oracle"]
    assert m.curve == [0.0] * 11 and m.score is None
    assert m.skipped_constant == 3 and m.cov_mean == 0.0
    assert oracle.calls == 3 and m.calls == 3  # 11 levels of one image = one forward pass
    d = res.to_dict()["models"]["oracle"]
    assert d["score"] is None and d["n_scored"] == 0


def test_linear_error_gives_rho_one_and_batched_calls():
    data = [_scene(i, holes=False) for i in range(3)]
    betas = [0.0, 0.01, 0.02, 0.03, 0.04]
    reader = FogReader(data, len(betas))
    res = attenuation_study({"reader": reader}, data, betas,
                            protocol=Protocol(median_scaling=False), progress=False)
    m = res.models["reader"]
    assert reader.calls == 3 and m.skipped_constant == 0
    assert m.score == pytest.approx(1.0, abs=1e-6)
    assert m.curve == pytest.approx([FogReader.k * b for b in betas], abs=1e-5)
    # cov(beta, k·beta) = k·var(beta)
    assert m.cov_mean == pytest.approx(FogReader.k * np.var(betas, ddof=1), rel=1e-4)
    # with median scaling a global scale error vanishes: the error is constant, no rho
    reader2 = FogReader(data, len(betas))
    res2 = attenuation_study({"r": reader2}, data, betas, progress=False)
    assert res2.models["r"].score is None and res2.models["r"].skipped_constant == 3


@pytest.mark.parametrize("batch_levels,level_batch,calls_per_image", [(True, 4, 3), (False, 16, 11)])
def test_level_chunking_keeps_results(batch_levels, level_batch, calls_per_image):
    data = [_scene(i, holes=False) for i in range(2)]
    reader = FogReader(data, len(DEFAULT_BETAS))
    res = attenuation_study({"r": reader}, data, DEFAULT_BETAS, protocol=Protocol(median_scaling=False),
                            batch_levels=batch_levels, level_batch=level_batch, progress=False)
    assert reader.calls == 2 * calls_per_image == res.models["r"].calls
    assert res.models["r"].score == pytest.approx(1.0, abs=1e-6)


def test_several_models_share_images_and_gt_skips_are_counted():
    data = [_scene(0, holes=False), _scene(1, holes=False)]
    no_gt = {**_scene(2), "depth": torch.zeros(1, H, W), "has_depth": torch.tensor(False)}
    data_with_gap = [data[0], no_gt, data[1]]
    betas = [0.0, 0.02, 0.04]
    const = lambda x: torch.full((x.shape[0], 1, H, W), 10.0)  # noqa: E731
    res = attenuation_study({"reader": FogReader(data, 3), "const": const}, data_with_gap, betas,
                            protocol=Protocol(median_scaling=False), progress=False)
    assert [s["name"] for s in res.skipped_images] == ["scene2"]
    assert [im["name"] for im in res.models["const"].images] == ["scene0", "scene1"]
    assert res.models["const"].skipped_constant == 2 and res.models["reader"].score == pytest.approx(1.0)


def test_gt_at_another_resolution_is_resized_for_the_fog_and_the_score():
    fine = torch.linspace(2.0, 40.0, 2 * H)[:, None].repeat(1, 2 * W)  # GT at twice the image size
    data = [{**_scene(0), "depth": fine[None]}]
    shapes = []

    def near_is_bright(images):  # depth from brightness, after the fog was added
        shapes.append(tuple(images.shape))
        return 1.0 / images[:, :1]

    res = attenuation_study({"m": near_is_bright}, data, [0.0, 0.02, 0.04], progress=False)
    assert shapes == [(3, 3, H, W)]
    m = res.models["m"]
    # β = 0: the grey image gives a constant answer, scaled to median(GT), scored at GT size
    g = fine.double().numpy().ravel()
    assert m.images[0]["abs_rel"][0] == pytest.approx(np.mean(np.abs(g - np.median(g)) / g), rel=1e-5)
    # with fog the far rows darken → 1/I grows with depth: the error falls as beta rises
    assert m.curve[0] > m.curve[1] > m.curve[2] and m.score == pytest.approx(-1.0, abs=0.05)


def test_study_errors():
    data = [_scene(0)]
    with pytest.raises(UserError, match="betas: .*ascending"):
        attenuation_study({"o": Oracle(data, 2)}, data, [0.02, 0.01], progress=False)
    with pytest.raises(UserError, match="betas: must be numbers"):
        attenuation_study({"o": Oracle(data, 2)}, data, ["fog", 0.1], progress=False)
    no_gt = [{**_scene(0), "depth": torch.zeros(1, H, W), "has_depth": torch.tensor(False)}]
    with pytest.raises(UserError, match="has no ground-truth depth: the study needs it"):
        attenuation_study({"o": Oracle(data, 2)}, no_gt, [0, 0.01],
                          protocol=Protocol(dataset="folder:/mine"), progress=False)
    with pytest.raises(UserError, match=r"model flat.*\(2, 8\).*\(2, 1, 6, 8\)"):
        attenuation_study({"flat": lambda x: torch.ones(x.shape[0], W)}, data, [0, 0.01], progress=False)
    with pytest.raises(UserError, match="not callable"):
        attenuation_study({"x": 3}, data, [0, 0.01], progress=False)


def test_plot_and_json_are_written_atomically(tmp_path):
    data = [_scene(i, holes=False) for i in range(2)]
    res = attenuation_study({"reader": FogReader(data, 3)}, data, [0, 0.02, 0.04],
                            protocol=Protocol(median_scaling=False), progress=False)
    png = plot_study(res, tmp_path / "fig" / "study.png")
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    write_json_atomic(tmp_path / "fig" / "study.json", res.to_dict())
    assert sorted(p.name for p in (tmp_path / "fig").iterdir()) == ["study.json", "study.png"]
    # a failure inside the block leaves neither the file nor a temporary behind
    with pytest.raises(RuntimeError):
        with atomic_open(tmp_path / "half.txt") as fh:
            fh.write("partial")
            raise RuntimeError("disk on fire")
    assert not (tmp_path / "half.txt").exists() and not list(tmp_path.glob(".half*"))
    with pytest.raises(TypeError):  # unserialisable → fails before any file exists
        write_json_atomic(tmp_path / "bad.json", {"x": object()})
    assert not list(tmp_path.glob("*bad*"))


# ---------------------------------------------------------------- the command
def _run_study(tmp_path, monkeypatch, data, extra):
    import physdepth.data.registry as registry
    from physdepth.cli.commands import study as cmd
    monkeypatch.setattr(registry, "build_dataset", lambda spec, split, h, w, with_sources: data)
    parser = argparse.ArgumentParser()
    cmd.add_arguments(parser)
    args = parser.parse_args(["--data", "synth:night", "--out", str(tmp_path / "out"),
                              "--no-progress", *extra])
    return cmd.run(args)


USER_MODULE = """
import torch

class Shrinking:
    name = "shrinking"
    def __call__(self, images):  # brightness as depth: fog darkens far pixels, so they come out near
        return 20.0 * images[:, :1]

def broken(images):
    if images.shape[0] and _state["n"] >= 1:
        raise RuntimeError("GPU melted")
    _state["n"] += 1
    return torch.ones(images.shape[0], 1, images.shape[2], images.shape[3])

_state = {"n": 0}
not_a_function = 3
"""


def test_study_command_with_checkpoint_and_user_callable(tmp_path, monkeypatch, capsys):
    import physdepth.runtime.load as inference

    data = [_scene(i) for i in range(3)]

    class FakeCheckpoint(Oracle):
        input_size = (H, W)

    monkeypatch.setattr(inference, "load", lambda path: FakeCheckpoint(data, 3))
    (tmp_path / "mymodels.py").write_text(USER_MODULE)
    rc = _run_study(tmp_path, monkeypatch, data,
                    ["--checkpoint", "run1", "--model", f"{tmp_path / 'mymodels.py'}:Shrinking",
                     "--betas", "0,0.02,...,0.04", "--max-depth", "60"])
    assert rc == 0
    text = capsys.readouterr().out
    assert "protocol:" in text and "oracle" in text and "shrinking" in text
    study = json.loads((tmp_path / "out" / "study.json").read_text())
    assert study["betas"] == [0.0, 0.02, 0.04] and study["protocol"]["max_depth"] == 60
    assert study["models"]["oracle"]["skipped_constant"] == 3
    s = study["models"]["shrinking"]
    assert s["n_scored"] == 3 and s["score"] > 0.9  # the thicker the air, the worse it gets
    assert s["curve"][0] < s["curve"][1] < s["curve"][2]
    assert (tmp_path / "out" / "study.png").stat().st_size > 1000
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == ["study.json", "study.png"]


def test_study_command_failure_leaves_no_files(tmp_path, monkeypatch):
    data = [_scene(i) for i in range(3)]
    (tmp_path / "mymodels.py").write_text(USER_MODULE)
    with pytest.raises(UserError, match="model .*broken.*GPU melted"):
        _run_study(tmp_path, monkeypatch, data, ["--model", f"{tmp_path / 'mymodels.py'}:broken"])
    assert not (tmp_path / "out").exists()
    for spec, why in [(f"{tmp_path / 'none.py'}:f", "not found"),
                      (f"{tmp_path / 'mymodels.py'}:missing", "no attribute"),
                      (f"{tmp_path / 'mymodels.py'}:not_a_function", "not callable"),
                      ("no_such_module_xyz:f", "cannot import"), ("justaname", "MODULE:CALLABLE")]:
        with pytest.raises(UserError, match=why):
            _run_study(tmp_path, monkeypatch, data, ["--model", spec])
    with pytest.raises(UserError, match="betas"):
        _run_study(tmp_path, monkeypatch, data, ["--model", "x:y", "--betas", "0.05,0"])
    assert not (tmp_path / "out").exists()


def test_study_command_on_a_real_trained_checkpoint(tmp_path, capsys):
    """`physdepth study --checkpoint RUN` on a run trained (one step) through the library, with
    the real physdepth.runtime.pytorch.load: at β = 0 the study's AbsRel is the evaluation's AbsRel,
    computed here in NumPy from the checkpoint's own predictions."""
    import torch.nn.functional as F

    from numpy_reference import reference_metrics
    from physdepth.cli import main
    from physdepth.config import Config, apply_overrides
    from physdepth.data.registry import build_dataset
    from physdepth.runtime.load import load
    from physdepth.training.module import fit

    torch.set_num_threads(1)
    run = tmp_path / "run"
    cfg = apply_overrides(Config(), ["data.height=64", "data.width=128", "data.batch_size=1",
                                     "data.num_workers=0", "data.train_samples=2", "data.val_samples=1",
                                     "train.max_steps=1", "train.checkpoint_every=1"])
    fit(cfg, run, progress=False)
    out = tmp_path / "study"
    assert main(["study", "--checkpoint", str(run), "--data", "synth:night", "--max-images", "2",
                 "--betas", "0,0.02,0.04", "--max-depth", "60", "--out", str(out), "--no-progress"]) == 0
    assert "protocol:" in capsys.readouterr().out
    study = json.loads((out / "study.json").read_text())
    assert study["betas"] == [0.0, 0.02, 0.04] and study["protocol"]["max_depth"] == 60
    (name, model), = study["models"].items()
    assert model["n_images"] == 2 and len(model["curve"]) == 3
    predictor = load(run)
    data = build_dataset("synth:night", "test", 64, 128, with_sources=False)
    for i, row in enumerate(model["per_image"]):
        sample = data[i]
        assert row["name"] == sample["name"] and len(row["abs_rel"]) == 3
        gt = sample["depth"][0].numpy()
        pred = F.interpolate(predictor(sample["image"][None]), size=gt.shape, mode="bilinear",
                             align_corners=False)[0, 0].numpy()
        assert row["abs_rel"][0] == pytest.approx(reference_metrics(pred, gt, 1e-3, 60.0, None)["abs_rel"],
                                                  rel=1e-4)
        assert row["abs_rel"][1:] != [row["abs_rel"][0]] * 2      # the fog changed the prediction
    assert sorted(p.name for p in out.iterdir()) == ["study.json", "study.png"]
