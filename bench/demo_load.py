"""Load test of `physdepth demo` on 127.0.0.1: N concurrent gradio_client clients against the real
command (a subprocess), each uploading a few small photos, one of them a small video, one a
hostile .html file. Bounded: a fixed number of requests per client, a timeout per request and a
deadline for the whole run.

Reports latency percentiles (p50 / p90 / max) of the answered requests, how fast a busy refusal
comes, the server process's peak memory (VmHWM of its RSS; ffmpeg children not counted), the
disk held by the session folders once the clients have closed (gradio's unload) and the whole
gradio folder before and after the server stops, and the count of every outcome: answered,
refused busy (the bounded queue), refused by type (415), failed or timed out (both must be 0).

    python bench/demo_load.py [--clients 20] [--requests 3] [--max-queue 8] [--checkpoint RUN]

Without --checkpoint the demo runs its untrained tiny model (as `physdepth demo` does without a
run): the inference cost is the tiny preset's at its 96×320 input size. Writes
bench/results/demo_load.json with the git commit.
"""
from __future__ import annotations

import argparse
import json
import os
import random
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import table, write_results  # noqa: E402
from physdepth.demo.core import tree_bytes  # noqa: E402
from physdepth.training.reproducibility import git_state  # noqa: E402

REPO = Path(__file__).resolve().parents[1]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _proc_kib(pid: int, key: str) -> int:
    """VmRSS / VmHWM of a process in KiB (0 once it is gone)."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith(key + ":"):
                return int(line.split()[1])
    except (OSError, ValueError):
        pass
    return 0


def _photo(path: Path, rng: np.random.Generator, h: int, w: int) -> Path:
    from PIL import Image
    y = np.linspace(0, 1, h)[:, None, None]
    img = np.clip(0.15 + 0.7 * y + 0.15 * rng.random((h, w, 3)), 0, 1)
    Image.fromarray((img * 255).astype(np.uint8)).save(path)
    return path


def _clip(path: Path, frames: int, h: int, w: int) -> Path:
    import cv2
    vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10, (w, h))
    base = (np.linspace(0, 255, w)[None, :, None] * np.ones((h, 1, 3))).astype(np.uint8)
    for i in range(frames):
        vw.write(np.roll(base, 4 * i, axis=1))
    vw.release()
    return path


def _pct(values: list[float], q: float) -> float | None:
    if not values:
        return None
    vs = sorted(values)
    return vs[min(len(vs) - 1, max(0, int(round(q / 100 * (len(vs) - 1)))))]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--clients", type=int, default=20)
    ap.add_argument("--requests", type=int, default=3, help="photo requests per client (the video client: 1 clip)")
    ap.add_argument("--max-queue", type=int, default=8)
    ap.add_argument("--checkpoint", default=None)
    ap.add_argument("--photo-size", default="240x320", help="HxW of the uploaded photos")
    ap.add_argument("--video-frames", type=int, default=24)
    ap.add_argument("--timeout", type=float, default=120.0, help="seconds per request")
    ap.add_argument("--deadline", type=float, default=420.0, help="seconds for the whole load")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--no-write", action="store_true")
    args = ap.parse_args(argv)
    from gradio_client import Client, handle_file
    from gradio_client.utils import QueueError
    import httpx

    h, w = (int(v) for v in args.photo_size.split("x"))
    load_before = os.getloadavg()[0]
    work = Path(tempfile.mkdtemp(prefix="physdepth-demo-load-"))
    gradio_dir = work / "gradio"
    env = {**os.environ, "GRADIO_TEMP_DIR": str(gradio_dir), "GRADIO_HEARTBEAT_INTERVAL": "1",
           "GRADIO_ANALYTICS_ENABLED": "False", "PYTHONPATH": str(REPO)}
    port = _free_port()
    cmd = [sys.executable, "-m", "physdepth", "demo", "--host", "127.0.0.1", "--port", str(port),
           "--max-queue", str(args.max_queue), "--session-minutes", "30", "--max-video-frames",
           str(args.video_frames), "--device", "cpu"]
    if args.checkpoint:
        cmd += ["--checkpoint", str(Path(args.checkpoint).resolve())]
    log = open(work / "server.log", "w")
    # cwd = the work folder: no runs/physdepth there, so no --checkpoint means the untrained model
    server = subprocess.Popen(cmd, cwd=work, env=env, stdout=log, stderr=subprocess.STDOUT)
    url = f"http://127.0.0.1:{port}/"
    t_start = time.monotonic()
    try:
        while True:
            if server.poll() is not None:
                raise SystemExit(f"the demo exited with {server.returncode}: see {work / 'server.log'}")
            try:
                if httpx.get(url + "config", timeout=2).status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            if time.monotonic() - t_start > 180:
                raise SystemExit("the demo did not answer within 180 s")
            time.sleep(0.3)
        startup_s = time.monotonic() - t_start
        rss_idle_kib = _proc_kib(server.pid, "VmRSS")

        rng = np.random.default_rng(args.seed)
        inputs = work / "inputs"
        inputs.mkdir()
        clip = _clip(inputs / "clip.avi", args.video_frames, 120, 160)
        photos = {(c, r): _photo(inputs / f"c{c:02d}_r{r}.png", rng, h, w)
                  for c in range(1, args.clients) for r in range(args.requests)}
        (inputs / "evil.html").write_text("<script>alert(document.cookie)</script>")

        records: list[dict[str, object]] = []
        lock = threading.Lock()
        rss_peak = [rss_idle_kib]
        stop = threading.Event()

        def poll_rss() -> None:
            while not stop.is_set():
                rss_peak[0] = max(rss_peak[0], _proc_kib(server.pid, "VmRSS"))
                time.sleep(0.1)

        def record(**kw) -> None:
            with lock:
                records.append(kw)

        deadline = time.monotonic() + args.deadline
        start_line = threading.Barrier(args.clients)
        clients: list[Client] = []

        def client_run(c: int) -> None:
            think = random.Random(args.seed * 1000 + c)
            client = Client(url, verbose=False, download_files=False, ssl_verify=False)
            with lock:
                clients.append(client)
            start_line.wait(timeout=120)
            jobs = [("video", clip, "/on_video")] if c == 0 else \
                [("photo", photos[(c, r)], "/on_upload") for r in range(args.requests)]
            if c == 1:
                jobs.insert(1, ("hostile", inputs / "evil.html", "upload"))
            for kind, path, api in jobs:
                if time.monotonic() > deadline:
                    record(client=c, kind=kind, outcome="not run (deadline)", latency_s=None, text="")
                    continue
                t0 = time.perf_counter()
                try:
                    if kind == "hostile":
                        with open(path, "rb") as fh:
                            r = httpx.post(url + "gradio_api/upload", files={"files": (path.name, fh)}, timeout=30)
                        outcome = "refused (type)" if r.status_code == 415 else f"HTTP {r.status_code}"
                        text = r.text
                    else:
                        out = client.submit(handle_file(str(path)), api_name=api).result(timeout=args.timeout)
                        text = str(out[0])
                        outcome = "answered (error message)" if "Error" in text else "answered"
                except QueueError as exc:
                    outcome, text = "refused (busy)", str(exc)
                except TimeoutError as exc:
                    outcome, text = "timeout", repr(exc)
                except Exception as exc:  # noqa: BLE001 (counted: must be none)
                    outcome, text = "failed", f"{type(exc).__name__}: {exc}"
                record(client=c, kind=kind, outcome=outcome, latency_s=time.perf_counter() - t0, text=text[:300])
                time.sleep(think.uniform(0.0, 0.3) + (0.5 if outcome == "refused (busy)" else 0.0))

        poller = threading.Thread(target=poll_rss, daemon=True)
        poller.start()
        threads = [threading.Thread(target=client_run, args=(c,), daemon=True) for c in range(args.clients)]
        t_load = time.perf_counter()
        for t in threads:
            t.start()
        for t in threads:
            t.join(timeout=max(1.0, deadline - time.monotonic() + args.timeout))
        load_s = time.perf_counter() - t_load
        stop.set()
        poller.join()
        hung = sum(t.is_alive() for t in threads)
        rss_hwm_kib = _proc_kib(server.pid, "VmHWM")
        sessions = gradio_dir / "physdepth-sessions"
        during_bytes = tree_bytes(sessions)

        # Session end: closing a client ends its heartbeat, and gradio's unload removes its folder.
        t_close = time.perf_counter()
        for cl in clients:
            cl.close()
        while any(sessions.iterdir()) and time.perf_counter() - t_close < 30:
            time.sleep(0.2)
        unload_s = time.perf_counter() - t_close
        sessions_after = tree_bytes(sessions)
        folders_after = len(list(sessions.iterdir()))
        gradio_before_stop = tree_bytes(gradio_dir)
    finally:
        if server.poll() is None:
            server.send_signal(signal.SIGINT)   # the demo's own Ctrl+C path (sessions removed)
            try:
                server.wait(timeout=60)
            except subprocess.TimeoutExpired:
                server.kill()
                server.wait()
        log.close()
    gradio_after_stop = tree_bytes(gradio_dir)

    leaks = [r for r in records if str(work) in str(r["text"]) or "/tmp/" in str(r["text"])]
    counts: dict[str, int] = {}
    for r in records:
        counts[str(r["outcome"])] = counts.get(str(r["outcome"]), 0) + 1
    answered = [float(r["latency_s"]) for r in records if r["kind"] == "photo" and str(r["outcome"]).startswith("answered")]
    busy = [float(r["latency_s"]) for r in records if r["outcome"] == "refused (busy)"]
    video = [float(r["latency_s"]) for r in records if r["kind"] == "video" and r["latency_s"] is not None]
    mib = 1024 * 1024
    results = {
        "requests": len(records), "counts": counts, "hung_clients": hung,
        "server_path_in_text": len(leaks),
        "photo_latency_s": {"n": len(answered), "p50": _pct(answered, 50), "p90": _pct(answered, 90),
                            "max": max(answered) if answered else None,
                            "mean": statistics.fmean(answered) if answered else None},
        "busy_refusal_latency_s": {"n": len(busy), "p50": _pct(busy, 50), "max": max(busy) if busy else None},
        "video_latency_s": video[0] if video else None,
        "video_outcome": next((r["outcome"] for r in records if r["kind"] == "video"), None),
        "load_wall_s": load_s, "server_startup_s": startup_s,
        "loadavg_1min_before_after": [load_before, os.getloadavg()[0]],   # the machine is shared
        "server_rss_idle_mib": rss_idle_kib / 1024, "server_rss_peak_mib": rss_hwm_kib / 1024,
        "server_rss_peak_polled_mib": rss_peak[0] / 1024,
        "session_bytes_at_end_of_load": during_bytes,
        "session_bytes_after_close": sessions_after, "session_folders_after_close": folders_after,
        "unload_s": unload_s,
        "gradio_dir_bytes_before_stop": gradio_before_stop, "gradio_dir_bytes_after_stop": gradio_after_stop,
        "gradio_dir_bytes_note": "uploads and the PNGs gradio writes for image outputs: aged out by "
                                 "delete_cache (session-minutes), all removed when the server stops",
    }
    config = {"clients": args.clients, "photo_requests_per_client": args.requests, "photo_size": [h, w],
              "video_frames": args.video_frames, "video_size": [120, 160], "max_queue": args.max_queue,
              "model": args.checkpoint or "untrained tiny (no --checkpoint)", "timeout_s": args.timeout,
              "deadline_s": args.deadline, "seed": args.seed, "server": "physdepth demo subprocess on 127.0.0.1",
              "clients_impl": "gradio_client (one Client per client, its own session)"}
    rows = [{"outcome": k, "count": v} for k, v in sorted(counts.items())]
    print(table(rows, ["outcome", "count"], f"demo load: {args.clients} clients, {len(records)} requests"))
    lat = results["photo_latency_s"]
    print()
    print(table([{"what": "photo latency (answered)", "p50": lat["p50"], "p90": lat["p90"], "max": lat["max"],
                  "n": lat["n"]},
                 {"what": "busy refusal", "p50": results["busy_refusal_latency_s"]["p50"],
                  "max": results["busy_refusal_latency_s"]["max"], "n": len(busy)},
                 {"what": f"video ({args.video_frames} frames)", "max": results["video_latency_s"], "n": len(video)}],
                ["what", "p50", "p90", "max", "n"], "latency [s]"))
    print()
    print(table([{"what": "server RSS idle / peak [MiB]", "value": f"{rss_idle_kib / 1024:.0f} / {rss_hwm_kib / 1024:.0f}"},
                 {"what": "session folders at end of load [MiB]", "value": f"{during_bytes / mib:.2f}"},
                 {"what": "session folders after the clients closed [bytes]", "value": f"{sessions_after} "
                  f"({folders_after} folders, {unload_s:.1f} s)"},
                 {"what": "gradio folder before / after server stop [MiB]",
                  "value": f"{gradio_before_stop / mib:.2f} / {gradio_after_stop / mib:.2f}"},
                 {"what": "server path in any text", "value": len(leaks)},
                 {"what": "load wall time [s]", "value": f"{load_s:.1f}"}], ["what", "value"], "memory and disk"))
    ok = (counts.get("failed", 0) == 0 and counts.get("timeout", 0) == 0 and hung == 0 and not leaks
          and sessions_after == 0 and counts.get("refused (type)", 0) == 1)
    print(f"\nevery request answered or clearly refused, nothing left: {'yes' if ok else 'NO'}")
    if not args.no_write:
        path = write_results("demo_load", {"code": git_state(), "config": config, "results": results,
                                           "all_answered_or_refused": ok,
                                           "records": records})
        print(f"wrote {path}")
    if ok:
        import shutil
        shutil.rmtree(work, ignore_errors=True)
    else:
        print(f"kept {work} (server.log) for a look")
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
