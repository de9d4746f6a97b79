"""Server-side upload and file-serving rules of `physdepth demo`, as plain ASGI middleware around
Gradio's app (no Gradio import here).

The page's `file_types` filter only runs in the browser; any HTTP client can POST any file to
Gradio's `/gradio_api/upload`, and Gradio serves files under its upload folder back at
`/gradio_api/file=PATH`. This middleware

- refuses an upload without a Content-Length (411) or declaring more than `max_request_bytes`
  (413) before a byte of the body is read (Gradio's `max_file_size` then caps each file while
  it streams);
- checks every file of an upload as soon as Gradio has stored it, before the response (and so
  the file's path) reaches the client: not one of the demo's image / video formats by name and
  by content, empty, or over its kind's size limit → the file is deleted, forgotten by Gradio,
  and the client gets 415 / 413 with a one-line message naming the file;
- refuses (403) to serve a file under the upload folder that is neither one of the demo's own
  outputs (`session_root`) nor an image / video by name and content, so nothing else that
  lands there (a race with the check above, another route) is ever served back.
"""
from __future__ import annotations

import json
import logging
import os
import re
from collections.abc import Awaitable, Callable
from pathlib import Path
from typing import Any

from physdepth.demo import core

log = logging.getLogger(__name__)

Scope = dict[str, Any]
Receive = Callable[[], Awaitable[dict[str, Any]]]
Send = Callable[[dict[str, Any]], Awaitable[None]]

_UPLOAD = re.compile(r"/gradio_api/upload/?$")
_FILE = re.compile(r"/gradio_api/file[=/](.+)$")
MULTIPART_SLACK = 1024 * 1024   # boundaries and part headers on top of the file itself


def _inside(path: Path, root: Path) -> bool:
    try:
        path.relative_to(root)
        return True
    except ValueError:
        return False


class UploadGuard:
    """ASGI middleware (see the module docstring). `forget(path)` is called for every refused
    upload so that Gradio drops it from its own bookkeeping."""

    def __init__(self, app, upload_dir: str | os.PathLike, session_root: str | os.PathLike,
                 image_bytes: int = core.MAX_UPLOAD_BYTES, video_bytes: int = core.MAX_VIDEO_BYTES,
                 max_files: int = 1, forget: Callable[[str], None] | None = None):
        self.app = app
        self.upload_dir = Path(upload_dir).resolve()
        self.session_root = Path(session_root).resolve()
        self.image_bytes, self.video_bytes = int(image_bytes), int(video_bytes)
        self.max_request_bytes = max(self.image_bytes, self.video_bytes) + MULTIPART_SLACK
        self.max_files = max_files
        self.forget = forget

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope.get("type") == "http":
            path = scope.get("path", "")
            method = scope.get("method", "GET")
            if method == "POST" and _UPLOAD.search(path):
                return await self._upload(scope, receive, send)
            m = _FILE.search(path)
            if m and method in ("GET", "HEAD"):
                refusal = self._serve_refusal(m.group(1))
                if refusal:
                    return await _plain(send, 403, refusal)
        await self.app(scope, receive, send)

    # ------------------------------------------------------------------ upload
    async def _upload(self, scope: Scope, receive: Receive, send: Send) -> None:
        headers = {k.decode("latin-1").lower(): v.decode("latin-1") for k, v in scope.get("headers", [])}
        length = headers.get("content-length")
        if length is None or not length.isdigit():
            return await _plain(send, 411, "upload refused: the request has no Content-Length")
        if int(length) > self.max_request_bytes:
            return await _plain(send, 413, f"upload refused: {core.size_text(int(length))} is above the demo's "
                                f"{core.size_text(self.video_bytes)} limit for videos "
                                f"({core.size_text(self.image_bytes)} for images)")
        # Hold Gradio's response until its files are checked: the client learns a path only for
        # a file that stays.
        held: list[dict[str, Any]] = []

        async def hold(message: dict[str, Any]) -> None:
            held.append(message)

        await self.app(scope, receive, hold)
        start = next((m for m in held if m["type"] == "http.response.start"), None)
        body = b"".join(m.get("body", b"") for m in held if m["type"] == "http.response.body")
        if start is None or start.get("status") != 200:
            for m in held:
                await send(m)
            return
        try:
            paths = [str(p) for p in json.loads(body)]
        except (ValueError, TypeError):
            paths = []
        refusals = [r for r in (self._check_stored(p) for p in paths) if r]
        if len(paths) > self.max_files:
            refusals.append(f"upload refused: {len(paths)} files in one request (at most {self.max_files})")
        if refusals:
            for p in paths:
                self._drop(p)
            status = 413 if any("limit" in r for r in refusals) else 415
            log.warning("demo: refused upload: %s", "; ".join(refusals))
            return await _plain(send, status, "; ".join(refusals))
        for m in held:
            await send(m)

    def _check_stored(self, stored: str) -> str | None:
        path = Path(stored)
        if not _inside(path.resolve(), self.upload_dir):
            return None   # not a file of the upload folder: nothing of ours to judge
        return core.upload_refusal(path, self.image_bytes, self.video_bytes)

    def _drop(self, stored: str) -> None:
        path = Path(stored)
        if not _inside(path.resolve(), self.upload_dir):
            return
        path.unlink(missing_ok=True)
        try:
            path.parent.rmdir()   # Gradio's per-upload <sha256> folder, when now empty
        except OSError:
            pass
        if self.forget is not None:
            self.forget(stored)

    # ------------------------------------------------------------------ serving
    def _serve_refusal(self, requested: str) -> str | None:
        if "://" in requested:
            return None   # URLs: Gradio's own rules
        try:
            path = Path(requested)
            path = (path if path.is_absolute() else Path.cwd() / path).resolve()
        except (OSError, RuntimeError, ValueError):
            return "file not served"
        if not _inside(path, self.upload_dir) or _inside(path, self.session_root):
            return None
        if not path.is_file():
            return None   # Gradio answers for missing files
        kind = "video" if path.suffix.lower() in core.VIDEO_SUFFIXES else "image"
        suffixes = core.VIDEO_SUFFIXES if kind == "video" else core.IMAGE_SUFFIXES
        try:
            ok = path.suffix.lower() in suffixes and core.sniff(path) == kind
        except OSError:
            ok = False
        return None if ok else f"{path.name}: not served (the demo serves only images, videos and its own outputs)"


async def _plain(send: Send, status: int, text: str) -> None:
    body = text.encode("utf-8")
    await send({"type": "http.response.start", "status": status,
                "headers": [(b"content-type", b"text/plain; charset=utf-8"),
                            (b"content-length", str(len(body)).encode())]})
    await send({"type": "http.response.body", "body": body})
