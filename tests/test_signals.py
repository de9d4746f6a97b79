"""faulthandler survives an in-process training.

Lightning's signal connector, at a Trainer's teardown, re-registers for every signal what
`signal.getsignal` returned before: SIG_DFL for SIGSEGV & co. when faulthandler installed its
handler from C. So after one in-process `fit`, a crash printed no traceback (the suite's
segfaults did not name their test). physdepth.training.module.fit keeps the handlers; tests/conftest.py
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


# ------------------------------------------------------------------ the alternate signal stack
OPENVINO_SCRIPT = r'''
import gc, signal, subprocess, sys
import numpy as np
import onnx
import openvino as ov
from onnx import TensorProto, helper

from physdepth.signals import alternate_stack, is_mapped, keep_alternate_signal_stack

path, keep = sys.argv[1], sys.argv[2] == "keep"
graph = helper.make_graph([helper.make_node("Relu", ["X"], ["Y"])], "relu",
                          [helper.make_tensor_value_info("X", TensorProto.FLOAT, [1, 3, 8, 8])],
                          [helper.make_tensor_value_info("Y", TensorProto.FLOAT, [1, 3, 8, 8])])
onnx.save(helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)]), path)
import faulthandler
faulthandler.enable()                      # as pytest does: an alternate stack of its own
before = alternate_stack()
guard = keep_alternate_signal_stack if keep else __import__("contextlib").nullcontext
models = []
for _ in range(2):                          # two models, released first-in first-out
    with guard():
        core = ov.Core()
        models.append((core, core.compile_model(path, "CPU")))
        models[-1][1](np.ones((1, 3, 8, 8), np.float32))
        del core
for _ in range(2):
    with guard():
        models.pop(0)
        gc.collect()
after = alternate_stack()
print("STACK", after == before, is_mapped(after[0]), flush=True)
signal.signal(signal.SIGCHLD, lambda *a: None)   # torch's DataLoader installs one (SA_ONSTACK)
subprocess.run(["true"])        # its exit sends SIGCHLD to the process: any thread may take it,
signal.pthread_kill(__import__("threading").get_ident(), signal.SIGCHLD)   # so to this one too
print("SURVIVED", flush=True)
'''


@pytest.mark.parametrize("keep", [False, True], ids=["openvino-alone", "kept"])
def test_openvino_alternate_stack_and_the_silent_segfault(keep, tmp_path):
    """The suite's silent segfault, reproduced: after two OpenVINO models are released in the
    order they were made, the thread's alternate signal stack is unmapped and the next SIGCHLD
    that reaches it kills the process with SIGSEGV, no faulthandler output (a child's exit
    signals the process, and whether the main thread or another takes it is chance: hence a
    crash in some runs only; here the signal is also sent to the main thread itself). Kept (as physdepth's OpenVINO
    runtime does), the stack is the one from before and the child's exit is harmless. If an
    OpenVINO release stops leaving the stale stack, the first case says the guard may go."""
    import subprocess
    import sys
    script = tmp_path / "ov_altstack.py"
    script.write_text(OPENVINO_SCRIPT)
    proc = subprocess.run([sys.executable, str(script), str(tmp_path / "relu.onnx"),
                           "keep" if keep else "alone"], capture_output=True, text=True, timeout=120)
    if keep:
        assert proc.returncode == 0, proc.stderr[-2000:]
        assert "STACK True True" in proc.stdout and "SURVIVED" in proc.stdout
    else:
        assert "STACK False False" in proc.stdout, proc.stdout + proc.stderr[-2000:]
        assert proc.returncode == -signal.SIGSEGV and "SURVIVED" not in proc.stdout
        assert "Fatal Python error" not in proc.stderr          # faulthandler never got to run
