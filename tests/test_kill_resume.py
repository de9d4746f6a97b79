"""kill -9 in the middle of training, --resume, and end where an uninterrupted run ends.

Two `python -m physdepth train` processes start together with the same seed: A is killed with
SIGKILL once a checkpoint at step >= 4 exists, then resumed to the end; B runs uninterrupted.
The resumed run must reach the same step and the same weights (data order is a pure function of
(seed, step), the optimizer state and the RNG state come from the checkpoint).
"""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

MAX_STEPS = 8
ARGS = ["--max-steps", str(MAX_STEPS), "--height", "32", "--width", "64", "--batch-size", "2",
        "--seed", "3", "--data", "synth:night", "--no-eval", "--no-progress", "--accelerator", "cpu",
        "data.num_workers=0", "train.checkpoint_every=2", "data.train_samples=8", "data.val_samples=2",
        "train.log_every=1"]


def _train(out: Path, *extra: str) -> subprocess.Popen:
    # One thread each: the two runs share the CPU fairly and use the same reduction order.
    env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1", PYTHONWARNINGS="ignore")
    return subprocess.Popen([sys.executable, "-m", "physdepth", "train", "--out", str(out), *ARGS, *extra],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, env=env, text=True)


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


def _weights(path: Path) -> dict[str, torch.Tensor]:
    from safetensors.torch import load_file
    return load_file(str(path))


@pytest.mark.slow
def test_sigkill_then_resume_matches_uninterrupted_run(tmp_path):
    killed, clean = tmp_path / "killed", tmp_path / "clean"
    a, b = _train(killed), _train(clean)
    try:
        seen = _wait_for_checkpoint(a, killed / "checkpoints", 4, timeout=120)
        a.send_signal(signal.SIGKILL)
        a.wait(timeout=30)
        assert a.returncode == -signal.SIGKILL
        # Nothing half-written: whatever checkpoints exist load completely.
        # (The kill may land between step<N>.ckpt and last.ckpt: last then holds the previous
        # interval, which is all a kill may cost.)
        last = killed / "checkpoints" / "last.ckpt"
        assert last.is_file() and _step_of(last) >= seen - 2
        for p in (killed / "checkpoints").iterdir():
            assert p.suffix == ".ckpt", f"stray file after the kill: {p}"
            _step_of(p)
        assert not (killed / "model.safetensors").exists()

        resumed = _train(killed, "--resume")
        out_r, _ = resumed.communicate(timeout=180)
        assert resumed.returncode == 0, out_r
        out_b, _ = b.communicate(timeout=180)
        assert b.returncode == 0, out_b
    finally:
        for p in (a, b):
            if p.poll() is None:
                p.kill()

    assert _step_of(killed / "checkpoints" / "last.ckpt") == MAX_STEPS
    assert _step_of(clean / "checkpoints" / "last.ckpt") == MAX_STEPS
    from safetensors import safe_open
    with safe_open(str(killed / "model.safetensors"), framework="pt") as f:
        assert f.metadata()["global_step"] == str(MAX_STEPS)
    wa, wb = _weights(killed / "model.safetensors"), _weights(clean / "model.safetensors")
    assert wa.keys() == wb.keys()
    start = _weights_at_init()
    moved = max(float((wb[k].float() - start[k].float()).abs().max()) for k in wb if k in start)
    assert moved > 1e-4  # training changed the weights, so equality below means something
    worst = max(float((wa[k].float() - wb[k].float()).abs().max()) for k in wa)
    assert worst <= 1e-5, f"resumed weights differ from the uninterrupted run by up to {worst:g}"
    # The log from before the kill is kept beside the resumed one, so the run's curve is whole.
    import csv
    def steps(path: Path) -> set[int]:
        with open(path) as f:
            return {int(row["step"]) for row in csv.DictReader(f) if row.get("step")}
    before, after = steps(killed / "logs" / "metrics.part1.csv"), steps(killed / "logs" / "metrics.csv")
    assert before and after and min(before) < min(after) and max(after) >= MAX_STEPS - 1


def _weights_at_init() -> dict[str, torch.Tensor]:
    """The seeded initial weights both runs started from."""
    import lightning as L

    from physdepth.commands.train import add_arguments, config_from_args
    from physdepth.build import build_model as from_config
    import argparse
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    cfg = config_from_args(parser.parse_args(ARGS))
    L.seed_everything(cfg.train.seed, verbose=False)
    return {k: v.detach().clone() for k, v in from_config(cfg).state_dict().items()}
