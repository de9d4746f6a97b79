"""Achieved GFLOP/s of inference vs a measured fp32 GEMM peak, and where the time goes.

    python bench/bench_flops.py [--threads 1] [--repeats 3]

FLOPs are counted with torch.utils.flop_counter.FlopCounterMode (convolutions, matmuls,
attention; elementwise ops count 0, so achieved GFLOP/s is a lower bound of the work done).
The peak is the best of repeated torch.mm at 2048^2 and 4096^2 with the same threads. The latency
breakdown by op family comes from torch.profiler (self CPU time). Writes bench/results/flops.json.
"""
from __future__ import annotations

import argparse
import time
from collections import defaultdict

import torch
from torch.utils.flop_counter import FlopCounterMode

from common import inference_models, interleaved, machine, set_threads, table, verdict, write_results


# Op-name fragments → family, checked in order (first match wins).
FAMILIES = (
    ("attention", ("attention", "sdpa", "softmax", "flash")),
    ("conv", ("conv", "mkldnn_convolution")),
    ("matmul", ("mm", "matmul", "linear", "addmm", "bmm", "baddbmm")),
    ("norm", ("norm", "batch_norm", "layer_norm", "group_norm")),
    ("interpolation / resampling", ("upsample", "interpolate", "grid_sampler", "_upsample",
                                    "adaptive_avg_pool", "avg_pool", "max_pool")),
    ("memory / layout", ("copy", "cat", "pad", "contiguous", "clone", "permute", "transpose",
                         "reshape", "view", "slice", "index", "select", "expand", "empty",
                         "fill", "zero", "to", "stack", "split", "chunk", "narrow", "unfold",
                         "replication", "reflection", "as_strided", "flip")),
    ("elementwise", ("add", "mul", "div", "sub", "gelu", "relu", "elu", "sigmoid", "exp", "log",
                     "clamp", "pow", "sqrt", "rsqrt", "tanh", "mean", "sum", "where", "neg",
                     "abs", "max", "min", "erf", "silu", "hardtanh", "reciprocal", "softplus")),
)


def family(op: str) -> str:
    name = op.lower().removeprefix("aten::")
    for fam, keys in FAMILIES:
        if any(k in name for k in keys):
            return fam
    return "other"


def count_flops(model: torch.nn.Module, x: torch.Tensor) -> int:
    with torch.inference_mode(), FlopCounterMode(display=False) as counter:
        model(x)
    return counter.get_total_flops()


def gemm_peak(repeats: int = 5) -> dict[str, float]:
    """Best fp32 GFLOP/s of torch.mm at 2048^2 and 4096^2 (2·n^3 FLOPs per product)."""
    out = {}
    for n in (2048, 4096):
        a, b = torch.randn(n, n), torch.randn(n, n)
        torch.mm(a, b)
        best = min(_time(lambda: torch.mm(a, b)) for _ in range(repeats if n == 2048 else 2))
        out[f"mm_{n}"] = 2 * n ** 3 / best / 1e9
    return out


def _time(fn) -> float:
    start = time.perf_counter()
    fn()
    return time.perf_counter() - start


def breakdown(model: torch.nn.Module, x: torch.Tensor) -> dict[str, float]:
    """Share of self CPU time per op family over one profiled forward (after a warm-up)."""
    from torch.profiler import ProfilerActivity, profile
    with torch.inference_mode():
        model(x)
        with profile(activities=[ProfilerActivity.CPU]) as prof:
            model(x)
    times: dict[str, float] = defaultdict(float)
    for evt in prof.key_averages():
        times[family(evt.key)] += evt.self_cpu_time_total
    total = sum(times.values()) or 1.0
    return {k: v / total for k, v in sorted(times.items(), key=lambda kv: -kv[1])}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    threads = set_threads(args.threads)
    print(f"machine: {machine()}  (torch threads {threads}, {args.repeats} interleaved rounds)")
    start = time.perf_counter()
    peak = gemm_peak()
    peak_gflops = max(peak.values())
    models = inference_models()
    rows = []
    for b in (1, 8):
        x = torch.rand(b, 3, 192, 640)
        flops = {n: count_flops(m, x) for n, m in models.items()}

        def call(m):
            def run():
                with torch.inference_mode():
                    return m(x).depth
            return run
        stats = interleaved({n: call(m) for n, m in models.items()},
                            args.repeats if b == 1 else max(2, args.repeats - 1), warmup=1)
        for n, s in stats.items():
            achieved = flops[n] / s["median_s"] / 1e9
            rows.append({"model": n, "batch": b, "GFLOPs": flops[n] / 1e9,
                         "median_ms": 1e3 * s["median_s"], "GFLOP/s": achieved,
                         "of_peak": achieved / peak_gflops})
    x1 = torch.rand(1, 3, 192, 640)
    shares = {n: breakdown(m, x1) for n, m in models.items()}
    families = sorted({f for s in shares.values() for f in s})
    share_rows = [{"family": f, **{n: f"{100 * shares[n].get(f, 0):.1f} %" for n in models}}
                  for f in families]
    tiny = next(r for r in rows if r["model"] == "tiny" and r["batch"] == 1)
    targets = [{"target": "tiny inference >= 50 % of GEMM peak (192x640, B=1)",
                "value": f"{100 * tiny['of_peak']:.0f} %", "verdict": verdict(tiny["of_peak"], 0.5, False)}]
    print(f"fp32 GEMM peak ({threads} thread(s)): "
          + ", ".join(f"{k} {v:.1f} GFLOP/s" for k, v in peak.items()))
    print(table(rows, ["model", "batch", "GFLOPs", "median_ms", "GFLOP/s", "of_peak"],
                "Achieved GFLOP/s at 192x640"))
    print()
    print(table(share_rows, ["family", *models], "Self CPU time by op family (192x640, B=1)"))
    print()
    print(table(targets, ["target", "value", "verdict"], "Targets"))
    wall = time.perf_counter() - start
    print(f"wrote {write_results('flops', dict(threads=threads, gemm_peak_gflops=peak, rows=rows, time_share=shares, targets=targets, wall_s=wall))} in {wall:.0f} s")


if __name__ == "__main__":
    main()
