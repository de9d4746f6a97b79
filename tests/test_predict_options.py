"""`physdepth predict` options and `physdepth.load` inference options: depth video out, d_R maps,
device / precision / batch size, camera images of real sizes and orientations, `--out` refusals,
and the inference ↔ export import graph.

Models are tiny and untrained (random weights, 64×96 input), so these tests check plumbing,
shapes and numerics, not depth quality."""
from __future__ import annotations

import contextlib
import io
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image, ImageOps

from physdepth.models.checkpoint import save_weights
from physdepth.cli import main
from physdepth.config import Config
from physdepth.errors import UserError
from physdepth.runtime.pytorch import Predictor
from physdepth.runtime.load import load
from physdepth.models.physdepth import PhysDepth, model_config
from physdepth.files.images import read_photo

H, W = 64, 96
ROOT = Path(__file__).resolve().parents[1]


pytestmark = pytest.mark.usefixtures("one_thread")   # tests/conftest.py


def _save_run(path: Path, use_ppm: bool = True) -> Path:
    torch.manual_seed(0)
    cfg = Config()
    cfg.model = model_config("tiny", use_ppm=use_ppm)
    cfg.data.height, cfg.data.width = H, W
    save_weights(PhysDepth(cfg.model).eval(), cfg, path / "model.safetensors")
    return path


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory) -> Path:
    return _save_run(tmp_path_factory.mktemp("ckpt") / "run")


@pytest.fixture(scope="module")
def run_no_ppm(tmp_path_factory) -> Path:
    return _save_run(tmp_path_factory.mktemp("ckpt") / "noppm", use_ppm=False)


def _cli(*argv: str) -> tuple[int, str, str]:
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = main(list(argv))
    return code, out.getvalue(), err.getvalue()


def _assert_refused(code: int, err: str, *words: str) -> None:
    assert code == 2, err
    lines = [ln for ln in err.strip().splitlines() if ln.startswith("physdepth predict: error:")]
    assert len(lines) == 1, err
    assert "Traceback" not in err
    for w in words:
        assert w in lines[0], lines[0]


def _street(h: int, w: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    y = np.linspace(0, 1, h)[:, None, None]
    img = 0.2 + 0.6 * y * np.ones((h, w, 3)) + 0.1 * rng.random((h, w, 3))
    return (np.clip(img, 0, 1) * 255).astype(np.uint8)


def _write_clip(path: Path, frames: int, h: int = 48, w: int = 80, fps: float = 10.0) -> Path:
    import cv2
    vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, (w, h))
    for i in range(frames):
        vw.write(np.roll(_street(h, w, i), 3 * i, axis=1))
    vw.release()
    return path


def _count_frames(path: Path) -> tuple[int, int, int]:
    import cv2
    cap = cv2.VideoCapture(str(path))
    n, shape = 0, (0, 0)
    while True:
        ok, frame = cap.read()
        if not ok:
            break
        n, shape = n + 1, frame.shape[:2]
    cap.release()
    return n, *shape


# ----------------------------------------------------------------------------- the runtimes
def test_every_runtime_is_a_predictor_behind_physdepth_load():
    """The import graph itself (no circle, nothing importing up the floors) is
    tests/test_architecture.py's; here: one `load`, one base class, the names physdepth exports."""
    import physdepth
    import physdepth.runtime.load as load_mod
    import physdepth.runtime.onnxruntime as onnxruntime
    import physdepth.runtime.pytorch as pytorch
    from physdepth.runtime.base import PredictorBase
    assert issubclass(onnxruntime.OnnxPredictor, PredictorBase)
    assert issubclass(pytorch.Predictor, PredictorBase)
    assert physdepth.load is load_mod.load and physdepth.OnnxPredictor is onnxruntime.OnnxPredictor
    assert physdepth.Predictor is pytorch.Predictor


# ----------------------------------------------------------------------------- --out
def test_out_that_is_a_file_is_refused(run_dir, tmp_path):
    img = tmp_path / "a.png"
    Image.fromarray(_street(40, 60)).save(img)
    target = tmp_path / "taken.txt"
    target.write_text("keep me")
    code, _, err = _cli("predict", "--checkpoint", str(run_dir), str(img), "--out", str(target))
    _assert_refused(code, err, str(target), "existing file")
    assert target.read_text() == "keep me"
    code, _, err = _cli("predict", "--checkpoint", str(run_dir), str(img), "--out", str(target / "sub"))
    _assert_refused(code, err, "--out")


# ----------------------------------------------------------------------------- video
def test_video_writes_one_mp4_with_the_input_frame_count(run_dir, tmp_path):
    clip = _write_clip(tmp_path / "clip.mp4", 12)
    code, stdout, err = _cli("predict", "--checkpoint", str(run_dir), str(clip), "--out",
                             str(tmp_path / "out"), "--batch-size", "4", "--device", "cpu")
    assert code == 0, err
    n, h, w = _count_frames(tmp_path / "out" / "clip_depth.mp4")
    assert (n, h, w) == (12, 48, 160)                   # RGB | depth side by side
    assert len(list((tmp_path / "out" / "clip").glob("*_depth.npy"))) == 12   # per-frame files too
    assert "clip_depth.mp4 (12 frames" in stdout
    code, _, err = _cli("predict", "--checkpoint", str(run_dir), str(clip), "--out",
                        str(tmp_path / "every"), "--every", "5", "--video-out", "depth")
    assert code == 0, err
    assert _count_frames(tmp_path / "every" / "clip_depth.mp4") == (3, 48, 80)   # frames 0, 5, 10
    assert not list((tmp_path / "every").glob(".*tmp*"))                     # no temp files left


def test_video_out_none_writes_no_mp4(run_dir, tmp_path):
    clip = _write_clip(tmp_path / "c.mp4", 3)
    code, _, err = _cli("predict", "--checkpoint", str(run_dir), str(clip), "--out", str(tmp_path / "o"),
                        "--video-out", "none")
    assert code == 0, err
    assert not list((tmp_path / "o").glob("*.mp4"))


# ----------------------------------------------------------------------------- d_R
def test_save_physics_writes_d_r(run_dir, tmp_path):
    img = tmp_path / "a.png"
    Image.fromarray(_street(50, 70)).save(img)
    code, _, err = _cli("predict", "--checkpoint", str(run_dir), str(img), "--out", str(tmp_path / "o"),
                        "--save-physics")
    assert code == 0, err
    d_r = np.load(tmp_path / "o" / "a_dR.npy")
    assert d_r.shape == (50, 70) and d_r.dtype == np.float32 and np.isfinite(d_r).all()
    assert np.asarray(Image.open(tmp_path / "o" / "a_dR.png")).shape == (50, 70, 3)
    predictor = load(run_dir)
    expected = predictor.physics_predictor().predict(read_photo(img))
    np.testing.assert_allclose(d_r, expected, rtol=1e-5, atol=1e-5)


def test_save_physics_without_ppm_is_refused(run_no_ppm, tmp_path):
    img = tmp_path / "a.png"
    Image.fromarray(_street(40, 60)).save(img)
    code, _, err = _cli("predict", "--checkpoint", str(run_no_ppm), str(img), "--out", str(tmp_path / "o"),
                        "--save-physics")
    _assert_refused(code, err, "Physical Prior Module")
    assert not (tmp_path / "o").exists()


def test_physics_predictor_interface(run_dir, run_no_ppm):
    predictor = load(run_dir)
    phys = predictor.physics_predictor()
    assert phys.name == f"{predictor.name} d_R" and phys.metric is True
    assert phys.input_size == predictor.input_size == (H, W)
    images = torch.rand(2, 3, 50, 77)
    d_r = phys(images)
    assert d_r.shape == (2, 1, 50, 77) and d_r.dtype == torch.float32
    assert torch.isfinite(d_r).all() and (d_r > 0).all()
    with torch.inference_mode():   # the same map as the model's own d_R, resized like depth
        raw = predictor.model(torch.nn.functional.interpolate(
            images, size=(H, W), mode="bilinear", align_corners=False, antialias=True)).d_r
    ref = torch.nn.functional.interpolate(raw, size=(50, 77), mode="bilinear", align_corners=False)
    torch.testing.assert_close(d_r, ref)
    assert phys.predict(np.zeros((30, 40, 3), np.uint8)).shape == (30, 40)
    with pytest.raises(UserError, match="Physical Prior Module"):
        load(run_no_ppm).physics_predictor()


# ----------------------------------------------------------------------------- device / precision / batch
# Measured on this model (untrained tiny, random 64×96 images, CPU autocast, 3 seeds): relative
# depth error against fp32, bf16 median 1.37–1.42 % (max 2.76 %), fp16 median 0.083 % (max
# 0.284 %); the bounds leave a 2x margin or more.
BOUNDS = {"bf16": (0.03, 0.10), "fp16": (0.005, 0.02)}   # (median, max) relative error


@pytest.mark.parametrize("precision", ["bf16", "fp16"])
def test_precision_parity_against_fp32(run_dir, precision):
    images = torch.rand(1, 3, H, W, generator=torch.Generator().manual_seed(3))
    ref = load(run_dir)(images)
    got = load(run_dir, precision=precision)(images)
    assert got.dtype == torch.float32 and got.shape == ref.shape
    rel = ((got - ref).abs() / ref).flatten()
    median_bound, max_bound = BOUNDS[precision]
    assert float(rel.median()) <= median_bound, float(rel.median())
    assert float(rel.max()) <= max_bound, float(rel.max())


def test_device_and_precision_values(run_dir, tmp_path):
    assert load(run_dir, device="auto").device == ("cuda" if torch.cuda.is_available() else "cpu")
    with pytest.raises(UserError, match="precision"):
        load(run_dir, precision="int8")
    with pytest.raises(UserError, match="device"):
        load(run_dir, device="tpu")
    if torch.cuda.is_available():
        pytest.skip("a CUDA GPU is present: the no-GPU refusal cannot be checked here")
    with pytest.raises(UserError, match="no CUDA GPU"):
        load(run_dir, device="cuda")
    img = tmp_path / "a.png"
    Image.fromarray(_street(40, 60)).save(img)
    code, _, err = _cli("predict", "--checkpoint", str(run_dir), str(img), "--out", str(tmp_path / "o"),
                        "--device", "cuda")
    _assert_refused(code, err, "no CUDA GPU")
    assert not (tmp_path / "o").exists()


def test_batch_size_gives_the_same_depth(run_dir, tmp_path):
    folder = tmp_path / "imgs"
    folder.mkdir()
    for i in range(5):
        Image.fromarray(_street(40, 60, i)).save(folder / f"{i}.png")
    Image.fromarray(_street(30, 50, 9)).save(folder / "5_other_size.png")
    outs = {}
    for bs in ("1", "3"):
        code, _, err = _cli("predict", "--checkpoint", str(run_dir), str(folder), "--out",
                            str(tmp_path / bs), "--batch-size", bs)
        assert code == 0, err
        outs[bs] = {p.name: np.load(p) for p in (tmp_path / bs / "imgs").glob("*_depth.npy")}
    assert len(outs["1"]) == 6 and outs["1"].keys() == outs["3"].keys()
    for name in outs["1"]:
        np.testing.assert_allclose(outs["1"][name], outs["3"][name], rtol=1e-4, atol=1e-4)
    code, _, err = _cli("predict", "--checkpoint", str(run_dir), str(folder), "--out", str(tmp_path / "x"),
                        "--batch-size", "0")
    _assert_refused(code, err, "--batch-size")


# ----------------------------------------------------------------------------- camera images
def test_camera_images_of_real_sizes_and_formats(run_dir, tmp_path):
    cases = {}
    for name, (w, h) in {"kitti": (1242, 375), "vga4x": (1280, 960), "hd": (1600, 900),
                         "portrait": (720, 1280)}.items():
        Image.fromarray(_street(h, w)).save(tmp_path / f"{name}.jpg", quality=85)
        cases[name] = (h, w)
    Image.fromarray(_street(300, 400)[..., 0]).convert("L").save(tmp_path / "gray.png")
    cases["gray"] = (300, 400)
    sixteen = (np.linspace(0, 65535, 320 * 240).reshape(240, 320)).astype(np.uint16)
    Image.fromarray(sixteen).save(tmp_path / "sixteen.png")
    cases["sixteen"] = (240, 320)
    # A phone photo stored landscape (400×300) with EXIF "rotate 90° clockwise to view": portrait.
    exif = Image.Exif()
    exif[0x0112] = 6
    Image.fromarray(_street(300, 400)).save(tmp_path / "phone.jpg", exif=exif)
    cases["phone"] = (400, 300)
    code, _, err = _cli("predict", "--checkpoint", str(run_dir), *(str(p) for p in sorted(tmp_path.glob("*.*"))),
                        "--out", str(tmp_path / "out"))
    assert code == 0, err
    for name, shape in cases.items():
        depth = np.load(tmp_path / "out" / f"{name}_depth.npy")
        assert depth.shape == shape, name
        assert np.isfinite(depth).all() and (depth > 0).all(), name
        assert np.asarray(Image.open(tmp_path / "out" / f"{name}_depth16.png")).shape == shape


@pytest.mark.parametrize("orientation", range(1, 9))
def test_exif_orientation_matches_pil(tmp_path, orientation):
    rgb = (np.random.default_rng(orientation).random((12, 20, 3)) * 255).astype(np.uint8)
    exif = Image.Exif()
    exif[0x0112] = orientation
    path = tmp_path / "o.png"        # PNG keeps pixels exact (JPEG would blur the comparison)
    Image.fromarray(rgb).save(path, exif=exif)
    with Image.open(path) as img:
        expected = np.asarray(ImageOps.exif_transpose(img).convert("RGB"))
    np.testing.assert_array_equal(read_photo(path), expected)
