"""Write docs/contact_sheet.png: every synthetic scene type (columns) under every condition (rows),
each cell the RGB frame above its colour-mapped z-depth.

    python bench/make_contact_sheet.py [--out docs/contact_sheet.png] [--width 320 --height 96]

Every column is one scene (the same clip under every condition, `INDEX` below picks a clip
that shows what the type is about); every image is the sensor's 8-bit output with its noise.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # this checkout's physdepth, not an installed copy
from physdepth.data.synth.dataset import SCENE_TYPES, render_sequence  # noqa: E402

ROWS = ("day", "night", "fog", "rain", "night-fog", "night-rain")
# val clips per scene type: the canyon's usual one, a rural road with an oncoming lorry, a bend, a
# crossing with a zebra, a tunnel portal seen from the approach
INDEX = {"canyon": 0, "rural": 6, "curve": 2, "intersection": 3, "tunnel": 4}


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
    ap.add_argument("--width", type=int, default=320)
    ap.add_argument("--height", type=int, default=96)
    ap.add_argument("--conditions", nargs="+", default=list(ROWS))
    ap.add_argument("--scenes", nargs="+", default=list(SCENE_TYPES))
    args = ap.parse_args()
    n, m = len(args.conditions), len(args.scenes)
    cell_w, cell_h = args.width / 100, 2 * args.height / 100
    fig, axes = plt.subplots(n, m, figsize=(m * cell_w, n * cell_h * 1.1), squeeze=False)
    for row, cond in enumerate(args.conditions):
        for col, scene in enumerate(args.scenes):
            fr = render_sequence(cond, n_frames=1, height=args.height, width=args.width, split="val",
                                 index=INDEX.get(scene, 0), scene=scene)
            ax = axes[row, col]
            ax.imshow(np.concatenate([fr.rgb[0], depth_rgb(fr.depth[0])], axis=0))
            ax.set_xticks([]), ax.set_yticks([])
            if col == 0:
                ax.set_ylabel(cond, fontsize=11)
            if row == 0:
                ax.set_title(scene, fontsize=11)
    fig.text(0.5, 0.002, "RGB (8-bit, sensor noise) above z-depth (magma, inverse; sky grey-blue, no GT)",
             ha="center", va="bottom", fontsize=10)
    fig.tight_layout(pad=0.3, rect=(0, 0.015, 1, 1))
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out, dpi=100)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
