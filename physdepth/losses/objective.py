"""The training objective: L = w_p·L_p + w_rca·L_rca + w_v·L_v + w_s·L_s.

A term whose weight is 0, or whose inputs are missing (no PPM → no RCA, no sources → no
photometric or velocity term), is not computed at all.
"""
from __future__ import annotations

import dataclasses
from typing import Any

import torch
import torch.nn.functional as F

from physdepth.config import LossConfig
from physdepth.constants import MAX_DEPTH
from physdepth.errors import UserError
from physdepth.geometry import pose_vec_to_matrix, warp
from physdepth.losses.photometric import photometric_loss, reprojection_error, select_channels
from physdepth.losses.rca import rca_depth_loss, rca_gate, rca_loss, rca_loss_aligned, rca_valid
from physdepth.losses.smoothness import smoothness_loss
from physdepth.losses.velocity import velocity_loss


def _full(t: torch.Tensor | None) -> torch.Tensor | None:
    """Losses run in at least float32, whatever autocast gave the network outputs."""
    if t is not None and t.dtype in (torch.float16, torch.bfloat16):
        return t.float()
    return t


def _disparities(output: Any) -> list[torch.Tensor]:
    """Multi-scale disparities of a model output (from ``depths`` when none are given)."""
    disps = getattr(output, "disparities", None)
    if disps:
        return [_full(d) for d in disps]
    depths = getattr(output, "depths", None) or [output.depth]
    return [1.0 / _full(d).clamp(min=1e-6) for d in depths]


def _check_batch(batch: dict, sources: torch.Tensor | None) -> tuple[int, int, int]:
    image = batch["image"]
    if image.dim() != 4 or image.shape[1] != 3:
        raise UserError(f"batch['image'] must be (B, 3, H, W), got {tuple(image.shape)}")
    b, _, h, w = image.shape
    if sources is not None and (sources.dim() != 5 or sources.shape[0] != b
                                or sources.shape[2:] != image.shape[1:]):
        raise UserError(f"batch['sources'] must be (B, S, 3, H, W) = ({b}, S, 3, {h}, {w}), "
                        f"got {tuple(sources.shape)}")
    return b, h, w


def photometric_term(image: torch.Tensor, sources: torch.Tensor, K: torch.Tensor,
                     disparities: list[torch.Tensor], axisangle: torch.Tensor,
                     translation: torch.Tensor, cfg: LossConfig,
                     min_depth: float = 0.1, max_depth: float = MAX_DEPTH,
                     noise_generator: torch.Generator | None = None) -> tuple[torch.Tensor, dict]:
    """Photometric loss averaged over scales: each scale's disparity upsampled to full size
    (``cfg.photometric_resolution`` full, Monodepth2), or the images and K brought down to each
    scale's size instead (scale: SfMLearner and Monodepth's pyramid, a wider basin per scale).

    Returns the loss and diagnostics (automask and warp-validity fractions at full size).
    ``noise_generator``: the automask's tie-break noise, scale after scale (None: torch's RNG).
    """
    batch, num_src, _, height, width = sources.shape
    channels = getattr(cfg, "photometric_channels", "R")
    alpha = getattr(cfg, "ssim_alpha", 0.85)
    use_automask = getattr(cfg, "automask", True)
    # Monodepth2 lets border-padded out-of-view samples compete; masking them is an option.
    mask_out_of_view = cfg.mask_out_of_view

    full_target = select_channels(image, channels)
    full_src = select_channels(sources, channels)
    T = pose_vec_to_matrix(axisangle, translation).reshape(-1, 4, 4)
    at_scale = cfg.photometric_resolution == "scale"

    losses, diag = [], {}
    identity, size = None, None
    for scale, disp in enumerate(disparities):
        if not at_scale and disp.shape[-2:] != (height, width):
            disp = F.interpolate(disp, size=(height, width), mode="bilinear", align_corners=False)
        h, w = disp.shape[-2:]
        if (h, w) != size:      # the images and K at this size (once for "full": every scale's)
            size = (h, w)
            target, src, K_s = _at_size(full_target, full_src, K, h, w)
            K_rep = K_s[:, None].expand(batch, num_src, 3, 3).reshape(-1, 3, 3)
            src_flat = src.flatten(0, 1)
            if use_automask:    # the tie-break noise is added per scale, in photometric_loss
                tgt_rep = target.unsqueeze(1).expand_as(src).flatten(0, 1)
                identity = reprojection_error(src_flat, tgt_rep, alpha).view(batch, num_src, h, w)
        depth = 1.0 / disp.clamp(1.0 / max_depth, 1.0 / min_depth)
        depth_rep = depth[:, None].expand(batch, num_src, 1, h, w).reshape(-1, 1, h, w)
        warped, valid = warp(src_flat, depth_rep, T, K_rep)
        warped = warped.view(batch, num_src, *target.shape[1:])
        valid = valid.view(batch, num_src, 1, h, w)
        result = photometric_loss(target, warped, src, valid=valid if mask_out_of_view else None,
                                  alpha=alpha, automask=use_automask, identity=identity,
                                  noise_generator=noise_generator)
        losses.append(result.loss)
        if scale == 0:
            diag["warp_valid_fraction"] = valid.float().mean().detach()
            if result.automask is not None:
                diag["automask_fraction"] = 1.0 - result.automask.float().mean().detach()
    return torch.stack(losses).mean(), diag


def _at_size(target: torch.Tensor, sources: torch.Tensor, K: torch.Tensor, height: int,
             width: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Target (B, C, H, W), sources (B, S, C, H, W) and K (B, 3, 3) at height × width
    (area-averaged images; K scaled as data.transforms.scale_intrinsics does)."""
    if target.shape[-2:] == (height, width):
        return target, sources, K
    sy, sx = height / target.shape[-2], width / target.shape[-1]
    target = F.interpolate(target, size=(height, width), mode="area")
    sources = F.interpolate(sources.flatten(0, 1), size=(height, width), mode="area").unflatten(0, sources.shape[:2])
    scale = torch.tensor([[sx], [sy], [1.0]], dtype=K.dtype, device=K.device)
    return target, sources, K * scale


def smoothness_term(image: torch.Tensor, disparities: list[torch.Tensor]) -> torch.Tensor:
    """Edge-aware smoothness per scale against the image resized to that scale, averaged."""
    total = []
    for scale, disp in enumerate(disparities):
        img = image
        if img.shape[-2:] != disp.shape[-2:]:
            img = F.interpolate(image, size=disp.shape[-2:], mode="area")
        total.append(smoothness_loss(disp, img, scale))
    return torch.stack(total).mean()


def loss_config_at(cfg: LossConfig, step: int) -> LossConfig:
    """The loss settings in force at training step ``step``: from ``cfg.rca_attach_after`` on
    (when >= 0) the RCA term reaches the depth, at ``cfg.rca_attach_weight`` (default ``cfg.rca``).
    With ``cfg.rca_gate`` other than none only d_ES is attached; the weights are split in
    :func:`rca_term`."""
    if cfg.rca_attach_after < 0 or step < cfg.rca_attach_after or cfg.rca <= 0:
        return cfg
    if cfg.rca_gate != "none":
        # Split attach: loss.rca stays the PPM part's weight, rca_term gives the attach weight
        # to the (gated) depth part.
        return dataclasses.replace(cfg, rca_detach_target=False)
    weight = cfg.rca if cfg.rca_attach_weight is None else float(cfg.rca_attach_weight)
    return dataclasses.replace(cfg, rca_detach_target=False, rca=weight)


def rca_term(d_r: torch.Tensor, d_es: torch.Tensor, valid: torch.Tensor, cfg: LossConfig,
             max_depth: float = 80.0) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """The weighted RCA term and its logged values, in one of three modes.

    * detached (``cfg.rca_detach_target``): w_rca · L(d_R, sg(d_ES)), RCA trains the PPM only.
    * attached, ``rca_gate=none``: w_rca · L(d_R, d_ES), one term pulling on both (as before;
      with ``rca_scale_invariant`` d_R is median-aligned to d_ES first).
    * attached, ``rca_gate=open|spearman`` (split): w_rca · L(d_R, sg(d_ES)), ungated, trains the
      PPM as during the warm-up, plus w_attach · Σ_i gate_i · L_i(sg(d_R), d_ES) pulling on the
      depth only where d_R agrees with it (losses.rca.rca_gate; w_attach =
      ``rca_attach_weight``, else w_rca).
    """
    normalise = cfg.rca_normalise
    if cfg.rca_detach_target or cfg.rca_gate == "none":
        if not cfg.rca_detach_target and cfg.rca_scale_invariant:
            value = rca_loss_aligned(d_r, d_es, valid, max_depth=max_depth, normalise=normalise)
        else:
            value = rca_loss(d_r, d_es, valid, max_depth=max_depth,
                             detach_target=cfg.rca_detach_target, normalise=normalise)
        return cfg.rca * value, {"rca": value.detach()}
    ppm = rca_loss(d_r, d_es, valid, max_depth=max_depth, detach_target=True, normalise=normalise)
    gate, rho = rca_gate(d_r, d_es, valid, cfg.rca_gate, cfg.rca_gate_min)
    depth = rca_depth_loss(d_r, d_es, valid, gate, max_depth=max_depth, normalise=normalise,
                           scale_invariant=cfg.rca_scale_invariant)
    w_attach = cfg.rca if cfg.rca_attach_weight is None else float(cfg.rca_attach_weight)
    terms = {"rca": ppm.detach(), "rca_depth": depth.detach(), "rca_gate": gate.mean()}
    if rho is not None and bool(torch.isfinite(rho).any()):
        terms["rca_spearman"] = rho.nanmean()
    return cfg.rca * ppm + w_attach * depth, terms


def compute_losses(batch: dict, output: Any, axisangle: torch.Tensor | None,
                   translation: torch.Tensor | None, cfg: LossConfig,
                   min_depth: float = 0.1, max_depth: float = MAX_DEPTH,
                   noise_generator: torch.Generator | None = None) -> dict[str, Any]:
    """Weighted sum of the PhysDepth losses for one batch.

    Args:
        batch: dict with ``image`` (B, 3, H, W), ``sources`` (B, S, 3, H, W), ``K`` (B, 3, 3)
            and ``distance`` (B, S) (docs/interfaces.md).
        output: model output with ``depth``, ``depths``/``disparities`` (full size first) and
            ``d_r``, ``f_r`` (None without the PPM).
        axisangle, translation: (B, S, 3) target→source motion from the pose network.
        cfg: loss weights and forms; a 0 weight skips the term.
        min_depth, max_depth: the depth range (disparities are clamped to it before warping;
            the RCA term is normalised by max_depth).
        noise_generator: the automask's tie-break noise is drawn from it (training: the step's
            own stream, physdepth.rng); None: from torch's global RNG.

    Returns:
        {"loss": scalar tensor with grad, "terms": {name: detached scalar}} with the unweighted
        terms that were computed, plus diagnostics (``automask_fraction``: share of pixels
        masked as static; ``warp_valid_fraction``; ``rca_valid_fraction``; with a split
        attach (``cfg.rca_gate``), ``rca_depth``, ``rca_gate`` (mean over images) and
        ``rca_spearman``: :func:`rca_term`).
    """
    image = batch["image"]
    sources = batch.get("sources")
    _check_batch(batch, sources)
    has_motion = (sources is not None and sources.shape[1] > 0
                  and axisangle is not None and translation is not None)
    disparities = _disparities(output)
    weighted: list[torch.Tensor] = []
    terms: dict[str, torch.Tensor] = {}

    if cfg.photometric > 0 and has_motion:
        value, diag = photometric_term(image, sources, batch["K"], disparities, _full(axisangle),
                                       _full(translation), cfg, min_depth, max_depth,
                                       noise_generator)
        weighted.append(cfg.photometric * value)
        terms["photometric"] = value.detach()
        terms.update(diag)

    d_r = getattr(output, "d_r", None)
    if cfg.rca > 0 and d_r is not None:
        f_r = _full(getattr(output, "f_r", None))
        valid = rca_valid(_full(d_r), f_r, max_depth)
        value, extra = rca_term(_full(d_r), _full(output.depth), valid, cfg, max_depth)
        weighted.append(value)
        terms.update(extra)
        terms["rca_valid_fraction"] = valid.float().mean().detach()
        red = getattr(output, "red", None)
        if cfg.rca_fidelity > 0 and f_r is not None and red is not None:
            # f(R) is meant to stay a (linearised, denoised) radiance: keep it near R.
            fidelity = (f_r - _full(red).mean(1, keepdim=True)).abs().mean()
            weighted.append(cfg.rca_fidelity * fidelity)
            terms["rca_fidelity"] = fidelity.detach()

    distance = batch.get("distance")
    if cfg.velocity > 0 and translation is not None and distance is not None and translation.shape[1] > 0:
        value = velocity_loss(_full(translation), distance.to(translation.device))
        weighted.append(cfg.velocity * value)
        terms["velocity"] = value.detach()

    if cfg.smoothness > 0:
        value = smoothness_term(image, disparities)
        weighted.append(cfg.smoothness * value)
        terms["smoothness"] = value.detach()

    if weighted:
        loss = torch.stack(weighted).sum()
    else:
        # Still part of the graph so a caller's backward() does not fail.
        loss = output.depth.sum() * 0.0
    return {"loss": loss, "terms": terms}
