"""Training on Lightning: a thin LightningModule that wires data, model and losses from the library.

DDP across GPUs / nodes, checkpoint / resume, progress bars and loggers come from Lightning.
The data order is a pure function of (seed, step), so `--resume` continues exactly.
"""
from __future__ import annotations

import logging
import math
from pathlib import Path
from typing import Any

import lightning as L
import torch

from .config import Config, config_from_dict
from .data.registry import build_dataset
from .data.sampler import ResumableSampler
from .errors import UserError
from .signals import keep_fatal_signal_handlers
from .losses.objective import compute_losses, loss_config_at
from .build import build_model

log = logging.getLogger(__name__)
CONFIG_KEY = "physdepth_config"
RNG_KEY = "physdepth_rng_state"


class NonFiniteLossError(RuntimeError):
    """Too many non-finite losses in a row: training stopped before weights were corrupted."""


# A depth map whose log varies by less than this (about ±5 %) carries no scene structure.
FLAT_LOG_STD = 0.05


def flat_map_message(log_depth_std: float, median_depth: float, min_depth: float,
                     max_depth: float) -> str | None:
    """A warning when validation depth maps have collapsed (flat, or on the range's floor or
    ceiling), else None. Such a run scores like a constant map: more steps rarely rescue it."""
    where = ""
    if median_depth >= 0.95 * max_depth:
        where = f" at the {max_depth:g} m ceiling"
    elif median_depth <= 1.05 * min_depth:
        where = f" at the {min_depth:g} m floor"
    if log_depth_std >= FLAT_LOG_STD and not where:
        return None
    return (f"validation depth has collapsed to a flat map{where} (median {median_depth:.3g} m, "
            f"std of log depth {log_depth_std:.3f}): try another train.seed, local pretrained "
            "weights (model.encoder_weights) or a lower train.lr")


class PhysDepthModule(L.LightningModule):
    """Self-supervised training of PhysDepth: photometric + RCA + velocity + smoothness."""

    def __init__(self, physdepth_config: dict[str, Any]):
        super().__init__()
        # Saved as plain types so checkpoints load with torch.load(weights_only=True).
        self.save_hyperparameters({CONFIG_KEY: physdepth_config})
        self.cfg: Config = config_from_dict(physdepth_config)
        self.model = build_model(self.cfg)
        self.resume_step = 0
        self.nonfinite_in_row = 0
        self.nonfinite_total = 0
        self._pending_rng: dict | None = None
        self._val_log_depth: list[torch.Tensor] = []

    # ------------------------------------------------------------------ steps
    def forward(self, image: torch.Tensor):
        return self.model(image)

    def _network_input(self, batch: dict) -> torch.Tensor:
        """Model B of tab:blds_ablation: the depth network sees the target frame through
        thickened air (beta ~ U[0, max]); the photometric loss still compares clean frames."""
        image = batch["image"]
        if not self.cfg.data.augment_attenuation:
            return image
        from .study import attenuate
        with torch.no_grad():
            depth = batch["depth"]
            if isinstance(depth, (list, tuple)):  # native GT sizes that differ (collate_samples)
                depth = torch.cat([_resize_nearest(d[None], image.shape[-2:]) for d in depth])
            else:
                depth = _resize_nearest(depth, image.shape[-2:])
            has_gt = batch["has_depth"].view(-1, 1, 1, 1)
            if not bool(has_gt.all()):
                own = self.model(image).depth.detach()
                depth = torch.where(has_gt, depth, own)
            beta = torch.rand(image.shape[0]).mul(self.cfg.data.augment_max_beta).tolist()
            holes = self.hole_depth()
            return torch.stack([attenuate(img, d, b, max_depth=holes)
                                for img, d, b in zip(image, depth, beta)]).clamp(0, 1)

    def hole_depth(self) -> float:
        """Depth Model B's attenuation gives to holes in the ground truth (sky, beyond the sensor):
        the cap of the protocol this data is evaluated and studied under (RobotCar 50 m, KITTI
        80 m, else train.eval_max_depth), as in the study, not the network's model.max_depth."""
        if getattr(self, "_hole_depth", None) is None:
            from .data.registry import default_protocol
            proto = default_protocol(self.cfg.data.spec)
            self._hole_depth = float(proto.get("max_depth", self.cfg.train.eval_max_depth))
        return self._hole_depth

    def training_step(self, batch: dict, batch_idx: int):
        if self.cfg.data.flip:
            # Mirror half the samples (Monodepth2's augmentation, K kept consistent). Drawn from
            # torch's RNG, whose state the checkpoint keeps: a resumed run flips the same samples.
            from .data.transforms import hflip_batch
            batch = hflip_batch(batch, torch.rand(batch["image"].shape[0]) < 0.5)
        output = self.model(self._network_input(batch))
        axisangle, translation = self.model.pose(batch["image"], batch["sources"])
        result = compute_losses(batch, output, axisangle, translation,
                                loss_config_at(self.cfg.loss, self.global_step),
                                min_depth=self.cfg.model.min_depth, max_depth=self.cfg.model.max_depth)
        loss = result["loss"]
        if not torch.isfinite(loss):
            # Skip the step: returning None makes Lightning skip backward and the optimizer.
            self.nonfinite_in_row += 1
            self.nonfinite_total += 1
            log.warning("non-finite loss at step %d (%d in a row, %d in all): step skipped",
                        self.global_step, self.nonfinite_in_row, self.nonfinite_total)
            if self.nonfinite_in_row >= self.cfg.train.max_nonfinite:
                raise NonFiniteLossError(
                    f"{self.nonfinite_in_row} non-finite losses in a row at step {self.global_step}: "
                    "stopped (lower train.lr or check the data); last good checkpoint is kept")
            return None
        self.nonfinite_in_row = 0
        bs = batch["image"].shape[0]
        self.log("train/loss", loss.detach(), prog_bar=True, batch_size=bs)
        self.log_dict({f"train/{k}": v for k, v in result["terms"].items()}, batch_size=bs)
        return loss

    def _val_abs_rel(self, pred: torch.Tensor, gt: torch.Tensor) -> tuple[torch.Tensor, float | None]:
        """One (1, H, W) prediction resized (bilinear) to its (1, Hg, Wg) ground truth, and its
        abs_rel there (None where the map has no valid ground truth)."""
        from .eval.metrics import depth_metrics
        if pred.shape[-2:] != gt.shape[-2:]:
            pred = torch.nn.functional.interpolate(pred[None], size=gt.shape[-2:], mode="bilinear",
                                                   align_corners=False)[0]
        m = depth_metrics(pred[0].float().cpu().numpy(), gt[0].float().cpu().numpy(),
                          max_depth=self.cfg.train.eval_max_depth)
        return pred, None if m is None else m["abs_rel"]

    def validation_step(self, batch: dict, batch_idx: int) -> None:
        output = self.model(batch["image"])
        depths, d_rs = output.depth, getattr(output, "d_r", None)
        # (B, 1, Hg, Wg), or a list of (1, Hg, Wg) where native GT sizes differ (collate_samples)
        values, physics = [], []
        for i, (depth, gt) in enumerate(zip(depths, batch["depth"])):
            if d_rs is not None:  # how much depth the red channel's physics carries on its own
                _, score = self._val_abs_rel(d_rs[i], gt)
                if score is not None:
                    physics.append(score)
            depth, score = self._val_abs_rel(depth, gt)
            self._val_log_depth.append(depth.detach().float().clamp(min=1e-6).log().flatten().cpu())
            if score is not None:
                values.append(score)
        if values:
            self.log("val/abs_rel", float(sum(values) / len(values)), prog_bar=True,
                     batch_size=len(values), sync_dist=True)
        if physics:
            self.log("val/d_r_abs_rel", float(sum(physics) / len(physics)),
                     batch_size=len(physics), sync_dist=True)

    def on_validation_epoch_start(self) -> None:
        self._val_log_depth = []

    def on_validation_epoch_end(self) -> None:
        """Log the spread of the val depth maps and warn when they have collapsed to a flat map."""
        if not self._val_log_depth:
            return
        log_depth = torch.cat(self._val_log_depth)
        self._val_log_depth = []
        spread = float(log_depth.std()) if log_depth.numel() > 1 else 0.0
        median = float(log_depth.median().exp())
        self.log("val/log_depth_std", spread, batch_size=1, sync_dist=True)
        message = flat_map_message(spread, median, self.cfg.model.min_depth, self.cfg.model.max_depth)
        if message is not None:
            log.warning("step %d: %s", self.global_step, message)

    def configure_optimizers(self):
        # The RCA model's global scalars get their own rate: Adam moves each parameter about
        # lr a step, and μ, λ have to travel O(1) in log space, not 2e-4 × steps.
        ppm = getattr(self.model, "ppm", None)
        physics = ppm.physics_parameters() if ppm is not None else []
        ids = {id(p) for p in physics}
        groups = [{"params": [p for p in self.parameters() if id(p) not in ids]}]
        if physics:
            groups.append({"params": physics, "lr": self.cfg.train.physics_lr})
        return torch.optim.Adam(groups, lr=self.cfg.train.lr, betas=(0.9, 0.999))

    def on_save_checkpoint(self, checkpoint: dict) -> None:
        # The automask tie-break noise draws from torch's global RNG: keep its state, so a
        # resumed run draws exactly what the uninterrupted run would have drawn.
        checkpoint[RNG_KEY] = {"cpu": torch.get_rng_state()}
        if torch.cuda.is_available():
            checkpoint[RNG_KEY]["cuda"] = torch.cuda.get_rng_state_all()

    def on_load_checkpoint(self, checkpoint: dict) -> None:
        # Called before the dataloaders are built: they skip what the run has already seen.
        self.resume_step = int(checkpoint.get("global_step", 0))
        self._pending_rng = checkpoint.get(RNG_KEY)

    def on_train_batch_start(self, batch: Any, batch_idx: int) -> None:
        # The RNG is restored here, not in on_load_checkpoint: creating the dataloader iterator
        # in between draws from it.
        state, self._pending_rng = getattr(self, "_pending_rng", None), None
        if state is not None:
            torch.set_rng_state(state["cpu"])
            if "cuda" in state and torch.cuda.is_available():
                torch.cuda.set_rng_state_all(state["cuda"])

    # ------------------------------------------------------------------ data
    def _dataset(self, split: str, with_sources: bool, num_samples: int):
        d = self.cfg.data
        return build_dataset(d.spec, split, d.height, d.width, with_sources=with_sources,
                             num_samples=num_samples, seed=self.cfg.train.seed)

    def train_dataloader(self):
        d, t = self.cfg.data, self.cfg.train
        dataset = self._dataset("train", True, d.train_samples)
        world = self.trainer.world_size
        total = t.max_steps * d.batch_size * world
        sampler = ResumableSampler(len(dataset), total, seed=t.seed, rank=self.trainer.global_rank,
                                   world=world, start=self.resume_step * d.batch_size * world)
        from .data.triplets import collate_samples  # KITTI's train GT differs in size by date
        return torch.utils.data.DataLoader(
            dataset, batch_size=d.batch_size, sampler=sampler, num_workers=d.num_workers,
            drop_last=True, persistent_workers=False, pin_memory=torch.cuda.is_available(),
            collate_fn=collate_samples, generator=_loader_generator(t.seed, 0))

    def val_dataloader(self):
        d = self.cfg.data
        try:
            dataset = self._dataset("val", False, d.val_samples)
        except UserError as exc:
            log.warning("no validation set (%s): validation skipped", exc)
            return []
        from .data.triplets import collate_samples  # batches ground truth of mixed native sizes
        return torch.utils.data.DataLoader(dataset, batch_size=d.batch_size, num_workers=0,
                                           collate_fn=collate_samples,
                                           generator=_loader_generator(self.cfg.train.seed, 1))


def _resize_nearest(depth: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """Ground truth (B, 1, Hg, Wg) at `size` (nearest: no blending of valid and empty pixels)."""
    if tuple(depth.shape[-2:]) == tuple(size):
        return depth
    return torch.nn.functional.interpolate(depth, size=tuple(size), mode="nearest")


def _loader_generator(seed: int, stream: int) -> torch.Generator:
    """The RNG a DataLoader draws its workers' base seed from, one per loader. Without it every
    new iterator (each validation pass) draws from torch's global RNG, which the training step's
    flips and automask noise use: validating more often would then change the training run."""
    return torch.Generator().manual_seed(seed * 1000 + stream)


def _callbacks(cfg: Config, run_dir: Path, progress: bool) -> list:
    from lightning.pytorch.callbacks import LearningRateMonitor, ModelCheckpoint, TQDMProgressBar
    ckpt = ModelCheckpoint(dirpath=run_dir / "checkpoints", filename="step{step:07d}",
                           auto_insert_metric_name=False, save_last=True, save_top_k=1,
                           every_n_train_steps=cfg.train.checkpoint_every)
    callbacks = [ckpt, LearningRateMonitor(logging_interval="step")]
    if progress:
        callbacks.append(TQDMProgressBar(refresh_rate=max(1, cfg.train.log_every)))
    return callbacks


def cpu_has_native_bf16() -> bool:
    """Whether this CPU computes bf16 natively (AVX512-BF16 or AMX), as torch's CPU kernels see
    it, else from the /proc/cpuinfo flags avx512_bf16 / amx_bf16."""
    probes = [getattr(torch.cpu, n, None) for n in ("_is_avx512_bf16_supported", "_is_amx_tile_supported")]
    if any(p is not None and p() for p in probes):
        return True
    try:
        flags = Path("/proc/cpuinfo").read_text().split()
    except OSError:
        return False
    return "avx512_bf16" in flags or "amx_bf16" in flags


_BF16_WARNED = False


def warn_if_slow_bf16(precision: str, accelerator: str) -> bool:
    """Warn (once a process) when a bf16 precision runs on a CPU without native bf16: emulated,
    a training step measured 9.5x slower than fp32 on this project's 2-core CPU."""
    global _BF16_WARNED
    on_cpu = accelerator == "cpu" or (accelerator == "auto" and not torch.cuda.is_available())
    if _BF16_WARNED or "bf16" not in str(precision) or not on_cpu or cpu_has_native_bf16():
        return False
    _BF16_WARNED = True
    log.warning("train.precision=%s on a CPU without native bf16 (no avx512_bf16 / amx_bf16 flag): "
                "emulated bf16 trained 9.5x slower than fp32 here; use --precision 32-true on this "
                "machine (bf16 pays on a GPU or an AVX512-BF16 / AMX CPU)", precision)
    return True


def make_trainer(cfg: Config, run_dir: Path, progress: bool = True) -> L.Trainer:
    """A Lightning Trainer from the config: strategy / devices / nodes go straight through."""
    from lightning.pytorch.loggers import CSVLogger, TensorBoardLogger
    t = cfg.train
    devices: Any = t.devices
    if isinstance(devices, str) and devices.isdigit():
        devices = int(devices)
    val_every = max(1, min(t.max_steps, t.val_every or 10 * t.checkpoint_every))
    # "warn": torch.use_deterministic_algorithms(True, warn_only=True). Every op of a CPU run
    # here has a deterministic kernel (a strict run trains), so it only matters on CUDA.
    deterministic: Any = "warn" if t.deterministic else False
    warn_if_slow_bf16(t.precision, t.accelerator)
    return L.Trainer(
        max_steps=t.max_steps, max_epochs=-1, accelerator=t.accelerator, devices=devices,
        strategy=t.strategy, num_nodes=t.num_nodes, precision=t.precision,
        callbacks=_callbacks(cfg, run_dir, progress),
        logger=[CSVLogger(run_dir, name="logs", version=""),
                TensorBoardLogger(run_dir, name="tensorboard", version="")],
        log_every_n_steps=t.log_every, use_distributed_sampler=False,
        enable_progress_bar=progress, num_sanity_val_steps=0,
        val_check_interval=val_every, check_val_every_n_epoch=None,
        limit_val_batches=max(1, math.ceil(cfg.data.val_samples / cfg.data.batch_size)),
        enable_model_summary=False, default_root_dir=run_dir, deterministic=deterministic)


def keep_earlier_metrics(logs: Path) -> Path | None:
    """Lightning's CSV logger starts ``metrics.csv`` afresh when a run resumes: move the earlier
    part aside (``metrics.part1.csv``, ``part2``, ...) so the whole learning curve survives."""
    current = logs / "metrics.csv"
    if not current.is_file():
        return None
    part = logs / f"metrics.part{len(list(logs.glob('metrics.part*.csv'))) + 1}.csv"
    current.replace(part)
    return part


def _weights_only(trainer: L.Trainer) -> dict[str, bool]:
    """Hardening: ask Lightning for torch.load(weights_only=True) explicitly (torch 2.4/2.5 default
    to False). Lightning < 2.5 has no such argument; there check_resume_checkpoint has already
    loaded the same file with weights_only=True, so it holds no code to run."""
    import inspect
    return {"weights_only": True} if "weights_only" in inspect.signature(trainer.fit).parameters else {}


def fit(cfg: Config, run_dir: str | Path, resume: bool = False, progress: bool = True) -> Path:
    """Train (or resume) a run in `run_dir`; returns the path of the final weights
    (`run_dir/model.safetensors`, written by rank 0).

    Sets torch's thread count to `train.threads` for the process (0 leaves torch's default):
    at a fixed count, seed and config a CPU run is bit-reproducible (docs/interfaces.md)."""
    from .checkpoint import save_weights
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    last = run_dir / "checkpoints" / "last.ckpt"
    if resume and not last.is_file():
        raise UserError(f"--resume: no checkpoint to resume from at {last}")
    if resume:
        # Hardening: refuse a bad / crafted last.ckpt with the safe reader of physdepth.checkpoint
        # before config.yaml or logs/ are written (Lightning would fail later, with a traceback).
        from .checkpoint import check_resume_checkpoint
        check_resume_checkpoint(last, cfg)
    from .reproducibility import apply_threads
    apply_threads(cfg.train.threads)  # before any weight exists: init and training share it
    L.seed_everything(cfg.train.seed, workers=True, verbose=False)
    (run_dir / "config.yaml").write_text(cfg.to_yaml())
    if resume:
        keep_earlier_metrics(run_dir / "logs")
    module = PhysDepthModule(cfg.to_dict())
    trainer = make_trainer(cfg, run_dir, progress)
    with keep_fatal_signal_handlers():  # Lightning's teardown would reset faulthandler's
        trainer.fit(module, ckpt_path=str(last) if resume else None, **_weights_only(trainer))
    out = run_dir / "model.safetensors"
    if trainer.is_global_zero:
        save_weights(module.model, cfg, out, extra={"global_step": str(trainer.global_step),
                                                    "nonfinite_steps": str(module.nonfinite_total)})
    return out
