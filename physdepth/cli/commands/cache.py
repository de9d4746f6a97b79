"""`physdepth cache info | clear`: the on-disk cache of rendered synthetic samples."""
from __future__ import annotations

import argparse
from pathlib import Path

from physdepth.data.synth.cache import (DEFAULT_MAX_GB, clear, default_cache_dir, is_cache_dir, usage,
                                 world_version)
from physdepth.errors import UserError


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of `physdepth cache`."""
    parser.add_argument("action", choices=("info", "clear"),
                        help="info: where the cache is and what it holds; clear: delete it")
    parser.add_argument("--dir", default=None,
                        help="the cache folder (default: $PHYSDEPTH_CACHE_DIR, else "
                             "$XDG_CACHE_HOME/physdepth/render, else ~/.cache/physdepth/render; "
                             "a run's data.cache_dir)")


def _size(n: int) -> str:
    for unit in ("B", "KB", "MB", "GB"):
        if n < 1000 or unit == "GB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1000
    return f"{n:.1f} GB"


def run(args: argparse.Namespace) -> int:
    """Print the cache's location and contents, or delete its files."""
    root = default_cache_dir() if args.dir is None else Path(args.dir).expanduser()
    if root.exists() and not root.is_dir():
        raise UserError(f"--dir {root}: exists and is not a folder")
    if args.action == "clear":
        done = clear(root)
        print(f"render cache {root}: removed {done['files']} files ({_size(done['bytes'])})")
        return 0
    info = usage(root)
    current = world_version()
    state = ("absent" if not root.exists()
             else "a render cache" if is_cache_dir(root) else "not a render cache (no CACHEDIR.TAG)")
    print(f"render cache: {root} ({state})")
    print(f"  {info['files']} files, {_size(info['bytes'])} (runs bound it by data.cache_max_gb, "
          f"default {DEFAULT_MAX_GB:g} GB)")
    print(f"  this world: {current}")
    for world, size in sorted(info["worlds"].items()):
        note = "" if world == current else " (an older world or another machine: never read here)"
        print(f"  {world}: {_size(size)}{note}")
    return 0
