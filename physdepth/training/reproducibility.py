"""What a training run's numbers depend on, set up front and written down afterwards.

On the CPU a run is a pure function of (code, config, seed, torch intra-op thread count, torch
build and the CPU's instruction set): the data order and the synthetic scenes are pure
functions of the seed, the DataLoader draws no randomness from the training RNG, and the ops
used are deterministic. DataLoader workers do not change the result. The thread count does,
because it changes the order in which float sums are added up (see ``apply_threads``).
"""
from __future__ import annotations

import os
import platform
import subprocess
import sys
from importlib import metadata
from pathlib import Path
from typing import Any

import torch

from physdepth.constants import VERSION
from physdepth.errors import UserError

# Packages whose version can change a run's numbers (kernels, initialisers, training loop).
VERSIONED = ("torch", "torchvision", "timm", "lightning", "numpy", "kornia")


def apply_threads(threads: int) -> int:
    """Set torch's intra-op CPU thread count (0 keeps torch's default, one per core) and return
    the count in force."""
    if not isinstance(threads, int) or isinstance(threads, bool) or threads < 0:
        raise UserError(f"train.threads={threads!r}: must be 0 (torch's default) or a positive integer")
    if threads > 0 and torch.get_num_threads() != threads:
        torch.set_num_threads(threads)
    return torch.get_num_threads()


def cpu_model() -> str:
    """The CPU's model name (Linux /proc/cpuinfo), else what the platform module reports."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.lower().startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine() or "unknown"


def versions() -> dict[str, str | None]:
    """Python, physdepth and the versions of the packages in VERSIONED (None where not installed)."""
    out: dict[str, str | None] = {"python": platform.python_version()}
    for name in VERSIONED:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = None
    out["torch"] = torch.__version__  # with its build tag (+cpu, +cu130): the kernels differ
    out["physdepth"] = VERSION  # of the imported code (an editable install may be stale)
    return out


def git_state(path: Path | None = None) -> dict[str, Any] | None:
    """Commit and dirty flag of the checkout holding the physdepth package, or None outside a
    git checkout (an installed wheel) or without git."""
    root = path or Path(__file__).resolve().parent
    try:
        commit = subprocess.run(["git", "rev-parse", "HEAD"], cwd=root, capture_output=True,
                                text=True, timeout=10)
        if commit.returncode != 0:
            return None
        status = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no", "--", "."],
                                cwd=root, capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.SubprocessError):
        return None
    return {"commit": commit.stdout.strip(), "dirty": bool(status.stdout.strip())}


def platform_record() -> dict[str, Any]:
    """The machine: OS, architecture, CPU model and the SIMD level torch's CPU kernels use (it
    selects kernels with different summation orders), core count and CUDA devices."""
    try:
        capability = torch.backends.cpu.get_cpu_capability()
    except AttributeError:  # older torch
        capability = None
    record: dict[str, Any] = {
        "system": platform.platform(), "machine": platform.machine(), "cpu_model": cpu_model(),
        "cpu_capability": capability, "cpu_count": _cpu_count(),
        "cuda": torch.version.cuda if torch.cuda.is_available() else None,
        "gpus": [torch.cuda.get_device_name(i) for i in range(torch.cuda.device_count())]
                if torch.cuda.is_available() else [],
    }
    return record


def _cpu_count() -> int | None:
    try:
        return len(os.sched_getaffinity(0))  # the cores this process may use
    except AttributeError:
        return os.cpu_count()


def run_record(config: dict[str, Any], *, threads: int, train_s: float, total_s: float | None = None,
               resumed: bool = False, global_step: int | None = None,
               git: dict[str, Any] | None) -> dict[str, Any]:
    """Everything a training run's numbers are determined by, plus its wall time.

    ``git``: the code's state (:func:`git_state`) as read when the training began; read at the
    end it would name the wrong code when the checkout moved during the run.

    ``config`` is the resolved config tree (Config.to_dict()); ``threads`` the torch intra-op
    thread count the run trained with. Seed, workers and the deterministic setting are taken
    from ``config`` and also listed at the top level, next to the torch flag actually in force.
    """
    train, data = config["train"], config["data"]
    return {
        "seed": train["seed"],
        "threads": int(threads),
        "interop_threads": torch.get_num_interop_threads(),
        "num_workers": data["num_workers"],
        "deterministic": bool(train["deterministic"]),
        "deterministic_algorithms": torch.are_deterministic_algorithms_enabled(),
        "deterministic_warn_only": torch.is_deterministic_algorithms_warn_only_enabled(),
        "max_steps": train["max_steps"],
        "global_step": global_step,
        "resumed": bool(resumed),
        "wall_s": {"train": round(float(train_s), 2),
                   "total": None if total_s is None else round(float(total_s), 2)},
        "versions": versions(),
        "git": git,
        "platform": platform_record(),
        "argv": list(sys.argv),
        "config": config,
    }
