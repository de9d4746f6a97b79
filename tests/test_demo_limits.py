"""The demo's limits without a server: upload type and size checks before any decoder, session
folders (per panel, on unload, by age, hostile session ids), every video frame's size, path-free
messages, the ASGI upload guard (on a stand-in app) and the command's new flags.

No gradio import here (fast); tests/test_demo_load.py drives the same limits through the real
server."""
from __future__ import annotations

import asyncio
import contextlib
import io
import json
import os
import time
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from physdepth.cli import main
from physdepth.demo import core
from physdepth.demo.guard import UploadGuard
from physdepth.errors import UserError

PNG = b"\x89PNG\r\n\x1a\n"


def _png(path: Path, h: int = 12, w: int = 16) -> Path:
    Image.fromarray(np.full((h, w, 3), 120, np.uint8)).save(path)
    return path


def _clip(path: Path, frames: int = 4, h: int = 48, w: int = 64) -> Path:
    import cv2
    vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10, (w, h))
    for i in range(frames):
        vw.write(np.full((h, w, 3), 40 * i, np.uint8))
    vw.release()
    return path


# --------------------------------------------------------------------------- type and size
def test_uploads_are_judged_by_name_and_content_before_any_decoder(tmp_path, monkeypatch):
    import physdepth.files.images as images

    def no_decoder(*_a, **_k):
        raise AssertionError("a refused upload reached the image decoder")
    monkeypatch.setattr(images, "read_photo", no_decoder)
    cases = {
        "page.html": (b"<html><script>alert(1)</script></html>", "by its name"),
        "logo.svg": (b"<svg xmlns='http://www.w3.org/2000/svg'/>", "by its name"),
        "fake.png": (b"<html>not a png</html>", "cannot decode image"),
        "clip.png": (b"\x00\x00\x00\x18ftypmp42" + b"\0" * 32, "this is a video"),
        "empty.jpg": (b"", "empty"),
    }
    for name, (data, expected) in cases.items():
        (tmp_path / name).write_bytes(data)
        with pytest.raises(UserError) as exc:
            core.load_upload(tmp_path / name)
        msg = str(exc.value)
        assert expected in msg and msg.startswith(name) and str(tmp_path) not in msg and "\n" not in msg, msg
        assert core.upload_refusal(tmp_path / name) is not None
    (tmp_path / "big.png").write_bytes(PNG + b"\0" * 2000)
    assert core.upload_refusal(tmp_path / "big.png", image_bytes=1000) == \
        "big.png: file is 2008 bytes, above the demo's 1000 bytes limit for images"
    (tmp_path / "shot.mp4").write_bytes(PNG + b"\0" * 40)          # an image named as a video
    assert "this is an image" in core.upload_refusal(tmp_path / "shot.mp4")


def test_the_demo_formats_pass_the_check(tmp_path):
    for ext in ("png", "jpeg", "bmp", "tiff", "webp"):
        Image.fromarray(np.full((8, 8, 3), 9, np.uint8)).save(tmp_path / f"a.{ext}")
        assert core.sniff(tmp_path / f"a.{ext}") == "image"
        assert core.upload_refusal(tmp_path / f"a.{ext}") is None, ext
    (tmp_path / "photo.JPG").write_bytes((tmp_path / "a.jpeg").read_bytes())   # case of the suffix
    assert core.upload_refusal(tmp_path / "photo.JPG") is None
    assert core.sniff(_clip(tmp_path / "c.avi")) == "video" and core.upload_refusal(tmp_path / "c.avi") is None
    for name, head in {"m.mp4": b"\x00\x00\x00\x20ftypisom", "k.mkv": b"\x1a\x45\xdf\xa3\x01",
                       "q.mov": b"\x00\x00\x00\x08wide"}.items():
        (tmp_path / name).write_bytes(head + b"\0" * 64)
        assert core.upload_refusal(tmp_path / name) is None, name
    assert core.load_upload(_png(tmp_path / "ok.png")).rgb.shape == (12, 16, 3)


# --------------------------------------------------------------------------- video frames
class _CountingModel:
    """A predictor stand-in: depth = 5 m everywhere; counts the frames it saw."""
    def __init__(self):
        self.calls = 0

    def predict(self, rgb):
        self.calls += 1
        return np.full(rgb.shape[:2], 5.0, np.float32)


def test_every_video_frame_is_held_to_the_limit_not_only_the_first(tmp_path, monkeypatch):
    import physdepth.files.video as video
    clip = _clip(tmp_path / "walk.avi", frames=6)
    real = video.iter_video

    def resolution_change(path, every=1):   # frame 3 comes out twice as large (a resized stream)
        for i, rgb in real(path, every):
            yield i, (np.repeat(np.repeat(rgb, 2, 0), 2, 1) if i == 3 else rgb)
    monkeypatch.setattr(video, "iter_video", resolution_change)
    model = core.DemoModel(_CountingModel(), "stand-in")
    out = tmp_path / "out"
    with pytest.raises(UserError) as exc:
        core.depth_video(clip, model, out, max_pixels=64 * 48)
    msg = str(exc.value)
    assert msg.startswith("walk.avi: frame 3 is 128x96") and str(tmp_path) not in msg, msg
    assert model.predictor.calls == 3                               # refused before the model saw it
    assert not list(out.glob("*.mp4"))                              # no half-written video left
    monkeypatch.setattr(video, "iter_video", real)
    with pytest.raises(UserError, match="walk.avi: 64x48 frames are above"):   # the first frame (probe)
        core.depth_video(clip, model, out, max_pixels=64 * 47)
    _, raw, n = core.depth_video(clip, model, out, max_pixels=64 * 48)
    assert n == 6 and raw.is_file()
    (tmp_path / "notes.txt").write_text("hello")
    with pytest.raises(UserError, match="notes.txt: not a MP4"):
        core.depth_video(tmp_path / "notes.txt", model, out)


# --------------------------------------------------------------------------- sessions
def test_session_folders_per_panel_on_unload_and_by_age(tmp_path):
    s = core.SessionFolders(tmp_path / "sessions", max_age_s=60)
    a1 = s.new("alice", "image")
    (a1 / "d.npy").write_bytes(b"x" * 100)
    v = s.new("alice", "video")
    a2 = s.new("alice", "image")           # a new photo replaces the previous photo's downloads
    assert not a1.exists() and a2.is_dir() and v.is_dir()
    b = s.new("bob", "image")
    (b / "d.npy").write_bytes(b"y" * 50)
    assert s.usage_bytes() == 50
    assert s.remove("alice") and not (tmp_path / "sessions" / "alice").exists() and b.is_dir()
    # Unloaded while a request runs: removed when it ends, not under its feet.
    with s.request("bob"):
        assert not s.remove("bob") and b.is_dir()
    assert not (tmp_path / "sessions" / "bob").exists()
    # By age: stale folders go, fresh ones and busy ones stay.
    old, fresh, busy = (s.new(n, "image").parent for n in ("old", "fresh", "busy"))
    past = time.time() - 3600
    for folder in (old, busy):
        os.utime(folder, (past, past))
    (tmp_path / "sessions" / "stray.tmp").write_bytes(b"z")
    os.utime(tmp_path / "sessions" / "stray.tmp", (past, past))
    with s.request("busy"):
        removed = s.sweep()
    assert sorted(removed) == ["old", "stray.tmp"] and fresh.is_dir() and busy.is_dir()
    assert sorted(s.sweep(now=time.time() + 120)) == ["busy", "fresh"]
    assert s.usage_bytes() == 0 and core.SessionFolders(tmp_path / "missing").sweep() == []


def test_sweep_removes_gradios_old_empty_temp_files_only(tmp_path):
    g = tmp_path / "gradio"
    g.mkdir()
    past = time.time() - 3600
    for name, data, old in (("tmpold", b"", True), ("tmpnew", b"", False), ("tmpfull", b"data", True),
                            ("keep.png", b"", True)):
        (g / name).write_bytes(data)
        if old:
            os.utime(g / name, (past, past))
    s = core.SessionFolders(g / "physdepth-sessions", max_age_s=60, gradio_dir=g)
    assert s.sweep() == ["tmpold"]
    assert sorted(p.name for p in g.iterdir()) == ["keep.png", "tmpfull", "tmpnew"]


def test_hostile_session_ids_stay_inside_the_root(tmp_path):
    root = tmp_path / "sessions"
    s = core.SessionFolders(root)
    for sid in ("../../escape", "a/b", "/etc", "x" * 500, "", None, "ok-id_1"):
        folder = s.new(sid, "image")
        assert folder.resolve().parent.parent == root.resolve(), (sid, folder)
    assert not (tmp_path / "escape").exists() and (root / "ok-id_1").is_dir()
    other = root / "other-process"
    other.mkdir()
    s.close()                               # removes only what this process made
    assert [p.name for p in root.iterdir()] == ["other-process"]
    with pytest.raises(UserError, match="positive"):
        core.SessionFolders(root, max_age_s=0)


def test_messages_name_files_not_server_folders():
    assert core.scrub_paths("/srv/demo/tmp/gradio/abc/photo.png: cannot decode image") == \
        "photo.png: cannot decode image"
    assert core.scrub_paths(r"C:\Users\me\clip.mp4: frame 2") == "clip.mp4: frame 2"
    kept = "β 2.0: must be between 0 and 1 /m; AbsRel 0.001–80 m; fx,fy,cx,cy; a/b"
    assert core.scrub_paths(kept) == kept


# --------------------------------------------------------------------------- the ASGI guard
class _StandIn:
    """An ASGI app standing in for gradio: /upload stores `files` under upload_dir and answers
    their paths as JSON; anything else answers 200 "served"."""
    def __init__(self, upload_dir: Path, files: dict[str, bytes]):
        self.upload_dir, self.files, self.calls = upload_dir, files, 0

    async def __call__(self, scope, receive, send):
        self.calls += 1
        body = b"served"
        if scope["path"].endswith("/upload"):
            paths = []
            for name, data in self.files.items():
                d = self.upload_dir / f"sha{len(paths)}"
                d.mkdir(parents=True, exist_ok=True)
                (d / name).write_bytes(data)
                paths.append(str(d / name))
            body = json.dumps(paths).encode()
        await send({"type": "http.response.start", "status": 200, "headers": []})
        await send({"type": "http.response.body", "body": body})


def _call(app, method: str, path: str, headers: dict[str, str] | None = None) -> tuple[int, str]:
    sent = []

    async def receive():
        return {"type": "http.request", "body": b"", "more_body": False}

    async def send(message):
        sent.append(message)
    scope = {"type": "http", "method": method, "path": path,
             "headers": [(k.lower().encode(), v.encode()) for k, v in (headers or {}).items()]}
    asyncio.run(app(scope, receive, send))
    status = next(m["status"] for m in sent if m["type"] == "http.response.start")
    return status, b"".join(m.get("body", b"") for m in sent if m["type"] == "http.response.body").decode()


def test_guard_refuses_bad_uploads_before_the_client_learns_their_path(tmp_path):
    up, sessions = tmp_path / "gradio", tmp_path / "gradio" / "physdepth-sessions"
    forgotten = []

    def guard(files):
        inner = _StandIn(up, files)
        return inner, UploadGuard(inner, up, sessions, image_bytes=1000, video_bytes=5000, forget=forgotten.append)
    inner, g = guard({"x.html": b"<script>alert(1)</script>"})
    assert _call(g, "POST", "/gradio_api/upload")[0] == 411 and inner.calls == 0        # no length: not read
    status, text = _call(g, "POST", "/gradio_api/upload", {"Content-Length": str(10**9)})
    assert status == 413 and "limit" in text and inner.calls == 0                        # too long: not read
    status, text = _call(g, "POST", "/gradio_api/upload", {"Content-Length": "200"})
    assert status == 415 and text.startswith("x.html: not a PNG") and str(tmp_path) not in text
    assert not (up / "sha0").exists() and forgotten == [str(up / "sha0" / "x.html")]  # deleted, forgotten
    inner, g = guard({"big.png": PNG + b"\0" * 2000})
    assert _call(g, "POST", "/gradio_api/upload", {"Content-Length": "2100"})[0] == 413
    assert not (up / "sha0").exists()
    inner, g = guard({"ok.png": PNG + b"\0" * 10})
    status, text = _call(g, "POST", "/gradio_api/upload", {"Content-Length": "100"})
    assert status == 200 and json.loads(text) == [str(up / "sha0" / "ok.png")]
    (up / "sha0" / "ok.png").unlink()
    inner, g = guard({"a.png": PNG + b"\0" * 10, "b.png": PNG + b"\0" * 10})     # one file per request
    status, text = _call(g, "POST", "/gradio_api/upload", {"Content-Length": "100"})
    assert status == 415 and "2 files" in text and not list(up.glob("sha*"))


def test_guard_serves_only_media_and_the_demo_outputs_from_the_upload_folder(tmp_path):
    up, sessions = tmp_path / "gradio", tmp_path / "gradio" / "physdepth-sessions"
    (up / "h1").mkdir(parents=True)
    (up / "h1" / "x.html").write_bytes(b"<script>alert(1)</script>")
    (up / "h1" / "y.png").write_bytes(b"<script>alert(1)</script>")      # a lying name
    _png(up / "h1" / "ok.png")
    (sessions / "s1" / "image-1").mkdir(parents=True)
    (sessions / "s1" / "image-1" / "d.npy").write_bytes(b"\x93NUMPY")
    (tmp_path / "elsewhere.html").write_text("<p>")
    inner = _StandIn(up, {})
    g = UploadGuard(inner, up, sessions)
    for name in ("h1/x.html", "h1/y.png"):
        status, text = _call(g, "GET", f"/gradio_api/file={up / name}")
        assert status == 403 and "not served" in text, name
    assert _call(g, "GET", f"/gradio_api/file/{up / 'h1' / 'x.html'}")[0] == 403      # the old route too
    assert inner.calls == 0
    for path in (up / "h1" / "ok.png", sessions / "s1" / "image-1" / "d.npy", tmp_path / "elsewhere.html"):
        assert _call(g, "GET", f"/gradio_api/file={path}") == (200, "served"), path   # gradio's rules decide
    assert _call(g, "GET", f"/gradio_api/file={up / 'h1' / '..' / 'h1' / 'x.html'}")[0] == 403


# --------------------------------------------------------------------------- the command
@pytest.mark.parametrize("args, expected", [
    (["--max-queue", "0"], "--max-queue 0: must be at least 1"),
    (["--session-minutes", "nan"], "--session-minutes nan: must be a positive number"),
    (["--session-minutes", "-5"], "--session-minutes -5.0: must be a positive number"),
])
def test_demo_command_refuses_bad_limits(args, expected):
    err = io.StringIO()
    with contextlib.redirect_stderr(err):
        code = main(["demo", *args])
    assert code == 2 and expected in err.getvalue() and err.getvalue().count("\n") == 1
