"""The deciding experiment's main rows at 192x640 for 5000 steps on one GPU.

    python bench/gpu_decide.py --results $OUT            # CUDA: 4 rows at once on the card
    python bench/gpu_decide.py --smoke                    # CPU, 64x208, 3 steps: checks the script works
    [--steps 5000] [--jobs 4] [--rows night:physics:base,...] [--pretrained DIR]

Rows (default): base and PhysDepth (detached) on night and on fog, seed 0, from the day-pretrained
start (runs/pretrain-start from scripts/restore_pretrained_start.py, the CPU rows' start; carry it to the device), run `--jobs` at a time on the one card, each
with 16 / jobs CPU threads and 3 loader workers, in --out (runs/gpu_decide). Every finished run's
result is written to --results the moment it ends, so a call cut short by its time limit returns
the rows it finished, and the same command resumes. The data are rendered on the machine in parallel (60 x 12 frames a condition at
640x192 are about 150 MB each, over the 64 MiB that travels with the tree). The summary
(card, per-row test metrics and transfer, wall times) goes to RESULTS/gpu_decide.json and the
markdown tables to RESULTS/report.md (with --smoke: bench/results/gpu_decide_smoke.json).

The pretrained start is not in the tracked tree (it lives in the git history): restore it with
scripts/restore_pretrained_start.py and carry runs/pretrain-start to the device (the tree and
the carried paths must stay under the 64 MiB that travels); see BENCHMARKS.md, "GPU".
"""
from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import torch

from common import RESULTS, machine, write_results

from physdepth.experiments.ablation import Budget, RunsFailed, format_report, run_ablation, select
from physdepth.files.atomic import write_json_atomic

DEFAULT_ROWS = ("night:physics:base,night:physics:PhysDepth (detached),"
                "fog:physics:base,fog:physics:PhysDepth (detached)")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--smoke", action="store_true", help="CPU, tiny size and budget: check the script runs")
    parser.add_argument("--out", default="runs/gpu_decide", help="working folder (resumable)")
    parser.add_argument("--results", default=str(RESULTS / "gpu_decide"),
                        help="where each finished row's result, the summary and the report go")
    parser.add_argument("--rows", default=DEFAULT_ROWS, help="row keys, as `physdepth ablate --rows`")
    parser.add_argument("--steps", type=int, default=5000)
    parser.add_argument("--jobs", type=int, default=4, help="trainings sharing the card at once")
    parser.add_argument("--pretrained", default=str(RESULTS.parent.parent / "runs" / "pretrain-start"), help="a `physdepth pretrain` folder")
    args = parser.parse_args()
    cores = os.cpu_count() or 1
    if args.smoke:
        budget = Budget(steps=3, height=64, width=208, batch_size=2, sequences=3, frames=4, eval_images=2,
                        study_images=2, pretrained=args.pretrained, render_workers=min(cores, 3))
        jobs, threads = 1, 1
    else:
        if not torch.cuda.is_available():
            raise SystemExit("gpu_decide.py: no CUDA device (use --smoke to check it on CPU)")
        jobs = max(1, args.jobs)
        threads = max(1, cores // jobs)
        budget = Budget(steps=args.steps, height=192, width=640, pretrained=args.pretrained,
                        val_every=max(1, args.steps // 5), accelerator="gpu", workers=3,
                        render_workers=cores, record=args.results)
        Path(args.results).mkdir(parents=True, exist_ok=True)
    rows = select(args.rows)
    card = torch.cuda.get_device_name(0) if torch.cuda.is_available() and not args.smoke else "cpu (smoke)"
    print(f"machine: {machine()}  card: {card}; {len(rows)} rows, {budget.steps} steps at "
          f"{budget.width}x{budget.height}, {jobs} at a time", flush=True)
    start = time.perf_counter()
    try:
        results, failed = run_ablation(args.out, rows, budget, jobs=jobs, threads=threads), None
    except RunsFailed as err:          # keep what finished; name what did not at the end
        results, failed = err.results, err
    wall = time.perf_counter() - start
    saved = json.loads((Path(args.out) / "ablation.json").read_text())
    report = format_report(results, budget, saved["constant"])
    print(report)
    summary = dict(card=card, budget=budget.__dict__, jobs=jobs, threads=threads, wall_s=round(wall, 1),
                   constant=saved["constant"], dcp=saved["dcp"],
                   results=[{k: r[k] for k in ("row", "seed", "train_seconds", "val", "test", "transfer", "d_r",
                                                "d_r_transfer", "curve") if k in r} for r in results])
    if args.smoke:
        print(f"wrote {write_results('gpu_decide_smoke', summary)} in {wall:.0f} s")
    else:
        write_json_atomic(Path(args.results) / "gpu_decide.json", summary)
        (Path(args.results) / "report.md").write_text(report)
        print(f"wrote {Path(args.results) / 'gpu_decide.json'} in {wall:.0f} s")
    if failed is not None:
        raise SystemExit(f"gpu_decide.py: {failed}")


if __name__ == "__main__":
    main()
