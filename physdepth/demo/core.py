"""The demo's work, without any web framework: models, samples, image analysis, the fog lab and
depth video. Every function here is plain Python / NumPy and is tested without a browser;
`physdepth.demo.app` only lays it out in a Gradio page.
"""
from __future__ import annotations

import hashlib
import logging
import math
import os
import re
import shutil
import tempfile
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path

import numpy as np
import torch

from physdepth.config import Config
from physdepth.constants import MAX_DEPTH
from physdepth.data.synth.dataset import render_sequence
from physdepth.errors import DataError, UserError
from physdepth.evaluation.metrics import depth_metrics
from physdepth.files import images as image_files
from physdepth.files import video as video_files
from physdepth.files.depthmaps import save_depth_outputs
from physdepth.files.video import DepthVideoWriter, probe_video, to_browser_mp4
from physdepth.geometry import intrinsics_from_fov
from physdepth.models.physdepth import PhysDepth, model_config
from physdepth.models.zoo import DEFAULT_MODEL
from physdepth.physics.attenuation import attenuate
from physdepth.runtime import load as runtime_load
from physdepth.runtime.pytorch import Predictor

log = logging.getLogger(__name__)

SAMPLE_CONDITIONS = ("night", "fog", "rain", "day")
SAMPLE_SIZE = (192, 640)          # (H, W) of the built-in samples (KITTI-like aspect)
MAX_UPLOAD_BYTES = 40 * 1024**2   # images
MAX_VIDEO_BYTES = 200 * 1024**2
MAX_VIDEO_FRAMES = 300            # the demo's video panel: the first N frames of a clip
MAX_VIDEO_PIXELS = 4096 * 2160    # the video panel's per-frame limit ("4K"), every frame
DEFAULT_QUEUE_SIZE = 8            # events waiting at once; more get gradio's "busy, try again"
DEFAULT_SESSION_MINUTES = 60.0    # a session's folder is removed this long after its last use
# What the demo accepts, by name and by content (both must agree). SVG, HTML and the like are
# refused: a file the server keeps is a file it may serve back.
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".jpe", ".jfif", ".mpo", ".bmp", ".tif", ".tiff", ".webp")
VIDEO_SUFFIXES = (".mp4", ".m4v", ".mov", ".avi", ".mkv", ".webm")
IMAGE_NAMES = "PNG, JPEG, BMP, TIFF or WebP"
VIDEO_NAMES = "MP4, MOV, AVI, MKV or WebM"
BETA_MAX = 0.05                   # /m, the fog slider's range (the study's default levels)
DEFAULT_AIRLIGHT = "#1a1a1a"      # ≈ 0.1 grey: the study's dark night airlight
PROTOCOL = "AbsRel, median-scaled, 0.001–80 m (as `physdepth study`)"
DEFAULT_RUN = Path("runs/physdepth")


# --------------------------------------------------------------------------- models
@dataclass
class DemoModel:
    """A predictor with the label the page shows."""
    predictor: object
    label: str
    untrained: bool = False

    @property
    def metric(self) -> bool:
        return bool(getattr(self.predictor, "metric", False))

    @property
    def has_physics(self) -> bool:
        return bool(getattr(self.predictor, "has_physics", False))


def untrained_model(height: int = 96, width: int = 320) -> DemoModel:
    """The tiny preset with random weights, labelled as such (its depth means nothing)."""
    torch.manual_seed(0)
    cfg = Config()
    cfg.model = model_config("tiny")
    cfg.data.height, cfg.data.width = height, width
    return DemoModel(Predictor(PhysDepth(cfg.model), cfg, name="untrained tiny"),
                     "UNTRAINED tiny model (random weights: its depth means nothing)", untrained=True)


def resolve_models(checkpoints: list[str] | None, device: str = "cpu", precision: str = "fp32",
                   default_run: Path = DEFAULT_RUN) -> tuple[list[DemoModel], str]:
    """(models, notice) for `physdepth demo`: the given checkpoints (at most two), else the default
    run directory when it exists, else the shipped model (zoo.DEFAULT_MODEL), with a notice
    saying which."""
    checkpoints = list(checkpoints or [])
    if len(checkpoints) > 2:
        raise UserError(f"--checkpoint given {len(checkpoints)} times: the demo compares at most two models")
    notice = ""
    if not checkpoints:
        if (Path(default_run) / "model.safetensors").is_file():
            checkpoints = [str(default_run)]
            notice = f"No --checkpoint given: using the default run `{default_run}`."
        else:
            checkpoints = [DEFAULT_MODEL]
            notice = (f"No `--checkpoint` and no `{default_run}/`: using the shipped model `{DEFAULT_MODEL}`, "
                      "trained on PhysDepth's synthetic world only (docs/model_card.md), not a depth "
                      "sensor for real roads. Train your own with `physdepth train`.")
    models = []
    for ck in checkpoints:
        p = runtime_load.load(ck, device=device, precision=precision)
        models.append(DemoModel(p, f"{p.name} ({'metric' if p.metric else 'relative'} depth)"))
    if len(models) == 2 and models[0].label == models[1].label:
        models[1].label += " #2"
    return models, notice


# --------------------------------------------------------------------------- inputs
@dataclass
class Source:
    """An image the page works on: RGB uint8 (H, W, 3), ground-truth depth (H, W) metres or None."""
    rgb: np.ndarray
    depth: np.ndarray | None
    name: str
    key: str = ""            # identifies the source in curve caches

    @property
    def has_gt(self) -> bool:
        return self.depth is not None


@lru_cache(maxsize=16)
def _render_sample(condition: str, height: int, width: int, index: int) -> tuple[np.ndarray, np.ndarray]:
    fr = render_sequence(condition, n_frames=1, height=height, width=width, seed=0, split="test",
                         index=index)
    return (fr.rgb[0] * 255 + 0.5).astype(np.uint8), fr.depth[0].astype(np.float32)


def sample(condition: str, size: tuple[int, int] = SAMPLE_SIZE, index: int = 0) -> Source:
    """A built-in synthetic sample (rendered by physdepth.data.synth.dataset) with its z-depth GT."""
    if condition not in SAMPLE_CONDITIONS:
        raise UserError(f"unknown sample {condition!r} (known: {', '.join(SAMPLE_CONDITIONS)})")
    rgb, depth = _render_sample(condition, int(size[0]), int(size[1]), int(index))
    return Source(rgb, depth, f"synthetic {condition} (test split, index {index})", f"sample:{condition}:{index}")


def sniff(path: str | os.PathLike) -> str | None:
    """"image" or "video" from a file's first bytes (its magic number), None for anything else.
    Only the formats the demo reads are recognised; nothing is decoded."""
    with open(path, "rb") as fh:
        head = fh.read(16)
    if head.startswith((b"\x89PNG\r\n\x1a\n", b"\xff\xd8\xff", b"BM", b"II*\x00", b"MM\x00*")):
        return "image"
    if head[:4] == b"RIFF" and head[8:12] == b"WEBP":
        return "image"
    if head[:4] == b"RIFF" and head[8:12] == b"AVI ":
        return "video"
    if head.startswith(b"\x1a\x45\xdf\xa3"):                      # EBML: Matroska / WebM
        return "video"
    if head[4:8] in (b"ftyp", b"moov", b"mdat", b"wide", b"free", b"skip"):   # ISO-BMFF / QuickTime
        return "video"
    return None


def check_upload(path: str | os.PathLike | None, kind: str, max_bytes: int) -> tuple[Path, str, int]:
    """Refuse an upload for the `kind` ("image" or "video") panel before anything decodes it:
    missing, empty, over `max_bytes`, a name that is not one of the kind's formats, or content
    (magic bytes) of another kind. Returns (path, the name to show, size); UserError naming the
    file (never the server's folder) otherwise."""
    suffixes, names = (IMAGE_SUFFIXES, IMAGE_NAMES) if kind == "image" else (VIDEO_SUFFIXES, VIDEO_NAMES)
    if path is None:
        raise UserError("no file uploaded" if kind == "image" else "no video uploaded")
    path = Path(path)
    shown = _display_name(path)
    if not path.is_file():
        raise UserError(f"{shown}: upload not found (try again)")
    size = path.stat().st_size
    if size == 0:
        raise UserError(f"{shown}: the file is empty")
    if size > max_bytes:
        raise UserError(f"{shown}: file is {size_text(size)}, above the demo's {size_text(max_bytes)} "
                        f"limit for {kind}s")
    if path.suffix.lower() not in suffixes:
        raise UserError(f"{shown}: not a {names} file (by its name); the demo refuses other files")
    found = sniff(path)
    if found != kind:
        if found is not None:
            raise UserError(f"{shown}: this is {'an image' if found == 'image' else 'a video'}, not a "
                            f"{kind}: use the {'Image' if found == 'image' else 'Video'} tab")
        raise UserError(f"{shown}: cannot decode {kind} (its content is not {names})")
    return path, shown, size


def size_text(n: int) -> str:
    """Bytes for a message: "40 MB", "1.5 MB", "900 bytes" (MB = 2**20 bytes, as the limits)."""
    if n < 100_000:
        return f"{n} bytes"
    return f"{n / 2**20:.1f}".removesuffix(".0") + " MB"


def upload_refusal(path: str | os.PathLike, image_bytes: int = MAX_UPLOAD_BYTES,
                   video_bytes: int = MAX_VIDEO_BYTES) -> str | None:
    """Why the server refuses a just-uploaded file (any panel: the kind comes from its name), or
    None when it is an image or video within its limit."""
    kind = "video" if Path(path).suffix.lower() in VIDEO_SUFFIXES else "image"
    try:
        check_upload(path, kind, image_bytes if kind == "image" else video_bytes)
    except UserError as exc:
        return str(exc)
    return None


def load_upload(path: str | os.PathLike | None, max_bytes: int = MAX_UPLOAD_BYTES) -> Source:
    """An uploaded image file, upright (EXIF), as a Source without ground truth; any problem is a
    UserError with a message for the page (never an exception from a decoder). Name, size and
    content type are checked (`check_upload`) before the decoder sees the file."""
    path, shown, size = check_upload(path, "image", max_bytes)
    try:
        rgb = image_files.read_photo(path)
    except DataError as exc:
        raise UserError(str(exc).replace(str(path), shown)) from None
    except Exception as exc:  # noqa: BLE001 (any decoder failure is the upload's problem)
        raise UserError(f"{shown}: cannot decode image ({type(exc).__name__})") from None
    return Source(rgb, None, f"upload {shown}", f"upload:{shown}:{size}:{rgb.shape}")


def _display_name(path: Path) -> str:
    return path.name


# --------------------------------------------------------------------------- pictures
def _figure_to_array(fig) -> np.ndarray:
    fig.canvas.draw()
    arr = np.asarray(fig.canvas.buffer_rgba())[..., :3].copy()
    import matplotlib.pyplot as plt
    plt.close(fig)
    return arr


def depth_figure(depth: np.ndarray, metric: bool, title: str, vmax_percentile: float = 95.0,
                 colormap: str = "magma", what: str = "depth") -> np.ndarray:
    """A colour-mapped depth map (inverse depth, near = bright, like viz.colorize_depth) with a
    colour bar in metres, or labelled "relative" when the model is not metric; (h, w, 3) uint8."""
    import matplotlib
    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt
    from matplotlib.ticker import FuncFormatter
    depth = np.asarray(depth, dtype=np.float32)
    valid = np.isfinite(depth) & (depth > 0)
    inv = np.where(valid, 1.0 / np.where(valid, depth, 1.0), np.nan)
    lo = float(np.nanmin(inv)) if valid.any() else 0.0
    hi = float(np.nanpercentile(inv, vmax_percentile)) if valid.any() else 1.0
    h, w = depth.shape
    fig_w = 7.0
    fig_h = max(1.6, fig_w * h / w * 0.86 + 0.55)
    fig, ax = plt.subplots(figsize=(fig_w, fig_h - 0.3), dpi=100)
    im = ax.imshow(inv, cmap=colormap, vmin=lo, vmax=max(hi, lo + 1e-6), interpolation="bilinear")
    ax.set_axis_off()   # the page's label names the model (`title` kept for other callers)
    bar = fig.colorbar(im, ax=ax, fraction=0.046, pad=0.02)
    bar.ax.yaxis.set_major_formatter(FuncFormatter(lambda v, _: f"{1 / v:.4g}" if v > 0 else "∞"))
    bar.set_label(f"{what} [m]" if metric else f"relative {what} (not metric)", fontsize=8)
    bar.ax.tick_params(labelsize=7)
    fig.tight_layout()
    return _figure_to_array(fig)


def curve_figure(curves: dict[str, dict[float, float]], current: float, ylabel: str) -> np.ndarray:
    """AbsRel against β, one line per model, over the β values visited so far."""
    import matplotlib
    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(5.5, 3.0), dpi=100)
    for label, pts in curves.items():
        if pts:
            xs = sorted(pts)
            ax.plot(xs, [pts[x] for x in xs], "o-", ms=3, label=label)
            if current in pts:
                ax.plot([current], [pts[current]], "o", ms=8, mfc="none", mec="k")
    ax.axvline(current, color="0.6", lw=0.8, ls="--")
    ax.set_xlim(-0.001, BETA_MAX + 0.001)
    ax.set_xlabel("extinction β [1/m]")
    ax.set_ylabel(ylabel, fontsize=8)
    ax.ticklabel_format(axis="y", useOffset=False, style="plain")
    ax.grid(alpha=0.3)
    if len(curves) > 1:
        ax.legend(fontsize=7)
    fig.tight_layout()
    return _figure_to_array(fig)


# --------------------------------------------------------------------------- image panel
@dataclass
class ImageResult:
    model: str
    depth: np.ndarray                  # (H, W) float32
    depth_image: np.ndarray            # figure with colour bar
    physics_image: np.ndarray | None   # d_R figure, None without a PPM
    files: list[str] = field(default_factory=list)
    summary: str = ""


def _slug(text: str) -> str:
    return "".join(c if c.isalnum() or c in "-_" else "_" for c in text)[:60].strip("_") or "model"


def analyse(source: Source, models: list[DemoModel], out_dir: str | os.PathLike, fov: float = 60.0) -> list[ImageResult]:
    """Depth (and d_R) of each model on the source, with downloads: float32 `.npy`, 16-bit PNG
    (metres × 256) and a coloured `.ply` point cloud (intrinsics from a `fov`° horizontal field
    of view)."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    h, w = source.rgb.shape[:2]
    K = intrinsics_from_fov(w, h, fov)
    images = torch.from_numpy(source.rgb).permute(2, 0, 1)[None].float() / 255.0
    stem = _slug(Path(source.name.split(" ", 1)[-1]).stem)
    results = []
    for i, m in enumerate(models):
        p = m.predictor
        if m.has_physics:
            depth_t, dr_t = p.depth_and_physics(images)
        else:
            depth_t, dr_t = p(images), None
        depth = depth_t[0, 0].numpy()
        paths = save_depth_outputs(out_dir / f"{stem}_{i}_{_slug(p.name)}", depth, source.rgb, K)
        unit = "m" if m.metric else "(relative)"
        fig = depth_figure(depth, m.metric, f"{m.label}: depth")
        dr_fig = None
        if dr_t is not None:
            dr_fig = depth_figure(dr_t[0, 0].numpy(), True, f"{m.label}: physical depth d_R (PPM)",
                                  colormap="viridis", what="d_R")
        valid = depth[np.isfinite(depth) & (depth > 0)]
        summary = (f"{m.label}: depth {float(valid.min()):.2f} … {float(np.percentile(valid, 95)):.2f} {unit} "
                   f"(min … 95th percentile)" if valid.size else f"{m.label}: no valid depth")
        results.append(ImageResult(m.label, depth, fig, dr_fig, [str(x) for x in paths], summary))
    return results


# --------------------------------------------------------------------------- fog lab
def parse_colour(colour: str | None) -> tuple[float, float, float]:
    """'#rrggbb', 'rgb(r, g, b)' / 'rgba(...)' (0–255) → RGB in [0, 1]."""
    text = (colour or DEFAULT_AIRLIGHT).strip()
    try:
        if text.startswith("#") and len(text) in (4, 7):
            h = text[1:]
            if len(h) == 3:
                h = "".join(c * 2 for c in h)
            return tuple(int(h[i:i + 2], 16) / 255.0 for i in (0, 2, 4))
        if text.startswith("rgb"):
            vals = [float(v) for v in text[text.index("(") + 1:text.index(")")].split(",")[:3]]
            return tuple(min(max(v / 255.0, 0.0), 1.0) for v in vals)
    except ValueError:
        pass
    raise UserError(f"airlight colour {colour!r}: expected #rrggbb")


def fog(source_rgb: np.ndarray, depth: np.ndarray, beta: float, airlight) -> np.ndarray:
    """The study's attenuation I·t + A(1 − t), t = exp(−β·D), on a uint8 image → uint8 image."""
    img = torch.from_numpy(source_rgb).permute(2, 0, 1).float() / 255.0
    out = attenuate(img, torch.from_numpy(np.asarray(depth, np.float32)), float(beta), airlight)
    return (out.permute(1, 2, 0).numpy() * 255 + 0.5).clip(0, 255).astype(np.uint8)


@dataclass
class FogResult:
    fogged: np.ndarray
    depth_images: list[np.ndarray]
    errors: dict[str, float | None]        # model label → AbsRel at this β (None: no valid pixel)
    curve_image: np.ndarray
    readout: str
    note: str


def clear_air_depth(source: Source, model: DemoModel) -> np.ndarray:
    """The depth the fog is computed from: ground truth when the source has it, else the model's
    own prediction on the clear image."""
    if source.depth is not None:
        return source.depth
    return model.predictor.predict(source.rgb)


def fog_lab(source: Source, beta: float, airlight, models: list[DemoModel],
            curves: dict[str, dict[float, float]] | None = None,
            reference: np.ndarray | None = None) -> FogResult:
    """Fog the source at β, predict on it with every model and score it.

    With ground truth (synthetic samples) the error is AbsRel against it. For an upload the fog
    uses the first model's clear-air depth, and the score is self-consistency: AbsRel of the
    foggy prediction against the same model's clear-air prediction (not accuracy). `curves`
    collects (β → AbsRel) per model across calls; `reference` is the precomputed clear-air depth
    of an upload (else it is predicted here)."""
    beta = float(beta)
    if not (math.isfinite(beta) and 0.0 <= beta <= 1.0):
        raise UserError(f"β {beta}: must be between 0 and 1 /m")
    airlight = parse_colour(airlight) if isinstance(airlight, str) or airlight is None else tuple(airlight)
    beta = round(beta, 6)
    curves = {} if curves is None else curves
    depth_for_fog = reference if reference is not None else clear_air_depth(source, models[0])
    foggy = fog(source.rgb, depth_for_fog, beta, airlight)
    images = torch.from_numpy(foggy).permute(2, 0, 1)[None].float() / 255.0
    figs, errors = [], {}
    for m in models:
        pred = m.predictor(images)[0, 0].numpy()
        target = source.depth if source.has_gt else (
            depth_for_fog if m is models[0] else m.predictor.predict(source.rgb))
        met = depth_metrics(pred, target, min_depth=1e-3, max_depth=MAX_DEPTH, median_scaling=True)
        err = None if met is None else float(met["abs_rel"])
        errors[m.label] = err
        if err is not None:
            curves.setdefault(m.label, {})[beta] = err
        figs.append(depth_figure(pred, m.metric, f"{m.label}: depth at β = {beta:.3f} /m"))
    what = "AbsRel vs ground truth" if source.has_gt else "AbsRel vs own clear-air depth"
    readout = "  \n".join(f"**{what}** at β = {beta:.3f} /m, {m.label}: "
                          + ("no valid pixel" if errors[m.label] is None else f"**{errors[m.label]:.4f}**")
                          for m in models)
    if source.has_gt:
        note = ("Fog from the sample's **ground-truth** depth; error = " + PROTOCOL + ".")
    else:
        note = (f"This upload has no ground truth: the fog uses **{models[0].label}'s own clear-air depth**, and "
                "the number is **self-consistency** (AbsRel of the foggy prediction against the same model's "
                "clear-air prediction), not accuracy.")
    ylabel = what + " (median-scaled)"
    return FogResult(foggy, figs, errors, curve_figure(curves, beta, ylabel), readout, note)


# --------------------------------------------------------------------------- video panel
def depth_video(path: str | os.PathLike, model: DemoModel, out_dir: str | os.PathLike,
                max_frames: int = MAX_VIDEO_FRAMES, progress=None, max_bytes: int = MAX_VIDEO_BYTES,
                max_pixels: int = MAX_VIDEO_PIXELS) -> tuple[Path, Path, int]:
    """RGB | depth side-by-side MP4 of (the first `max_frames` frames of) a clip, streamed frame by
    frame. Returns (browser-playable MP4 — H.264 when an ffmpeg binary is available, else the
    OpenCV file —, the OpenCV 'mp4v' file, frames written). `progress(fraction, text)` is called
    after every frame. Every frame (not only the first: a clip may change resolution) is held to
    `max_pixels` before the model sees it; a refused clip leaves no output file."""
    path, shown, _ = check_upload(path, "video", max_bytes)
    try:
        info = probe_video(path)
    except UserError as exc:
        raise UserError(str(exc).replace(str(path), shown)) from None
    limit = f"the demo's {pixels_text(max_pixels)} limit"
    if info.width * info.height > max_pixels:
        raise UserError(f"{shown}: {info.width}x{info.height} frames are above {limit}")
    total = min(info.frames, max_frames) if info.frames else max_frames
    out_dir = Path(out_dir)
    out = out_dir / f"{_slug(path.stem)}_depth.mp4"
    writer = DepthVideoWriter(out, info.fps, "side-by-side")
    n = 0
    try:
        with writer:
            for index, rgb in video_files.iter_video(path):
                if n >= max_frames:
                    break
                h, w = rgb.shape[:2]
                if w * h > max_pixels:
                    raise UserError(f"{shown}: frame {index} is {w}x{h}, above {limit} "
                                    "(the clip changes resolution)")
                depth = model.predictor.predict(rgb)
                writer.write(rgb, depth)
                n += 1
                if progress is not None:
                    progress(min(n / max(total, 1), 1.0), f"frame {n} / {total}")
    except UserError as exc:   # iter_video's messages name the server's path: show the name only
        raise UserError(str(exc).replace(str(path), shown)) from None
    return to_browser_mp4(out), out, n


def pixels_text(pixels: int) -> str:
    return "4K (4096x2160)" if pixels == MAX_VIDEO_PIXELS else f"{pixels / 1e6:.2g} MP"


def session_dir() -> Path:
    """A fresh folder under the system temp folder (the demo itself uses `SessionFolders`)."""
    return Path(tempfile.mkdtemp(prefix="physdepth-demo-"))


# --------------------------------------------------------------------------- sessions
_SAFE_ID = re.compile(r"[A-Za-z0-9_-]{1,64}")


def _session_name(session: str | None) -> str:
    """A folder name for a session id. The id comes from the client, so anything but a plain
    token (`../..`, a slash, 1 kB of text) is hashed instead of used."""
    if not session:
        return "no-session"
    if _SAFE_ID.fullmatch(session):
        return session
    return "h" + hashlib.sha256(session.encode("utf-8", "replace")).hexdigest()[:32]


class SessionFolders:
    """The demo's outputs, one folder per browser session under `root`: `root/<session>/<panel>-*`.

    - a new request of a panel replaces that session's previous folder of the same panel (the page
      shows only the latest downloads, so older ones are unreachable disk);
    - `remove(session)` deletes a session's folder (on gradio's unload: tab closed or reloaded);
      a session with a request still running is removed when that request ends;
    - `sweep()` deletes session folders unused for `max_age_s` (run at launch and at each
      request, so a crashed browser or a client that never unloads does not keep its files).
    Thread-safe: gradio runs handlers and the unload hook on worker threads."""

    def __init__(self, root: str | os.PathLike, max_age_s: float = DEFAULT_SESSION_MINUTES * 60,
                 gradio_dir: str | os.PathLike | None = None):
        if not (math.isfinite(max_age_s) and max_age_s > 0):
            raise UserError(f"session age {max_age_s}: must be a positive number of seconds")
        self.root = Path(root)
        # gradio 6's gr.File(type="filepath") leaves one empty `tmp*` file in its upload folder per
        # request (components/file.py, NamedTemporaryFile(delete=False) never used); the sweep
        # removes those that are old, since gradio's own delete_cache does not know them.
        self.gradio_dir = Path(gradio_dir) if gradio_dir is not None else None
        self.max_age_s = float(max_age_s)
        self._lock = threading.Lock()
        self._busy: dict[str, int] = {}     # folder name → requests running
        self._closed: set[str] = set()      # unloaded while busy: remove when the last request ends
        self.created: set[str] = set()      # sessions this process made (removed at shutdown)

    def _touch(self, folder: Path) -> None:
        folder.mkdir(parents=True, exist_ok=True)
        os.utime(folder)   # the age counts from the last use, not the first

    @contextmanager
    def request(self, session: str | None) -> Iterator[str]:
        """Mark `session` busy for the duration (the sweep and `remove` leave it alone)."""
        name = _session_name(session)
        with self._lock:
            self._busy[name] = self._busy.get(name, 0) + 1
            self._closed.discard(name)
        try:
            yield name
        finally:
            with self._lock:
                self._busy[name] -= 1
                if not self._busy[name]:
                    del self._busy[name]
                    if name in self._closed:
                        self._closed.discard(name)
                        shutil.rmtree(self.root / name, ignore_errors=True)

    def new(self, session: str | None, panel: str) -> Path:
        """A fresh folder for one request of `panel`, replacing the session's previous one."""
        name = _session_name(session)
        folder = self.root / name
        with self._lock:
            self._touch(folder)
            self.created.add(name)
            for old in folder.glob(f"{panel}-*"):
                shutil.rmtree(old, ignore_errors=True)
            return Path(tempfile.mkdtemp(prefix=f"{panel}-", dir=folder))

    def remove(self, session: str | None) -> bool:
        """Delete the session's folder now, or when its running request ends. True if deleted now."""
        name = _session_name(session)
        with self._lock:
            if self._busy.get(name):
                self._closed.add(name)
                return False
            self.created.discard(name)
            shutil.rmtree(self.root / name, ignore_errors=True)
            return True

    def sweep(self, now: float | None = None) -> list[str]:
        """Delete every session folder (and stray file) under root unused for max_age_s; returns
        the names removed. Busy sessions are kept whatever their age."""
        now = time.time() if now is None else now
        removed = []
        with self._lock:
            try:
                entries = list(os.scandir(self.root))
            except FileNotFoundError:
                entries = []
            for entry in entries:
                if entry.name in self._busy:
                    continue
                try:
                    age = now - entry.stat(follow_symlinks=False).st_mtime
                except FileNotFoundError:
                    continue
                if age <= self.max_age_s:
                    continue
                if entry.is_dir(follow_symlinks=False):
                    shutil.rmtree(entry.path, ignore_errors=True)
                else:
                    Path(entry.path).unlink(missing_ok=True)
                self.created.discard(entry.name)
                removed.append(entry.name)
        if self.gradio_dir is not None:
            removed += _sweep_empty_tempfiles(self.gradio_dir, now - self.max_age_s)
        return removed

    def close(self) -> None:
        """Delete the sessions this process made (at shutdown; other processes' folders are left
        to their own sweep)."""
        with self._lock:
            for name in list(self.created):
                shutil.rmtree(self.root / name, ignore_errors=True)
            self.created.clear()

    def usage_bytes(self) -> int:
        """Bytes of the files under root (what the sessions hold on disk now)."""
        return tree_bytes(self.root)


def _sweep_empty_tempfiles(folder: Path, before: float) -> list[str]:
    """Delete the empty `tmp*` files directly in `folder` last changed before `before`."""
    removed = []
    try:
        entries = list(os.scandir(folder))
    except FileNotFoundError:
        return removed
    for entry in entries:
        if not entry.name.startswith("tmp") or not entry.is_file(follow_symlinks=False):
            continue
        try:
            st = entry.stat(follow_symlinks=False)
        except FileNotFoundError:
            continue
        if st.st_size == 0 and st.st_mtime < before:
            Path(entry.path).unlink(missing_ok=True)
            removed.append(entry.name)
    return removed


def tree_bytes(root: str | os.PathLike) -> int:
    """Total size of the regular files under `root` (0 when it does not exist)."""
    total = 0
    for dirpath, _, names in os.walk(root):
        for n in names:
            try:
                total += os.lstat(os.path.join(dirpath, n)).st_size
            except FileNotFoundError:
                pass
    return total


# --------------------------------------------------------------------------- messages
# An absolute POSIX or Windows path (at least two components) not glued to a word: the page shows
# only its last component. Relative text such as "β [1/m]" or "fx,fy" is left alone.
_ABS_PATH = re.compile(r"(?<![\w.~-])(?:[A-Za-z]:)?[\\/](?:[^\s'\"`<>|:*?\\/]+[\\/])+([^\s'\"`<>|:*?\\/]*)")


def scrub_paths(text: str) -> str:
    """`text` with every absolute path replaced by its file name (server folders stay private)."""
    return _ABS_PATH.sub(lambda m: m.group(1) or "…", text)
