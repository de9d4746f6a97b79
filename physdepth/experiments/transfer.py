"""Transfer between scene types: models trained on one scene type (or the mix) at the
experiment's budget, scored on every scene type under every condition, beside a constant map
and the training-free dark-channel prior.

A model that learnt depth rather than its world's layout scores below the constant map on
scene types it never saw. Training data are the ablation's (``prepare_data``: 60 clips of 12
frames, render seed 1000, the budget's scene types); the scoring sets are rendered apart
(seed 2000, 6 clips of 10 frames, one scene type and condition each), so no scored street was
trained on. Every finished run is written as it ends (and to the record folder), so an
interrupted study resumes where it stopped.
"""
from __future__ import annotations

import os
import sys
from concurrent.futures import ThreadPoolExecutor
from dataclasses import replace
from pathlib import Path
from typing import Any

from physdepth.data.synth.dataset import write_synthetic
from physdepth.data.synth.scenes import SCENE_TYPES, parse_scenes
from physdepth.experiments.ablation import (BASE, PHYSDEPTH, Budget, Row, _row_dir, _score,
                                            constant_reference, dcp_reference, prepare_data, run_row)
from physdepth.files.atomic import write_json_atomic
from physdepth.runtime import load as runtime_load

# The two rows at the default: the base model alone and PhysDepth as `physdepth train` builds it.
TRANSFER_ROWS: tuple[tuple[str, list[str]], ...] = (("base", BASE), ("PhysDepth", PHYSDEPTH))
SCORE_CONDITIONS = ("day", "night", "fog", "rain")
SCORE_SEED = 2000          # the scoring sets' render seed (training data: 1000)
SCORE_CLIPS, SCORE_FRAMES = 6, 10   # 6 clips x 8 frames with both neighbours = 48 test images


def score_root(out: Path, scene: str, condition: str, budget: Budget) -> Path:
    """The test folder of one scene type under one condition (rendered once)."""
    root = out / "data" / f"score-{scene}-{condition}-{budget.width}x{budget.height}"
    if not (root / "test.txt").is_file():
        write_synthetic(root, condition=condition, sequences=SCORE_CLIPS, frames=SCORE_FRAMES,
                        width=budget.width, height=budget.height, seed=SCORE_SEED, splits=("test",),
                        progress=False, scenes=scene)
    return root


def cell(scene: str, condition: str) -> str:
    """A table cell's key: scene type and condition scored."""
    return f"{scene} {condition}"


def run_transfer(out: str | Path, budget: Budget, train_scenes: tuple[str, ...] = ("canyon", "mix"),
                 conditions: tuple[str, ...] = ("night",), jobs: int = 2, threads: int = 1,
                 log=print) -> dict[str, Any]:
    """Train base and PhysDepth on each of ``train_scenes`` under each training condition
    (``jobs`` at a time, ``threads`` each), score each on every scene type x SCORE_CONDITIONS;
    returns {"budget", "references": {"constant", "dcp"}, "results": [...]} (also written to
    ``out``/transfer.json)."""
    import torch

    torch.set_num_threads(threads)      # the scoring here, beside the trainings' subprocesses
    out = Path(out)
    cells = {cell(s, c): score_root(out, s, c, budget) for c in SCORE_CONDITIONS for s in SCENE_TYPES}
    log(f"transfer: {len(cells)} scoring sets of {SCORE_CLIPS * (SCORE_FRAMES - 2)} images ready")
    tasks = [(scenes, cond, label, ov) for cond in conditions for scenes in train_scenes
             for label, ov in TRANSFER_ROWS]
    # Rendered before the trainings start: two rows on one folder must not both write it.
    roots = {(scenes, cond): prepare_data(out, cond, replace(budget, scenes=scenes))
             for cond in conditions for scenes in train_scenes}

    def one(task: tuple[str, str, str, list[str]]) -> dict[str, Any]:
        scenes, cond, label, ov = task
        b = replace(budget, scenes=scenes)
        row = Row("transfer", label, tuple(ov), cond)
        run_dir = _row_dir(out, row, b.seeds[0], scenes)
        result = run_row(row, b.seeds[0], roots[scenes, cond], run_dir, b, threads)
        if "scene_transfer" not in result:
            predictor = runtime_load.load(run_dir)
            result["scene_transfer"] = {k: _score(predictor, root, "test", b) for k, root in cells.items()}
            write_json_atomic(run_dir / "result.json", result)
            if b.record:
                write_json_atomic(Path(b.record) / f"{run_dir.name}.json", result)
        log(f"  done {label} trained on {scenes} {cond}: "
            + ", ".join(f"{k} {v['abs_rel']:.3f}" for k, v in result["scene_transfer"].items()
                        if k.endswith(f" {cond}")))
        sys.stdout.flush()
        return result

    log(f"transfer: {len(tasks)} trainings of {budget.steps} steps at {budget.width}x{budget.height}, "
        f"{jobs} at a time with {threads} thread(s) each -> {out}")
    with ThreadPoolExecutor(max_workers=jobs) as pool:
        results = list(pool.map(one, tasks))
    references = {"constant": {k: constant_reference(r, budget) for k, r in cells.items()},
                  "dcp": {k: dcp_reference(r, budget) for k, r in cells.items()}}
    summary = {"budget": budget.__dict__, "score_seed": SCORE_SEED, "references": references,
               "results": results}
    write_json_atomic(out / "transfer.json", summary)
    return summary


def format_transfer(summary: dict[str, Any], metric: str = "abs_rel") -> str:
    """Markdown: one table per scored condition, a row per trained model (its seeds' mean) and
    the references, a column per scene type; a model's own training scene types are marked *."""
    results, refs = summary["results"], summary["references"]
    groups: dict[tuple[str, str, str], list[dict]] = {}
    for r in results:                    # in the order given: one row per model, seeds pooled
        groups.setdefault((r["label"], r["scenes"], r["condition"]), []).append(r)
    lines: list[str] = []
    for cond in SCORE_CONDITIONS:
        lines += [f"**Scored in {cond}** (test {metric}, the mean over seeds; lower is better; "
                  "* = a scene type it was trained on)", "",
                  "| model | trained on | seeds | " + " | ".join(SCENE_TYPES) + " |",
                  "|---|---|---|" + "---:|" * len(SCENE_TYPES)]
        for (label, scenes, trained_in), runs in groups.items():
            trained = set(parse_scenes(scenes))
            vals = [f"{sum(r['scene_transfer'][cell(s, cond)][metric] for r in runs) / len(runs):.3f}"
                    f"{'*' if s in trained else ''}" for s in SCENE_TYPES]
            lines.append(f"| {label} | {scenes}, {trained_in} | {len(runs)} | " + " | ".join(vals) + " |")
        for name, key in (("constant map", "constant"), ("dark-channel prior", "dcp")):
            vals = [f"{refs[key][cell(s, cond)][metric]:.3f}" for s in SCENE_TYPES]
            lines.append(f"| {name} | (no training) | – | " + " | ".join(vals) + " |")
        lines.append("")
    return "\n".join(lines)


def _portable(budget: dict[str, Any]) -> dict[str, Any]:
    """The budget as a committed record holds it: no paths of this machine (the start is named
    by whether there was one; the runs' records carry its checksums in their configs)."""
    kept = {k: v for k, v in budget.items() if k not in ("record", "pretrained", "scenes")}
    return {**kept, "pretrained": bool(budget.get("pretrained"))}


def main(argv: list[str] | None = None) -> int:
    """`python -m physdepth.experiments.transfer`: run (or resume) the study and print its tables."""
    import argparse

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", default="runs/transfer")
    p.add_argument("--pretrained", help="a `physdepth pretrain` folder every row starts from")
    p.add_argument("--steps", type=int, default=1000)
    p.add_argument("--val-every", type=int, default=100)
    p.add_argument("--train-scenes", default="canyon,mix", help="comma list of scene sets to train on")
    p.add_argument("--conditions", default="night", help="comma list of training conditions")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--jobs", type=int, default=2)
    p.add_argument("--threads", type=int, default=max(1, (os.cpu_count() or 2) // 2))
    p.add_argument("--record", help="folder where each finished run's result is also written")
    p.add_argument("--report", help="also write the markdown tables to this file")
    args = p.parse_args(argv)
    budget = Budget(steps=args.steps, seeds=(args.seed,), pretrained=args.pretrained,
                    val_every=args.val_every, record=args.record)
    summary = run_transfer(args.out, budget, tuple(args.train_scenes.split(",")),
                           tuple(args.conditions.split(",")), jobs=args.jobs, threads=args.threads)
    text = format_transfer(summary)
    print(text)
    if args.report:
        Path(args.report).write_text(text)
    if args.record:
        write_json_atomic(Path(args.record) / "references.json",
                          {"score_seed": SCORE_SEED, "budget": _portable(summary["budget"]),
                           **summary["references"]})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
