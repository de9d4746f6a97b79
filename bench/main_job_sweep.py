"""Variants of the main job (`physdepth train` at its budget) at one seed, to find a recipe that
fixes its range compression (issue 26, item 5): each variant is the job as it was before the
sweep (BASE: 600 steps, LR 2e-4, unmasked) plus config overrides, scored on the val split (what picks) and on the test split (what is
reported).

    python bench/main_job_sweep.py                         # every variant -> runs/main-sweep/NAME
    python bench/main_job_sweep.py --variants smooth1e-4,rgb
    python bench/main_job_sweep.py --quick                 # seconds a variant: checks the script

Two runs at a time, one torch thread each (a seed's pairs share their rendered samples through
the render cache, and the thread count is part of the result: compare only runs of one count).
Every variant at one seed sees the same data, the same batches and the same initial draws of
the modules it shares with the default (common random numbers), so a single seed compares
them; the 600-step main job's seed sd is 0.007 (bench/results/main_job_seeds_600.json).

Resumable: a variant whose folder holds metrics.json is read, not trained again. Writes
bench/results/main_job_sweep.json: per variant its overrides, val and test abs_rel, the
median-scaling ratio, the scale probe (GT/pred by depth band, |t|/distance; 12 val clips at
night) and the code it was trained with.
"""
from __future__ import annotations

import argparse
import json
import sys
import tempfile
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(Path(__file__).resolve().parent))

from common import write_results  # noqa: E402  (also puts the checkout on sys.path)
from main_job_seeds import run_seed  # noqa: E402

from physdepth.training.reproducibility import git_state  # noqa: E402

# The job every variant starts from: the main job's defaults when the sweep ran (600 steps, LR
# 2e-4, out-of-view samples unmasked). Pinned, so that a rerun trains what the record holds after
# the defaults moved to the sweep's winner.
BASE = ["train.max_steps=600", "train.lr=2e-4", "loss.mask_out_of_view=false"]
# name -> the overrides on top of BASE. Each aims at the near road, which the
# default predicts 1.5-1.8x too far (bench/results/main_job_probe_canyon.json).
VARIANTS: dict[str, list[str]] = {
    "default": [],
    "smooth1e-4": ["loss.smoothness=1e-4"],
    "rgb": ["loss.photometric_channels=RGB"],
    "mask-oov": ["loss.mask_out_of_view=true"],
    "lr4e-4": ["train.lr=4e-4"],
    "lr8e-4": ["train.lr=8e-4"],
    "lr4e-4+mask-oov": ["train.lr=4e-4", "loss.mask_out_of_view=true"],
    "steps1000": ["train.max_steps=1000"],
    "velocity0.2": ["loss.velocity=0.2"],
    "steps1000+lr4e-4": ["train.max_steps=1000", "train.lr=4e-4"],
    "steps1000+lr4e-4+mask-oov": ["train.max_steps=1000", "train.lr=4e-4", "loss.mask_out_of_view=true"],
    # At night the near road's identity error (0.072 at 0-5 m, GT pose) is close to its error at
    # 1.5x the true depth (0.071): a road predicted too far is masked out and gets no signal.
    "automask-off": ["loss.automask=false"],
    # Beyond 1.5x its true depth the near road's error is flat (GT pose: 0.071 0.079 0.081 0.080 at
    # 1.5 2 3 5x): no gradient back. Coarse scales taken at their own size see a wider basin.
    "photo-scale": ["loss.photometric_resolution=scale"],
    "photo-scale+mask-oov": ["loss.photometric_resolution=scale", "loss.mask_out_of_view=true"],
}


def train(name: str, seed: int, runs: Path, quick: bool) -> Path:
    """Train one variant unless its metrics.json exists (main_job_seeds.run_seed: an interrupted
    run is resumed); its folder."""
    base = [o for o in BASE if not (quick and o.startswith("train.max_steps="))]   # quick: its own steps
    run_seed(seed, runs / name, 1, quick, overrides=[*base, *VARIANTS[name]])
    return runs / name


def probe_run(run: Path, clips: int) -> dict[str, Any]:
    """bench/scale_probe.py on the run's model at night on the canyon (val clips): GT/pred by
    depth band, |t|/distance and the photometric loss's optimum scale."""
    import torch

    from scale_probe import open_model, probe
    torch.set_num_threads(1)
    return probe(open_model(str(run)), "night", "canyon", clips, with_pose=True)


def record(name: str, run: Path, clips: int) -> dict[str, Any]:
    m = json.loads((run / "metrics.json").read_text())
    rec = m["run"]
    return {"overrides": VARIANTS[name], "val_abs_rel": (m.get("selected") or {}).get("val_abs_rel"),
            "selected": m.get("selected"), "test_abs_rel": m["mean"]["abs_rel"],
            "test_a1": m["mean"]["a1"], "test_ratio_median": m["ratio_stats"]["median"],
            "probe": probe_run(run, clips), "train_s": (rec.get("wall_s") or {}).get("train"),
            "threads": rec.get("threads"), "code": rec.get("git"), "probe_code": git_state(), "run": run.name}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--variants", default=",".join(VARIANTS), help="comma-separated names of VARIANTS")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--runs", type=Path, help="runs folder (default runs/main-sweep)")
    p.add_argument("--parallel", type=int, default=2, help="trainings at a time (default 2)")
    p.add_argument("--quick", action="store_true", help="tiny budget: checks the script, writes no record")
    args = p.parse_args(argv)
    names = [n.strip() for n in args.variants.split(",") if n.strip()]
    unknown = [n for n in names if n not in VARIANTS]
    if unknown:
        p.error(f"--variants: unknown {', '.join(unknown)}; known: {', '.join(VARIANTS)}")
    runs = args.runs or (Path(tempfile.gettempdir()) / "physdepth-sweep-quick" if args.quick
                         else ROOT / "runs" / "main-sweep")
    with ThreadPoolExecutor(max(1, args.parallel)) as pool:
        folders = dict(zip(names, pool.map(lambda n: train(n, args.seed, runs, args.quick), names)))
    rows = {n: record(n, f, 2 if args.quick else 12) for n, f in folders.items()}
    print(f"\n| variant | val abs_rel | test abs_rel | ratio | |t|/distance | GT/pred 0-5 / 5-10 / 10-20 / 20-40 / 40-80 m |")
    print("|---|---|---|---|---|---|")
    for n, r in rows.items():
        bands = " / ".join("–" if b["gt_over_pred"] is None else f"{b['gt_over_pred']:.2f}"
                           for b in r["probe"]["ratio_by_depth"].values())
        print(f"| {n} | {r['val_abs_rel']:.3f} | {r['test_abs_rel']:.3f} | {r['test_ratio_median']:.3f} | "
              f"{r['probe']['translation_over_distance']:.2f} | {bands} |")
    if args.quick:
        return 0
    old = {}
    path = ROOT / "bench" / "results" / "main_job_sweep.json"
    if path.is_file():  # variants run in earlier calls stay in the record
        old = json.loads(path.read_text()).get("variants", {})
    payload = {"command": "python bench/main_job_sweep.py --variants ...", "base": BASE, "seed": args.seed,
               "runs": str(runs), "variants": {**old, **rows}}
    out = write_results("main_job_sweep", payload, {runs.resolve(): runs.resolve().name})
    print(f"\nraw: {out.relative_to(ROOT)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
