"""`physdepth demo`: a local web page to see and use a model (needs the `demo` extra)."""
from __future__ import annotations

import argparse
import importlib.util
import math

from physdepth.demo import core
from physdepth.errors import UserError


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--checkpoint", action="append", default=[],
                   help="run directory, .safetensors, .ckpt or .onnx; give it twice to compare two models "
                   "side by side (default: runs/physdepth if it exists, else the shipped model physdepth-lite-synth)")
    p.add_argument("--host", default="127.0.0.1", help="address to serve on (default 127.0.0.1: this machine only; "
                   "0.0.0.0 serves everyone on the network, without authentication)")
    p.add_argument("--port", type=int, default=7860, help="port (default 7860)")
    p.add_argument("--device", default="auto", choices=["auto", "cpu", "cuda"])
    p.add_argument("--precision", default="fp32", choices=["fp32", "bf16", "fp16"])
    p.add_argument("--max-video-frames", type=int, default=300,
                   help="the video panel converts at most this many frames of a clip (default 300)")
    p.add_argument("--max-queue", type=int, default=8,
                   help="requests that may wait at once; more are told the demo is busy, try again (default 8)")
    p.add_argument("--session-minutes", type=float, default=60.0,
                   help="a browser session's outputs are deleted when its tab closes, or this many minutes "
                   "after its last request (default 60)")


def run(args: argparse.Namespace) -> int:
    if importlib.util.find_spec("gradio") is None:
        raise UserError('the demo needs Gradio, which is not installed: pip install -e ".[demo]"')
    if not 0 < args.port < 65536:
        raise UserError(f"--port {args.port}: must be between 1 and 65535")
    if args.max_video_frames < 1:
        raise UserError(f"--max-video-frames {args.max_video_frames}: must be at least 1")
    if args.max_queue < 1:
        raise UserError(f"--max-queue {args.max_queue}: must be at least 1")
    if not (math.isfinite(args.session_minutes) and args.session_minutes > 0):
        raise UserError(f"--session-minutes {args.session_minutes}: must be a positive number")
    from physdepth.demo.app import launch  # lazy: Gradio (the demo extra) only when the demo starts
    models, notice = core.resolve_models(args.checkpoint, device=args.device, precision=args.precision)
    print(f"physdepth demo: {', '.join(m.label for m in models)} on http://{args.host}:{args.port}/ (Ctrl+C stops)")
    if notice:
        print(notice.replace("**", "").replace("`", ""))
    if args.host not in ("127.0.0.1", "localhost", "::1"):
        print(f"physdepth demo: warning: --host {args.host} serves the demo without authentication to anyone "
              "who can reach this machine's port")
    try:
        launch(models, notice, args.host, args.port, block=True, max_video_frames=args.max_video_frames,
               max_queue=args.max_queue, session_minutes=args.session_minutes)
    except OSError as exc:
        raise UserError(f"--port {args.port}: cannot serve on {args.host}:{args.port} ({exc})") from None
    return 0
