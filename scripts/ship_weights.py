"""Put weights into the package as shipped weights (physdepth/models/shipped/), in fp16, with
their SHA-256 in SHA256SUMS: a `physdepth pretrain` folder as a start (`train.start=NAME`), or a
finished run's model.safetensors as a model (`--checkpoint NAME`, `physdepth.load(NAME)`).

    python scripts/ship_weights.py start runs/pretrain-lite lite-day-synth
    python scripts/ship_weights.py model runs/physdepth-lite-synth physdepth-lite-synth

Floating-point tensors are stored as fp16 (half the bytes; a model loads them back into fp32,
a relative change of at most 2^-11 per weight); integer tensors (BatchNorm's step count) as
they are. Safetensors metadata (a model's config, what its training selected) is kept. The name
must be registered in physdepth/models/zoo.py (STARTS or MODELS) for the package to use it.
"""
from __future__ import annotations

import argparse
import json
import re
import shutil
import sys
from pathlib import Path

import torch
from safetensors import safe_open

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from physdepth.files.safetensors import write_safetensors  # noqa: E402
from physdepth.models import zoo  # noqa: E402


def package_relative(text: str) -> str:
    """Paths into a checkout's shipped weights written as package-relative ones
    (``/any/checkout/physdepth/models/shipped/x`` → ``physdepth/models/shipped/x``): a shipped
    file names no machine's folders."""
    return re.sub(r'/[^"\s]*?/(physdepth/models/shipped/)', r"\1", text)


def half_copy(src: Path, dst: Path) -> None:
    """``src`` safetensors → ``dst`` with floating tensors in fp16 and the same metadata (its
    paths into the shipped weights made package-relative)."""
    with safe_open(str(src), framework="pt") as f:
        metadata = {k: package_relative(v) for k, v in (f.metadata() or {}).items()}
        state = {k: f.get_tensor(k) for k in f.keys()}
    state = {k: v.half() if v.is_floating_point() else v for k, v in state.items()}
    write_safetensors(state, dst, metadata)


def update_sums(names: list[str]) -> None:
    """Rewrite SHIPPED/SHA256SUMS: the entries of ``names`` (relative paths) from the files now
    on disk, the others kept."""
    path = zoo.SHIPPED / zoo.SUMS
    sums = zoo.read_sums(path) if path.is_file() else {}
    for name in names:
        sums[name] = zoo.sha256_file(zoo.SHIPPED / name)
    header = "# shipped weights: python scripts/ship_weights.py (physdepth/models/zoo.py checks them)\n"
    path.write_text(header + "".join(f"{sums[n]}  {n}\n" for n in sorted(sums)))


def ship_start(folder: Path, name: str) -> list[str]:
    meta = json.loads((folder / "pretrain.json").read_text())
    out = zoo.SHIPPED / name
    if out.exists():
        shutil.rmtree(out)
    out.mkdir(parents=True)
    written = []
    for file in meta["files"].values():
        half_copy(folder / file, out / file)
        written.append(f"{name}/{file}")
    meta["shipped"] = {"dtype": "float16", "from": "fp32 files of `physdepth pretrain`"}
    (out / "pretrain.json").write_text(json.dumps(meta, indent=1) + "\n")
    return [*written, f"{name}/pretrain.json"]


def ship_model(run: Path, name: str) -> list[str]:
    src = run / "model.safetensors" if run.is_dir() else run
    half_copy(src, zoo.SHIPPED / f"{name}.safetensors")
    return [f"{name}.safetensors"]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("kind", choices=["start", "model"])
    p.add_argument("source", type=Path, help="a pretrain folder (start) or a run folder / model.safetensors (model)")
    p.add_argument("name", help="the shipped name (registered in physdepth/models/zoo.py)")
    args = p.parse_args(argv)
    registry = zoo.STARTS if args.kind == "start" else zoo.MODELS
    if args.name not in registry:
        p.error(f"{args.name}: not a registered {args.kind} name ({', '.join(registry)})")
    zoo.SHIPPED.mkdir(parents=True, exist_ok=True)
    written = ship_start(args.source, args.name) if args.kind == "start" else ship_model(args.source, args.name)
    update_sums(written)
    size = sum((zoo.SHIPPED / w).stat().st_size for w in written)
    print(f"shipped {args.kind} {args.name}: {', '.join(written)} ({size / 1e6:.1f} MB) in {zoo.SHIPPED}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
