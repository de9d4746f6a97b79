"""Monodepth2's Eigen metrics written out in NumPy, independent of physdepth.evaluation, for tests
that check the numbers the CLI reports."""
import numpy as np

GARG = (0.40810811, 0.99189189, 0.03594771, 0.96405229)   # Monodepth2's evaluate_depth.py


def reference_metrics(pred: np.ndarray, gt: np.ndarray, min_depth: float, max_depth: float,
                      crop: str | None) -> dict:
    """Monodepth2's evaluation of one image, written out in NumPy (float64)."""
    pred, gt = pred.astype(np.float64), gt.astype(np.float64)
    mask = (gt > min_depth) & (gt < max_depth)
    if crop == "garg":
        h, w = gt.shape
        box = np.array([GARG[0] * h, GARG[1] * h, GARG[2] * w, GARG[3] * w]).astype(np.int32)
        cropped = np.zeros_like(mask)
        cropped[box[0]:box[1], box[2]:box[3]] = True
        mask &= cropped
    p, g = pred[mask], gt[mask]
    p = np.clip(p * np.median(g) / np.median(p), min_depth, max_depth)
    thresh = np.maximum(g / p, p / g)
    return {"abs_rel": np.mean(np.abs(g - p) / g), "sq_rel": np.mean((g - p) ** 2 / g),
            "rmse": np.sqrt(np.mean((g - p) ** 2)), "rmse_log": np.sqrt(np.mean((np.log(g) - np.log(p)) ** 2)),
            "a1": np.mean(thresh < 1.25), "a2": np.mean(thresh < 1.25 ** 2), "a3": np.mean(thresh < 1.25 ** 3),
            "n_valid": int(mask.sum())}
