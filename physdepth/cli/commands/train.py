"""`physdepth train`: train, then evaluate on the test split and write a few predictions."""
from __future__ import annotations

import argparse
import logging
import time
from pathlib import Path
from typing import Any

from physdepth.config import Config, ConfigError, apply_overrides, apply_preset, load_config
from physdepth.data import registry
from physdepth.data.registry import parse_spec
from physdepth.data.synth.cache import resolve_cache_dir
from physdepth.errors import UserError
from physdepth.evaluation.evaluate import dataset_protocol, evaluate, format_table
from physdepth.files.atomic import check_output_dir, write_json_atomic
from physdepth.files.depthmaps import colorize_depth, save_png
from physdepth.models.encoders import fetch_hub_weights
from physdepth.models.zoo import with_start
from physdepth.runtime import load as runtime_load
from physdepth.training import reproducibility
from physdepth.training.reproducibility import run_record

log = logging.getLogger(__name__)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", help="YAML config (sections model, loss, data, train)")
    p.add_argument("--preset", help="model preset: lite (default), tiny, vit-tiny, vitb32, vitb16, convnext-t, midas")
    p.add_argument("--data", help="synth:night (default) | synth:fog | folder:DIR | kitti:DIR | robotcar:DIR | nuscenes:DIR")
    p.add_argument("--max-steps", type=int, help="optimizer steps (default 600)")
    p.add_argument("--out", default="runs/physdepth", help="run directory (default runs/physdepth)")
    p.add_argument("--resume", action="store_true", help="continue from OUT/checkpoints/last.ckpt")
    p.add_argument("--batch-size", type=int)
    p.add_argument("--height", type=int)
    p.add_argument("--width", type=int)
    p.add_argument("--seed", type=int)
    p.add_argument("--threads", type=int,
                   help="torch CPU threads (default: torch's, one per core); results depend on it")
    p.add_argument("--accelerator", help="cpu | gpu | auto (Lightning)")
    p.add_argument("--devices", help="number of devices, e.g. 2 (Lightning)")
    p.add_argument("--strategy", help="auto | ddp | ddp_spawn | fsdp (Lightning)")
    p.add_argument("--num-nodes", type=int, help="nodes for multi-node DDP (Lightning)")
    p.add_argument("--precision", help="32-true | bf16-mixed | 16-mixed (Lightning)")
    p.add_argument("--no-eval", action="store_true", help="skip the test-split evaluation after training")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("overrides", nargs="*", metavar="section.key=value",
                   help="config overrides, e.g. loss.rca=0 model.use_ppm=false")


def config_from_args(args: argparse.Namespace) -> Config:
    """The run's config: file (or defaults) ← preset ← flags ← key=value overrides."""
    try:
        cfg = load_config(args.config) if args.config else Config()
        if args.preset:
            apply_preset(cfg, args.preset)
        flags = {("data", "spec"): args.data, ("train", "max_steps"): args.max_steps,
                 ("data", "batch_size"): args.batch_size, ("data", "height"): args.height,
                 ("data", "width"): args.width, ("train", "seed"): args.seed,
                 ("train", "threads"): getattr(args, "threads", None),
                 ("train", "accelerator"): args.accelerator, ("train", "devices"): args.devices,
                 ("train", "strategy"): args.strategy, ("train", "num_nodes"): args.num_nodes,
                 ("train", "precision"): args.precision}
        apply_overrides(cfg, [f"{s}.{k}={v}" for (s, k), v in flags.items() if v is not None])
        apply_overrides(cfg, args.overrides)
    except ConfigError as exc:
        raise UserError(str(exc)) from None
    validate(cfg)
    return cfg


def validate(cfg: Config) -> None:
    """Refuse values that would fail later, deep inside training."""
    d, t = cfg.data, cfg.train
    for name, value in (("data.height", d.height), ("data.width", d.width), ("data.batch_size", d.batch_size),
                        ("train.max_steps", t.max_steps), ("train.checkpoint_every", t.checkpoint_every)):
        if value <= 0:
            raise UserError(f"{name}={value}: must be positive")
    if d.height < 32 or d.width < 32:
        raise UserError(f"data.height/width={d.height}x{d.width}: must be at least 32x32")
    if not t.lr > 0:
        raise UserError(f"train.lr={t.lr}: must be positive")
    if t.threads < 0:
        raise UserError(f"train.threads={t.threads}: must be 0 (torch's default) or positive")
    parse_spec(d.spec)


def run(args: argparse.Namespace) -> int:
    started = time.monotonic()
    cfg = config_from_args(args)
    # train.start resolved now: a bad one is refused before anything is written, and
    # metrics.json records the same config (weight files included) as config.yaml
    cfg, start = with_start(cfg)
    run_dir = check_output_dir(args.out, "--out")
    # model.*_weights=timm: download once (or find in the cache) now, so that offline without a
    # cache the run is refused before its folder is written.
    fetch_hub_weights(cfg.model)
    # Lazy on purpose: after the cheap checks, as importing Lightning takes seconds.
    from physdepth.training.module import NonFiniteLossError, fit
    ckpts = run_dir / "checkpoints"
    if not args.resume and ckpts.is_dir() and any(ckpts.iterdir()):
        raise UserError(f"{run_dir}: already holds checkpoints; pass --resume to continue it or choose another --out")
    # Open the training data first: a bad dataset is refused before anything is written.
    registry.build_dataset(cfg.data.spec, "train", cfg.data.height, cfg.data.width, with_sources=True,
                  num_samples=cfg.data.train_samples, seed=cfg.train.seed,
                  cache_dir=resolve_cache_dir(cfg.data.cache_dir), cache_max_gb=cfg.data.cache_max_gb)
    print(f"physdepth train: preset {cfg.model.preset}, data {cfg.data.spec}, "
          f"{cfg.data.width}x{cfg.data.height}, batch {cfg.data.batch_size}, {cfg.train.max_steps} steps"
          f"{', from ' + _start_name(start) if start else ''} → {run_dir}")
    # The code the run trains with, read before it trains: a checkout moved during a long run
    # (a worktree switched to another commit) must not relabel it.
    code = reproducibility.git_state()
    fit_start = time.monotonic()
    try:
        weights = fit(cfg, run_dir, resume=args.resume, progress=not args.no_progress)
    except NonFiniteLossError as exc:
        raise UserError(f"{exc} (resume with --resume from {run_dir / 'checkpoints' / 'last.ckpt'})") from None
    train_s = time.monotonic() - fit_start
    import lightning.fabric.utilities.rank_zero as rz
    if getattr(rz.rank_zero_only, "rank", 0) != 0:
        return 0
    print(f"weights: {weights}")
    if not args.no_eval:
        import torch
        record = {"threads": torch.get_num_threads(), "train_s": train_s, "started": started,
                  "resumed": bool(args.resume), "global_step": _global_step(weights), "git": code}
        evaluate_run(run_dir, cfg, record)
    return 0


def _global_step(weights: Path) -> int | None:
    """The step count the final weights were saved at (their metadata), None if unreadable."""
    try:
        from safetensors import safe_open
        with safe_open(str(weights), framework="pt") as f:
            return int((f.metadata() or {}).get("global_step"))
    except (OSError, TypeError, ValueError):
        return None


def _start_name(start: dict) -> str:
    """How the first line names a start: auto by the shipped start it chose (its folder's
    name), anything else as given (a shipped start's name or a pretrain folder)."""
    return Path(start["folder"]).name if start["start"] == "auto" else start["start"]


def _metadata_record(weights: Path, key: str) -> dict | None:
    """A JSON record of the weights' metadata: "selected" (train.select: {"mode", "step",
    "val_abs_rel", ...}) or "start" (train.start: {"start", "folder", "sha256"}); None for
    weights written without it (or a run that started from nothing)."""
    try:
        import json

        from safetensors import safe_open
        with safe_open(str(weights), framework="pt") as f:
            value = json.loads((f.metadata() or {})[key])
        return value if isinstance(value, dict) else None
    except (OSError, KeyError, TypeError, ValueError):
        return None


def evaluate_run(run_dir: Path, cfg: Config, record: dict[str, Any] | None = None) -> dict:
    """Evaluate the finished run on the test split, print the table, write metrics.json and a
    few colour-mapped predictions under run_dir/predictions.

    ``record`` ({"threads", "train_s", "started" (time.monotonic()), "resumed", "global_step",
    "git": the code's state when training began})
    describes the training just done: metrics.json then holds under "run" what the numbers
    depend on (seed, threads, workers, deterministic flag, versions, machine, resolved config)
    and the wall time (physdepth.training.reproducibility.run_record).
    """
    import numpy as np

    predictor = runtime_load.load(run_dir)
    protocol = dataset_protocol(cfg.data.spec, "test", default_max_depth=cfg.train.eval_max_depth)
    try:
        dataset = registry.build_dataset(cfg.data.spec, "test", cfg.data.height, cfg.data.width,
                                with_sources=False, num_samples=cfg.data.test_samples,
                                seed=cfg.train.seed, cache_dir=resolve_cache_dir(cfg.data.cache_dir),
                                cache_max_gb=cfg.data.cache_max_gb)
    except UserError as exc:
        print(f"no test split to evaluate on ({exc})")
        return {}
    result = evaluate(predictor, dataset, protocol, batch_size=cfg.data.batch_size)
    print(format_table(result, protocol))
    summary = result.to_dict()
    for key in ("selected", "start"):   # what the evaluated weights are, where they began
        value = _metadata_record(run_dir / "model.safetensors", key)
        if value is not None:
            summary[key] = value
    if record is not None:
        summary["run"] = run_record(cfg.to_dict(), threads=record["threads"], train_s=record["train_s"],
                                    total_s=time.monotonic() - record["started"],
                                    resumed=record["resumed"], global_step=record["global_step"],
                                    git=record["git"])
    write_json_atomic(run_dir / "metrics.json", summary)
    pred_dir = run_dir / "predictions"
    for i in range(min(cfg.train.predictions_to_write, len(dataset))):
        sample = dataset[i]
        depth = predictor(sample["image"][None])[0, 0].numpy()
        rgb = (sample["image"].permute(1, 2, 0).numpy() * 255).astype(np.uint8)
        gt = sample["depth"][0].numpy()
        panels = [rgb, colorize_depth(depth)]
        if gt.shape == depth.shape and (gt > 0).any():
            panels.append(colorize_depth(gt))
        save_png(pred_dir / f"{i:03d}_{sample['name'].replace('/', '_')}.png", np.concatenate(panels, axis=0))
    print(f"metrics: {run_dir / 'metrics.json'}  predictions: {pred_dir}/ (rows: image, prediction, ground truth)")
    return summary
