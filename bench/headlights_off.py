"""The main job trained on a night without headlights: is the camera-fixed headlight pool what
keeps the median-scaling ratio at 0.89 and compresses the map's range?

    python bench/headlights_off.py                  # -> runs/headlights-off, bench/results/headlights_off.json
    python bench/headlights_off.py --quick          # seconds: checks the script

bench/night_basin.py finds that headlights, riding with the camera, raise the photometric
error of the true depth on the road ahead (0–5 m: 0.062 against 0.013 with them off) and
double the share of near pixels the automask drops at the truth. This trains the main job
(`physdepth train`, seed 0, one torch thread: as bench/main_job_seeds.py trained the three
seeds of README's table) on the same synthetic night with `headlight_intensity=0` and nothing
else changed (scenes, street lamps, camera, draws), then reports its test metrics and ratio on
that world and on the ordinary night, and GT / prediction per band of true depth
(bench/scale_probe.py's probe) on both, beside seed 0 of bench/results/main_job_seeds.json.

The training runs in a subprocess whose night condition is replaced before the CLI starts, with
its own render cache (`data.cache_dir` in the run folder), so no cached ordinary night sample is
read or overwritten.
"""
from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(Path(__file__).resolve().parent))

from common import set_threads, write_results  # noqa: E402  (also puts the checkout on sys.path)
import main_job_seeds  # noqa: E402
from scale_probe import probe  # noqa: E402

from physdepth.data.synth import render  # noqa: E402
from physdepth.models.checkpoint import load_model  # noqa: E402
from physdepth.training.reproducibility import git_state  # noqa: E402

# Run by `python -c` in the training subprocess: night without headlights, then the CLI.
_PATCHED_CLI = ("import dataclasses, sys\n"
                "from physdepth.data.synth import render\n"
                "render.CONDITIONS['night'] = dataclasses.replace(render.CONDITIONS['night'], headlight_intensity=0.0)\n"
                "from physdepth.cli import main\n"
                "sys.exit(main())\n")


# main_job_sweep's variant that is today's main-job recipe: its run is seed 0 of main_job_seeds.
REFERENCE_VARIANT = "steps1000+lr4e-4+mask-oov"


@contextlib.contextmanager
def headlights_off() -> Iterator[None]:
    """The synthetic night without headlights, in this process, for the duration."""
    night = render.CONDITIONS["night"]
    render.CONDITIONS["night"] = dataclasses.replace(night, headlight_intensity=0.0)
    try:
        yield
    finally:
        render.CONDITIONS["night"] = night


def summary(metrics: dict[str, Any]) -> dict[str, float]:
    """abs_rel, δ<1.25 and the median-scaling ratio of a metrics.json, a score_on result or a
    main_job_seeds per-seed entry (the ratio under `ratio_stats` or `ratio`)."""
    ratio = metrics.get("ratio") or metrics["ratio_stats"]
    return {"abs_rel": metrics["mean"]["abs_rel"], "a1": metrics["mean"]["a1"], "ratio_median": ratio["median"]}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=Path, default=ROOT / "runs" / "headlights-off")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--clips", type=int, default=12, help="val clips of the depth-band probe")
    parser.add_argument("--quick", action="store_true")
    args = parser.parse_args()
    run_dir = args.runs.resolve()
    cache = f"data.cache_dir={run_dir / 'render-cache'}"
    metrics = main_job_seeds.run_seed(0, run_dir, args.threads, args.quick, overrides=[cache],
                                      entry=("-c", _PATCHED_CLI))
    set_threads(args.threads)
    on_night = main_job_seeds.score_on(run_dir, metrics, "synth:night")          # headlights on
    model, _ = load_model(run_dir)
    clips = 2 if args.quick else args.clips
    with headlights_off():
        bands_off = probe(model, "night", "canyon", clips, with_pose=True)
    bands_on = probe(model, "night", "canyon", clips, with_pose=True)
    results = ROOT / "bench" / "results"
    reference = json.loads((results / "main_job_seeds.json").read_text())["per_seed"]["0"]
    # The same model (the main job's recipe, seed 0, one thread: equal test metrics), probed.
    probed = json.loads((results / "main_job_sweep.json").read_text())["variants"][REFERENCE_VARIANT]
    assert probed["test_abs_rel"] == reference["mean"]["abs_rel"], "the sweep's default is not seed 0"
    result = {
        "trained_on": "synth:night with headlight_intensity=0 (everything else the main job's)",
        "seed": 0, "threads": args.threads, "quick": args.quick,
        "test_headlights_off": summary(metrics), "test_night": summary(on_night),
        "bands_headlights_off": bands_off["ratio_by_depth"], "bands_night": bands_on["ratio_by_depth"],
        "translation_over_distance": {"headlights_off": bands_off["translation_over_distance"],
                                      "night": bands_on["translation_over_distance"]},
        "reference_main_job_seed0": {"record": "bench/results/main_job_seeds.json", **summary(reference),
                                     "code": reference["record"]["git"],
                                     "bands_night": probed["probe"]["ratio_by_depth"],
                                     "translation_over_distance": probed["probe"]["translation_over_distance"],
                                     "bands_record": f"bench/results/main_job_sweep.json ({REFERENCE_VARIANT})"},
        "code": metrics["run"]["git"], "scored_with": git_state(),
    }
    write_results("headlights_off_quick" if args.quick else "headlights_off", result, {run_dir: "RUNS"})
    print(json.dumps({k: v for k, v in result.items() if k.startswith(("test", "reference", "translation"))},
                     indent=1))


if __name__ == "__main__":
    main()
