"""Weights shipped inside the package, by name, each checked against its recorded SHA-256.

Two kinds live in ``physdepth/models/shipped/``:

* **Starts** (``train.start``): a ``physdepth pretrain`` folder (encoder, depth head and PPM
  files and their ``pretrain.json``) that a training run begins from. ``lite-day-synth`` is the
  ``lite`` preset trained with dense depth on the synthetic day world; the main job
  (``physdepth train``) starts from it, so that a fresh machine needs no set-up step.
* **Models** (``--checkpoint NAME``, ``physdepth.load(NAME)``): a finished model, one
  ``.safetensors`` file with its config, used when no checkpoint is given.

A file whose bytes do not match its recorded sum is refused, naming it: a truncated or edited
file never reaches a network.
"""
from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
from dataclasses import dataclass
from pathlib import Path

from physdepth.config import Config, ModelConfig
from physdepth.errors import UserError

SHIPPED = Path(__file__).with_name("shipped")
SUMS = "SHA256SUMS"
# train.start values that are not names or folders.
START_AUTO = "auto"      # the shipped start of the run's preset, if there is one; else none
START_NONE = "none"      # the encoders' own initialisation (random, or model.*_weights)


@dataclass(frozen=True)
class Shipped:
    """One named set of weights: where it lies under SHIPPED and what it is."""

    name: str
    path: str               # relative to SHIPPED: a folder (a start) or a .safetensors (a model)
    preset: str             # the model preset its weights fit
    description: str


STARTS: dict[str, Shipped] = {
    "lite-day-synth": Shipped("lite-day-synth", "lite-day-synth", "lite",
                              "lite, trained with dense depth on the synthetic day world "
                              "(physdepth pretrain --preset lite --height 96 --width 320)"),
}
MODELS: dict[str, Shipped] = {
    "physdepth-lite-synth": Shipped("physdepth-lite-synth", "physdepth-lite-synth.safetensors", "lite",
                                    "lite from lite-day-synth, self-supervised on synthetic night, "
                                    "fog and rain together (docs/model_card.md)"),
}
# What predict, evaluate, study and demo use when no --checkpoint is given.
DEFAULT_MODEL = "physdepth-lite-synth"


def read_sums(path: Path) -> dict[str, str]:
    """{file name: sha256} of a SHA256SUMS file (``<sha256>  <name>`` lines; ``#`` comments)."""
    sums = {}
    for line in path.read_text().splitlines():
        if line.strip() and not line.startswith("#"):
            digest, name = line.split(maxsplit=1)
            sums[name.strip()] = digest
    return sums


def sha256_file(path: Path) -> str:
    """Hex SHA-256 of a file, read in 1 MiB blocks."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


@functools.lru_cache(maxsize=None)
def _verified(rel: str) -> Path:
    """The shipped file or folder ``rel``, every file checked against SHIPPED/SHA256SUMS (once
    per process)."""
    target = SHIPPED / rel
    if not (SHIPPED / SUMS).is_file():
        raise UserError(f"{SHIPPED / SUMS}: missing (a damaged install: reinstall physdepth)")
    sums = read_sums(SHIPPED / SUMS)
    files = sorted(n for n in sums if n == rel or n.startswith(rel + "/"))
    if not files:
        raise UserError(f"{target}: no recorded checksum (not a shipped file)")
    for name in files:
        got = sha256_file(SHIPPED / name) if (SHIPPED / name).is_file() else None
        if got is None:
            raise UserError(f"{SHIPPED / name}: shipped weights missing (reinstall physdepth)")
        if got != sums[name]:
            raise UserError(f"{SHIPPED / name}: sha256 {got[:16]}… does not match the recorded "
                            f"{sums[name][:16]}… (a damaged install: reinstall physdepth)")
    return target


# The model fields a start's pretrain.json names: a start fits a model that has all of them.
START_FIELDS = ("encoder", "ppm_encoder", "ppm_channels", "decoder_channels", "neck_dim")


def fits(folder: Path, model: ModelConfig) -> bool:
    """Whether the parts a pretrain folder holds are those of ``model`` (its pretrain.json)."""
    try:
        meta = json.loads((folder / "pretrain.json").read_text())
    except (OSError, ValueError):
        return False
    return all(meta.get(k) == getattr(model, k) for k in START_FIELDS if k in meta)


def start_folder(value: str, preset: str, model: ModelConfig | None = None) -> Path | None:
    """The pretrain folder a run of ``preset`` starts from for ``train.start=value``: ``auto``
    (the shipped start of that preset when its parts are ``model``'s, else None), ``none``
    (None), a shipped start's name, or a ``physdepth pretrain`` output folder. Anything else is
    refused in one line."""
    if value == START_NONE:
        return None
    if value == START_AUTO:
        match = [s for s in STARTS.values() if s.preset == preset]
        if not match:
            return None
        folder = _verified(match[0].path)
        # a preset with its encoder (or decoder, PPM) changed is another network: from scratch
        return folder if model is None or fits(folder, model) else None
    if value in STARTS:
        start = STARTS[value]
        if start.preset != preset:
            raise UserError(f"train.start={value}: a start for preset {start.preset}, but the run's "
                            f"preset is {preset} (train.start=none starts from random weights)")
        return _verified(start.path)
    folder = Path(value).expanduser()
    if not (folder / "pretrain.json").is_file():
        raise UserError(f"train.start={value}: not auto, none, a shipped start "
                        f"({', '.join(STARTS)}) or a `physdepth pretrain` folder (no pretrain.json)")
    return folder


def start_files(folder: Path, host: str | None = None) -> dict[str, Path]:
    """{model field: file} of a pretrain folder: ``encoder_weights``, ``decoder_weights``,
    ``ppm_weights`` (those it holds). For a plugged ``host`` (``model.host``) without the depth
    head: the host keeps its own decoder, which PhysDepth's does not fit."""
    try:
        files = json.loads((folder / "pretrain.json").read_text())["files"]
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise UserError(f"{folder / 'pretrain.json'}: unreadable ({type(exc).__name__})") from None
    return {key: (folder / name).resolve() for key, name in files.items()
            if not (host and key == "decoder_weights")}


def model_file(name: str) -> Path | None:
    """The verified file of a shipped model's name, None if ``name`` names none."""
    shipped = MODELS.get(str(name))
    return _verified(shipped.path) if shipped is not None else None


def with_start(cfg: Config) -> tuple[Config, dict[str, str] | None]:
    """``cfg`` with the model's weight files filled in from ``train.start`` (fields already set
    keep their value), and a record of what was used (None when the run starts from nothing).
    Idempotent: a config resolved once resolves to itself, with the same record."""
    folder = start_folder(cfg.train.start, cfg.model.preset, cfg.model)
    if folder is None:
        return cfg, None
    files = start_files(folder, cfg.model.host)
    model = dataclasses.replace(cfg.model, **{k: str(v) for k, v in files.items()
                                              if getattr(cfg.model, k) is None})
    used = {k: v for k, v in files.items() if getattr(model, k) == str(v)}
    record = {"start": cfg.train.start, "folder": str(folder),
              "sha256": {k: sha256_file(v) for k, v in used.items()}}
    return dataclasses.replace(cfg, model=model), record
