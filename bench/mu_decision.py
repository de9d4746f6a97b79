"""μ fixed or learnable: the paired comparison that decides it.

Detached, μ cannot move the depth: "PhysDepth (detached)" and "PhysDepth mu fixed (detached)"
train the same depth network from the same start and seed, so their depth scores should agree
to the bit and the only difference is d_R. The decision follows d_R's val abs_rel (test shown
beside it). Both runs must come from the same code: a change of the training code (e.g. the
DataLoader seeding in 5b45d7f) moves a whole trajectory like another seed would, so the learnable
twin is run again with the μ-fixed rows' code (`bench/results/decide-rerun`).

    python bench/mu_decision.py [--seed 0]

Prints a markdown table and writes bench/results/mu_decision.json.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # this checkout's physdepth, not an installed copy
from physdepth.files.atomic import write_json_atomic  # noqa: E402

ROOT = Path(__file__).resolve().parent / "results"


def _load(folder: str, condition: str, label: str, seed: int) -> dict | None:
    for path in sorted((ROOT / folder).glob(f"{condition}-*-s{seed}.json")):
        record = json.loads(path.read_text())
        if record["label"] == label:
            return record
    return None


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    rows, summary = [], {}
    for condition in ("night", "fog"):
        learnable = _load("decide-rerun", condition, "PhysDepth (detached)", args.seed)
        fixed = _load("decide", condition, "PhysDepth mu fixed (detached)", args.seed)
        if learnable is None or fixed is None:
            print(f"{condition}: a run is missing (learnable {learnable is not None}, fixed {fixed is not None})")
            continue
        same_depth = learnable["test"]["abs_rel"] == fixed["test"]["abs_rel"]
        entry = {
            "same_depth": same_depth,
            "depth_test_abs_rel": {"learnable": learnable["test"]["abs_rel"], "fixed": fixed["test"]["abs_rel"]},
            "d_r_val_abs_rel": {"learnable": learnable["d_r"]["val"]["abs_rel"], "fixed": fixed["d_r"]["val"]["abs_rel"]},
            "d_r_test_abs_rel": {"learnable": learnable["d_r"]["test"]["abs_rel"], "fixed": fixed["d_r"]["test"]["abs_rel"]},
            "code": {"learnable": learnable.get("code"), "fixed": fixed.get("code")},
        }
        entry["val_prefers"] = ("learnable" if entry["d_r_val_abs_rel"]["learnable"] <= entry["d_r_val_abs_rel"]["fixed"]
                                else "fixed")
        summary[condition] = entry
        rows.append(f"| {condition} | {entry['depth_test_abs_rel']['learnable']:.4f} / {entry['depth_test_abs_rel']['fixed']:.4f}"
                    f" ({'identical' if same_depth else 'differ'}) | {entry['d_r_val_abs_rel']['learnable']:.3f} / "
                    f"{entry['d_r_val_abs_rel']['fixed']:.3f} | {entry['d_r_test_abs_rel']['learnable']:.3f} / "
                    f"{entry['d_r_test_abs_rel']['fixed']:.3f} | {entry['val_prefers']} |")
    print(f"μ learnable / μ fixed, detached PhysDepth, seed {args.seed}:\n")
    print("| trained on | depth test abs_rel | d_R val abs_rel | d_R test abs_rel | val prefers |")
    print("|---|---|---|---|---|")
    print("\n".join(rows))
    write_json_atomic(ROOT / "mu_decision.json", {"seed": args.seed, "conditions": summary})


if __name__ == "__main__":
    main()
