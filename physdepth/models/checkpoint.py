"""Saving and safely loading PhysDepth weights.

Weights are stored as safetensors with the config in the metadata. Lightning `.ckpt` files are
read with `torch.load(weights_only=True)`, so a file that would need to run code to load is
refused instead of executed.

Before anything is loaded, the sizes a file declares are checked against caps tied to the
models PhysDepth builds (below): a safetensors header is parsed here, a `.ckpt`'s zip members
are listed, so a hostile file is refused before it can make us allocate.
"""
from __future__ import annotations

import copy
import json
import pickle
import zipfile
from pathlib import Path
from typing import Any

import torch

from physdepth.config import Config, ConfigError, config_from_dict, excerpt
from physdepth.constants import CONFIG_KEY, SELECTION_KEY
from physdepth.errors import DataError, UserError
from physdepth.files.safe_pickle import check_zip_member
from physdepth.files.safetensors import MAX_WEIGHTS_BYTES, read_safetensors_header, write_safetensors
from physdepth.models import build


# Caps on what a Lightning checkpoint may declare (those of a .safetensors file: files.safetensors).
# MAX_WEIGHTS_BYTES + Adam's two moments, the EMA's copy (train.ema_decay) and the best weights (train.select=best)
MAX_CKPT_BYTES = 5 * MAX_WEIGHTS_BYTES + (256 << 20)
MAX_CKPT_MEMBERS = 100_000
# torch.save stores zip members uncompressed (ratio 1; float weights would deflate ~1.1x): a
# member over 1 MiB that inflates more than 10x is a bomb, not a checkpoint.
MAX_CKPT_RATIO = 10
CKPT_RATIO_FLOOR = 1 << 20


def save_weights(model: torch.nn.Module | dict[str, torch.Tensor], cfg: Config, path: str | Path,
                 extra: dict[str, str] | None = None) -> None:
    """Write `model`'s weights (a module, or its state dict: the EMA's or the best step's
    copy) + config to a safetensors file atomically."""
    metadata = {CONFIG_KEY: json.dumps(cfg.to_dict()), "format": "physdepth", **(extra or {})}
    state = model if isinstance(model, dict) else model.state_dict()
    write_safetensors(state, path, metadata)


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


def _safetensors_config(path: Path) -> Any:
    """The config dict in a safetensors file's metadata (its sizes checked, nothing loaded)."""
    metadata, _ = read_safetensors_header(path)
    if CONFIG_KEY not in metadata:
        raise UserError(f"{path}: not a PhysDepth weights file (no {CONFIG_KEY} in its metadata)")
    try:
        return json.loads(metadata[CONFIG_KEY])
    except RecursionError:
        raise UserError(f"{path}: {CONFIG_KEY} metadata nests too deeply to be a config") from None
    except ValueError as exc:  # JSONDecodeError, an integer over int()'s 4300 digits
        raise UserError(f"{path}: {CONFIG_KEY} metadata is not valid JSON ({excerpt(str(exc), 120)})") from None


def _safetensors_tensors(path: Path) -> dict[str, torch.Tensor]:
    from safetensors import SafetensorError
    from safetensors.torch import load_file
    try:
        return load_file(str(path))
    except (SafetensorError, OSError, ValueError) as exc:
        raise UserError(f"{path}: not a readable safetensors file ({excerpt(str(exc), 120)})") from None


def _read_safetensors(path: Path) -> tuple[dict, dict[str, torch.Tensor]]:
    return _safetensors_config(path), _safetensors_tensors(path)


def _unpickling_refusal(path: Path, exc: Exception) -> UserError:
    """weights_only=True failed: a forbidden global (code) or bytes that are no pickle at all."""
    lines = [ln.strip() for ln in str(exc).splitlines() if ln.strip()]
    code = next((ln for ln in lines if "GLOBAL" in ln), None)
    if code is not None:
        return UserError(f"{path}: refused: loading it would run code from the file ({code[:160]}); "
                         "only plain tensors and values are accepted")
    return UserError(f"{path}: not a readable checkpoint (not a PyTorch / Lightning file, or corrupted)")


def check_ckpt_archive(path: Path) -> None:
    """Refuse, before torch.load, a `.ckpt` that is not the zip torch.save writes or whose
    members declare more than a PhysDepth checkpoint can hold (each, in all) or inflate like
    a zip bomb: torch allocates every member's declared size when it loads it."""
    try:
        if not zipfile.is_zipfile(path):
            raise UserError(f"{path}: not a readable checkpoint (not the zip archive torch.save "
                            "writes: truncated, or another format)")
        with zipfile.ZipFile(path) as zf:
            members = zf.infolist()
    except (OSError, zipfile.BadZipFile, ValueError) as exc:
        raise UserError(f"{path}: not a readable checkpoint ({excerpt(str(exc), 120)})") from None
    if len(members) > MAX_CKPT_MEMBERS:
        raise UserError(f"{path}: {len(members)} zip members, over the cap of {MAX_CKPT_MEMBERS}")
    try:
        for info in members:
            check_zip_member(info, str(path), MAX_CKPT_BYTES, MAX_CKPT_RATIO, CKPT_RATIO_FLOOR)
    except DataError as exc:
        raise UserError(str(exc)) from None
    total = sum(info.file_size for info in members)
    if total > MAX_CKPT_BYTES:
        raise UserError(f"{path}: members total {total} bytes uncompressed, over the cap of "
                        f"{MAX_CKPT_BYTES} for a PhysDepth checkpoint")


def _load_lightning(path: Path) -> dict:
    """The checkpoint dict of a PhysDepth Lightning `.ckpt`, read without running code."""
    check_ckpt_archive(path)
    try:
        ckpt = torch.load(str(path), map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as exc:
        raise _unpickling_refusal(path, exc) from None
    except (RuntimeError, EOFError, OSError, ValueError, IndexError, KeyError, RecursionError,
            zipfile.BadZipFile) as exc:
        raise UserError(f"{path}: not a readable checkpoint (truncated or another format: "
                        f"{str(exc).splitlines()[0][:120] if str(exc) else type(exc).__name__})") from None
    if not isinstance(ckpt, dict) or not isinstance(ckpt.get("hyper_parameters"), dict) \
            or CONFIG_KEY not in ckpt["hyper_parameters"]:
        raise UserError(f"{path}: not a PhysDepth checkpoint (another program's? no {CONFIG_KEY} inside)")
    if not isinstance(ckpt.get("state_dict"), dict):
        raise UserError(f"{path}: PhysDepth checkpoint without a state_dict (corrupted?)")
    return ckpt


def _prefixed(state: dict, prefix: str) -> dict[str, torch.Tensor]:
    return {k.removeprefix(prefix): v for k, v in state.items() if isinstance(k, str) and k.startswith(prefix)}


def _model_state(ckpt: dict) -> dict[str, torch.Tensor]:
    """The trained weights (what a resume continues)."""
    return _prefixed(ckpt["state_dict"], "model.")


def _selected_state(ckpt: dict) -> dict[str, torch.Tensor]:
    """The weights the run's train.select puts in model.safetensors, as of this checkpoint: the
    EMA's (select=ema), the best validated so far (select=best, once a validation scored one),
    else the trained weights. Evaluating or exporting a `.ckpt` then runs the model the run's
    own model.safetensors holds, not the raw weights beside its average."""
    cfg = ckpt["hyper_parameters"][CONFIG_KEY]
    train = cfg.get("train") if isinstance(cfg, dict) else None
    select = train.get("select", "last") if isinstance(train, dict) else "last"
    if select == "ema":
        ema = _prefixed(ckpt["state_dict"], "ema.module.")
        if ema:
            return ema
    if select == "best":
        best = (ckpt.get(SELECTION_KEY) or {}).get("best")
        if isinstance(best, dict) and isinstance(best.get("state"), dict):
            return best["state"]
    return _model_state(ckpt)


def _read_lightning(path: Path) -> tuple[dict, dict[str, torch.Tensor]]:
    ckpt = _load_lightning(path)
    return ckpt["hyper_parameters"][CONFIG_KEY], _selected_state(ckpt)


def _config(cfg_dict: Any, path: Path) -> Config:
    """The file's config, validated (sizes, nesting) before anything is built from it."""
    try:
        return config_from_dict(cfg_dict, where=f"{path} (config)")
    except ConfigError as exc:
        raise UserError(str(exc)) from None
    except RecursionError:
        raise UserError(f"{path} (config): nests too deeply to be a config") from None


def _without_weight_files(cfg: Config) -> Config:
    """The weights come from the checkpoint: never fetch or look for pretrained part files
    (the encoder's, the PPM's, the depth head's may have moved since training)."""
    cfg.model.encoder_weights = None
    cfg.model.ppm_weights = None
    cfg.model.decoder_weights = None
    return cfg


def check_resume_checkpoint(path: str | Path, cfg: Config) -> None:
    """Refuse (one-line UserError) a `last.ckpt` that `--resume` could not continue `cfg`
    from, with the same safe reader as :func:`load_model`, before the run folder is written:
    code or bomb-like content, not PhysDepth's, a bad config, no training state, or weights
    that do not fit the run's model."""
    path = Path(path)
    ckpt = _load_lightning(path)
    _config(ckpt["hyper_parameters"][CONFIG_KEY], path)
    if not isinstance(ckpt.get("optimizer_states"), list) or not isinstance(ckpt.get("global_step"), int):
        raise UserError(f"{path}: not a resumable training checkpoint (no optimizer state or step)")
    model = build.build_model(_without_weight_files(copy.deepcopy(cfg)))
    _check_shapes(path, model, _model_state(ckpt), cfg.model.preset)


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
    path = _resolve(Path(path))
    if path.suffix == ".safetensors":
        # the config is validated (sizes, nesting) before a single tensor is loaded
        cfg = _without_weight_files(_config(_safetensors_config(path), path))
        state = _safetensors_tensors(path)
    else:
        cfg_dict, state = _read_lightning(path)
        cfg = _without_weight_files(_config(cfg_dict, path))
    model = build.build_model(cfg)
    _check_shapes(path, model, state, cfg.model.preset)
    model.load_state_dict(state, strict=True)
    return model.eval(), cfg
