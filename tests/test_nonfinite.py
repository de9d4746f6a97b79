"""A non-finite loss never reaches the weights: the step is skipped and counted, and K in a row
stop the run with a clear message."""
import pytest
import torch

import physdepth.train as train_mod
from physdepth.config import Config, apply_overrides
from physdepth.data.synthetic import SyntheticDataset


def _module(k: int) -> train_mod.PhysDepthModule:
    cfg = apply_overrides(Config(), ["data.height=64", "data.width=128", f"train.max_nonfinite={k}"])
    return train_mod.PhysDepthModule(cfg.to_dict())


def test_nonfinite_steps_are_skipped_then_stop(monkeypatch):
    torch.set_num_threads(1)
    module = _module(3)
    module.log = module.log_dict = lambda *a, **k: None
    batch = torch.utils.data.default_collate([SyntheticDataset("night", "train", 2, 64, 128)[i] for i in range(2)])
    real = train_mod.compute_losses
    # Parameters, not buffers: BatchNorm running statistics move with every training forward.
    before = {k: v.detach().clone() for k, v in module.named_parameters()}
    monkeypatch.setattr(train_mod, "compute_losses",
                        lambda *a, **k: {"loss": torch.tensor(float("nan")), "terms": {}})
    assert module.training_step(batch, 0) is None
    assert module.training_step(batch, 1) is None
    assert module.nonfinite_in_row == 2 and module.nonfinite_total == 2
    monkeypatch.setattr(train_mod, "compute_losses", real)       # a good step resets the run
    assert torch.isfinite(module.training_step(batch, 2))
    assert module.nonfinite_in_row == 0 and module.nonfinite_total == 2
    monkeypatch.setattr(train_mod, "compute_losses",
                        lambda *a, **k: {"loss": torch.tensor(float("inf")), "terms": {}})
    module.training_step(batch, 3)
    module.training_step(batch, 4)
    with pytest.raises(train_mod.NonFiniteLossError, match="3 non-finite losses in a row"):
        module.training_step(batch, 5)
    after = dict(module.named_parameters())
    assert all(torch.equal(before[k], after[k]) for k in before)   # no optimizer step was taken here
