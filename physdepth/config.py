"""One typed configuration tree for PhysDepth.

Every ablation of the paper is one field here. The tree is saved in every checkpoint and can be
read from / written to YAML; unknown keys and wrong types are refused with a one-line error.
"""
from __future__ import annotations

import dataclasses
import reprlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, get_type_hints

import yaml

from physdepth.constants import MAX_DEPTH, RCA_G
from physdepth.errors import UserError


class ConfigError(UserError, ValueError):
    """A configuration value or file is wrong (the message names it). A UserError, so every
    command reports it on one line with exit code 2, wherever the config came from (a file,
    an override, a checkpoint)."""


# Sizes a config may ask for. A config also arrives inside weight files (hostile ones too), and
# these numbers size allocations before anything else can refuse them: 100000x100000 input is a
# 120 GB tensor. The model pads any H, W to its stride (32), so no multiple is required.
MAX_IMAGE_SIDE = 8192          # data.height / data.width (KITTI 375x1242, nuScenes 900x1600)
MAX_BATCH_SIZE = 1024          # data.batch_size
MAX_CHANNELS = 8192            # model.neck_dim and each of model.decoder_channels (presets: <= 1024)
MAX_CONFIG_NESTING = 8         # a config is section -> key -> list: 3 levels; deeper is not a config
MAX_YAML_NODES = 10_000        # values in a config (a full one has ~150), aliases expanded
MAX_CONFIG_FILE_BYTES = 1 << 20
MESSAGE_EXCERPT = 200          # longest excerpt of a value or a YAML error quoted in a message

_REPR = reprlib.Repr()
_REPR.maxlevel, _REPR.maxlist, _REPR.maxdict, _REPR.maxstring, _REPR.maxother = 3, 8, 8, 60, 60


def excerpt(text: str, limit: int = MESSAGE_EXCERPT) -> str:
    """`text` on one line, cut to `limit` characters (messages must stay one short line)."""
    text = " ".join(str(text).split())
    return text if len(text) <= limit else text[:limit - 3] + "..."


def show(value: Any) -> str:
    """A bounded repr for error messages: an alias-expanded or deeply nested value would
    otherwise make a message of gigabytes (reprlib cuts depth and length)."""
    try:
        return excerpt(_REPR.repr(value), 120)
    except RecursionError:
        return "<too deeply nested>"


@dataclass
class ModelConfig:
    """The depth network, the Physical Prior Module and the pose network."""

    preset: str = "lite"                       # the default: see PRESETS
    encoder: str = "mobilenetv4_conv_small"    # timm model name of the base encoder
    # A local .safetensors/.pth file, or "timm": timm's pretrained weights of the encoder from the
    # Hugging Face hub (downloaded once into its cache; HF_HUB_OFFLINE=1: the cache only). Only
    # this explicit value reaches the network.
    encoder_weights: str | None = None
    decoder_weights: str | None = None         # local .safetensors of the depth decoder (physdepth pretrain)
    neck_dim: int = 192                        # UniDepth-style neck width (1024 in paper presets)
    decoder_channels: list[int] = field(default_factory=lambda: [16, 24, 48, 64, 96])
    decoder_block: str = "dw"                  # conv: 3x3 convolutions (Monodepth2) | dw: 1x1 + depthwise 3x3
    attention_heads: int = 4
    num_scales: int = 4                        # multi-scale outputs (1, 1/2, 1/4, 1/8)
    use_ppm: bool = True                       # False: the base MDE model alone
    input_channels: str = "RGB"                # channels the base network sees (others zeroed): R, G, RG, ...
    ppm_encoder: str = "convnext_atto"
    ppm_weights: str | None = None             # as encoder_weights, for the PPM's ConvNeXt ("timm" too)
    ppm_channels: str = "R"                    # R, G, B, RG, RB, GB, RGB
    ppm_resolution: str = "half"               # full | half: the ConvNeXt on the 2x2-pooled red channel
    ppm_input: str = "fr"                      # "fr": learned f(R) (identity at init); "r": raw R
    # trunk: f(R) = R + a residual from the PPM's last stage, upsampled (the paper; RCA trains the
    # ConvNeXt) | local: tone curve + 5x5 residual on R ("strict radiance") | wide: stride-8 head
    fr_head: str = "trunk"
    mu_mode: str = "global"                    # fixed | global (one learnable scalar) | pixel (a map)
    lambda_mode: str = "global"                # fixed | global | pixel; the paper's main text: global
    fixed_mu: float = 0.05                     # the fixed value, or the initial one of global / pixel
    fixed_lambda: float = 1.0
    pose_variant: str = "sfmlearner"           # sfmlearner | short
    pose_channels: str = "R"
    pose_translation_scale: float = 1.0        # translation output scale, metres (rotation: 0.01)
    pose_init_forward: float = 0.5             # untrained pose: this many metres straight ahead
    host: str = ""                             # "" = PhysDepth's own base; "resnet18" = Monodepth2-style host
    plugin_mode: str = "fusion"                # with a host and use_ppm: fusion | refine (physdepth.models.plugin)
    min_depth: float = 0.1                     # depth = 1/(alpha*sigmoid + beta)
    max_depth: float = MAX_DEPTH
    init_depth: float | None = 10.0            # untrained depth (m); None: sigmoid(0) ~ 2*min_depth


@dataclass
class LossConfig:
    """Weights and forms of the loss terms; a zero weight skips the term entirely."""

    photometric: float = 1.0
    rca: float = 1.0
    velocity: float = 0.05
    smoothness: float = 1e-3
    photometric_channels: str = "R"
    ssim_alpha: float = 0.85
    automask: bool = True
    # Leave warped pixels that land outside the source frame out of the photometric minimum
    # (Monodepth2 lets their border-padded values compete: False keeps that behaviour).
    # On by default since the main job's sweep (bench/results/main_job_sweep.json).
    mask_out_of_view: bool = True
    # Where each scale's photometric error is taken: full (its disparity upsampled to the input
    # size, Monodepth2) | scale (images and K area-downsampled to that scale's size, as SfMLearner
    # and Monodepth v1 do: at coarse scales a pixel covers more road, so a far-off depth there
    # still sees which way the error falls).
    photometric_resolution: str = "full"
    rca_form: str = "exp"                      # exp | linear | quadratic
    g: float = RCA_G
    rca_detach_target: bool = True
    # From this training step on, RCA's gradient also reaches the depth (d_ES attached), at
    # weight rca_attach_weight (None: loss.rca). -1: never (rca_detach_target alone decides).
    # Detached first, d_R can learn before it pulls on the depth.
    rca_attach_after: int = -1
    rca_attach_weight: float | None = None
    # (beyond the paper) Once attached, weight RCA's pull on d_ES per image by how far d_R agrees
    # with d_ES (losses.objective.rca_term). none: one attached term as above (the PPM's part
    # then also at rca_attach_weight) | open: split, the PPM part stays detached at loss.rca and
    # ungated, the depth part at rca_attach_weight, gate 1 | spearman: as open, the depth part of
    # each image times clamp((rho - rca_gate_min) / (1 - rca_gate_min), 0, 1), rho the Spearman
    # rank correlation of d_R and d_ES over RCA-valid pixels (no gradient). No effect while d_ES
    # is never attached.
    rca_gate: str = "none"
    rca_gate_min: float = 0.5                  # rho at or below which the spearman gate is shut, in [-1, 1)
    # Attached RCA compares d_ES with d_R times median(d_ES / d_R) per image (detached), so it
    # pulls on the depth's shape, not on the scale the velocity loss sets. The detached (PPM)
    # part is never aligned: μ keeps learning the metric scale from d_ES.
    rca_scale_invariant: bool = False
    rca_fidelity: float = 0.0                  # weight of |f(R) - R| (keeps f(R) a radiance)
    rca_normalise: bool = True


@dataclass
class DataConfig:
    """What to train on and at which size."""

    spec: str = "synth:night"                  # synth:COND | folder:DIR | kitti:DIR | robotcar:DIR | nuscenes:DIR
    height: int = 96
    width: int = 320
    batch_size: int = 4
    num_workers: int = 1
    train_samples: int = 4000                  # synthetic: samples per epoch
    val_samples: int = 64
    test_samples: int = 64
    augment_attenuation: bool = False          # Model B of the paper's study ablation
    augment_max_beta: float = 0.05
    # Model B's attenuation: depth from the network's own detached prediction ("model"; a user
    # with real video has no ground truth, and self-supervised training must not see it) or
    # from the ground truth ("gt": the runs recorded before the fix, kept reachable to rerun them).
    augment_depth: str = "model"
    # Model B's airlight A: "estimate" per frame (physics.estimate_airlight, the bright haze of a
    # fog frame; the paper's 0.1 on a night frame, physics.is_night) | "dark": the study's fixed
    # 0.1 on every frame (the runs recorded before the fix).
    augment_airlight: str = "estimate"
    flip: bool = True                          # training: mirror half the samples left-right (K follows)
    # Synthetic data: rendered samples kept on disk and read back by later epochs and runs
    # (physdepth/data/synth/cache.py). None: $PHYSDEPTH_CACHE_DIR, else $XDG_CACHE_HOME or
    # ~/.cache, /physdepth/render; "": no cache. `physdepth cache info | clear`.
    cache_dir: str | None = None
    cache_max_gb: float = 2.0                  # the cache's bound; least recently used files go first


@dataclass
class TrainConfig:
    """The training engine (Lightning) settings."""

    lr: float = 4e-4
    physics_lr: float = 1e-2                   # global RCA scalars (mu, lambda, tone curve): Adam moves
                                               # a scalar ~lr a step, 2e-4 would barely move them
    max_steps: int = 1000
    seed: int = 0
    # Torch intra-op CPU threads (0: torch's default, one per core). Part of what a run's numbers
    # depend on: the thread count changes the order of float sums, so 1 and 2 threads diverge.
    threads: int = 0
    # torch.use_deterministic_algorithms in warn-only mode (Lightning's deterministic="warn"):
    # CUDA ops without a deterministic kernel warn instead of stopping the run.
    deterministic: bool = True
    checkpoint_every: int = 100
    val_every: int = 0                         # steps between validations; 0: 10 × checkpoint_every
    log_every: int = 10
    precision: str = "32-true"
    accelerator: str = "auto"
    devices: str = "auto"
    strategy: str = "auto"
    num_nodes: int = 1
    max_nonfinite: int = 5                     # stop after this many non-finite losses in a row
    eval_max_depth: float = MAX_DEPTH
    predictions_to_write: int = 4
    # Convergence: the LR schedule, an EMA of the weights and
    # which weights model.safetensors holds (physdepth.training.module.lr_factor, docs/interfaces.md).
    # The defaults were picked from val numbers of the main job (lite from lite-day-synth, seed 0):
    # a constant LR beat cosine with warm-up, and the EMA (0.995) is what is saved and scored
    # (600 steps, bench/results/recipe_main_job.json); then 1000 steps at LR 4e-4 with out-of-view
    # samples masked beat 600 at 2e-4, val 0.233 against 0.328 (bench/results/main_job_sweep.json;
    # docs/training.md).
    schedule: str = "constant"                 # constant | step | cosine, over train.max_steps
    warmup_steps: int = 0                      # linear warm-up: step s < N runs at lr x (s+1)/N
    lr_final_ratio: float = 0.1                # the final LR as a fraction of lr (step: the factor
                                               # from 2/3 of max_steps on; cosine: the last step's)
    # Where training starts: auto (the start shipped for the run's preset: lite-day-synth for
    # lite; none for the others) | none (random init, or model.*_weights) | a shipped start's
    # name | a `physdepth pretrain` folder. model.*_weights set explicitly win over the start's
    # file for that part (physdepth.models.zoo).
    start: str = "auto"
    ema_decay: float = 0.995                   # EMA of the weights, updated every optimiser step; 0: off
    select: str = "ema"                        # what model.safetensors holds: last | best (val abs_rel) | ema


@dataclass
class Config:
    model: ModelConfig = field(default_factory=ModelConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    data: DataConfig = field(default_factory=DataConfig)
    train: TrainConfig = field(default_factory=TrainConfig)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def to_yaml(self) -> str:
        return yaml.safe_dump(self.to_dict(), sort_keys=False)


# The paper's presets and the CPU presets; `lite` is the default (DEFAULT_PRESET).
PRESETS: dict[str, dict[str, Any]] = {
    # From scratch (no weights can be fetched here), a CNN learns structure in hundreds of steps
    # where a ViT-tiny did not: tiny is a ResNet-18 pyramid. vit-tiny keeps the ViT path.
    "tiny": dict(encoder="resnet18", neck_dim=192, ppm_encoder="convnext_atto",
                 decoder_channels=[16, 24, 48, 64, 96]),
    # The default, chosen for speed: 0.44x a Monodepth2 ResNet-18 at 192x640 B=1 on one CPU thread,
    # PPM share 20 % (bench/results/candidates.json), night accuracy judged against tiny's in
    # the speed table (bench/results/accuracy_latency.json).
    "lite": dict(encoder="mobilenetv4_conv_small", neck_dim=192, ppm_encoder="convnext_atto",
                 decoder_channels=[16, 24, 48, 64, 96], decoder_block="dw", ppm_resolution="half"),
    "vit-tiny": dict(encoder="vit_tiny_patch16_224", neck_dim=192, ppm_encoder="convnext_atto",
                     decoder_channels=[16, 24, 48, 64, 96]),
    "vitb32": dict(encoder="vit_base_patch32_224", neck_dim=1024, ppm_encoder="convnext_tiny",
                   decoder_channels=[32, 64, 128, 256, 512]),
    "vitb16": dict(encoder="vit_base_patch16_224", neck_dim=1024, ppm_encoder="convnext_tiny",
                   decoder_channels=[32, 64, 128, 256, 512]),
    "convnext-t": dict(encoder="convnext_tiny", neck_dim=1024, ppm_encoder="convnext_tiny",
                       decoder_channels=[32, 64, 128, 256, 512]),
    "midas": dict(encoder="vit_base_patch16_384", neck_dim=1024, ppm_encoder="convnext_tiny",
                  decoder_channels=[32, 64, 128, 256, 512]),
}
DEFAULT_PRESET = "lite"
# Every preset names every lean option, so switching presets never keeps another's choice.
for _preset in PRESETS.values():
    _preset.setdefault("decoder_block", "conv")
    _preset.setdefault("ppm_resolution", "full")


def _coerce(value: Any, typ: Any, where: str) -> Any:
    """Convert a YAML / command-line value to the field's declared type, or refuse."""
    text = str(typ)
    if isinstance(value, str) and typ is not str and "str" not in text.split("|")[0]:
        try:
            value = yaml.load(value, Loader=_BoundedLoader)  # noqa: S506 - a SafeLoader
        except (yaml.YAMLError, ConfigError, RecursionError):
            raise ConfigError(f"{where}: cannot parse {show(value)}") from None
    if value is None and "None" in text:
        return None
    if "None" in text and getattr(typ, "__args__", None):  # X | None, given a value: checked as X
        typ = next(a for a in typ.__args__ if a is not type(None))
        text = str(typ)
    if typ is bool:
        if isinstance(value, bool):
            return value
        raise ConfigError(f"{where}: expected true/false, got {show(value)}")
    if typ is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where}: expected an integer, got {show(value)}")
        return value
    if typ is float:
        if isinstance(value, str):  # YAML 1.1 reads "1e-3" (no dot) as a string
            try:
                value = float(value)
            except ValueError:
                pass
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{where}: expected a number, got {show(value)}")
        try:
            return float(value)
        except OverflowError:  # an integer of 400 digits
            raise ConfigError(f"{where}: {show(value)} is too large for a number") from None
    if text.startswith("list"):
        if not isinstance(value, (list, tuple)) or not all(isinstance(v, int) for v in value):
            raise ConfigError(f"{where}: expected a list of integers, got {show(value)}")
        return list(value)
    if typ is str or text.startswith("str"):
        if not isinstance(value, (str, int, float)):
            raise ConfigError(f"{where}: expected a string, got {show(value)}")
        return str(value)
    return value


# Depths that must be strictly positive: a 0 m floor or cap means log(0) and 1/0 (the depth
# head's alpha = 1/min_depth, the metrics' log and gt/pred). Checked wherever a config is built.
_POSITIVE_DEPTHS = {("ModelConfig", "min_depth"), ("ModelConfig", "max_depth"),
                    ("TrainConfig", "eval_max_depth")}


# Older configs (and checkpoints) chose mu and lambda together; the key sets both.
_LEGACY_KEYS = {"mu_lambda": ("mu_mode", "lambda_mode")}


def _update(section: Any, values: dict[str, Any], where: str) -> None:
    hints = get_type_hints(type(section))
    for key, value in values.items():
        if key in _LEGACY_KEYS and isinstance(section, ModelConfig):
            _update(section, {k: value for k in _LEGACY_KEYS[key]}, where)
            continue
        if key not in hints:
            known = ", ".join(hints)
            raise ConfigError(f"{where}: unknown key {show(key)} (known: {known})")
        value = _coerce(value, hints[key], f"{where}.{key}")
        if (type(section).__name__, key) in _POSITIVE_DEPTHS and not (value > 0 and value < float("inf")):
            raise ConfigError(f"{where}.{key}={value}: depth must be a positive number of metres "
                              "(0 gives log(0) and a division by zero)")
        _check_size(type(section).__name__, key, value, f"{where}.{key}")
        _check_value(type(section).__name__, key, value, f"{where}.{key}")
        setattr(section, key, value)


# (section class, field) -> (lowest, highest) allowed; a list field bounds each entry.
_SIZE_BOUNDS: dict[tuple[str, str], tuple[int, int]] = {
    ("DataConfig", "height"): (1, MAX_IMAGE_SIDE), ("DataConfig", "width"): (1, MAX_IMAGE_SIDE),
    ("DataConfig", "batch_size"): (1, MAX_BATCH_SIZE),
    ("ModelConfig", "neck_dim"): (1, MAX_CHANNELS), ("ModelConfig", "decoder_channels"): (1, MAX_CHANNELS),
}


# (section class, field) -> the values it may take
_CHOICES: dict[tuple[str, str], tuple[str, ...]] = {
    ("TrainConfig", "schedule"): ("constant", "step", "cosine"),
    ("TrainConfig", "select"): ("last", "best", "ema"),
    ("LossConfig", "rca_gate"): ("none", "open", "spearman"),
    ("LossConfig", "photometric_resolution"): ("full", "scale"),
    ("DataConfig", "augment_depth"): ("model", "gt"),
    ("DataConfig", "augment_airlight"): ("estimate", "dark"),
}
# (section class, field) -> (test, what the message says the value must be)
_RANGES: dict[tuple[str, str], tuple[Any, str]] = {
    ("TrainConfig", "warmup_steps"): (lambda v: v >= 0, "0 (no warm-up) or a positive step count"),
    ("TrainConfig", "lr_final_ratio"): (lambda v: 0 <= v <= 1, "a fraction of train.lr in [0, 1]"),
    # 1 would freeze the average at the initial weights
    ("TrainConfig", "ema_decay"): (lambda v: 0 <= v < 1, "in [0, 1) (0: no EMA)"),
    # 1 would leave the gate shut at every rho (the ramp divides by 1 - rca_gate_min)
    ("LossConfig", "rca_attach_weight"): (lambda v: v is None or 0 <= v < float("inf"),
                                          "a number >= 0, or null (then loss.rca)"),
    ("LossConfig", "rca_gate_min"): (lambda v: -1 <= v < 1, "a rank correlation in [-1, 1)"),
}


def _check_value(section: str, key: str, value: Any, where: str) -> None:
    """Refuse a value outside the field's _CHOICES or _RANGES (one line naming field and value)."""
    choices = _CHOICES.get((section, key))
    if choices is not None and value not in choices:
        raise ConfigError(f"{where}={show(value)}: must be one of {', '.join(choices)}")
    bound = _RANGES.get((section, key))
    if bound is not None and not bound[0](value):
        raise ConfigError(f"{where}={show(value)}: must be {bound[1]}")


def check_train(train: TrainConfig, where: str = "train") -> None:
    """Refuse train settings that contradict each other (checked once a config is complete)."""
    if train.select == "ema" and train.ema_decay == 0:
        raise ConfigError(f"{where}.select=ema: needs train.ema_decay > 0 (0 keeps no average; "
                          "without an EMA choose train.select=last or best)")


def _check_size(section: str, key: str, value: Any, where: str) -> None:
    """Refuse sizes outside _SIZE_BOUNDS, wherever a config comes from (file, flag, weights)."""
    bounds = _SIZE_BOUNDS.get((section, key))
    if bounds is None:
        return
    lo, hi = bounds
    for v in (value if isinstance(value, list) else [value]):
        if v < lo:
            raise ConfigError(f"{where}={show(value)}: must be positive")
        if v > hi:
            raise ConfigError(f"{where}={show(value)}: must be at most {hi} (documented bound in "
                              "physdepth/config.py: larger sizes would allocate without limit)")


def _check_structure(data: Any, where: str) -> None:
    """Refuse a config nested deeper than MAX_CONFIG_NESTING or holding more than
    MAX_YAML_NODES values, walked without recursion and given up at the first excess: a
    hostile file may nest 200 000 levels, or share one list a million times (YAML aliases,
    pickle memo) so that every later walk (validation, repr, asdict) explodes."""
    count, stack = 0, [(data, 1)]
    while stack:
        item, depth = stack.pop()
        count += 1
        if count > MAX_YAML_NODES:
            raise ConfigError(f"{where}: more than {MAX_YAML_NODES} values (a config holds ~150)")
        if not isinstance(item, (dict, list, tuple)):
            continue
        if depth > MAX_CONFIG_NESTING:
            raise ConfigError(f"{where}: nested more than {MAX_CONFIG_NESTING} levels deep (a config "
                              "is sections of keys and values)")
        stack.extend((v, depth + 1) for v in (item.values() if isinstance(item, dict) else item))


def apply_preset(cfg: Config, preset: str) -> Config:
    """Set the model fields of a named preset (refuses unknown names)."""
    if preset not in PRESETS:
        raise ConfigError(f"unknown preset {show(preset)} (known: {', '.join(PRESETS)})")
    cfg.model.preset = preset
    _update(cfg.model, PRESETS[preset], f"preset {preset}")
    return cfg


def config_from_dict(data: dict[str, Any], where: str = "config") -> Config:
    """Build a Config from a nested dict (as saved in checkpoints or YAML)."""
    if not isinstance(data, dict):
        raise ConfigError(f"{where}: expected a mapping at the top level")
    _check_structure(data, where)
    cfg = Config()
    model = data.get("model", {}) or {}
    if isinstance(model, dict) and "preset" in model:
        try:
            apply_preset(cfg, str(model["preset"]))
        except ConfigError as exc:
            raise ConfigError(f"{where}: model.preset: {exc}") from None
    for name, values in data.items():
        if name not in ("model", "loss", "data", "train"):
            raise ConfigError(f"{where}: unknown section {show(name)} (known: model, loss, data, train)")
        if not isinstance(values, dict):
            raise ConfigError(f"{where}: section {name!r} must be a mapping")
        _update(getattr(cfg, name), values, f"{where}: {name}")
    check_train(cfg.train, f"{where}: train")
    return cfg


class _BoundedLoader(yaml.SafeLoader):
    """SafeLoader that refuses a document whose aliases would expand past MAX_YAML_NODES.

    PyYAML shares an aliased node instead of copying it, so a 400-byte "billion laughs" file
    loads cheaply; what explodes is everything that walks the result (validation, messages,
    asdict). The composed node graph is counted as if expanded, stopping at the bound, before
    any Python object is built."""

    _depth = 0

    def compose_node(self, parent, index):  # noqa: D102, ANN001 - PyYAML API
        # PyYAML composes recursively: stop a deep document here, in microseconds, instead of
        # at Python's recursion limit (seconds of unwinding, then a RecursionError)
        self._depth += 1
        try:
            if self._depth > MAX_CONFIG_NESTING:
                raise ConfigError(f"nested more than {MAX_CONFIG_NESTING} levels deep (a config is "
                                  "sections of keys and values)")
            return super().compose_node(parent, index)
        finally:
            self._depth -= 1

    def compose_document(self):  # noqa: D102 - PyYAML API
        node = super().compose_document()
        count, stack = 0, [node]
        while stack:
            item = stack.pop()
            count += 1
            if count > MAX_YAML_NODES:
                raise ConfigError(f"more than {MAX_YAML_NODES} values once its aliases (*name) are "
                                  "expanded (an alias bomb?)")
            if isinstance(item, yaml.SequenceNode):
                stack.extend(item.value)
            elif isinstance(item, yaml.MappingNode):
                stack.extend(v for pair in item.value for v in pair)
        return node


def load_config(path: str | Path) -> Config:
    """Read a YAML config file; errors name the file and stay one short line."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"{path}: config file not found")
    size = path.stat().st_size
    if size > MAX_CONFIG_FILE_BYTES:
        raise ConfigError(f"{path}: {size} bytes, too large for a config file "
                          f"(at most {MAX_CONFIG_FILE_BYTES})")
    try:
        data = yaml.load(path.read_text(), Loader=_BoundedLoader) or {}  # noqa: S506 - a SafeLoader
    except ConfigError as exc:
        raise ConfigError(f"{path}: {exc}") from None
    except RecursionError:
        raise ConfigError(f"{path}: not valid YAML (nested too deeply)") from None
    except (yaml.YAMLError, UnicodeDecodeError) as exc:
        first = next((ln for ln in str(exc).splitlines() if ln.strip()), type(exc).__name__)
        raise ConfigError(f"{path}: not valid YAML ({excerpt(first)})") from None
    return config_from_dict(data, where=str(path))


def apply_overrides(cfg: Config, overrides: list[str]) -> Config:
    """Apply `section.key=value` overrides from the command line."""
    for item in overrides:
        if "=" not in item or "." not in item.split("=", 1)[0]:
            raise ConfigError(f"override {item!r}: expected section.key=value, e.g. loss.rca=0")
        dotted, value = item.split("=", 1)
        section, key = dotted.split(".", 1)
        if section not in ("model", "loss", "data", "train"):
            raise ConfigError(f"override {item!r}: unknown section {section!r}")
        if section == "model" and key == "preset":
            apply_preset(cfg, value)
            continue
        _update(getattr(cfg, section), {key: value}, f"override {section}")
    check_train(cfg.train)
    return cfg
