"""Folding of re-parameterisable blocks (MobileOne, RepViT, FastViT, ...) for inference.

Such encoders train with parallel branches (3x3 + 1x1 + identity, each with its norm) that are
algebraically one convolution at inference. timm knows how to fold each of its blocks; this is
the one place PhysDepth asks it to, so that `physdepth.load`, `physdepth export` and the
benchmarks all run the folded graph. A folded model computes the same depth (to float rounding)
but its state dict no longer fits the training graph: fold a copy meant for inference only.
"""
from __future__ import annotations

from torch import nn

# timm's fold methods, in the order timm's own walker tries them
_FOLD_METHODS = ("fuse", "reparameterize", "switch_to_deploy")


def _fold_method(module: nn.Module) -> str | None:
    """The fold method ``module``'s class defines, if any. Looked up on the class, not the
    instance: a layer that merely holds a sub-module called ``fuse`` (PhysDepth's wide f(R)
    head, the plug-in) has nothing to fold, and timm's walker (``hasattr``) would call it."""
    return next((name for name in _FOLD_METHODS if callable(getattr(type(module), name, None))), None)


def has_reparameterizable(model: nn.Module) -> bool:
    """Whether any sub-module can be folded (its class defines ``fuse``, ``reparameterize`` or
    ``switch_to_deploy``, as timm's re-parameterisable blocks do)."""
    return any(m is not model and _fold_method(m) for m in model.modules())


def fold_reparameterizable(model: nn.Module) -> nn.Module:
    """Fold every re-parameterisable block of ``model`` in place (eval mode) and return it; a
    model without such blocks is returned untouched. ``fuse`` returns the folded module;
    the other two fold in place. Children are visited after their parent, as in timm."""
    if not has_reparameterizable(model):
        return model
    model.eval()

    def fold(parent: nn.Module) -> None:
        for name, child in list(parent.named_children()):
            method = _fold_method(child)
            if method == "fuse":
                child = child.fuse()
                setattr(parent, name, child)
            elif method is not None:
                getattr(child, method)()
            fold(child)

    fold(model)
    return model
