"""Cost of the attenuation study over N levels vs N plain evaluation passes.

    python bench/bench_study.py [--levels 11] [--images 8] [--height 96 --width 320] [--repeats 3]

The predictor is a small convnet (a stand-in for a depth network: the study's own work —
attenuating, resizing, scoring — is what is measured against the model's). The aim: a study of N
levels costs about N evaluation passes, not more. Prints a table and writes
bench/results/study.json.
"""
from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import torch
from torch import nn

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # this checkout's physdepth, not an installed copy
from physdepth.training.reproducibility import cpu_model  # noqa: E402
from physdepth.evaluation import Protocol, evaluate  # noqa: E402
from physdepth.files.atomic import write_json_atomic  # noqa: E402
from physdepth.evaluation.study import attenuation_study  # noqa: E402


class SmallConvNet(nn.Module):
    """Five 3×3 convs with a stride-2 bottleneck; positive depth in (0.1, 80] m."""

    def __init__(self, width: int = 32):
        super().__init__()
        self.body = nn.Sequential(
            nn.Conv2d(3, width, 3, padding=1), nn.ReLU(),
            nn.Conv2d(width, width, 3, stride=2, padding=1), nn.ReLU(),
            nn.Conv2d(width, width, 3, padding=1), nn.ReLU(),
            nn.Conv2d(width, width, 3, padding=1), nn.ReLU(),
            nn.Upsample(scale_factor=2, mode="bilinear", align_corners=False),
            nn.Conv2d(width, 1, 3, padding=1))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return 1.0 / (10.0 * torch.sigmoid(self.body(x)) + 0.0125)


def make_samples(n: int, h: int, w: int, seed: int = 0) -> list[dict]:
    """Street-like samples: depth grows towards the horizon, a sky band without GT."""
    g = torch.Generator().manual_seed(seed)
    rows = torch.linspace(0, 1, h)[:, None].expand(h, w)
    samples = []
    for i in range(n):
        depth = (2.0 + 60.0 * (1 - rows) ** 2) * (1 + 0.2 * torch.rand(1, generator=g))
        depth = torch.where(rows < 0.25, torch.zeros(()), depth)  # sky: no ground truth
        image = (0.2 * torch.rand(3, h, w, generator=g) + 0.3 * rows).clamp(0, 1)
        samples.append({"image": image, "depth": depth[None].float(), "has_depth": torch.tensor(True),
                        "condition": "night", "name": f"bench/{i:03d}"})
    return samples


def timed(fn) -> float:
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--levels", type=int, default=11)
    ap.add_argument("--images", type=int, default=8)
    ap.add_argument("--height", type=int, default=96)
    ap.add_argument("--width", type=int, default=320)
    ap.add_argument("--batch-size", type=int, default=4, help="plain evaluation batch size")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--out", default="bench/results/study.json")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    net = SmallConvNet().eval()
    data = make_samples(args.images, args.height, args.width)
    betas = [0.05 * i / (args.levels - 1) for i in range(args.levels)]
    proto = Protocol(dataset="bench (synthetic street-like samples)")

    def eval_pass():
        evaluate(net, data, proto, batch_size=args.batch_size, progress=False, name="convnet")

    def study(batched: bool, level_batch: int = 16):
        return lambda: attenuation_study({"convnet": net}, data, betas, protocol=proto,
                                         batch_levels=batched, level_batch=level_batch,
                                         progress=False)

    eval_pass()  # warm-up (allocator, kernels)
    chunk = args.batch_size
    runs: dict[str, list[float]] = {"eval pass": [], "study batched": [], "study chunked": [],
                                    "study per level": []}
    for _ in range(args.repeats):  # interleaved so machine noise hits all modes alike
        runs["eval pass"].append(timed(eval_pass))
        runs["study batched"].append(timed(study(True)))
        runs["study chunked"].append(timed(study(True, chunk)))
        runs["study per level"].append(timed(study(False)))
    med = {k: statistics.median(v) for k, v in runs.items()}
    n_evals = args.levels * med["eval pass"]
    labels = {"study batched": f"study, levels batched ({args.levels}/call)",
              "study chunked": f"study, levels in chunks of {chunk}",
              "study per level": "study, one level per call"}
    rows = [("1 evaluation pass", med["eval pass"], None),
            (f"{args.levels} evaluation passes", n_evals, 1.0)]
    rows += [(label, med[key], med[key] / n_evals) for key, label in labels.items()]
    print(f"{args.images} images {args.height}x{args.width}, {args.levels} levels, "
          f"{args.threads} thread(s), median of {args.repeats}")
    print(f"{'mode':<38}{'seconds':>10}{'vs N passes':>13}")
    for name, sec, ratio in rows:
        print(f"{name:<38}{sec:>10.3f}{'' if ratio is None else f'{ratio:>12.2f}x':>13}")
    write_json_atomic(args.out, {
        "benchmark": "attenuation study cost vs N evaluation passes",
        "config": vars(args), "torch": torch.__version__,
        "machine": cpu_model(),
        "seconds_median": med, "seconds_all": runs,
        "n_eval_passes_seconds": n_evals,
        "ratio_batched_vs_n_passes": med["study batched"] / n_evals,
        "ratio_chunked_vs_n_passes": med["study chunked"] / n_evals,
        "ratio_per_level_vs_n_passes": med["study per level"] / n_evals})
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
