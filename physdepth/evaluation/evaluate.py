"""Run any image → depth callable over a dataset and report Eigen metrics per image, averaged.

``predict_fn(images (B, 3, H, W) float in [0, 1]) -> depth (B, 1, H, W)`` in metres (torch or
numpy). Predictions are resized (bilinear) to the ground-truth size before the metrics, as
Monodepth2 evaluates at GT resolution.
"""
from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch.utils.data import DataLoader

from physdepth.constants import MAX_DEPTH
from physdepth.data import registry
from physdepth.data.readers.triplets import collate_samples
from physdepth.errors import UserError
from physdepth.evaluation.metrics import CROPS, METRIC_NAMES, depth_metrics_many

PredictFn = Callable[[torch.Tensor], Any]


@dataclass
class Protocol:
    """How depth is scored; printed beside every table and stored in every JSON result."""

    min_depth: float = 1e-3
    max_depth: float = MAX_DEPTH
    median_scaling: bool = True
    crop: str | None = None
    split: str = "test"
    gt_source: str = "dataset ground truth"
    dataset: str = "unspecified"

    def __post_init__(self) -> None:
        if not (math.isfinite(self.min_depth) and math.isfinite(self.max_depth)
                and 0 < self.min_depth < self.max_depth):
            # min depth 0: predictions clipped to 0 give log(0) and a division by zero
            raise UserError(f"depth range: need 0 < min depth < max depth, got "
                            f"{self.min_depth} and {self.max_depth}")
        if self.crop in ("", "none", "None"):
            self.crop = None
        if self.crop is not None and self.crop not in CROPS:
            raise UserError(f"crop: unknown crop {self.crop!r} (choose from {', '.join(CROPS)} or none)")

    def describe(self) -> str:
        """One line: alignment, caps, crop, split, GT source, data."""
        align = "median scaling per image" if self.median_scaling else "no scaling (metric depth)"
        return (f"protocol: {align}; depth {self.min_depth:g}-{self.max_depth:g} m; "
                f"crop {self.crop or 'none'}; split {self.split}; GT {self.gt_source}; "
                f"data {self.dataset}; metrics per image, averaged over images")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self) | {"description": self.describe()}

    def score(self, preds: torch.Tensor, gt: torch.Tensor) -> list[dict] | None:
        """Metrics of predictions (N, 1, H, W) of one ground truth (1, Hg, Wg), at GT size."""
        preds = resize_to(preds, gt.shape[-2:])
        return depth_metrics_many(preds, gt, self.min_depth, self.max_depth,
                                  self.median_scaling, self.crop)


PROTOCOL_FIELDS = ("min_depth", "max_depth", "median_scaling", "crop")


def dataset_protocol(spec: str, split: str = "test", gt_source: str | None = None,
                     default_max_depth: float | None = None, **overrides: Any) -> Protocol:
    """The protocol dataset ``spec`` is scored under: the field's caps and crop for it
    (data.registry.default_protocol), ``default_max_depth`` where the dataset names no cap, then
    the ``overrides`` that are not None (min_depth, max_depth, median_scaling, crop; crop "none"
    turns the dataset's crop off). Every command that scores depth builds its protocol here."""
    unknown = sorted(set(overrides) - set(PROTOCOL_FIELDS))
    if unknown:
        raise TypeError(f"dataset_protocol: unknown field(s) {', '.join(unknown)}")
    defaults = registry.default_protocol(spec)
    fields = {k: v for k, v in defaults.items() if k in PROTOCOL_FIELDS}
    if default_max_depth is not None:
        fields.setdefault("max_depth", default_max_depth)
    fields.update({k: v for k, v in overrides.items() if v is not None})
    gt_source = gt_source or defaults.get("gt_source") or Protocol.gt_source
    return Protocol(**fields, split=split, gt_source=str(gt_source), dataset=spec)


@dataclass
class EvalResult:
    """Per-image metrics and their means over images (overall and per condition)."""

    model: str
    protocol: Protocol
    per_image: list[dict] = field(default_factory=list)
    skipped: list[dict] = field(default_factory=list)  # {"name", "reason"}

    @property
    def count(self) -> int:
        return len(self.per_image)

    @property
    def mean(self) -> dict[str, float]:
        return _mean_metrics(self.per_image)

    @property
    def per_condition(self) -> dict[str, dict[str, float]]:
        conditions = sorted({r["condition"] for r in self.per_image})
        return {c: _mean_metrics([r for r in self.per_image if r["condition"] == c])
                for c in conditions}

    @property
    def ratio_stats(self) -> dict[str, float] | None:
        """Median-scaling ratios over images (Monodepth2 prints their median and std)."""
        if not self.protocol.median_scaling or not self.per_image:
            return None
        r = np.array([x["ratio"] for x in self.per_image])
        return {"median": float(np.median(r)), "mean": float(r.mean()), "std": float(r.std()),
                "min": float(r.min()), "max": float(r.max())}

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready summary (use physdepth.files.atomic.write_json_atomic to store it)."""
        return {
            "model": self.model,
            "protocol": self.protocol.to_dict(),
            "count": self.count,
            "skipped": len(self.skipped),
            "skipped_images": self.skipped,
            "mean": self.mean,
            "per_condition": self.per_condition,
            "ratio_stats": self.ratio_stats,
            "per_image": self.per_image,
        }


def _mean_metrics(rows: Sequence[dict]) -> dict[str, float]:
    if not rows:
        return {k: float("nan") for k in METRIC_NAMES}
    return {k: float(np.mean([r[k] for r in rows])) for k in METRIC_NAMES}


def model_name(predict_fn: Any) -> str:
    """A readable name for a predictor: its ``.name``, else its function or class name."""
    name = getattr(predict_fn, "name", None)
    if isinstance(name, str) and name:
        return name
    return getattr(predict_fn, "__name__", None) or type(predict_fn).__name__


def resize_to(depth: torch.Tensor, size: Sequence[int]) -> torch.Tensor:
    """Bilinear resize of (N, 1, H, W) depth to ``size`` (no-op when already that size)."""
    size = tuple(int(s) for s in size)
    if tuple(depth.shape[-2:]) == size:
        return depth
    return F.interpolate(depth, size=size, mode="bilinear", align_corners=False)


def run_predictor(predict_fn: PredictFn, images: torch.Tensor, name: str | None = None) -> torch.Tensor:
    """Call a predictor and check its answer: returns float32 (B, 1, H, W) on the CPU.

    Accepts torch or numpy output, (B, 1, H, W) or (B, H, W); anything else is a UserError naming
    the model and both shapes.
    """
    name = name or model_name(predict_fn)
    with torch.no_grad():
        try:
            out = predict_fn(images)
        except UserError:
            raise
        except Exception as exc:
            raise UserError(f"model {name}: prediction failed on input of shape "
                            f"{tuple(images.shape)} ({type(exc).__name__}: {exc})") from exc
    out = getattr(out, "depth", out)  # a model returning a DepthOutput is fine too
    if isinstance(out, (list, tuple)) and out:
        out = out[0]  # e.g. an ONNX session's list of outputs
    try:
        out = torch.as_tensor(out if isinstance(out, torch.Tensor) else np.asarray(out))
    except (TypeError, ValueError, RuntimeError) as exc:
        raise UserError(f"model {name}: returned {type(out).__name__}, expected a depth tensor") from exc
    b, _, h, w = images.shape
    if out.ndim == 3 and tuple(out.shape) == (b, h, w):
        out = out[:, None]
    if tuple(out.shape) != (b, 1, h, w):
        raise UserError(f"model {name}: returned depth of shape {tuple(out.shape)} for images of "
                        f"shape {tuple(images.shape)}; expected {(b, 1, h, w)}")
    return out.detach().to("cpu", torch.float32)


def as_loader(data: Any, batch_size: int) -> Iterable[dict]:
    """A DataLoader (or any iterable of collated batches) as is; a map-style dataset is wrapped
    in a sequential DataLoader whose collate keeps ground truth of different sizes as a list
    (``physdepth.data.readers.triplets.collate_samples``: KITTI's Eigen test maps span 375×1242 …
    370×1226), so mixed-size data batches at any batch size; images are all at the model's
    input size and stack as usual."""
    if isinstance(data, DataLoader):
        return data
    if hasattr(data, "__getitem__") and hasattr(data, "__len__"):
        if batch_size < 1:
            raise UserError(f"batch size must be >= 1, got {batch_size}")
        return DataLoader(data, batch_size=batch_size, shuffle=False, num_workers=0,
                          collate_fn=collate_samples)
    if isinstance(data, Iterable):
        return data
    raise UserError(f"evaluate: expected a dataset or a data loader, got {type(data).__name__}")


def _batch_items(batch: dict) -> Iterable[tuple[str, str, torch.Tensor, bool]]:
    """(name, condition, gt (1, Hg, Wg), has_depth) for each sample of a collated batch."""
    n = batch["image"].shape[0]
    names = batch.get("name", [f"#{i}" for i in range(n)])
    conds = batch.get("condition", ["unknown"] * n)
    has = batch.get("has_depth")
    for i in range(n):
        gt = batch["depth"][i]
        has_i = bool(has[i]) if has is not None else bool((gt > 0).any())
        yield str(names[i]), str(conds[i]), gt, has_i


def evaluate(predict_fn: PredictFn, dataset_or_loader: Any, protocol: Protocol | None = None,
             batch_size: int = 4, progress: bool = True, name: str | None = None) -> EvalResult:
    """Score ``predict_fn`` on every sample: per-image metrics, means over images, per condition.

    Samples without ground truth, or without a valid pixel under the protocol, are skipped and
    counted. Raises UserError when no sample has ground truth at all.
    """
    protocol = protocol or Protocol()
    name = name or model_name(predict_fn)
    result = EvalResult(model=name, protocol=protocol)
    loader = as_loader(dataset_or_loader, batch_size)
    bar = None
    if progress:
        from tqdm.auto import tqdm
        bar = tqdm(total=_len_or_none(dataset_or_loader), desc=f"evaluate {name}", unit="img")
    try:
        for batch in _collated(loader):
            _evaluate_batch(predict_fn, name, batch, protocol, result)
            if bar is not None:
                bar.update(batch["image"].shape[0])
    finally:
        if bar is not None:
            bar.close()
    if not result.per_image and result.skipped and all(s["reason"] == "no ground truth"
                                                       for s in result.skipped):
        raise UserError(f"data {protocol.dataset} (split {protocol.split}) has no ground-truth "
                        "depth: evaluation needs it")
    return result


def _collated(loader: Iterable[dict]) -> Iterable[dict]:
    """Iterate batches, turning a collate failure (images of different sizes) into a UserError."""
    it = iter(loader)
    while True:
        try:
            batch = next(it)
        except StopIteration:
            return
        except RuntimeError as exc:
            if "stack expects each tensor to be equal size" in str(exc):
                raise UserError("evaluate: images in one batch differ in size (a loader whose "
                                "dataset does not resize them); use batch size 1") from exc
            raise
        yield batch


def _evaluate_batch(predict_fn: PredictFn, name: str, batch: dict, protocol: Protocol,
                    result: EvalResult) -> None:
    images = batch["image"].float()
    items = list(_batch_items(batch))
    if not any(has for *_, has in items):  # nothing to score: do not spend a forward pass
        result.skipped += [{"name": n, "reason": "no ground truth"} for n, *_ in items]
        return
    preds = run_predictor(predict_fn, images, name)
    for i, (img_name, cond, gt, has) in enumerate(items):
        if not has:
            result.skipped.append({"name": img_name, "reason": "no ground truth"})
            continue
        try:
            metrics = protocol.score(preds[i:i + 1], gt)
        except UserError as exc:
            raise UserError(f"model {name}, image {img_name}: {exc}") from exc
        if metrics is None:
            result.skipped.append({"name": img_name, "reason": "no valid ground-truth pixel"})
            continue
        result.per_image.append({"name": img_name, "condition": cond} | metrics[0])


def _len_or_none(data: Any) -> int | None:
    if isinstance(data, DataLoader):
        try:
            return len(data.dataset)  # type: ignore[arg-type]
        except TypeError:
            return None
    try:
        return len(data)
    except TypeError:
        return None


def format_table(result: EvalResult, protocol: Protocol | None = None) -> str:
    """The metric table (rows: all images, then each condition) with the protocol line."""
    protocol = protocol or result.protocol
    header = f"{'':<12}{'n':>6}" + "".join(f"{k:>10}" for k in METRIC_NAMES)
    rows = [("all", result.count, result.mean)]
    if len(result.per_condition) > 1 or (result.per_condition and "unknown" not in result.per_condition):
        counts = {}
        for r in result.per_image:
            counts[r["condition"]] = counts.get(r["condition"], 0) + 1
        rows += [(c, counts[c], m) for c, m in result.per_condition.items()]
    lines = [protocol.describe(),
             f"model: {result.model}   images: {result.count}   skipped: {len(result.skipped)}"]
    stats = result.ratio_stats
    if stats:
        lines.append(f"median-scaling ratio: median {stats['median']:.3f}, std {stats['std']:.3f}")
    lines += [header, "-" * len(header)]
    for label, n, m in rows:
        lines.append(f"{label:<12}{n:>6}" + "".join(f"{m[k]:>10.4f}" for k in METRIC_NAMES))
    return "\n".join(lines)
