"""The null pair of the noise floor: two ablation rows whose depth networks are the same train to
the same weights, bit for bit, once every draw is shared (physdepth/rng.py).

+PPM (no RCA) and PhysDepth with the local f(R) head and d_ES detached differ only by RCA heads
that read the red channel directly (a tone curve, a 5x5 residual, global μ and λ): the RCA
gradient reaches none of the weights the depth depends on. With common random numbers the two
rows then start alike, see the same batches, flips and automask noise, and end with identical
depth networks: their paired difference is exactly 0 at every seed, so the noise floor of a
comparison is the spread of its real effect, not of unrelated draws. The control: with the
trunk f(R) (the default) the RCA term trains the PPM's ConvNeXt, whose features the decoder
fuses, and the same three steps end elsewhere.

Through the real training path (`physdepth train`, in-process): 3 steps at 32x96 with flips,
the cosine schedule and an EMA, on timm's test backbones.
"""
from __future__ import annotations

from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from physdepth.cli import main
from global_state import restored_global_state

pytestmark = pytest.mark.usefixtures("one_thread")   # tests/conftest.py

SMALL_MODEL = ["model.encoder=test_resnet", "model.ppm_encoder=test_convnext", "model.neck_dim=32",
               "model.decoder_channels=[8,8,16,16,32]", "model.attention_heads=2", "model.pose_variant=short"]
FLAGS = ["--preset", "tiny", "--height", "32", "--width", "96", "--batch-size", "2", "--no-progress",
         "--accelerator", "cpu", "--max-steps", "3", "--no-eval", "--seed", "3"]
OVERRIDES = ["data.num_workers=0", "data.train_samples=8", "data.val_samples=2", "data.test_samples=2",
             "train.predictions_to_write=0", "train.val_every=0", "data.flip=true",
             "train.schedule=cosine", "train.warmup_steps=1", "train.ema_decay=0.5", "train.select=ema",
             *SMALL_MODEL]
ROWS = {
    "ppm": ["model.use_ppm=true", "loss.rca=0"],
    "local_detached": ["model.use_ppm=true", "loss.rca=1.0", "loss.rca_detach_target=true",
                       "model.fr_head=local"],
    "trunk_detached": ["model.use_ppm=true", "loss.rca=1.0", "loss.rca_detach_target=true",
                       "model.fr_head=trunk"],
}


@pytest.fixture(scope="module")
def trained(tmp_path_factory) -> dict[str, dict[str, torch.Tensor]]:
    root = tmp_path_factory.mktemp("null_pair")
    out = {}
    for name, overrides in ROWS.items():
        run = root / name
        with restored_global_state():
            code = main(["train", "--data", "synth:night", "--out", str(run), *FLAGS,
                         *OVERRIDES, *overrides])
        assert code in (0, None), name
        out[name] = load_file(str(Path(run) / "model.safetensors"))
    return out


def _depth_network(weights: dict[str, torch.Tensor], like: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    return {k: weights[k] for k in like}


def test_null_pair_trains_to_bit_identical_depth_networks(trained) -> None:
    ppm, local = trained["ppm"], trained["local_detached"]
    extra = sorted(set(local) - set(ppm))
    assert extra and set(ppm) <= set(local)          # the local row adds only its RCA heads
    assert all("ppm" in k for k in extra), extra
    same = _depth_network(local, ppm)
    assert all(torch.equal(same[k], ppm[k]) for k in ppm)


def test_the_trunk_f_r_moves_the_depth_network_in_the_same_steps(trained) -> None:
    ppm, trunk = trained["ppm"], trained["trunk_detached"]
    assert set(ppm) <= set(trunk)
    moved = [k for k in ppm if not torch.equal(trunk[k], ppm[k])]
    # RCA trains the ConvNeXt trunk, and the decoder that fuses it sees other features
    assert any(k.startswith("ppm.") or ".ppm." in k for k in moved), moved[:5]
    assert any("decoder" in k for k in moved), moved[:5]
