"""What a training leaves behind in the process, put back: make_trainer sets torch's
deterministic-algorithms flag (and CUBLAS_WORKSPACE_CONFIG), fit seeds every RNG and sets the
PL_* variables. Test modules that fit in-process wrap their tests in this."""
from __future__ import annotations

import os
import random
from collections.abc import Iterator
from contextlib import contextmanager

import numpy as np
import torch

ENV = ("CUBLAS_WORKSPACE_CONFIG", "PL_GLOBAL_SEED", "PL_SEED_WORKERS")


@contextmanager
def restored_global_state() -> Iterator[None]:
    det, warn = torch.are_deterministic_algorithms_enabled(), torch.is_deterministic_algorithms_warn_only_enabled()
    env = {k: os.environ.get(k) for k in ENV}
    rng = torch.get_rng_state(), random.getstate(), np.random.get_state()
    try:
        yield
    finally:
        torch.use_deterministic_algorithms(det, warn_only=warn)
        for key, value in env.items():
            if value is None:
                os.environ.pop(key, None)
            else:
                os.environ[key] = value
        torch.set_rng_state(rng[0])
        random.setstate(rng[1])
        np.random.set_state(rng[2])
