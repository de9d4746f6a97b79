"""A pretrained start made here: dense depth supervision on the day world only.

The paper starts from backbones pretrained on day-time imagery; none can be downloaded on our
machines. ``physdepth pretrain`` makes the equivalent locally: the base network (encoder, neck,
attention, decoder) learns depth from RGB and the PPM's ConvNeXt learns depth from the red channel
(through a small head that is thrown away), both with the scale-invariant log loss (Eigen et al.
2014) against the synthetic world's dense ground truth, in **clear day air only** and on streets
from a seed of their own (the ablation's data use another), so night, fog and rain stay unseen
until the self-supervised stage.

Outputs (local safetensors, loaded through the config):
``encoder.safetensors`` → ``model.encoder_weights``, ``decoder.safetensors`` →
``model.decoder_weights``, ``ppm.safetensors`` → ``model.ppm_weights``, plus ``pretrain.json``
(budget, cost in CPU seconds, day-val abs_rel before and after).
"""
from __future__ import annotations

import time
from dataclasses import asdict, dataclass
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn

from physdepth.config import ModelConfig
from physdepth.constants import FUSED_ADAM_DEVICES, MAX_DEPTH
from physdepth.data.synth.dataset import SyntheticDataset
from physdepth.errors import UserError
from physdepth.evaluation.metrics import depth_metrics
from physdepth.files.atomic import write_json_atomic
from physdepth.models.encoders import HierarchicalEncoder
from physdepth.models.physdepth import PhysDepth
from physdepth.models.ppm import PhysicalPriorModule
from physdepth.models.weights import depth_head_state, save_part_weights, timm_state_dict
from physdepth.models.zoo import start_files

PRETRAIN_SEED = 7000          # street seed of the pretraining world (the ablation renders seed 1000)
SILOG_VARIANCE = 0.85         # Eigen's λ: 1 = fully scale-invariant, 0 = plain log L2


@dataclass
class PretrainBudget:
    """How long and at which size the start is trained."""

    steps: int = 1500
    height: int = 64
    width: int = 208
    batch_size: int = 8
    lr: float = 5e-4
    seed: int = 0
    val_images: int = 32
    condition: str = "day"
    world_seed: int = PRETRAIN_SEED


def silog_loss(pred: torch.Tensor, gt: torch.Tensor, variance: float = SILOG_VARIANCE) -> torch.Tensor:
    """Scale-invariant log loss over pixels with ground truth (gt > 0):
    sqrt(mean(g²) − variance·mean(g)²), g = ln pred − ln gt (per batch)."""
    valid = gt > 0
    if not valid.any():
        return pred.sum() * 0.0
    g = torch.log(pred.clamp(min=1e-3)[valid]) - torch.log(gt[valid])
    return torch.sqrt((g ** 2).mean() - variance * g.mean() ** 2 + 1e-8)


class RedDepthHead(nn.Module):
    """PPM features (strides 8, 16, 32) → depth at the input size: a light top-down merge. Used
    only to give the red-channel ConvNeXt a depth task; not part of PhysDepth."""

    def __init__(self, channels: list[int], width: int = 48, max_depth: float = MAX_DEPTH) -> None:
        super().__init__()
        self.lateral = nn.ModuleList(nn.Conv2d(c, width, 1) for c in channels)
        self.out = nn.Sequential(nn.Conv2d(width, width, 3, padding=1), nn.ELU(), nn.Conv2d(width, 1, 3, padding=1))
        self.max_depth = max_depth

    def forward(self, features: list[torch.Tensor], size: tuple[int, int]) -> torch.Tensor:
        x = self.lateral[-1](features[-1])
        for lateral, feat in zip(reversed(self.lateral[:-1]), reversed(features[:-1])):
            x = F.interpolate(x, size=feat.shape[-2:], mode="bilinear", align_corners=False) + lateral(feat)
        x = F.interpolate(self.out(x), size=size, mode="bilinear", align_corners=False)
        return self.max_depth * torch.sigmoid(x - 2.0) + 0.1


def _datasets(budget: PretrainBudget):
    common = dict(condition=budget.condition, height=budget.height, width=budget.width,
                  seed=budget.world_seed, with_sources=False)
    train = SyntheticDataset(split="train", num_samples=budget.steps * budget.batch_size, **common)
    val = SyntheticDataset(split="val", num_samples=budget.val_images, **common)
    return train, val


@torch.no_grad()
def _val_abs_rel(predict, loader) -> float:
    values = []
    for batch in loader:
        pred = predict(batch["image"])
        for p, g in zip(pred, batch["depth"]):
            values.append(depth_metrics(p[0], g[0])["abs_rel"])
    return float(sum(values) / len(values))


def pretrain(out: str | Path, model_cfg=None, budget: PretrainBudget | None = None,
             progress: bool = True) -> dict:
    """Train the base network and the PPM ConvNeXt on day depth; write their weights to ``out``.

    Args:
        out: output folder (created; its weight files are replaced).
        model_cfg: a ``ModelConfig`` giving the encoder / decoder / PPM architecture (default: the default preset).
        budget: steps, size, batch, lr and seeds.
        progress: a tqdm bar.

    Returns:
        the summary written to ``out/pretrain.json``.
    """
    from tqdm import tqdm


    budget = budget or PretrainBudget()
    cfg = model_cfg or ModelConfig()
    if budget.steps < 1 or budget.batch_size < 1:
        raise UserError(f"pretrain: steps and batch size must be >= 1, got {budget.steps}, {budget.batch_size}")
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise UserError(f"--out {out}: exists and is not a folder")
    torch.manual_seed(budget.seed)
    base_cfg = type(cfg)(**{**asdict(cfg), "use_ppm": False, "encoder_weights": None,
                            "decoder_weights": None, "ppm_weights": None})
    base = PhysDepth(base_cfg)
    if not isinstance(base.encoder, HierarchicalEncoder):
        raise UserError(f"pretrain: encoder {cfg.encoder!r} is a ViT; pretraining covers CNN encoders")
    ppm = PhysicalPriorModule(encoder=cfg.ppm_encoder, channels=cfg.ppm_channels, rca_outputs=False,
                              resolution=cfg.ppm_resolution)
    red_head = RedDepthHead(ppm.feature_channels, max_depth=cfg.max_depth)
    params = [*base.encoder.parameters(), *base.neck.parameters(), *base.attention.parameters(),
              *base.decoder.parameters(), *ppm.parameters(), *red_head.parameters()]
    opt = torch.optim.Adam(params, lr=budget.lr, fused=params[0].device.type in FUSED_ADAM_DEVICES)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=budget.lr, total_steps=budget.steps,
                                                pct_start=0.1)
    train_ds, val_ds = _datasets(budget)
    loader = torch.utils.data.DataLoader(train_ds, batch_size=budget.batch_size, shuffle=False,
                                         num_workers=1, persistent_workers=False)
    val_loader = torch.utils.data.DataLoader(val_ds, batch_size=8)

    def base_depth(x):
        return base(x).depth

    def red_depth(x):
        return red_head(ppm(x).features, x.shape[-2:])

    base.eval(); ppm.eval()
    before = {"base": _val_abs_rel(base_depth, val_loader), "ppm": _val_abs_rel(red_depth, val_loader)}
    base.train(); ppm.train()
    t0, cpu0 = time.time(), time.process_time()
    bar = tqdm(total=budget.steps, desc="pretrain (day, dense)", unit="step", disable=not progress)
    losses = []
    for step, batch in enumerate(loader):
        if step >= budget.steps:
            break
        image, gt = batch["image"], batch["depth"]
        loss_base = torch.stack([silog_loss(F.interpolate(d, size=gt.shape[-2:], mode="bilinear",
                                                          align_corners=False), gt)
                                 for d in base(image).depths]).mean()
        loss_ppm = silog_loss(red_depth(image), gt)
        loss = loss_base + loss_ppm
        if not torch.isfinite(loss):
            raise UserError(f"pretrain: non-finite loss at step {step}")
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sched.step()
        losses.append((float(loss_base.detach()), float(loss_ppm.detach())))
        bar.update(1)
        if step % 25 == 0:
            bar.set_postfix(base=f"{loss_base.item():.3f}", ppm=f"{loss_ppm.item():.3f}")
    bar.close()
    seconds, cpu_seconds = time.time() - t0, time.process_time() - cpu0
    base.eval(); ppm.eval()
    after = {"base": _val_abs_rel(base_depth, val_loader), "ppm": _val_abs_rel(red_depth, val_loader)}

    out.mkdir(parents=True, exist_ok=True)
    files = {
        "encoder_weights": save_part_weights(timm_state_dict(base.encoder.backbone, cfg.encoder, 3),
                                        out / "encoder.safetensors"),
        "decoder_weights": save_part_weights(depth_head_state(base), out / "decoder.safetensors"),
        "ppm_weights": save_part_weights(timm_state_dict(ppm.backbone, cfg.ppm_encoder, len(ppm.index)),
                                    out / "ppm.safetensors"),
    }
    tail = losses[-50:]
    summary = {
        "budget": asdict(budget), "encoder": cfg.encoder, "ppm_encoder": cfg.ppm_encoder,
        "ppm_channels": cfg.ppm_channels, "decoder_channels": list(cfg.decoder_channels),
        "neck_dim": cfg.neck_dim, "wall_seconds": round(seconds, 1), "cpu_seconds": round(cpu_seconds, 1),
        "threads": torch.get_num_threads(),
        "final_silog": {"base": sum(a for a, _ in tail) / len(tail), "ppm": sum(b for _, b in tail) / len(tail)},
        "day_val_abs_rel_before": before, "day_val_abs_rel_after": after,
        "files": {k: str(v.name) for k, v in files.items()},
    }
    write_json_atomic(out / "pretrain.json", summary)
    return summary


def pretrained_overrides(folder: str | Path, host: str | None = None) -> list[str]:
    """The ``model.*_weights=...`` overrides that start a run from a pretrain folder (for a
    plugged ``host``, its encoder and PPM only: physdepth.models.zoo.start_files)."""
    folder = Path(folder)
    if not (folder / "pretrain.json").is_file():
        raise UserError(f"{folder}: no pretrain.json (not a `physdepth pretrain` output)")
    return [f"model.{key}={path}" for key, path in start_files(folder, host).items()]
