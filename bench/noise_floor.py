"""The noise floor of a comparison between ablation rows, and the seeds a row needs to resolve an
effect: paired differences (row − reference on the same seed) of test abs_rel, their sample sd
(ddof = 1), and a power table.

    python bench/noise_floor.py            # -> bench/results/noise_floor.json + markdown tables

Two sets of records:
- before: bench/results/decide/ (constant LR, the last step's weights, draws shared only by
  seed; the local f(R) default of the time, so PhysDepth (detached) had the +PPM row's depth
  network). Most of these records predate the `code` field; the table says how many lack it.
- after: bench/results/recipe/ (the recipe table: common random numbers, an EMA of the weights,
  constant LR, cosine with warm-up, and the main job's recipe: LR 4e-4, out-of-view masked),
  each record naming its code. The transfer study's canyon night rows (bench/results/transfer/)
  are the same trainings as the constant rows (the defaults: constant LR + EMA, the trunk f(R),
  detached) and score the same to 1e-8, so they are not counted twice.

The null pair (+PPM against PhysDepth with the local f(R), detached) is exact under common
random numbers: the two train to bit-identical depth networks (tests/test_null_pair.py), so its
paired sd is 0 by construction and needs no runs; before, its one pair per condition (seed 0)
is the only measure of what unrelated draws cost.

Power: pairs for a paired two-sided t-test at α = 0.05 with 80 % power, n = (z₀.₉₇₅ + z₀.₈)² σ²/δ²
+ z₀.₉₇₅²/2 rounded up (Guenther's correction of the normal formula, within one pair of the
exact noncentral-t answer for n ≥ 3), and the pairs for a 95 % interval of ±h: the smallest n
with t₀.₉₇₅(n − 1)·σ/√n ≤ h.
"""
from __future__ import annotations

import argparse
import json
import statistics
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent
RESULTS = ROOT / "results"
sys.path.insert(0, str(ROOT))

from common import write_results  # noqa: E402

from physdepth.experiments.ablation import RECIPES  # noqa: E402
from physdepth.experiments.seeds import pairs_for_interval, pairs_for_power  # noqa: E402

EFFECTS = (0.03, 0.05)
HALF_WIDTH = 0.03
GOAL_SD = 0.02


def _records(folder: Path) -> list[dict]:
    return [json.loads(p.read_text()) for p in sorted(folder.glob("*.json"))] if folder.is_dir() else []


def paired(records: list[dict], condition: str, row: str, reference: str, scratch: bool = False,
           table: str | None = None) -> list[dict]:
    """(seed, row − reference) of test abs_rel on the row's own condition, matched by seed."""
    def pick(label: str) -> dict[int, dict]:
        return {r["seed"]: r for r in records if r.get("condition") == condition and r.get("label") == label
                and r.get("scratch", False) == scratch and (table is None or r.get("table") == table)
                and r.get("scenes", "canyon") == "canyon"}
    rows, refs = pick(row), pick(reference)
    return [{"seed": s, "diff": rows[s]["test"]["abs_rel"] - refs[s]["test"]["abs_rel"],
             "code": [rows[s].get("code"), refs[s].get("code")]} for s in sorted(rows.keys() & refs.keys())]


def summarise(name: str, pairs: list[dict]) -> dict:
    diffs = [p["diff"] for p in pairs]
    sd = statistics.stdev(diffs) if len(diffs) > 1 else None
    out = {"comparison": name, "n": len(diffs), "diffs": diffs,
           "mean": statistics.fmean(diffs) if diffs else None, "sd": sd,
           "records_without_code": sum(not all(p["code"]) for p in pairs)}
    if sd is not None:
        out["pairs_for_power"] = {str(e): pairs_for_power(sd, e) for e in EFFECTS}
        out["pairs_for_interval"] = pairs_for_interval(sd, HALF_WIDTH)
    return out


COMPARISONS = {   # (label of the set, records folder, condition, row, reference, scratch, table)
    "before": [
        ("night: PhysDepth (detached) − base", "decide", "night", "PhysDepth (detached)", "base", False, None),
        ("fog: PhysDepth (detached) − base", "decide", "fog", "PhysDepth (detached)", "base", False, None),
        ("night, scratch: PhysDepth (detached) − base", "decide", "night",
         "PhysDepth (detached) (scratch)", "base (scratch)", True, None),
        ("night null pair: PhysDepth (detached) − +PPM", "decide", "night", "PhysDepth (detached)", "+PPM", False, None),
        ("fog null pair: PhysDepth (detached) − +PPM", "decide", "fog", "PhysDepth (detached)", "+PPM", False, None),
    ],
    "after": [
        (f"{cond}: PhysDepth − base, {schedule} + EMA", "recipe", cond, f"PhysDepth {schedule}",
         f"base {schedule}", False, "recipe")
        for cond in ("night", "fog") for schedule in RECIPES
    ],
}


def build() -> dict:
    sets = {}
    for which, comparisons in COMPARISONS.items():
        sets[which] = []
        for name, folder, cond, row, ref, scratch, table in comparisons:
            records = _records(RESULTS / folder)
            sets[which].append(summarise(name, paired(records, cond, row, ref, scratch, table)))
    return {"effects": list(EFFECTS), "half_width": HALF_WIDTH, "goal_sd": GOAL_SD, "sets": sets,
            "null_pair_after": "0 exactly: bit-identical depth networks (tests/test_null_pair.py)"}


def markdown(result: dict) -> str:
    head = ("| comparison | pairs | mean | paired sd | pairs for 0.03 | pairs for 0.05 | pairs for ±0.03 | "
            "records without code |\n|---|---|---|---|---|---|---|---|")
    lines = []
    for which, rows in result["sets"].items():
        lines += [f"**{which}**", "", head]
        for r in rows:
            if not r["n"]:
                lines.append(f"| {r['comparison']} | 0 | – | – | – | – | – | – |")
                continue
            sd = "–" if r["sd"] is None else f"{r['sd']:.3f}"
            pw = r.get("pairs_for_power", {})
            lines.append(f"| {r['comparison']} | {r['n']} | {r['mean']:+.3f} | {sd} | "
                         f"{pw.get('0.03', '–')} | {pw.get('0.05', '–')} | {r.get('pairs_for_interval', '–')} | "
                         f"{r['records_without_code']} |")
        lines.append("")
    lines.append(f"After, the null pair is {result['null_pair_after']}. Goal: paired sd ≤ {GOAL_SD}.")
    return "\n".join(lines)


def main() -> None:
    argparse.ArgumentParser(description=__doc__.splitlines()[0]).parse_args()
    result = build()
    write_results("noise_floor", result)
    print(markdown(result))


if __name__ == "__main__":
    main()
