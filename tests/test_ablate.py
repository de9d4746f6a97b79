"""The ablation runner end to end at a toy budget: rows train, score, resume and report."""
from __future__ import annotations

import contextlib
import io
import json
import subprocess
import sys

import numpy as np
import pytest
import torch
import yaml

import physdepth.experiments.ablation as ablate

from physdepth.experiments.ablation import (ROWS, Budget, format_report, paired_deltas, run_ablation, select,
                              learning_curve, train_command, was_resumed)
from physdepth.errors import UserError

TOY = Budget(steps=2, height=32, width=96, batch_size=2, sequences=2, frames=5, eval_images=2,
             study_images=2, seeds=(0, 1))


_REAL_RUN = subprocess.run
ROWS_ARG = "night:main:base,night:blds:Model B (augment-only)"
SMALL_DATA = dict(batch_size=2, sequences=2, frames=5, eval_images=2, study_images=2, workers=0,
                  extra=("train.threads=1",))


def _train_in_this_process(cmd, stdout=None, stderr=None, env=None, **_):
    """Stands in for ablate's `subprocess.run` of a training: the same `physdepth train` command
    line through the CLI in this process, without paying a fresh interpreter's ~7 s of imports
    per run (the command line itself is checked in test_train_command_...)."""
    import contextlib

    from physdepth.cli import main
    if cmd[:3] != [sys.executable, "-m", "physdepth"]:      # e.g. git, for the code version
        return _REAL_RUN(cmd, stdout=stdout, stderr=stderr, env=env, **_)
    assert cmd[3] == "train", cmd
    with contextlib.redirect_stdout(stdout), contextlib.redirect_stderr(stdout):
        code = main(cmd[3:])
    return subprocess.CompletedProcess(cmd, code)


def _no_training(cmd, *args, **kwargs):
    if cmd[:3] == [sys.executable, "-m", "physdepth"]:
        raise AssertionError(f"trained again: {cmd}")
    return _REAL_RUN(cmd, *args, **kwargs)


@pytest.fixture(scope="module")
def ablated(tmp_path_factory):
    """One `physdepth ablate` through the CLI at a toy budget: base at seeds 0 and 1 (the main
    table repeats over seeds), Model B at seed 0, two steps each. The CLI has no flags for the
    rendered data size, so Budget's data defaults are shrunk here. Returns (out, the Budget the
    CLI built, results, printed stdout)."""
    import functools

    from physdepth.cli import main
    tmp = tmp_path_factory.mktemp("ablate")
    out = tmp / "abl"
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(ablate, "Budget", functools.partial(ablate.Budget, **SMALL_DATA))
        mp.setattr(ablate.subprocess, "run", _train_in_this_process)
        buf = io.StringIO()
        with contextlib.redirect_stdout(buf):
            code = main(["ablate", "--out", str(out), "--rows", ROWS_ARG, "--seeds", "0,1",
                         "--steps", "2", "--height", "32", "--width", "96",
                         "--report", str(tmp / "report.md")])
    assert code == 0, buf.getvalue()
    budget = Budget(steps=2, height=32, width=96, seeds=(0, 1), **SMALL_DATA)
    results = [json.loads(p.read_text()) for p in sorted((out / "runs").glob("*/result.json"))]
    return out, budget, results, buf.getvalue()


def test_every_paper_table_has_rows_and_rows_differ() -> None:
    tables = {r.table for r in ROWS}
    assert tables == {"physics", "decide2", "main", "channel", "base_channel", "attenuation", "fr",
                      "mu_lambda", "g", "blds", "plugin", "speed", "recipe"}
    decide2 = [r for r in ROWS if r.table == "decide2"]
    assert {r.condition for r in decide2} == {"night", "fog"} and len(decide2) == 2 * 9
    assert not any(r.scratch for r in decide2)
    mu_lambda = {r.label: r.overrides for r in ROWS if r.table == "mu_lambda"}
    assert any("model.mu_mode=fixed" in o and not any("lambda_mode" in x for x in o) for o in mu_lambda.values())
    assert any("model.lambda_mode=pixel" in o and not any("mu_mode" in x for x in o) for o in mu_lambda.values())
    assert len([r for r in ROWS if r.table == "base_channel"]) == 7       # R, G, B, RG, RB, GB, RGB
    physics = [r for r in ROWS if r.table == "physics"]
    assert {r.condition for r in physics} == {"night", "fog"} and any(r.scratch for r in physics)
    assert {r.condition for r in ROWS if r.table == "main"} == {"night", "fog", "day"}
    keys = [r.key for r in ROWS]
    assert len(keys) == len(set(keys))
    assert not [k for k in keys if "," in k]              # --rows takes a comma list of keys
    assert [r.key for r in select(",".join(keys[:3]))] == keys[:3]
    # No two rows of one experiment train the same thing (the physics and speed tables repeat
    # some of the paper tables' settings at their own budget, the physics one from another start).
    own_budget = ("physics", "decide2", "speed", "recipe")
    overrides = [(r.table if r.table in own_budget else "", r.scratch, r.condition,
                  r.overrides)
                 for r in ROWS]
    assert len(overrides) == len(set(overrides))
    with pytest.raises(UserError, match="unknown table, condition or row"):
        select("main,nope")


def test_run_ablation_trains_scores_resumes_and_reports(ablated, monkeypatch) -> None:
    out, budget, results, _ = ablated
    base = [r for r in results if r["label"] == "base"]
    assert sorted(r["seed"] for r in base) == [0, 1]        # the main table repeats over seeds
    model_b = [r for r in results if r["label"] != "base"]
    assert [r["seed"] for r in model_b] == [0]               # other tables run the first seed only
    for res in results:
        assert set(res) >= {"val", "test", "study", "train_seconds"}
        assert res["resumed"] is False                    # trained in one go
        # the code version: this checkout's commit (None only outside a git checkout)
        assert res["code"] is None or len(res["code"]["commit"]) == 40
    saved = json.loads((out / "ablation.json").read_text())
    # Every row trains the budget's preset (tiny), whatever `physdepth train` defaults to.
    configs = sorted((out / "runs").rglob("config.yaml"))
    assert len(configs) == 3
    for cfg_file in configs:
        model = yaml.safe_load(cfg_file.read_text())["model"]
        assert (model["preset"], model["encoder"]) == ("tiny", "resnet18"), cfg_file
    # A second call finds every result on disk and trains nothing.
    rows = [r for r in select("main") if r.condition == "night" and r.label == "base"]
    monkeypatch.setattr(ablate.subprocess, "run", _no_training)
    mtimes = [p.stat().st_mtime for p in sorted(out.rglob("result.json"))]
    again = run_ablation(out, rows, budget, jobs=1)
    assert again == base
    assert [p.stat().st_mtime for p in sorted(out.rglob("result.json"))] == mtimes
    # A run trained by a call that stopped before scoring is scored without training again; its
    # train time is the training's own (config written at the start, weights at the end).
    run = out / "runs" / "night-main-base-s1"
    (run / "result.json").unlink()
    rescored = run_ablation(out, rows, budget, jobs=1)
    assert [r["test"] for r in rescored] == [r["test"] for r in base]
    redone = next(r for r in rescored if r["seed"] == 1)
    assert redone["train_seconds"] == pytest.approx(
        (run / "model.safetensors").stat().st_mtime - (run / "config.yaml").stat().st_mtime, abs=0.2)
    assert redone["train_seconds"] > 0
    report = format_report(results, budget, saved["constant"])
    assert "| base | 2 |" in report and " ± " in report and "constant depth (reference)" in report


def test_scores_match_an_independent_computation(ablated) -> None:
    """A run's test AbsRel is Monodepth2's metric computed here in NumPy from its saved model, and
    its study score is the mean over images of Pearson(beta, AbsRel) recomputed here from images
    attenuated in NumPy (t = exp(-beta D), I' = I t + A (1 - t)); the constant map scores worse."""
    import torch.nn.functional as F

    from numpy_reference import reference_metrics
    from physdepth.data.readers.folder import FolderDataset
    from physdepth.runtime.load import load
    from physdepth.evaluation.study import DEFAULT_BETAS
    from physdepth.physics.attenuation import DEFAULT_AIRLIGHT
    out, budget, results, _ = ablated
    res = next(r for r in results if r["label"] == "base" and r["seed"] == 0)
    predictor = load(out / "runs" / "night-main-base-s0")
    ds = FolderDataset(out / "data" / "night-96x32", "test", budget.height, budget.width,
                       with_sources=False)

    def predict(image: np.ndarray, gt: np.ndarray) -> np.ndarray:
        x = torch.from_numpy(image).float()[None]
        pred = predictor(x)
        return F.interpolate(pred, size=gt.shape, mode="bilinear", align_corners=False)[0, 0].numpy()

    refs, curves = [], []
    for i in range(budget.eval_images):
        sample = ds[i]
        image, gt = sample["image"].numpy().astype(np.float64), sample["depth"][0].numpy()
        refs.append(reference_metrics(predict(image.astype(np.float32), gt), gt, 1e-3, 80.0, None))
    for i in range(budget.study_images):
        sample = ds[i]
        image, gt = sample["image"].numpy().astype(np.float64), sample["depth"][0].numpy()
        assert gt.shape == image.shape[1:]
        far = np.where(np.isfinite(gt) & (gt > 0), gt, 80.0)       # holes (sky) are far
        air = np.asarray(DEFAULT_AIRLIGHT)[:, None, None]
        hazy = []
        for beta in DEFAULT_BETAS:
            t = np.exp(-beta * far)[None]
            hazy.append(torch.from_numpy((image * t + air * (1 - t)).astype(np.float32)))
        # The levels go through the model 4 at a time, as the ablation's study sends them.
        depth = torch.cat([predictor(torch.stack(hazy[k:k + 4])) for k in range(0, len(hazy), 4)])
        depth = F.interpolate(depth, size=gt.shape, mode="bilinear", align_corners=False)[:, 0].numpy()
        curves.append([reference_metrics(d, gt, 1e-3, 80.0, None)["abs_rel"] for d in depth])
    assert res["test"]["abs_rel"] == pytest.approx(np.mean([r["abs_rel"] for r in refs]), rel=1e-4)
    assert res["study"]["curve"] == pytest.approx(np.mean(curves, axis=0).tolist(), rel=1e-4)
    # The score's tolerance is wider than the curve's: this barely trained model's AbsRel moves
    # by only 1e-4-2e-4 over all levels, so float32 against float64 rounding moves Pearson's r
    # by ~1e-4 (seen: 5e-5 and 2e-4 on the mean); a wrong statistic is off by far more.
    rhos = [np.corrcoef(DEFAULT_BETAS, c)[0, 1] for c in curves]
    assert res["study"]["score"] == pytest.approx(float(np.mean(rhos)), abs=1e-3)
    saved = json.loads((out / "ablation.json").read_text())
    assert saved["constant"]["night"]["abs_rel"] > 0


def test_train_command_carries_the_budgets_device_precision_and_resume(tmp_path) -> None:
    row = select("night:physics:base")[0]
    cpu = train_command(row, 2, tmp_path / "data", tmp_path / "run", TOY)
    flag = lambda cmd, name: cmd[cmd.index(name) + 1]  # noqa: E731
    assert flag(cpu, "--accelerator") == "cpu" and "--precision" not in cpu and "--resume" not in cpu
    assert flag(cpu, "--seed") == "2" and "data.num_workers=1" in cpu and "model.preset=tiny" in cpu
    gpu_budget = Budget(steps=5000, height=192, width=640, accelerator="gpu", precision="bf16-mixed", workers=4)
    (tmp_path / "run" / "checkpoints").mkdir(parents=True)
    (tmp_path / "run" / "checkpoints" / "last.ckpt").write_bytes(b"")
    gpu = train_command(row, 0, tmp_path / "data", tmp_path / "run", gpu_budget)
    assert flag(gpu, "--accelerator") == "gpu" and flag(gpu, "--precision") == "bf16-mixed"
    assert (flag(gpu, "--height"), flag(gpu, "--width"), flag(gpu, "--max-steps")) == ("192", "640", "5000")
    assert "data.num_workers=4" in gpu and gpu[-1] == "--resume"      # a checkpoint without weights resumes
    # The record says so: Lightning's restore line in the run's train.log.
    assert not was_resumed(tmp_path / "run")
    (tmp_path / "run" / "train.log").write_text("INFO lightning: Restored all states from the checkpoint at x\n")
    assert was_resumed(tmp_path / "run")


def test_recipe_rows_train_their_own_recipe_over_the_experiments(tmp_path) -> None:
    """The recipe table's main-job rows and every decide2 row train at the main job's LR and
    masking, although the budget's recipe (LR 2e-4, unmasked) is on the same command line; the
    other recipe rows keep it."""
    from physdepth.config import Config, apply_overrides

    def trained(key: str) -> Config:
        cmd = train_command(select(key)[0], 0, tmp_path / "data", tmp_path / "run", TOY)
        return apply_overrides(Config(), [a for a in cmd if "=" in a and not a.startswith("-")])

    main_job, constant = trained("night:recipe:base main-job"), trained("night:recipe:base constant")
    assert (main_job.train.lr, main_job.loss.mask_out_of_view) == (4e-4, True)
    assert (constant.train.lr, constant.loss.mask_out_of_view) == (2e-4, False)
    assert main_job.train.schedule == constant.train.schedule == "constant"
    assert main_job.train.ema_decay == constant.train.ema_decay == 0.995
    # The pinned main-job recipe is today's default recipe (a moved default must move it, or say why).
    default = Config()
    fields = lambda c: (c.train.lr, c.train.schedule, c.train.ema_decay, c.train.select, c.loss.mask_out_of_view)  # noqa: E731
    assert fields(main_job) == fields(default)
    # v2 of the deciding experiment trains every row on it, whatever the budget's own recipe.
    for row in select("decide2"):
        assert fields(trained(row.key)) == fields(default), row.key


def test_learning_curve_joins_the_parts_of_a_resumed_run(tmp_path) -> None:
    logs = tmp_path / "logs"
    logs.mkdir()
    (logs / "metrics.part1.csv").write_text("step,val/abs_rel,val/d_r_abs_rel\n249,0.5,0.7\n499,0.45,0.69\n")
    (logs / "metrics.csv").write_text("step,train/loss,val/abs_rel,val/abs_rel_raw\n499,0.1,,\n499,,0.44,\n"
                                      "749,,0.4,0.43\n")
    curve = learning_curve(tmp_path)
    assert [p["step"] for p in curve] == [249, 499, 749]
    assert curve[1] == {"step": 499, "val_abs_rel": 0.44}           # the later log wins
    assert curve[0]["val_d_r_abs_rel"] == 0.7
    assert curve[2] == {"step": 749, "val_abs_rel": 0.4, "val_abs_rel_raw": 0.43}  # EMA runs: both


def test_paired_deltas_match_rows_by_seed() -> None:
    def res(label: str, seed: int, abs_rel: float) -> dict:
        return {"label": label, "seed": seed, "test": {"abs_rel": abs_rel}}
    rows = {"base": [res("base", 0, 0.50), res("base", 1, 0.60)],
            "PhysDepth": [res("PhysDepth", 1, 0.45), res("PhysDepth", 0, 0.52)],
            "other seed": [res("other seed", 2, 0.1)]}
    deltas = paired_deltas(rows)
    assert list(deltas) == ["PhysDepth"]                 # no shared seed: no pair
    assert [s for s, _ in deltas["PhysDepth"]] == [0, 1]
    assert deltas["PhysDepth"][0][1] == pytest.approx(0.02)
    assert deltas["PhysDepth"][1][1] == pytest.approx(-0.15)
    assert paired_deltas({"PhysDepth": rows["PhysDepth"]}) == {}


def test_ablate_command_two_rows_through_the_cli(ablated, capsys) -> None:
    """`physdepth ablate --rows A,B --seeds S --report FILE` (the fixture's run): the steps,
    size, rows, seeds and report go through the command line."""
    from physdepth.cli import main
    out, _, results, printed = ablated
    text = (out.parent / "report.md").read_text()
    assert text.strip() in printed                                   # the report is what was printed
    assert "Budget: 2 steps, batch 2, 96×32" in text
    assert "| base | 2 |" in text and "| Model B (augment-only) | 1 |" in text
    assert sorted({r["row"] for r in results}) == sorted(ROWS_ARG.split(","))
    assert {r["seed"] for r in results} == {0, 1}                     # --seeds reached the runs
    assert sorted(p.name for p in (out / "runs").iterdir()) == [
        "night-blds-model-b-augment-only-s0", "night-main-base-s0", "night-main-base-s1"]
    model_b = next(r for r in results if r["label"] != "base")
    assert f"{model_b['test']['abs_rel']:.3f}"[:4] in text
    with pytest.raises(SystemExit):                                  # argparse refuses a bad option
        main(["ablate", "--steps", "one"])
    assert main(["ablate", "--out", str(out), "--seeds", "x"]) == 2  # one-line refusal
    assert "--seeds 'x'" in capsys.readouterr().err


def test_a_failing_run_is_named_and_the_others_are_kept(tmp_path, monkeypatch, capsys) -> None:
    """A run that raises (here: scoring a model that does not load) does not take the batch down:
    the other runs finish and are reported, the failure gets one line naming the row, seed and
    the file holding its traceback, and the command exits 1."""
    import functools

    import physdepth.experiments.ablation as ablate
    from physdepth.cli import main

    metrics = {"abs_rel": 0.3, "sq_rel": 1.0, "rmse": 5.0, "rmse_log": 0.4, "a1": 0.5, "a2": 0.8, "a3": 0.9}

    def fake_run_row(row, seed, data_root, run_dir, budget, threads):
        if row.label == "base":
            raise TypeError("Sequential.forward() missing 1 required positional argument")
        return {"row": row.key, "table": row.table, "label": row.label, "condition": row.condition,
                "seed": seed, "val": metrics, "test": metrics, "train_seconds": 1.0,
                "study": {"score": 0.5}}

    monkeypatch.setattr(ablate, "run_row", fake_run_row)
    monkeypatch.setattr(ablate, "Budget", functools.partial(
        ablate.Budget, batch_size=2, sequences=2, frames=5, eval_images=2, study_images=2))
    out = tmp_path / "abl"
    rows = "night:main:base,night:blds:Model B (augment-only)"
    assert main(["ablate", "--out", str(out), "--rows", rows, "--seeds", "0", "--steps", "1",
                 "--height", "32", "--width", "96"]) == 1
    captured = capsys.readouterr()
    assert "| Model B (augment-only) | 1 |" in captured.out            # the finished run is reported
    errors = [ln for ln in captured.err.splitlines() if ln.startswith("physdepth ablate: error:")]
    assert len(errors) == 1 and "1 of 2 runs failed: night:main:base seed 0 (TypeError" in errors[0]
    log = next((out / "runs").glob("night-main-base-s0/error.log"))
    assert "Traceback" in log.read_text() and str(log) in errors[0]
    saved = json.loads((out / "ablation.json").read_text())
    assert [r["row"] for r in saved["results"]] == ["night:blds:Model B (augment-only)"]
    assert [f["row"] for f in saved["failed"]] == ["night:main:base"]


def test_decide2_rows_parse_and_are_scored_on_every_transfer_split(tmp_path, monkeypatch) -> None:
    """The next experiment's table (issue 29) gets the physics table's transfer scoring: its rows
    are handed every TRANSFER_CONDITIONS split and score_run is asked for the other two."""
    from physdepth.config import Config, apply_overrides
    decide2 = select("decide2")
    for row in decide2:
        apply_overrides(Config(), list(row.overrides))       # every row is a valid config
    gated = [r for r in decide2 if "rca_gate=spearman" in " ".join(r.overrides)]
    assert {r.condition for r in gated} == {"night", "fog"}
    seen: dict[str, object] = {}
    monkeypatch.setattr(ablate, "prepare_data", lambda out, cond, budget: tmp_path / cond)
    monkeypatch.setattr(ablate, "run_row", lambda row, seed, root, run_dir, budget, threads:
                        seen.setdefault(row.key, root) and {"row": row.key, "seed": seed,
                                                            "test": {"abs_rel": 0.5}})
    monkeypatch.setattr(ablate, "constant_reference", lambda root, budget: {"abs_rel": 1.0})
    monkeypatch.setattr(ablate, "dcp_reference", lambda root, budget: {"abs_rel": 1.0})
    rows = [gated[0], *select("night:main:base")]
    run_ablation(tmp_path / "out", rows, Budget(), jobs=1)
    assert seen[gated[0].key] == {c: tmp_path / c for c in ablate.TRANSFER_CONDITIONS}
    assert seen["night:main:base"] == tmp_path / "night"
    # run_row asks score_run for the transfer splits other than the row's own
    monkeypatch.undo()
    asked = {}
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    for name in ("config.yaml", "model.safetensors"):
        (run_dir / name).write_text("")
    monkeypatch.setattr(ablate, "score_run", lambda run_dir, root, budget, transfer:
                        asked.update(root=root, transfer=transfer) or {"test": {"abs_rel": 0.5}})
    roots = {c: tmp_path / c for c in ablate.TRANSFER_CONDITIONS}
    ablate.run_row(gated[0], 0, roots, run_dir, Budget(), 1)
    assert asked["root"] == roots[gated[0].condition]
    assert set(asked["transfer"]) == set(ablate.TRANSFER_CONDITIONS) - {gated[0].condition}
