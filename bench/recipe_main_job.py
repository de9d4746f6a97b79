"""The training recipe at the main job's budget: constant LR against cosine with warm-up, both
with the EMA of the weights saved (train.ema_decay=0.995, train.select=ema), lite from the shipped
day start, 600 steps at 320x96, on night and on fog; the default is picked from val.

    python bench/recipe_main_job.py                     # -> runs/recipe-main-job, bench/results/recipe_main_job.json
    python bench/recipe_main_job.py --start PRETRAIN_DIR  # another start (e.g. an fp32 pretrain folder)

Two runs at a time, one torch thread each (the pair of a condition shares its rendered samples
through the render cache). Resumable: a run whose folder holds metrics.json is read, not trained
again. Every record names the code it was trained with (metrics.json's run record).
"""
from __future__ import annotations

import argparse
import csv
import json
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(Path(__file__).resolve().parent))

from common import write_results  # noqa: E402

SCHEDULES = {"constant": ["train.schedule=constant"],
             "cosine": ["train.schedule=cosine", "train.warmup_steps=50", "train.lr_final_ratio=0.1"]}
RECIPE = ["train.ema_decay=0.995", "train.select=ema", "train.val_every=100"]


def command(cond: str, schedule: str, seed: int, start: str, out: Path) -> list[str]:
    return [sys.executable, "-m", "physdepth", "train", "--out", str(out), "--seed", str(seed),
            "--threads", "1", "--no-progress", "--data", f"synth:{cond}", f"train.start={start}",
            *RECIPE, *SCHEDULES[schedule]]


def curve(run: Path) -> list[dict[str, float]]:
    """(step, val abs_rel of the EMA, of the trained weights) of every validation."""
    with open(run / "logs" / "metrics.csv", newline="") as f:
        return [{"step": int(r["step"]), "val_abs_rel": float(r["val/abs_rel"]),
                 "val_abs_rel_raw": float(r["val/abs_rel_raw"]) if r.get("val/abs_rel_raw") else None}
                for r in csv.DictReader(f) if r.get("val/abs_rel")]


def record(run: Path) -> dict[str, Any]:
    m = json.loads((run / "metrics.json").read_text())
    rec = m.get("run", {})
    return {"test_abs_rel": m["mean"]["abs_rel"], "test_ratio_median": m["ratio_stats"]["median"],
            "val_abs_rel": (m.get("selected") or {}).get("val_abs_rel"), "selected": m.get("selected"),
            "start": m.get("start"), "curve": curve(run), "train_s": (rec.get("wall_s") or {}).get("train"),
            "threads": rec.get("threads"), "code": rec.get("git"), "versions": rec.get("versions")}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--runs", type=Path, default=ROOT / "runs" / "recipe-main-job")
    p.add_argument("--conditions", default="night,fog")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--start", default="lite-day-synth", help="train.start of every run")
    p.add_argument("--note", default="", help="a remark stored with the record")
    args = p.parse_args(argv)
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]))
    results: dict[str, dict[str, Any]] = {}
    args.runs.mkdir(parents=True, exist_ok=True)
    for cond in args.conditions.split(","):
        pending = []
        for schedule in SCHEDULES:
            run = args.runs / f"{cond}-{schedule}-s{args.seed}"
            if not (run / "metrics.json").is_file():
                log = open(args.runs / f"{run.name}.log", "w")   # closed once its run has ended
                pending.append((log, subprocess.Popen(command(cond, schedule, args.seed, args.start, run),
                                                      cwd=ROOT, env=env, stdout=log, stderr=subprocess.STDOUT)))
        for log, proc in pending:
            rc = proc.wait()
            log.close()
            if rc != 0:
                raise SystemExit(f"a {cond} run failed (rc {rc}); see {log.name}")
        for schedule in SCHEDULES:
            results[f"{cond} {schedule}"] = record(args.runs / f"{cond}-{schedule}-s{args.seed}")
    lines = ["| condition | schedule | val abs_rel (EMA, selected) | test abs_rel | median-scaling ratio |",
             "|---|---|---|---|---|"]
    for key, r in results.items():
        cond, schedule = key.split()
        lines.append(f"| {cond} | {schedule} | {r['val_abs_rel']:.3f} | {r['test_abs_rel']:.3f} | "
                     f"{r['test_ratio_median']:.3f} |")
    table = "\n".join(lines)
    print(table)
    write_results("recipe_main_job", {"command": "python bench/recipe_main_job.py", "seed": args.seed,
                                      "start": args.start, "recipe": RECIPE, "schedules": SCHEDULES,
                                      "runs": results, "table": table, "note": args.note})
    return 0


if __name__ == "__main__":
    sys.exit(main())
