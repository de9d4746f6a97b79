"""A 2-process DDP run on CPU (gloo) through `physdepth train --devices 2 --strategy ddp`: each
rank trains on other samples, the gradients are averaged (both ranks end with the same weights,
moved from the start), and rank 0 writes exactly those weights and the checkpoint.

One run serves every assertion: a small script calls the CLI's own `main` with a spy callback
added to the Trainer that `physdepth train` builds (Lightning re-runs the script for rank 1, so
the spy is there on both ranks)."""
import json
import os
import subprocess
import sys

import pytest
import torch
from safetensors.torch import load_file

STEPS = 2
DDP_SCRIPT = r'''
import json, sys
from pathlib import Path

import lightning as L
import torch

import physdepth.training.module as T
from physdepth.cli import main

out = Path(sys.argv[1])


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


make_trainer = T.make_trainer


def with_spy(*args, **kwargs):
    trainer = make_trainer(*args, **kwargs)
    trainer.callbacks.append(Spy())
    return trainer


T.make_trainer = with_spy
sys.exit(main(["train", "--accelerator", "cpu", "--devices", "2", "--strategy", "ddp",
               "--max-steps", "%(steps)d", "--height", "64", "--width", "128", "--batch-size", "1",
               "--out", str(out / "run"), "--no-eval", "--no-progress", "data.num_workers=0",
               "train.checkpoint_every=%(steps)d", "data.train_samples=8", "data.val_samples=1",
               "data.flip=false"]))
''' % {"steps": STEPS}


@pytest.mark.slow
def test_two_process_ddp_through_the_cli(tmp_path):
    script = tmp_path / "ddp_train.py"
    script.write_text(DDP_SCRIPT)
    out = tmp_path / "out"
    out.mkdir()
    proc = subprocess.run([sys.executable, str(script), str(out)], capture_output=True, text=True,
                          timeout=300, cwd=tmp_path, env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-3000:]
    info = [json.loads((out / f"rank{r}.json").read_text()) for r in (0, 1)]
    assert [i["world"] for i in info] == [2, 2] and [i["step"] for i in info] == [STEPS, STEPS]
    assert len(info[0]["names"]) == len(info[1]["names"]) == STEPS     # each rank trained STEPS batches
    assert not set(info[0]["names"]) & set(info[1]["names"])            # on different samples
    w0, w1 = (torch.load(out / f"rank{r}.pt", weights_only=True) for r in (0, 1))
    init = torch.load(out / "init0.pt", weights_only=True)
    assert w0.keys() == w1.keys() == init.keys()
    assert all(torch.equal(w0[k], w1[k]) for k in w0)                  # identical after the steps
    model_keys = [k for k in w0 if k.startswith("model.")]
    assert sum(not torch.equal(w0[k], init[k]) for k in model_keys) > len(model_keys) // 2   # they moved
    # Rank 0 wrote the synchronised weights (by default the EMA of them, kept alike on both
    # ranks above), and a checkpoint at the last step.
    run = out / "run"
    ckpt = torch.load(run / "checkpoints" / "last.ckpt", map_location="cpu", weights_only=True)
    assert ckpt["global_step"] == STEPS
    saved = load_file(str(run / "model.safetensors"))
    averaged = {k.removeprefix("ema.module."): v for k, v in w0.items() if k.startswith("ema.module.")}
    assert averaged.keys() == {k.removeprefix("model.") for k in model_keys}
    assert any(not torch.equal(averaged[k.removeprefix("model.")], w0[k]) for k in model_keys)
    shared = [k for k in averaged if k in saved]
    assert len(shared) > len(averaged) // 2
    assert all(torch.equal(saved[k], averaged[k]) for k in shared)
