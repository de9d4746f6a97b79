"""Write docs/contact_sheet.png: one row per synthetic condition, RGB beside colour-mapped depth.

    python bench/make_contact_sheet.py [--out docs/contact_sheet.png] [--width 640 --height 192]
"""
from __future__ import annotations

import argparse
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from physdepth.data.synth.dataset import render_sequence  # noqa: E402

ROWS = ("day", "night", "fog", "rain", "night-fog", "night-rain")


def depth_rgb(depth: np.ndarray, max_depth: float = 80.0) -> np.ndarray:
    """Magma-coloured inverse depth (near = bright); sky (0) in flat light blue-grey."""
    disp = np.where(depth > 0, 1.0 / np.maximum(depth, 1e-3), 0.0)
    lo = 1.0 / max_depth
    norm = np.clip((disp - lo) / (disp.max() - lo + 1e-9), 0, 1)
    rgb = plt.get_cmap("magma")(norm)[..., :3]
    rgb[depth <= 0] = (0.55, 0.65, 0.75)
    return rgb


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="docs/contact_sheet.png")
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--height", type=int, default=192)
    ap.add_argument("--index", type=int, default=0, help="scene index (same street in every row)")
    ap.add_argument("--conditions", nargs="+", default=list(ROWS))
    args = ap.parse_args()
    n = len(args.conditions)
    fig, axes = plt.subplots(n, 2, figsize=(2 * args.width / 100, n * args.height / 100 * 1.12), squeeze=False)
    for row, cond in enumerate(args.conditions):
        fr = render_sequence(cond, n_frames=1, height=args.height, width=args.width, split="val",
                             index=args.index)
        axes[row, 0].imshow(fr.rgb[0])
        axes[row, 1].imshow(depth_rgb(fr.depth[0]))
        axes[row, 0].set_ylabel(cond, fontsize=11)
        for ax in axes[row]:
            ax.set_xticks([]), ax.set_yticks([])
    axes[0, 0].set_title("RGB (8-bit, sensor noise)", fontsize=10)
    axes[0, 1].set_title("z-depth (magma, inverse; sky = grey-blue, no GT)", fontsize=10)
    fig.tight_layout(pad=0.3)
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out, dpi=100)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
