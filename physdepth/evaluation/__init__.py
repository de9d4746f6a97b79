"""Evaluation: Eigen depth metrics (Monodepth2 protocol) and a runner for any image → depth
callable, with per-condition tables."""
from __future__ import annotations

from physdepth.evaluation.evaluate import EvalResult, Protocol, evaluate, format_table, run_predictor
from physdepth.evaluation.metrics import METRIC_NAMES, crop_mask, depth_metrics, depth_metrics_many, valid_mask

__all__ = ["EvalResult", "METRIC_NAMES", "Protocol", "crop_mask", "depth_metrics",
           "depth_metrics_many", "evaluate", "format_table", "run_predictor", "valid_mask"]
