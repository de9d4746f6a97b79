"""Training step time: PhysDepth tiny vs base-only vs the ResNet-18 host, and the data-loading share.

    python bench/bench_train_step.py [--threads 1] [--repeats 3] [--loader-steps 30]
                                     [--candidates NAME ...] [--default NAME]

One step = depth forward + pose forward (two source frames) + full compute_losses + backward +
Adam step, batch 4 at 96x320, on one fixed batch of the synthetic night set (so only the model is
timed). The data-loading share is measured separately: a DataLoader (num_workers=1, as the
trainer's default) feeds the PhysDepth step and the time the loop waits in next(loader) is
compared with the step time (the worker renders while the step runs). ``--candidates`` adds lean
candidates of bench/bench_candidates.py (with the PPM), measured in the same interleaved rounds;
``--default`` names the one the targets and the data share are about (default: tiny). Writes
bench/results/train_step.json.
"""
from __future__ import annotations

import argparse
import statistics
import time

import torch

from bench_candidates import CANDIDATES
from common import interleaved, machine, set_threads, table, verdict, write_results

from physdepth.config import Config, apply_preset
from physdepth.losses.objective import compute_losses
from physdepth.models.build import build_model

H, W, BATCH = 96, 320, 4


def make_config(**model: object) -> Config:
    cfg = apply_preset(Config(), "tiny")
    cfg.data.height, cfg.data.width, cfg.data.batch_size = H, W, BATCH
    for key, value in model.items():
        setattr(cfg.model, key, value)
    return cfg


def dataset(num_samples: int = 64):
    from physdepth.data.synth.dataset import SyntheticDataset
    return SyntheticDataset("night", "train", num_samples=num_samples, height=H, width=W)


class Step:
    """One optimisation step of a model on a batch (the trainer's training_step + Adam)."""

    def __init__(self, cfg: Config):
        torch.manual_seed(0)
        self.cfg = cfg
        self.model = build_model(cfg).train()
        self.opt = torch.optim.Adam(self.model.parameters(), lr=cfg.train.lr)

    def __call__(self, batch: dict) -> float:
        output = self.model(batch["image"])
        axisangle, translation = self.model.pose(batch["image"], batch["sources"])
        loss = compute_losses(batch, output, axisangle, translation, self.cfg.loss,
                              min_depth=self.cfg.model.min_depth,
                              max_depth=self.cfg.model.max_depth)["loss"]
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        self.opt.step()
        return float(loss.detach())


def loader_share(step: Step, steps: int) -> dict[str, float]:
    """Median wait in next(loader) vs median step, with one worker rendering ahead."""
    loader = torch.utils.data.DataLoader(dataset(BATCH * (steps + 1)), batch_size=BATCH,
                                         num_workers=1, shuffle=False, drop_last=True,
                                         persistent_workers=False)
    waits, steps_s = [], []
    it = iter(loader)
    next(it)                                    # the first batch has no step to hide behind
    for _ in range(steps):
        start = time.perf_counter()
        batch = next(it)
        waits.append(time.perf_counter() - start)
        start = time.perf_counter()
        step(batch)
        steps_s.append(time.perf_counter() - start)
    return {"wait_median_s": statistics.median(waits), "wait_mean_s": statistics.fmean(waits),
            "wait_max_s": max(waits), "step_median_s": statistics.median(steps_s)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--loader-steps", type=int, default=30)
    parser.add_argument("--candidates", nargs="*", default=[], choices=sorted(CANDIDATES))
    parser.add_argument("--default", default="tiny", choices=sorted(CANDIDATES))
    args = parser.parse_args()
    threads = set_threads(args.threads)
    print(f"machine: {machine()}  (torch threads {threads}, {args.repeats} interleaved rounds)")
    start = time.perf_counter()
    data = dataset()
    collate = torch.utils.data.default_collate
    t0 = time.perf_counter()
    batch = collate([data[i] for i in range(BATCH)])
    render_s = time.perf_counter() - t0

    default = "PhysDepth tiny" if args.default == "tiny" else args.default
    steps = {"PhysDepth tiny": Step(make_config()),
             "base only (no PPM)": Step(make_config(use_ppm=False))}
    for name in dict.fromkeys([*args.candidates, args.default]):
        if name != "tiny":
            steps[name] = Step(make_config(**CANDIDATES[name]))
    try:
        steps["ResNet-18 host"] = Step(make_config(host="resnet18", use_ppm=False))
    except (ImportError, ModuleNotFoundError) as exc:
        print(f"ResNet-18 host unavailable: {exc}")
    stats = interleaved({n: (lambda s=s: s(batch)) for n, s in steps.items()}, args.repeats,
                        warmup=1)
    base = stats.get("ResNet-18 host", stats["base only (no PPM)"])["median_s"]
    rows = [{"model": n, "median_ms": 1e3 * s["median_s"], "min_ms": 1e3 * s["min_s"],
             "vs_resnet18": s["median_s"] / base if "ResNet-18 host" in stats else None,
             "params_M": sum(p.numel() for p in steps[n].model.parameters()) / 1e6}
            for n, s in stats.items()]
    share = loader_share(steps[default], args.loader_steps)
    tiny = stats[default]["median_s"]
    data_rows = [{"what": f"render one batch of {BATCH} (main process, no overlap)",
                  "ms": 1e3 * render_s, "of_step": render_s / tiny},
                 {"what": "wait in next(loader), num_workers=1 (median)",
                  "ms": 1e3 * share["wait_median_s"],
                  "of_step": share["wait_median_s"] / share["step_median_s"]},
                 {"what": "wait in next(loader), num_workers=1 (mean)",
                  "ms": 1e3 * share["wait_mean_s"],
                  "of_step": share["wait_mean_s"] / share["step_median_s"]},
                 {"what": f"wait in next(loader), num_workers=1 (max of {args.loader_steps})",
                  "ms": 1e3 * share["wait_max_s"],
                  "of_step": share["wait_max_s"] / share["step_median_s"]},
                 {"what": f"{default} step while the worker renders (median)",
                  "ms": 1e3 * share["step_median_s"], "of_step": share["step_median_s"] / tiny}]
    targets = [{"target": "data loading < 5 % of step (mean wait)",
                "value": f"{100 * share['wait_mean_s'] / share['step_median_s']:.1f} %",
                "verdict": verdict(share["wait_mean_s"] / share["step_median_s"], 0.05)}]
    if "ResNet-18 host" in stats:
        ratio = tiny / stats["ResNet-18 host"]["median_s"]
        targets.insert(0, {"target": f"{default} step <= 1.0x ResNet-18 host step",
                           "value": f"{ratio:.2f}x", "verdict": verdict(ratio, 1.0)})
    print(table(rows, ["model", "params_M", "median_ms", "min_ms", "vs_resnet18"],
                f"Training step, batch {BATCH}, {H}x{W}, 2 sources, full losses, Adam"))
    print(f"targets and data share for: {default}")
    print()
    print(table(data_rows, ["what", "ms", "of_step"], "Data loading (synthetic night)"))
    print()
    print(table(targets, ["target", "value", "verdict"], "Targets"))
    wall = time.perf_counter() - start
    print(f"wrote {write_results('train_step', dict(threads=threads, default=default, rows=rows, data=data_rows, targets=targets, wall_s=wall))} in {wall:.0f} s")


if __name__ == "__main__":
    main()
