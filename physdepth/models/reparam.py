"""Folding of re-parameterisable blocks (MobileOne, RepViT, FastViT, ...) for inference.

Such encoders train with parallel branches (3x3 + 1x1 + identity, each with its norm) that are
algebraically one convolution at inference. timm knows how to fold each of its blocks; this is
the one place PhysDepth asks it to, so that `physdepth.load`, `physdepth export` and the
benchmarks all run the folded graph. A folded model computes the same depth (to float rounding)
but its state dict no longer fits the training graph: fold a copy meant for inference only.
"""
from __future__ import annotations

import timm.utils
from torch import nn


def has_reparameterizable(model: nn.Module) -> bool:
    """Whether any sub-module can be folded (timm's blocks expose ``reparameterize`` or ``fuse``)."""
    return any(m is not model and (hasattr(m, "reparameterize") or hasattr(m, "fuse"))
               for m in model.modules())


def fold_reparameterizable(model: nn.Module) -> nn.Module:
    """Fold every re-parameterisable block of ``model`` in place (eval mode) and return it; a
    model without such blocks is returned untouched."""
    if not has_reparameterizable(model):
        return model
    model.eval()
    return timm.utils.reparameterize_model(model, inplace=True)
