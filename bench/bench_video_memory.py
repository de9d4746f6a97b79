"""Peak memory of `physdepth predict` on video: does it stay constant as the clip grows?

Generates clips of 100 and 1000 frames (small resolution, moving synthetic texture, MJPG
AVI so that writing the input is cheap), runs `physdepth predict CLIP --out DIR` on each in a
fresh process (a tiny random-weight model at 64×96, so the network is not what is measured) and
reads that process's peak resident set size (getrusage of the child). Writes the table and
bench/results/video_memory.json.

    python bench/bench_video_memory.py [--frames 100,1000] [--modes side-by-side,none] [--size 96x160] [--threads 1]
"""
from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import table, write_results  # noqa: E402


def make_clip(path: Path, frames: int, h: int, w: int) -> Path:
    import cv2
    rng = np.random.default_rng(0)
    base = (rng.random((h, 2 * w, 3)) * 255).astype(np.uint8)
    vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10, (w, h))
    for i in range(frames):
        start = (3 * i) % w
        vw.write(np.ascontiguousarray(base[:, start:start + w]))
    vw.release()
    return path


def save_model(path: Path) -> Path:
    import torch

    from physdepth.models.checkpoint import save_weights
    from physdepth.config import Config
    from physdepth.models.physdepth import PhysDepth, model_config
    torch.manual_seed(0)
    cfg = Config()
    cfg.model = model_config("tiny")
    cfg.data.height, cfg.data.width = 64, 96
    save_weights(PhysDepth(cfg.model).eval(), cfg, path / "model.safetensors")
    return path


def run_child(argv: list[str], threads: int) -> tuple[float, float, str]:
    """(wall s, peak RSS MiB, stdout) of `python -m physdepth.cli ...` in a fresh process.

    The child reports its own ru_maxrss (getrusage RUSAGE_SELF at exit), so earlier children do
    not mix in."""
    code = ("import resource, sys; from physdepth.cli import main; rc = main(sys.argv[1:]); "
            "print('PEAK_RSS_KB', resource.getrusage(resource.RUSAGE_SELF).ru_maxrss, file=sys.stderr); "
            "sys.exit(rc)")
    env = {**os.environ, "OMP_NUM_THREADS": str(threads), "TQDM_DISABLE": "1"}
    start = time.perf_counter()
    proc = subprocess.run([sys.executable, "-c", code, *argv], capture_output=True, text=True, env=env)
    wall = time.perf_counter() - start
    if proc.returncode != 0:
        raise SystemExit(f"predict failed ({proc.returncode}): {proc.stderr[-800:]}")
    peak = next(int(line.split()[1]) for line in proc.stderr.splitlines() if line.startswith("PEAK_RSS_KB"))
    return wall, peak / 1024.0, proc.stdout


def count_frames(path: Path) -> int:
    import cv2
    cap = cv2.VideoCapture(str(path))
    n = 0
    while cap.read()[0]:
        n += 1
    cap.release()
    return n


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", default="100,1000")
    ap.add_argument("--modes", default="side-by-side", help="--video-out values to run, comma-separated")
    ap.add_argument("--size", default="96x160", help="HxW of the generated clips")
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    h, w = (int(v) for v in args.size.lower().split("x"))
    lengths = [int(v) for v in args.frames.split(",")]
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        run = save_model(tmp / "run")
        for n in lengths:
            clip = make_clip(tmp / f"clip{n}.avi", n, h, w)
            for mode in args.modes.split(","):
                out = tmp / f"out{n}_{mode}"
                wall, peak, _ = run_child(["predict", "--checkpoint", str(run), str(clip), "--out", str(out),
                                           "--device", "cpu", "--video-out", mode], args.threads)
                mp4 = out / f"clip{n}_depth.mp4"
                written = count_frames(mp4) if mp4.exists() else 0
                rows.append({"frames": n, "video_out": mode, "mp4 frames": written,
                             "wall s": round(wall, 1), "frames/s": round(n / wall, 1),
                             "peak RSS MiB": round(peak, 1)})
                print(rows[-1], flush=True)
    print()
    print(table(rows, ["frames", "video_out", "mp4 frames", "wall s", "frames/s", "peak RSS MiB"],
                f"`physdepth predict` on a {h}×{w} clip (tiny random-weight model at 64×96, "
                f"{args.threads} thread(s)); peak RSS of the whole process"))
    grow = max(r["peak RSS MiB"] for r in rows) - min(r["peak RSS MiB"] for r in rows if r["video_out"] == "side-by-side")
    print(f"\npeak RSS spread across clip lengths (side-by-side): {grow:.1f} MiB")
    path = write_results("video_memory", {"size": [h, w], "rows": rows})
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
