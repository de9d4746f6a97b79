"""A training run is a pure function of its seed at a fixed thread count, survives kill -9, and
metrics.json says what it was determined by.

The runs compared to the bit are `python -m physdepth train` processes on one thread, as a user
runs them (a run's numbers must not depend on what earlier tests left in this process):
- clean: seed 3, uninterrupted, with the test evaluation that writes metrics.json;
- killed: the same seed, but loading data in a DataLoader worker and validating after every
  step, SIGKILLed once a checkpoint at step >= 4 exists, then --resume'd to the end: it must
  reach the same step and, to the bit, the same weights and losses (data order is a pure
  function of (seed, step); the optimizer and RNG state come from the checkpoint; neither the
  worker nor a validation pass draws from the training's random streams);
- another seed: the weights must change (trained in this process: it only has to differ).
Three processes: (killed, clean), then the resume, beside the other seed trained in this process.
"""
from __future__ import annotations

import csv
import json
import os
import platform
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
import yaml
from safetensors import safe_open
from safetensors.torch import load_file

from physdepth.cli import main
from global_state import restored_global_state

MAX_STEPS = 8
ARGS = ["--max-steps", str(MAX_STEPS), "--height", "32", "--width", "64", "--batch-size", "2",
        "--seed", "3", "--data", "synth:night", "--no-progress", "--accelerator", "cpu",
        "data.num_workers=0", "train.checkpoint_every=2", "data.train_samples=8", "data.val_samples=2",
        "data.test_samples=2", "train.log_every=1", "train.threads=1", "train.predictions_to_write=0"]


def _start(out: Path, *extra: str) -> subprocess.Popen:
    # One thread each: the runs share the CPU fairly and use the same reduction order.
    env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1", PYTHONWARNINGS="ignore")
    flags = [a for a in extra if a.startswith("--")]
    overrides = [a for a in extra if not a.startswith("--")]   # key=value, after every flag
    return subprocess.Popen([sys.executable, "-m", "physdepth", "train", "--out", str(out), *flags,
                             *ARGS, *overrides],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, env=env, text=True)


def _finish(proc: subprocess.Popen) -> None:
    out, _ = proc.communicate(timeout=300)
    assert proc.returncode == 0, out[-3000:]


def _step_of(path: Path) -> int:
    """global_step of a checkpoint; also proves the file is complete (weights_only load)."""
    return int(torch.load(path, map_location="cpu", weights_only=True)["global_step"])


def _wait_for_checkpoint(proc: subprocess.Popen, ckpts: Path, min_step: int, timeout: float) -> int:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            pytest.fail(f"training ended before the kill (rc {proc.returncode}):\n{proc.stdout.read()}")
        for p in ckpts.glob("step*.ckpt"):  # Lightning renames complete files into place
            step = int(p.stem.removeprefix("step"))
            if step >= min_step:
                return step
        time.sleep(0.05)
    pytest.fail(f"no checkpoint at step >= {min_step} within {timeout} s")


@pytest.fixture(scope="module")
def runs(tmp_path_factory) -> dict:
    """Every run of the module: (killed, clean) as two processes, then the resumed process
    beside the other seed, trained here."""
    tmp = tmp_path_factory.mktemp("determinism")
    clean, killed, other = (tmp / n for n in ("clean", "killed", "other"))
    killed_flags = ("--no-eval", "data.num_workers=1", "train.val_every=1")
    a, b = _start(killed, *killed_flags), _start(clean)
    procs = [a, b]
    try:
        seen = _wait_for_checkpoint(a, killed / "checkpoints", 4, timeout=180)
        a.send_signal(signal.SIGKILL)
        a.wait(timeout=30)
        after_kill = {"returncode": a.returncode, "seen": seen,
                      "files": {p.name: _step_of(p) for p in (killed / "checkpoints").iterdir()
                                if p.suffix == ".ckpt"},
                      "stray": [p.name for p in (killed / "checkpoints").iterdir() if p.suffix != ".ckpt"],
                      "weights": (killed / "model.safetensors").exists()}
        resumed = _start(killed, *killed_flags, "--resume")
        procs.append(resumed)
        _finish(b)
        # Another seed only has to differ, not match anything to the bit: in this process,
        # while the resumed run trains (a fresh process costs ~14 s of imports).
        with restored_global_state():
            assert main(["train", "--out", str(other), "--no-eval", *ARGS, "train.seed=4"]) == 0
        _finish(resumed)
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
    return {"clean": clean, "killed": killed, "other": other, "after_kill": after_kill}


def _weights(run: Path) -> dict[str, torch.Tensor]:
    return load_file(str(run / "model.safetensors"))


def _losses(run: Path) -> list[tuple[int, str]]:
    """(step, train/loss as written) of every logged step."""
    with open(run / "logs" / "metrics.csv", newline="") as f:
        return [(int(r["step"]), r["train/loss"]) for r in csv.DictReader(f) if r.get("train/loss")]


def _weights_at_init() -> dict[str, torch.Tensor]:
    """The seeded initial weights every seed-3 run started from."""
    import argparse

    import lightning as L

    from physdepth.models.build import build_model
    from physdepth.cli.commands.train import add_arguments, config_from_args
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    cfg = config_from_args(parser.parse_args(ARGS))
    L.seed_everything(cfg.train.seed, verbose=False)
    # The trainer builds each submodule from its own stream of train.seed (physdepth.rng).
    return {k: v.detach().clone() for k, v in build_model(cfg, seed=cfg.train.seed).state_dict().items()}


@pytest.mark.slow
def test_sigkill_leaves_only_complete_checkpoints(runs):
    k = runs["after_kill"]
    assert k["returncode"] == -signal.SIGKILL
    # The kill may land between step<N>.ckpt and last.ckpt: last then holds the previous
    # interval, which is all a kill may cost.
    assert k["files"]["last.ckpt"] >= k["seen"] - 2
    assert not k["stray"] and not k["weights"]


@pytest.mark.slow
def test_sigkill_then_resume_matches_uninterrupted_run(runs):
    """Bit-identical, although the killed run also loaded its data in a worker process and
    validated after every step, and was killed and resumed."""
    killed, clean = runs["killed"], runs["clean"]
    assert _step_of(killed / "checkpoints" / "last.ckpt") == MAX_STEPS
    assert _step_of(clean / "checkpoints" / "last.ckpt") == MAX_STEPS
    with safe_open(str(killed / "model.safetensors"), framework="pt") as f:
        assert f.metadata()["global_step"] == str(MAX_STEPS)
    wa, wb = _weights(killed), _weights(clean)
    assert wa.keys() == wb.keys()
    start = _weights_at_init()
    moved = max(float((wb[k].float() - start[k].float()).abs().max()) for k in wb if k in start)
    assert moved > 1e-4  # training changed the weights, so equality below means something
    differ = [k for k in wa if not torch.equal(wa[k], wb[k])]
    assert not differ, f"{len(differ)} tensors differ from the uninterrupted run, e.g. {differ[:3]}"
    # The log from before the kill is kept beside the resumed one, so the run's curve is whole.
    def steps(path: Path) -> set[int]:
        with open(path) as f:
            return {int(row["step"]) for row in csv.DictReader(f) if row.get("step")}
    before, after = steps(killed / "logs" / "metrics.part1.csv"), steps(killed / "logs" / "metrics.csv")
    assert before and after and min(before) < min(after) and max(after) >= MAX_STEPS - 1
    # ... and every loss logged, before the kill and after the resume, is the uninterrupted
    # run's, to the digit.
    def losses(path: Path) -> dict[int, str]:
        with open(path, newline="") as f:
            return {int(r["step"]): r["train/loss"] for r in csv.DictReader(f) if r.get("train/loss")}
    logged = {**losses(killed / "logs" / "metrics.part1.csv"), **losses(killed / "logs" / "metrics.csv")}
    uninterrupted = dict(_losses(clean))
    assert len(uninterrupted) == MAX_STEPS and logged.keys() <= uninterrupted.keys()
    assert {s for s in uninterrupted if s >= min(after)} <= logged.keys()   # nothing lost after the resume
    assert all(uninterrupted[s] == loss for s, loss in logged.items())


@pytest.mark.slow
def test_another_seed_gives_other_weights(runs):
    wa, wc = _weights(runs["clean"]), _weights(runs["other"])
    moved = max(float((wa[k].float() - wc[k].float()).abs().max()) for k in wa)
    assert moved > 1e-3
    assert _losses(runs["clean"]) != _losses(runs["other"])


@pytest.mark.slow
def test_metrics_json_records_what_determines_the_run(runs):
    clean = runs["clean"]
    metrics = json.loads((clean / "metrics.json").read_text())
    assert metrics["count"] == 2 and {"mean", "ratio_stats", "protocol", "per_image"} <= metrics.keys()
    # The test metrics are Monodepth2's, computed here in NumPy from the saved model's own
    # predictions under the protocol the file names.
    import torch.nn.functional as F

    from numpy_reference import reference_metrics
    from physdepth.data.registry import build_dataset
    from physdepth.runtime.load import load
    proto = metrics["protocol"]
    predictor = load(clean)
    dataset = build_dataset("synth:night", "test", 32, 64, with_sources=False, num_samples=2,
                            seed=3)   # the run's seed picks its scenes, test split included
    refs = []
    for i, row in enumerate(metrics["per_image"]):
        sample = dataset[i]
        gt = sample["depth"][0].numpy()
        pred = F.interpolate(predictor(sample["image"][None]), size=gt.shape, mode="bilinear",
                             align_corners=False)[0, 0].numpy()
        refs.append(reference_metrics(pred, gt, proto["min_depth"], proto["max_depth"], proto.get("crop")))
        assert row["name"] == sample["name"]
        assert row["abs_rel"] == pytest.approx(refs[-1]["abs_rel"], rel=1e-4)
    for name in ("abs_rel", "rmse", "a1"):
        assert metrics["mean"][name] == pytest.approx(sum(r[name] for r in refs) / len(refs), rel=1e-4)
    run = metrics["run"]
    assert run["seed"] == 3 and run["threads"] == 1 and run["num_workers"] == 0
    assert run["deterministic"] is True and run["deterministic_algorithms"] is True
    assert run["deterministic_warn_only"] is True
    assert run["max_steps"] == run["global_step"] == MAX_STEPS and run["resumed"] is False
    assert 0 < run["wall_s"]["train"] <= run["wall_s"]["total"]
    import lightning
    import numpy
    import timm

    import physdepth
    v = run["versions"]
    assert v["python"] == platform.python_version() and v["torch"] == torch.__version__
    assert (v["timm"], v["lightning"], v["numpy"], v["physdepth"]) == (
        timm.__version__, lightning.__version__, numpy.__version__, physdepth.__version__)
    p = run["platform"]
    assert p["machine"] == platform.machine() and p["cpu_model"] and p["cpu_count"] >= 1
    assert p["cpu_capability"] == torch.backends.cpu.get_cpu_capability()
    # The resolved config, the same tree the run folder's config.yaml holds.
    assert run["config"] == yaml.safe_load((clean / "config.yaml").read_text())
    assert run["config"]["train"]["seed"] == 3 and run["config"]["data"]["height"] == 32


def test_threads_refused_below_zero(capsys):
    assert main(["train", "--threads", "-1", "--no-progress"]) == 2
    err = capsys.readouterr().err.strip()
    assert "train.threads=-1" in err and len(err.splitlines()) == 1
