"""A resumable, rank-aware random sampler: the data order is a pure function of (seed, position),
so a run resumed from a checkpoint at step k sees exactly the batches it would have seen."""
from __future__ import annotations

from collections.abc import Iterator

import torch

from physdepth.rng import stream_seed


class ResumableSampler(torch.utils.data.Sampler[int]):
    """Yields `total` indices of a dataset of `size` items, reshuffled every pass over the data.

    Global position p (counted over all ranks) maps to pass p // size and slot p % size of that
    pass's permutation. Rank r of `world` takes positions r, r + world, ... so DDP ranks never
    share a sample. `start` (global positions already consumed) skips ahead on resume.
    Each pass's permutation comes from its own stream (seed, "data_order", pass) (physdepth.rng):
    nothing else a run draws can move the data order.
    """

    def __init__(self, size: int, total: int, seed: int = 0, rank: int = 0, world: int = 1,
                 start: int = 0, shuffle: bool = True):
        if size <= 0:
            raise ValueError("ResumableSampler needs a non-empty dataset")
        self.size, self.total, self.seed = size, total, seed
        self.rank, self.world, self.start, self.shuffle = rank, world, start, shuffle
        self._perm_pass = -1
        self._perm = torch.arange(size)

    def _permutation(self, pass_index: int) -> torch.Tensor:
        if pass_index != self._perm_pass:
            if self.shuffle:
                gen = torch.Generator().manual_seed(stream_seed(self.seed, "data_order", pass_index))
                self._perm = torch.randperm(self.size, generator=gen)
            self._perm_pass = pass_index
        return self._perm

    def __iter__(self) -> Iterator[int]:
        for position in range(self.start + self.rank, self.total, self.world):
            pass_index, slot = divmod(position, self.size)
            yield int(self._permutation(pass_index)[slot])

    def __len__(self) -> int:
        # The whole run's length, also when resuming part-way: Lightning restores the epoch's
        # batch index and ends the epoch at len(dataloader), so a length of only the remaining
        # samples would end the resumed epoch early and start the data over.
        return len(range(self.rank, self.total, self.world))
