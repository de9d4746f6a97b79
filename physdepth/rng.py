"""Common random numbers: every random draw of a run comes from a stream of its own.

A stream is named by words (``"init", "pose_net"``, ``"flip", step``) and seeded by a stable
hash of ``(seed, *words)`` (BLAKE2b, never Python's salted ``hash``), so adding or removing a
module, the augmentation or a loss term shifts no other module's initial weights and no other
stream's draws: two rows of an ablation at one seed differ only by what they change.

* :func:`seeded` runs a block (a submodule's construction) with torch's CPU RNG seeded from the
  stream ``(seed, "init", name)`` and restores the RNG afterwards; ``seed=None`` is a no-op (the
  global RNG's behaviour, what library users get from ``create_model``).
* :func:`sub_seeded` inside a :func:`seeded` block gives a part of the module (a decoder layer)
  its own stream ``name.part``; outside one it does nothing.
* :func:`stream_generator` is a fresh ``torch.Generator`` for a named stream (a training step's
  flips, attenuation or automask noise: a pure function of (seed, stream, step, rank), so a
  resumed run draws what the uninterrupted one drew).
"""
from __future__ import annotations

import contextlib
import contextvars
import hashlib
from collections.abc import Iterator
from typing import Any

import torch

# The (seed, dotted name) of the innermost `seeded` block, for `sub_seeded` below it.
_SCOPE: contextvars.ContextVar[tuple[int, str] | None] = contextvars.ContextVar("physdepth_rng_scope",
                                                                               default=None)


def stream_seed(seed: int, *words: Any) -> int:
    """A 63-bit seed for the stream ``(seed, *words)``; the same in every process and version of
    Python (``repr`` of ints and strings is stable)."""
    text = repr((int(seed), *words)).encode()
    return int.from_bytes(hashlib.blake2b(text, digest_size=8).digest(), "little") >> 1


def stream_generator(seed: int, *words: Any, device: str | torch.device = "cpu") -> torch.Generator:
    """A torch.Generator on ``device`` seeded for the stream ``(seed, *words)``."""
    return torch.Generator(device=device).manual_seed(stream_seed(seed, *words))


def init_seeding() -> tuple[int, str] | None:
    """(seed, name) of the `seeded` block the caller runs in, or None outside one."""
    return _SCOPE.get()


@contextlib.contextmanager
def seeded(seed: int | None, name: str) -> Iterator[None]:
    """Run the block with torch's CPU RNG seeded from ``(seed, "init", name)``; the RNG's state is
    restored afterwards, so the block neither sees nor moves anything else's draws.

    ``seed=None``: nothing is changed (draws come from the global RNG, as without this block).
    Only the CPU generator is forked and seeded: modules are built on the CPU, and seeding the
    CUDA generators here would move a CUDA user's global state."""
    if seed is None:
        yield
        return
    token = _SCOPE.set((int(seed), name))
    try:
        with torch.random.fork_rng(devices=[]):
            torch.default_generator.manual_seed(stream_seed(seed, "init", name))
            yield
    finally:
        _SCOPE.reset(token)


@contextlib.contextmanager
def sub_seeded(part: str) -> Iterator[None]:
    """Inside ``seeded(seed, name)``: the block draws from ``(seed, "init", f"{name}.{part}")``,
    so the layers of a module do not shift each other's weights when one of them changes
    shape. Outside a seeded block: a no-op."""
    scope = _SCOPE.get()
    if scope is None:
        yield
        return
    with seeded(scope[0], f"{scope[1]}.{part}"):
        yield
