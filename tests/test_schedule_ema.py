"""Training that converges: the LR schedule, the EMA of the weights and what model.safetensors holds
(train.schedule, warmup_steps, lr_final_ratio, ema_decay, select).

Kept small: the LR curves come from the scheduler the LightningModule builds (no training); the
trainings are in-process, 2-4 steps of a model on timm's test backbones at 32x96:
- R: cosine + warm-up, EMA, select=best, validation every 2 steps whose scores are shifted so
  that step 2 scores best (the real scores barely move in 4 steps), via the CLI (metrics.json);
- K: R's config stopped by an exception at step 2, then resumed to 4: the same LRs, EMA, best
  step and weights as R, to the bit (the step-2 checkpoint is written before step 2's
  validation, which Lightning does not rerun on resume: the module scores it again);
- E: select=ema, two steps: model.safetensors is the EMA recomputed here from the raw weights.
"""
from __future__ import annotations

import copy
import csv
import json
import os
import random
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from safetensors import safe_open
from safetensors.torch import load_file

import physdepth.training.module as train_mod
from physdepth.cli import main
from physdepth.config import Config, TrainConfig, apply_overrides, apply_preset
from physdepth.errors import UserError
from physdepth.training.module import PhysDepthModule, lr_factor
from global_state import restored_global_state

pytestmark = pytest.mark.usefixtures("one_thread")   # tests/conftest.py

# timm's test backbones and the short pose net: the tiny preset's structure at a fraction of its cost
SMALL_MODEL = ["model.encoder=test_resnet", "model.ppm_encoder=test_convnext", "model.neck_dim=32",
               "model.decoder_channels=[8,8,16,16,32]", "model.attention_heads=2", "model.pose_variant=short"]
FLAGS = ["--preset", "tiny", "--height", "32", "--width", "96", "--batch-size", "2", "--no-progress",
         "--accelerator", "cpu"]
OVERRIDES = ["data.num_workers=0", "data.train_samples=8", "data.val_samples=2", "data.test_samples=2",
             "train.predictions_to_write=0", "train.log_every=1", *SMALL_MODEL]
# R and K: every new field away from its default
CONVERGE = ["train.max_steps=4", "train.checkpoint_every=2", "train.val_every=2", "train.schedule=cosine",
            "train.warmup_steps=1", "train.lr_final_ratio=0.25", "train.ema_decay=0.5", "train.select=best"]
SHIFT = {4: 1.0}   # added to step 4's validation scores: step 2 is the best


def config(*overrides: str) -> Config:
    cfg = apply_preset(Config(), "tiny")
    cfg.data.height, cfg.data.width, cfg.data.batch_size = 32, 96, 2
    cfg.train.accelerator = "cpu"
    return apply_overrides(cfg, [*OVERRIDES, *overrides])


def state(module: torch.nn.Module) -> dict[str, torch.Tensor]:
    return {k: v.detach().clone() for k, v in module.state_dict().items()}


def equal(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor]) -> bool:
    return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def weights(run: Path) -> dict[str, torch.Tensor]:
    return load_file(str(run / "model.safetensors"))


def selected(run: Path) -> dict:
    with safe_open(str(run / "model.safetensors"), framework="pt") as f:
        return json.loads(f.metadata()["selected"])


def val_log(run: Path) -> list[dict[str, str]]:
    with open(run / "logs" / "metrics.csv", newline="") as f:
        return [r for r in csv.DictReader(f) if r.get("val/abs_rel")]


class Stop(Exception):
    """Ends a training between two steps, as a kill would (its last.ckpt stays)."""


@pytest.fixture(scope="module", autouse=True)
def _restore_global_state():
    """fit seeds every RNG, sets torch's deterministic flag and PL_* variables: put them back."""
    with restored_global_state():
        yield


def recording(mp: pytest.MonkeyPatch, log: list[dict], shift: dict[int, float] | None = None,
              stop_at: int | None = None) -> None:
    """Patch PhysDepthModule to record, at every optimiser step, the LRs it ran at and the
    weights (trained and EMA) after it; to shift the validation scores of some steps; to stop
    the run before step `stop_at`."""
    real_step, real_score = PhysDepthModule.optimizer_step, PhysDepthModule._val_abs_rel
    real_start = PhysDepthModule.on_train_batch_start

    def optimizer_step(self, epoch, batch_idx, optimizer, closure=None):
        entry = {"step": self.global_step, "lr": [g["lr"] for g in optimizer.param_groups]}
        if self.global_step == 0:
            entry["init"] = state(self.model)
        real_step(self, epoch, batch_idx, optimizer, closure)
        entry["weights"] = state(self.model)
        entry["ema"] = state(self.ema.module) if self.ema is not None else None
        log.append(entry)

    def score(self, pred, gt):
        pred, value = real_score(self, pred, gt)
        return pred, None if value is None else value + (shift or {}).get(self.global_step, 0.0)

    def on_train_batch_start(self, batch, batch_idx):
        if self.global_step == stop_at:
            raise Stop
        return real_start(self, batch, batch_idx)

    mp.setattr(PhysDepthModule, "optimizer_step", optimizer_step)
    mp.setattr(PhysDepthModule, "_val_abs_rel", score)
    mp.setattr(PhysDepthModule, "on_train_batch_start", on_train_batch_start)


@pytest.fixture(scope="module")
def runs(tmp_path_factory) -> dict:
    tmp = tmp_path_factory.mktemp("converge")
    out = {"R": tmp / "R", "K": tmp / "K", "E": tmp / "E", "log": {"R": [], "K": [], "E": []}}
    with pytest.MonkeyPatch.context() as mp:
        recording(mp, out["log"]["R"], SHIFT)
        assert main(["train", "--out", str(out["R"]), *FLAGS, *OVERRIDES, *CONVERGE]) == 0
    cfg = config(*CONVERGE)
    with pytest.MonkeyPatch.context() as mp:
        recording(mp, out["log"]["K"], SHIFT, stop_at=2)
        with pytest.raises(Stop):
            train_mod.fit(cfg, out["K"], progress=False)
    out["K_at_stop"] = torch.load(out["K"] / "checkpoints" / "last.ckpt", map_location="cpu", weights_only=True)
    with pytest.MonkeyPatch.context() as mp:
        recording(mp, out["log"]["K"], SHIFT)
        train_mod.fit(cfg, out["K"], resume=True, progress=False)
    with pytest.MonkeyPatch.context() as mp:
        recording(mp, out["log"]["E"])
        train_mod.fit(config("train.max_steps=2", "train.val_every=2", "train.checkpoint_every=100",
                             "train.lr=2e-3", "train.ema_decay=0.5", "train.select=ema"), out["E"], progress=False)
    return out


# --------------------------------------------------------------------------- LR schedule
def lrs(*overrides: str, steps: int) -> list[list[float]]:
    """The LRs of every param group at steps 0..steps-1, from the scheduler the module builds."""
    cfg = config(*overrides)
    with pytest.MonkeyPatch.context() as mp:   # the param groups need a model, not a trained one
        mp.setattr(train_mod, "build_model", lambda c, **kw: _small_net(c))
        opt = PhysDepthModule(cfg.to_dict()).configure_optimizers()
    assert opt["lr_scheduler"]["interval"] == "step" and opt["lr_scheduler"]["frequency"] == 1
    optimizer, scheduler = opt["optimizer"], opt["lr_scheduler"]["scheduler"]
    seen = []
    for _ in range(steps):
        seen.append([g["lr"] for g in optimizer.param_groups])
        optimizer.step()
        scheduler.step()
    return seen


_NET: dict = {}


def _small_net(cfg: Config) -> torch.nn.Module:
    if "net" not in _NET:
        from physdepth.models.build import build_model
        torch.manual_seed(0)
        _NET["net"] = build_model(cfg)
    return _NET["net"]


def test_schedules_give_the_documented_lr_at_every_step():
    lr, plr = TrainConfig().lr, TrainConfig().physics_lr
    constant = lrs(steps=6)
    assert constant == [[lr, plr]] * 6                                    # the default: today's
    def both(factors) -> list[float]:   # the network's and the physics group's LR, step by step
        return [x for f in factors for x in (lr * f, plr * f)]

    def flat(seen) -> list[float]:
        return [x for groups in seen for x in groups]

    # warm-up: (s + 1) / N, then constant
    assert flat(lrs("train.warmup_steps=4", steps=6)) == pytest.approx(both([0.25, 0.5, 0.75, 1, 1, 1]))
    # step: x lr_final_ratio from round(2/3 x max_steps) = step 6 of 9 on
    step = lrs("train.schedule=step", "train.max_steps=9", "train.lr_final_ratio=0.1", steps=9)
    assert flat(step) == pytest.approx(both([1] * 6 + [0.1] * 3))
    # cosine: 1 at the end of the warm-up down to lr_final_ratio at the last step (step 9)
    cos = lrs("train.schedule=cosine", "train.max_steps=10", "train.warmup_steps=2",
              "train.lr_final_ratio=0.2", steps=10)
    expected = [0.5, 1.0] + [0.2 + 0.8 * 0.5 * (1 + np.cos(np.pi * (s - 2) / 7)) for s in range(2, 10)]
    assert flat(cos) == pytest.approx(both(expected), rel=1e-12)       # every group, in proportion
    assert cos[-1] == pytest.approx([lr * 0.2, plr * 0.2])
    assert all(b < a for a, b in zip([g[0] for g in cos[2:]], [g[0] for g in cos[3:]]))


def module(*overrides: str) -> PhysDepthModule:
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(train_mod, "build_model", lambda c, **kw: copy.deepcopy(_small_net(c)))
        return PhysDepthModule(config(*overrides).to_dict())


def test_select_best_without_a_scored_validation_saves_the_last_weights(caplog):
    m = module("train.select=best")
    state, record = m.selected_weights()
    assert record == {"mode": "last", "step": 0, "val_abs_rel": None, "requested": "best"}
    assert all(torch.equal(state[k], v) for k, v in m.model.state_dict().items())
    assert "no validation scored the weights" in caplog.text


def test_resume_with_the_ema_switched_on_or_off_loads_the_checkpoint():
    """A last.ckpt of a run without EMA resumes with it (the average starts at its weights),
    and one with EMA resumes without (the average is dropped): strict loading passes both."""
    plain, averaged = module(), module("train.ema_decay=0.9")
    ckpt = {"global_step": 3, "state_dict": {f"model.{k}": v for k, v in plain.model.state_dict().items()}}
    averaged.on_load_checkpoint(ckpt)
    averaged.load_state_dict(ckpt["state_dict"], strict=True)
    assert int(averaged.ema.updates) == 0 and equal(state(averaged.ema.module), state(plain.model))
    ckpt = {"global_step": 3, "state_dict": dict(averaged.state_dict())}
    plain.on_load_checkpoint(ckpt)
    plain.load_state_dict(ckpt["state_dict"], strict=True)


# --------------------------------------------------------------------------- trainings
def test_select_best_saves_the_best_validated_weights_and_metrics_json_says_which(runs):
    run, log = runs["R"], runs["log"]["R"]
    vals = {int(r["step"]) + 1: float(r["val/abs_rel"]) for r in val_log(run)}   # csv step: global_step - 1
    assert sorted(vals) == [2, 4] and vals[4] > vals[2] + 0.5                   # SHIFT made step 2 the best
    record = json.loads((run / "metrics.json").read_text())["selected"]
    assert record == selected(run)
    assert record["mode"] == "best" and record["step"] == 2
    assert record["val_abs_rel"] == pytest.approx(vals[2], rel=1e-6)
    # with the EMA on, validation scores the EMA: the best weights are the EMA after step 2
    by_step = {e["step"] + 1: e for e in log}
    saved = weights(run)
    assert equal(saved, by_step[2]["ema"])
    assert not equal(saved, by_step[4]["ema"]) and not equal(saved, by_step[2]["weights"])
    # the trained weights' score is logged beside the EMA's
    assert all(r["val/abs_rel_raw"] for r in val_log(run))


def test_resume_continues_the_schedule_the_ema_and_the_selection_exactly(runs):
    clean, killed = runs["log"]["R"], runs["log"]["K"]
    at_stop = runs["K_at_stop"]
    assert at_stop["global_step"] == 2 and at_stop["lr_schedulers"][0]["last_epoch"] == 2
    assert int(at_stop["state_dict"]["ema.updates"]) == 2
    # the same LR at every step, on the documented curve (warm-up 1, cosine to 0.25 at step 3)
    assert [e["step"] for e in killed] == [e["step"] for e in clean] == [0, 1, 2, 3]
    assert [e["lr"] for e in killed] == [e["lr"] for e in clean]
    cfg = config(*CONVERGE).train
    assert [e["lr"][0] for e in clean] == pytest.approx([TrainConfig().lr * lr_factor(s, cfg) for s in range(4)], rel=1e-12)
    assert [lr_factor(s, cfg) for s in (0, 3)] == [1.0, 0.25]
    # the same trained weights and EMA after every step, to the bit
    for a, b in zip(clean, killed):
        assert equal(a["weights"], b["weights"]) and equal(a["ema"], b["ema"]), a["step"]
    ra = torch.load(runs["R"] / "checkpoints" / "last.ckpt", map_location="cpu", weights_only=True)
    kb = torch.load(runs["K"] / "checkpoints" / "last.ckpt", map_location="cpu", weights_only=True)
    assert equal(ra["state_dict"], kb["state_dict"]) and int(kb["state_dict"]["ema.updates"]) == 4
    assert ra["lr_schedulers"] == kb["lr_schedulers"]
    # the best step's validation ran in K before the stop but after its checkpoint: rescored
    assert selected(runs["K"]) == selected(runs["R"])
    assert equal(weights(runs["K"]), weights(runs["R"]))


def test_select_ema_saves_and_validates_the_average(runs):
    run, log = runs["E"], runs["log"]["E"]
    # the EMA recomputed here: decay min(ema_decay, (1 + n) / (10 + n)) at update n
    expected = {k: v.clone() for k, v in log[0]["init"].items()}
    for n, entry in enumerate(log):
        rate = min(0.5, (1 + n) / (10 + n))
        for k, v in entry["weights"].items():
            expected[k] = expected[k] * rate + v * (1 - rate) if v.is_floating_point() else v.clone()
    saved, last = weights(run), log[-1]["weights"]
    assert saved.keys() == expected.keys()
    for k in saved:
        torch.testing.assert_close(saved[k], expected[k], rtol=1e-6, atol=1e-7, msg=k)
    moved = max(float((saved[k] - last[k]).abs().max()) for k in saved if saved[k].is_floating_point())
    assert moved > 1e-5                                                    # not the last step's weights
    record = selected(run)
    assert record["mode"] == "ema" and record["step"] == 2 and record["updates"] == 2
    # validation at step 2 scored these weights: its abs_rel, recomputed from model.safetensors
    from physdepth.models.checkpoint import load_model
    from physdepth.data.registry import build_dataset
    from physdepth.evaluation.metrics import depth_metrics
    model, cfg = load_model(run / "model.safetensors")
    data = build_dataset("synth:night", "val", 32, 96, with_sources=False, num_samples=2, seed=0)
    scores = []
    with torch.no_grad():
        for sample in data:
            gt = sample["depth"]
            pred = F.interpolate(model(sample["image"][None]).depth, size=gt.shape[-2:], mode="bilinear",
                                 align_corners=False)[0]
            scores.append(depth_metrics(pred[0].numpy(), gt[0].numpy(), max_depth=cfg.train.eval_max_depth)["abs_rel"])
    (row,) = val_log(run)
    assert float(row["val/abs_rel"]) == pytest.approx(sum(scores) / len(scores), rel=1e-5)
    assert record["val_abs_rel"] == pytest.approx(float(row["val/abs_rel"]), rel=1e-6)
    assert float(row["val/abs_rel_raw"]) != pytest.approx(float(row["val/abs_rel"]), rel=1e-5)


def test_a_checkpoint_loads_the_weights_its_run_selects(runs):
    """Evaluating, exporting or predicting from checkpoints/last.ckpt runs what the run's
    model.safetensors holds (the EMA for select=ema, the best validated for select=best), not
    the raw trained weights saved beside them for resuming."""
    from physdepth.models.checkpoint import load_model

    def loaded(path: Path) -> dict[str, torch.Tensor]:
        return state(load_model(path)[0])

    for name in ("E", "R"):   # select=ema (2 steps); select=best (step 2 of 4)
        run = runs[name]
        ckpt = run / "checkpoints" / "last.ckpt"
        raw = {k.removeprefix("model."): v for k, v in
               torch.load(ckpt, map_location="cpu", weights_only=True)["state_dict"].items()
               if k.startswith("model.")}
        from_ckpt = loaded(ckpt)
        assert equal(from_ckpt, loaded(run / "model.safetensors")), name
        assert not equal(from_ckpt, raw), name
    # select=last: the trained weights
    ckpt = torch.load(runs["E"] / "checkpoints" / "last.ckpt", map_location="cpu", weights_only=True)
    from physdepth.constants import CONFIG_KEY
    from physdepth.models.checkpoint import _selected_state
    ckpt["hyper_parameters"][CONFIG_KEY]["train"]["select"] = "last"
    assert equal(_selected_state(ckpt), {k.removeprefix("model."): v for k, v in ckpt["state_dict"].items()
                                         if k.startswith("model.")})


# --------------------------------------------------------------------------- refusals
@pytest.mark.parametrize("override, message", [
    ("train.schedule=foo", "train.schedule='foo': must be one of constant, step, cosine"),
    ("train.ema_decay=1.5", "train.ema_decay=1.5: must be in [0, 1)"),
    ("train.lr_final_ratio=-0.1", "train.lr_final_ratio=-0.1: must be a fraction"),
    ("train.warmup_steps=-1", "train.warmup_steps=-1: must be 0"),
    ("train.select=median", "train.select='median': must be one of last, best, ema"),
    ("train.ema_decay=0", "train.select=ema: needs train.ema_decay > 0"),
    ("train.start=/no/such/start", "train.start=/no/such/start: not auto, none, a shipped start"),
    ("train.start=lite-day-synth", "train.start=lite-day-synth: a start for preset lite, but the run's preset is tiny"),
])
def test_bad_values_are_refused_in_one_line(override, message, tmp_path, capsys):
    assert main(["train", "--out", str(tmp_path / "r"), *FLAGS, override]) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1
    assert not (tmp_path / "r").exists()


def test_fit_refuses_a_bad_config_built_in_python(tmp_path):
    cfg = config()
    cfg.train.schedule = "foo"     # not through apply_overrides: fit checks it again
    with pytest.raises(UserError, match="train.schedule='foo'"):
        train_mod.fit(cfg, tmp_path / "r", progress=False)
    assert not (tmp_path / "r" / "config.yaml").exists()
