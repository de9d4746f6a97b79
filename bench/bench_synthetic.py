"""Rendering speed of the synthetic world: training samples (3 frames each) per second on one core.

    python bench/bench_synthetic.py [--samples 6] [--sizes 96x320 192x640] [--conditions ...]

Prints a table and writes bench/results/synthetic.json. Times are CPU process time (so a busy
machine inflates them less than wall time); both are reported.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # this checkout's physdepth, not an installed copy
from physdepth.training.reproducibility import cpu_model  # noqa: E402
from physdepth.data.synth.dataset import CONDITION_NAMES, SyntheticDataset  # noqa: E402


def bench(condition: str, height: int, width: int, samples: int) -> dict:
    """Render `samples` training samples; return per-sample CPU and wall milliseconds."""
    ds = SyntheticDataset(condition, split="train", num_samples=samples + 1, height=height, width=width)
    ds[samples]                                  # warm-up (imports, caches)
    c0, w0 = time.process_time(), time.perf_counter()
    for i in range(samples):
        ds[i]
    cpu = (time.process_time() - c0) / samples
    wall = (time.perf_counter() - w0) / samples
    return {"condition": condition, "height": height, "width": width, "samples": samples,
            "ms_per_sample_cpu": 1000 * cpu, "ms_per_sample_wall": 1000 * wall,
            "samples_per_s_per_core": 1.0 / cpu, "frames_per_s_per_core": 3.0 / cpu}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=6)
    ap.add_argument("--sizes", nargs="+", default=["96x320", "192x640"])
    ap.add_argument("--conditions", nargs="+", default=list(CONDITION_NAMES))
    ap.add_argument("--out", default="bench/results/synthetic.json")
    args = ap.parse_args()
    torch.set_num_threads(1)
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    rows = []
    print(f"{'condition':<11} {'size':>8} {'ms/sample':>10} {'samples/s':>10} {'frames/s':>9}  (1 core, CPU time)")
    for size in args.sizes:
        h, w = (int(v) for v in size.split("x"))
        for cond in args.conditions:
            r = bench(cond, h, w, args.samples)
            rows.append(r)
            print(f"{cond:<11} {size:>8} {r['ms_per_sample_cpu']:>10.1f} {r['samples_per_s_per_core']:>10.2f} "
                  f"{r['frames_per_s_per_core']:>9.1f}")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"machine": cpu_model(),
                               "cpu_count": os.cpu_count(), "results": rows}, indent=1))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
