"""The day-pretrained start scored as it is, before any self-supervised step: the reference the
deciding experiment's rows must beat to show that the self-supervised stage (and the physics in
it) adds anything on night and fog.

    python bench/pretrained_zero_shot.py [--data runs/decide]  → bench/results/pretrained_zero_shot.json
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # this checkout's physdepth, not an installed copy
from physdepth.experiments.ablation import TRANSFER_CONDITIONS, Budget, _score, prepare_data  # noqa: E402
from physdepth.models.build import build_model  # noqa: E402
from physdepth.config import Config, apply_overrides  # noqa: E402
from physdepth.runtime.pytorch import Predictor  # noqa: E402
from physdepth.training.pretrain import pretrained_overrides  # noqa: E402

ROOT = Path(__file__).resolve().parent


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default="runs/decide")
    ap.add_argument("--pretrained", default=str(ROOT.parent / "runs" / "pretrain-start"))
    args = ap.parse_args()
    torch.set_num_threads(1)
    budget = Budget()
    cfg = apply_overrides(Config(), [*pretrained_overrides(args.pretrained), "model.use_ppm=false",
                                     "loss.rca=0", f"data.height={budget.height}", f"data.width={budget.width}"])
    predictor = Predictor(build_model(cfg), cfg, name="day-pretrained start")
    out = {}
    for cond in TRANSFER_CONDITIONS:
        root = prepare_data(Path(args.data), cond, budget)
        out[cond] = {split: _score(predictor, root, split, budget) for split in ("val", "test")}
        print(f"{cond}: val abs_rel {out[cond]['val']['abs_rel']:.3f}, test {out[cond]['test']['abs_rel']:.3f}")
    (ROOT / "results" / "pretrained_zero_shot.json").write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
