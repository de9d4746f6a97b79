"""The demo under concurrent clients, through the real server (`physdepth.demo.app.launch` on a
free 127.0.0.1 port, gradio_client as the clients, the untrained tiny model, tiny images).

The image lane is held shut while the clients arrive, so the outcome does not depend on the
machine's speed: one photo runs, `max_queue` wait, every other one is refused as busy; the
video, in its own lane, finishes meanwhile. Then: every request has an answer or a clear
refusal, no error text names a server folder, an .html upload is refused and never served, and
once the clients close (gradio's unload) no session folder is left. bench/demo_load.py is the
20-client version with latency and memory figures."""
from __future__ import annotations

import logging
import os
import socket
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image



@pytest.fixture(scope="module", autouse=True)
def _gradio():
    """gradio is imported when this module's tests run, not when it is collected: every xdist
    worker collects every module, and importing gradio alone takes ~9 s of CPU."""
    pytest.importorskip("gradio", reason="gradio not installed (pip install -e '.[demo]')")
    pytest.importorskip("gradio_client", reason="gradio_client not installed (comes with gradio)")
    global demo_app
    from physdepth.demo import app
    demo_app = app


demo_app = None   # physdepth.demo.app (it imports gradio), set by _gradio



from physdepth.demo import core  # noqa: E402
from physdepth.errors import UserError  # noqa: E402

MAX_QUEUE = 2
PHOTO_CLIENTS = 6
TIMEOUT = 60


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _wait(cond, timeout: float = 15.0, step: float = 0.05) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if cond():
            return True
        time.sleep(step)
    return cond()


def test_unexpected_errors_are_logged_not_shown(caplog):
    with caplog.at_level(logging.ERROR, logger="physdepth.demo.app"):
        msg = demo_app._message(RuntimeError("/srv/secret/model.ckpt: boom at 0x7f"))
    assert "RuntimeError" in msg and "/srv" not in msg and "boom" not in msg and "\n" not in msg
    ref = msg.split("reference ")[1].split()[0]
    [record] = [r for r in caplog.records if ref in r.getMessage()]
    assert record.exc_info and "boom" in str(record.exc_info[1])     # the full story stays server-side
    assert demo_app._message(UserError("/tmp/gradio/ab12/x.png: cannot decode image")) == \
        "⚠️ **Error:** x.png: cannot decode image"


@pytest.fixture()
def server(tmp_path, monkeypatch):
    gradio_dir = tmp_path / "gradio"
    monkeypatch.setenv("GRADIO_TEMP_DIR", str(gradio_dir))        # uploads and outputs under tmp_path
    monkeypatch.setenv("GRADIO_HEARTBEAT_INTERVAL", "0.3")        # a closed client unloads at once
    stale = gradio_dir / "physdepth-sessions" / "left-by-a-crash"
    stale.mkdir(parents=True)
    (stale / "d.npy").write_bytes(b"x" * 1000)
    past = time.time() - 7200
    os.utime(stale, (past, past))
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    port = _free_port()
    demo = demo_app.launch([core.untrained_model(64, 96)], "", "127.0.0.1", port, block=False,
                           max_queue=MAX_QUEUE, session_minutes=60, max_video_frames=4, sample_size=(24, 64))
    assert not stale.exists()                                     # swept at launch
    try:
        yield demo, f"http://127.0.0.1:{port}/", gradio_dir, tmp_path
    finally:
        demo.close()
        torch.set_num_threads(threads)


def test_concurrent_clients_are_answered_or_refused_and_leave_nothing(server, monkeypatch):
    import httpx  # a gradio dependency
    from gradio_client import Client, handle_file
    from gradio_client.utils import QueueError
    demo, url, gradio_dir, tmp = server
    sessions: core.SessionFolders = demo.physdepth_sessions
    gate, entered = threading.Event(), threading.Event()
    real_analyse = core.analyse

    def held_analyse(*args, **kwargs):   # the image lane stays busy until the test opens it
        entered.set()
        assert gate.wait(TIMEOUT)
        return real_analyse(*args, **kwargs)
    monkeypatch.setattr(core, "analyse", held_analyse)

    import cv2
    clip = tmp / "clip.avi"
    vw = cv2.VideoWriter(str(clip), cv2.VideoWriter_fourcc(*"MJPG"), 10, (32, 24))
    for i in range(6):
        vw.write(np.full((24, 32, 3), 30 * i, np.uint8))
    vw.release()
    photos = []
    for i in range(PHOTO_CLIENTS):
        photos.append(tmp / f"photo{i}.png")
        Image.fromarray(np.full((24, 32, 3), 20 + 30 * i, np.uint8)).save(photos[-1])

    # ssl_verify=False: plain http here, and it spares httpx loading the CA store (~0.4 s of CPU)
    # for each of the several connections a gradio_client call opens.
    clients = [Client(url, verbose=False, download_files=False, ssl_verify=False)
               for _ in range(PHOTO_CLIENTS + 1)]
    outcomes: dict[str, tuple[str, str]] = {}

    def run(name: str, client: Client, path: Path, api: str) -> None:
        try:
            outcomes[name] = ("answered", client.submit(handle_file(str(path)), api_name=api).result(TIMEOUT)[0])
        except QueueError as exc:
            outcomes[name] = ("busy", str(exc))

    with ThreadPoolExecutor(PHOTO_CLIENTS + 1) as pool:
        pool.submit(run, "photo0", clients[0], photos[0], "/on_upload")
        assert entered.wait(TIMEOUT)                                  # photo 0 holds the image lane
        video = pool.submit(run, "video", clients[-1], clip, "/on_video")
        video.result(TIMEOUT)                                         # its own lane: done meanwhile
        assert outcomes["video"][0] == "answered" and outcomes["video"][1].startswith("Wrote 4 frames")
        rest = [pool.submit(run, f"photo{i}", clients[i], photos[i], "/on_upload") for i in range(1, PHOTO_CLIENTS)]
        busy = PHOTO_CLIENTS - 1 - MAX_QUEUE
        assert _wait(lambda: sum(o[0] == "busy" for o in outcomes.values()) == busy, TIMEOUT)
        gate.set()
        for f in rest:
            f.result(TIMEOUT)
    answered = {k: v for k, v in outcomes.items() if v[0] == "answered"}
    assert len(outcomes) == PHOTO_CLIENTS + 1 and len(answered) == 1 + MAX_QUEUE + 1, outcomes
    for name, (kind, text) in outcomes.items():
        if kind == "busy":
            assert "Queue is full" in text and "try again" in text
        elif name != "video":
            assert text.startswith(f"**upload {name}.png** (32×24)") and "Error" not in text, text
    monkeypatch.setattr(core, "analyse", real_analyse)

    # Hostile and broken uploads: a clear refusal or message, never a server folder in the text.
    client = clients[0]
    (tmp / "evil.html").write_text("<script>alert(document.cookie)</script>")
    with open(tmp / "evil.html", "rb") as fh:
        r = httpx.post(url + "gradio_api/upload", files={"files": ("evil.html", fh)})
    assert r.status_code == 415 and r.text.startswith("evil.html: not a PNG") and str(tmp) not in r.text
    assert not list(gradio_dir.rglob("evil.html"))                    # deleted, so never served back
    (gradio_dir / "planted").mkdir()
    (gradio_dir / "planted" / "evil.html").write_text("<script></script>")   # as if it slipped in
    r = httpx.get(url + f"gradio_api/file={gradio_dir / 'planted' / 'evil.html'}")
    assert r.status_code == 403 and "<script>" not in r.text
    (tmp / "broken.png").write_bytes(b"\x89PNG\r\n\x1a\n" + os.urandom(200))
    texts = [client.predict(handle_file(str(tmp / "broken.png")), api_name="/on_upload")[0]]
    assert "broken.png: cannot decode image" in texts[0]

    def failing_fog(*_a, **_k):
        raise RuntimeError(f"{gradio_dir}/internal/state.bin: corrupted")
    monkeypatch.setattr(core, "fog_lab", failing_fog)
    texts.append(client.predict("night", 0.01, "#1a1a1a", api_name="/on_fog")[1])
    assert "RuntimeError" in texts[-1] and "still running" in texts[-1]
    for text in texts + [o[1] for o in outcomes.values()]:
        assert str(tmp) not in text and "/tmp" not in text and "corrupted" not in text, text

    # A download of an answer is served; a stale folder appearing mid-run goes at the next request.
    files = client.predict(handle_file(str(photos[0])), api_name="/on_upload")[-1]
    npy = next(f for f in files if f["path"].endswith("_depth.npy"))
    assert Path(npy["path"]).resolve().is_relative_to(sessions.root.resolve())
    assert np.load(Path(npy["path"])).shape == (24, 32) and httpx.get(npy["url"]).status_code == 200
    stale = sessions.root / "idle-session"
    stale.mkdir()
    past = time.time() - 7200
    os.utime(stale, (past, past))
    client.predict("day", api_name="/on_pick")
    assert not stale.exists()

    # Closing the clients ends their sessions: gradio's unload removes every folder.
    assert sessions.usage_bytes() > 0
    for c in clients:
        c.close()
    assert _wait(lambda: not any(sessions.root.iterdir()), 15), list(sessions.root.iterdir())
    assert sessions.usage_bytes() == 0


def test_demo_command_passes_the_limits_and_warns_about_an_open_host(monkeypatch, capsys):
    from physdepth.cli import main
    seen = {}
    monkeypatch.setattr(demo_app, "launch", lambda models, notice, host, port, **kw: seen.update(kw, host=host))
    monkeypatch.setattr(core, "resolve_models", lambda *a, **k: ([core.DemoModel(object(), "stand-in")], ""))
    assert main(["demo", "--host", "0.0.0.0", "--max-queue", "3", "--session-minutes", "5"]) == 0
    assert seen["max_queue"] == 3 and seen["session_minutes"] == 5.0 and seen["host"] == "0.0.0.0"
    assert "without authentication" in capsys.readouterr().out
    assert main(["demo"]) == 0 and "without authentication" not in capsys.readouterr().out
