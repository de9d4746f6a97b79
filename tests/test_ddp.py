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


DDP_SCRIPT = r'''
import json, sys
from pathlib import Path

import lightning as L
import torch

import physdepth.train as T
from physdepth.config import Config, apply_overrides

out = Path(sys.argv[1])
cfg = apply_overrides(Config(), [
    "train.accelerator=cpu", "train.devices=2", "train.strategy=ddp", "train.max_steps=2",
    "train.checkpoint_every=2", "data.height=64", "data.width=128", "data.batch_size=1",
    "data.num_workers=0", "data.train_samples=8", "data.val_samples=1", "data.flip=false"])


class Spy(L.Callback):
    """Per rank: the samples it trained on, its parameters before and after training."""

    def __init__(self):
        self.names = []

    def on_train_start(self, trainer, module):
        torch.save({k: v.detach().clone() for k, v in module.named_parameters()},
                   out / f"init{trainer.global_rank}.pt")

    def on_train_batch_start(self, trainer, module, batch, batch_idx):
        self.names += list(batch["name"])

    def on_train_end(self, trainer, module):
        r = trainer.global_rank
        torch.save({k: v.detach().clone() for k, v in module.named_parameters()}, out / f"rank{r}.pt")
        (out / f"rank{r}.json").write_text(json.dumps({"names": self.names, "world": trainer.world_size,
                                                       "step": trainer.global_step}))


L.seed_everything(0, verbose=False)
module = T.PhysDepthModule(cfg.to_dict())
trainer = T.make_trainer(cfg, out, progress=False)
trainer.callbacks.append(Spy())
trainer.fit(module)
'''


@pytest.mark.slow
def test_ddp_ranks_train_on_different_data_with_synchronised_gradients(tmp_path):
    """Each rank sees other samples, yet after the steps both hold the same weights, moved from
    the start: the gradients were averaged across the ranks (gloo all-reduce)."""
    import json
    import os
    script = tmp_path / "ddp_train.py"
    script.write_text(DDP_SCRIPT)
    out = tmp_path / "out"
    out.mkdir()
    proc = subprocess.run([sys.executable, str(script), str(out)], capture_output=True, text=True,
                          timeout=300, cwd=tmp_path, env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-3000:]
    info = [json.loads((out / f"rank{r}.json").read_text()) for r in (0, 1)]
    assert [i["world"] for i in info] == [2, 2] and [i["step"] for i in info] == [2, 2]
    assert len(info[0]["names"]) == len(info[1]["names"]) == 2        # both ranks trained 2 batches
    assert not set(info[0]["names"]) & set(info[1]["names"])            # on different samples
    w0, w1 = (torch.load(out / f"rank{r}.pt", weights_only=True) for r in (0, 1))
    init = torch.load(out / "init0.pt", weights_only=True)
    assert w0.keys() == w1.keys() == init.keys()
    assert all(torch.equal(w0[k], w1[k]) for k in w0)                  # identical after the steps
    assert sum(not torch.equal(w0[k], init[k]) for k in w0) > len(w0) // 2   # and they did move
