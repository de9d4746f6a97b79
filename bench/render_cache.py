"""Render cache: a training sample rendered (cold cache: render + write) against read back (warm).

    python bench/render_cache.py [--samples 24] [--height 96 --width 320] [--condition night]
    python bench/render_cache.py --main-job 100     # + 100 steps of `physdepth train`, cold / warm

The main job's samples (3 frames at 96x320, synthetic night, seed 0) in a temporary cache
folder: the renders without a cache, the same samples rendered into the cache (cold) and read
back by a new dataset instance (warm), interleaved round by round (bench/common.py's rule) so
the load of a shared machine hits every variant alike. Reports CPU process time and wall time
per sample (median of the rounds), the file size, and the 1-minute load average before and
after (a busy machine inflates wall times; the ratio is what matters). Writes
bench/results/render_cache.json.

``--main-job N`` also times N training steps of the main job (the default config, through
physdepth.training.module.fit) twice on one fresh cache folder: cold (every sample rendered and written)
then warm (every sample read back), from the first step's start to the last step's end (the
final validation excluded). Only meaningful on a quiet machine: the load average is recorded.
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout without install

from bench.common import RESULTS, machine  # noqa: E402
from physdepth.data.synth.cache import usage, world_version  # noqa: E402
from physdepth.training.reproducibility import git_state  # noqa: E402
from physdepth.data.synth.dataset import SyntheticDataset  # noqa: E402


def _time(fn) -> tuple[float, float]:
    c0, w0 = time.process_time(), time.perf_counter()
    fn()
    return time.process_time() - c0, time.perf_counter() - w0


def time_main_job(steps: int, cache_dir: str, run_dir: Path) -> dict:
    """Wall seconds of ``steps`` training steps of the default config with ``data.cache_dir``."""
    import lightning as L

    import physdepth.training.module as T
    from physdepth.config import Config, apply_overrides

    stamps: list[float] = []

    class Clock(L.Callback):
        def on_train_batch_start(self, trainer, module, batch, batch_idx):
            if not stamps:
                stamps.append(time.perf_counter())

        def on_train_batch_end(self, trainer, module, outputs, batch, batch_idx):
            stamps.append(time.perf_counter())

    real = T.make_trainer

    def with_clock(*a, **k):
        trainer = real(*a, **k)
        trainer.callbacks.append(Clock())
        return trainer
    T.make_trainer = with_clock
    try:
        cfg = apply_overrides(Config(), [f"train.max_steps={steps}", f"data.cache_dir={cache_dir}"])
        load = os.getloadavg()[0]
        T.fit(cfg, run_dir, progress=False)
    finally:
        T.make_trainer = real
    gaps = [b - a for a, b in zip(stamps, stamps[1:])]
    return {"steps": len(gaps), "wall_s": stamps[-1] - stamps[0],
            "median_step_s": statistics.median(gaps), "load_avg_1min_before": load,
            "load_avg_1min_after": os.getloadavg()[0]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=24, help="samples (rounds) per variant")
    ap.add_argument("--height", type=int, default=96)
    ap.add_argument("--width", type=int, default=320)
    ap.add_argument("--condition", default="night")
    ap.add_argument("--out", default=str(RESULTS / "render_cache.json"))
    ap.add_argument("--main-job", type=int, default=0, metavar="STEPS",
                    help="also time STEPS steps of the main job, cache cold then warm")
    args = ap.parse_args()
    load_before = os.getloadavg()
    kw = dict(condition=args.condition, split="train", num_samples=args.samples + 1,
              height=args.height, width=args.width, seed=0)
    with tempfile.TemporaryDirectory(prefix="physdepth-render-cache-") as tmp:
        plain = SyntheticDataset(**kw)
        cold = SyntheticDataset(**kw, cache_dir=tmp)
        plain[args.samples]                        # warm-up: imports, first-call costs
        times: dict[str, list[tuple[float, float]]] = {"render": [], "cold": [], "warm": []}
        # Round i renders sample i without a cache, renders + stores it (cold) and reads it back
        # through a new instance (warm, as a later run would); the order rotates each round
        # (cold always before warm: the sample must be in the cache to be read).
        orders = (("render", "cold", "warm"), ("cold", "warm", "render"), ("cold", "render", "warm"))
        for i in range(args.samples):
            warm = SyntheticDataset(**kw, cache_dir=tmp)
            fns = {"render": lambda i=i: plain[i], "cold": lambda i=i: cold[i],
                   "warm": lambda i=i, warm=warm: warm[i]}
            for name in orders[i % len(orders)]:
                times[name].append(_time(fns[name]))
        info = usage(tmp)
    load_after = os.getloadavg()

    def summary(name: str) -> dict:
        cpu, wall = zip(*times[name])
        return {"n": len(cpu), "ms_cpu_median": 1000 * statistics.median(cpu),
                "ms_wall_median": 1000 * statistics.median(wall)}
    result = {
        "what": "one training sample (3 frames) of the main job: rendered / rendered + cached "
                "(cold) / read from the cache (warm)",
        "size": f"{args.width}x{args.height}", "condition": args.condition,
        "world": world_version(), "bytes_per_sample": info["bytes"] / max(1, info["files"]),
        "render": summary("render"), "cold": summary("cold"), "warm": summary("warm"),
        "load_avg_1min": {"before": load_before[0], "after": load_after[0]},
        "machine": machine(),
        "code": git_state(),
    }
    result["speedup_wall"] = result["render"]["ms_wall_median"] / result["warm"]["ms_wall_median"]
    result["speedup_cpu"] = (result["render"]["ms_cpu_median"]
                             / max(1e-6, result["warm"]["ms_cpu_median"]))
    if args.main_job:
        with tempfile.TemporaryDirectory(prefix="physdepth-main-job-") as tmp:
            cache = str(Path(tmp) / "cache")
            result["main_job"] = {name: time_main_job(args.main_job, cache, Path(tmp) / name)
                                  for name in ("cold", "warm")}
        for name, r in result["main_job"].items():
            print(f"main job, cache {name}: {r['steps']} steps in {r['wall_s']:.1f} s "
                  f"(median step {r['median_step_s']:.2f} s; load {r['load_avg_1min_before']:.2f})")
    print(f"{'variant':8s} {'ms cpu':>9s} {'ms wall':>9s}")
    for name in ("render", "cold", "warm"):
        r = result[name]
        print(f"{name:8s} {r['ms_cpu_median']:9.2f} {r['ms_wall_median']:9.2f}")
    print(f"{result['bytes_per_sample'] / 1e3:.0f} kB a sample; warm read {result['speedup_wall']:.0f}x "
          f"faster (wall) than a render; load {load_before[0]:.2f} -> {load_after[0]:.2f}")
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(result, indent=2) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
