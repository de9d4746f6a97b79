"""Shared helpers of the benchmarks: machine description, paired interleaved timing, tables, JSON.

Timing rule (the machine is shared and noisy): every candidate of a comparison is warmed up,
then the candidates run interleaved, round after round (the order rotates each round so none
always runs first), and the median of the rounds is reported. Ratios between candidates of the
same run are what matter; absolute numbers drift with the machine's load.
"""
from __future__ import annotations

import os
import platform
import statistics
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import torch

# This checkout's package first, before anything imports physdepth: without an install, and in a
# second checkout (a worktree) beside an editable install of another, whose code would run instead.
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from physdepth.training.reproducibility import cpu_model  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results"


def set_threads(threads: int) -> int:
    """Fix torch's intra-op threads (and one inter-op thread) for the whole run."""
    torch.set_num_threads(max(1, threads))
    return torch.get_num_threads()


def machine() -> dict[str, Any]:
    """CPU model, core count, torch version and thread count (stored with every result)."""
    info = {"cpu": cpu_model(), "cores": os.cpu_count(), "torch": torch.__version__,
            "torch_threads": torch.get_num_threads(), "python": platform.python_version()}
    if torch.cuda.is_available():
        info["gpu"] = torch.cuda.get_device_name(0)
    return info


def _sync() -> None:
    if torch.cuda.is_available():
        torch.cuda.synchronize()


def timed(fn: Callable[[], Any]) -> float:
    """Seconds of one call of ``fn`` (CUDA synchronised on both sides when present)."""
    _sync()
    start = time.perf_counter()
    fn()
    _sync()
    return time.perf_counter() - start


def interleaved(candidates: dict[str, Callable[[], Any]], repeats: int = 5,
                warmup: int = 1) -> dict[str, dict[str, float]]:
    """Time each candidate ``repeats`` times, interleaved round by round after ``warmup`` calls.

    Returns {name: {"median_s", "min_s", "max_s", "repeats"}}.
    """
    names = list(candidates)
    for name in names:
        for _ in range(warmup):
            candidates[name]()
    samples: dict[str, list[float]] = {n: [] for n in names}
    for r in range(repeats):
        order = names[r % len(names):] + names[:r % len(names)]   # rotate: no fixed first slot
        for name in order:
            samples[name].append(timed(candidates[name]))
    return {n: {"median_s": statistics.median(s), "min_s": min(s), "max_s": max(s),
                "repeats": len(s)} for n, s in samples.items()}


def table(rows: Sequence[dict[str, Any]], columns: Sequence[str], title: str = "") -> str:
    """A GitHub-markdown table of ``rows`` (floats with 3 significant digits)."""
    def fmt(v: Any) -> str:
        if isinstance(v, float):
            return f"{v:.3g}" if abs(v) < 1e4 else f"{v:.4g}"
        return "" if v is None else str(v)
    lines = [f"### {title}", ""] if title else []
    lines += ["| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]
    lines += ["| " + " | ".join(fmt(r.get(c)) for c in columns) + " |" for r in rows]
    return "\n".join(lines)


def portable(obj: Any, folders: dict[Path, str]) -> Any:
    """``obj`` with every string that is a path inside one of ``folders`` rewritten as that
    folder's label joined with the rest ("" labels the checkout: repository-relative), so that
    a record holds no path of the machine that wrote it."""
    if isinstance(obj, dict):
        return {k: portable(v, folders) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [portable(v, folders) for v in obj]
    if isinstance(obj, str) and obj.startswith("/"):
        for folder, label in folders.items():
            if Path(obj).is_relative_to(folder):
                rest = Path(obj).relative_to(folder).as_posix()
                return "/".join(part for part in (label, rest) if part and part != ".") or "."
    return obj


def _worktrees() -> list[Path]:
    """This repository's git worktrees (runs trained in one record its paths), [] without git."""
    import subprocess
    try:
        out = subprocess.run(["git", "worktree", "list", "--porcelain"], cwd=RESULTS.parents[1],
                             capture_output=True, text=True, timeout=10).stdout
    except (OSError, subprocess.SubprocessError):
        return []
    return [Path(line.split(" ", 1)[1]) for line in out.splitlines() if line.startswith("worktree ")]


def write_results(name: str, payload: dict[str, Any], folders: dict[Path, str] | None = None) -> Path:
    """bench/results/<name>.json (atomic), with the machine description added; paths inside this
    checkout (or another worktree of its repository, where the runs may have trained) are written
    repository-relative, those inside ``folders`` (e.g. a runs folder
    outside it) as their label joined with the rest."""
    from physdepth.files.atomic import write_json_atomic
    RESULTS.mkdir(parents=True, exist_ok=True)
    payload = {"bench": name, "machine": machine(), "date": time.strftime("%Y-%m-%d %H:%M"),
               **payload}
    checkouts = {tree: "" for tree in _worktrees()} | {RESULTS.parents[1]: ""}
    payload = portable(payload, {**checkouts, **(folders or {})})
    return write_json_atomic(RESULTS / f"{name}.json", payload)


def verdict(value: float, limit: float, lower_is_better: bool = True) -> str:
    """'met' / 'MISSED' for a target ``value <= limit`` (or ``>=``)."""
    ok = value <= limit if lower_is_better else value >= limit
    return "met" if ok else "MISSED"


def resnet18_host(min_depth: float = 0.1, max_depth: float = 80.0) -> torch.nn.Module | None:
    """The Monodepth2-style ResNet-18 baseline (physdepth.models.hosts), or None if absent."""
    try:
        from physdepth.models.hosts import Monodepth2ResNet18
    except ImportError:
        return None
    return Monodepth2ResNet18(min_depth=min_depth, max_depth=max_depth)


def inference_models() -> dict[str, torch.nn.Module]:
    """The models every inference bench compares, in eval mode: tiny with and without the PPM,
    the ViT variant of tiny, and a Monodepth2 ResNet-18 when timm has it."""
    from physdepth.models import create_model
    models = {"tiny": create_model("tiny").eval(),
              "tiny (no PPM)": create_model("tiny", use_ppm=False).eval(),
              "vit-tiny": create_model("vit-tiny").eval()}
    host = resnet18_host()
    if host is not None:
        models["ResNet-18 (Monodepth2)"] = host.eval()
    return models
