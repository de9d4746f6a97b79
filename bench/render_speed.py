"""Rendering speed of every synthetic scene type: training samples (3 frames) per second per core.

    python bench/render_speed.py [--samples 12] [--height 96 --width 320] [--conditions night day fog night-rain]

Round i renders training sample i of every scene type (in a rotating order, so the load of a
shared machine hits every type alike; bench/common.py's rule) on one thread. Samples differ
(each is another scene), so the table gives the throughput, samples per second on one core from
the mean CPU time (the goal: at least 5 at 96x320, so one DataLoader worker keeps training fed),
the median, and each type's time relative to the canyon's in the same rounds (what a loaded
machine changes least). CPU time is what a busy machine inflates least, but it still inflates
it: the 1-minute load average before and after is recorded, and a record taken under load (more
than half the cores busy) says so. Writes bench/results/render_speed.json with the code version
(git commit) and the world's version. About a minute at the defaults.
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout without install

from bench.common import RESULTS, machine  # noqa: E402
from physdepth.data.synth.cache import world_version  # noqa: E402
from physdepth.data.synth.dataset import SyntheticDataset  # noqa: E402
from physdepth.data.synth.scenes import SCENE_TYPES  # noqa: E402
from physdepth.training.reproducibility import git_state  # noqa: E402

GOAL = 5.0          # samples / s / core at 96x320 (issue 28)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=12, help="rounds (samples per scene type and condition)")
    ap.add_argument("--height", type=int, default=96)
    ap.add_argument("--width", type=int, default=320)
    ap.add_argument("--conditions", nargs="+", default=["night", "day", "fog", "night-rain"])
    ap.add_argument("--out", default=str(RESULTS / "render_speed.json"))
    args = ap.parse_args()
    import torch
    torch.set_num_threads(1)
    load_before = os.getloadavg()
    rows = []
    print(f"{'scene':<13} {'condition':<11} {'ms mean':>8} {'ms median':>10} {'samples/s':>10} {'vs canyon':>10}"
          f"   ({args.width}x{args.height}, 1 core, CPU time, {args.samples} samples)")
    for cond in args.conditions:
        sets = {s: SyntheticDataset(cond, split="train", num_samples=args.samples + 1, height=args.height,
                                    width=args.width, scenes=s) for s in SCENE_TYPES}
        for ds in sets.values():
            ds[args.samples]                          # warm-up: imports, first-call costs
        cpu: dict[str, list[float]] = {s: [] for s in SCENE_TYPES}
        wall: dict[str, list[float]] = {s: [] for s in SCENE_TYPES}
        for i in range(args.samples):
            k = i % len(SCENE_TYPES)
            for s in SCENE_TYPES[k:] + SCENE_TYPES[:k]:
                c0, w0 = time.process_time(), time.perf_counter()
                sets[s][i]
                cpu[s].append(time.process_time() - c0)
                wall[s].append(time.perf_counter() - w0)
        canyon = statistics.fmean(cpu["canyon"])
        for s in SCENE_TYPES:
            mean, median = 1000 * statistics.fmean(cpu[s]), 1000 * statistics.median(cpu[s])
            rows.append({"scene": s, "condition": cond, "samples": args.samples, "ms_cpu_mean": mean,
                         "ms_cpu_median": median, "ms_wall_mean": 1000 * statistics.fmean(wall[s]),
                         "samples_per_s_per_core": 1000 / mean, "vs_canyon": mean / (1000 * canyon)})
            print(f"{s:<13} {cond:<11} {mean:>8.1f} {median:>10.1f} {1000 / mean:>10.2f} {mean / (1000 * canyon):>9.2f}x")
    load_after = os.getloadavg()
    cores = os.cpu_count() or 1
    worst = min(r["samples_per_s_per_core"] for r in rows)
    loaded = max(load_before[0], load_after[0]) > 0.5 * cores
    print(f"slowest: {worst:.2f} samples/s (goal {GOAL}); load average {load_before[0]:.2f} -> "
          f"{load_after[0]:.2f} on {cores} cores" + (" (a loaded machine: these times are inflated)" if loaded else ""))
    record = {"what": "training samples (3 frames) per scene type and condition, rendered on one thread; "
                      "samples_per_s_per_core from the mean CPU time",
              "size": f"{args.width}x{args.height}", "world": world_version(), "git": git_state(),
              "machine": machine(), "load_avg_before": list(load_before), "load_avg_after": list(load_after),
              "loaded": loaded, "goal_samples_per_s": GOAL, "slowest_samples_per_s": worst, "results": rows}
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(record, indent=1) + "\n")
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
