"""Where the seed noise of a paired comparison lives: the recipe table's runs scored on every
image of their condition's test split, and (row − base) per test sequence and seed.

    python bench/noise_by_sequence.py --runs runs/recipe     # -> bench/results/noise_by_sequence.json

The experiment scores its first 48 test images (`Budget.eval_images`): 4.8 of the split's 12
sequences of consecutive frames. If the seed-to-seed spread of a paired difference came from
what each model happens to get right on a few scenes, it would shrink with more test scenes;
if it is a shift of the whole map, the same on every sequence, it would not. This tells which:
per pair, the difference on the first 48 images and on all of them, its spread across the
sequences of one seed (small: a global shift), and the spread across seeds.

Reads `<runs>/runs/<record name>/model.safetensors` of every record in bench/results/recipe/
whose run folder is there (the records themselves hold no weights); the data folders are the
ablation's own (`<runs>/data/<condition>-208x64`).
"""
from __future__ import annotations

import argparse
import json
import statistics
import sys
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent
sys.path.insert(0, str(ROOT))

from common import set_threads, write_results  # noqa: E402

from physdepth.experiments.ablation import Budget, score_split  # noqa: E402
from physdepth.training.reproducibility import git_state  # noqa: E402
from physdepth.runtime import load as runtime_load  # noqa: E402

RECORDS = ROOT / "results" / "recipe"


def per_image(run: Path, data_root: Path, budget: Budget) -> list[tuple[str, float]]:
    """(image name, abs_rel) of the run's saved model on every test image, as the experiment
    scores them (median scaling, synthetic z-depth)."""
    result = score_split(runtime_load.load(run), data_root, "test", budget)
    return [(r["name"], r["abs_rel"]) for r in result.per_image]


def by_sequence(images: list[tuple[str, float]]) -> dict[str, float]:
    """Mean abs_rel per sequence (the image name's folder, e.g. seq048/000001 → seq048)."""
    groups: dict[str, list[float]] = {}
    for name, value in images:
        groups.setdefault(name.split("/")[0], []).append(value)
    return {seq: statistics.fmean(v) for seq, v in sorted(groups.items())}


def pair_summary(row: list[tuple[str, float]], base: list[tuple[str, float]], first: int) -> dict[str, Any]:
    """(row − base) on the first ``first`` images, on all, and per sequence."""
    assert [n for n, _ in row] == [n for n, _ in base], "the two runs were scored on different images"
    mean = lambda xs: statistics.fmean(v for _, v in xs)  # noqa: E731
    seq_row, seq_base = by_sequence(row), by_sequence(base)
    per_seq = {s: seq_row[s] - seq_base[s] for s in seq_row}
    return {"diff_first": mean(row[:first]) - mean(base[:first]), "diff_all": mean(row) - mean(base),
            "images": len(row), "sequences": len(per_seq), "per_sequence": per_seq,
            "sd_across_sequences": statistics.stdev(per_seq.values()) if len(per_seq) > 1 else None}


def build(runs: Path) -> dict[str, Any]:
    budget = Budget()
    scores: dict[tuple[str, str, int], list[tuple[str, float]]] = {}
    for path in sorted(RECORDS.glob("*.json")):
        rec, run = json.loads(path.read_text()), runs / "runs" / path.stem   # a record is named after its run
        if not (run / "model.safetensors").is_file():
            print(f"skipped {path.stem}: no {run / 'model.safetensors'}", flush=True)
            continue
        data_root = runs / "data" / f"{rec['condition']}-{budget.width}x{budget.height}"
        images = per_image(run, data_root, budget)
        first = statistics.fmean(v for _, v in images[:budget.eval_images])
        if abs(first - rec["test"]["abs_rel"]) > 1e-5:      # not the model the record scored
            raise SystemExit(f"{run}: first {budget.eval_images} test images score {first:.5f}, "
                             f"its record {rec['test']['abs_rel']:.5f}")
        scores[(rec["condition"], rec["label"], rec["seed"])] = images
        print(f"scored {path.stem}", flush=True)
    pairs = []
    for (cond, label, seed), images in sorted(scores.items()):
        if label.startswith("base "):
            continue
        recipe = label.split(" ", 1)[1]
        base = scores.get((cond, f"base {recipe}", seed))
        if base is not None:
            pairs.append({"condition": cond, "recipe": recipe, "seed": seed,
                          **pair_summary(images, base, budget.eval_images)})
    summary = []
    for cond, recipe in sorted({(p["condition"], p["recipe"]) for p in pairs}):
        group = [p for p in pairs if (p["condition"], p["recipe"]) == (cond, recipe)]
        spread = lambda key: statistics.stdev(p[key] for p in group) if len(group) > 1 else None  # noqa: E731
        summary.append({"condition": cond, "recipe": recipe, "seeds": [p["seed"] for p in group],
                        "sd_across_seeds_first": spread("diff_first"), "sd_across_seeds_all": spread("diff_all"),
                        "mean_sd_across_sequences": statistics.fmean(p["sd_across_sequences"] for p in group)})
    return {"eval_images": budget.eval_images, "pairs": pairs, "summary": summary,
            "records": "bench/results/recipe/ (each names the code it was trained with)",
            "scored_with": git_state()}


def markdown(result: dict[str, Any]) -> str:
    f = lambda v: "–" if v is None else f"{v:.3f}"  # noqa: E731
    lines = ["| trained on | recipe | seed | PhysDepth − base, first 48 | all test images | sd across the sequences |",
             "|---|---|---|---|---|---|"]
    for p in result["pairs"]:
        lines.append(f"| {p['condition']} | {p['recipe']} | {p['seed']} | {p['diff_first']:+.3f} | "
                     f"{p['diff_all']:+.3f} ({p['images']}) | {f(p['sd_across_sequences'])} ({p['sequences']}) |")
    lines += ["", "| trained on | recipe | seeds | sd across seeds, first 48 | all images | mean sd across sequences |",
              "|---|---|---|---|---|---|"]
    for s in result["summary"]:
        lines.append(f"| {s['condition']} | {s['recipe']} | {len(s['seeds'])} | {f(s['sd_across_seeds_first'])} | "
                     f"{f(s['sd_across_seeds_all'])} | {f(s['mean_sd_across_sequences'])} |")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=Path, required=True, help="the ablation's --out folder of the recipe table")
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    set_threads(args.threads)
    result = build(args.runs.resolve())
    write_results("noise_by_sequence", result, {args.runs.resolve(): "RUNS"})
    print(markdown(result))


if __name__ == "__main__":
    main()
