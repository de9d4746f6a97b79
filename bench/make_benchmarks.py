"""Write BENCHMARKS.md from the JSON records in bench/results/ and the prose in
bench/benchmarks_template.md.

    python bench/make_benchmarks.py            # writes BENCHMARKS.md at the repository root
    python bench/make_benchmarks.py --out X    # writes X instead
    python bench/make_benchmarks.py --check    # exit 1 when BENCHMARKS.md is not what it would write

The template is markdown; a line that is exactly ``{{name}}`` is replaced by the table ``name``
(one function below each), built from the records only. Every table names its record file.
Besides the standard library it uses physdepth.experiments.physics_report, the very report
bench/decide_report.py prints, for the experiment's tables
(read from bench/results/decide_summary.json, which holds the run records and references it used).
"""
from __future__ import annotations

import argparse
import json
import re
import statistics
import sys
from collections import defaultdict
from pathlib import Path

BENCH = Path(__file__).resolve().parent
ROOT = BENCH.parent
RESULTS = BENCH / "results"
TEMPLATE = BENCH / "benchmarks_template.md"
OUTPUT = ROOT / "BENCHMARKS.md"
sys.path.insert(0, str(ROOT))                  # run from a checkout without an install

from physdepth.config import TrainConfig  # noqa: E402
from physdepth.experiments.ablation import RECIPES, Budget  # noqa: E402
from physdepth.experiments.physics_report import format_physics_report  # noqa: E402

HOST = "ResNet-18 (Monodepth2)"                       # the latency reference of candidates.json
LITE = "mobilenetv4_conv_small + dw + PPM half"       # the `lite` preset as a candidate
SPLITS = ("night", "fog", "night-fog")                # the experiment's test splits

def load(name: str) -> dict:
    return json.loads((RESULTS / name).read_text(encoding="utf-8"))


def record(*names: str) -> str:
    return "Record: " + ", ".join(f"`bench/results/{n}`" for n in names) + "."


def table(header: list[str], rows: list[list[str]]) -> list[str]:
    return (["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
            + ["| " + " | ".join(str(c) for c in row) + " |" for row in rows])


def mean_sd(values: list[float], digits: int = 3) -> str:
    if len(values) == 1:
        return f"{values[0]:.{digits}f}"
    return f"{statistics.fmean(values):.{digits}f} ± {statistics.stdev(values):.{digits}f}"


def met(ok: bool) -> str:
    return "met" if ok else "**missed**"


def rel(v: float) -> str:
    """A relative error: in % from 0.1 % up, else in scientific notation."""
    return f"{v * 100:.2g} %" if v >= 1e-3 else f"{v:.1e}"


def ms(v: float) -> str:
    return f"{v:.0f}" if v >= 100 else f"{v:.1f}"


# --------------------------------------------------------------------------- speed and cost

def machine() -> list[str]:
    m = load("candidates.json")["machine"]
    return [f"Machine of the speed records: {m['cpu']}, {m['cores']} cores, torch {m['torch']}, "
            f"Python {m['python']}. {record('candidates.json')}"]


def candidates() -> list[str]:
    d = load("candidates.json")
    by = {r["model"]: r for r in d["rows"]}
    rows = []
    for name, r in by.items():
        if name.endswith("(no PPM)"):
            continue
        ppm = name != HOST
        label = f"**{name}** (`lite`)" if name == LITE else name
        rows.append([label, ms(r["ms"]), f"{r['vs host']:.2f}",
                     f"{r['PPM share'] * 100:.0f} %" if ppm else "–",
                     f"+{r['PPM overhead'] * 100:.0f} %" if ppm else "–",
                     f"{r['GFLOPs']:.2f}", f"{r['params M']:.2f}"])
    h, w = d["size"]
    return ([f"{h}×{w}, batch 1, {d['threads']} thread, median of {d['repeats']} interleaved rounds, "
             f"{d['date']}. {record('candidates.json')}", ""]
            + table(["model", "ms", "vs ResNet-18 host", "PPM share", "PPM overhead", "GFLOPs",
                     "params M (no pose net)"], rows))


def accuracy_latency() -> list[str]:
    d = load("accuracy_latency.json")
    rows = []
    for r in d["rows"]:
        if not r["seeds"]:
            continue
        per = ", ".join(f"{r['per_seed'][str(s)]:.3f}" for s in r["seeds"])
        acc = (f"{r['abs_rel']:.3f} ± {r['abs_rel_std']:.3f} ({per})" if len(r["seeds"]) > 1
               else f"{r['abs_rel']:.3f}")
        if r["model"] == "tiny":
            delta, verdict = "–", "reference"
        elif r.get("delta") is not None:
            delta, verdict = f"{r['delta']:+.3f} ± {r['delta_ci95']:.3f}", r["verdict"]
        else:
            delta, verdict = "–", "one seed: no verdict"
        label = f"**{r['model']}** (`lite`)" if r["model"] == LITE else r["model"]
        rows.append([label, ms(r["ms"]), f"{r['vs_host']:.2f}", len(r["seeds"]), acc, delta, verdict])
    return ([f"{record('accuracy_latency.json')} Per-run records: `bench/results/speed/*.json`.", ""]
            + table(["model", "ms (B=1, 192×640)", "vs host", "seeds",
                     "night test abs_rel, mean ± sample std (per seed)",
                     "vs tiny: paired Δ ± 95 %", "verdict"], rows))


def runtimes() -> list[str]:
    tiny, lite = load("runtime.json"), load("runtime_lite.json")
    lrows = {r["runtime"]: r for r in lite["rows"]}

    def err(r: dict) -> str:
        if r["runtime"] == "eager fp32":
            return "–"
        return f"{rel(r['median_rel_err'])} / {rel(r['max_rel_err'])}"
    rows = []
    for r in tiny["rows"]:
        q = lrows[r["runtime"]]
        rows.append([r["runtime"], ms(r["median_ms"]), f"{r['vs_eager_fp32']:.2f}", err(r),
                     ms(q["median_ms"]), f"{q['vs_eager_fp32']:.2f}", err(q)])
    return ([f"{tiny['height']}×{tiny['width']}, batch {tiny['batch']}, {tiny['threads']} thread, "
             f"median of {tiny['rounds']} rounds. tiny: {tiny['notes']['weights'].split(' (')[0]} "
             f"weights; lite: {lite['notes']['weights'].split(' (')[0]} weights. Error: relative depth "
             f"error against eager fp32, median / max. {record('runtime.json', 'runtime_lite.json')}", ""]
            + table(["runtime", "tiny ms", "vs eager", "tiny error", "lite ms", "vs eager", "lite error"],
                    rows))


def train_step() -> list[str]:
    d = load("train_step.json")
    rows = [[("`lite`: " + r["model"]) if r["model"] == LITE else r["model"], f"{r['params_M']:.2f}",
             ms(r["median_ms"]), f"{r['vs_resnet18']:.2f}"] for r in d["rows"]]
    data = [[r["what"], ms(r["ms"]), f"{r['of_step'] * 100:.1f} %"] for r in d["data"]]
    return ([f"Batch 4, 96×320, {d['threads']} thread, {d['date']}. {record('train_step.json')}", ""]
            + table(["model", "params M", "median ms", "vs ResNet-18 host"], rows) + ["", "Data loading, `lite`:", ""]
            + table(["what", "ms", "of a step"], data))


def presets() -> list[str]:
    d = load("inference_presets.json")
    by = defaultdict(dict)
    for r in d["rows"]:
        by[r["preset"]][r["model"]] = r
    rows = []
    for preset, rs in by.items():
        w, wo = rs[preset], rs[f"{preset} (no PPM)"]
        rows.append([preset, f"{w['params_M']:.0f}", ms(w["median_ms"]), ms(wo["median_ms"]),
                     f"{(w['median_ms'] / wo['median_ms'] - 1) * 100:+.0f} %", f"{w['vs_resnet18']:.1f}×"])
    return ([f"192×640, batch 1, {d['threads']} thread, 2 rounds on a loaded machine, {d['date']}. "
             f"{record('inference_presets.json')}", ""]
            + table(["preset", "params M (with PPM)", "with PPM ms", "without PPM ms", "PPM overhead",
                     "with PPM vs ResNet-18"], rows))


def synthetic() -> list[str]:
    d = load("synthetic.json")
    by = defaultdict(dict)
    for r in d["results"]:
        by[r["condition"]][(r["height"], r["width"])] = r
    sizes = sorted({k for v in by.values() for k in v})
    rows = [[c] + [x for s in sizes for x in (ms(v[s]["ms_per_sample_cpu"]), f"{v[s]['samples_per_s_per_core']:.2f}")]
            for c, v in by.items()]
    head = ["condition"] + [x for h, w in sizes for x in (f"{w}×{h} CPU ms / sample", "samples / s / core")]
    return [f"One core (CPU time), a sample = 3 frames. {record('synthetic.json')}", ""] + table(head, rows)


def render_speed() -> list[str]:
    d = load("render_speed.json")
    conds = list(dict.fromkeys(r["condition"] for r in d["results"]))
    by = defaultdict(dict)
    for r in d["results"]:
        by[r["scene"]][r["condition"]] = r["samples_per_s_per_core"]
    ratio = defaultdict(list)
    for r in d["results"]:
        ratio[r["scene"]].append(r["vs_canyon"])
    rows = [[scene] + [f"{v[c]:.2f}" for c in conds] + [f"{statistics.fmean(ratio[scene]):.2f}×"]
            for scene, v in by.items()]
    git = d.get("git") or {}
    loaded = " (a loaded machine: every number is low)" if d["loaded"] else ""
    return ([f"Training samples (3 frames) per second on one core at {d['size'].replace('x', '×')}, "
             f"from the mean CPU time of {d['results'][0]['samples']} samples in interleaved rounds, code "
             f"{git.get('commit', '?')[:7]}{' (dirty)' if git.get('dirty') else ''}, load average "
             f"{d['load_avg_before'][0]:.1f} before and {d['load_avg_after'][0]:.1f} after on "
             f"{d['machine']['cores']} cores{loaded}. Goal: ≥ {d['goal_samples_per_s']:g} for every scene "
             f"type ({met(d['slowest_samples_per_s'] >= d['goal_samples_per_s'])}: the slowest "
             f"{d['slowest_samples_per_s']:.2f}). {record('render_speed.json')}", ""]
            + table(["scene type"] + conds + ["time vs canyon (mean)"], rows))


def study_cost() -> list[str]:
    d = load("study.json")
    c, s = d["config"], d["seconds_median"]
    n = d["n_eval_passes_seconds"]
    rows = [["all levels of an image in one call (library default)", f"{s['study batched']:.2f}", f"{d['ratio_batched_vs_n_passes']:.2f}×"],
            ["chunks of 4 levels (`--level-batch 4`)", f"{s['study chunked']:.2f}", f"{d['ratio_chunked_vs_n_passes']:.2f}×"],
            ["one level per call", f"{s['study per level']:.2f}", f"{d['ratio_per_level_vs_n_passes']:.2f}×"],
            [f"{c['levels']} evaluation passes", f"{n:.2f}", "1.00×"]]
    return ([f"{c['images']} images at {c['height']}×{c['width']}, {c['levels']} β levels, {c['threads']} thread, "
             f"median of {c['repeats']}. {record('study.json')}", ""]
            + table(["study mode", "seconds", f"vs {c['levels']} passes"], rows))


def video_memory() -> list[str]:
    d = load("video_memory.json")
    rows = [[r["frames"], r["video_out"], r["mp4 frames"], r["wall s"], r["frames/s"], r["peak RSS MiB"]]
            for r in d["rows"]]
    return ([f"`physdepth predict CLIP`, peak RSS of the whole process, a random-weight tiny model at 64×96 on a "
             f"shared machine (frame rates are not speeds). {record('video_memory.json')}", ""]
            + table(["frames", "video_out", "frames in the MP4", "wall s", "frames/s", "peak RSS MiB"], rows))


def demo_load() -> list[str]:
    d = load("demo_load.json")
    r, c = d["results"], d["config"]
    k, p = r["counts"], r["photo_latency_s"]
    failed = r["requests"] - sum(k.values()) + r["hung_clients"]
    row = [r["requests"], k.get("answered", 0), k.get("refused (busy)", 0), k.get("refused (type)", 0), failed,
           f"{p['p50']:.1f} / {p['p90']:.1f} / {p['max']:.1f}", f"{r['video_latency_s']:.1f}",
           f"{r['server_rss_idle_mib']:.0f} / {r['server_rss_peak_mib']:.0f}", r["session_bytes_after_close"]]
    before, after = r["loadavg_1min_before_after"]
    return ([f"{c['clients']} clients, queue bound {c['max_queue']}, model: {c['model']}; code "
             f"{d['code']['commit'][:7]}, {d['date']}, load average {before:.1f} before, {after:.1f} after. "
             f"{record('demo_load.json')}", ""]
            + table(["requests", "answered", "refused busy", "refused by type", "failed / hung",
                     "photo p50 / p90 / max s", "video s", "server RSS idle / peak MiB",
                     "session bytes after close"], [row]))


def render_cache() -> list[str]:
    d = load("render_cache.json")
    row = ["ms per sample (wall, median)", ms(d["render"]["ms_wall_median"]), ms(d["cold"]["ms_wall_median"]),
           ms(d["warm"]["ms_wall_median"]), f"{d['speedup_wall']:.0f}×"]
    return ([f"One main-job sample ({d['size']}, {d['condition']}, {d['bytes_per_sample'] / 1000:.0f} kB on disk), "
             f"{d['render']['n']} rounds, code {d['code']['commit'][:7]}. {record('render_cache.json')}", ""]
            + table(["", "render", "render + write (cold)", "read back (warm)", "render / warm"], [row]))


def main_job() -> list[str]:
    d = load("main_job_seeds.json")
    keys = ["abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3"]
    fmt = {"sq_rel": 2, "rmse": 2}
    rows = []
    for seed, r in d["per_seed"].items():
        rows.append([seed] + [f"{r['mean'][k]:.{fmt.get(k, 3)}f}" for k in keys]
                    + [f"{r['ratio']['median']:.3f}", f"{r['record']['wall_s']['train'] / 60:.0f}",
                       r["record"]["git"]["commit"][:7]])
    o = d["over_seeds"]
    rows.append([f"mean ± std ({o['abs_rel']['n']} seeds)"]
                + [f"{o[k]['mean']:.{fmt.get(k, 3)}f} ± {o[k]['std']:.{fmt.get(k, 3)}f}" for k in keys]
                + [f"{o['ratio_median']['mean']:.3f} ± {o['ratio_median']['std']:.3f}", "", ""])
    threads = {r["record"].get("threads") for r in d["per_seed"].values()}
    return ([f"`{d['command']}`, {d['date']}, torch threads {', '.join(map(str, sorted(threads)))}. "
             f"{record('main_job_seeds.json')}", ""]
            + table(["seed"] + keys + ["median-scaling ratio", "train min", "code"], rows)
            + ["", main_job_alone()])


def main_job_alone() -> str:
    """The main job's time as a fresh machine runs it: one run alone, torch's default threads."""
    d = load("main_job_timing.json")
    (seed, r), = d["per_seed"].items()
    rec = r["record"]
    lr = f"{r['config']['train']['lr']:.0e}".replace("e-0", "e-")
    current = (rec["max_steps"], r["config"]["train"]["lr"]) == (TrainConfig().max_steps, TrainConfig().lr)
    return (f"At the {'current' if current else 'previous'} recipe ({rec['max_steps']} steps at LR {lr}), alone on "
            f"the machine at torch's default thread count ({rec['threads']}), as a fresh "
            f"machine runs it, seed {seed} trains in {rec['wall_s']['train'] / 60:.1f} min "
            f"({rec['wall_s']['total'] / 60:.1f} min in all) and scores {r['mean']['abs_rel']:.3f} "
            f"(ratio {r['ratio']['median']:.3f}; the thread count changes the float sums, hence the "
            f"numbers), code {rec['git']['commit'][:7]}, {d['date']} "
            f"(`python bench/main_job_seeds.py --seeds 0 --name main_job_timing`). {record('main_job_timing.json')}")


def main_job_sweep() -> list[str]:
    """The main job's variants at one seed: val (what picked), test, ratio and the scale probe."""
    d = load("main_job_sweep.json")
    rows = []
    for name, r in sorted(d["variants"].items(), key=lambda kv: kv[1]["val_abs_rel"]):
        bands = " / ".join("–" if b["gt_over_pred"] is None else f"{b['gt_over_pred']:.2f}"
                           for b in r["probe"]["ratio_by_depth"].values())
        rows.append([name, " ".join(f"`{o}`" for o in r["overrides"]) or "–", f"{r['val_abs_rel']:.3f}",
                     f"{r['test_abs_rel']:.3f}", f"{r['test_ratio_median']:.3f}",
                     f"{r['probe']['translation_over_distance']:.2f}", bands, r["code"]["commit"][:7]])
    return ([f"Seed {d['seed']}, one torch thread each, two at a time, sorted by val abs_rel (what picks). "
             f"Every variant is {' '.join(f'`{o}`' for o in d['base'])} plus its overrides. "
             f"GT / pred per band of true depth and ‖t̂‖ / distance: bench/scale_probe.py on 12 night val "
             f"clips. {record('main_job_sweep.json')}", ""]
            + table(["variant", "overrides", "val abs_rel", "test abs_rel", "ratio", "‖t̂‖ / distance",
                     "GT / pred 0–5 / 5–10 / 10–20 / 20–40 / 40–80 m", "code"], rows))


def recipe() -> list[str]:
    """The recipe table of `physdepth ablate --rows recipe` (bench/results/recipe/*.json): each
    run's EMA val abs_rel at the end (what train.select=ema saves), the best and the last of its
    curve (EMA and trained weights, every 100 steps), and test abs_rel; then, per condition, row
    and seed, each other recipe − constant on val."""
    runs = [json.loads(p.read_text(encoding="utf-8")) for p in sorted((RESULTS / "recipe").glob("*.json"))]
    if not runs:
        return ["No run recorded yet: `bench/results/recipe/` is empty."]
    runs.sort(key=lambda r: (r["condition"], r["seed"], r["label"].split()[0] != "base", r["label"]))
    rows, by_key = [], {}
    for r in runs:
        curve = r.get("curve") or []
        best = min(curve, key=lambda c: c["val_abs_rel"]) if curve else None
        last = curve[-1] if curve else None
        row, schedule = r["label"].rsplit(" ", 1)
        by_key[(r["condition"], row, r["seed"], schedule)] = r["val"]["abs_rel"]
        rows.append([r["condition"], row, schedule, r["seed"], f"{r['val']['abs_rel']:.3f}",
                     "–" if best is None else f"{best['val_abs_rel']:.3f} (step {best['step'] + 1})",
                     "–" if last is None else f"{last['val_abs_rel_raw']:.3f}",
                     f"{r['test']['abs_rel']:.3f}", (r.get("code") or {}).get("commit", "?")[:7]])
    diffs = []
    for (cond, row, seed, schedule), v in sorted(by_key.items()):
        if schedule != "constant" and (cond, row, seed, "constant") in by_key:
            diffs.append(f"{cond} {row} s{seed} {schedule}: {v - by_key[(cond, row, seed, 'constant')]:+.3f}")
    return ([f"Trained with `physdepth ablate --rows recipe` from the day-pretrained start (the "
             f"experiment's recipe: {', '.join(f'`{o}`' for o in Budget().recipe)}), "
             f"every run with an EMA of decay 0.995, which is what it saves. Val and test abs_rel: the "
             f"saved weights on the first 48 images of the condition's split, median scaling; the curve: "
             f"the trainer's own validation every 100 steps (up to 64 val images), of the EMA and of the "
             f"trained weights. "
             f"Cosine: 50 warm-up steps, to 0.1 × LR. Main-job: the main job's recipe instead of the "
             f"experiment's (constant, `train.lr=4e-4`, `loss.mask_out_of_view=true`). Records: "
             f"`bench/results/recipe/*.json` ({len(runs)} of {2 * len(RECIPES) * 2 * 3}: 2 conditions × "
             f"{len(RECIPES)} recipes × 2 rows × 3 seeds).", ""]
            + table(["trained on", "row", "schedule", "seed", "val abs_rel of the saved EMA",
                     "curve: best EMA val (step)", "curve: trained weights' val at the end", "test abs_rel",
                     "code"], rows)
            + ["", "Each recipe − constant, val abs_rel (negative: it is better than constant): "
               + ("; ".join(diffs) if diffs else "no pair recorded yet") + "."])


def noise_floor() -> list[str]:
    d = load("noise_floor.json")
    rows = []
    for which, comparisons in d["sets"].items():
        for r in comparisons:
            if not r["n"]:
                continue
            pw = r.get("pairs_for_power", {})
            rows.append([which, r["comparison"], r["n"], f"{r['mean']:+.3f}",
                         "–" if r["sd"] is None else f"{r['sd']:.3f}", pw.get("0.03", "–"), pw.get("0.05", "–"),
                         r.get("pairs_for_interval", "–"), ", ".join(f"{x:+.3f}" for x in r["diffs"])])
    return ([f"Paired differences of test abs_rel (row − reference, same seed), their sample sd, and the "
             f"pairs a row needs for 80 % power at α = 0.05 and for a 95 % interval of ±{d['half_width']}. "
             f"Goal: paired sd ≤ {d['goal_sd']}. After common random numbers, the null pair is "
             f"{d['null_pair_after']}. {record('noise_floor.json')}", ""]
            + table(["set", "comparison", "pairs", "mean", "paired sd", "pairs for 0.03", "pairs for 0.05",
                     f"pairs for ±{d['half_width']}", "differences"], rows))


def headlights() -> list[str]:
    """bench/night_basin.py's landscape near the camera and bench/headlights_off.py's training."""
    basin, off = load("night_basin.json"), load("headlights_off.json")
    rows = []
    for cond, bands in basin["conditions"].items():
        for band, r in bands.items():
            rows.append([cond, band, f"{r['by_scale']['1']:.3f}", f"{r['by_scale']['1.5']:.3f}",
                         f"{r['by_scale']['5']:.3f}", f"{r['identity']:.3f}",
                         f"{r['share_automasked_at_true_depth']:.0%}"])
    ref = off["reference_main_job_seed0"]
    bands = lambda b: " / ".join(f"{v['gt_over_pred']:.2f}" for v in b.values())  # noqa: E731
    trained = [["night (the main job, seed 0)", "night", f"{ref['abs_rel']:.3f}", f"{ref['ratio_median']:.3f}",
                bands(ref["bands_night"]), ref["code"]["commit"][:7]],
               ["night, headlights off", "night, headlights off", f"{off['test_headlights_off']['abs_rel']:.3f}",
                f"{off['test_headlights_off']['ratio_median']:.3f}", bands(off["bands_headlights_off"]),
                off["code"]["commit"][:7]],
               ["night, headlights off", "night", f"{off['test_night']['abs_rel']:.3f}",
                f"{off['test_night']['ratio_median']:.3f}", bands(off["bands_night"]), off["code"]["commit"][:7]]]
    return ([record("night_basin.json"), ""]
            + table(["condition", "true depth", "error at × 1", "× 1.5", "× 5", "identity",
                     "automasked at the true depth"], rows)
            + ["", f"Seed {off['seed']}, {off['threads']} torch thread; GT / pred per band from bench/scale_probe.py's "
               f"probe (12 val clips). {record('headlights_off.json', 'main_job_seeds.json', 'main_job_sweep.json')}", ""]
            + table(["trained on", "tested on", "abs_rel", "median-scaling ratio",
                     "GT / pred 0–5 / 5–10 / 10–20 / 20–40 / 40–80 m", "code"], trained))


def noise_by_sequence() -> list[str]:
    """PhysDepth − base per recipe-table pair on all test images and per test sequence
    (bench/noise_by_sequence.py): whether the seed spread is a few scenes or the whole map."""
    d = load("noise_by_sequence.json")
    f = lambda v: "–" if v is None else f"{v:.3f}"  # noqa: E731
    pairs = [[p["condition"], p["recipe"], p["seed"], f"{p['diff_first']:+.3f}",
              f"{p['diff_all']:+.3f}", f(p["sd_across_sequences"])] for p in d["pairs"]]
    spread = [[s["condition"], s["recipe"], len(s["seeds"]), f(s["sd_across_seeds_first"]),
               f(s["sd_across_seeds_all"]), f(s["mean_sd_across_sequences"])] for s in d["summary"]]
    return ([f"Each pair's saved models scored on every image of the test split (12 sequences of 10 frames) "
             f"beside the experiment's first {d['eval_images']}; the spread of the difference across the "
             f"12 sequences of one seed, and across seeds. {record('noise_by_sequence.json')}", ""]
            + table(["trained on", "recipe", "seed", f"PhysDepth − base, first {d['eval_images']}",
                     "all 120 test images", "sd across the 12 sequences"], pairs)
            + [""] + table(["trained on", "recipe", "pairs", f"sd across seeds, first {d['eval_images']}",
                            "all 120", "mean sd across sequences"], spread))


def main_job_mix() -> list[str]:
    mix, canyon = load("main_job_seeds_mix.json"), load("main_job_seeds_600.json")
    so = mix["score_on"]
    rows = []
    for name, d, own, on_canyon in (
            ("canyon (the default)", canyon, canyon["over_seeds"], canyon["over_seeds"]),
            ("mix of the five types", mix, mix["over_seeds"], so["over_seeds"])):
        seeds = d["per_seed"]
        codes = sorted({r["record"]["git"]["commit"][:7] for r in seeds.values()})
        rows.append([name, len(seeds), f"{own['abs_rel']['mean']:.3f} ± {own['abs_rel']['std']:.3f}",
                     f"{on_canyon['abs_rel']['mean']:.3f} ± {on_canyon['abs_rel']['std']:.3f}",
                     f"{on_canyon['ratio_median']['mean']:.3f}", ", ".join(codes)])
    return ([f"Seeds {', '.join(map(str, mix['seeds']))}, one torch thread each, two at a time; the canyon "
             f"test split is the one each seed's canyon run is scored on. {record('main_job_seeds_mix.json', 'main_job_seeds_600.json')}", ""]
            + table(["trained on", "seeds", "test abs_rel, own data", "test abs_rel, canyon night",
                     "ratio, canyon night", "code"], rows))


def scale_probe() -> list[str]:
    d = load("scale_probe.json")
    rows = []
    for r in d["rows"]:
        bands = [f"{v['gt_over_pred']:.2f}" if v["gt_over_pred"] is not None else "–" for v in r["ratio_by_depth"].values()]
        pose = ([f"{r['translation_over_distance']:.2f}", f"×{r['loss_optimum_scale']:g}", f"×{r['gt_loss_optimum_scale']:g}"]
                if "translation_over_distance" in r else ["–", "–", "–"])
        rows.append([r["model"], r["condition"], *pose, *bands])
    first = d["rows"][0]["ratio_by_depth"]
    share = ", ".join(f"{k} {v['pixel_share']:.0%}" for k, v in first.items())
    git = d.get("git") or {}
    return ([f"Code {git.get('commit', '?')[:7]}. Share of valid pixels per band (first row): {share}. "
             f"{record('scale_probe.json')}", ""]
            + table(["model", "condition", "‖t̂‖ / distance", "loss optimum (its depth ×)", "loss optimum (GT depth ×)",
                     *[f"GT / pred {k}" for k in first]], rows)
            + ["", probed_main_jobs()])


def probed_main_jobs() -> str:
    """The main-job models the probe read were trained again; say whether they are the recorded ones."""
    parts = []
    for name, again, recorded in (("canyon", "main_job_probe_canyon.json", "main_job_seeds_600.json"),
                                  ("mix", "main_job_probe_mix.json", "main_job_seeds_mix.json")):
        a, b = load(again)["per_seed"]["0"], load(recorded)["per_seed"]["0"]
        same = a["mean"] == b["mean"] and a["ratio"] == b["ratio"]
        parts.append(f"the {name} one at {a['record']['git']['commit'][:7]} scores {a['mean']['abs_rel']:.3f}, "
                     + ("every metric equal to" if same else "unlike")
                     + f" seed 0 of its record (trained at {b['record']['git']['commit'][:7]})")
    return ("The main-job models (seed 0, one torch thread) were trained again for the probe "
            "(`python bench/main_job_seeds.py --seeds 0 --threads 1 --name main_job_probe_canyon`, and "
            "with `--data synth:night,scenes=mix --name main_job_probe_mix`), then probed with "
            "`python bench/scale_probe.py physdepth-lite-synth start:lite-day-synth "
            "\"main job (canyon) s0=RUNS/seed0\" \"main job (mix) s0=RUNS/seed0\" --clips 12`: "
            + "; ".join(parts) + ". " + record("main_job_probe_canyon.json", "main_job_probe_mix.json"))


# --------------------------------------------------------------------------- targets

def targets() -> list[str]:
    cand = {r["model"]: r for r in load("candidates.json")["rows"]}
    acc = {r["model"]: r for r in load("accuracy_latency.json")["rows"]}
    rt = {r["runtime"]: r for r in load("runtime.json")["rows"]}
    rl = {r["runtime"]: r for r in load("runtime_lite.json")["rows"]}
    ts = load("train_step.json")
    step = {r["model"]: r for r in ts["rows"]}
    data = {r["what"]: r for r in ts["data"]}
    study = load("study.json")
    flops = load("flops.json")["targets"][0]
    lite, tiny = cand[LITE], cand["tiny"]
    rows = []

    def add(target: str, value: str, ok: bool, src: str) -> None:
        rows.append([target, value, met(ok), f"`{src}`"])

    add("default (`lite`) inference ≤ 0.5× ResNet-18 host, 192×640, B=1",
        f"{lite['vs host']:.2f}× (tiny {tiny['vs host']:.2f}×)", lite["vs host"] <= 0.5, "candidates.json")
    add("PPM share of the default's time ≤ 25 %", f"{lite['PPM share'] * 100:.0f} %",
        lite["PPM share"] <= 0.25, "candidates.json")
    a = acc[LITE]
    add("default's night accuracy within tiny's seed spread", f"{a['abs_rel']:.3f} vs {acc['tiny']['abs_rel']:.3f}; "
        f"paired {a['delta']:+.3f} ± {a['delta_ci95']:.3f}", a["verdict"] == "within spread", "accuracy_latency.json")
    best = min((r for k, r in rl.items() if k not in ("eager fp32", "bf16 autocast")), key=lambda r: r["vs_eager_fp32"])
    add("an optimised runtime ≤ 0.6× eager fp32 (`lite`)", f"{best['runtime']} {best['vs_eager_fp32']:.2f}×",
        best["vs_eager_fp32"] <= 0.6, "runtime_lite.json")
    best_t = min((r for k, r in rt.items() if k not in ("eager fp32", "bf16 autocast")), key=lambda r: r["vs_eager_fp32"])
    add("an optimised runtime ≤ 0.6× eager fp32 (tiny)", f"{best_t['runtime']} {best_t['vs_eager_fp32']:.2f}×",
        best_t["vs_eager_fp32"] <= 0.6, "runtime.json")
    add("ONNX Runtime fp32 ≤ 0.8× eager", f"tiny {rt['ORT fp32']['vs_eager_fp32']:.2f}×, lite {rl['ORT fp32']['vs_eager_fp32']:.2f}×",
        max(rt["ORT fp32"]["vs_eager_fp32"], rl["ORT fp32"]["vs_eager_fp32"]) <= 0.8, "runtime*.json")
    parity = max(rt["ORT fp32"]["max_rel_err"], rl["ORT fp32"]["max_rel_err"])
    add("ONNX fp32 parity ≤ 1e-3 relative (max)", f"{parity:.1e}", parity <= 1e-3, "runtime*.json")
    add("int8 median depth error ≤ 2 % (tiny, trained weights)", f"{rt['ORT int8']['median_rel_err'] * 100:.2f} %",
        rt["ORT int8"]["median_rel_err"] <= 0.02, "runtime.json")
    s = step[LITE]
    add("default training step ≤ 1.0× ResNet-18 host, 96×320, batch 4", f"{s['vs_resnet18']:.2f}×",
        s["vs_resnet18"] <= 1.0, "train_step.json")
    wait = data["wait in next(loader), num_workers=1 (mean)"]
    add("data loading < 5 % of a step (mean wait, 1 worker)", f"{wait['of_step'] * 100:.1f} %",
        wait["of_step"] < 0.05, "train_step.json")
    render = data["render one batch of 4 (main process, no overlap)"]["ms"] / 4 / s["median_ms"]
    add("one synthetic sample < 20 % of a `lite` step", f"{render * 100:.0f} %", render < 0.2, "train_step.json")
    add("study over N levels ≤ 1.1× N evaluations (default)", f"{study['ratio_batched_vs_n_passes']:.2f}×",
        study["ratio_batched_vs_n_passes"] <= 1.1, "study.json")
    add("study over N levels ≤ 1.1× N evaluations (`--level-batch 4`)", f"{study['ratio_chunked_vs_n_passes']:.2f}×",
        study["ratio_chunked_vs_n_passes"] <= 1.1, "study.json")
    add("tiny inference ≥ 50 % of GEMM peak (192×640, B=1)", flops["value"], flops["verdict"].lower() == "met",
        "flops.json")
    return table(["target", "result", "verdict", "record"], rows)


# --------------------------------------------------------------------------- the experiment

def ceiling() -> list[str]:
    d = load("physics_ceiling.json")
    rows = [[c, f"{v['constant_abs_rel']:.3f}", f"{v['exp']['spearman']:+.3f}", f"{v['exp']['abs_rel']:.3f}",
             f"{v['exp']['abs_rel_any_sign']:.3f}", f"{v['koschmieder']['spearman']:+.3f}",
             f"{v['koschmieder']['abs_rel']:.3f}"] for c, v in d.items()]
    return ([f"Best global inversion fitted to each test split's ground truth ({d['night']['images']} images), "
             f"f(R) = R. {record('physics_ceiling.json')}", ""]
            + table(["condition", "constant map", "Beer–Lambert: Spearman(−ln R, d)", "ceiling abs_rel (μ > 0)",
                     "fit of either sign", "Koschmieder: Spearman(−ln(A − R), d)", "ceiling abs_rel"], rows))


def pretrain() -> list[str]:
    d = load("pretrain/pretrain.json")
    b = d["budget"]
    before, after = d["day_val_abs_rel_before"], d["day_val_abs_rel_after"]
    rows = [[f"base network ({d['encoder']}, RGB)", f"{before['base']:.3f}", f"{after['base']:.3f}"],
            [f"PPM ({d['ppm_encoder']}, red channel)", f"{before['ppm']:.3f}", f"{after['ppm']:.3f}"]]
    return ([f"{b['steps']} steps at {b['width']}×{b['height']}, batch {b['batch_size']}, lr {b['lr']}, "
             f"{b['condition']} world (street seed {b['world_seed']}), {d['wall_seconds']:.0f} s wall, "
             f"{d['cpu_seconds']:.0f} CPU s, {d['threads']} thread. {record('pretrain/pretrain.json')}", ""]
            + table(["", "day val abs_rel before", "after"], rows))


def experiment() -> list[str]:
    """The tables of bench/decide_report.py (physics_report.format_physics_report), from the
    records and references held in decide_summary.json and the start in pretrained_zero_shot.json."""
    summary = load("decide_summary.json")
    start = {c: v["test"] for c, v in load("pretrained_zero_shot.json").items()}
    refs = summary["references"]
    report = format_physics_report(summary["results"], SPLITS, refs["constant"], refs["dcp"], start)
    return ([f"{record('decide_summary.json')} Per-run records: `bench/results/decide/*.json`; "
             "the day-pretrained start's scores: `bench/results/pretrained_zero_shot.json`.", ""]
            + report.rstrip("\n").split("\n"))


def transfer() -> list[str]:
    """The scene-type transfer tables (physdepth.experiments.transfer.format_transfer) from the
    per-run records in bench/results/transfer/ and their references."""
    from physdepth.experiments.transfer import TRANSFER_ROWS, format_transfer
    folder = RESULTS / "transfer"
    refs = json.loads((folder / "references.json").read_text(encoding="utf-8"))
    runs = [json.loads(p.read_text(encoding="utf-8")) for p in sorted(folder.glob("*-s*.json"))]
    labels = [label for label, _ in TRANSFER_ROWS]
    # a training condition, then the canyon before the wider sets, then base before PhysDepth
    runs.sort(key=lambda r: (r["condition"], r["scenes"] != "canyon", r["scenes"], labels.index(r["label"])))
    codes = sorted({(r.get("code") or {}).get("commit", "?")[:7] for r in runs})
    b = refs["budget"]
    start = "the day-pretrained start" if all(r["pretrained"] for r in runs) else "mixed starts"
    head = (f"{b['preset']} preset from {start}, {b['steps']} steps at {b['width']}×{b['height']}, batch "
            f"{b['batch_size']}, seed {', '.join(sorted({str(r['seed']) for r in runs}))}, trained on "
            f"{b['sequences']} clips of {b['frames']} frames of the named "
            f"scene types; scored on 48 test images per scene type and condition rendered apart (seed "
            f"{refs['score_seed']}), median scaling. Code: {', '.join(codes)}. "
            f"Records: `bench/results/transfer/*.json`.")
    return [head, ""] + format_transfer({"results": runs, "references": refs}).rstrip("\n").split("\n")


def rerun() -> list[str]:
    rows = []
    for path in sorted((RESULTS / "decide-rerun").glob("*.json")):
        r = json.loads(path.read_text(encoding="utf-8"))
        rows.append([r["label"], r["condition"], r["seed"], f"{r['test']['abs_rel']:.3f}",
                     (r.get("code") or {}).get("commit", "?")[:7]])
    return (["Records: `bench/results/decide-rerun/*.json` (not in the tables above, which already hold a "
             "record of each row and seed).", ""]
            + table(["row", "trained on", "seed", "test abs_rel (own condition)", "code"], rows))


def mu_decision() -> list[str]:
    d = load("mu_decision.json")
    rows = []
    for cond, v in d["conditions"].items():
        dep = v["depth_test_abs_rel"]
        same = " (identical)" if v["same_depth"] else ""
        rows.append([cond, f"{dep['learnable']:.4f} / {dep['fixed']:.4f}{same}",
                     f"{v['d_r_val_abs_rel']['learnable']:.3f} / {v['d_r_val_abs_rel']['fixed']:.3f}",
                     f"{v['d_r_test_abs_rel']['learnable']:.3f} / {v['d_r_test_abs_rel']['fixed']:.3f}",
                     v["val_prefers"]])
    return ([f"Seed {d['seed']}. {record('mu_decision.json')}", ""]
            + table(["trained on", "depth test abs_rel (learnable / fixed μ)", "d_R val abs_rel",
                     "d_R test abs_rel", "val prefers"], rows))


def ablation() -> list[str]:
    d = load("ablation.json")
    b = d["budget"]
    groups: dict = defaultdict(list)
    for r in d["results"]:
        groups[(r["table"], r["condition"], r["label"])].append(r)
    # the row each table's rows are paired with, seed by seed (test abs_rel, same condition)
    references = {"main": "base", "blds": "base", "plugin": "ResNet-18 host alone"}
    rows = []
    for (tab, cond, label), rs in groups.items():
        scored = [r["study"]["score"] for r in rs if r["study"].get("n_scored", 1)]
        ref_label = references.get(tab, "+PPM+RCA (PhysDepth)")
        ref = {r["seed"]: r["test"]["abs_rel"] for r in groups.get(("plugin" if tab == "plugin" else "main", cond,
                                                                     ref_label), [])}
        deltas = ", ".join(f"{r['test']['abs_rel'] - ref[r['seed']]:+.3f}" for r in sorted(rs, key=lambda r: r["seed"])
                           if r["seed"] in ref)
        rows.append([tab, cond, label, len(rs), mean_sd([r["val"]["abs_rel"] for r in rs]),
                     mean_sd([r["test"]["abs_rel"] for r in rs]), mean_sd(scored, 2) if scored else "–",
                     "reference" if label == ref_label else (f"{ref_label}: {deltas}" if deltas else "–")])
    for cond, c in d["constant"].items():
        rows.append(["–", cond, "*constant depth*", "–", "–", f"{c['abs_rel']:.3f}", "–", "–"])
    return ([f"{b['steps']} steps at {b['width']}×{b['height']}, batch {b['batch_size']}, tiny preset from random "
             f"weights, at the defaults of that time (per-pixel μ, λ; the wide f(R) head). Mean ± sample std "
             f"(ddof = 1) over seeds. Cov: mean Pearson ρ of AbsRel against β (lower is better). The main, "
             f"Model B and plug-in rows are paired with base (or the host alone), the other tables with "
             f"PhysDepth (+PPM+RCA) of the main table, seed by seed. "
             f"{record('ablation.json')}", ""]
            + table(["table", "condition", "row", "seeds", "val abs_rel", "test abs_rel", "Cov",
                     "test Δ vs reference, per seed"], rows))


TABLES = {f.__name__: f for f in (machine, candidates, accuracy_latency, runtimes, train_step, presets, synthetic,
                                  render_speed,
                                  study_cost, video_memory, demo_load, render_cache, main_job, targets, ceiling,
                                  pretrain, experiment, rerun, mu_decision, ablation, transfer,
                                  main_job_mix, scale_probe, noise_floor, noise_by_sequence, headlights, main_job_sweep,
                                  recipe)}
PLACEHOLDER = re.compile(r"^\{\{(\w+)\}\}$")


def render(template: str) -> str:
    out = []
    for line in template.splitlines():
        m = PLACEHOLDER.match(line.strip())
        if m:
            if m.group(1) not in TABLES:
                raise SystemExit(f"{TEMPLATE}: unknown table {{{{{m.group(1)}}}}}")
            out += TABLES[m.group(1)]()
        else:
            out.append(line)
    return "\n".join(out).rstrip("\n") + "\n"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=OUTPUT)
    ap.add_argument("--check", action="store_true", help="compare with --out instead of writing it")
    args = ap.parse_args()
    text = render(TEMPLATE.read_text(encoding="utf-8"))
    if args.check:
        if not args.out.is_file() or args.out.read_text(encoding="utf-8") != text:
            print(f"{args.out} is not what `python bench/make_benchmarks.py` writes", file=sys.stderr)
            sys.exit(1)
        return
    args.out.write_text(text, encoding="utf-8")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
