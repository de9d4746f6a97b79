"""A bad-input corpus run through the CLI: every case is handled as documented or refused cleanly.

Each case builds its own broken input (images, depth ground truth, split files, intrinsics,
configs, checkpoints) and runs `physdepth.cli.dispatch` in-process. Checked for every case: the exit
code (0 = converted / skipped, 2 = refused), a one-line error naming the file or value on
refusal, no traceback, and no output files left behind by a refusal.
"""
from __future__ import annotations

import json
import logging
import os
import shutil
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

from physdepth.cli import main
from physdepth.data.readers.folder import write_calib, write_frame, write_split
from physdepth.data.sample import clean_depth

from fixtures_datasets import RC_SCENE, RC_TEST, make_robotcar, rc_ts

SIZE = ["--height", "64", "--width", "128"]
SMALL = [*SIZE, "--batch-size", "2", "--no-progress", "data.num_workers=0", "train.checkpoint_every=2",
         "data.train_samples=8", "data.val_samples=2", "data.test_samples=2", "train.predictions_to_write=0"]
H, W = 48, 96  # stored size of the folder dataset's images (the model runs at 64×128)


# ----------------------------------------------------------------------------- fixtures
def _texture(seed: int, h: int = H, w: int = W) -> np.ndarray:
    rng = np.random.default_rng(seed)
    base = rng.random((h // 4, w // 4, 3))
    return (np.kron(base, np.ones((4, 4, 1))) * 255).astype(np.uint8)


def _depth(frame: int, h: int = H, w: int = W) -> np.ndarray:
    r, c = np.mgrid[0:h, 0:w].astype(np.float32)
    return (4.0 + frame + 0.1 * c + 0.05 * r).astype(np.float32)


pytestmark = pytest.mark.usefixtures("one_thread")   # tests/conftest.py


@pytest.fixture(scope="module")
def folder_data(tmp_path_factory) -> Path:
    """Folder-format dataset: one sequence of 4 frames with depth; train lists all 4 (frames 0
    and 3 have no t−1 / t+1 and must be skipped with a counted warning), test lists 1 and 2."""
    root = tmp_path_factory.mktemp("folder") / "data"
    for f in range(4):
        write_frame(root, "s0", f, _texture(f), _depth(f))
    write_calib(root / "calib.json", np.array([[80.0, 0, W / 2], [0, 80.0, H / 2], [0, 0, 1]]))
    write_split(root, "train", [("s0", f) for f in range(4)])
    write_split(root, "test", [("s0", 1), ("s0", 2)])
    return root


@pytest.fixture(scope="module")
def trained(tmp_path_factory, folder_data):
    """A 2-step run on the folder dataset; returns (run dir, log records of the training)."""
    out = tmp_path_factory.mktemp("run") / "r"
    records: list[logging.LogRecord] = []

    class Keep(logging.Handler):
        def emit(self, record: logging.LogRecord) -> None:
            records.append(record)

    handler = Keep(logging.WARNING)
    logging.getLogger("physdepth").addHandler(handler)
    try:
        rc = main(["train", "--data", f"folder:{folder_data}", "--max-steps", "2", "--no-eval",
                   "--out", str(out), *SMALL])
    finally:
        logging.getLogger("physdepth").removeHandler(handler)
    assert rc == 0
    return out, [r.getMessage() for r in records]


@pytest.fixture(scope="module")
def run_dir(trained) -> Path:
    return trained[0]


def test_sequence_ends_are_skipped_and_counted(trained):
    """Split lines at sequence ends have no t−1 / t+1: training skips them with one counted warning."""
    run, messages = trained
    assert (run / "model.safetensors").is_file()
    assert any("skipped 2 of 4 frames without both neighbours" in m for m in messages), messages


# ----------------------------------------------------------------------------- the corpus
@dataclass
class Ctx:
    """What a case may use: the trained run, a clean copy of the dataset, a scratch folder."""

    tmp: Path
    run: Path
    folder_data: Path

    def data_copy(self) -> Path:
        dst = self.tmp / "data"
        if not dst.exists():
            shutil.copytree(self.folder_data, dst)
        return dst

    def good_png(self) -> Path:
        p = self.tmp / "good.png"
        Image.fromarray(_texture(7)).save(p)
        return p


@dataclass
class Case:
    """One bad input. `build(ctx)` writes it and returns the argv; `out` names the output the
    command would write (relative to ctx.tmp); `expect` = exit code; `needles` must all appear in
    the one error line (refusals) or in stdout (rc 0); `check(ctx)` asserts what a handled case wrote."""

    id: str
    category: str
    build: Callable[[Ctx], list[str]]
    expect: int
    needles: tuple[str, ...] = ()
    out: str = "out"
    check: Callable[[Ctx], None] | None = None
    behaviour: str = field(default="refused")


def _predict(ctx: Ctx, *inputs: Path | str, extra: tuple[str, ...] = (), ckpt: Path | None = None) -> list[str]:
    return ["predict", "--checkpoint", str(ckpt or ctx.run), *map(str, inputs), "--out", str(ctx.tmp / "out"), *extra]


def _evaluate(ctx: Ctx, spec: str, extra: tuple[str, ...] = ()) -> list[str]:
    # --height/--width given: the data is opened (and refused) before the model is loaded
    return ["evaluate", "--checkpoint", str(ctx.run), "--data", spec, "--json", str(ctx.tmp / "out.json"),
            "--no-progress", *SIZE, *extra]


def _train_config(ctx: Ctx, text: str | None, extra: tuple[str, ...] = ()) -> list[str]:
    argv = ["train", "--out", str(ctx.tmp / "out"), "--max-steps", "1", "--no-eval", *SMALL, *extra]
    if text is not None:
        cfg = ctx.tmp / "cfg.yaml"
        cfg.write_text(text)
        argv[1:1] = ["--config", str(cfg)]
    return argv


# --- images
def _img(name: str, save: Callable[[Path], None]) -> Callable[[Ctx], list[str]]:
    def build(ctx: Ctx) -> list[str]:
        p = ctx.tmp / name
        save(p)
        return _predict(ctx, p)
    return build


def _truncated_png(p: Path) -> None:
    Image.fromarray(_texture(1)).save(p)
    data = p.read_bytes()
    p.write_bytes(data[: len(data) // 2])


def _predicted(stem: str, shape: tuple[int, int]) -> Callable[[Ctx], None]:
    def check(ctx: Ctx) -> None:
        depth = np.load(ctx.tmp / "out" / f"{stem}_depth.npy")
        assert depth.shape == shape and np.isfinite(depth).all() and (depth > 0).all()
        assert (ctx.tmp / "out" / f"{stem}_depth.png").is_file()
    return check


def _folder_one_bad(ctx: Ctx) -> list[str]:
    d = ctx.tmp / "imgs"
    d.mkdir()
    Image.fromarray(_texture(3)).save(d / "a.png")
    (d / "b.png").write_bytes(b"")
    Image.fromarray(_texture(4)).save(d / "c.jpg")
    return _predict(ctx, d)


def _folder_all_bad(ctx: Ctx) -> list[str]:
    d = ctx.tmp / "imgs"
    d.mkdir()
    (d / "a.png").write_bytes(b"GIF89a nonsense")
    _truncated_png(d / "b.png")
    return _predict(ctx, d)


def _check_folder_one_bad(ctx: Ctx) -> None:
    written = sorted(p.name for p in (ctx.tmp / "out" / "imgs").glob("*_depth.npy"))
    assert written == ["a_depth.npy", "c_depth.npy"]


IMAGE_CASES = [
    Case("img-truncated-png", "image", _img("trunc.png", _truncated_png), 2, ("trunc.png", "cannot decode image")),
    Case("img-zero-bytes", "image", _img("empty.png", lambda p: p.write_bytes(b"")), 2, ("empty.png", "0 bytes")),
    Case("img-jpeg-named-png", "image",
         _img("isjpeg.png", lambda p: Image.fromarray(_texture(2)).save(p, format="JPEG")), 0,
         check=_predicted("isjpeg", (H, W)), behaviour="converted (format from content)"),
    Case("img-text-named-jpg", "image", _img("notes.jpg", lambda p: p.write_text("hello, not a JPEG\n")), 2,
         ("notes.jpg", "cannot decode image")),
    Case("img-grayscale", "image", _img("gray.png", lambda p: Image.fromarray(_texture(2)).convert("L").save(p)), 0,
         check=_predicted("gray", (H, W)), behaviour="converted"),
    Case("img-rgba", "image", _img("rgba.png", lambda p: Image.fromarray(_texture(2)).convert("RGBA").save(p)), 0,
         check=_predicted("rgba", (H, W)), behaviour="converted (alpha dropped)"),
    Case("img-16bit", "image",
         _img("g16.png", lambda p: Image.fromarray((_texture(2)[..., 0].astype(np.uint16) * 257)).save(p)), 0,
         check=_predicted("g16", (H, W)), behaviour="converted"),
    Case("img-palette", "image", _img("pal.png", lambda p: Image.fromarray(_texture(2)).convert("P").save(p)), 0,
         check=_predicted("pal", (H, W)), behaviour="converted"),
    Case("img-huge-6000x4000", "image", _img("huge.png", lambda p: Image.new("L", (6000, 4000)).save(p)), 2,
         ("huge.png", "6000x4000", "MP limit")),
    Case("img-tiny-2x2", "image", _img("tiny.png", lambda p: Image.new("RGB", (2, 2)).save(p)), 2,
         ("tiny.png", "too small")),
    Case("img-missing", "image", lambda c: _predict(c, c.tmp / "nothere.png"), 2, ("nothere.png", "not found")),
    Case("img-folder-one-unreadable", "image", _folder_one_bad, 0, ("skipped 1 unreadable",),
         check=_check_folder_one_bad, behaviour="skipped with a counted warning"),
    Case("img-folder-all-unreadable", "image", _folder_all_bad, 2, ("no readable image", "2 skipped")),
]


# --- depth ground truth
def _depth_png(frame: int, arr: np.ndarray, mode: str | None = None) -> Callable[[Ctx], list[str]]:
    def build(ctx: Ctx) -> list[str]:
        root = ctx.data_copy()
        img = Image.fromarray(arr) if mode is None else Image.fromarray(arr).convert(mode)
        img.save(root / "s0" / "depth" / f"{frame:06d}.png")
        return _evaluate(ctx, f"folder:{root}")
    return build


def _all_zero_depth(ctx: Ctx) -> list[str]:
    root = ctx.data_copy()
    for f in (1, 2):
        Image.fromarray(np.zeros((H, W), np.uint16)).save(root / "s0" / "depth" / f"{f:06d}.png")
    return _evaluate(ctx, f"folder:{root}")


def _check_skipped_one(ctx: Ctx) -> None:
    result = json.loads((ctx.tmp / "out.json").read_text())
    assert result["skipped"] == 1 and result["count"] == 1
    assert result["skipped_images"][0]["name"] == "s0/000002"


def _robotcar_bad_values(ctx: Ctx) -> list[str]:
    root = make_robotcar(ctx.tmp / "rc")
    path = root / RC_SCENE / "depth" / f"{rc_ts(RC_TEST[0])}_depth.npy"
    gt = np.load(path)
    gt[0::4] = np.nan
    gt[1::4] = np.inf
    gt[2::4] = -3.0
    np.save(path, gt)
    return _evaluate(ctx, f"robotcar:{root}")


def _check_finite_metrics(ctx: Ctx) -> None:
    result = json.loads((ctx.tmp / "out.json").read_text())
    assert result["count"] == len(RC_TEST)
    assert all(v is not None and np.isfinite(v) for v in result["mean"].values())


DEPTH_CASES = [
    Case("depth-one-map-all-zero", "depth", _depth_png(2, np.zeros((H, W), np.uint16)), 0,
         check=_check_skipped_one, behaviour="skipped (no ground truth), counted in the result"),
    Case("depth-every-map-all-zero", "depth", _all_zero_depth, 2, ("no ground-truth depth",)),
    Case("depth-wrong-size", "depth", _depth_png(1, np.full((H // 2, W), 1000, np.uint16)), 2,
         ("000001.png", "differs from its image")),
    Case("depth-8bit-png", "depth", _depth_png(1, np.full((H, W), 40, np.uint8)), 2,
         ("000001.png", "must be 16-bit")),
    Case("depth-nan-inf-negative-npy", "depth", _robotcar_bad_values, 0, check=_check_finite_metrics,
         behaviour="converted (NaN/Inf/negative = no ground truth)"),
]


# --- split files
def _split(text: str, split: str = "test", spec_extra: str = "") -> Callable[[Ctx], list[str]]:
    def build(ctx: Ctx) -> list[str]:
        root = ctx.data_copy()
        (root / f"{split}.txt").write_text(text)
        return _evaluate(ctx, f"folder:{root}{spec_extra}")
    return build


def _train_only_ends(ctx: Ctx) -> list[str]:
    root = ctx.data_copy()
    (root / "train.txt").write_text("s0 0\ns0 3\n")
    return ["train", "--data", f"folder:{root}", "--out", str(ctx.tmp / "out"), "--max-steps", "1", "--no-eval", *SMALL]


SPLIT_CASES = [
    Case("split-missing-frame", "split", _split("s0 1\ns0 9\n"), 2, ("test.txt", "line 2", "000009.png", "does not exist")),
    Case("split-bad-line", "split", _split("s0 1\ns0 two\n"), 2, ("test.txt:2", "expected '<sequence> <frame>'")),
    Case("split-empty", "split", _split("# nothing here\n"), 2, ("test.txt", "lists no frames")),
    Case("split-file-missing", "split", lambda c: _evaluate(c, f"folder:{c.data_copy()}", ("--split", "val")), 2,
         ("val.txt", "split file not found")),
    Case("split-no-neighbours-anywhere", "split", _train_only_ends, 2, ("train.txt", "no usable frames")),
]


# --- intrinsics
def _calib(text: str | None) -> Callable[[Ctx], list[str]]:
    def build(ctx: Ctx) -> list[str]:
        root = ctx.data_copy()
        if text is None:
            (root / "calib.json").unlink()
        else:
            (root / "calib.json").write_text(text)
        return _evaluate(ctx, f"folder:{root}")
    return build


def _robotcar_zero_focal(ctx: Ctx) -> list[str]:
    root = make_robotcar(ctx.tmp / "rc")
    np.save(root / RC_SCENE / "intrinsic.npy", np.array([[0.0, 0, 80], [0, 0.0, 60], [0, 0, 1]]))
    return _evaluate(ctx, f"robotcar:{root}")


INTRINSICS_CASES = [
    Case("calib-missing", "intrinsics", _calib(None), 2, ("calib.json", "not found")),
    Case("calib-zero-focal", "intrinsics", _calib('{"fx": 0, "fy": 0, "cx": 48, "cy": 24}'), 2,
         ("calib.json", "focal lengths must be positive")),
    Case("calib-missing-key", "intrinsics", _calib('{"fx": 80, "fy": 80, "cx": 48}'), 2, ("calib.json", "'cy'")),
    Case("calib-not-json", "intrinsics", _calib("fx=80 fy=80"), 2, ("calib.json", "not valid JSON")),
    Case("robotcar-intrinsics-zero-focal", "intrinsics", _robotcar_zero_focal, 2,
         ("intrinsic.npy", "positive finite focal")),
    Case("predict-intrinsics-zero-focal", "intrinsics",
         lambda c: _predict(c, c.good_png(), extra=("--ply", "--intrinsics", "0,0,48,24")), 2,
         ("--intrinsics", "'0,0,48,24'", "positive")),
    Case("predict-intrinsics-malformed", "intrinsics",
         lambda c: _predict(c, c.good_png(), extra=("--ply", "--intrinsics", "80,80")), 2,
         ("--intrinsics", "'80,80'", "four numbers")),
]


# --- configs
CONFIG_CASES = [
    Case("config-unknown-key", "config", lambda c: _train_config(c, "model:\n  foo: 1\n"), 2,
         ("cfg.yaml", "unknown key 'foo'")),
    Case("config-unknown-section", "config", lambda c: _train_config(c, "optim:\n  lr: 1\n"), 2,
         ("cfg.yaml", "unknown section 'optim'")),
    Case("config-wrong-type", "config", lambda c: _train_config(c, "data:\n  height: big\n"), 2,
         ("data.height", "expected an integer", "'big'")),
    Case("config-yaml-syntax-error", "config", lambda c: _train_config(c, "model: [unclosed\n"), 2,
         ("cfg.yaml", "not valid YAML")),
    Case("config-not-a-mapping", "config", lambda c: _train_config(c, "- 1\n- 2\n"), 2,
         ("cfg.yaml", "expected a mapping")),
    Case("config-file-missing", "config", lambda c: _train_config(c, None, ("--config", str(c.tmp / "no.yaml"))), 2,
         ("no.yaml", "config file not found")),
    Case("config-unknown-preset", "config", lambda c: _train_config(c, None, ("--preset", "huge")), 2,
         ("unknown preset 'huge'",)),
    Case("override-wrong-type", "config", lambda c: _train_config(c, None, ("loss.rca=lots",)), 2,
         ("loss.rca", "expected a number")),
    Case("override-malformed", "config", lambda c: _train_config(c, None, ("rca=1",)), 2,
         ("'rca=1'", "section.key=value")),
    Case("config-negative-size", "config", lambda c: _train_config(c, None, ("data.height=-64",)), 2,
         ("data.height=-64", "must be positive")),
]


# --- checkpoints
def _ckpt(name: str, write: Callable[[Ctx, Path], None]) -> Callable[[Ctx], list[str]]:
    def build(ctx: Ctx) -> list[str]:
        p = ctx.tmp / name
        write(ctx, p)
        return _predict(ctx, ctx.good_png(), ckpt=p)
    return build


def _truncate(src: Path, dst: Path) -> None:
    data = src.read_bytes()
    dst.write_bytes(data[: len(data) // 2])


def _other_preset(ctx: Ctx, p: Path) -> None:
    """Tiny weights under a config that says vitb32: a file from a different preset."""
    from safetensors import safe_open
    from safetensors.torch import save_file

    from physdepth.constants import CONFIG_KEY
    src = ctx.run / "model.safetensors"
    with safe_open(str(src), framework="pt") as f:
        meta = dict(f.metadata())
        tensors = {k: f.get_tensor(k) for k in f.keys()}
    cfg = json.loads(meta[CONFIG_KEY])
    cfg["model"]["preset"] = "vitb32"
    for k in ("encoder", "neck_dim", "ppm_encoder", "decoder_channels"):
        cfg["model"].pop(k, None)
    meta[CONFIG_KEY] = json.dumps(cfg)
    save_file(tensors, str(p), metadata=meta)


def _foreign_safetensors(ctx: Ctx, p: Path) -> None:
    from safetensors.torch import save_file
    save_file({"weight": torch.zeros(3, 3)}, str(p))


class Payload:
    """Unpickling this calls os.system: a model file that runs code."""

    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def _payload(ctx: Ctx, p: Path) -> None:
    torch.save({"hyper_parameters": {"physdepth_config": {}}, "state_dict": {}, "x": Payload(ctx.tmp / "MARKER")}, p)


def _check_no_marker(ctx: Ctx) -> None:
    assert not (ctx.tmp / "MARKER").exists()


def _empty_run_dir(ctx: Ctx) -> list[str]:
    d = ctx.tmp / "emptyrun"
    d.mkdir()
    return _predict(ctx, ctx.good_png(), ckpt=d)


CHECKPOINT_CASES = [
    Case("ckpt-another-programs-torch-file", "checkpoint",
         _ckpt("resnet.pth", lambda c, p: torch.save(torch.nn.Linear(4, 2).state_dict(), p)), 2,
         ("resnet.pth", "not a PhysDepth checkpoint")),
    Case("ckpt-truncated", "checkpoint", _ckpt("cut.ckpt", lambda c, p: _truncate(c.run / "checkpoints" / "last.ckpt", p)),
         2, ("cut.ckpt", "not a readable checkpoint")),
    Case("ckpt-random-bytes", "checkpoint", _ckpt("noise.ckpt", lambda c, p: p.write_bytes(os.urandom(4096))), 2,
         ("noise.ckpt", "not a readable checkpoint")),
    Case("ckpt-zero-bytes", "checkpoint", _ckpt("zero.ckpt", lambda c, p: p.write_bytes(b"")), 2,
         ("zero.ckpt", "not a readable checkpoint")),
    Case("ckpt-code-payload", "checkpoint", _ckpt("evil.ckpt", _payload), 2,
         ("evil.ckpt", "refused: loading it would run code", "system"), check=_check_no_marker),
    Case("safetensors-truncated", "checkpoint",
         _ckpt("cut.safetensors", lambda c, p: _truncate(c.run / "model.safetensors", p)), 2,
         ("cut.safetensors", "not a readable safetensors")),
    Case("safetensors-random-bytes", "checkpoint",
         _ckpt("noise.safetensors", lambda c, p: p.write_bytes(os.urandom(4096))), 2,
         ("noise.safetensors", "not a readable safetensors")),
    Case("safetensors-another-program", "checkpoint", _ckpt("other.safetensors", _foreign_safetensors), 2,
         ("other.safetensors", "not a PhysDepth weights file")),
    Case("safetensors-different-preset", "checkpoint", _ckpt("vitb32.safetensors", _other_preset), 2,
         ("vitb32.safetensors", "do not match preset 'vitb32'")),
    Case("ckpt-run-dir-without-weights", "checkpoint", _empty_run_dir, 2, ("emptyrun", "neither model.safetensors")),
    Case("ckpt-missing", "checkpoint", lambda c: _predict(c, c.good_png(), ckpt=c.tmp / "gone.ckpt"), 2,
         ("gone.ckpt", "checkpoint not found")),
]

# --- values that are of the right type but meaningless (a 0 m depth floor: log(0), 1/0)
VALUE_CASES = [
    Case("value-model-min-depth-zero", "value", lambda c: _train_config(c, None, ("model.min_depth=0",)), 2,
         ("model.min_depth=0.0", "positive number of metres")),
    Case("value-config-file-min-depth-zero", "value", lambda c: _train_config(c, "model:\n  min_depth: 0\n"), 2,
         ("cfg.yaml", "model.min_depth=0.0", "positive")),
    Case("value-eval-max-depth-negative", "value", lambda c: _train_config(c, None, ("train.eval_max_depth=-1",)), 2,
         ("train.eval_max_depth=-1.0", "positive")),
    Case("value-evaluate-min-depth-zero", "value",
         lambda c: _evaluate(c, f"folder:{c.folder_data}", ("--min-depth", "0")), 2,
         ("depth range", "0 < min depth")),
]


# --- output paths that can never be written: refused before any long work, nothing written
def _blocker(ctx: Ctx) -> Path:
    """An existing regular file where a command is told to write a folder."""
    p = ctx.tmp / "blocker"
    p.write_text("keep me\n")
    return p


def _only_blocker_left(ctx: Ctx) -> None:
    assert (ctx.tmp / "blocker").read_text() == "keep me\n"
    assert sorted(p.name for p in ctx.tmp.iterdir()) == ["blocker"]


def _nothing_written(ctx: Ctx) -> None:
    assert not any(ctx.tmp.iterdir()), sorted(ctx.tmp.iterdir())


UNWRITABLE = Path("/sys/physdepth-test-out")  # EPERM / EROFS / EACCES, even for root
_no_sys = pytest.mark.skipif(not Path("/sys").is_dir(), reason="needs an unwritable /sys")


def _train_out(out: Callable[[Ctx], Path]) -> Callable[[Ctx], list[str]]:
    return lambda c: ["train", "--out", str(out(c)), "--max-steps", "1", "--no-eval", *SMALL]


OUTPUT_CASES = [
    Case("out-train-existing-file", "output", _train_out(_blocker), 2,
         ("--out", "blocker", "is an existing file"), check=_only_blocker_left),
    Case("out-train-under-a-file", "output", _train_out(lambda c: _blocker(c) / "run"), 2,
         ("blocker is a file, not a folder",), check=_only_blocker_left),
    Case("out-train-unwritable", "output", _train_out(lambda c: UNWRITABLE / "run"), 2,
         ("--out", "cannot write in /sys"), check=_nothing_written),
    Case("out-synth-existing-file", "output",
         lambda c: ["synth", "--out", str(_blocker(c)), "--sequences", "1", "--frames", "3", "--no-progress"], 2,
         ("--out", "is an existing file"), check=_only_blocker_left),
    Case("out-synth-unwritable", "output",
         lambda c: ["synth", "--out", str(UNWRITABLE), "--sequences", "1", "--frames", "3", "--no-progress"], 2,
         ("cannot write in /sys",), check=_nothing_written),
    Case("out-export-under-a-file", "output",
         lambda c: ["export", "--checkpoint", str(c.run), "--out", str(_blocker(c) / "m.onnx")], 2,
         ("--out", "blocker is a file, not a folder"), check=_only_blocker_left),
    Case("out-export-is-a-folder", "output",
         lambda c: (c.tmp / "m.onnx").mkdir() or ["export", "--checkpoint", str(c.run), "--out", str(c.tmp / "m.onnx")],
         2, ("m.onnx", "is a folder")),
    Case("out-export-unwritable", "output",
         lambda c: ["export", "--checkpoint", str(c.run), "--out", str(UNWRITABLE / "m.onnx")], 2,
         ("cannot write in /sys",), check=_nothing_written),
    Case("out-ablate-existing-file", "output",
         lambda c: ["ablate", "--out", str(_blocker(c)), "--rows", "main", "--steps", "1"], 2,
         ("--out", "is an existing file"), check=_only_blocker_left),
    Case("out-ablate-report-under-a-file", "output",
         lambda c: ["ablate", "--out", str(c.tmp / "abl"), "--rows", "main", "--steps", "1",
                    "--report", str(_blocker(c) / "r.md")], 2,
         ("--report", "blocker is a file, not a folder"), check=_only_blocker_left),
]

CORPUS = (IMAGE_CASES + DEPTH_CASES + SPLIT_CASES + INTRINSICS_CASES + CONFIG_CASES + CHECKPOINT_CASES
          + VALUE_CASES + OUTPUT_CASES)


def _files_under(path: Path) -> list[Path]:
    if path.is_file():
        return [path]
    return [p for p in path.rglob("*") if p.is_file()] if path.is_dir() else []


def _no_model_outputs(path: Path) -> list[Path]:
    """Files a refused command must not leave: any output, except a training run's config and
    logs (written before the data is opened inside Lightning's fit)."""
    return [p for p in _files_under(path)
            if p.suffix in (".ckpt", ".safetensors", ".npy", ".png", ".ply", ".json")]


@pytest.mark.parametrize("case", [pytest.param(c, marks=_no_sys) if "unwritable" in c.id else c
                                  for c in CORPUS], ids=[c.id for c in CORPUS])
def test_bad_input(case: Case, run_dir, folder_data, tmp_path, capsys):
    _run_case(case, Ctx(tmp_path, run_dir, folder_data), capsys)


def _run_case(case: Case, ctx: Ctx, capsys) -> None:
    """Run one corpus case through the CLI and check what every case promises."""
    tmp_path = ctx.tmp
    argv = case.build(ctx)
    capsys.readouterr()
    rc = main(argv)
    out, err = capsys.readouterr()
    assert "Traceback" not in out + err
    assert rc == case.expect, f"{case.id}: exit {rc}\nstdout: {out}\nstderr: {err}"
    target = tmp_path / ("out.json" if argv[0] == "evaluate" else "out")
    if rc == 2:
        errors = [line for line in err.splitlines() if line.startswith(f"physdepth {argv[0]}: error:")]
        assert len(errors) == 1, err
        for needle in case.needles:
            assert needle in errors[0], f"{needle!r} not in {errors[0]!r}"
        leftovers = (_no_model_outputs(target) if argv[0] == "train" else _files_under(target))
        assert not leftovers, f"refusal left files behind: {leftovers}"
    else:
        for needle in case.needles:
            assert needle in out, f"{needle!r} not in stdout {out!r}"
    if case.check is not None:
        case.check(ctx)


def test_corpus_size_and_coverage():
    """The corpus has at least 25 distinct cases and covers every category of the issue."""
    assert len({c.id for c in CORPUS}) == len(CORPUS) >= 25
    assert {c.category for c in CORPUS} == {"image", "depth", "split", "intrinsics", "config", "checkpoint",
                                            "value", "output"}
    assert sum(c.expect == 0 for c in CORPUS) >= 5 and sum(c.expect == 2 for c in CORPUS) >= 20


# ----------------------------------------------------------------------------- Python API
@pytest.mark.parametrize("values, expected", [
    ([[np.nan, 2.0], [np.inf, -1.0]], [[0.0, 2.0], [0.0, 0.0]]),
    ([[-np.inf, 0.0], [5.0, 1e-3]], [[0.0, 0.0], [5.0, 1e-3]]),
])
def test_clean_depth_turns_invalid_values_into_no_ground_truth(values, expected):
    out = clean_depth(np.array(values, dtype=np.float64), "gt.npy")
    assert out.dtype == np.float32 and np.isfinite(out).all()
    np.testing.assert_allclose(out, np.array(expected, dtype=np.float32))


def test_clean_depth_refuses_wrong_rank():
    from physdepth.errors import DataError
    with pytest.raises(DataError, match="gt.npy: ground truth depth must be 2-D"):
        clean_depth(np.zeros((2, 3, 4)), "gt.npy")


def test_model_b_fills_holes_at_the_study_cap_not_the_network_range(tmp_path, monkeypatch):
    """Model B (data.augment_attenuation) gives holes in the ground truth the depth the study gives
    them: the data's protocol cap (RobotCar 50 m), not model.max_depth (80 m)."""
    import physdepth.physics.attenuation as study
    from physdepth.config import Config, apply_overrides
    from physdepth.training.module import PhysDepthModule

    root = make_robotcar(tmp_path / "rc")
    # data.augment_depth=gt: the setting that reads the ground truth, and so meets its holes
    cfg = apply_overrides(Config(), [f"data.spec=robotcar:{root}", "data.augment_attenuation=true",
                                     "data.augment_depth=gt", "data.height=64", "data.width=128",
                                     "model.max_depth=80"])
    module = PhysDepthModule(cfg.to_dict())
    seen: list[float] = []
    real = study.attenuate
    monkeypatch.setattr(study, "attenuate",
                        lambda img, d, b, max_depth, **kw: seen.append(max_depth)
                        or real(img, d, b, max_depth=max_depth, **kw))
    depth = torch.full((2, 1, 64, 128), 5.0)
    depth[:, :, :8] = 0.0                                   # a band of holes (sky)
    batch = {"image": torch.rand(2, 3, 64, 128), "depth": depth, "has_depth": torch.tensor([True, True])}
    out = module._network_input(batch)
    assert seen == [50.0, 50.0] and out.shape == (2, 3, 64, 128)


# ----------------------------------------------------------------------------- refused before any output
@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory) -> Path:
    """Untrained tiny weights (no training): enough for predict's plumbing."""
    from physdepth.models.checkpoint import save_weights
    from physdepth.config import Config
    from physdepth.models.physdepth import PhysDepth, model_config
    torch.manual_seed(0)
    cfg = Config()
    cfg.model = model_config("tiny", use_ppm=False)
    cfg.data.height, cfg.data.width = H, W
    run = tmp_path_factory.mktemp("tiny") / "run"
    save_weights(PhysDepth(cfg.model).eval(), cfg, run / "model.safetensors")
    return run


@pytest.mark.parametrize("bad, needle", [
    ("trunc.png", "cannot decode image"),
    ("missing.png", "not found"),
    ("empty.png", "0 bytes"),
], ids=["truncated", "missing", "zero-bytes"])
def test_predict_checks_every_input_before_writing_anything(bad, needle, tiny_run, tmp_path, capsys):
    """`predict good.png BAD --out OUT`: exit 2, one error line naming BAD, and OUT holds no file
    at all — not even good.png's outputs, although good.png comes first and is readable."""
    good = tmp_path / "good.png"
    Image.fromarray(_texture(7)).save(good)
    bad_path = tmp_path / bad
    if bad == "trunc.png":
        _truncated_png(bad_path)
    elif bad == "empty.png":
        bad_path.write_bytes(b"")
    out = tmp_path / "out"
    capsys.readouterr()
    rc = main(["predict", "--checkpoint", str(tiny_run), str(good), str(bad_path), "--out", str(out)])
    _, err = capsys.readouterr()
    assert rc == 2, err
    assert "Traceback" not in err
    errors = [line for line in err.splitlines() if line.startswith("physdepth predict: error:")]
    assert len(errors) == 1 and bad in errors[0] and needle in errors[0], err
    assert "good.png" not in errors[0]
    assert _files_under(out) == [], _files_under(out)


def test_predict_writes_every_input_when_all_are_readable(tiny_run, tmp_path, capsys):
    """The counterpart: the same command with two readable images writes both (so the refusal
    above is the check, not a predict that writes nothing)."""
    for name, seed in (("good.png", 7), ("other.png", 8)):
        Image.fromarray(_texture(seed)).save(tmp_path / name)
    out = tmp_path / "out"
    assert main(["predict", "--checkpoint", str(tiny_run), str(tmp_path / "good.png"),
                 str(tmp_path / "other.png"), "--out", str(out)]) == 0
    for stem in ("good", "other"):
        depth = np.load(out / f"{stem}_depth.npy")
        assert depth.shape == (H, W) and np.isfinite(depth).all() and (depth > 0).all()


# ----------------------------------------------------------------------------- hostile files, careless paths
# Run on `tiny_run` (untrained weights, no training). Every case also checks that nothing was
# written outside --out, and a refused multi-input case that the good inputs left nothing either.
def _files_outside_out(ctx: Ctx, inputs: set[str]) -> list[str]:
    """Files under ctx.tmp that are neither an input the case made nor under ctx.tmp/out."""
    return sorted(str(p.relative_to(ctx.tmp)) for p in ctx.tmp.rglob("*")
                  if (p.is_file() or p.is_fifo()) and not p.is_relative_to(ctx.tmp / "out")
                  and str(p.relative_to(ctx.tmp)) not in inputs)


def _dotdot(ctx: Ctx) -> list[str]:
    (ctx.tmp / "work" / "sub").mkdir(parents=True)
    Image.fromarray(_texture(5)).save(ctx.tmp / "work" / "a.png")
    return _predict(ctx, f"{ctx.tmp}/work/sub/..")      # a folder whose own name is ".."


def _check_dotdot(ctx: Ctx) -> None:
    assert _files_outside_out(ctx, {"work/a.png"}) == []
    _predicted("work/a", (H, W))(ctx)


def _same_names(ctx: Ctx) -> list[str]:
    """`a/imgs b/imgs x.jpg a/imgs/x.png`: four inputs, two pairs of equal names."""
    for seed, d in enumerate(("a", "b")):
        (ctx.tmp / d / "imgs").mkdir(parents=True)
        Image.fromarray(_texture(10 + seed)).save(ctx.tmp / d / "imgs" / "x.png")
    Image.fromarray(_texture(12)).save(ctx.tmp / "x.jpg", quality=95)
    return _predict(ctx, ctx.tmp / "a" / "imgs", ctx.tmp / "b" / "imgs", ctx.tmp / "x.jpg",
                    ctx.tmp / "a" / "imgs" / "x.png")


def _check_same_names(ctx: Ctx) -> None:
    stems = ["imgs/x", "imgs-2/x", "x", "x-2"]
    depths = [np.load(ctx.tmp / "out" / f"{s}_depth.npy") for s in stems]
    assert all(d.shape == (H, W) and np.isfinite(d).all() for d in depths)
    assert not np.array_equal(depths[0], depths[1]) and not np.array_equal(depths[2], depths[3])
    np.testing.assert_array_equal(depths[0], depths[3])   # a/imgs/x.png twice: the same depth
    assert sorted(str(p.relative_to(ctx.tmp / "out")) for p in (ctx.tmp / "out").rglob("*_depth.npy")) \
        == sorted(f"{s}_depth.npy" for s in stems)


def _same_stem_in_folder(ctx: Ctx) -> list[str]:
    d = ctx.tmp / "imgs"
    d.mkdir()
    Image.fromarray(_texture(3)).save(d / "y.png")
    Image.fromarray(_texture(4)).save(d / "y.jpg", quality=95)
    return _predict(ctx, d)


def _check_same_stem_in_folder(ctx: Ctx) -> None:
    a, b = (np.load(ctx.tmp / "out" / "imgs" / f"{s}_depth.npy") for s in ("y", "y-2"))
    assert not np.array_equal(a, b)


def _huge_video(ctx: Ctx) -> list[str]:
    """A ~100 KB AVI of one 4100×4000 frame (16.4 MP: a still image this size is refused)."""
    import cv2
    clip = ctx.tmp / "huge.avi"
    vw = cv2.VideoWriter(str(clip), cv2.VideoWriter_fourcc(*"MJPG"), 5, (4100, 4000))
    vw.write(np.zeros((4000, 4100, 3), np.uint8))
    vw.release()
    assert clip.stat().st_size < 1_000_000
    return _predict(ctx, ctx.good_png(), clip)


def _eps_named_png(ctx: Ctx) -> list[str]:
    Image.fromarray(_texture(2)).save(ctx.tmp / "eps.png", format="EPS")
    return _predict(ctx, ctx.good_png(), ctx.tmp / "eps.png")


def _gif(ctx: Ctx) -> list[str]:
    Image.fromarray(_texture(2)).save(ctx.tmp / "anim.gif", format="GIF")
    return _predict(ctx, ctx.good_png(), ctx.tmp / "anim.gif")


def _fifo_json(ctx: Ctx) -> list[str]:
    os.mkfifo(ctx.tmp / "pipe.json")
    return ["evaluate", "--checkpoint", str(ctx.run), "--data", f"folder:{ctx.folder_data}",
            "--json", str(ctx.tmp / "pipe.json"), "--no-progress", *SIZE]


def _check_fifo_kept(ctx: Ctx) -> None:
    assert (ctx.tmp / "pipe.json").is_fifo()


def _char_device(path: Path) -> Path:
    """A character device node like /dev/null (1, 3) at `path`. The tests never aim at the real
    /dev/null: a regression would replace the machine's /dev/null by a regular file."""
    import stat
    try:
        os.mknod(path, stat.S_IFCHR | 0o666, os.makedev(1, 3))
    except (PermissionError, AttributeError, OSError) as exc:
        pytest.skip(f"cannot make a device node here ({exc})")
    return path


def _dev_null_json(ctx: Ctx) -> list[str]:
    return ["evaluate", "--checkpoint", str(ctx.run), "--data", f"folder:{ctx.folder_data}",
            "--json", str(_char_device(ctx.tmp / "null")), "--no-progress", *SIZE]


def _check_dev_null_kept(ctx: Ctx) -> None:
    assert (ctx.tmp / "null").is_char_device()


def _fifo_in_out(ctx: Ctx) -> list[str]:
    """A FIFO where predict's good.png would write good_depth.npy: refused before any output."""
    (ctx.tmp / "out").mkdir()
    os.mkfifo(ctx.tmp / "out" / "good_depth.npy")
    return _predict(ctx, ctx.good_png())


def _check_only_fifo_in_out(ctx: Ctx) -> None:
    assert [p.name for p in (ctx.tmp / "out").iterdir()] == ["good_depth.npy"]
    assert (ctx.tmp / "out" / "good_depth.npy").is_fifo()


_no_fifo = pytest.mark.skipif(not hasattr(os, "mkfifo"), reason="needs os.mkfifo")

HOSTILE_CASES = [
    Case("predict-input-dotdot", "path", _dotdot, 0, ("work/sub/.. ->", "out/work/"), check=_check_dotdot,
         behaviour="outputs named after the folder '..' resolves to, inside --out"),
    Case("predict-inputs-with-equal-names", "path", _same_names, 0,
         ("wrote 4 frame(s)", "imgs -> ", "/out/imgs-2/", "x.png -> ", "/out/x-2_depth.png"),
         check=_check_same_names, behaviour="disambiguated (-2), mapping printed"),
    Case("predict-equal-stems-in-a-folder", "path", _same_stem_in_folder, 0, ("y.png -> ", "imgs/y-2_depth.png"),
         check=_check_same_stem_in_folder, behaviour="disambiguated (-2), mapping printed"),
    Case("predict-intrinsics-nan", "intrinsics",
         lambda c: _predict(c, c.good_png(), extra=("--ply", "--intrinsics", "nan,nan,30,20")), 2,
         ("--intrinsics", "'nan,nan,30,20'", "finite")),
    Case("predict-intrinsics-inf-centre", "intrinsics",
         lambda c: _predict(c, c.good_png(), extra=("--ply", "--intrinsics", "80,80,inf,20")), 2,
         ("--intrinsics", "'80,80,inf,20'", "finite")),
    Case("predict-video-huge-frames", "video", _huge_video, 2, ("huge.avi", "4100x4000", "MP limit")),
    Case("predict-eps-named-png", "image", _eps_named_png, 2, ("eps.png", "cannot decode image", "not a PNG, JPEG")),
    Case("predict-gif", "image", _gif, 2, ("anim.gif", "not a PNG, JPEG")),
    Case("evaluate-json-dev-null", "output", _dev_null_json, 2, ("null", "character device"),
         check=_check_dev_null_kept),
    Case("evaluate-json-fifo", "output", _fifo_json, 2, ("pipe.json", "FIFO"), check=_check_fifo_kept),
    Case("predict-fifo-in-the-way", "output", _fifo_in_out, 2, ("good_depth.npy", "FIFO"),
         check=_check_only_fifo_in_out),
]


def _hostile_marks(case: Case):
    marks = [_no_fifo] if "fifo" in case.id else []
    return pytest.param(case, marks=marks, id=case.id)


@pytest.mark.parametrize("case", [_hostile_marks(c) for c in HOSTILE_CASES])
def test_hostile_input(case: Case, tiny_run, folder_data, tmp_path, capsys):
    """Hostile files and careless paths: handled as documented or refused with one line; a
    refusal leaves no file under --out (nor anywhere else), also not for the good inputs."""
    ctx = Ctx(tmp_path, tiny_run, folder_data)
    _run_case(case, ctx, capsys)
    if case.expect == 2 and case.check is None:
        made = {"good.png", "huge.avi", "eps.png", "anim.gif", "null"}
        assert _files_outside_out(ctx, made) == [] and _files_under(tmp_path / "out") == []


def _cli(argv: list[str], capsys) -> tuple[int, str, str]:
    capsys.readouterr()
    rc = main(argv)
    out, err = capsys.readouterr()
    return rc, out, err


@pytest.mark.parametrize("arg", [".", ".."])
def test_predict_dot_and_dotdot_write_only_under_out(arg, tiny_run, tmp_path, monkeypatch, capsys):
    """`predict . --out out` and `predict .. --out out`, relative: the outputs are named after the
    folder the argument resolves to and stay under out/ (before: `..` wrote into the working
    folder's parent, `.` at the file-system root)."""
    imgs = tmp_path / "shots"
    (imgs / "cwd").mkdir(parents=True)
    Image.fromarray(_texture(6)).save(imgs / "p.png")
    cwd = imgs if arg == "." else imgs / "cwd"
    monkeypatch.chdir(cwd)
    rc, out, err = _cli(["predict", "--checkpoint", str(tiny_run), arg, "--out", "out"], capsys)
    assert rc == 0, err
    written = sorted(str(p.relative_to(tmp_path)) for p in tmp_path.rglob("*") if p.is_file())
    prefix = str((cwd / "out" / "shots").relative_to(tmp_path))
    assert written == sorted(["shots/p.png", *(f"{prefix}/p{s}" for s in
                                               ("_depth.png", "_depth.npy", "_depth16.png"))]), written
    assert f"{arg} -> out/shots/" in out


def _fake_capture(sizes: list[tuple[int, int]]):
    """A cv2.VideoCapture stand-in whose frames have the given (h, w): a clip that changes
    resolution after its first frames (what real containers allow)."""
    class Capture:
        def __init__(self, _path: str):
            self.frames = [np.full((h, w, 3), 90, np.uint8) for h, w in sizes]

        def isOpened(self) -> bool:
            return True

        def read(self):
            return (True, self.frames.pop(0)) if self.frames else (False, None)

        def get(self, prop: int) -> float:
            return 10.0 if prop == 5 else float(len(sizes)) if prop == 7 else 0.0   # FPS, FRAME_COUNT

        def release(self) -> None:
            pass
    return Capture


def test_video_pixel_limit_is_checked_on_every_frame(tiny_run, tmp_path, monkeypatch, capsys):
    """Frames 0–2 are small, frame 3 is 4100×4000: refused naming the clip and the frame, and
    nothing is written — not the first frames' outputs, not the good image given before."""
    import cv2
    monkeypatch.setattr(cv2, "VideoCapture", _fake_capture([(H, W)] * 3 + [(4000, 4100)]))
    clip = tmp_path / "clip.mp4"
    clip.write_bytes(b"stand-in")                      # the fake capture ignores the content
    good = tmp_path / "good.png"
    Image.fromarray(_texture(7)).save(good)
    rc, _, err = _cli(["predict", "--checkpoint", str(tiny_run), str(good), str(clip),
                       "--out", str(tmp_path / "out")], capsys)
    assert rc == 2, err
    errors = [ln for ln in err.splitlines() if ln.startswith("physdepth predict: error:")]
    assert len(errors) == 1 and "clip.mp4: frame 3 is 4100x4000" in errors[0], err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["clip.mp4", "good.png"]   # no out/, no staging


def test_video_under_the_limit_with_the_fake_capture_is_written(tiny_run, tmp_path, monkeypatch, capsys):
    """The counterpart of the test above: the same small frames without the big one are written."""
    import cv2
    monkeypatch.setattr(cv2, "VideoCapture", _fake_capture([(H, W)] * 3))
    clip = tmp_path / "clip.mp4"
    clip.write_bytes(b"stand-in")
    rc, out, err = _cli(["predict", "--checkpoint", str(tiny_run), str(clip), "--out", str(tmp_path / "out"),
                         "--video-out", "none"], capsys)
    assert rc == 0, err
    assert sorted(p.name for p in (tmp_path / "out" / "clip").glob("*_depth.npy")) == \
        [f"{i:06d}_depth.npy" for i in range(3)]


@pytest.mark.parametrize("kind", ["dev-null", "fifo", "folder"])
def test_atomic_writer_refuses_non_regular_targets(kind, tmp_path):
    """physdepth.files.atomic's one atomic writer never replaces a device, FIFO or folder by a file."""
    from physdepth.errors import UserError
    from physdepth.files.atomic import atomic_open, write_json_atomic
    if kind == "dev-null":
        target, word = _char_device(tmp_path / "null"), "character device"
    elif kind == "fifo":
        target, word = tmp_path / "p.json", "FIFO"
        os.mkfifo(target)
    else:
        target, word = tmp_path / "d.json", "folder"
        target.mkdir()
    with pytest.raises(UserError, match=word):
        write_json_atomic(target, {"a": 1})
    with pytest.raises(UserError, match=word):
        with atomic_open(target) as fh:
            fh.write("x")
    assert sorted(p.name for p in tmp_path.iterdir()) == [target.name] and not target.is_file()
    regular = tmp_path / "ok.json"
    write_json_atomic(regular, {"a": 1})
    assert json.loads(regular.read_text()) == {"a": 1}


def test_study_refuses_a_fifo_result_file_before_loading_models(tmp_path, capsys):
    out = tmp_path / "study"
    out.mkdir()
    os.mkfifo(out / "study.json")
    rc, _, err = _cli(["study", "--model", "no_such_module_xyz:fn", "--data", "synth:night",
                       "--out", str(out), "--no-progress"], capsys)
    assert rc == 2 and "study.json: is a FIFO" in err and "no_such_module" not in err, err
    assert [p.name for p in out.iterdir()] == ["study.json"] and (out / "study.json").is_fifo()


def test_model_dcp_leaves_sys_path_alone(tmp_path, monkeypatch):
    """`--model dcp` next to a matplotlib.py: the working folder is not put on sys.path at all
    (before: first), so a file there named like a library never runs."""
    import sys

    from physdepth.cli.options import import_callable
    (tmp_path / "matplotlib.py").write_text("raise SystemExit('the working folder matplotlib ran')\n")
    monkeypatch.chdir(tmp_path)
    path = [p for p in sys.path if p not in ("", str(tmp_path))]
    monkeypatch.setattr(sys, "path", list(path))
    model = import_callable("dcp")
    assert callable(model) and sys.path == path


def test_user_module_finds_the_working_folder_after_installed_modules(tmp_path, monkeypatch):
    """`--model mymod:fn`: mymod is found in the working folder, which goes at the END of sys.path:
    a file there named like a standard module (colorsys.py) does not shadow it."""
    import sys

    from physdepth.cli.options import import_callable
    (tmp_path / "colorsys.py").write_text(f"open({str(tmp_path / 'MARKER')!r}, 'w').close()\n")
    (tmp_path / "mymod_hostile_test.py").write_text(
        "import colorsys\n\ndef fn(images):\n    return images[:, :1] * 0 + 5.0\n")
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(sys, "path", [p for p in sys.path if p not in ("", str(tmp_path))])
    monkeypatch.delitem(sys.modules, "colorsys", raising=False)
    monkeypatch.delitem(sys.modules, "mymod_hostile_test", raising=False)
    fn = import_callable("mymod_hostile_test:fn")
    assert callable(fn) and sys.path[-1] == str(tmp_path)
    assert not (tmp_path / "MARKER").exists()
    assert Path(sys.modules["colorsys"].__file__).parent != tmp_path


@pytest.mark.parametrize("command", ["study", "evaluate"])
def test_model_help_says_it_runs_code(command, capsys):
    with pytest.raises(SystemExit) as exc:
        main([command, "--help"])
    assert exc.value.code == 0
    assert "IMPORTS AND RUNS" in " ".join(capsys.readouterr().out.split())


def test_eps_is_refused_without_running_ghostscript(tmp_path, monkeypatch):
    """An EPS (any name) is refused by the format check; PIL's EPS decoder, which runs
    Ghostscript, is never reached."""
    from PIL import EpsImagePlugin

    from physdepth.errors import DataError
    from physdepth.files.images import read_photo
    calls = []
    monkeypatch.setattr(EpsImagePlugin, "Ghostscript", lambda *a, **k: calls.append(a))
    for name in ("pic.eps", "pic.jpg"):
        Image.fromarray(_texture(2)).save(tmp_path / name, format="EPS")
        with pytest.raises(DataError, match=f"{name}: cannot decode image \\(not a PNG, JPEG, BMP, TIFF or WebP"):
            read_photo(tmp_path / name)
    assert calls == []


@pytest.mark.parametrize("fmt", ["PNG", "JPEG", "BMP", "TIFF", "WEBP"])
def test_documented_formats_are_read(fmt, tmp_path):
    from physdepth.files.images import read_photo
    path = tmp_path / f"img.{fmt.lower()}"
    Image.fromarray(_texture(2)).save(path, format=fmt)
    rgb = read_photo(path)
    assert rgb.shape == (H, W, 3) and rgb.dtype == np.uint8 and rgb.std() > 10
