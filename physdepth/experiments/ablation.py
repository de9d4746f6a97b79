"""The paper's ablation rows, trained and evaluated at equal budget and seed on the synthetic world.

Each row is a set of config overrides on the same base config. Data for each condition is
rendered once to disk (generic folder format) and shared by all rows, so every row sees exactly
the same frames. Every row trains, then is scored on val (for choosing settings) and on test
(for reporting), and gets its attenuation-study score (Cov) on test. Results are written per row
as they finish, so an interrupted run resumes where it stopped.
"""
from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import time
import traceback
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from physdepth.data.readers.folder import FolderDataset
from physdepth.data.synth.dataset import write_synthetic
from physdepth.errors import UserError
from physdepth.evaluation.evaluate import dataset_protocol, evaluate
from physdepth.evaluation.study import DEFAULT_BETAS, attenuation_study
from physdepth.experiments.seeds import mean_std
from physdepth.files.atomic import write_json_atomic
from physdepth.physics.dark_channel import DarkChannelPrior
from physdepth.runtime import load as runtime_load
from physdepth.training.pretrain import pretrained_overrides
from physdepth.training.reproducibility import git_state

PHYSDEPTH = ["model.use_ppm=true", "loss.rca=1.0"]
BASE = ["model.use_ppm=false", "loss.rca=0"]
DETACHED = [*PHYSDEPTH, "loss.rca_detach_target=true"]
ATTACHED = [*PHYSDEPTH, "loss.rca_detach_target=false"]
# The default before the experiment that decides: per-pixel μ and λ, f(R) from the wide head, d_ES detached.
OLD_DEFAULT = [*DETACHED, "model.mu_mode=pixel", "model.lambda_mode=pixel", "model.fr_head=wide"]
# Model B as the recorded runs of the tables below trained it (ground-truth depth, A = 0.1):
# pinned, so that a seed or row not yet recorded trains what its recorded neighbours did.
AUGMENT = ["data.augment_attenuation=true", "data.augment_depth=gt", "data.augment_airlight=dark"]
# The recipes the `recipe` table compares (all with the same EMA, saved and tested).
RECIPE_EMA = ["train.ema_decay=0.995", "train.select=ema"]
# The main job's recipe (its sweep's winner, today's TrainConfig / LossConfig defaults), pinned so
# that rows recorded with it train the same after a default moves.
MAIN_JOB_RECIPE = ["train.schedule=constant", "train.lr=4e-4", "loss.mask_out_of_view=true", *RECIPE_EMA]
RECIPES = {"constant": ["train.schedule=constant", *RECIPE_EMA],
           "cosine": ["train.schedule=cosine", "train.warmup_steps=50", "train.lr_final_ratio=0.1", *RECIPE_EMA],
           # at the experiment's budget: does it narrow the seed spread too? (Row overrides come
           # after Budget.recipe on the command line, so these win over its LR and unmasked loss.)
           "main-job": MAIN_JOB_RECIPE}
# Splits every row of the physics table is scored on: a night-trained model scored in fog
# measures transfer to air it was not trained in.
TRANSFER_CONDITIONS = ("night", "fog", "night-fog")
# Tables whose rows are scored on every TRANSFER_CONDITIONS split, not only their own.
TRANSFER_TABLES = ("physics", "decide2")
# Model B as fixed: the network's own detached depth, the frame's own airlight.
AUGMENT_FIXED = ["data.augment_attenuation=true", "data.augment_depth=model", "data.augment_airlight=estimate"]
# The next experiment: does a gated attach let RCA help the depth where the plain
# attach hurt it (night val 0.603 attached against 0.354 detached)? The ungated split attach is
# its control: it differs from the gated row by the gate alone (rca_gate=none would also cut the
# PPM's RCA weight to the attach weight).
ATTACH_500 = [*DETACHED, "model.fr_head=trunk", "loss.rca_attach_after=500", "loss.rca_attach_weight=0.1"]
DECIDE2: tuple[tuple[str, list[str]], ...] = (
    ("base", BASE),
    ("+PPM (no RCA)", ["model.use_ppm=true", "loss.rca=0"]),
    ("PhysDepth (trunk f(R); detached)", [*DETACHED, "model.fr_head=trunk"]),
    ("PhysDepth (trunk f(R); attached)", [*ATTACHED, "model.fr_head=trunk"]),
    ("PhysDepth attached from step 500 at weight 0.1 (gate open)", [*ATTACH_500, "loss.rca_gate=open"]),
    ("PhysDepth gated attach (Spearman; from step 500 at weight 0.1)",
     [*ATTACH_500, "loss.rca_gate=spearman", "loss.rca_gate_min=0.5"]),
    ("PhysDepth (local f(R); detached)", [*DETACHED, "model.fr_head=local"]),
    ("Model B (fixed: own depth and airlight)", [*BASE, *AUGMENT_FIXED]),
    ("PhysDepth (trunk f(R); detached) + augment (fixed)", [*DETACHED, "model.fr_head=trunk", *AUGMENT_FIXED]),
)


@dataclass(frozen=True)
class Row:
    """One ablation row: which table it belongs to, its label and its config overrides.
    ``scratch`` rows start from random weights even when the budget names a pretrained start."""

    table: str
    label: str
    overrides: tuple[str, ...]
    condition: str = "night"
    scratch: bool = False

    @property
    def key(self) -> str:
        return f"{self.condition}:{self.table}:{self.label}"


# Lean-model candidates (a faster default): tiny-preset ModelConfig overrides, judged on latency
# (bench/bench_candidates.py) and on night accuracy here (the `speed` table, from scratch).
_LEAN = dict(decoder_block="dw", ppm_resolution="half")
# Names carry no commas: `--rows` takes a comma list of row keys.
SPEED_CANDIDATES: dict[str, dict[str, Any]] = {
    "tiny": {},
    "tiny + PPM half": dict(ppm_resolution="half"),
    "tiny + dw decoder": dict(decoder_block="dw"),
    "mobilenetv4_conv_small + dw + PPM half": dict(encoder="mobilenetv4_conv_small", **_LEAN),
    "mobilenetv4_conv_small + dw + PPM zepto half": dict(encoder="mobilenetv4_conv_small",
                                                       ppm_encoder="convnext_zepto_rms", **_LEAN),
    "efficientnet_lite0 + dw + PPM half": dict(encoder="efficientnet_lite0", **_LEAN),
    "efficientvit_b0 + dw + PPM half": dict(encoder="efficientvit_b0", **_LEAN),
    "fastvit_t8 (folded) + dw + PPM half": dict(encoder="fastvit_t8", **_LEAN),
    "repvit_m0_9 (folded) + dw + PPM half": dict(encoder="repvit_m0_9", **_LEAN),
}


def _rows() -> list[Row]:
    # Ordered by what the claims rest on, so an interrupted run has the key rows first.
    r: list[Row] = []
    add = lambda table, label, ov, cond="night": r.append(Row(table, label, tuple(ov), cond))  # noqa: E731
    # The experiment that decides: from the pretrained start, scored on every
    # transfer split. Ordered by what the verdict rests on, so that a run cut short has it.
    # The Koschmieder inversion needs I0 = exp(gλ − 1) below the airlight (objects darker than
    # the fog): at λ = 1 (I0 = 1.48) almost no pixel inverts and the RCA mask is empty
    # (measured: the first fog run's valid fraction was 0.0). λ = −0.15 starts I0 at 0.30.
    kosch = ["loss.rca_form=koschmieder", "model.fixed_lambda=-0.15"]
    for label, ov, conds in (
            ("base", BASE, ("night", "fog")),
            ("PhysDepth (attached)", ATTACHED, ("night", "fog")),
            ("PhysDepth Koschmieder I0<A (attached)", [*ATTACHED, *kosch], ("fog",)),
            ("PhysDepth (detached)", DETACHED, ("night", "fog")),
            ("PhysDepth Koschmieder I0<A (detached)", [*DETACHED, *kosch], ("fog",)),
            ("Model B (augment-only)", [*BASE, *AUGMENT], ("night", "fog")),
            ("PhysDepth (detached) + augment", [*DETACHED, *AUGMENT], ("night", "fog")),
            ("PhysDepth (attached) + augment", [*ATTACHED, *AUGMENT], ("night", "fog"))):
        for cond in conds:
            add("physics", label, ov, cond)
    for label, ov in (("base (scratch)", BASE), ("PhysDepth (attached) (scratch)", ATTACHED),
                      ("PhysDepth (detached) (scratch)", DETACHED)):
        r.append(Row("physics", label, tuple(ov), "night", scratch=True))
    for cond in ("night", "fog"):
        add("physics", "+PPM", ["model.use_ppm=true", "loss.rca=0"], cond)
        add("physics", "PhysDepth old default (pixel μ λ; wide f(R); detached)", OLD_DEFAULT, cond)
        add("physics", "PhysDepth mu fixed (detached)", [*DETACHED, "model.mu_mode=fixed"], cond)
        # d_R learns detached first (fog: 0.40 at 1000 steps), then pulls gently on the depth.
        add("physics", "PhysDepth attached from step 500 at weight 0.1",
            [*DETACHED, "loss.rca_attach_after=500", "loss.rca_attach_weight=0.1"], cond)
    # The experiment that decides, v2, trains on the training issue's recipe, the main job's: at
    # this budget it halved the night paired sd against the experiment's older recipe (recipe
    # table: 0.017 against 0.036, three seeds) and trained base 0.04 further.
    for label, ov in DECIDE2:
        for cond in ("night", "fog"):
            add("decide2", label, [*ov, *MAIN_JOB_RECIPE], cond)
    for cond in ("night", "fog"):
        add("main", "base", BASE, cond)
        add("main", "+PPM", ["model.use_ppm=true", "loss.rca=0"], cond)
        add("main", "+PPM+RCA (PhysDepth)", PHYSDEPTH, cond)
    # Day: only the two ends, so a regression of the physical parts in clear air would show.
    add("main", "base", BASE, "day")
    add("main", "+PPM+RCA (PhysDepth)", PHYSDEPTH, "day")
    add("blds", "Model B (augment-only)", [*BASE, *AUGMENT])
    add("plugin", "ResNet-18 host alone", ["model.host=resnet18", *BASE])
    add("plugin", "ResNet-18 + plug-in (fusion)", ["model.host=resnet18", "model.plugin_mode=fusion", *PHYSDEPTH])
    add("plugin", "ResNet-18 + plug-in (refine)", ["model.host=resnet18", "model.plugin_mode=refine", *PHYSDEPTH])
    for ch in ("G", "B", "RGB"):
        add("channel", f"PPM input {ch}", [*PHYSDEPTH, f"model.ppm_channels={ch}"])
    # The paper's channel-baseline table (RobotCar night): the base model alone, fed one channel set.
    for ch in ("R", "G", "B", "RG", "RB", "GB", "RGB"):
        add("base_channel", f"base fed {ch}", [*BASE, f"model.input_channels={ch}"])
    for form in ("linear", "quadratic"):
        add("attenuation", form, [*PHYSDEPTH, f"loss.rca_form={form}"])
    add("fr", "R instead of f(R)", [*PHYSDEPTH, "model.ppm_input=r"])
    add("fr", "wide f(R) (stride-8 head)", [*PHYSDEPTH, "model.fr_head=wide"])
    # The default f(R) comes from the trunk (the paper); the local head is "strict radiance":
    # no path from RCA to the features the decoder fuses.
    add("fr", "strict radiance (local f(R))", [*PHYSDEPTH, "model.fr_head=local"])
    add("fr", "local f(R) + fidelity |f(R) − R|", [*PHYSDEPTH, "model.fr_head=local", "loss.rca_fidelity=0.1"])
    add("mu_lambda", "mu fixed", [*PHYSDEPTH, "model.mu_mode=fixed"])
    add("mu_lambda", "mu per-pixel", [*PHYSDEPTH, "model.mu_mode=pixel"])
    add("mu_lambda", "lambda fixed", [*PHYSDEPTH, "model.lambda_mode=fixed"])
    add("mu_lambda", "lambda per-pixel", [*PHYSDEPTH, "model.lambda_mode=pixel"])
    add("mu_lambda", "mu & lambda fixed", [*PHYSDEPTH, "model.mu_mode=fixed", "model.lambda_mode=fixed"])
    add("mu_lambda", "mu & lambda per-pixel", [*PHYSDEPTH, "model.mu_mode=pixel", "model.lambda_mode=pixel"])
    for g in (1.0, 2.0):
        add("g", f"g={g}", [*PHYSDEPTH, f"loss.g={g}"])
    # The training recipe: constant LR against cosine with warm-up, every run with an EMA of
    # the weights (what it saves and is tested with); val logs the trained weights beside the
    # EMA's, so last, best and EMA selection are all read from one run's curve.
    for cond in ("night", "fog"):
        for schedule, ov in RECIPES.items():
            add("recipe", f"base {schedule}", [*BASE, *ov], cond)
            add("recipe", f"PhysDepth {schedule}", [*DETACHED, *ov], cond)
    for name, model in SPEED_CANDIDATES.items():
        add("speed", name, [*PHYSDEPTH, *(f"model.{k}={v}" for k, v in model.items())])
    return r


ROWS = _rows()


@dataclass
class Budget:
    """The equal training budget of every row."""

    steps: int = 600
    height: int = 64
    width: int = 208
    batch_size: int = 4
    sequences: int = 60
    frames: int = 12
    eval_images: int = 48
    study_images: int = 16
    seeds: tuple[int, ...] = (0,)
    repeat_tables: tuple[str, ...] = ("main",)      # tables run for every seed, all conditions
    extra: tuple[str, ...] = field(default_factory=tuple)
    pretrained: str | None = None                   # a `physdepth pretrain` folder: the start of non-scratch rows
    val_every: int = 0                              # validation (learning curve) interval; 0: trainer default
    # The experiment's recipe, measured at its own budget (noise floor, transfer study): the LR
    # and the out-of-view handling it was run with before the main job's defaults moved to
    # 4e-4 and masking (bench/results/main_job_sweep.json, picked at the main job's budget only).
    recipe: tuple[str, ...] = ("train.lr=2e-4", "loss.mask_out_of_view=false")
    record: str | None = None                       # folder of committed per-run results (resume across machines)
    preset: str = "tiny"                            # every row's model preset, whatever `physdepth train`'s default:
                                                    # the recorded tables and the pretrained start are tiny's
    accelerator: str = "cpu"                        # Lightning accelerator of each training (gpu: rows share the card)
    precision: str | None = None                    # Lightning precision, e.g. bf16-mixed; None: the trainer's
    workers: int = 1                                # data-loader workers per training
    render_workers: int = 1                         # processes rendering the synthetic data once
    scenes: str = "canyon"                          # synthetic scene types of every row's data (synth: scenes=)


# A quicker subset (`--rows core`): the main comparison on every condition, Model B, one row
# each of the channel and attenuation-form tables, and the plug-in.
CORE = ("night:main:base", "night:main:+PPM", "night:main:+PPM+RCA (PhysDepth)",
        "fog:main:base", "fog:main:+PPM+RCA (PhysDepth)", "day:main:base",
        "day:main:+PPM+RCA (PhysDepth)", "night:blds:Model B (augment-only)",
        "night:channel:PPM input G", "night:attenuation:quadratic",
        "night:plugin:ResNet-18 host alone", "night:plugin:ResNet-18 + plug-in (fusion)",
        "night:plugin:ResNet-18 + plug-in (refine)")


# The experiment that decides, split in two: core rows on >= 3 seeds, extended rows
# on seed 0 first. Which RCA variant the core carries was chosen on val at seed 0
# (detached or not, whichever val at seed 0 prefers): night val abs_rel 0.354 detached against
# 0.603 attached (bench/results/decide/*-s0.json), so the detached default is repeated and the
# attached variant stays at seed 0. With the local f(R), a detached RCA term reaches no
# parameter the depth depends on (tests/test_physical_prior.py): its depth gain is the PPM's.
PHYSICS_CORE = tuple(f"{c}:physics:{label}" for c in ("night", "fog") for label in (
    "base", "PhysDepth (detached)", "Model B (augment-only)", "PhysDepth (detached) + augment")) + (
    "night:physics:base (scratch)", "night:physics:PhysDepth (detached) (scratch)")


def select(rows: str) -> list[Row]:
    """`all`, `core` (CORE), `physics-core` / `physics-extended` (the deciding experiment's two
    parts), or a comma list of table names / conditions (e.g. `main,channel`) and row keys
    `condition:table:label` (e.g. `night:physics:base`)."""
    if rows == "all":
        return list(ROWS)
    if rows == "core":
        return [r for r in ROWS if r.key in CORE]
    if rows in ("physics-core", "physics-extended"):
        core = rows == "physics-core"
        return [r for r in ROWS if r.table == "physics" and (r.key in PHYSICS_CORE) == core]
    wanted = set(rows.split(","))
    keys = {w for w in wanted if ":" in w}
    known = {r.table for r in ROWS} | {r.condition for r in ROWS}
    unknown = (wanted - keys - known) | (keys - {r.key for r in ROWS})
    if unknown:
        raise UserError(f"--rows: unknown table, condition or row {', '.join(sorted(unknown))} "
                        f"(known: {', '.join(sorted(known))}, a row key condition:table:label, or all)")
    return [r for r in ROWS if r.table in wanted or r.condition in wanted or r.key in keys]


def prepare_data(out: Path, condition: str, budget: Budget) -> Path:
    """Render the condition's train / val / test frames of the budget's scene types once
    (skipped when already there)."""
    # The canyon's folder keeps its old name, so that runs recorded before scene types existed
    # find their data again.
    scenes = "" if budget.scenes == "canyon" else f"-{ascii_name(budget.scenes)}"
    root = out / "data" / f"{condition}{scenes}-{budget.width}x{budget.height}"
    if not (root / "test.txt").is_file():
        write_synthetic(root, condition=condition, sequences=budget.sequences, frames=budget.frames,
                        width=budget.width, height=budget.height, seed=1000,
                        workers=budget.render_workers, scenes=budget.scenes)
    return root


# Greek letters of row labels, spelled out in file names (which are ASCII only).
_SPELLED = {"μ": "mu", "µ": "mu", "λ": "lambda", "Λ": "lambda", "β": "beta", "τ": "tau"}


def ascii_name(text: str) -> str:
    """``text`` as a file-name part: Greek letters spelled out, every run of other characters
    than ASCII letters and digits one dash, no dash at either end, lower case."""
    spelled = "".join(_SPELLED.get(c, c) for c in text)
    return re.sub(r"[^A-Za-z0-9]+", "-", spelled).strip("-").lower()


def _row_dir(out: Path, row: Row, seed: int, scenes: str = "canyon") -> Path:
    """The run folder of a row and seed; its name is also the record's (the scene types named
    unless the canyon, so that recorded canyon runs keep their names)."""
    where = "" if scenes == "canyon" else f"-{scenes}"
    return out / "runs" / f"{ascii_name(f'{row.condition}{where}-{row.table}-{row.label}')}-s{seed}"


def _record_path(budget: Budget, run_dir: Path) -> Path | None:
    return Path(budget.record) / f"{run_dir.name}.json" if budget.record else None


def start_overrides(row: Row, budget: Budget) -> list[str]:
    """The weight files a row starts from: the pretrained folder's, unless the row is scratch
    (a plug-in row's host takes its encoder and PPM, not the depth head)."""
    if row.scratch or not budget.pretrained:
        return []
    host = next((o.split("=", 1)[1] for o in row.overrides if o.startswith("model.host=")), None)
    return pretrained_overrides(budget.pretrained, host)


def train_command(row: Row, seed: int, data_root: Path, run_dir: Path, budget: Budget) -> list[str]:
    """The `physdepth train` command line of one row and seed (with --resume when the run has a
    checkpoint but no final weights)."""
    cmd = [sys.executable, "-m", "physdepth", "train", "--data", f"folder:{data_root}",
           "--out", str(run_dir), "--max-steps", str(budget.steps), "--height", str(budget.height),
           "--width", str(budget.width), "--batch-size", str(budget.batch_size), "--seed", str(seed),
           "--no-eval", "--no-progress", "--accelerator", budget.accelerator, "--devices", "1",
           *(["--precision", budget.precision] if budget.precision else []),
           f"train.checkpoint_every={max(50, budget.steps // 4)}", f"data.num_workers={budget.workers}",
           f"train.val_every={budget.val_every}", f"model.preset={budget.preset}",
           *start_overrides(row, budget), *budget.recipe,
           *row.overrides, *budget.extra]
    if (run_dir / "checkpoints" / "last.ckpt").is_file() and not (run_dir / "model.safetensors").is_file():
        cmd.append("--resume")
    return cmd


def run_row(row: Row, seed: int, data_root: Path | dict, run_dir: Path, budget: Budget, threads: int) -> dict:
    """Train one row in a subprocess (its own torch threads), then score it; returns its result.

    ``data_root`` is the row's condition folder, or {condition: folder} for rows of the
    TRANSFER_TABLES, which are also scored on the other conditions' test splits. A result already in
    ``run_dir`` or in the budget's record folder is returned without training."""
    roots = data_root if isinstance(data_root, dict) else {row.condition: data_root}
    data_root = roots[row.condition]
    result_path = run_dir / "result.json"
    record = _record_path(budget, run_dir)
    for done in (result_path, record):
        if done is not None and done.is_file():
            return json.loads(done.read_text())
    t0 = time.time()
    cmd = train_command(row, seed, data_root, run_dir, budget)
    trained_here = not (run_dir / "model.safetensors").is_file()
    if trained_here:
        env = dict(os.environ, OMP_NUM_THREADS=str(threads))
        run_dir.mkdir(parents=True, exist_ok=True)
        with open(run_dir / "train.log", "w") as log:
            proc = subprocess.run(cmd, stdout=log, stderr=subprocess.STDOUT, env=env)
        if proc.returncode != 0:
            raise RuntimeError(f"row {row.key} seed {seed} failed: see {run_dir / 'train.log'}")
    # Trained by an earlier call that stopped before scoring: its last launch's wall time, from
    # the config it wrote at the start to the weights it wrote at the end.
    train_s = (time.time() - t0 if trained_here else
               (run_dir / "model.safetensors").stat().st_mtime - (run_dir / "config.yaml").stat().st_mtime)
    transfer = {c: r for c, r in roots.items() if c != row.condition} if row.table in TRANSFER_TABLES else {}
    result = {"row": row.key, "table": row.table, "label": row.label, "condition": row.condition,
              "scenes": budget.scenes, "seed": seed, "overrides": list(row.overrides), "scratch": row.scratch,
              "pretrained": bool(start_overrides(row, budget)), "train_seconds": round(train_s, 1),
              **score_run(run_dir, data_root, budget, transfer),
              "curve": learning_curve(run_dir), "resumed": was_resumed(run_dir),
              # the code that scored it (and, unless resumed across a change, trained it)
              "code": git_state()}
    write_json_atomic(result_path, result)
    if record is not None:
        write_json_atomic(record, result)
    return result


def was_resumed(run_dir: Path) -> bool:
    """Whether the run's last training launch continued from a checkpoint (Lightning says so in
    train.log). The training continues exactly (tests/test_determinism.py); what a break cost
    runs trained before `keep_earlier_metrics` existed is the learning curve logged before it."""
    log = run_dir / "train.log"
    return log.is_file() and "Restored all states from the checkpoint" in log.read_text(errors="replace")


def learning_curve(run_dir: Path) -> list[dict]:
    """Validation points logged during training: step, val abs_rel and, with a PPM, d_R's own
    val abs_rel. Read from logs/metrics.csv and, for a resumed run, the parts logged before each
    break (metrics.part1.csv, ...), in order; a step logged twice keeps its later value."""
    import csv
    logs = run_dir / "logs"
    parts = sorted(logs.glob("metrics.part*.csv"), key=lambda p: int(p.stem.removeprefix("metrics.part")))
    points: dict[int, dict] = {}
    for path in [*parts, logs / "metrics.csv"]:
        if not path.is_file():
            continue
        with open(path) as f:
            for line in csv.DictReader(f):
                if line.get("val/abs_rel"):
                    point = {"step": int(line["step"]), "val_abs_rel": float(line["val/abs_rel"])}
                    if line.get("val/abs_rel_raw"):   # with an EMA: the trained weights' own score
                        point["val_abs_rel_raw"] = float(line["val/abs_rel_raw"])
                    if line.get("val/d_r_abs_rel"):
                        point["val_d_r_abs_rel"] = float(line["val/d_r_abs_rel"])
                    points[point["step"]] = point
    return [points[s] for s in sorted(points)]


def score_split(predict_fn: Any, data_root: Path, split: str, budget: Budget, images: int | None = None,
                name: str | None = None) -> Any:
    """The EvalResult (per image and mean) of ``predict_fn`` on the first ``images`` of a split
    of an ablation data folder (None: all of them), as the experiment scores its rows."""
    import torch

    ds = FolderDataset(data_root, split, budget.height, budget.width, with_sources=False)
    subset = ds if images is None else torch.utils.data.Subset(ds, range(min(len(ds), images)))
    proto = dataset_protocol(f"folder:{data_root}", split, gt_source="synthetic z-depth")
    return evaluate(predict_fn, subset, proto, batch_size=8, progress=False, name=name)


def _score(predict_fn: Any, data_root: Path, split: str, budget: Budget, name: str | None = None
           ) -> dict[str, float]:
    """Mean Eigen metrics of ``predict_fn`` on the first ``budget.eval_images`` of a split."""
    return score_split(predict_fn, data_root, split, budget, budget.eval_images, name).mean


def score_run(run_dir: Path, data_root: Path, budget: Budget,
              transfer: dict[str, Path] | None = None) -> dict[str, Any]:
    """val + test Eigen metrics and the test attenuation-study score of a finished run; with a
    PPM that has RCA outputs, d_R's own metrics (``d_r``); with ``transfer`` ({condition:
    folder}), test metrics on those conditions too (``transfer``, and ``d_r_transfer``)."""
    predictor = runtime_load.load(run_dir)
    out: dict[str, Any] = {split: _score(predictor, data_root, split, budget) for split in ("val", "test")}
    physics = predictor.physics_predictor() if predictor.has_physics else None
    if physics is not None:
        out["d_r"] = {split: _score(physics, data_root, split, budget) for split in ("val", "test")}
    if transfer:
        out["transfer"] = {c: _score(predictor, root, "test", budget) for c, root in transfer.items()}
        if physics is not None:
            out["d_r_transfer"] = {c: _score(physics, root, "test", budget) for c, root in transfer.items()}
    ds = FolderDataset(data_root, "test", budget.height, budget.width, with_sources=False)
    study = attenuation_study({"row": predictor}, ds, DEFAULT_BETAS, max_images=budget.study_images,
                              progress=False, level_batch=4)
    row = study.models["row"].to_dict()
    row.pop("per_image")
    out["study"] = row
    return out


def dcp_reference(data_root: Path, budget: Budget) -> dict[str, float]:
    """Test metrics of the training-free dark-channel-prior depth (median scaled)."""
    return _score(DarkChannelPrior(), data_root, "test", budget, name="dcp")


def constant_reference(data_root: Path, budget: Budget) -> dict[str, float]:
    """Test abs_rel of a constant depth map (median scaling makes its value irrelevant): the
    level a row must beat to have learned any structure at all."""
    import torch

    def constant(image: torch.Tensor) -> torch.Tensor:
        return torch.ones_like(image[:, :1])
    return _score(constant, data_root, "test", budget, name="constant")


def run_ablation(out: str | Path, rows: list[Row], budget: Budget, jobs: int = 1,
                 threads: int | None = None) -> list[dict]:
    """Run every row (and its seeds) with `jobs` trainings at a time, each on `threads` torch
    threads (default: the cores shared out); returns all results."""
    out = Path(out)
    conditions = sorted({r.condition for r in rows}
                        | (set(TRANSFER_CONDITIONS) if any(r.table in TRANSFER_TABLES for r in rows) else set()))
    roots = {c: prepare_data(out, c, budget) for c in conditions}
    tasks = []
    for row in rows:
        seeds = budget.seeds if row.table in budget.repeat_tables else budget.seeds[:1]
        tasks += [(row, s) for s in seeds]
    # Seed-major order: every row's first seed before any row's second, so a run cut short
    # still has whole paired comparisons.
    order = {s: i for i, s in enumerate(budget.seeds)}
    tasks.sort(key=lambda t: order[t[1]])
    threads = threads or max(1, (os.cpu_count() or 2) // jobs)
    print(f"ablation: {len(tasks)} trainings of {budget.steps} steps at {budget.width}x{budget.height}, "
          f"{jobs} at a time with {threads} thread(s) each → {out}")

    def one(task):
        row, seed = task
        t = time.time()
        root = roots if row.table in TRANSFER_TABLES else roots[row.condition]
        run_dir = _row_dir(out, row, seed, budget.scenes)
        try:
            res = run_row(row, seed, root, run_dir, budget, threads)
        except Exception as err:           # one broken row must not hide the others' results
            run_dir.mkdir(parents=True, exist_ok=True)
            (run_dir / "error.log").write_text(traceback.format_exc())
            failure = {"row": row.key, "seed": seed, "error": f"{type(err).__name__}: {err}",
                       "log": str(run_dir / "error.log")}
            say(f"  FAILED {row.key} seed {seed}: {failure['error']} (traceback: {failure['log']})")
            return failure
        say(f"  done {row.key} seed {seed}: test abs_rel {res['test']['abs_rel']:.4f} "
            f"({time.time() - t:.0f} s)")
        return res

    def say(line: str) -> None:
        """One finished run: its line above the bar (flushed: a log shows it now), one tick."""
        bar.write(line)
        sys.stdout.flush()
        bar.update(1)
    from tqdm.auto import tqdm
    # The trainings run with --no-progress: this bar counts them (with its ETA); the lines
    # above it name each one as it finishes.
    with tqdm(total=len(tasks), desc="ablation", unit="run") as bar, \
            ThreadPoolExecutor(max_workers=jobs) as pool:
        outcomes = list(pool.map(one, tasks))
    results = [r for r in outcomes if "error" not in r]
    failures = [r for r in outcomes if "error" in r]
    constants = {c: constant_reference(root, budget) for c, root in roots.items()}
    dcp = {c: dcp_reference(root, budget) for c, root in roots.items()}
    write_json_atomic(out / "ablation.json", {"budget": budget.__dict__, "constant": constants,
                                              "dcp": dcp, "results": results, "failed": failures})
    if failures:
        raise RunsFailed(failures, results, len(tasks))
    return results


class RunsFailed(RuntimeError):
    """Some runs of an ablation failed; the others finished and are in ``results``."""

    def __init__(self, failures: list[dict], results: list[dict], total: int) -> None:
        self.failures, self.results = failures, results
        super().__init__(f"{len(failures)} of {total} runs failed: " + "; ".join(
            f"{f['row']} seed {f['seed']} ({f['error']}; traceback in {f['log']})" for f in failures))


TABLE_TITLES = {
    "physics": "The experiment that decides: from the day-pretrained start unless marked scratch",
    "decide2": "The next experiment: gated attach, fixed Model B; pretrained start, transfer-scored",
    "base_channel": "Base model alone fed one channel set (the paper's channel baseline, RobotCar night)",
    "main": "Base vs +PPM vs +PPM+RCA (the paper's RobotCar night ablation)",
    "channel": "PPM input channel (the paper's channel table); reference row: R = PhysDepth in the main table",
    "attenuation": "Attenuation function (the paper's attenuation-function table); reference: exponential = PhysDepth",
    "fr": "f(R) vs R (the paper's R-and-f(R) table); reference: local f(R) = PhysDepth",
    "mu_lambda": "mu and lambda each fixed / global / per-pixel; reference: global mu, lambda = PhysDepth",
    "g": "g values; reference: g = 1.3938 = PhysDepth",
    "blds": "Cov of Model A / B / C (the paper's study ablation): A = base, C = PhysDepth (main table)",
    "plugin": "Plug-in on a Monodepth2-style ResNet-18 host (the paper's plug-in table)",
    "recipe": "Training recipe: constant LR vs cosine with warm-up, both with an EMA of the weights",
    "speed": "Lean candidates for a faster default, PhysDepth from scratch; latency: bench/bench_candidates.py",
}


# The row each table's other rows are compared with on the same seed.
TABLE_REFERENCE = {"main": "base", "plugin": "ResNet-18 host alone", "physics": "base", "decide2": "base",
                   "speed": "tiny"}


def _stat(values: list[float]) -> str:
    values = [v for v in values if v is not None]
    if not values:
        return "–"
    if len(values) == 1:
        return f"{values[0]:.4f}"
    mean, std = mean_std(values)
    return f"{mean:.4f} ± {std:.4f}"


def _collapsed(result: dict, constant_abs_rel: float | None) -> bool:
    """A run that predicts a constant map: the study finds every map constant, or its test
    abs_rel equals the constant map's to within 1e-3 (nearly constant maps, whose Cov would be
    rank noise)."""
    if result["study"].get("n_scored", 1) == 0:
        return True
    return constant_abs_rel is not None and abs(result["test"]["abs_rel"] - constant_abs_rel) < 1e-3


def paired_deltas(rows: dict[str, list[dict]], reference: str = "base") -> dict[str, list[tuple[int, float]]]:
    """Test abs_rel of each row minus the reference row's on the same seed (same data order and
    initialisation): {label: [(seed, delta), ...]} for the rows that share seeds with it."""
    ref = {r["seed"]: r["test"]["abs_rel"] for r in rows.get(reference, [])}
    out: dict[str, list[tuple[int, float]]] = {}
    for label, rs in rows.items():
        if label == reference:
            continue
        pairs = [(r["seed"], r["test"]["abs_rel"] - ref[r["seed"]]) for r in rs if r["seed"] in ref]
        if pairs:
            out[label] = sorted(pairs)
    return out


def format_report(results: list[dict], budget: Budget,
                  constants: dict[str, dict[str, float]] | None = None) -> str:
    """Markdown tables: one per ablation table, rows × (val abs_rel, test metrics, Cov); with
    ``constants`` ({condition: metrics}) each table ends with the constant-depth reference."""
    from collections import defaultdict
    groups: dict[tuple[str, str], dict[str, list[dict]]] = defaultdict(lambda: defaultdict(list))
    for res in results:
        groups[(res["table"], res["condition"])][res["label"]].append(res)
    lines = [f"Budget: {budget.steps} steps, batch {budget.batch_size}, {budget.width}×{budget.height}, "
             f"{budget.preset} preset, "
             + ("rows from the day-pretrained start unless marked scratch" if budget.pretrained else "random init")
             + f", Adam 2e-4, {budget.accelerator}; data: synthetic "
             f"({budget.sequences} sequences × {budget.frames} frames "
             f"per condition, seed 1000), {budget.eval_images} val / test images, study on "
             f"{budget.study_images} test images, β = 0…0.05 (11 levels). Metrics: median scaling, 0.001–80 m. "
             "Values with ± are mean ± sample std (ddof = 1) over seeds; Cov is averaged over the seeds that did not "
             "collapse to a constant map (`collapsed`), for which it is undefined.", ""]
    for (table, cond), rows in groups.items():
        lines += [f"### {TABLE_TITLES.get(table, table)} — {cond}", "",
                  "| row | seeds | collapsed | val abs_rel | test abs_rel | test sq_rel | test rmse | test a1 | Cov (mean ρ) | train s |",
                  "|---|---|---|---|---|---|---|---|---|---|"]
        const = constants.get(cond, {}).get("abs_rel") if constants else None
        for label, rs in rows.items():
            scored = [r for r in rs if not _collapsed(r, const)]
            collapsed = len(rs) - len(scored)
            lines.append(
                f"| {label} | {len(rs)} | {collapsed} | {_stat([r['val']['abs_rel'] for r in rs])} | "
                f"{_stat([r['test']['abs_rel'] for r in rs])} | {_stat([r['test']['sq_rel'] for r in rs])} | "
                f"{_stat([r['test']['rmse'] for r in rs])} | {_stat([r['test']['a1'] for r in rs])} | "
                f"{_stat([r['study']['score'] for r in scored])} | "
                f"{sum(r['train_seconds'] for r in rs) / len(rs):.0f} |")
        if constants and cond in constants:
            c = constants[cond]
            lines.append(f"| *constant depth (reference)* | – | – | – | {c['abs_rel']:.4f} | {c['sq_rel']:.4f} | "
                         f"{c['rmse']:.4f} | {c['a1']:.4f} | – | – |")
        reference = TABLE_REFERENCE.get(table)
        for label, pairs in (paired_deltas(rows, reference) if reference else {}).items():
            deltas = ", ".join(f"{d:+.4f} (seed {seed})" for seed, d in pairs)
            lines.append(f"\n{label} − {reference}, test abs_rel on the same seed: {deltas}")
        lines.append("")
    return "\n".join(lines)
