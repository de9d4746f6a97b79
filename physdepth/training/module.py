"""Training on Lightning: a thin LightningModule that wires data, model and losses from the library.

DDP across GPUs / nodes, checkpoint / resume, progress bars and loggers come from Lightning.
The data order is a pure function of (seed, step), so `--resume` continues exactly.
"""
from __future__ import annotations

import copy
import json
import logging
import math
from pathlib import Path
from typing import Any

import lightning as L
import torch

from physdepth.config import Config, ConfigError, TrainConfig, config_from_dict
from physdepth.constants import CONFIG_KEY, FUSED_ADAM_DEVICES, SELECTION_KEY
from physdepth.data import registry
from physdepth.data.readers.triplets import collate_samples
from physdepth.data.registry import default_protocol
from physdepth.data.sampler import ResumableSampler
from physdepth.data.synth.cache import resolve_cache_dir
from physdepth.data.transforms import hflip_batch
from physdepth.errors import UserError
from physdepth.evaluation.metrics import depth_metrics
from physdepth.losses.objective import compute_losses, loss_config_at
from physdepth.models.build import build_model
from physdepth.models.checkpoint import check_resume_checkpoint, save_weights
from physdepth.models.zoo import with_start
from physdepth.physics import attenuation, dark_channel
from physdepth.rng import stream_generator
from physdepth.signals import keep_fatal_signal_handlers
from physdepth.training.reproducibility import apply_threads

log = logging.getLogger(__name__)
RNG_KEY = "physdepth_rng_state"
# train.schedule=step: the LR drops to lr x lr_final_ratio from this fraction of max_steps on
STEP_MILESTONE = 2 / 3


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


def lr_factor(step: int, train: TrainConfig) -> float:
    """The LR at optimiser step `step` (0-based) as a fraction of train.lr (train.physics_lr
    alike): a linear warm-up over train.warmup_steps ((s + 1) / N), then train.schedule over
    the remaining steps to train.max_steps: constant 1; step 1, then lr_final_ratio from
    STEP_MILESTONE (2/3) of max_steps on; cosine from 1 down to lr_final_ratio at the last step.

    A pure function of (step, config): a resumed run (the scheduler's step count is in
    last.ckpt) continues the same curve; resuming with another max_steps re-stretches it."""
    t = train
    if step < t.warmup_steps:
        return (step + 1) / t.warmup_steps
    if t.schedule == "step":
        return t.lr_final_ratio if step >= round(STEP_MILESTONE * t.max_steps) else 1.0
    if t.schedule == "cosine":
        span = max(1, t.max_steps - 1 - t.warmup_steps)
        progress = min(1.0, (step - t.warmup_steps) / span)
        return t.lr_final_ratio + (1 - t.lr_final_ratio) * 0.5 * (1 + math.cos(math.pi * progress))
    return 1.0


class WeightEMA(torch.nn.Module):
    """An exponential moving average of a model's weights: parameters and floating-point
    buffers (BatchNorm statistics) averaged, integer buffers copied. Its state (`module.*`,
    `updates`) lives in the LightningModule's state_dict, so last.ckpt carries it and a
    resumed run continues the same average."""

    def __init__(self, model: torch.nn.Module, decay: float):
        super().__init__()
        self.decay = decay
        self.module = copy.deepcopy(model)
        self.module.requires_grad_(False)   # never trained: DDP and the optimiser leave it alone
        self.register_buffer("updates", torch.zeros((), dtype=torch.long))

    def rate(self) -> float:
        """This update's decay: min(decay, (1 + n) / (10 + n)) after n updates (TensorFlow's
        ExponentialMovingAverage with num_updates), so the random initial weights fade within
        tens of steps instead of weighing decay^steps (0.999^600 = 55 %) at the end."""
        n = int(self.updates)
        return min(self.decay, (1 + n) / (10 + n))

    @torch.no_grad()
    def update(self, model: torch.nn.Module) -> None:
        rate, source = self.rate(), model.state_dict()
        for name, value in self.module.state_dict().items():
            new = source[name].detach()
            if value.is_floating_point():
                value.mul_(rate).add_(new.to(value.dtype), alpha=1 - rate)
            else:
                value.copy_(new)
        self.updates += 1


class PhysDepthModule(L.LightningModule):
    """Self-supervised training of PhysDepth: photometric + RCA + velocity + smoothness."""

    def __init__(self, physdepth_config: dict[str, Any]):
        super().__init__()
        # Saved as plain types so checkpoints load with torch.load(weights_only=True).
        self.save_hyperparameters({CONFIG_KEY: physdepth_config})
        self.cfg: Config = config_from_dict(physdepth_config)
        # Each submodule's initial weights from its own stream of train.seed (physdepth.rng):
        # the rows of an ablation at one seed share every part they have in common.
        self.model = build_model(self.cfg, seed=self.cfg.train.seed)
        self.resume_step = 0
        self.nonfinite_in_row = 0
        self.nonfinite_total = 0
        self._pending_rng: dict | None = None
        self._val_log_depth: list[torch.Tensor] = []
        # train.ema_decay > 0: the average validation scores and (select=ema) the run saves
        self.ema = WeightEMA(self.model, self.cfg.train.ema_decay) if self.cfg.train.ema_decay > 0 else None
        self._step_skipped = False
        self._val_scores: list[float] = []
        self._val_raw_scores: list[float] = []
        # train.select=best: {"step", "val_abs_rel", "state"} of the best validation so far
        self._best: dict | None = None
        self._validated: dict | None = None   # {"step", "val_abs_rel", "raw_abs_rel"} of the last one

    # ------------------------------------------------------------------ steps
    def forward(self, image: torch.Tensor):
        return self.model(image)

    def eval_model(self) -> torch.nn.Module:
        """The weights validation scores: the EMA when train.ema_decay > 0, else the trained ones."""
        return self.ema.module if self.ema is not None else self.model

    def stream(self, name: str, device: str | torch.device = "cpu") -> torch.Generator:
        """The generator of the random stream ``name`` (flip, attenuation, automask) at this
        step: a pure function of (train.seed, name, global step, rank) (physdepth.rng), so
        adding the PPM, the augmentation or any other draw changes none of them, and a resumed
        run draws exactly what the uninterrupted run drew."""
        return stream_generator(self.cfg.train.seed, name, int(self.global_step),
                                int(self.global_rank), device=device)

    def _network_input(self, batch: dict) -> torch.Tensor:
        """Model B of the paper's study ablation (Models A / B / C): the depth network sees the
        target frame through thickened air (beta ~ U[0, max]); the photometric loss still
        compares clean frames.

        The depth that thickens the air is the network's own, detached (``data.augment_depth=
        model``): self-supervised training has no ground truth to lean on (real video has none),
        so the augmentation must not use it. The airlight is the frame's own (``data.
        augment_airlight=estimate``: bright in fog, 0.1 at night). ``gt`` / ``dark`` reproduce
        the runs recorded before (ground-truth depth where there is one, A = 0.1 everywhere)."""
        image = batch["image"]
        if not self.cfg.data.augment_attenuation:
            return image
        with torch.no_grad():
            if self.cfg.data.augment_depth == "gt":
                depth = self._gt_depth_or_own(batch, image)
            else:
                depth = self.model(image).depth.detach()
            if self.cfg.data.augment_airlight == "estimate":
                airlights = dark_channel.scene_airlight(image.float().clamp(0, 1)).flatten(1).tolist()
            else:
                airlights = [attenuation.DEFAULT_AIRLIGHT] * image.shape[0]
            beta = torch.rand(image.shape[0], generator=self.stream("attenuation"))
            beta = beta.mul(self.cfg.data.augment_max_beta).tolist()
            holes = self.hole_depth()
            return torch.stack([attenuation.attenuate(img, d, b, airlight=a, max_depth=holes)
                                for img, d, b, a in zip(image, depth, beta, airlights)]).clamp(0, 1)

    def _gt_depth_or_own(self, batch: dict, image: torch.Tensor) -> torch.Tensor:
        """``data.augment_depth=gt`` (the records before the fix): the ground truth at the image
        size where a frame has one, the network's own detached depth where it has none."""
        depth = batch["depth"]
        if isinstance(depth, (list, tuple)):  # native GT sizes that differ (collate_samples)
            depth = torch.cat([_resize_nearest(d[None], image.shape[-2:]) for d in depth])
        else:
            depth = _resize_nearest(depth, image.shape[-2:])
        has_gt = batch["has_depth"].view(-1, 1, 1, 1)
        if not bool(has_gt.all()):
            own = self.model(image).depth.detach()
            depth = torch.where(has_gt, depth, own)
        return depth

    def hole_depth(self) -> float:
        """Depth Model B's attenuation gives to holes in the ground truth (sky, beyond the sensor):
        the cap of the protocol this data is evaluated and studied under (RobotCar 50 m, KITTI
        80 m, else train.eval_max_depth), as in the study, not the network's model.max_depth."""
        if getattr(self, "_hole_depth", None) is None:
            proto = default_protocol(self.cfg.data.spec)
            self._hole_depth = float(proto.get("max_depth", self.cfg.train.eval_max_depth))
        return self._hole_depth

    def training_step(self, batch: dict, batch_idx: int):
        if self.cfg.data.flip:
            # Mirror half the samples (Monodepth2's augmentation, K kept consistent). Drawn from
            # the step's own stream: a resumed run flips the same samples, and no module or
            # other augmentation moves them.
            flips = torch.rand(batch["image"].shape[0], generator=self.stream("flip")) < 0.5
            batch = hflip_batch(batch, flips)
        output = self.model(self._network_input(batch))
        axisangle, translation = self.model.pose(batch["image"], batch["sources"])
        result = compute_losses(batch, output, axisangle, translation,
                                loss_config_at(self.cfg.loss, self.global_step),
                                min_depth=self.cfg.model.min_depth, max_depth=self.cfg.model.max_depth,
                                noise_generator=self.stream("automask", batch["image"].device))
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
            self._step_skipped = True
            return None
        self._step_skipped = False
        self.nonfinite_in_row = 0
        bs = batch["image"].shape[0]
        self.log("train/loss", loss.detach(), prog_bar=True, batch_size=bs)
        self.log_dict({f"train/{k}": v for k, v in result["terms"].items()}, batch_size=bs)
        return loss

    def _val_abs_rel(self, pred: torch.Tensor, gt: torch.Tensor) -> tuple[torch.Tensor, float | None]:
        """One (1, H, W) prediction resized (bilinear) to its (1, Hg, Wg) ground truth, and its
        abs_rel there (None where the map has no valid ground truth)."""
        if pred.shape[-2:] != gt.shape[-2:]:
            pred = torch.nn.functional.interpolate(pred[None], size=gt.shape[-2:], mode="bilinear",
                                                   align_corners=False)[0]
        m = depth_metrics(pred[0].float().cpu().numpy(), gt[0].float().cpu().numpy(),
                          max_depth=self.cfg.train.eval_max_depth)
        return pred, None if m is None else m["abs_rel"]

    def validation_step(self, batch: dict, batch_idx: int) -> None:
        output = self.eval_model()(batch["image"])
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
        self._val_scores.extend(values)
        if values:
            self.log("val/abs_rel", float(sum(values) / len(values)), prog_bar=True,
                     batch_size=len(values), sync_dist=True)
        if self.ema is not None:  # the trained weights too: one more forward, beside the EMA's
            raw = [s for s in (self._val_abs_rel(d, gt)[1] for d, gt in
                               zip(self.model(batch["image"]).depth, batch["depth"])) if s is not None]
            self._val_raw_scores.extend(raw)
            if raw:
                self.log("val/abs_rel_raw", float(sum(raw) / len(raw)), batch_size=len(raw), sync_dist=True)
        if physics:
            self.log("val/d_r_abs_rel", float(sum(physics) / len(physics)),
                     batch_size=len(physics), sync_dist=True)

    def on_validation_epoch_start(self) -> None:
        self._val_log_depth = []
        self._val_scores, self._val_raw_scores = [], []

    def _record_validation(self) -> None:
        """Note this validation's mean abs_rel (over its images, like val/abs_rel) and, for
        train.select=best, keep a CPU copy of the weights it scored if it is the best so far.
        Every rank validates the whole val set (no distributed sampler): all agree."""
        scores, raw = self._val_scores, self._val_raw_scores
        self._val_scores, self._val_raw_scores = [], []
        if not scores or (self._trainer is not None and self.trainer.sanity_checking):
            return
        score = float(sum(scores) / len(scores))
        self._validated = {"step": int(self.global_step), "val_abs_rel": score,
                           "raw_abs_rel": float(sum(raw) / len(raw)) if raw else score}
        if self.cfg.train.select == "best" and (self._best is None or score < self._best["val_abs_rel"]):
            state = {k: v.detach().to("cpu", copy=True) for k, v in self.eval_model().state_dict().items()}
            self._best = {"step": int(self.global_step), "val_abs_rel": score, "state": state}

    def on_validation_epoch_end(self) -> None:
        """Record the score for train.select, log the spread of the val depth maps and warn
        when they have collapsed to a flat map."""
        self._record_validation()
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
        # self.model's, not self.parameters(): those would include the EMA's copy
        groups = [{"params": [p for p in self.model.parameters() if id(p) not in ids]}]
        if physics:
            groups.append({"params": physics, "lr": self.cfg.train.physics_lr})
        # The fused kernel does the same update in one pass over each group: on the CPU the
        # step of tiny's 18 M parameters takes 0.05 s instead of 0.24 s (of a ~0.65 s step).
        device = next(self.model.parameters()).device.type
        optimizer = torch.optim.Adam(groups, lr=self.cfg.train.lr, betas=(0.9, 0.999),
                                     fused=device in FUSED_ADAM_DEVICES)
        # One factor for every group (physics_lr scales with lr); stepped after every optimiser
        # step, its step count saved in last.ckpt (Lightning's lr_schedulers).
        train = self.cfg.train
        scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, lambda step: lr_factor(step, train))
        return {"optimizer": optimizer,
                "lr_scheduler": {"scheduler": scheduler, "interval": "step", "frequency": 1}}

    def optimizer_step(self, *args: Any, **kwargs: Any) -> None:
        super().optimizer_step(*args, **kwargs)
        # Here, not in on_train_batch_end: ModelCheckpoint saves in its own on_train_batch_end,
        # which runs first, and must hold this step's average. A skipped step moves no weight.
        if self.ema is not None and not self._step_skipped:
            self.ema.update(self.model)

    def selected_weights(self) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
        """(state dict, record) of the weights train.select picks for model.safetensors; the
        record says which ({"mode", "step", "val_abs_rel"}; ema adds "decay" and "updates").
        select=best without any scored validation falls back to the last weights, and says so
        ("requested": "best")."""
        t, step = self.cfg.train, int(self.global_step)
        mode = t.select
        if mode == "best" and self._best is None:
            log.warning("train.select=best: no validation scored the weights (no val ground "
                        "truth?): the last step's weights are saved")
            mode = "last"
        if mode == "best":
            record = {"mode": "best", "step": self._best["step"], "val_abs_rel": self._best["val_abs_rel"]}
            return self._best["state"], record
        # the last validation's score, if it scored these very weights
        v = self._validated if self._validated is not None and self._validated["step"] == step else None
        if mode == "ema":
            return self.ema.module.state_dict(), {
                "mode": "ema", "step": step, "decay": t.ema_decay, "updates": int(self.ema.updates),
                "val_abs_rel": v["val_abs_rel"] if v else None}
        record = {"mode": "last", "step": step, "val_abs_rel": v["raw_abs_rel"] if v else None}
        if t.select != mode:
            record["requested"] = t.select
        return self.model.state_dict(), record

    def on_save_checkpoint(self, checkpoint: dict) -> None:
        # The step's own draws (flips, attenuation, automask noise) are pure functions of the
        # step (self.stream); torch's global RNG is kept too, for anything else that draws
        # from it, so a resumed run draws exactly what the uninterrupted run would have drawn.
        checkpoint[RNG_KEY] = {"cpu": torch.get_rng_state()}
        if torch.cuda.is_available():
            checkpoint[RNG_KEY]["cuda"] = torch.cuda.get_rng_state_all()
        # train.select=best: the best weights so far travel with the checkpoint (plain tensors)
        checkpoint[SELECTION_KEY] = {"best": self._best, "validated": self._validated}

    def on_load_checkpoint(self, checkpoint: dict) -> None:
        # Called before the dataloaders are built: they skip what the run has already seen.
        self.resume_step = int(checkpoint.get("global_step", 0))
        self._pending_rng = checkpoint.get(RNG_KEY)
        selection = checkpoint.get(SELECTION_KEY) or {}
        self._best, self._validated = selection.get("best"), selection.get("validated")
        # Called before the weights are loaded (strictly): a run resumed with the EMA switched
        # on starts its average at the resumed weights; switched off, the saved one is dropped.
        state = checkpoint.get("state_dict", {})
        if self.ema is not None and not any(k.startswith("ema.") for k in state):
            state.update({f"ema.module.{k[6:]}": v for k, v in list(state.items()) if k.startswith("model.")})
            state["ema.updates"] = torch.zeros((), dtype=torch.long)
        elif self.ema is None:
            for k in [k for k in state if k.startswith("ema.")]:
                del state[k]

    def on_train_start(self) -> None:
        # A checkpoint saved at a validation step is written before that validation runs, and
        # Lightning does not rerun it on resume: score those weights here, as the
        # uninterrupted run did, so train.select=best picks the same step.
        every = self.trainer.val_check_batch
        done = self._validated["step"] if self._validated else 0
        if (self.resume_step and isinstance(every, int) and self.resume_step % every == 0
                and done < self.resume_step and self.cfg.train.select == "best"):
            self._score_for_selection()

    @torch.no_grad()
    def _score_for_selection(self) -> None:
        """One pass of validation_step's scoring over the val set, outside Lightning's loop."""
        from lightning.fabric.utilities.apply_func import move_data_to_device
        loader = self.val_dataloader()
        if not loader:
            return
        model = self.eval_model()
        modes = [(m, m.training) for m in (model, self.model)]
        model.eval()
        self.model.eval()
        self._val_scores, self._val_raw_scores = [], []
        try:
            with self.trainer.precision_plugin.val_step_context():
                for i, batch in enumerate(loader):
                    if i >= self.trainer.limit_val_batches:
                        break
                    batch = move_data_to_device(batch, self.device)
                    pairs = [(model, self._val_scores)]
                    if self.ema is not None:
                        pairs.append((self.model, self._val_raw_scores))
                    for net, scores in pairs:
                        for depth, gt in zip(net(batch["image"]).depth, batch["depth"]):
                            score = self._val_abs_rel(depth, gt)[1]
                            if score is not None:
                                scores.append(score)
            self._record_validation()
        finally:
            for m, training in modes:
                m.train(training)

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
        return registry.build_dataset(d.spec, split, d.height, d.width, with_sources=with_sources,
                             num_samples=num_samples, seed=self.cfg.train.seed,
                             cache_dir=resolve_cache_dir(d.cache_dir), cache_max_gb=d.cache_max_gb)

    def train_dataloader(self):
        d, t = self.cfg.data, self.cfg.train
        dataset = self._dataset("train", True, d.train_samples)
        world = self.trainer.world_size
        total = t.max_steps * d.batch_size * world
        sampler = ResumableSampler(len(dataset), total, seed=t.seed, rank=self.trainer.global_rank,
                                   world=world, start=self.resume_step * d.batch_size * world)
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
    try:  # a Config built in Python has not been through the checks of config_from_dict
        config_from_dict(cfg.to_dict())
    except ConfigError as exc:
        raise UserError(str(exc)) from None
    cfg, start = with_start(cfg)   # train.start: the weight files the run begins from
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    last = run_dir / "checkpoints" / "last.ckpt"
    if resume and not last.is_file():
        raise UserError(f"--resume: no checkpoint to resume from at {last}")
    if resume:
        # Hardening: refuse a bad / crafted last.ckpt with the safe reader of physdepth.models.checkpoint
        # before config.yaml or logs/ are written (Lightning would fail later, with a traceback).
        check_resume_checkpoint(last, cfg)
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
        # train.select: the last step's weights, the best validated ones or the EMA; the record
        # ("selected" in the metadata) goes into metrics.json
        state, selected = module.selected_weights()
        save_weights(state, cfg, out, extra={"global_step": str(trainer.global_step),
                                             "nonfinite_steps": str(module.nonfinite_total),
                                             "selected": json.dumps(selected),
                                             "start": json.dumps(start)})
    return out
