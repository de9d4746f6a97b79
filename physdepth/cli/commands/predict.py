"""`physdepth predict`: depth for images, folders and video files."""
from __future__ import annotations

import argparse
import logging
import math
import os
import shutil
import tempfile
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from physdepth.errors import DataError, UserError
from physdepth.files import video as video_files
from physdepth.files.atomic import (check_no_symlink_escape, check_output_dir, non_regular_kind,
                                    write_atomic)
from physdepth.files.depthmaps import colorize_depth, save_depth_outputs, save_png
from physdepth.files.images import read_photo
from physdepth.files.video import DepthVideoWriter, probe_video
from physdepth.geometry import intrinsics_from_fov
from physdepth.models.zoo import DEFAULT_MODEL
from physdepth.runtime import load as runtime_load

log = logging.getLogger(__name__)

IMAGE_EXTS = {".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp"}
VIDEO_EXTS = {".mp4", ".avi", ".mov", ".mkv", ".webm", ".m4v"}


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--checkpoint", default=DEFAULT_MODEL,
                   help=f"run directory, .safetensors, .ckpt, .onnx or a shipped model's name "
                        f"(default {DEFAULT_MODEL}, docs/model_card.md)")
    p.add_argument("inputs", nargs="+", metavar="INPUT", help="images, folders of images, or video files")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--ply", action="store_true", help="also write a .ply point cloud per frame")
    p.add_argument("--intrinsics", help="fx,fy,cx,cy in pixels of the input image (for --ply); "
                   "default: from --fov")
    p.add_argument("--fov", type=float, default=60.0, help="horizontal field of view in degrees when "
                   "--intrinsics is not given (default 60)")
    p.add_argument("--every", type=int, default=1, help="video: predict every N-th frame")
    p.add_argument("--video-out", default="side-by-side", choices=["side-by-side", "depth", "none"],
                   help="video inputs: also write OUT/<clip>_depth.mp4 with RGB and depth side by "
                   "side (default), the depth colour map alone, or no video")
    p.add_argument("--save-physics", action="store_true",
                   help="also write the PPM's physical depth d_R: <name>_dR.npy (float32 metres) "
                   "and <name>_dR.png (colour map); needs a model with a PPM")
    p.add_argument("--device", default="auto", choices=["auto", "cpu", "cuda"],
                   help="where the network runs (default auto: CUDA when available)")
    p.add_argument("--precision", default="fp32", choices=["fp32", "bf16", "fp16"],
                   help="autocast precision of the network (default fp32; PyTorch checkpoints "
                   "only: an .onnx file runs at its exported precision, fp32 or int8)")
    p.add_argument("--runtime", default="auto", choices=["auto", "onnxruntime", "openvino"],
                   help=".onnx files: ONNX Runtime (auto, the default) or OpenVINO (CPU; "
                   "pip install 'physdepth[openvino]'); checkpoints always run in PyTorch")
    p.add_argument("--batch-size", type=int, default=1,
                   help="frames per forward pass (folders and video; frames of one size are batched)")


# --------------------------------------------------------------------------- inputs
def _folder_files(path: Path) -> list[Path]:
    files = sorted(f for f in path.iterdir() if f.suffix.lower() in IMAGE_EXTS)
    if not files:
        raise UserError(f"{path}: folder has no images ({', '.join(sorted(IMAGE_EXTS))})")
    return files


def _folder_frames(path: Path, files: list[Path], skipped: list[str], prefix: str | None = None,
                   stems: list[str] | None = None) -> Iterator[tuple[str, np.ndarray]]:
    """(output stem, RGB uint8) for each readable image in a folder; an unreadable one is skipped
    with a warning and its message appended to `skipped` (one bad file must not stop a long run).
    `prefix` / `stems`: the names `_plan` chose (default: the folder's and the files' names)."""
    prefix = _safe_name(path, folder=True) if prefix is None else prefix
    stems = _unique_stems(files) if stems is None else stems
    for f, stem in zip(files, stems):
        try:
            rgb = read_photo(f)
        except DataError as exc:
            log.warning("skipped: %s", exc)
            skipped.append(str(exc))
            continue
        yield f"{prefix}/{stem}", rgb


def _frames(inputs: list[str], every: int, skipped: list[str] | None = None) -> Iterator[tuple[str, np.ndarray]]:
    """(output stem, RGB uint8 frame) for every image and video frame, in order (kept for
    callers that want one flat stream; `run` walks the inputs one by one)."""
    skipped = [] if skipped is None else skipped
    for item in inputs:
        path = Path(item)
        if path.is_dir():
            yield from _folder_frames(path, _folder_files(path), skipped)
        elif path.suffix.lower() in VIDEO_EXTS:
            if not path.is_file():
                raise UserError(f"{path}: video not found")
            for index, rgb in video_files.iter_video(path, every):
                yield f"{_safe_name(path)}/{index:06d}", rgb
        elif path.is_file():
            yield _safe_name(path), read_photo(path)
        else:
            raise UserError(f"{path}: input not found")


def _batches(frames: Iterable[tuple[str, np.ndarray]], size: int) -> Iterator[list[tuple[str, np.ndarray]]]:
    """Consecutive frames of one shape, at most `size` at a time (memory stays bounded)."""
    batch: list[tuple[str, np.ndarray]] = []
    for item in frames:
        if batch and (len(batch) >= size or item[1].shape != batch[0][1].shape):
            yield batch
            batch = []
        batch.append(item)
    if batch:
        yield batch


def _intrinsics(args: argparse.Namespace, h: int, w: int) -> np.ndarray:
    if args.intrinsics:
        try:
            fx, fy, cx, cy = (float(v) for v in args.intrinsics.split(","))
        except ValueError:
            raise UserError(f"--intrinsics {args.intrinsics!r}: expected four numbers fx,fy,cx,cy") from None
        # NaN compares False with everything, so `fx <= 0` alone let nan/inf through
        if not all(math.isfinite(v) for v in (fx, fy, cx, cy)):
            raise UserError(f"--intrinsics {args.intrinsics!r}: every value must be a finite number")
        if fx <= 0 or fy <= 0:
            raise UserError(f"--intrinsics {args.intrinsics!r}: focal lengths must be positive")
    else:
        if not 1 < args.fov < 179:
            raise UserError(f"--fov {args.fov}: must be between 1 and 179 degrees")
        return intrinsics_from_fov(w, h, args.fov)
    return np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]], dtype=np.float32)


def _check_out(out: Path) -> None:
    """Refuse an --out that is an existing file, lies under one, or cannot be written."""
    check_output_dir(out, "--out")


# --------------------------------------------------------------------------- output names
# What one output stem S becomes on disk (viz.save_depth_outputs, --ply, --save-physics).
_STEM_FILES = ("_depth.png", "_depth.npy", "_depth16.png", ".ply", "_dR.npy", "_dR.png")


def _safe_name(path: Path, folder: bool = False) -> str:
    """The name an input's outputs are called by: a file's stem, a folder's own name after
    resolving (`.` and `..` have none of their own; `/` is "root"). Never empty, `.`, `..` or
    with a separator, so `OUT / name` stays inside OUT."""
    name = path.resolve().name if folder else path.stem
    name = name.replace(os.sep, "_").replace("/", "_")
    if name in ("", ".", ".."):
        name = "root" if folder and path.resolve() == Path(path.resolve().anchor) else "input"
    return name


def _claim(name: str, entries: Callable[[str], tuple[str, ...]], taken: set[str]) -> str:
    """`name`, or `name-2`, `name-3`, ... : the first whose top-level entries (files and folders
    it would create) are all still free; claims them. Compared case-folded, so two inputs do not
    overwrite each other on a case-insensitive file system either."""
    candidate, i = name, 2
    while any(e.casefold() in taken for e in entries(candidate)):
        candidate, i = f"{name}-{i}", i + 1
    taken.update(e.casefold() for e in entries(candidate))
    return candidate


def _stem_entries(stem: str) -> tuple[str, ...]:
    return tuple(stem + suffix for suffix in _STEM_FILES)


def _unique_stems(files: list[Path]) -> list[str]:
    """Output stems of a folder's files: x.png and x.jpg must not share x_depth.npy."""
    taken: set[str] = set()
    return [_claim(_safe_name(f), _stem_entries, taken) for f in files]


@dataclass
class _Input:
    """One command-line input and the names its outputs get under --out."""

    item: str
    kind: str                          # "image", "folder" or "video"
    name: str                          # image: the output stem; folder / video: the subfolder
    files: list[Path] = field(default_factory=list)    # folder: its images
    stems: list[str] = field(default_factory=list)     # folder: their output stems


def _plan(inputs: list[str]) -> list[_Input]:
    """Give every input its own output names (first come keeps its natural name, a later clash
    gets -2, -3, ...): `a/imgs b/imgs` both hold x.png, `x.jpg a/imgs/x.png` are both x."""
    taken: set[str] = set()   # case-folded entries directly under --out
    plan = []
    for item in inputs:
        path = Path(item)
        if path.is_dir():
            files = _folder_files(path)
            name = _claim(_safe_name(path, folder=True), lambda n: (n,), taken)
            plan.append(_Input(item, "folder", name, files, _unique_stems(files)))
        elif path.suffix.lower() in VIDEO_EXTS:
            name = _claim(_safe_name(path), lambda n: (n, f"{n}_depth.mp4"), taken)
            plan.append(_Input(item, "video", name))
        else:
            plan.append(_Input(item, "image", _claim(_safe_name(path), _stem_entries, taken)))
    return plan


def _print_mapping(plan: list[_Input], out: Path) -> None:
    """input -> output names, one line per input (and per renamed file in a folder)."""
    for entry in plan:
        if entry.kind == "image":
            print(f"  {entry.item} -> {out / entry.name}_depth.png ...")
        elif entry.kind == "video":
            print(f"  {entry.item} -> {out / entry.name}/<frame>_depth.png ...")
        else:
            print(f"  {entry.item} -> {out / entry.name}/ ({len(entry.files)} image(s))")
            for f, stem in zip(entry.files, entry.stems):
                if stem != f.stem:
                    print(f"    {f} -> {out / entry.name / stem}_depth.png ...")


# --------------------------------------------------------------------------- staging
def _staging_dir(out: Path) -> Path:
    """A hidden temporary folder on --out's file system (inside --out when it exists, else in
    its nearest existing parent): every output is written there first and moved under --out
    only when the whole command has succeeded, so a refusal half-way (a bad frame in a clip, an
    interrupt) leaves nothing behind."""
    base = out
    while not base.is_dir() and base.parent != base:
        base = base.parent
    try:
        return Path(tempfile.mkdtemp(prefix=".physdepth-predict-", dir=base))
    except OSError as exc:
        raise UserError(f"--out {out}: cannot write in {base} ({exc.strerror or exc})") from None


def _check_targets(out: Path, rels: Iterable[Path]) -> None:
    """Every output path must stay under --out and land on a regular file (or nothing): a
    folder, device or FIFO in the way, or a file where a subfolder goes, is refused."""
    root = os.path.abspath(out)
    for rel in rels:
        target = out / rel
        if os.path.commonpath([root, os.path.abspath(target)]) != root:
            raise UserError(f"{target}: lies outside --out {out}")   # a naming bug, never silently
        check_no_symlink_escape(out, target)   # a linked subfolder or file leading out of --out
        for parent in list(rel.parents)[:-1]:   # the subfolders between --out and the file
            if (out / parent).exists() and not (out / parent).is_dir():
                raise UserError(f"{out / parent}: is a file, expected a folder for the outputs")
        kind = non_regular_kind(target)
        if kind is not None:
            raise UserError(f"{target}: is {kind}, expected a regular file path")


def _commit(stage: Path, out: Path) -> None:
    """Move every staged file to the same place under --out (checked first, then moved)."""
    rels = sorted(p.relative_to(stage) for p in stage.rglob("*") if p.is_file())
    _check_targets(out, rels)
    for rel in rels:
        (out / rel).parent.mkdir(parents=True, exist_ok=True)
        os.replace(stage / rel, out / rel)


def _planned_targets(plan: list[_Input]) -> Iterator[Path]:
    """The output paths known before the run (a clip's frame count is not): checked up front."""
    for entry in plan:
        if entry.kind == "image":
            yield from (Path(e) for e in _stem_entries(entry.name))
        elif entry.kind == "video":
            yield Path(f"{entry.name}_depth.mp4")
        else:
            for stem in entry.stems:
                yield from (Path(entry.name) / e for e in _stem_entries(stem))


# --------------------------------------------------------------------------- the run
class _Writer:
    """Runs the predictor on batches and writes every frame's files."""

    def __init__(self, args: argparse.Namespace, predictor, out: Path):
        self.args, self.predictor, self.out = args, predictor, out
        self.count = 0
        self.K_used = None

    def predict(self, batch: list[tuple[str, np.ndarray]]) -> list[tuple[np.ndarray, np.ndarray | None]]:
        import torch
        images = torch.from_numpy(np.stack([rgb for _, rgb in batch])).permute(0, 3, 1, 2).float() / 255.0
        if self.args.save_physics:
            depth, d_r = self.predictor.depth_and_physics(images)
            return [(depth[i, 0].numpy(), d_r[i, 0].numpy()) for i in range(len(batch))]
        depth = self.predictor(images)
        return [(depth[i, 0].float().numpy(), None) for i in range(len(batch))]

    def save(self, stem: str, rgb: np.ndarray, depth: np.ndarray, d_r: np.ndarray | None) -> None:
        K = _intrinsics(self.args, *depth.shape) if self.args.ply else None
        self.K_used = K if K is not None else self.K_used
        save_depth_outputs(self.out / stem, depth, rgb, K)
        if d_r is not None:
            base = self.out / stem
            d_r = np.asarray(d_r, dtype=np.float32)
            write_atomic(base.with_name(base.name + "_dR.npy"), lambda p: np.save(open(p, "wb"), d_r))
            save_png(base.with_name(base.name + "_dR.png"), colorize_depth(d_r))
        self.count += 1

    def run_stream(self, frames: Iterable[tuple[str, np.ndarray]], bar, video=None) -> None:
        for batch in _batches(frames, self.args.batch_size):
            for (stem, rgb), (depth, d_r) in zip(batch, self.predict(batch)):
                self.save(stem, rgb, depth, d_r)
                if video is not None:
                    video.write(rgb, depth)
            bar.update(len(batch))


def run(args: argparse.Namespace) -> int:
    if args.every < 1:
        raise UserError(f"--every {args.every}: must be at least 1")
    if args.batch_size < 1:
        raise UserError(f"--batch-size {args.batch_size}: must be at least 1")
    if args.intrinsics or args.ply:
        _intrinsics(args, 1, 1)  # refuse malformed --intrinsics / --fov before any work
    out = Path(args.out)
    _check_out(out)
    for item in args.inputs:  # refuse before writing anything
        if not Path(item).exists():
            raise UserError(f"{item}: input not found")
    plan = _plan(args.inputs)
    _check_targets(out, _planned_targets(plan))
    predictor = runtime_load.load(args.checkpoint, device=args.device, precision=args.precision,
                     runtime=args.runtime)
    if args.save_physics and not getattr(predictor, "has_physics", False):
        raise UserError(f"--save-physics: model {predictor.name} has no Physical Prior Module, so no "
                        "d_R map" + (" (ONNX exports carry depth only)" if not hasattr(predictor, "has_physics") else ""))
    videos: dict[str, object] = {}
    for item in args.inputs:  # a named image or video that cannot be read is refused before any output
        path = Path(item)
        if path.is_file() and path.suffix.lower() in VIDEO_EXTS:
            videos[item] = probe_video(path)
        elif path.is_file():
            read_photo(path)
    scale = "metric (velocity-supervised, metres)" if predictor.metric else \
        "relative (up to scale: align with median scaling)"
    print(f"physdepth predict: model {predictor.name}, depth is {scale} "
          f"({getattr(predictor, 'device', 'cpu')}, {getattr(predictor, 'precision', 'fp32')}, "
          f"{getattr(predictor, 'runtime', 'torch')})")
    stage = _staging_dir(out)
    try:
        writer, skipped, mp4s = _run_inputs(args, predictor, plan, videos, stage)
        if skipped and not writer.count:
            raise UserError(f"no readable image among the inputs ({len(skipped)} skipped; first: {skipped[0]})")
        _commit(stage, out)
    finally:
        shutil.rmtree(stage, ignore_errors=True)
    if skipped:
        print(f"skipped {len(skipped)} unreadable image(s) in folders (named in the warnings above)")
    print(f"wrote {writer.count} frame(s) to {out}/ (<name>_depth.png colour map, _depth.npy float32 metres, "
          f"_depth16.png uint16 metres×256{', .ply point cloud' if args.ply else ''}"
          f"{', _dR.npy / _dR.png physical depth d_R' if args.save_physics else ''}):")
    _print_mapping(plan, out)
    for rel, n in mp4s:
        print(f"wrote {out / rel} ({n} frames, {args.video_out})")
    if writer.K_used is not None:
        K = writer.K_used
        print(f"point-cloud intrinsics: fx={K[0,0]:.2f} fy={K[1,1]:.2f} cx={K[0,2]:.2f} cy={K[1,2]:.2f}")
    return 0


def _run_inputs(args: argparse.Namespace, predictor, plan: list[_Input], videos: dict[str, object],
                stage: Path) -> tuple[_Writer, list[str], list[tuple[Path, int]]]:
    """Predict every input in order, writing its outputs under `stage` by the planned names;
    returns the writer (frame count, intrinsics), the skipped images' messages and the MP4s
    written (path relative to the output folder, frame count)."""
    from tqdm import tqdm

    writer = _Writer(args, predictor, stage)
    skipped: list[str] = []
    mp4s: list[tuple[Path, int]] = []
    # Images named one by one (a shell glob) share one bar; folders and videos have their own.
    singles = sum(entry.kind == "image" for entry in plan)
    images_bar = tqdm(total=singles, desc="images", unit="image", disable=None) if singles > 1 else _NoBar()
    for entry in plan:
        path = Path(entry.item)
        if entry.kind == "folder":
            with tqdm(total=len(entry.files), desc=path.name, unit="image", disable=None) as bar:
                writer.run_stream(_folder_frames(path, entry.files, skipped, entry.name, entry.stems), bar)
        elif entry.kind == "video":
            info = videos[entry.item]
            total = math.ceil(info.frames / args.every) if info.frames else None
            frames = ((f"{entry.name}/{i:06d}", rgb) for i, rgb in video_files.iter_video(path, args.every))
            video = None
            if args.video_out != "none":
                rel = Path(f"{entry.name}_depth.mp4")
                video = DepthVideoWriter(stage / rel, info.fps / args.every, args.video_out)
            with tqdm(total=total, desc=path.name, unit="frame", disable=None) as bar:
                if video is None:
                    writer.run_stream(frames, bar)
                else:
                    with video:
                        writer.run_stream(frames, bar, video)
                    mp4s.append((rel, video.count))
        else:
            writer.run_stream([(entry.name, read_photo(path))], images_bar)
    images_bar.close()
    return writer, skipped, mp4s


class _NoBar:
    def update(self, n: int) -> None:
        pass

    def close(self) -> None:
        pass
