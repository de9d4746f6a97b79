"""The shipped model's figures for its model card: test abs_rel per condition and scene set,
beside a constant map (what a model must beat to have learned any structure) and the
training-free dark-channel-prior depth.

    python bench/model_card.py                          # physdepth-lite-synth -> bench/results/model_card.json
    python bench/model_card.py --checkpoint runs/mine   # any checkpoint (written under its own name)

The test splits are the main job's: `synth:<condition>` at 320x96, seed 0, 64 images (the
streets no training run of the main job's seed saw), for the canyon and for the mix of scene
types; median scaling, 0.001-80 m, as `physdepth evaluate` scores them.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(Path(__file__).resolve().parent))

from common import write_results  # noqa: E402

from physdepth.data import registry  # noqa: E402
from physdepth.evaluation.evaluate import dataset_protocol, evaluate  # noqa: E402
from physdepth.models.zoo import DEFAULT_MODEL  # noqa: E402
from physdepth.physics.dark_channel import DarkChannelPrior  # noqa: E402
from physdepth.runtime.load import load  # noqa: E402

CONDITIONS = ("day", "night", "fog", "rain", "night-fog", "night-rain")
SCENES = ("canyon", "mix")


def constant(images: torch.Tensor) -> torch.Tensor:
    """A constant depth map (its value is irrelevant under median scaling)."""
    return torch.ones_like(images[:, :1])


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--checkpoint", default=DEFAULT_MODEL)
    p.add_argument("--images", type=int, default=64)
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    model = load(args.checkpoint)
    methods = {"model": model, "constant map": constant, "dark-channel prior": DarkChannelPrior()}
    rows: dict[str, dict[str, Any]] = {}
    for scenes in SCENES:
        for cond in CONDITIONS:
            spec = f"synth:{cond},scenes={scenes}"
            ds = registry.build_dataset(spec, "test", 96, 320, with_sources=False,
                                        num_samples=args.images, seed=0)
            protocol = dataset_protocol(spec, "test")
            rows[f"{scenes} {cond}"] = {name: evaluate(fn, ds, protocol, progress=False).to_dict()["mean"]["abs_rel"]
                                        for name, fn in methods.items()}
            r = rows[f"{scenes} {cond}"]
            print(f"{scenes:6s} {cond:10s} model {r['model']:.3f}  constant {r['constant map']:.3f}  "
                  f"dcp {r['dark-channel prior']:.3f}", flush=True)
    lines = ["| scenes | condition | " + " | ".join(methods) + " |", "|---|---|" + "---|" * len(methods)]
    for key, r in rows.items():
        scenes, cond = key.split()
        lines.append(f"| {scenes} | {cond} | " + " | ".join(f"{r[m]:.3f}" for m in methods) + " |")
    table = "\n".join(lines)
    print(table)
    beats = all(r["model"] < r["constant map"] for r in rows.values())
    print("beats the constant map everywhere" if beats else "does NOT beat the constant map everywhere")
    name = "model_card" if args.checkpoint == DEFAULT_MODEL else f"model_card_{Path(args.checkpoint).name}"
    write_results(name, {"checkpoint": args.checkpoint, "images": args.images, "abs_rel": rows,
                         "beats_constant_everywhere": beats, "table": table,
                         "command": "python bench/model_card.py" + (
                             "" if args.checkpoint == DEFAULT_MODEL else f" --checkpoint {args.checkpoint}")})
    return 0


if __name__ == "__main__":
    sys.exit(main())
