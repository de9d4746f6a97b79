"""faulthandler survives an in-process training.

Lightning's signal connector, at a Trainer's teardown, re-registers for every signal what
`signal.getsignal` returned before: SIG_DFL for SIGSEGV & co. when faulthandler installed its
handler from C. So after one in-process `fit`, a crash printed no traceback (the suite's
segfaults did not name their test). physdepth.train.fit keeps the handlers; tests/conftest.py
fails any test that leaves them changed.
"""
from __future__ import annotations

import faulthandler
import signal

import lightning as L
import pytest
import torch

from physdepth.signals import (FATAL_SIGNALS, fatal_handlers, handler_addresses, keep_fatal_signal_handlers,
                               restore_fatal_handlers)


class _Tiny(L.LightningModule):
    def __init__(self):
        super().__init__()
        self.w = torch.nn.Parameter(torch.ones(1))

    def training_step(self, batch, batch_idx):
        return (self.w * batch).pow(2).mean()

    def configure_optimizers(self):
        return torch.optim.SGD(self.parameters(), lr=0.1)

    def train_dataloader(self):
        return torch.utils.data.DataLoader(torch.ones(2, 1), batch_size=1)


def _fit_one_step(tmp_path) -> None:
    trainer = L.Trainer(max_steps=1, accelerator="cpu", devices=1, logger=False,
                        enable_checkpointing=False, enable_progress_bar=False,
                        enable_model_summary=False, default_root_dir=tmp_path)
    trainer.fit(_Tiny())


@pytest.fixture
def faulthandler_on():
    """faulthandler's handlers (tests/conftest.py arms it before every test), put back after."""
    assert faulthandler.is_enabled()
    saved = fatal_handlers()
    yield handler_addresses(saved)
    restore_fatal_handlers(saved)


def test_the_block_puts_back_a_handler_reset_inside_it(faulthandler_on):
    assert set(faulthandler_on) == {int(s) for s in FATAL_SIGNALS}
    assert all(faulthandler_on.values())                     # faulthandler's, not SIG_DFL (0)
    with keep_fatal_signal_handlers():
        for signum in FATAL_SIGNALS:
            signal.signal(signum, signal.SIG_DFL)
        assert set(handler_addresses().values()) == {0}
    assert handler_addresses() == faulthandler_on


def test_a_lightning_fit_keeps_faulthandler_inside_the_block(faulthandler_on, tmp_path):
    with keep_fatal_signal_handlers():
        _fit_one_step(tmp_path)
    assert handler_addresses() == faulthandler_on


def test_lightning_itself_resets_the_handlers(faulthandler_on, tmp_path):
    """The cause, shown: without the block a bare Trainer.fit leaves SIG_DFL behind. If a
    Lightning release stops doing so, this test says the guard may go."""
    _fit_one_step(tmp_path)
    after = handler_addresses()
    assert int(signal.SIGSEGV) in after and after[int(signal.SIGSEGV)] == 0
