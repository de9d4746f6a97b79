"""An on-disk cache of rendered synthetic samples, so later epochs and later runs read them.

Rendering a 96×320 sample takes about half a second on a CPU core that the training step needs
too; reading it back takes about a millisecond. A sample is a pure function of the world's
version and (condition, split, seed, index, size, frames, scene types, camera), which is its key:

    ROOT/<world>/<condition>-<split>-seed<S>-<H>x<W>-<F>f[-<scenes>-<camera>]/<index>.npz

(the last part only for other scene types than the canyon, or another camera).
``<world>`` is ``v<WORLD_VERSION>-<digest>``: render.WORLD_VERSION (bumped by hand when
rendering changes) and a digest of the render code (synth/render.py, scene.py, dataset.py,
camera.py, scenes/*.py) and of what else decides the pixels (NumPy and OpenCV versions, the
machine's architecture and NumPy's SIMD features), so neither a forgotten bump nor another NumPy
can serve a stale sample. Files hold the 8-bit images as uint8 (exactly the rendered float32
levels; any image that would not round-trip is stored as float32), depth as float32, K, the
distances and the moving mask:
a cached sample is bit-identical to a fresh render.

- Writes are atomic (a uniquely named temporary file, then ``os.replace``): two DataLoader
  workers writing the same key both leave a complete file, and a reader never sees half of one.
- A file that does not read back as a valid sample of its key (truncated, corrupted, another
  format) is re-rendered and replaced, never trusted.
- The cache is bounded (``data.cache_max_gb``): past the bound, the least recently used files
  (by mtime, which a read refreshes) are removed until it is back under 80 % of it.
- The default location is ``$PHYSDEPTH_CACHE_DIR``, else ``$XDG_CACHE_HOME/physdepth/render``,
  else ``~/.cache/physdepth/render``; ``data.cache_dir`` names another, ``""`` turns it off.
  ``physdepth cache info`` / ``physdepth cache clear`` show and empty it.
"""
from __future__ import annotations

import functools
import hashlib
import logging
import math
import os
import platform
import re
import secrets
import time
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from physdepth.data.synth import render as synth_render
from physdepth.errors import UserError

log = logging.getLogger(__name__)

DEFAULT_MAX_GB = 2.0               # the main job (600 steps × 4 samples at 96×320) needs ~1 GB
ENV_DIR = "PHYSDEPTH_CACHE_DIR"
TAG_NAME = "CACHEDIR.TAG"          # https://bford.info/cachedir/: backup tools skip the folder
TAG_TEXT = ("Signature: 8a477f597d28d172789f06886806bc55\n"
            "# This folder is PhysDepth's render cache (physdepth cache info | clear).\n")
SUFFIX = ".npz"
TMP_MARK = ".tmp-"                 # in the names of files being written
STALE_TMP_S = 3600.0               # a temporary file this old belongs to a dead writer
EVICT_TO = 0.8                     # evict down to this share of the bound
RESCAN_EVERY = 64                  # writes between re-counting the cache (other processes write)
_WORLD_DIR = re.compile(r"^v\d+-[0-9a-f]{12}$")
# the modules whose code decides the pixels (the scene types' package included)
_RENDER_CODE = ("render.py", "scene.py", "dataset.py", "camera.py", "scenes/*.py")
_LEVELS = np.float32(255.0)


def default_cache_dir() -> Path:
    """$PHYSDEPTH_CACHE_DIR, else $XDG_CACHE_HOME/physdepth/render (an absolute path only, as
    the XDG spec says), else ~/.cache/physdepth/render."""
    if os.environ.get(ENV_DIR):
        return Path(os.environ[ENV_DIR]).expanduser()
    xdg = os.environ.get("XDG_CACHE_HOME", "")
    base = Path(xdg) if xdg and os.path.isabs(xdg) else Path.home() / ".cache"
    return base / "physdepth" / "render"


def resolve_cache_dir(value: str | os.PathLike | None) -> Path | None:
    """``data.cache_dir`` → the folder to use: None → :func:`default_cache_dir`, "" → None (no
    cache), else the path (``~`` expanded)."""
    if value is None:
        return default_cache_dir()
    if str(value).strip() == "":
        return None
    return Path(value).expanduser()


def check_max_gb(value: Any, what: str = "data.cache_max_gb") -> float:
    """A valid bound in gigabytes, or UserError naming ``what``."""
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) \
            or value <= 0:
        raise UserError(f"{what}={value!r}: must be a positive number of gigabytes "
                        "(data.cache_dir='' turns the cache off)")
    return float(value)


@functools.lru_cache(maxsize=1)
def world_version() -> str:
    """``v<WORLD_VERSION>-<12 hex digits>``: the cache folder of this world (see module doc)."""
    digest = hashlib.sha256()
    here = Path(__file__).parent
    for pattern in _RENDER_CODE:
        for path in sorted(here.glob(pattern)):
            name = path.relative_to(here).as_posix()
            digest.update(name.encode() + b"\0" + path.read_bytes() + b"\0")
    import cv2
    features = _numpy_cpu_features()
    digest.update(repr((np.__version__, cv2.__version__, platform.machine(), features)).encode())
    return f"v{synth_render.WORLD_VERSION}-{digest.hexdigest()[:12]}"


def _numpy_cpu_features() -> tuple[str, ...]:
    """The SIMD extensions NumPy dispatches to here (they can change a float's last bit)."""
    for mod in ("numpy._core._multiarray_umath", "numpy.core._multiarray_umath"):
        try:
            import importlib
            found = getattr(importlib.import_module(mod), "__cpu_features__", None)
        except ImportError:
            continue
        if found:
            return tuple(sorted(k for k, on in found.items() if on))
    return ()


@dataclass
class RenderedSample:
    """What a synthetic sample is made of (numpy, as rendered): images (H, W, 3) float32 in
    [0, 1] on 8-bit levels, sources (S, H, W, 3), depth (H, W) float32, K (3, 3) float32,
    distance (S,) float64, moving (H, W) bool (the target frame's moving mask)."""

    image: np.ndarray
    sources: np.ndarray
    depth: np.ndarray
    K: np.ndarray
    distance: np.ndarray
    moving: np.ndarray


def _encode_images(images: np.ndarray) -> np.ndarray:
    """uint8 levels when they decode back to exactly ``images`` (the sensor's 8-bit output
    does), else the float32 array itself."""
    levels = np.round(images * _LEVELS)
    if levels.size and (levels.min() < 0 or levels.max() > 255):
        return images.astype(np.float32)
    encoded = levels.astype(np.uint8)
    return encoded if np.array_equal(_decode_images(encoded), images) else images.astype(np.float32)


def _decode_images(stored: np.ndarray) -> np.ndarray:
    return stored.astype(np.float32) / _LEVELS if stored.dtype == np.uint8 else stored


class RenderCache:
    """Cached samples of one dataset configuration under ``root`` (see the module doc).

    Holds plain values only, so it pickles into DataLoader workers; each process counts what it
    writes and re-counts the folder now and then, evicting when past ``max_gb``.
    """

    def __init__(self, root: str | os.PathLike, max_gb: float = DEFAULT_MAX_GB) -> None:
        self.root = Path(root).expanduser()
        self.max_bytes = int(check_max_gb(max_gb) * 1e9)
        self._bytes: int | None = None     # this process's count of the folder's size
        self._writes = 0

    def path(self, key: dict[str, Any], index: int) -> Path:
        """Where sample ``index`` of the dataset ``key`` (condition, split, seed, height, width,
        frames) lives."""
        group = (f"{key['condition']}-{key['split']}-seed{int(key['seed'])}-"
                 f"{int(key['height'])}x{int(key['width'])}-{int(key['frames'])}f")
        scenes = key.get("scenes", "canyon")
        if scenes != "canyon" or key.get("camera", "vary") != "vary":
            group += f"-{scenes}-{key.get('camera', 'vary')}"
        return self.root / world_version() / group / f"{int(index):06d}{SUFFIX}"

    # ----------------------------------------------------------------- read / write
    def load(self, path: Path, height: int, width: int, n_sources: int) -> RenderedSample | None:
        """The sample stored at ``path``, or None when there is none or it is not a valid sample
        of that shape (then it will be rendered and replaced)."""
        shapes = {"image": (height, width, 3), "sources": (n_sources, height, width, 3),
                  "depth": (height, width), "K": (3, 3), "distance": (n_sources,),
                  "moving": (height, width)}
        # The most a valid file can hold (float32 images, .npy headers): checked before loading,
        # so a corrupted header cannot make np.load allocate gigabytes.
        limit = sum(8 * math.prod(s) + 4096 for s in shapes.values())
        try:
            with zipfile.ZipFile(path) as z:
                if sum(i.file_size for i in z.infolist()) > limit:
                    raise ValueError("larger than a sample of this size")
            with np.load(path, allow_pickle=False) as f:
                arrays = {k: f[k] for k in ("image", "sources", "depth", "K", "distance", "moving")}
        except FileNotFoundError:
            return None
        except Exception as exc:  # noqa: BLE001 - any unreadable file is a miss, never a crash
            log.warning("render cache: %s unreadable (%s): rendering it again", path,
                        type(exc).__name__)
            return None
        dtypes = {"image": (np.uint8, np.float32), "sources": (np.uint8, np.float32),
                  "depth": (np.float32,), "K": (np.float32,), "distance": (np.float64,),
                  "moving": (np.bool_,)}
        for name, arr in arrays.items():
            if arr.shape != shapes[name] or arr.dtype not in dtypes[name]:
                log.warning("render cache: %s holds %s %s %s, not a sample of this size: "
                            "rendering it again", path, name, arr.dtype, arr.shape)
                return None
        try:
            os.utime(path)                       # recently used: evicted last
        except OSError:
            pass
        return RenderedSample(_decode_images(arrays["image"]), _decode_images(arrays["sources"]),
                              arrays["depth"], arrays["K"], arrays["distance"], arrays["moving"])

    def store(self, path: Path, sample: RenderedSample) -> None:
        """Write ``sample`` at ``path`` atomically; a full disk or a read-only folder only logs
        (the sample was rendered anyway)."""
        tmp = path.with_name(f"{path.name}{TMP_MARK}{os.getpid()}-{secrets.token_hex(4)}")
        try:
            self._ensure_root()
            path.parent.mkdir(parents=True, exist_ok=True)
            with open(tmp, "wb") as f:
                np.savez(f, image=_encode_images(sample.image), sources=_encode_images(sample.sources),
                         depth=np.asarray(sample.depth, np.float32), K=np.asarray(sample.K, np.float32),
                         distance=np.asarray(sample.distance, np.float64),
                         moving=np.asarray(sample.moving, bool))
            size = tmp.stat().st_size
            os.replace(tmp, path)
        except OSError as exc:
            log.warning("render cache: cannot write %s (%s): continuing without caching it", path, exc)
            try:
                tmp.unlink()
            except OSError:
                pass
            return
        self._count(size)

    def _ensure_root(self) -> None:
        tag = self.root / TAG_NAME
        if not tag.is_file():
            self.root.mkdir(parents=True, exist_ok=True)
            tag.write_text(TAG_TEXT)

    # ----------------------------------------------------------------- the size bound
    def _count(self, size: int) -> None:
        self._writes += 1
        if self._bytes is None or self._writes % RESCAN_EVERY == 0:
            self._bytes = usage(self.root)["bytes"]
        else:
            self._bytes += size
        if self._bytes > self.max_bytes:
            self._bytes = evict(self.root, int(EVICT_TO * self.max_bytes))


def _cache_files(root: Path) -> list[tuple[float, int, Path]]:
    """(mtime, size, path) of every file of the cache under ``root`` (samples and temporary
    files, in world folders only: nothing else found there is ever touched)."""
    out = []
    if not root.is_dir():
        return out
    for world in os.scandir(root):
        if not (world.is_dir(follow_symlinks=False) and _WORLD_DIR.match(world.name)):
            continue
        for dirpath, _dirs, files in os.walk(world.path):
            for name in files:
                if not (name.endswith(SUFFIX) or TMP_MARK in name):
                    continue
                p = os.path.join(dirpath, name)
                try:
                    st = os.stat(p, follow_symlinks=False)
                except OSError:
                    continue                       # removed meanwhile by another process
                out.append((st.st_mtime, st.st_size, Path(p)))
    return out


def usage(root: str | os.PathLike) -> dict[str, Any]:
    """{"bytes", "files", "worlds": {world: bytes}} of the cache under ``root``."""
    worlds: dict[str, int] = {}
    total = count = 0
    root = Path(root)
    for _, size, p in _cache_files(root):
        total += size
        count += 1
        world = p.relative_to(root).parts[0]
        worlds[world] = worlds.get(world, 0) + size
    return {"bytes": total, "files": count, "worlds": worlds}


def evict(root: str | os.PathLike, target_bytes: int) -> int:
    """Remove the least recently used cache files (and dead writers' temporary files) until at
    most ``target_bytes`` remain; returns what remains. Safe beside other processes doing the
    same (a file already gone is skipped)."""
    now = time.time()
    files = sorted(_cache_files(Path(root)), key=lambda f: f[0])
    total = sum(size for _, size, _ in files)
    for mtime, size, p in files:
        stale = TMP_MARK in p.name and now - mtime > STALE_TMP_S
        if total <= target_bytes and not stale:
            continue
        if TMP_MARK in p.name and not stale:
            continue                              # being written right now
        try:
            p.unlink()
        except OSError:
            continue
        total -= size
    return total


def clear(root: str | os.PathLike) -> dict[str, int]:
    """Delete every file of the cache under ``root`` and its empty folders; {"files", "bytes"}
    removed. Refuses a folder that is not a PhysDepth render cache (no CACHEDIR.TAG of ours),
    so a mistyped --dir deletes nothing."""
    root = Path(root).expanduser()
    if not root.exists():
        return {"files": 0, "bytes": 0}
    if not is_cache_dir(root):
        raise UserError(f"{root}: not a PhysDepth render cache (no {TAG_NAME} of ours): nothing deleted")
    removed = freed = 0
    for _, size, p in _cache_files(root):
        try:
            p.unlink()
        except OSError:
            continue
        removed += 1
        freed += size
    for world in os.scandir(root):
        if world.is_dir(follow_symlinks=False) and _WORLD_DIR.match(world.name):
            for dirpath, _dirs, _files in sorted(os.walk(world.path), key=lambda w: -len(w[0])):
                try:
                    os.rmdir(dirpath)                  # only empty folders go
                except OSError:
                    pass
    return {"files": removed, "bytes": freed}


def is_cache_dir(root: str | os.PathLike) -> bool:
    """Whether ``root`` holds the tag a render cache writes when it is created."""
    tag = Path(root) / TAG_NAME
    try:
        return tag.is_file() and tag.read_text()[:200] == TAG_TEXT[:200]
    except (OSError, UnicodeDecodeError):
        return False
