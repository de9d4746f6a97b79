"""The photometric loss's landscape per band of true depth, by day, at night, and at night with
the headlights off: where the self-supervised signal can see the depth and where it cannot.

    python bench/night_basin.py              # -> bench/results/night_basin.json + a table
    python bench/night_basin.py --clips 4    # quicker

For each clip (canyon, val split, 96×320, no sensor noise) the middle frame is the target and
its neighbours the sources, warped with the **true** depth scaled by s and the **true** pose,
and scored as training scores them: red channel, Monodepth2's SSIM + L1 (α = 0.85), the
minimum over the two sources, samples landing outside the source frame left out. Beside it,
the identity error (the unwarped sources), which the automask compares against: where the
identity error is lower than the true depth's, the automask drops the pixel and training gets
no signal there at all. Per band, also the share of pixels the automask would drop at the
true depth.

Headlights ride with the camera, so on the road just ahead their light is the same at a pixel
in every frame: the lit road looks as if it moved with the car. The third condition is night
with `headlight_intensity=0` (every other light, the scene and the camera unchanged).
"""
from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path
from typing import Any

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))

from common import set_threads, write_results  # noqa: E402  (also puts the checkout on sys.path)

from physdepth.data.synth.dataset import render_sequence  # noqa: E402
from physdepth.data.synth.render import Condition, get_condition  # noqa: E402
from physdepth.geometry import warp  # noqa: E402
from physdepth.losses.photometric import photometric_loss, select_channels  # noqa: E402
from physdepth.training.reproducibility import git_state  # noqa: E402

BANDS = ((0, 5), (5, 10), (10, 20), (20, 40), (40, 80))
SCALES = (0.5, 0.7, 0.85, 1.0, 1.2, 1.5, 2.0, 3.0, 5.0)


def conditions() -> dict[str, Condition]:
    night = get_condition("night")
    return {"day": get_condition("day"), "night": night,
            "night, headlights off": dataclasses.replace(night, headlight_intensity=0.0)}


def clip_errors(cond: Condition, index: int) -> tuple[np.ndarray, np.ndarray]:
    """(len(SCALES) + 1, H, W) per-pixel errors (true depth × s for each s, then the identity;
    NaN where no warped source lands in view) and the target's true depth of one val clip."""
    fr = render_sequence(cond, n_frames=3, height=96, width=320, split="val", index=index, noise=False)
    frames = select_channels(torch.tensor(fr.rgb.transpose(0, 3, 1, 2).copy()), "R")
    target, sources = frames[1:2], frames[[0, 2]][None]                    # (1, C, H, W), (1, 2, C, H, W)
    K = torch.tensor(fr.K, dtype=torch.float32)[None]
    true = torch.tensor(fr.depth[1], dtype=torch.float32)[None, None]
    true = torch.where(true > 0, true, torch.full_like(true, 80.0))        # the sky: far
    # target camera → source camera, from the camera-to-world poses
    poses = [torch.tensor(np.linalg.inv(fr.poses[s]) @ fr.poses[1], dtype=torch.float32)[None] for s in (0, 2)]
    rows = []
    for s in SCALES:
        warps = [warp(sources[:, j], true * s, T, K) for j, T in enumerate(poses)]
        warped = torch.stack([w for w, _ in warps], 1)
        valid = torch.stack([v for _, v in warps], 1)
        # the training loss's per-pixel minimum over the sources, out-of-view samples left out
        result = photometric_loss(target, warped, valid=valid, automask=False)
        rows.append(torch.where(result.counted, result.error, torch.nan)[0, 0])
    rows.append(photometric_loss(target, sources, automask=False).error[0, 0])   # the identity
    return torch.stack(rows).numpy(), fr.depth[1]


def landscape(cond: Condition, clips: int) -> dict[str, Any]:
    """Mean error per band and scale (and the identity) over ``clips`` val clips."""
    total = np.zeros((len(SCALES) + 1, len(BANDS)))
    count = np.zeros((len(SCALES) + 1, len(BANDS)))
    dropped, pixels = np.zeros(len(BANDS)), np.zeros(len(BANDS))
    one = SCALES.index(1.0)
    for index in range(clips):
        errors, depth = clip_errors(cond, index)
        for b, (lo, hi) in enumerate(BANDS):
            band = (depth > lo) & (depth <= hi)
            for i, err in enumerate(errors):
                used = band & ~np.isnan(err)
                total[i, b] += err[used].sum()
                count[i, b] += used.sum()
            seen = band & ~np.isnan(errors[one])
            pixels[b] += seen.sum()
            dropped[b] += (seen & (errors[-1] < errors[one])).sum()                 # the automask's call
    mean = total / np.maximum(count, 1)
    out = {}
    for b, (lo, hi) in enumerate(BANDS):
        by_scale = {f"{s:g}": float(mean[i, b]) for i, s in enumerate(SCALES)}
        out[f"{lo}-{hi} m"] = {"by_scale": by_scale, "identity": float(mean[-1, b]),
                               "optimum_scale": float(SCALES[int(np.argmin(mean[:-1, b]))]),
                               "identity_beats_true_depth": bool(mean[-1, b] < by_scale["1"]),
                               "share_automasked_at_true_depth": float(dropped[b] / max(pixels[b], 1))}
    return out


def markdown(result: dict[str, Any]) -> str:
    head = ("| condition | true depth | " + " | ".join(f"× {s:g}" for s in SCALES)
            + " | identity | automasked at the true depth |\n|" + "---|" * (len(SCALES) + 4))
    lines = [head]
    for cond, bands in result["conditions"].items():
        for band, r in bands.items():
            cells = [f"**{v:.3f}**" if s == "1" else f"{v:.3f}" for s, v in r["by_scale"].items()]
            ident = f"**{r['identity']:.3f}**" if r["identity_beats_true_depth"] else f"{r['identity']:.3f}"
            lines.append(f"| {cond} | {band} | " + " | ".join(cells) + f" | {ident} | "
                         f"{r['share_automasked_at_true_depth']:.0%} |")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--clips", type=int, default=12)
    args = parser.parse_args()
    set_threads(1)
    result = {"clips": args.clips, "scales": list(SCALES), "size": [96, 320], "channels": "R",
              "conditions": {name: landscape(cond, args.clips) for name, cond in conditions().items()},
              "git": git_state()}
    write_results("night_basin", result)
    print(markdown(result))


if __name__ == "__main__":
    main()
