"""The demo's work without a browser (physdepth.demo.core) and the `physdepth demo` command's
refusals. Runs without gradio: only the command's own missing-gradio message needs none."""
from __future__ import annotations

import contextlib
import io
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

from physdepth.cli import main
from physdepth.demo import core
from physdepth.errors import UserError


@pytest.fixture(scope="module")
def model():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield core.untrained_model(64, 96)
    torch.set_num_threads(threads)


def _photo(h: int = 60, w: int = 90) -> np.ndarray:
    y = np.linspace(0, 1, h)[:, None, None]
    return (np.clip(0.2 + 0.6 * y * np.ones((h, w, 3)), 0, 1) * 255).astype(np.uint8)


def test_samples_have_ground_truth_and_fog_follows_the_study(model):
    s = core.sample("fog", (48, 144))
    assert s.rgb.shape == (48, 144, 3) and s.rgb.dtype == np.uint8 and s.has_gt
    assert s.depth.shape == (48, 144) and (s.depth > 0).any()
    assert np.array_equal(core.fog(s.rgb, s.depth, 0.0, (0.1, 0.1, 0.1)), s.rgb)
    far = core.fog(s.rgb, np.full((48, 144), 1e4, np.float32), 0.05, (0.5, 0.2, 0.8))
    assert np.abs(far.astype(int) - [128, 51, 204]).max() <= 1        # all airlight far away
    with pytest.raises(UserError, match="unknown sample"):
        core.sample("snow")


def test_analyse_gives_depth_physics_and_downloads(model, tmp_path):
    src = core.Source(_photo(), None, "upload street.png")
    [r] = core.analyse(src, [model], tmp_path)
    assert r.depth.shape == (60, 90) and r.depth_image.ndim == 3 and r.physics_image is not None
    names = sorted(Path(f).name for f in r.files)
    assert any(n.endswith("_depth.npy") for n in names) and any(n.endswith("_depth16.png") for n in names)
    assert any(n.endswith(".ply") for n in names)
    npy = next(Path(f) for f in r.files if f.endswith(".npy"))
    np.testing.assert_allclose(np.load(npy), r.depth)


def test_fog_lab_scores_against_ground_truth_or_own_clear_air_depth(model):
    s = core.sample("night", (48, 144))
    curves: dict = {}
    a = core.fog_lab(s, 0.0, "#1a1a1a", [model], curves)
    b = core.fog_lab(s, 0.04, "#1a1a1a", [model], curves)
    assert "ground truth" in a.readout and "β = 0.040" in b.readout
    assert set(curves[model.label]) == {0.0, 0.04}
    assert a.fogged.shape == s.rgb.shape and not np.array_equal(a.fogged, b.fogged)
    up = core.Source(_photo(), None, "upload p.png")
    c = core.fog_lab(up, 0.0, "#1a1a1a", [model])
    assert c.errors[model.label] == pytest.approx(0.0, abs=1e-6)   # clear air: identical to itself
    assert "self-consistency" in c.note and "own clear-air depth" in c.note


def test_bad_uploads_are_one_line_messages(tmp_path):
    cases = {"empty.png": b"", "text.jpg": b"hello, not an image", "broken.png": b"\x89PNG\r\n\x1a\n" + b"\0" * 64}
    for name, data in cases.items():
        (tmp_path / name).write_bytes(data)
        with pytest.raises(UserError) as exc:
            core.load_upload(tmp_path / name)
        msg = str(exc.value)
        assert name in msg and "\n" not in msg and str(tmp_path) not in msg
    Image.fromarray(_photo()).save(tmp_path / "ok.png")
    with pytest.raises(UserError, match="limit"):
        core.load_upload(tmp_path / "ok.png", max_bytes=10)
    with pytest.raises(UserError, match="no file"):
        core.load_upload(None)
    assert core.load_upload(tmp_path / "ok.png").rgb.shape == (60, 90, 3)


def test_depth_video_streams_side_by_side(model, tmp_path):
    import cv2
    clip = tmp_path / "clip.avi"
    vw = cv2.VideoWriter(str(clip), cv2.VideoWriter_fourcc(*"MJPG"), 10, (64, 48))
    for i in range(7):
        vw.write(np.roll(_photo(48, 64), i, axis=1))
    vw.release()
    seen = []
    playable, raw, n = core.depth_video(clip, model, tmp_path / "out", max_frames=5,
                                        progress=lambda f, text: seen.append(f))
    assert n == 5 and seen[-1] == 1.0 and len(seen) == 5
    for path in {playable, raw}:
        cap = cv2.VideoCapture(str(path))
        frames = 0
        while cap.read()[0]:
            frames += 1
        assert frames == 5 and int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)) == 128
        cap.release()
    (tmp_path / "bad.mp4").write_bytes(b"not a video")
    with pytest.raises(UserError, match="bad.mp4: cannot decode video"):
        core.depth_video(tmp_path / "bad.mp4", model, tmp_path / "out")


def test_models_default_and_limits(tmp_path):
    models, notice = core.resolve_models([], default_run=tmp_path / "missing")
    assert len(models) == 1 and not models[0].untrained
    assert models[0].label.startswith("physdepth-lite-synth (metric depth)")
    assert "shipped model" in notice and "synthetic world" in notice and "physdepth train" in notice
    with pytest.raises(UserError, match="at most two"):
        core.resolve_models(["a", "b", "c"])
    assert core.parse_colour("#ff8000") == (1.0, 128 / 255, 0.0)
    assert core.parse_colour("rgba(255, 0, 0, 1)") == (1.0, 0.0, 0.0)


def test_demo_command_without_gradio_names_the_extra(monkeypatch):
    import importlib.util
    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "gradio" else real(name, *a))
    err = io.StringIO()
    with contextlib.redirect_stderr(err):
        code = main(["demo"])
    assert code == 2
    line = err.getvalue().strip()
    assert line.startswith("physdepth demo: error:") and '".[demo]"' in line and "\n" not in line
