"""A 2-process DDP run on CPU (gloo) through the CLI: both ranks train, rank 0 writes the weights."""
import subprocess
import sys

import pytest
import torch


@pytest.mark.slow
def test_two_process_ddp_on_cpu(tmp_path):
    out = tmp_path / "ddp"
    cmd = [sys.executable, "-m", "physdepth", "train", "--accelerator", "cpu", "--devices", "2",
           "--strategy", "ddp", "--max-steps", "3", "--height", "64", "--width", "128",
           "--batch-size", "1", "--out", str(out), "--no-eval", "--no-progress",
           "data.num_workers=0", "train.checkpoint_every=3", "data.train_samples=8", "data.val_samples=2"]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300,
                          env={**__import__("os").environ, "OMP_NUM_THREADS": "1"})
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-3000:]
    ckpt = torch.load(out / "checkpoints" / "last.ckpt", map_location="cpu", weights_only=True)
    assert ckpt["global_step"] == 3
    assert (out / "model.safetensors").is_file()
