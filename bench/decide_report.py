"""Report of the experiment that decides: tables, verdicts and learning curves from
the per-run records in bench/results/decide/ (written by `physdepth ablate --record`).

    python bench/decide_report.py [--data runs/decide] [--out BENCH_SECTION.md] [--splice BENCHMARKS.md]

Writes bench/results/decide_summary.json (records + references) and docs/decide_curves.png and
prints the markdown tables. The constant-depth and dark-channel references are computed on the
same rendered test splits (rendered into --data if missing).
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # this checkout's physdepth, not an installed copy
from physdepth.experiments.ablation import TRANSFER_CONDITIONS, Budget, constant_reference, dcp_reference, prepare_data  # noqa: E402
from physdepth.files.atomic import write_json_atomic  # noqa: E402
from physdepth.experiments.physics_report import format_physics_report, load_records, plot_curves  # noqa: E402

ROOT = Path(__file__).resolve().parent
# The generated tables sit in BENCHMARKS.md between these two lines (the first is the report's own).
SECTION_START = "Values are the mean over seeds"
SECTION_END = "![val abs_rel during training"


def splice(document: Path, report: str) -> None:
    """Replace the generated part of `document` (SECTION_START up to SECTION_END) with `report`."""
    text = document.read_text()
    start, end = text.find(SECTION_START), text.find(SECTION_END)
    if start < 0 or end < start or not report.startswith(SECTION_START):
        raise SystemExit(f"{document}: no generated section ({SECTION_START!r} … {SECTION_END!r}) to replace")
    document.write_text(text[:start] + report.rstrip("\n") + "\n\n" + text[end:])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--records", default=str(ROOT / "results" / "decide"))
    ap.add_argument("--data", default="runs/decide", help="ablation output folder holding data/")
    ap.add_argument("--out", help="also write the markdown here")
    ap.add_argument("--splice", type=Path, help="replace the generated tables in this markdown file")
    args = ap.parse_args()
    results = load_records(args.records)          # refuses a record with no code version
    budget = Budget()
    refs_path = ROOT / "results" / "decide_references.json"
    if refs_path.is_file():
        refs = json.loads(refs_path.read_text())
    else:
        roots = {c: prepare_data(Path(args.data), c, budget) for c in TRANSFER_CONDITIONS}
        refs = {"constant": {c: constant_reference(r, budget) for c, r in roots.items()},
                "dcp": {c: dcp_reference(r, budget) for c, r in roots.items()}}
        write_json_atomic(refs_path, refs)
    zero_shot = ROOT / "results" / "pretrained_zero_shot.json"     # bench/pretrained_zero_shot.py
    shots = json.loads(zero_shot.read_text()) if zero_shot.is_file() else {}
    start = {c: v["test"] for c, v in shots.items()} or None
    report = format_physics_report(results, TRANSFER_CONDITIONS, refs["constant"], refs["dcp"], start)
    write_json_atomic(ROOT / "results" / "decide_summary.json", {"references": refs, "results": results})
    plot_curves(results, ROOT.parent / "docs" / "decide_curves.png",
                {c: v["val"]["abs_rel"] for c, v in shots.items()})
    print(report)
    if args.out:
        Path(args.out).write_text(report)
    if args.splice:
        splice(args.splice, report)


if __name__ == "__main__":
    main()
