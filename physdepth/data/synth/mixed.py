"""Several conditions of the synthetic world as one dataset (``synth:night+fog+rain``).

Item i is street i of the world (scene type ``scenes[i % S]``, as in one condition's set)
rendered under condition ``conditions[(i // S) % C]``: every item is a different street, and
every block of S·C consecutive items holds each (scene type, condition) pair once, whatever S
and C have in common. With the canyon alone (S = 1) the conditions simply take turns. Each item
keeps its own ``condition``, so evaluation reports every condition apart.
"""
from __future__ import annotations

from typing import Any, Sequence

import torch

from physdepth.data.synth.dataset import SyntheticDataset
from physdepth.errors import UserError

SEPARATOR = "+"


def split_conditions(location: str) -> list[str]:
    """``night+fog`` → ["night", "fog"]; a condition named twice is refused."""
    names = [c.strip() for c in location.split(SEPARATOR)]
    if any(not c for c in names):
        raise UserError(f"synth:{location}: empty condition between '{SEPARATOR}'")
    if len(set(names)) != len(names):
        raise UserError(f"synth:{location}: a condition is named twice")
    return names


class MixedConditions(torch.utils.data.Dataset):
    """Item i = street i under ``conditions[(i // S) % C]`` (see the module docstring)."""

    def __init__(self, conditions: Sequence[str], num_samples: int, **kwargs: Any):
        if len(conditions) < 2:
            raise UserError("a mixed synthetic set needs at least two conditions")
        self.conditions = list(conditions)
        self.parts = [SyntheticDataset(condition=c, num_samples=num_samples, **kwargs)
                      for c in self.conditions]
        self.num_samples = self.parts[0].num_samples
        self.scene_count = len(self.parts[0].scenes)

    def __len__(self) -> int:
        return self.num_samples

    def __getitem__(self, index: int) -> dict:
        if not 0 <= index < self.num_samples:
            raise IndexError(f"synthetic sample {index} out of range (0 … {self.num_samples - 1})")
        return self._part(index)[index]

    def _part(self, index: int) -> SyntheticDataset:
        return self.parts[(index // self.scene_count) % len(self.parts)]

    def metadata(self, index: int) -> dict:
        """Scene type and camera of item ``index`` (SyntheticDataset.metadata), with its condition."""
        part = self._part(index)
        return {**part.metadata(index), "condition": part.condition}
