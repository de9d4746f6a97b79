"""How much depth can a global physical model read from the red channel of the synthetic world?

For each condition's test split (the ablation's data, 208×64), fit the best *global* inversion
to the ground truth — the most that RCA with one μ and one λ could give, f(R) = R:

* Beer–Lambert (``exp``): d = a + b·(−ln R), b = 1/μ > 0;
* Koschmieder: d = a + b·(−ln(A − R)) with A the per-image dark-channel airlight (physdepth.physics.dark_channel).

Least squares on log depth (so the fit targets relative error), then abs_rel with median scaling
per image, against a constant map's. μ > 0 means the slope must be positive: where the best slope
is negative the physical ceiling is the constant map (``abs_rel``; ``abs_rel_any_sign`` keeps
the unconstrained fit). Also Spearman's ρ between −ln R and depth: > 0 when
darker is farther (absorption), < 0 when brighter is farther (airlight).

    python bench/physics_ceiling.py [--data runs/decide]     → bench/results/physics_ceiling.json
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # this checkout's physdepth, not an installed copy
from physdepth.experiments.ablation import TRANSFER_CONDITIONS, Budget, prepare_data  # noqa: E402
from physdepth.data.readers.folder import FolderDataset  # noqa: E402
from physdepth.physics.dark_channel import estimate_airlight  # noqa: E402

ROOT = Path(__file__).resolve().parent


def _ranks(x: np.ndarray) -> np.ndarray:
    return np.argsort(np.argsort(x)).astype(float)


def _abs_rel(pred: list[np.ndarray], gt: list[np.ndarray]) -> float:
    vals = []
    for p, g in zip(pred, gt):
        p = p * np.median(g) / np.median(p)
        vals.append(np.mean(np.abs(np.clip(p, 1e-3, 80) - g) / g))
    return float(np.mean(vals))


def ceiling(root: Path, images: int = 48) -> dict:
    ds = FolderDataset(root, "test", 64, 208, with_sources=False)
    feats = {"exp": [], "koschmieder": []}
    gts = []
    for i in range(min(images, len(ds))):
        s = ds[i]
        img, d = s["image"], s["depth"][0].numpy()
        r = img[0].numpy()
        a = float(estimate_airlight(img[None])[0, 0])
        m = (d > 0) & (d < 80)
        gts.append(d[m])
        feats["exp"].append(-np.log(np.clip(r[m], 1e-3, 1.0)))
        feats["koschmieder"].append(-np.log(np.clip(a - r[m], 1e-3, 1.0)))
    out = {"images": len(gts), "constant_abs_rel": _abs_rel([np.ones_like(g) for g in gts], gts)}
    y = np.log(np.concatenate(gts))
    for form, xs in feats.items():
        x = np.concatenate(xs)
        A = np.stack([x, np.ones_like(x)], 1)
        (b, a), *_ = np.linalg.lstsq(A, y, rcond=None)
        # the log-depth fit of d = a' + b'·x is monotone in x; use it per pixel
        pred = [np.exp(a + b * xi) for xi in xs]
        fit = _abs_rel(pred, gts)
        # μ > 0 needs b > 0; with the best slope negative the physical optimum is b = 0: a constant.
        out[form] = {"spearman": float(np.corrcoef(_ranks(x), _ranks(np.concatenate(gts)))[0, 1]),
                     "abs_rel_any_sign": fit, "abs_rel": fit if b > 0 else out["constant_abs_rel"],
                     "slope_sign": "darker is farther" if b > 0 else "brighter is farther"}
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default="runs/decide")
    args = ap.parse_args()
    torch.set_num_threads(1)
    result = {c: ceiling(prepare_data(Path(args.data), c, Budget())) for c in TRANSFER_CONDITIONS}
    (ROOT / "results" / "physics_ceiling.json").write_text(json.dumps(result, indent=1))
    print("| condition | constant map | Beer–Lambert: Spearman(−ln R, d) | ceiling abs_rel (μ > 0) | any-sign fit | "
          "Koschmieder: Spearman(−ln(A − R), d) | ceiling abs_rel |")
    print("|---|---|---|---|---|---|---|")
    for c, r in result.items():
        e, k = r["exp"], r["koschmieder"]
        print(f"| {c} | {r['constant_abs_rel']:.3f} | {e['spearman']:+.3f} | {e['abs_rel']:.3f} | "
              f"{e['abs_rel_any_sign']:.3f} | {k['spearman']:+.3f} | {k['abs_rel']:.3f} |")


if __name__ == "__main__":
    main()
