"""The attenuation-robustness study (the paper's Algorithm 1) for any model.

For each test image I with ground truth D and each extinction coefficient β in an ascending list
B: t = exp(−β·D), I' = I·t + A·(1 − t) with a dark airlight A; the model predicts on I'; the error
E_β is AbsRel under the same protocol as ``evaluate``. Per image ρ = Pearson(B, E); the score the
paper calls "Cov" is the mean ρ over images (a correlation, not a covariance). Images with a
constant E have no ρ and are counted as skipped. The plain covariance and the mean AbsRel-vs-β
curve are reported too.
"""
from __future__ import annotations

import math
import time
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from physdepth.errors import UserError
from physdepth.evaluation.evaluate import PredictFn, Protocol, as_loader, run_predictor
from physdepth.evaluation.metrics import valid_mask
from physdepth.files.atomic import save_figure_atomic
from physdepth.physics.attenuation import DEFAULT_AIRLIGHT, airlight_tensor, attenuate, fill_holes

DEFAULT_BETAS: tuple[float, ...] = tuple(round(0.005 * i, 12) for i in range(11))  # 0 … 0.05
CONSTANT_TOL = 1e-6  # an error range (max − min AbsRel over β) below this counts as constant
SCORE_NAME = "mean Pearson rho(beta, AbsRel) over images (the paper's 'Cov')"


# --------------------------------------------------------------------------- parameters
def validate_betas(betas: Any) -> list[float]:
    """Check the perturbation vector: >= 2 finite, non-negative numbers in ascending order."""
    try:
        values = [float(b) for b in betas]
    except (TypeError, ValueError):
        raise UserError(f"betas: must be numbers, got {betas!r}") from None
    if len(values) < 2:
        raise UserError(f"betas: need at least 2 levels to correlate error with beta, got {values}")
    if not all(math.isfinite(v) for v in values):
        raise UserError(f"betas: must be finite numbers, got {values}")
    if values[0] < 0:
        raise UserError(f"betas: extinction coefficients must be >= 0, got {values[0]}")
    for prev, cur in zip(values, values[1:]):
        if not cur > prev:
            raise UserError(f"betas: must be strictly ascending, but {cur:g} follows {prev:g}")
    return values


def parse_betas(text: str) -> list[float]:
    """Parse ``"0,0.01,0.02"``; ``"0,0.005,...,0.05"`` continues the step of the two values
    before the ellipsis up to the last value."""
    parts = [p.strip() for p in str(text).split(",") if p.strip()]
    if "..." not in parts:
        return validate_betas(_numbers(parts, text))
    k = parts.index("...")
    head, tail = _numbers(parts[:k], text), _numbers(parts[k + 1:], text)
    if len(head) < 2 or len(tail) != 1:
        raise UserError(f"betas: {text!r}: '...' needs two values before it and one after "
                        "(e.g. 0,0.005,...,0.05)")
    step, start, end = head[-1] - head[-2], head[-1], tail[0]
    if step <= 0:
        raise UserError(f"betas: {text!r}: values before '...' must ascend")
    n = round((end - start) / step)
    if n < 1 or abs(start + n * step - end) > 1e-9 * max(1.0, abs(end)):
        raise UserError(f"betas: {text!r}: {end:g} is not reached from {start:g} in steps of {step:g}")
    return validate_betas(head + [round(start + i * step, 12) for i in range(1, n + 1)])


def _numbers(parts: Sequence[str], text: str) -> list[float]:
    try:
        return [float(p) for p in parts]
    except ValueError:
        bad = next(p for p in parts if not _is_float(p))
        raise UserError(f"betas: {bad!r} in {text!r} is not a number") from None


def _is_float(s: str) -> bool:
    try:
        float(s)
        return True
    except ValueError:
        return False


def parse_airlight(text: str) -> tuple[float, float, float]:
    """Parse ``"0.1,0.1,0.1"`` (RGB) or a single grey value ``"0.1"``."""
    try:
        values = [float(p) for p in str(text).split(",") if p.strip()]
    except ValueError:
        raise UserError(f"airlight: {text!r} must be one or three numbers in [0, 1]") from None
    return tuple(airlight_tensor(values).tolist())  # type: ignore[return-value]


# --------------------------------------------------------------------------- statistics
def pearson(x: Sequence[float], y: Sequence[float], tol: float = CONSTANT_TOL) -> float | None:
    """Pearson correlation; None when ``y`` is constant within ``tol`` (no correlation is
    defined: a float32 model's AbsRel wobbles by ~1e-8 even when its answer does not change,
    and ρ of that noise would be a random number)."""
    x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
    if np.ptp(y) <= tol or np.ptp(x) == 0:
        return None
    xc, yc = x - x.mean(), y - y.mean()
    return float(np.clip((xc @ yc) / math.sqrt((xc @ xc) * (yc @ yc)), -1.0, 1.0))


def covariance(x: Sequence[float], y: Sequence[float]) -> float:
    """Sample covariance (ddof = 1, as numpy.cov)."""
    x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
    return float(((x - x.mean()) @ (y - y.mean())) / (len(x) - 1))


# --------------------------------------------------------------------------- results
@dataclass
class ModelStudy:
    """One model's errors at every level of every image, and what follows from them."""

    name: str
    betas: list[float]
    images: list[dict] = field(default_factory=list)  # {name, condition, abs_rel[L], rho, cov}
    calls: int = 0
    seconds: float = 0.0

    @property
    def rhos(self) -> list[float]:
        return [im["rho"] for im in self.images if im["rho"] is not None]

    @property
    def score(self) -> float | None:
        """Mean Pearson ρ over images that have one (the paper's "Cov")."""
        return float(np.mean(self.rhos)) if self.rhos else None

    @property
    def skipped_constant(self) -> int:
        return sum(im["rho"] is None for im in self.images)

    @property
    def cov_mean(self) -> float | None:
        return float(np.mean([im["cov"] for im in self.images])) if self.images else None

    @property
    def curve(self) -> list[float]:
        """AbsRel at each β averaged over images."""
        if not self.images:
            return [float("nan")] * len(self.betas)
        return np.mean([im["abs_rel"] for im in self.images], axis=0).tolist()

    @property
    def curve_std(self) -> list[float]:
        if not self.images:
            return [float("nan")] * len(self.betas)
        return np.std([im["abs_rel"] for im in self.images], axis=0).tolist()

    def to_dict(self) -> dict[str, Any]:
        return {"score": self.score, "score_std": float(np.std(self.rhos)) if self.rhos else None,
                "score_name": SCORE_NAME, "cov_mean": self.cov_mean, "curve": self.curve,
                "curve_std": self.curve_std, "n_images": len(self.images),
                "n_scored": len(self.rhos), "skipped_constant": self.skipped_constant,
                "calls": self.calls, "seconds": self.seconds, "per_image": self.images}


@dataclass
class StudyResult:
    """The study of several models over the same images, levels and protocol."""

    betas: list[float]
    airlight: tuple[float, float, float]
    protocol: Protocol
    models: dict[str, ModelStudy]
    skipped_images: list[dict] = field(default_factory=list)  # {name, reason}: not studied at all

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready result (physdepth.files.atomic.write_json_atomic stores it)."""
        return {"algorithm": "attenuation robustness (the paper's Algorithm 1)",
                "betas": self.betas, "airlight": list(self.airlight),
                "hole_depth": self.protocol.max_depth, "error": "abs_rel",
                "protocol": self.protocol.to_dict(), "skipped_images": self.skipped_images,
                "models": {k: m.to_dict() for k, m in self.models.items()}}


# --------------------------------------------------------------------------- the study
def _samples(data: Any) -> Iterable[dict]:
    """Single samples (batch dimension 1) from a dataset or any loader of collated batches."""
    for batch in as_loader(data, batch_size=1):
        for i in range(batch["image"].shape[0]):
            yield {k: v[i:i + 1] if isinstance(v, (torch.Tensor, list, tuple)) else v
                   for k, v in batch.items()}


def _depth_at_image_size(gt: torch.Tensor, size: Sequence[int], max_depth: float) -> torch.Tensor:
    """GT (1, Hg, Wg) with holes filled, resized (nearest: no blending across holes) to (1, H, W)."""
    d = fill_holes(gt.float(), max_depth)
    if tuple(d.shape[-2:]) != tuple(size):
        d = F.interpolate(d[None], size=tuple(size), mode="nearest-exact")[0]
    return d


def _predict_levels(fn: PredictFn, name: str, levels: torch.Tensor, level_batch: int,
                    study: ModelStudy) -> torch.Tensor:
    """All levels of one image through the model, ``level_batch`` at a time (one call by default)."""
    outs = []
    for chunk in levels.split(level_batch):
        t0 = time.perf_counter()
        outs.append(run_predictor(fn, chunk, name))
        study.seconds += time.perf_counter() - t0
        study.calls += 1
    return torch.cat(outs)


def attenuation_study(models: Mapping[str, PredictFn], dataset: Any,
                      betas: Sequence[float] = DEFAULT_BETAS,
                      airlight: Any = DEFAULT_AIRLIGHT, protocol: Protocol | None = None,
                      batch_levels: bool = True, level_batch: int = 16,
                      max_images: int | None = None, progress: bool = True) -> StudyResult:
    """Run the study (the paper's Algorithm 1) for every model on every image with ground truth.

    The attenuated versions of one image are built once and shared by all models; with
    ``batch_levels`` they go through each model as one batch (split into chunks of at most
    ``level_batch`` levels to bound memory), else one level per call. Images without ground
    truth or without a valid pixel under ``protocol`` are skipped and listed.
    """
    betas = validate_betas(betas)
    air = tuple(airlight_tensor(airlight).tolist())
    protocol = protocol or Protocol()
    if not models:
        raise UserError("study: no model given")
    for name, fn in models.items():
        if not callable(fn):
            raise UserError(f"model {name}: is not callable (need images (B,3,H,W) -> depth (B,1,H,W))")
    if level_batch < 1:
        raise UserError(f"level batch must be >= 1, got {level_batch}")
    chunk = level_batch if batch_levels else 1
    beta_t = torch.tensor(betas, dtype=torch.float32)
    studies = {name: ModelStudy(name, betas) for name in models}
    result = StudyResult(betas, air, protocol, studies)  # type: ignore[arg-type]
    bar = _progress(dataset, max_images, progress)
    seen = 0
    for sample in _samples(dataset):
        if max_images is not None and seen >= max_images:
            break
        _study_image(sample, seen, models, studies, result, beta_t, air, protocol, chunk)
        seen += 1
        if bar is not None:
            bar.update(1)
    if bar is not None:
        bar.close()
    _check_studied(result, seen)
    return result


def _study_image(sample: dict, index: int, models: Mapping[str, PredictFn],
                 studies: dict[str, ModelStudy],
                 result: StudyResult, beta_t: torch.Tensor, air: tuple, protocol: Protocol,
                 chunk: int) -> None:
    """Attenuate one image at every level, run every model, record AbsRel, ρ and covariance."""
    name = str(sample.get("name", [f"#{index}"])[0])
    cond = str(sample.get("condition", ["unknown"])[0])
    gt = sample["depth"][0]
    has = sample.get("has_depth")
    if not (bool(has[0]) if has is not None else bool((gt > 0).any())):
        result.skipped_images.append({"name": name, "reason": "no ground truth"})
        return
    if not valid_mask(gt[0], protocol.min_depth, protocol.max_depth, protocol.crop).any():
        result.skipped_images.append({"name": name, "reason": "no valid ground-truth pixel"})
        return
    image = sample["image"][0].float()
    depth = _depth_at_image_size(gt, image.shape[-2:], protocol.max_depth)
    levels = attenuate(image, depth, beta_t, air, protocol.max_depth)  # (L, 3, H, W)
    betas = beta_t.tolist()
    for model_name, fn in models.items():
        st = studies[model_name]
        preds = _predict_levels(fn, model_name, levels, chunk, st)
        try:
            errs = [m["abs_rel"] for m in protocol.score(preds, gt)]  # type: ignore[union-attr]
        except UserError as exc:
            raise UserError(f"model {model_name}, image {name}: {exc}") from exc
        st.images.append({"name": name, "condition": cond, "abs_rel": errs,
                          "rho": pearson(betas, errs), "cov": covariance(betas, errs)})


def _check_studied(result: StudyResult, seen: int) -> None:
    proto = result.protocol
    if seen == 0:
        raise UserError(f"data {proto.dataset} (split {proto.split}) has no images")
    if all(s["reason"] == "no ground truth" for s in result.skipped_images) and \
            len(result.skipped_images) == seen:
        raise UserError(f"data {proto.dataset} (split {proto.split}) has no ground-truth depth: "
                        "the study needs it")
    if len(result.skipped_images) == seen:
        raise UserError(f"data {proto.dataset}: no image has a ground-truth pixel inside "
                        f"({proto.min_depth:g}, {proto.max_depth:g}) m")


def _progress(dataset: Any, max_images: int | None, progress: bool):
    if not progress:
        return None
    from tqdm.auto import tqdm
    try:
        total = len(dataset)
    except TypeError:
        total = None
    if max_images is not None and total is not None:
        total = min(total, max_images)
    return tqdm(total=total, desc="attenuation study", unit="img")


# --------------------------------------------------------------------------- output
def format_study(result: StudyResult) -> str:
    """A text table: per model the score, covariance, AbsRel at the first and last β, counts."""
    b0, b1 = result.betas[0], result.betas[-1]
    head = (f"{'model':<28}{'score(rho)':>11}{'cov':>11}{f'AbsRel@{b0:g}':>14}"
            f"{f'AbsRel@{b1:g}':>14}{'images':>8}{'const':>7}")
    lines = [result.protocol.describe(),
             f"levels: {len(result.betas)} betas {b0:g}..{b1:g}; airlight {list(result.airlight)}; "
             f"holes take {result.protocol.max_depth:g} m; skipped images: {len(result.skipped_images)}",
             head, "-" * len(head)]
    for name, m in result.models.items():
        c = m.curve
        score = "n/a" if m.score is None else f"{m.score:+.4f}"
        cov = "n/a" if m.cov_mean is None else f"{m.cov_mean:+.2e}"
        lines.append(f"{name[:27]:<28}{score:>11}{cov:>11}{c[0]:>14.4f}{c[-1]:>14.4f}"
                     f"{len(m.images):>8}{m.skipped_constant:>7}")
    return "\n".join(lines)


def plot_study(result: StudyResult, path: Any, dpi: int = 150) -> Any:
    """Draw AbsRel vs β, one curve per model, its score in the legend (as the paper's figure of the study draws it);
    written atomically to ``path``."""
    from matplotlib.figure import Figure  # no pyplot: no global backend state


    fig = Figure(figsize=(6.4, 4.4), layout="constrained")
    ax = fig.add_subplot()
    for name, m in result.models.items():
        score = "n/a" if m.score is None else f"{m.score:+.3f}"
        ax.plot(result.betas, m.curve, marker="o", markersize=3, label=f"{name} (Cov = {score})")
    ax.set_xlabel(r"extinction coefficient $\beta$ (1/m)")
    ax.set_ylabel("AbsRel (lower is better)")
    n = max((len(m.images) for m in result.models.values()), default=0)
    ax.set_title(f"Robustness to atmospheric attenuation ({n} images, A = {list(result.airlight)})",
                 fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    return save_figure_atomic(fig, path, dpi=dpi)
