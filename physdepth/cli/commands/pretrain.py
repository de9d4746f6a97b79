"""`physdepth pretrain`: the day-time start of the base network and the PPM, made here."""
from __future__ import annotations

import argparse
from physdepth.config import Config, DEFAULT_PRESET, apply_preset
from physdepth.files.atomic import check_output_dir
from physdepth.training import pretrain as pretraining
from physdepth.training.pretrain import PretrainBudget, pretrained_overrides


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of `physdepth pretrain`."""
    d = PretrainBudget()
    parser.add_argument("--out", required=True, help="output folder for the weight files")
    parser.add_argument("--preset", default=DEFAULT_PRESET,
                        help=f"model preset whose parts are trained (default {DEFAULT_PRESET}; "
                             "the deciding experiment's start is tiny's: --preset tiny)")
    parser.add_argument("--steps", type=int, default=d.steps, help=f"optimiser steps (default {d.steps})")
    parser.add_argument("--height", type=int, default=d.height, help=f"image height (default {d.height})")
    parser.add_argument("--width", type=int, default=d.width, help=f"image width (default {d.width})")
    parser.add_argument("--batch-size", type=int, default=d.batch_size, help=f"batch size (default {d.batch_size})")
    parser.add_argument("--lr", type=float, default=d.lr, help=f"peak learning rate, one-cycle (default {d.lr})")
    parser.add_argument("--seed", type=int, default=d.seed, help="initialisation seed (default 0)")
    parser.add_argument("--world-seed", type=int, default=d.world_seed,
                        help=f"street seed of the day world (default {d.world_seed}, disjoint from the ablation's)")
    parser.add_argument("--no-progress", action="store_true", help="hide the progress bar")


def run(args: argparse.Namespace) -> int:
    check_output_dir(args.out, "--out")
    cfg = apply_preset(Config(), args.preset)
    budget = PretrainBudget(steps=args.steps, height=args.height, width=args.width,
                            batch_size=args.batch_size, lr=args.lr, seed=args.seed,
                            world_seed=args.world_seed)
    summary = pretraining.pretrain(args.out, cfg.model, budget, progress=not args.no_progress)
    b, a = summary["day_val_abs_rel_before"], summary["day_val_abs_rel_after"]
    print(f"pretrained {args.steps} steps in {summary['wall_seconds']:.0f} s "
          f"({summary['cpu_seconds']:.0f} CPU s): day val abs_rel base {b['base']:.3f} → {a['base']:.3f}, "
          f"PPM (red) {b['ppm']:.3f} → {a['ppm']:.3f}")
    print("start a run from it with: " + " ".join(pretrained_overrides(args.out)))
    print(f"wrote {', '.join(summary['files'].values())} and pretrain.json to {args.out}/")
    return 0
