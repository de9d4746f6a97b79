"""`synth:night+fog+rain`: one dataset in which the conditions take turns, street by street."""
from __future__ import annotations

import numpy as np
import pytest

from physdepth.data import registry
from physdepth.data.synth.dataset import SyntheticDataset
from physdepth.errors import UserError

H, W = 32, 96


def test_item_i_is_street_i_under_the_conditions_in_turn() -> None:
    mixed = registry.build_dataset("synth:night+fog+rain", "val", H, W, num_samples=6, with_sources=False)
    assert len(mixed) == 6
    assert [mixed[i]["condition"] for i in range(6)] == ["night", "fog", "rain"] * 2
    for i, cond in [(0, "night"), (4, "fog")]:
        alone = SyntheticDataset(cond, "val", num_samples=6, height=H, width=W, with_sources=False)[i]
        np.testing.assert_array_equal(mixed[i]["image"].numpy(), alone["image"].numpy())
        np.testing.assert_array_equal(mixed[i]["depth"].numpy(), alone["depth"].numpy())
    # every item is another street: no two ground truths are the same
    depths = [mixed[i]["depth"].numpy() for i in range(3)]
    assert not np.array_equal(depths[0], depths[1]) and not np.array_equal(depths[1], depths[2])
    with pytest.raises(IndexError):
        mixed[6]


def test_a_mix_of_scene_types_and_conditions_holds_every_pair() -> None:
    """Two scene types and two conditions: i % 2 alone would pair each type with one condition."""
    mixed = registry.build_dataset("synth:night+fog,scenes=canyon+rural", "val", H, W, num_samples=8,
                                   with_sources=False)
    pairs = [(mixed.metadata(i)["scene"], mixed.metadata(i)["condition"]) for i in range(4)]
    assert sorted(pairs) == [("canyon", "fog"), ("canyon", "night"), ("rural", "fog"), ("rural", "night")]
    assert [mixed[i]["condition"] for i in range(4)] == [c for _, c in pairs]


@pytest.mark.parametrize("spec, message", [
    ("synth:night+", "empty condition"),
    ("synth:night+fog+night", "named twice"),
    ("synth:night+mars", "mars"),
])
def test_bad_mixes_are_refused_in_one_line(spec: str, message: str) -> None:
    with pytest.raises(UserError, match=message) as info:
        registry.build_dataset(spec, "train", H, W)
    assert "\n" not in str(info.value)
