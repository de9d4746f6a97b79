"""A non-finite loss never reaches the weights: the step is skipped and counted, and K in a row
stop the run with a clear message.

Run through a real Lightning `Trainer.fit` (optimizer, backward and all), with the loss made
NaN / Inf on chosen batches."""
import pytest
import torch

import physdepth.training.module as train_mod
from physdepth.cli import main
from physdepth.config import Config, apply_overrides
from physdepth.signals import keep_fatal_signal_handlers

SMALL = ["data.height=64", "data.width=128", "data.batch_size=1", "data.num_workers=0",
         "data.train_samples=8", "data.val_samples=1", "train.checkpoint_every=100", "train.log_every=1"]


def _poisoned_losses(monkeypatch, bad_calls: set[int], value: float = float("nan")) -> list[bool]:
    """compute_losses that returns `value` (times the real loss, so it stays in the graph) on the
    calls numbered in `bad_calls`; returns the per-call list of whether the loss was poisoned."""
    real = train_mod.compute_losses
    calls: list[bool] = []

    def fake(*args, **kwargs):
        result = real(*args, **kwargs)
        bad = len(calls) in bad_calls
        calls.append(bad)
        if bad:
            result = dict(result, loss=result["loss"] * value)
        return result

    monkeypatch.setattr(train_mod, "compute_losses", fake)
    return calls


class Snapshots:
    """Lightning callback: parameters before and after every training batch."""

    def __init__(self):
        self.before, self.after = [], []

    @staticmethod
    def _params(module):
        return {k: v.detach().clone() for k, v in module.named_parameters()}

    def on_train_batch_start(self, trainer, module, batch, batch_idx):
        self.before.append(self._params(module))

    def on_train_batch_end(self, trainer, module, outputs, batch, batch_idx):
        self.after.append(self._params(module))


def test_fit_skips_nonfinite_steps_without_touching_the_weights(tmp_path, monkeypatch):
    from lightning.pytorch.callbacks import Callback
    torch.set_num_threads(1)
    cfg = apply_overrides(Config(), [*SMALL, "train.max_steps=5", "train.max_nonfinite=3"])
    calls = _poisoned_losses(monkeypatch, {1, 2})          # batches 1 (NaN) and 2 (NaN) are bad
    snaps = Snapshots()
    cb = type("SnapshotCallback", (Callback,), {"on_train_batch_start": snaps.on_train_batch_start,
                                                "on_train_batch_end": snaps.on_train_batch_end})()
    module = train_mod.PhysDepthModule(cfg.to_dict())
    trainer = train_mod.make_trainer(cfg, tmp_path, progress=False)
    trainer.callbacks.append(cb)
    with keep_fatal_signal_handlers():   # as physdepth.training.module.fit does (tests/test_signals.py)
        trainer.fit(module)
    # A skipped batch still counts as a step (Lightning calls the optimizer, whose gradients
    # were cleared, so Adam moves nothing).
    assert calls == [False, True, True, False, False] and trainer.global_step == 5
    assert module.nonfinite_total == 2 and module.nonfinite_in_row == 0
    assert len(snaps.before) == len(snaps.after) == 5
    for i, bad in enumerate(calls):
        same = all(torch.equal(snaps.before[i][k], snaps.after[i][k]) for k in snaps.before[i])
        assert same == bad, f"batch {i}: {'non-finite' if bad else 'finite'} loss, weights {'unchanged' if same else 'changed'}"
    # Nothing non-finite ever reached the weights.
    assert all(torch.isfinite(v).all() for v in snaps.after[-1].values())


def test_cli_stops_cleanly_after_max_nonfinite_in_a_row(tmp_path, monkeypatch, capsys):
    torch.set_num_threads(1)
    calls = _poisoned_losses(monkeypatch, set(range(1, 100)), value=float("inf"))  # all but the first
    out = tmp_path / "run"
    rc = main(["train", "--out", str(out), "--max-steps", "50", "--no-progress", "--no-eval",
               *SMALL, "train.max_nonfinite=3", "train.checkpoint_every=1"])
    err = capsys.readouterr().err
    assert rc == 2 and "Traceback" not in err
    errors = [line for line in err.splitlines() if line.startswith("physdepth train: error:")]
    assert len(errors) == 1, err
    assert "3 non-finite losses in a row" in errors[0] and "--resume" in errors[0]
    assert calls == [False, True, True, True]                 # stopped at the 3rd in a row
    assert not (out / "model.safetensors").exists()           # no final weights from a broken run
    # The last checkpoint (step 3: the weights of the one finite step) is kept and finite.
    ckpt = torch.load(out / "checkpoints" / "last.ckpt", map_location="cpu", weights_only=True)
    assert ckpt["global_step"] == 3
    assert all(torch.isfinite(v).all() for v in ckpt["state_dict"].values() if v.is_floating_point())
