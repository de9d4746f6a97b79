"""Local weight files of the parts of a depth network (written by `physdepth pretrain`).

* Backbones (the base encoder, the PPM's ConvNeXt) are saved in timm's own key layout, so that
  ``model.encoder_weights`` / ``model.ppm_weights`` load them exactly like any timm checkpoint
  (and a user's ImageNet file loads the same way).
* The depth head — everything of the base network after the encoder: neck, attention block and
  decoder — is saved under its module names. Loading it into a decoder that also fuses PPM
  features copies the base channels and leaves the PPM's input channels at their zero start, so a
  PhysDepth model starts exactly as the pretrained base.
"""
from __future__ import annotations

from pathlib import Path

import timm
import torch
from safetensors.torch import load_file
from torch import nn

from physdepth.errors import UserError
from physdepth.files.safetensors import read_safetensors_header, write_safetensors
from physdepth.models.encoders import is_classifier_key

HEAD_PARTS = ("neck", "attention", "decoder")


def timm_state_dict(features_model: nn.Module, name: str, in_chans: int) -> dict[str, torch.Tensor]:
    """The state of a timm ``features_only`` backbone under the keys of the plain timm model.

    timm's feature wrappers keep the tensors in the model's order but flatten module names
    (``stages.0`` → ``stages_0``); the plain model's first keys are the same tensors. The
    classifier is left out (it would hold random numbers: 2 MB for ResNet-18); timm drops a
    missing classifier on load, as for any checkpoint of another class count. Other tensors
    the feature pyramid lacks (e.g. a head norm) keep the plain model's initial values."""
    plain = timm.create_model(name, pretrained=False, in_chans=in_chans).state_dict()
    feats = features_model.state_dict()
    out = {k: v for k, v in plain.items() if not is_classifier_key(name, k)}
    for (fkey, tensor), pkey in zip(feats.items(), plain):
        if plain[pkey].shape != tensor.shape:
            raise UserError(f"cannot map {name} feature weights: {fkey} {tuple(tensor.shape)} vs "
                            f"{pkey} {tuple(plain[pkey].shape)}")
        out[pkey] = tensor.detach().cpu().contiguous()
    return out


def save_part_weights(state: dict[str, torch.Tensor], path: str | Path) -> Path:
    """Write the weights of one part of a network (a backbone, the depth head) as safetensors,
    without a config: the files ``model.encoder_weights`` and its siblings name."""
    return write_safetensors(state, path)


def depth_head_state(model: nn.Module) -> dict[str, torch.Tensor]:
    """Neck, attention and decoder tensors of a PhysDepth model, keyed ``part.name``."""
    return {f"{part}.{k}": v for part in HEAD_PARTS if hasattr(model, part)
            for k, v in getattr(model, part).state_dict().items()}


def load_depth_head_weights(model: nn.Module, path: str | Path) -> None:
    """Load a depth-head file into ``model``'s neck, attention and decoder.

    A tensor whose input-channel count is larger in the model (a decoder that also takes PPM
    features, appended last) gets the file's channels first and keeps its own remaining ones.
    Anything else that does not fit is refused, naming the file and the tensor."""
    path = Path(path).expanduser()
    if not path.is_file():
        raise UserError(f"{path}: decoder weight file not found")
    read_safetensors_header(path)  # declared sizes checked against the caps before loading
    try:
        saved = load_file(str(path))
    except Exception as exc:  # safetensors raises its own error types for bad files
        raise UserError(f"{path}: not a safetensors file ({str(exc).splitlines()[0][:120]})") from exc
    own = {f"{part}.{k}": v for part in HEAD_PARTS if hasattr(model, part)
           for k, v in getattr(model, part).state_dict(keep_vars=True).items()}
    missing = sorted(set(own) - set(saved))
    if missing:
        raise UserError(f"{path}: not depth-head weights of this model ({len(missing)} tensors "
                        f"missing, e.g. {', '.join(missing[:3])})")
    with torch.no_grad():
        for key, target in own.items():
            src = saved[key]
            if src.shape == target.shape:
                target.copy_(src)
            elif (src.dim() == target.dim() >= 2 and src.shape[0] == target.shape[0]
                  and src.shape[2:] == target.shape[2:] and src.shape[1] < target.shape[1]):
                target[:, :src.shape[1]].copy_(src)
            else:
                raise UserError(f"{path}: {key} has shape {tuple(src.shape)}, the model's is "
                                f"{tuple(target.shape)} (weights of another preset?)")
