"""Turn a data spec string (`synth:night`, `synth:night+fog`, `synth:night,scenes=rural+canyon`,
`folder:DIR`, `kitti:DIR`, ...) into a dataset."""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from physdepth.config import ConfigError, _BoundedLoader, excerpt
from physdepth.constants import MAX_DEPTH
from physdepth.data.readers.folder import FolderDataset
from physdepth.data.readers.kitti import KittiDataset
from physdepth.data.readers.nuscenes import NuScenesDataset
from physdepth.data.readers.robotcar import RobotCarDataset
from physdepth.data.readers.triplets import number
from physdepth.data.synth.cache import DEFAULT_MAX_GB
from physdepth.data.synth.dataset import SyntheticDataset
from physdepth.data.synth.mixed import SEPARATOR, MixedConditions, split_conditions
from physdepth.errors import UserError

KINDS = ("synth", "folder", "kitti", "robotcar", "nuscenes")
# options of a synth: spec, e.g. synth:night,scenes=rural+canyon (SyntheticDataset's arguments)
SYNTH_OPTIONS = ("scenes", "camera", "cache_dir", "cache_max_gb")


@dataclass(frozen=True)
class DataSpec:
    """A parsed `--data` value: kind, location (a condition for synth, a folder otherwise) and
    `key=value` options after a comma, e.g. `robotcar:/data/rc,max_depth=40`."""

    kind: str
    location: str
    options: tuple[tuple[str, str], ...] = ()

    @property
    def option_dict(self) -> dict[str, str]:
        return dict(self.options)


def parse_spec(spec: str) -> DataSpec:
    """Parse and validate a data spec; the error names the spec and what is wrong."""
    if ":" not in spec:
        raise UserError(f"--data {_quote(spec)}: expected KIND:WHERE with KIND one of {', '.join(KINDS)} "
                        "(e.g. synth:night or folder:/path/to/data)")
    kind, rest = spec.split(":", 1)
    if kind not in KINDS:
        raise UserError(f"--data {_quote(spec)}: unknown data kind {_quote(kind)} (known: {', '.join(KINDS)})")
    location, *opts = rest.split(",")
    options = []
    for opt in opts:
        if "=" not in opt:
            raise UserError(f"--data {_quote(spec)}: option {_quote(opt)} must be key=value")
        k, v = opt.split("=", 1)
        options.append((k.strip(), v.strip()))
    if not location:
        raise UserError(f"--data {_quote(spec)}: missing {'condition' if kind == 'synth' else 'folder'} "
                        f"after '{kind}:'")
    if kind != "synth" and not _is_dir(location):
        raise UserError(f"--data {_quote(spec)}: folder {_quote(location)} does not exist")
    return DataSpec(kind, location, tuple(options))


def _quote(spec: str) -> str:
    """The spec for messages: quoted, at most 200 characters."""
    return excerpt(repr(spec), 200)


def _is_dir(location: str) -> bool:
    try:
        return Path(location).is_dir()
    except OSError:  # a name too long for the file system
        return False


def _reader(kind: str):
    if kind == "folder":
        return FolderDataset
    if kind == "kitti":
        return KittiDataset
    if kind == "robotcar":
        return RobotCarDataset
    if kind == "nuscenes":
        return NuScenesDataset
    raise AssertionError(kind)


def _typed(value: str) -> Any:
    """An option's value as YAML (numbers, lists, none), read with the config's bounded loader
    (no alias bombs, no deep nesting); text that is not YAML stays text."""
    import yaml

    try:
        return yaml.load(value, Loader=_BoundedLoader)  # noqa: S506 - a SafeLoader
    except (yaml.YAMLError, ConfigError, RecursionError):
        return value


def build_dataset(spec: str, split: str, height: int, width: int, with_sources: bool = True,
                  num_samples: int | None = None, seed: int = 0, cache_dir: str | Path | None = None,
                  cache_max_gb: float | None = None):
    """Build the dataset named by `spec` for `split` at (height, width).

    `num_samples` sizes the synthetic sets (ignored by real data); `seed` offsets the synthetic
    world so runs can be repeated on other scenes. `cache_dir` keeps the synthetic world's
    rendered samples on disk there, at most `cache_max_gb` (None: render every time;
    physdepth/data/synth/cache.py); real data is read from its files anyway.
    """
    parsed = parse_spec(spec)
    options = {k: _typed(v) for k, v in parsed.options}
    if parsed.kind == "synth":
        cache = {} if cache_dir is None else dict(
            cache_dir=cache_dir, cache_max_gb=DEFAULT_MAX_GB if cache_max_gb is None else cache_max_gb)
        unknown = sorted(set(options) - set(SYNTH_OPTIONS))
        if unknown:
            raise UserError(f"--data {_quote(spec)}: unknown synthetic option {_quote(unknown[0])} "
                            f"(known: {', '.join(SYNTH_OPTIONS)})")
        common = dict(split=split, num_samples=num_samples or 64, height=height, width=width,
                      seed=seed, with_sources=with_sources, **{**cache, **options})
        try:
            if SEPARATOR in parsed.location:   # synth:night+fog+rain: the conditions take turns
                return MixedConditions(split_conditions(parsed.location), **common)
            return SyntheticDataset(condition=parsed.location, **common)
        except UserError as exc:
            raise UserError(f"--data {_quote(spec)}: {exc}") from None
    reader = _reader(parsed.kind)
    try:
        return reader(parsed.location, split=split, height=height, width=width,
                      with_sources=with_sources, **options)
    except TypeError as exc:
        raise UserError(f"--data {_quote(spec)}: {exc}") from None
    except OSError as exc:  # an option naming a path the file system refuses (too long, no access)
        raise UserError(f"--data {_quote(spec)}: {excerpt(str(exc), 200)}") from None


def default_protocol(spec: str) -> dict[str, Any]:
    """The evaluation protocol the field uses for this dataset (caps, crop, median scaling)."""
    parsed = parse_spec(spec)
    if parsed.kind in ("synth", "folder"):
        proto: dict[str, Any] = dict(min_depth=1e-3, max_depth=MAX_DEPTH, crop=None, median_scaling=True)
    else:
        proto = dict(getattr(_reader(parsed.kind), "EVAL_PROTOCOL", {}))
    # A depth cap chosen in the spec (e.g. robotcar:DIR,max_depth=40) is the evaluation cap too.
    for key in ("max_depth", "min_depth"):
        if key in parsed.option_dict:
            try:
                proto[key] = number(_typed(parsed.option_dict[key]), key, positive=True)
            except UserError as exc:
                raise UserError(f"--data {_quote(spec)}: {exc}") from None
    proto["dataset"] = spec
    return proto
