"""Diagnostic of the first training steps: does the depth learn, or escape to its ceiling?

Trains the default model outside Lightning (same data, model and losses, Adam, 208×64, batch 4)
and prints every 10 steps: the median depth of 16 val maps against the truth, the correlation
of log depths, the median-scaled abs_rel, the share of pixels the auto-mask drops, and the mean
direction of the predicted translations (truth: straight ahead, (0, 0, ±1)).

    python bench/pose_start_probe.py --seed 1 --init-forward 0     # the old zero start
    python bench/pose_start_probe.py --seed 1                       # the default forward start

BENCHMARKS.md ("Training recipe") has what it showed.
"""
from __future__ import annotations

import argparse
import json
import time

import numpy as np
import torch

from common import RESULTS, set_threads  # noqa: F401  (also puts the checkout on sys.path)
from physdepth.config import Config, apply_overrides, apply_preset
from physdepth.data.registry import build_dataset
from physdepth.losses.objective import compute_losses
from physdepth.models.build import build_model


def val_scores(model: torch.nn.Module, batch: dict) -> dict[str, float]:
    """Median depth, log-depth correlation and median-scaled abs_rel on a fixed val batch."""
    model.eval()
    with torch.no_grad():
        pred = model(batch["image"]).depth
    model.train()
    gt = batch["depth"]
    if pred.shape[-2:] != gt.shape[-2:]:
        pred = torch.nn.functional.interpolate(pred, size=gt.shape[-2:], mode="bilinear")
    valid = (gt > 1e-3) & (gt < 80)
    corr = torch.corrcoef(torch.stack([pred[valid].log(), gt[valid].log()]))[0, 1]
    abs_rel = []
    for p, g, m in zip(pred, gt, valid):
        p, g = p[m], g[m]
        abs_rel.append(float(((p * g.median() / p.median() - g).abs() / g).mean()))
    return {"median": float(pred[valid].median()), "gt_median": float(gt[valid].median()),
            "log_corr": float(corr), "abs_rel": float(np.mean(abs_rel))}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=120)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--condition", default="night")
    ap.add_argument("--init-forward", type=float, default=None,
                    help="model.pose_init_forward (metres; 0 = the identity start)")
    ap.add_argument("overrides", nargs="*", help="config overrides, section.key=value")
    args = ap.parse_args()
    set_threads(1)
    extra = [] if args.init_forward is None else [f"model.pose_init_forward={args.init_forward}"]
    cfg = apply_overrides(apply_preset(Config(), "tiny"),
                          [f"train.seed={args.seed}", f"data.spec=synth:{args.condition}",
                           "data.height=64", "data.width=208", *extra, *args.overrides])
    torch.manual_seed(args.seed)
    model = build_model(cfg)
    d = cfg.data
    train = build_dataset(d.spec, "train", d.height, d.width, with_sources=True,
                          num_samples=d.train_samples, seed=args.seed)
    val = build_dataset(d.spec, "val", d.height, d.width, with_sources=False, num_samples=16,
                        seed=args.seed)
    val_batch = torch.utils.data.default_collate([val[i] for i in range(16)])
    opt = torch.optim.Adam(model.parameters(), lr=cfg.train.lr)
    order = torch.Generator().manual_seed(args.seed)
    rows, t0 = [], time.time()
    for step in range(args.steps + 1):
        idx = torch.randint(len(train), (d.batch_size,), generator=order).tolist()
        batch = torch.utils.data.default_collate([train[i] for i in idx])
        out = model(batch["image"])
        axisangle, translation = model.pose(batch["image"], batch["sources"])
        res = compute_losses(batch, out, axisangle, translation, cfg.loss,
                             min_depth=cfg.model.min_depth, max_depth=cfg.model.max_depth)
        if step % 10 == 0:
            t = translation.detach()
            direction = (t / t.norm(dim=-1, keepdim=True).clamp(min=1e-6)).mean(0)
            row = {"step": step, **val_scores(model, val_batch),
                   "automask_dropped": float(res["terms"].get("automask_fraction", 0.0)),
                   "t_norm": float(t.norm(dim=-1).mean()),
                   "t_dir_later": [round(x, 3) for x in direction[-1].tolist()]}
            rows.append(row)
            print(f"step {step:4d}  median {row['median']:6.2f} m (true {row['gt_median']:5.2f})  "
                  f"log-corr {row['log_corr']:+.3f}  abs_rel {row['abs_rel']:.3f}  "
                  f"masked {row['automask_dropped']:.2f}  |t| {row['t_norm']:.2f} m  "
                  f"dir {row['t_dir_later']}  ({time.time() - t0:.0f} s)", flush=True)
        opt.zero_grad()
        res["loss"].backward()
        opt.step()
    name = f"pose_start_probe-{args.condition}-s{args.seed}-f{cfg.model.pose_init_forward:g}.json"
    RESULTS.mkdir(parents=True, exist_ok=True)
    (RESULTS / name).write_text(json.dumps({"args": vars(args), "rows": rows}, indent=1))


if __name__ == "__main__":
    main()
