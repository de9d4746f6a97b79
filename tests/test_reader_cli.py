"""Train 2 steps and evaluate on each real-dataset fixture through the CLI (`--data kind:DIR`)."""
import json

import pytest
import torch

from fixtures_datasets import make_kitti, make_nuscenes, make_robotcar
from physdepth.cli import main

MAKERS = {"kitti": make_kitti, "robotcar": make_robotcar, "nuscenes": make_nuscenes}


@pytest.mark.parametrize("kind", sorted(MAKERS))
def test_train_two_steps_and_evaluate(kind, tmp_path):
    torch.set_num_threads(1)
    root = MAKERS[kind](tmp_path / kind)
    run = tmp_path / "run"
    assert main(["train", "--data", f"{kind}:{root}", "--max-steps", "2", "--height", "64", "--width", "128",
                 "--batch-size", "1", "--out", str(run), "--no-eval", "--no-progress",
                 "data.num_workers=0", "train.checkpoint_every=2", "data.val_samples=1"]) == 0
    ckpt = torch.load(run / "checkpoints" / "last.ckpt", map_location="cpu", weights_only=True)
    assert ckpt["global_step"] == 2
    out = tmp_path / "eval.json"
    assert main(["evaluate", "--checkpoint", str(run), "--data", f"{kind}:{root}", "--json", str(out),
                 "--batch-size", "1", "--no-progress"]) == 0
    result = json.loads(out.read_text())
    assert result["count"] >= 1 and result["mean"]["abs_rel"] >= 0
