"""The main job (`physdepth train` at its default budget) over several seeds, as a fresh machine
runs it, and the README table of what it gets.

    python bench/main_job_seeds.py                  # seeds 0, 1, 2 -> runs/main-seeds/seed{N}
    python bench/main_job_seeds.py --quick          # a few seconds a seed: checks the script only

Resumable: a seed whose run folder already holds metrics.json is not trained again; one with
checkpoints but no metrics.json (an interrupted run) continues with `--resume`, which reaches the
weights an uninterrupted run reaches. Seeds run one after another, each with the whole machine.

Threads: by default every run gets torch's default thread count (one per core), as on a fresh
machine, also when this shell sets OMP_NUM_THREADS / MKL_NUM_THREADS (they are dropped for the
runs); `--threads N` fixes it. The count changes the numbers (float sums are added in another
order), so it is part of the result; each run's metrics.json records it.

Note that `--seed` also picks the synthetic world's scenes (train, val and test): the spread over
seeds includes the test split's sampling, as for any user who changes the seed.

Writes bench/results/main_job_seeds.json (per seed: test metrics and the run record; over seeds:
mean and sample std, ddof = 1) and prints the markdown table. --quick leaves the checkout alone:
its runs and JSON go to a temporary folder (physdepth-main-seeds-quick).
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from collections.abc import Sequence
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(Path(__file__).resolve().parent))

from common import write_results  # noqa: E402  (also puts the checkout on sys.path)

from physdepth.experiments.seeds import mean_std  # noqa: E402

METRICS = ("abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3")
# What --quick trains: the same command at a budget of seconds (checks the script, not the model).
QUICK = ["--max-steps", "3", "--height", "32", "--width", "96", "--batch-size", "2",
         "data.train_samples=8", "data.val_samples=2", "data.test_samples=2",
         "train.predictions_to_write=0", "data.num_workers=0"]
# The record fields every seed must share for the spread to be a spread over seeds only.
SHARED = ("threads", "num_workers", "deterministic", "versions", "platform")


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seeds", default="0,1,2", help="comma-separated seeds (default 0,1,2)")
    p.add_argument("--out", type=Path, help="runs folder (default runs/main-seeds; --quick: a temporary folder)")
    p.add_argument("--threads", type=int, default=0,
                   help="torch threads per run (default 0: torch's default, as on a fresh machine)")
    p.add_argument("--data", help="the runs' --data (default: physdepth train's, synth:night)")
    p.add_argument("--score-on", metavar="SPEC",
                   help="also score every run on this data's test split, drawn as the run's own "
                        "(its seed, size and test_samples): e.g. synth:night for runs trained on "
                        "synth:night,scenes=mix, to compare them with the canyon's main job")
    p.add_argument("--name", default="main_job_seeds",
                   help="the record's name: bench/results/NAME.json (default main_job_seeds)")
    p.add_argument("--quick", action="store_true",
                   help="tiny budget (seconds a seed): checks the script; its temporary folder is "
                        "resumed like the real one (delete it to train again)")
    args = p.parse_args(argv)
    try:
        args.seeds = [int(s) for s in args.seeds.split(",") if s.strip()]
    except ValueError:
        p.error(f"--seeds {args.seeds!r}: expected comma-separated integers, e.g. 0,1,2")
    if not args.seeds or len(set(args.seeds)) != len(args.seeds):
        p.error("--seeds: give distinct seeds, e.g. 0,1,2")
    if args.threads < 0:
        p.error("--threads: 0 (torch's default) or a positive count")
    quick_dir = Path(tempfile.gettempdir()) / "physdepth-main-seeds-quick"
    args.out = args.out or (quick_dir if args.quick else ROOT / "runs/main-seeds")
    return args


def train_command(seed: int, run_dir: Path, threads: int, quick: bool, resume: bool,
                  data: str | None = None, overrides: Sequence[str] = (),
                  entry: Sequence[str] = ("-m", "physdepth")) -> list[str]:
    """The `physdepth train` command line of one seed (the default budget unless quick), with
    config ``overrides`` last; ``entry``: what the interpreter runs, the CLI by default (a
    bench may give ``("-c", code)`` that changes something and then starts the CLI)."""
    cmd = [sys.executable, *entry, "train", "--seed", str(seed), "--out", str(run_dir),
           "--no-progress", *(["--data", data] if data else [])]
    if threads:
        cmd += ["--threads", str(threads)]
    if resume:
        cmd.append("--resume")
    return cmd + (QUICK if quick else []) + list(overrides)


def run_seed(seed: int, run_dir: Path, threads: int, quick: bool, data: str | None = None,
             overrides: Sequence[str] = (), entry: Sequence[str] = ("-m", "physdepth")) -> dict[str, Any]:
    """Train and evaluate one seed unless its metrics.json exists; returns that metrics.json."""
    metrics = run_dir / "metrics.json"
    if metrics.is_file():
        print(f"seed {seed}: {metrics} exists, skipped")
        return json.loads(metrics.read_text())
    ckpts = run_dir / "checkpoints"
    resume = (ckpts / "last.ckpt").is_file()
    cmd = train_command(seed, run_dir, threads, quick, resume, data, overrides, entry)
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]))
    if not threads:  # a fresh machine's shell sets neither: torch then takes one thread per core
        env.pop("OMP_NUM_THREADS", None)
        env.pop("MKL_NUM_THREADS", None)
    run_dir.mkdir(parents=True, exist_ok=True)
    log = run_dir / ("train-resumed.log" if resume else "train.log")
    print(f"seed {seed}: {' '.join(cmd[1:])}  (log: {log})", flush=True)
    start = time.monotonic()
    with open(log, "w") as f:
        rc = subprocess.run(cmd, cwd=ROOT, env=env, stdout=f, stderr=subprocess.STDOUT).returncode
    if rc != 0 or not metrics.is_file():
        tail = "".join(log.read_text().splitlines(keepends=True)[-15:])
        raise SystemExit(f"seed {seed}: physdepth train failed (rc {rc}), see {log}:\n{tail}")
    print(f"seed {seed}: done in {time.monotonic() - start:.0f} s", flush=True)
    return json.loads(metrics.read_text())


def score_on(run_dir: Path, metrics: dict[str, Any], spec: str) -> dict[str, Any]:
    """The run's test metrics on another dataset's test split, built as `physdepth train`
    builds its own (the run's seed, size and test_samples; train.py's evaluate_run)."""
    import torch

    from physdepth.data import registry
    from physdepth.evaluation.evaluate import dataset_protocol, evaluate
    from physdepth.runtime import load as runtime_load
    cfg = metrics["run"]["config"]
    torch.set_num_threads(max(1, metrics["run"].get("threads") or 1))
    dataset = registry.build_dataset(spec, "test", cfg["data"]["height"], cfg["data"]["width"],
                                     with_sources=False, num_samples=cfg["data"]["test_samples"],
                                     seed=cfg["train"]["seed"])
    protocol = dataset_protocol(spec, "test", default_max_depth=cfg["train"]["eval_max_depth"])
    result = evaluate(runtime_load.load(run_dir), dataset, protocol, batch_size=cfg["data"]["batch_size"],
                      progress=False).to_dict()
    return {"spec": spec, "mean": {k: result["mean"][k] for k in METRICS}, "ratio": result.get("ratio_stats"),
            "count": result["count"]}


def _mean_std(values: list[float]) -> dict[str, float | None]:
    """Mean and sample std (ddof = 1; None for one value)."""
    mean, std = mean_std(values)
    return {"mean": mean, "std": std, "n": len(values)}


def summarise(per_seed: dict[int, dict[str, Any]]) -> dict[str, Any]:
    """Per seed the test metrics, ratio and record; over seeds mean ± sample std (ddof = 1)."""
    rows, differing = {}, []
    for seed, m in per_seed.items():
        run = m.get("run") or {}
        rows[seed] = {"mean": {k: m["mean"][k] for k in METRICS}, "ratio": m.get("ratio_stats"),
                      "count": m["count"], "protocol": m["protocol"],
                      "record": {k: v for k, v in run.items() if k != "config"},
                      "config": run.get("config")}
    records = [r["record"] for r in rows.values()]
    for key in SHARED:
        if len({json.dumps(r.get(key), sort_keys=True) for r in records}) > 1:
            differing.append(key)
    over = {k: _mean_std([r["mean"][k] for r in rows.values()]) for k in METRICS}
    ratios = [r["ratio"]["median"] for r in rows.values() if r["ratio"]]
    if ratios:
        over["ratio_median"] = _mean_std(ratios)
    return {"seeds": sorted(per_seed), "per_seed": {str(s): r for s, r in rows.items()},
            "over_seeds": over, "record_differs": differing}


def _cell(k: str, v: float | None) -> str:
    """A metric as the README prints it (sq_rel, rmse: 2 decimals; the rest: 3)."""
    if v is None:
        return "–"
    return f"{v:.2f}" if k in ("sq_rel", "rmse") else f"{v:.3f}"


def markdown(summary: dict[str, Any]) -> str:
    """The README table: one row per seed, then the mean ± sample std (ddof = 1) over seeds."""
    lines = ["| seed | " + " | ".join(METRICS) + " | median-scaling ratio | train wall time |",
             "|---|" + "---|" * len(METRICS) + "---|---|"]
    for seed, r in summary["per_seed"].items():
        ratio = r["ratio"]
        ratio_cell = f"{ratio['median']:.3f} ± {ratio['std']:.3f}" if ratio else "–"
        wall = (r["record"].get("wall_s") or {}).get("train")
        wall_cell = "–" if not wall else f"{wall / 60:.0f} min" if wall >= 60 else f"{wall:.0f} s"
        if r["record"].get("resumed"):
            wall_cell += " (resumed part only)"
        cells = " | ".join(_cell(k, r["mean"][k]) for k in METRICS)
        lines.append(f"| {seed} | {cells} | {ratio_cell} | {wall_cell} |")
    over = summary["over_seeds"]
    cells = " | ".join(f"{_cell(k, over[k]['mean'])} ± {_cell(k, over[k]['std'])}" for k in METRICS)
    ratio = over.get("ratio_median")
    ratio_cell = f"{ratio['mean']:.3f} ± {_cell('ratio', ratio['std'])}" if ratio else "–"
    lines.append(f"| mean ± std ({len(summary['seeds'])} seeds) | {cells} | {ratio_cell} | |")
    return "\n".join(lines)


def budget_label(summary: dict[str, Any]) -> str:
    """The model column: preset, steps, size, batch and data of the runs (from their config)."""
    cfg = next(iter(summary["per_seed"].values()))["config"] or {}
    m, d, t = cfg.get("model", {}), cfg.get("data", {}), cfg.get("train", {})
    return (f"{m.get('preset')} ({m.get('encoder')}), {t.get('max_steps')} steps at "
            f"{d.get('width')}×{d.get('height')}, batch {d.get('batch_size')}, {d.get('spec')}")


def describe(summary: dict[str, Any]) -> str:
    """One paragraph of what the runs were determined by (from the first seed's record), and
    the ratio column's meaning."""
    rec = next(iter(summary["per_seed"].values()))["record"]
    v, p, git = rec.get("versions", {}), rec.get("platform", {}), rec.get("git") or {}
    text = (f"{rec.get('global_step')} steps; torch {v.get('torch')}, timm {v.get('timm')}, "
            f"lightning {v.get('lightning')}, numpy {v.get('numpy')}, python {v.get('python')}; "
            f"torch threads {rec.get('threads')}, DataLoader workers {rec.get('num_workers')}, "
            f"deterministic {rec.get('deterministic')}; {p.get('cpu_model')} ({p.get('cpu_capability')}, "
            f"{p.get('cpu_count')} cores); physdepth {v.get('physdepth')} at "
            f"{(git.get('commit') or 'unknown')[:10]}{' (dirty)' if git.get('dirty') else ''}.")
    if summary["record_differs"]:
        text += f" NOTE: the seeds differ in {', '.join(summary['record_differs'])}: not a pure seed spread."
    return text + (" Ratio: per seed the median ± std over test images (as `physdepth train` prints "
                   "it); last row: mean ± sample std of the seeds' medians.")


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    per_seed = {s: run_seed(s, args.out / f"seed{s}", args.threads, args.quick, args.data) for s in args.seeds}
    summary = summarise(per_seed)
    if args.score_on:
        scored = {str(s): score_on(args.out / f"seed{s}", m, args.score_on) for s, m in per_seed.items()}
        over = {k: _mean_std([r["mean"][k] for r in scored.values()]) for k in METRICS}
        ratios = [r["ratio"]["median"] for r in scored.values() if r["ratio"]]
        if ratios:
            over["ratio_median"] = _mean_std(ratios)
        summary["score_on"] = {"spec": args.score_on, "per_seed": scored, "over_seeds": over}
        print(f"scored on {args.score_on}: abs_rel {over['abs_rel']['mean']:.3f} ± "
              f"{_cell('abs_rel', over['abs_rel']['std'])}")
    command = "physdepth train --seed N" + (f" --data {args.data}" if args.data else "")
    payload = {"command": command + (" " + " ".join(QUICK) if args.quick else ""),
               "runs": str(args.out), "quick": args.quick, **summary}
    if args.quick:  # a check of the script, not a result: kept out of bench/results
        from physdepth.files.atomic import write_json_atomic
        path = write_json_atomic(args.out / f"{args.name}_quick.json", {"bench": args.name, **payload})
    else:
        # a runs folder outside the checkout is named by its last part, not by this machine's path
        path = write_results(args.name, payload, {args.out.resolve(): args.out.resolve().name})
    print()
    print(budget_label(summary) + (" (quick check, not a result)" if args.quick else "") + ":")
    print()
    print(markdown(summary))
    print()
    print(describe(summary))
    print(f"\nraw: {path.relative_to(ROOT) if path.is_relative_to(ROOT) else path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
