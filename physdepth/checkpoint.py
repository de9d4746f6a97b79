"""Saving and safely loading PhysDepth weights.

Weights are stored as safetensors with the config in the metadata. Lightning `.ckpt` files are
read with `torch.load(weights_only=True)`, so a file that would need to run code to load is
refused instead of executed.
"""
from __future__ import annotations

import json
import os
import pickle
from pathlib import Path

import torch

from .config import Config, ConfigError, config_from_dict
from .errors import UserError

CONFIG_KEY = "physdepth_config"


def save_weights(model: torch.nn.Module, cfg: Config, path: str | Path,
                 extra: dict[str, str] | None = None) -> None:
    """Write `model`'s weights + config to a safetensors file atomically."""
    from safetensors.torch import save_file
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    metadata = {CONFIG_KEY: json.dumps(cfg.to_dict()), "format": "physdepth", **(extra or {})}
    tensors = {k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()}
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    save_file(tensors, str(tmp), metadata=metadata)
    os.replace(tmp, path)


def _resolve(path: Path) -> Path:
    """A run directory resolves to its final weights, else its last checkpoint."""
    if path.is_dir():
        for candidate in (path / "model.safetensors", path / "checkpoints" / "last.ckpt"):
            if candidate.is_file():
                return candidate
        raise UserError(f"{path}: run directory has neither model.safetensors nor checkpoints/last.ckpt")
    if not path.is_file():
        raise UserError(f"{path}: checkpoint not found")
    return path


def _read_safetensors(path: Path) -> tuple[dict, dict[str, torch.Tensor]]:
    from safetensors import SafetensorError
    from safetensors.torch import load_file
    try:
        from safetensors import safe_open
        with safe_open(str(path), framework="pt") as f:
            metadata = f.metadata() or {}
        tensors = load_file(str(path))
    except (SafetensorError, OSError, ValueError) as exc:
        raise UserError(f"{path}: not a readable safetensors file ({exc})") from None
    if CONFIG_KEY not in metadata:
        raise UserError(f"{path}: not a PhysDepth weights file (no {CONFIG_KEY} in its metadata)")
    try:
        return json.loads(metadata[CONFIG_KEY]), tensors
    except json.JSONDecodeError as exc:
        raise UserError(f"{path}: {CONFIG_KEY} metadata is not valid JSON ({exc})") from None


def _unpickling_refusal(path: Path, exc: Exception) -> UserError:
    """weights_only=True failed: a forbidden global (code) or bytes that are no pickle at all."""
    lines = [ln.strip() for ln in str(exc).splitlines() if ln.strip()]
    code = next((ln for ln in lines if "GLOBAL" in ln), None)
    if code is not None:
        return UserError(f"{path}: refused: loading it would run code from the file ({code[:160]}); "
                         "only plain tensors and values are accepted")
    return UserError(f"{path}: not a readable checkpoint (not a PyTorch / Lightning file, or corrupted)")


def _read_lightning(path: Path) -> tuple[dict, dict[str, torch.Tensor]]:
    try:
        ckpt = torch.load(str(path), map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as exc:
        raise _unpickling_refusal(path, exc) from None
    except (RuntimeError, EOFError, OSError, ValueError, IndexError, KeyError) as exc:
        raise UserError(f"{path}: not a readable checkpoint (truncated or another format: "
                        f"{str(exc).splitlines()[0][:120] if str(exc) else type(exc).__name__})") from None
    if not isinstance(ckpt, dict) or CONFIG_KEY not in (ckpt.get("hyper_parameters") or {}):
        raise UserError(f"{path}: not a PhysDepth checkpoint (another program's? no {CONFIG_KEY} inside)")
    state_dict = ckpt.get("state_dict")
    if not isinstance(state_dict, dict):
        raise UserError(f"{path}: PhysDepth checkpoint without a state_dict (corrupted?)")
    state = {k.removeprefix("model."): v for k, v in state_dict.items() if k.startswith("model.")}
    return ckpt["hyper_parameters"][CONFIG_KEY], state


def _check_shapes(path: Path, model: torch.nn.Module, state: dict[str, torch.Tensor], preset: str) -> None:
    """Refuse weights whose names or shapes do not fit the model the file's config describes
    (load_state_dict would raise a size-mismatch RuntimeError even with strict=False)."""
    own = model.state_dict()
    missing = [k for k in own if k not in state]
    unexpected = [k for k in state if k not in own]
    wrong = [k for k in own if k in state and tuple(own[k].shape) != tuple(state[k].shape)]
    if missing or unexpected or wrong:
        example = (f"{wrong[0]}: file {tuple(state[wrong[0]].shape)} vs model {tuple(own[wrong[0]].shape)}"
                   if wrong else (missing or unexpected)[0])
        raise UserError(f"{path}: weights do not match preset {preset!r} of its config "
                        f"({len(missing)} missing, {len(unexpected)} unexpected, {len(wrong)} "
                        f"wrong-shape tensors, e.g. {example})")


def load_model(path: str | Path) -> tuple[torch.nn.Module, Config]:
    """Load a PhysDepth model (eval mode) from a run dir, `.safetensors` or Lightning `.ckpt`."""
    from .build import build_model
    path = _resolve(Path(path))
    if path.suffix == ".safetensors":
        cfg_dict, state = _read_safetensors(path)
    else:
        cfg_dict, state = _read_lightning(path)
    try:
        cfg = config_from_dict(cfg_dict, where=f"{path} (config)")
    except ConfigError as exc:
        raise UserError(str(exc)) from None
    # Weights come from this file: never fetch or look for pretrained backbones.
    cfg.model.encoder_weights = None
    cfg.model.ppm_weights = None
    model = build_model(cfg)
    _check_shapes(path, model, state, cfg.model.preset)
    model.load_state_dict(state, strict=True)
    return model.eval(), cfg
