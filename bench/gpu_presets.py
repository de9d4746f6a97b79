"""GPU throughput of the paper presets in bf16 autocast: training step and inference.

    python bench/gpu_presets.py                 # CUDA: batch 8 at 192x640, all presets (< 5 min on an H100)
    python bench/gpu_presets.py --smoke         # CPU, 64x96, batch 2, 1+1 steps: checks the script works
    [--presets tiny vitb32 ...] [--steps 10] [--warmup 3] [--batch 8]

Training step = depth forward + pose (two sources) + full compute_losses + backward + Adam, under
bf16 autocast (losses run in fp32: objective._full). Inference = depth forward under
inference_mode + bf16 autocast. Random weights and a synthetic random batch (throughput does not
depend on them). Writes bench/results/gpu_presets.json (gpu_presets_smoke.json with --smoke).
"""
from __future__ import annotations

import argparse
import math
import time

import torch

from common import machine, table, timed, write_results

from physdepth.config import Config, apply_preset
from physdepth.losses.objective import compute_losses
from physdepth.models.build import build_model

PRESETS = ("tiny", "vitb32", "vitb16", "convnext-t", "midas")


def random_batch(batch: int, height: int, width: int, device: str) -> dict:
    """A batch shaped like the sample dict: target, two sources, K, distances."""
    fx = 0.58 * width
    K = torch.tensor([[fx, 0, width / 2], [0, 1.92 * 0.58 * height, height / 2], [0, 0, 1]])
    return {"image": torch.rand(batch, 3, height, width, device=device),
            "sources": torch.rand(batch, 2, 3, height, width, device=device),
            "K": K.expand(batch, 3, 3).contiguous().to(device),
            "distance": torch.full((batch, 2), 1.0, device=device),
            "depth": torch.zeros(batch, 1, height, width, device=device),
            "has_depth": torch.zeros(batch, dtype=torch.bool, device=device)}


def bench_preset(preset: str, batch: dict, device: str, steps: int, warmup: int) -> dict:
    cfg = apply_preset(Config(), preset)
    model = build_model(cfg).to(device).train()
    opt = torch.optim.Adam(model.parameters(), lr=1e-4)
    amp = torch.autocast(device_type="cuda" if device == "cuda" else "cpu", dtype=torch.bfloat16)

    def train_step():
        with amp:
            out = model(batch["image"])
            aa, tr = model.pose(batch["image"], batch["sources"])
        loss = compute_losses(batch, out, aa, tr, cfg.loss, min_depth=cfg.model.min_depth,
                              max_depth=cfg.model.max_depth)["loss"]
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        return loss

    def infer():
        with torch.inference_mode(), amp:
            return model(batch["image"]).depth

    for _ in range(warmup):
        train_step()
    train = sorted(timed(train_step) for _ in range(steps))
    loss = float(train_step().detach())
    model.eval()
    for _ in range(warmup):
        infer()
    inf = sorted(timed(infer) for _ in range(steps))
    b = batch["image"].shape[0]
    row = {"preset": preset, "params_M": sum(p.numel() for p in model.parameters()) / 1e6,
           "train_step_ms": 1e3 * train[len(train) // 2], "train_img_per_s": b / train[len(train) // 2],
           "infer_ms": 1e3 * inf[len(inf) // 2], "infer_img_per_s": b / inf[len(inf) // 2],
           "loss_finite": math.isfinite(loss)}
    if device == "cuda":
        row["peak_mem_GB"] = torch.cuda.max_memory_allocated() / 1e9
        torch.cuda.reset_peak_memory_stats()
    del model, opt
    if device == "cuda":
        torch.cuda.empty_cache()
    return row


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--smoke", action="store_true", help="CPU, tiny size: check the script runs")
    parser.add_argument("--presets", nargs="+", default=list(PRESETS), choices=PRESETS)
    parser.add_argument("--steps", type=int, default=10)
    parser.add_argument("--warmup", type=int, default=3)
    parser.add_argument("--batch", type=int, default=8)
    args = parser.parse_args()
    if args.smoke:
        device, (h, w), b, steps, warmup = "cpu", (64, 96), 2, 1, 1
        torch.set_num_threads(1)
    else:
        if not torch.cuda.is_available():
            raise SystemExit("gpu_presets.py: no CUDA device (use --smoke to check it on CPU)")
        device, (h, w), b, steps, warmup = "cuda", (192, 640), args.batch, args.steps, args.warmup
        torch.backends.cudnn.benchmark = True
        torch.backends.cuda.matmul.allow_tf32 = True
    print(f"machine: {machine()}  device {device}, batch {b} at {h}x{w}, bf16 autocast, "
          f"{warmup} warm-up + {steps} timed steps, medians")
    start = time.perf_counter()
    batch = random_batch(b, h, w, device)
    rows = []
    for preset in args.presets:
        rows.append(bench_preset(preset, batch, device, steps, warmup))
        print(f"  {preset}: {rows[-1]['train_step_ms']:.0f} ms/step, "
              f"{rows[-1]['infer_img_per_s']:.1f} img/s inference", flush=True)
    cols = ["preset", "params_M", "train_step_ms", "train_img_per_s", "infer_ms", "infer_img_per_s"]
    if device == "cuda":
        cols.append("peak_mem_GB")
    print(table(rows, cols, f"Paper presets, bf16, batch {b}, {h}x{w} ({device})"))
    wall = time.perf_counter() - start
    name = "gpu_presets_smoke" if args.smoke else "gpu_presets"
    print(f"wrote {write_results(name, dict(device=device, batch=b, height=h, width=w, rows=rows, wall_s=wall))} in {wall:.0f} s")


if __name__ == "__main__":
    main()
