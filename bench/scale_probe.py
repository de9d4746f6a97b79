"""Where a trained model's metric scale goes wrong: the pose network's translation against the
distance travelled, the depth scale the photometric loss prefers, and the depth's error by
distance band, on the same frames.

    python bench/scale_probe.py [MODEL ...] [--conditions day,night] [--scene canyon] [--clips 12]
    python bench/scale_probe.py physdepth-lite-synth start:lite-day-synth runs/main-seeds/seed0

MODEL: a run folder, a weights file or a shipped model's name (default physdepth-lite-synth);
start:NAME a shipped start (no pose network: the depth bands only); LABEL=MODEL names it in the
record (so that no path of this machine is written).
The velocity term fixes the scale through ‖t̂‖ = distance; the photometric term ties depth to
translation. Three readings of one clip set (val split, clean frames t−1, t, t+1):
- ``translation_over_distance``: median ‖t̂‖ / metres travelled (1 = the velocity term holds);
- ``loss_optimum_scale``: the s in SCALES at which the photometric loss of (s × the network's
  depth, its own pose) is lowest, and the same for s × the true depth (``gt_loss_optimum_scale``):
  both near ‖t̂‖ / distance when the warp's geometry is consistent;
- ``ratio_by_depth``: per true-depth band, the median over clips of the per-pixel GT / prediction
  (1 everywhere: right scale and range; large near and small far: a range-compressed map, whose
  whole-image median ratio says "too far" with no scale bias behind it).
Writes bench/results/scale_probe.json.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))

from common import write_results  # noqa: E402  (also puts the checkout on sys.path)

from physdepth.config import Config, LossConfig, apply_preset  # noqa: E402
from physdepth.data.synth.dataset import render_sequence  # noqa: E402
from physdepth.losses.objective import photometric_term  # noqa: E402
from physdepth.models.build import build_model  # noqa: E402
from physdepth.models.checkpoint import load_model  # noqa: E402
from physdepth.models.zoo import DEFAULT_MODEL, model_file, with_start  # noqa: E402
from physdepth.training.reproducibility import git_state  # noqa: E402

BANDS = ((0, 5), (5, 10), (10, 20), (20, 40), (40, 80))
SCALES = (0.4, 0.55, 0.7, 0.85, 1.0, 1.2, 1.5, 2.0)


def open_model(name: str) -> torch.nn.Module:
    """A trained model (run folder, weights file, shipped name) or a shipped start (start:NAME)."""
    if name.startswith("start:"):
        cfg = Config()
        cfg.train.start = name.removeprefix("start:")
        cfg, _ = with_start(apply_preset(cfg, cfg.model.preset))
        return build_model(cfg).eval()
    model, _ = load_model(model_file(name) or name)
    return model


def probe(model: torch.nn.Module, condition: str, scene: str, clips: int, with_pose: bool) -> dict[str, Any]:
    ratios: dict[tuple[int, int], list[float]] = {b: [] for b in BANDS}
    share = dict.fromkeys(BANDS, 0)
    t_ratio, valid_pixels = [], 0
    loss_pred, loss_gt = np.zeros(len(SCALES)), np.zeros(len(SCALES))
    cfg = LossConfig()
    for index in range(clips):
        fr = render_sequence(condition, n_frames=3, height=96, width=320, split="val", index=index,
                             noise=False, scene=scene)
        frames = torch.tensor(fr.rgb.transpose(0, 3, 1, 2).copy())
        target, sources = frames[1:2], torch.stack([frames[0], frames[2]])[None]
        with torch.no_grad():
            depth = model(target).depth
        g, d = fr.depth[1], depth[0, 0].numpy()
        for lo, hi in BANDS:
            m = (g > lo) & (g <= hi)
            if m.any():
                ratios[(lo, hi)].append(float(np.median(g[m] / d[m])))
                share[(lo, hi)] += int(m.sum())
        valid_pixels += int(((g > 0) & (g <= 80)).sum())
        if not with_pose:
            continue
        K = torch.tensor(fr.K, dtype=torch.float32)[None]
        gt = torch.tensor(g, dtype=torch.float32)[None, None]
        gt = torch.where(gt > 0, gt, torch.full_like(gt, 80.0))        # the sky: far
        with torch.no_grad():
            axisangle, translation = model.pose(target, sources)
            t_ratio += list(torch.linalg.vector_norm(translation[0], dim=-1).numpy() / fr.distances[1:3])
            for i, s in enumerate(SCALES):
                loss_pred[i] += float(photometric_term(target, sources, K, [1 / (depth * s)], axisangle,
                                                       translation, cfg, 0.1, 80.0)[0])
                loss_gt[i] += float(photometric_term(target, sources, K, [1 / (gt * s)], axisangle,
                                                     translation, cfg, 0.1, 80.0)[0])
    out: dict[str, Any] = {
        "condition": condition, "scene": scene, "clips": clips,
        "ratio_by_depth": {f"{lo}-{hi} m": {"gt_over_pred": float(np.median(v)) if v else None,
                                            "pixel_share": share[(lo, hi)] / max(valid_pixels, 1)}
                           for (lo, hi), v in ratios.items()}}
    if with_pose:
        out.update(translation_over_distance=float(np.median(t_ratio)),
                   loss_optimum_scale=SCALES[int(np.argmin(loss_pred))],
                   gt_loss_optimum_scale=SCALES[int(np.argmin(loss_gt))],
                   loss_by_scale={f"{s:g}": {"pred": p / clips, "gt": q / clips}
                                  for s, p, q in zip(SCALES, loss_pred, loss_gt)})
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("models", nargs="*", default=[DEFAULT_MODEL])
    p.add_argument("--conditions", default="day,night")
    p.add_argument("--scene", default="canyon")
    p.add_argument("--clips", type=int, default=12)
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    rows = []
    for given in args.models:
        name, _, path = given.rpartition("=") if "=" in given else ("", "", given)
        model, start = open_model(path), path.startswith("start:")
        name = name or path
        for cond in args.conditions.split(","):
            r = {"model": name, **probe(model, cond, args.scene, args.clips, not start)}
            rows.append(r)
            bands = "  ".join(f"{k} {v['gt_over_pred']:.2f}" for k, v in r["ratio_by_depth"].items()
                              if v["gt_over_pred"] is not None)
            pose = (f"|t|/distance {r['translation_over_distance']:.3f}, loss optimum x{r['loss_optimum_scale']:g} "
                    f"(GT depth: x{r['gt_loss_optimum_scale']:g}); " if not start else "")
            print(f"{name} {cond}: {pose}GT/pred by depth: {bands}", flush=True)
    path = write_results("scale_probe", {"what": __doc__.splitlines()[0], "rows": rows, "git": git_state()})
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
