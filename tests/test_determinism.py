"""A training run is a pure function of its seed at a fixed thread count, and metrics.json says
what it was determined by.

Three 3-step trainings of the default model at 32x64 on one thread: A (through the CLI, with the
test evaluation), B (same seed, a DataLoader worker and validation every step instead of once:
neither may change a single bit) and C (another seed, which must change the weights).
"""
from __future__ import annotations

import csv
import json
import os
import platform
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch
import yaml
from safetensors.torch import load_file

from physdepth.cli import main

# No one_thread fixture: the trainings run in their own processes on one thread, and changing
# this process's thread pool after earlier tests forked DataLoader workers crashed the suite.

STEPS = 3
TINY = ["train.max_steps=3", "data.height=32", "data.width=64", "data.batch_size=1",
        "data.train_samples=4", "data.val_samples=1", "data.test_samples=1",
        "train.checkpoint_every=1000", "train.log_every=1", "train.accelerator=cpu", "train.threads=1",
        "train.predictions_to_write=0"]


def _train(out: Path, *args: str) -> Path:
    """`physdepth train` in a fresh process, as a user runs it: a run's numbers must not depend
    on what an earlier test left in this process (torch's thread pools, global flags). Returns
    the run folder's model.safetensors."""
    shutil.rmtree(out, ignore_errors=True)
    proc = subprocess.run([sys.executable, "-m", "physdepth", "train", "--out", str(out),
                           "--no-progress", *args, *TINY], capture_output=True, text=True,
                          env={**os.environ, "OMP_NUM_THREADS": "1"}, timeout=600)
    assert proc.returncode == 0, proc.stderr[-2000:]
    return out / "model.safetensors"


@pytest.fixture(scope="module")
def run_a(tmp_path_factory) -> Path:
    """Seed 0 through `physdepth train`, with the test evaluation that writes metrics.json."""
    out = tmp_path_factory.mktemp("repro") / "a"
    _train(out, "--seed", "0", "data.num_workers=0", "train.val_every=3")
    return out


def _fit(out: Path, *overrides: str) -> Path:
    return _train(out, "--no-eval", *overrides)


def _losses(run: Path) -> list[tuple[int, str]]:
    """(step, train/loss as written) of every logged step."""
    with open(run / "logs" / "metrics.csv", newline="") as f:
        return [(int(r["step"]), r["train/loss"]) for r in csv.DictReader(f) if r.get("train/loss")]


def test_metrics_json_records_what_determines_the_run(run_a):
    metrics = json.loads((run_a / "metrics.json").read_text())
    assert metrics["count"] == 1 and 0 < metrics["mean"]["abs_rel"] < 10   # the test metrics
    assert {"mean", "ratio_stats", "protocol", "per_image"} <= metrics.keys()
    run = metrics["run"]
    assert run["seed"] == 0 and run["threads"] == 1 and run["num_workers"] == 0
    assert run["deterministic"] is True and run["deterministic_algorithms"] is True
    assert run["deterministic_warn_only"] is True
    assert run["max_steps"] == run["global_step"] == STEPS and run["resumed"] is False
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
    assert run["config"] == yaml.safe_load((run_a / "config.yaml").read_text())
    assert run["config"]["train"]["seed"] == 0 and run["config"]["data"]["height"] == 32


def test_same_seed_and_threads_give_identical_weights_and_losses(run_a, tmp_path):
    """Bit-identical, although B loads data in a worker process and validates after every step
    (a validation pass must not draw from the RNG the training step's flips use)."""
    b = _fit(tmp_path / "b", "train.seed=0", "data.num_workers=1", "train.val_every=1")
    wa, wb = load_file(str(run_a / "model.safetensors")), load_file(str(b))
    assert wa.keys() == wb.keys()
    assert all(torch.equal(wa[k], wb[k]) for k in wa)
    la, lb = _losses(run_a), _losses(b.parent)
    assert len(la) == STEPS and la == lb


def test_another_seed_gives_other_weights(run_a, tmp_path):
    c = _fit(tmp_path / "c", "train.seed=1", "data.num_workers=0")
    wa, wc = load_file(str(run_a / "model.safetensors")), load_file(str(c))
    moved = max(float((wa[k].float() - wc[k].float()).abs().max()) for k in wa)
    assert moved > 1e-3
    assert _losses(run_a) != _losses(c.parent)


def test_threads_refused_below_zero(capsys):
    assert main(["train", "--threads", "-1", "--no-progress"]) == 2
    err = capsys.readouterr().err.strip()
    assert "train.threads=-1" in err and len(err.splitlines()) == 1
