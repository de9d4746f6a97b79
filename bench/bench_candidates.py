"""Lean-model candidates for a faster default: latency, FLOPs and parameters of each, with and without the
PPM, beside today's tiny and the Monodepth2 ResNet-18 host, all in one interleaved run.

    python bench/bench_candidates.py [--threads 1] [--repeats 5] [--height 192 --width 640]
    python bench/bench_candidates.py --quick          # 64x192, 1 round: checks the script runs

Batch 1, eager fp32 under inference_mode, random weights (latency does not depend on them);
re-parameterisable encoders are folded first, as `physdepth.load` and `physdepth export` do.
Every candidate is a set of `model.*` overrides of the tiny preset: what `--set` /
`physdepth train model.KEY=VALUE` would give. Writes bench/results/candidates.json; the
accuracy side of the accuracy-vs-latency table comes from `physdepth ablate` records
(bench/accuracy_latency.py joins the two).
"""
from __future__ import annotations

import argparse

import torch
from torch.utils.flop_counter import FlopCounterMode

from common import interleaved, resnet18_host, set_threads, table, verdict, write_results

from physdepth.experiments.ablation import SPEED_CANDIDATES
from physdepth.models import create_model
from physdepth.models.reparam import fold_reparameterizable

HOST = "ResNet-18 (Monodepth2)"
CANDIDATES = SPEED_CANDIDATES      # name -> tiny-preset overrides; each also runs without the PPM


def depth_of(model: torch.nn.Module, x: torch.Tensor) -> torch.Tensor:
    out = model(x)
    return out if isinstance(out, torch.Tensor) else out.depth


def count(model: torch.nn.Module, x: torch.Tensor) -> tuple[float, float, float]:
    """GFLOPs of one forward, of which the PPM's, and parameters (M) without the pose net."""
    with torch.inference_mode(), FlopCounterMode(display=False) as counter:
        depth_of(model, x)
    per_module = counter.get_flop_counts()
    ppm = sum(v for k, c in per_module.items() if k.endswith(".ppm") for v in c.values())
    params = sum(p.numel() for n, p in model.named_parameters() if not n.startswith("pose_net"))
    return counter.get_total_flops() / 1e9, ppm / 1e9, params / 1e6


def build(names: list[str]) -> dict[str, torch.nn.Module]:
    models: dict[str, torch.nn.Module] = {}
    for name in names:
        for ppm in (True, False):
            label = name if ppm else f"{name} (no PPM)"
            models[label] = fold_reparameterizable(
                create_model("tiny", use_ppm=ppm, **CANDIDATES[name]).eval())
    host = resnet18_host()
    if host is not None:
        models[HOST] = host.eval()
    return models


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--height", type=int, default=192)
    parser.add_argument("--width", type=int, default=640)
    parser.add_argument("--only", nargs="*", default=None, help="candidate names (default: all)")
    parser.add_argument("--quick", action="store_true", help="64x192, 1 round, 2 candidates")
    args = parser.parse_args()
    if args.quick:
        args.height, args.width, args.repeats = 64, 192, 1
        args.only = args.only or ["tiny", "mobilenetv4_conv_small + dw + PPM half"]
    threads = set_threads(args.threads)
    torch.manual_seed(0)
    x = torch.rand(1, 3, args.height, args.width)
    models = build(args.only or list(CANDIDATES))
    counts = {name: count(m, x) for name, m in models.items()}
    times = interleaved({name: (lambda m=m: torch.inference_mode()(depth_of)(m, x))
                         for name, m in models.items()}, repeats=args.repeats, warmup=1)
    host_ms = times[HOST]["median_s"] * 1e3 if HOST in times else None
    rows = []
    for name, m in models.items():
        ms = times[name]["median_s"] * 1e3
        gflops, ppm_gflops, params = counts[name]
        row = {"model": name, "ms": ms, "vs host": ms / host_ms if host_ms else None,
               "GFLOPs": gflops, "PPM GFLOPs": ppm_gflops or None, "params M": params}
        base = f"{name} (no PPM)"
        if base in times:
            base_ms = times[base]["median_s"] * 1e3
            row["PPM overhead"] = ms / base_ms - 1
            row["PPM share"] = 1 - base_ms / ms
        rows.append(row)
    print(table(rows, ["model", "ms", "vs host", "PPM overhead", "PPM share", "GFLOPs",
                       "PPM GFLOPs", "params M"],
                f"Lean candidates, {args.height}x{args.width}, B=1, {threads} thread(s), "
                f"median of {args.repeats} interleaved rounds"))
    for row in rows:
        if row.get("vs host") is not None and "PPM share" in row:
            print(f"{row['model']}: ≤ 0.5× host {verdict(row['vs host'], 0.5)}, "
                  f"PPM share ≤ 25 % {verdict(row['PPM share'], 0.25)}, "
                  f"PPM overhead ≤ 25 % {verdict(row['PPM overhead'], 0.25)}")
    if not args.quick:
        path = write_results("candidates", {"threads": threads, "size": [args.height, args.width],
                                            "repeats": args.repeats, "candidates": CANDIDATES,
                                            "rows": rows, "timings": times})
        print(f"wrote {path}")


if __name__ == "__main__":
    main()
