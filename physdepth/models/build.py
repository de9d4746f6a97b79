"""The one place a run config becomes a model: PhysDepth's own network or a plugged host.

Training, checkpoint loading and the ablation all build through :func:`build_model`, so the
imports run one way (this module → models, plugin) and every model of a config is the same.
"""
from __future__ import annotations

import logging
from typing import Any

from torch import nn

from physdepth.models.physdepth import PhysDepth
from physdepth.models.plugin import build_plugged

log = logging.getLogger(__name__)


def build_model(cfg: Any, seed: int | None = None) -> nn.Module:
    """The model of a whole run config (``physdepth.config.Config``).

    The network follows ``cfg.model``; the RCA forward model that turns f(R), μ, λ into d_R
    follows ``cfg.loss`` (form, g), so the ``d_r`` the model outputs is the one the loss trains.
    Without the RCA term (``loss.rca=0``) the PPM is built without its f(R)/μ/λ outputs, whose
    parameters no loss would reach. A configuration whose RCA term can train nothing is
    reported with a warning.

    ``seed`` (training passes ``train.seed``): every submodule's initial weights come from its
    own stream keyed by (seed, module name), so the rows of an ablation at one seed share every
    part they have in common (physdepth.rng). None: torch's global RNG, in construction order.
    """
    if cfg.model.host:
        model = build_plugged(cfg, seed=seed)
    else:
        model = PhysDepth(cfg.model, rca_outputs=cfg.loss.rca > 0, seed=seed,
                          rca_form=cfg.loss.rca_form, rca_g=cfg.loss.g)
    warn_if_rca_inert(cfg, model)
    return model


def rca_is_inert(cfg: Any, model: nn.Module) -> bool:
    """True when the RCA term is on but no parameter can receive its gradient: f(R) is the raw
    R, μ and λ are fixed, and the decoder depth is detached from the term."""
    ppm = getattr(model, "ppm", None)
    if not (cfg.model.use_ppm and cfg.loss.rca > 0 and ppm is not None):
        return False
    return not ppm.has_rca_parameters() and cfg.loss.rca_detach_target and cfg.loss.rca_attach_after < 0


def warn_if_rca_inert(cfg: Any, model: nn.Module) -> None:
    """Log a one-line warning when :func:`rca_is_inert`."""
    if rca_is_inert(cfg, model):
        log.warning("the RCA term has no trainable parameter (ppm_input=r, mu_mode=fixed, "
                    "lambda_mode=fixed, rca_detach_target=true): it trains nothing; learn mu or "
                    "lambda, use f(R), or let its gradient reach the depth")
