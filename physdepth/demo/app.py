"""The Gradio page of `physdepth demo`: Image, Fog lab and Video panels around
`physdepth.demo.core`. Every handler returns a message for the page instead of raising, so a bad
upload never shows a traceback and the server keeps serving.

What a hostile or careless visitor meets (README "Demo"): uploads capped while they stream
(Gradio's `max_file_size`) and checked by name and content as soon as they are stored
(`guard.UploadGuard`: anything but the demo's image / video formats is deleted and refused,
never served back); outputs in one folder per browser session (`core.SessionFolders`), removed
when the tab closes and after `session_minutes` without use; a bounded queue (`max_queue`
waiting events; then the page says the app is busy, try again), with the Video panel in its own
lane so a long clip does not hold up photos; unexpected errors shown without their text (logged
with the traceback under a reference the page shows)."""
from __future__ import annotations

import functools
import inspect
import logging
import os
import uuid
from pathlib import Path

import numpy as np

from physdepth.demo import core
from physdepth.demo.core import DemoModel, Source
from physdepth.demo.guard import UploadGuard
from physdepth.errors import UserError

try:   # at module level so that handlers' `gr.Request` annotations resolve (gradio reads them)
    import gradio as gr
except ImportError:  # pragma: no cover - build_app says what to install
    gr = None

log = logging.getLogger(__name__)

INTRO = """# PhysDepth demo
Self-supervised monocular depth with a Physical Prior Module (red channel) and the Red Channel
Attenuation loss. **Image**: depth (colour bar in metres, or *relative* for a model without
metric scale), the PPM's physical depth d_R, downloads. **Fog lab**: add fog
I·t + A(1 − t), t = exp(−β·D), and watch the depth and its error. **Video**: a side-by-side depth MP4."""


def _message(exc: BaseException) -> str:
    """The page's one-line text for a handler's exception. A UserError is shown (absolute paths
    reduced to file names); anything else is logged with its traceback and shown only as its
    type and a reference to find it in the log: exception texts carry server paths."""
    if isinstance(exc, UserError):
        return f"⚠️ **Error:** {core.scrub_paths(str(exc))}"
    ref = uuid.uuid4().hex[:8]
    log.error("demo handler failed [ref %s]", ref, exc_info=exc)
    return (f"⚠️ **Error:** something went wrong on the server ({type(exc).__name__}, reference {ref} in "
            "the server's log); the server is still running.")


def _session(request) -> str | None:
    return getattr(request, "session_hash", None) if request is not None else None


def _safe(n_outputs: int, status_index: int, sessions: core.SessionFolders | None = None):
    """Wrap a handler: on any exception return empty outputs and the error in the status box.
    With `sessions`, each call first sweeps stale session folders and marks its own session busy
    (the handler's `request` argument names it)."""
    def wrap(fn):
        signature = inspect.signature(fn)

        @functools.wraps(fn)
        def inner(*args, **kwargs):
            try:
                if sessions is None:
                    return fn(*args, **kwargs)
                # gradio passes the request positionally or by name, depending on the version
                request = signature.bind_partial(*args, **kwargs).arguments.get("request")
                sessions.sweep()
                with sessions.request(_session(request)):
                    return fn(*args, **kwargs)
            except Exception as exc:  # noqa: BLE001 (the page shows it; the server keeps serving)
                out = [None] * n_outputs
                out[status_index] = _message(exc)
                return tuple(out)
        return inner
    return wrap


def build_app(models: list[DemoModel], notice: str = "", sample_size: tuple[int, int] = core.SAMPLE_SIZE,
              max_video_frames: int = core.MAX_VIDEO_FRAMES, sessions: core.SessionFolders | None = None,
              image_bytes: int = core.MAX_UPLOAD_BYTES, video_bytes: int = core.MAX_VIDEO_BYTES,
              video_pixels: int = core.MAX_VIDEO_PIXELS):
    """The gr.Blocks app for `models` (one or two, shown side by side). Outputs go to `sessions`
    (default: a SessionFolders under Gradio's upload folder, so that Gradio serves them without
    copying them into its cache); the limits are the handlers' own checks (`launch` adds the
    server-side ones)."""
    if gr is None:  # pragma: no cover - checked by the command first
        raise UserError("the demo needs Gradio: pip install -e \".[demo]\"")
    if not models:
        raise UserError("the demo needs at least one model")
    if sessions is None:
        sessions = core.SessionFolders(default_session_root())
    k = len(models)
    labels = [m.label for m in models]

    with gr.Blocks(title="PhysDepth demo") as demo:
        gr.Markdown(INTRO)
        model_lines = "  \n".join(f"Model {i + 1}: **{m.label}**" + (" — has a PPM (d_R shown)" if m.has_physics else
                                                                       " — no PPM (no d_R)") for i, m in enumerate(models))
        gr.Markdown(model_lines, elem_id="models")
        if notice:
            gr.Markdown(notice, elem_id="notice")
        source_state = gr.State(None)   # the last analysed Source (upload or sample)

        # ------------------------------------------------------------------ Image
        with gr.Tab("Image", id="image"):
            with gr.Row():
                upload = gr.File(label=f"Upload a photo (PNG, JPEG, BMP, TIFF or WebP, up to "
                                       f"{core.size_text(image_bytes)}; EXIF orientation is applied)",
                                 file_types=["image"], type="filepath", elem_id="upload")
                pick = gr.Radio(list(core.SAMPLE_CONDITIONS), label="… or pick a built-in synthetic sample",
                                elem_id="sample-pick")
            status = gr.Markdown("Upload a photo or pick a sample.", elem_id="image-status")
            depth_imgs, phys_imgs, files = [], [], []
            with gr.Row():
                shown = gr.Image(label="input", interactive=False, elem_id="input-image", format="png")
                for i, m in enumerate(models):
                    with gr.Column():
                        depth_imgs.append(gr.Image(label=f"depth — {m.label}", interactive=False,
                                                   elem_id=f"depth-{i}", format="png"))
                        phys_imgs.append(gr.Image(label=f"d_R (physics) — {m.label}", interactive=False,
                                                  elem_id=f"physics-{i}", format="png", visible=m.has_physics))
                        files.append(gr.File(label=f"downloads — {m.label} (.npy float32 m, 16-bit PNG m×256, .ply)",
                                             file_count="multiple", interactive=False, elem_id=f"files-{i}"))

            n_img_out = 3 + 3 * k

            def _image_outputs(source: Source, request):
                results = core.analyse(source, models, sessions.new(_session(request), "image"))
                text = f"**{source.name}** ({source.rgb.shape[1]}×{source.rgb.shape[0]})  \n" + \
                    "  \n".join(r.summary for r in results)
                outs = [text, source.rgb, source]
                for r in results:
                    outs += [r.depth_image, r.physics_image, r.files]
                return tuple(outs)

            @_safe(n_img_out, 0, sessions)
            def on_upload(path, request: gr.Request = None):
                if path is None:
                    return tuple([gr.update()] * n_img_out)
                return _image_outputs(core.load_upload(path, image_bytes), request)

            @_safe(n_img_out, 0, sessions)
            def on_pick(condition, request: gr.Request = None):
                if not condition:
                    return tuple([gr.update()] * n_img_out)
                return _image_outputs(core.sample(condition, sample_size), request)

            img_outputs = [status, shown, source_state]
            for i in range(k):
                img_outputs += [depth_imgs[i], phys_imgs[i], files[i]]
            upload.change(on_upload, upload, img_outputs)
            pick.change(on_pick, pick, img_outputs)

        # ------------------------------------------------------------------ Fog lab
        with gr.Tab("Fog lab", id="fog"):
            gr.Markdown("Fog is added with the study's attenuation I·t + A(1 − t), t = exp(−β·D). "
                        "For the synthetic samples D is the **ground-truth** depth and the error is AbsRel "
                        "against it; for your upload (analysed in the Image tab) D is the **model's own "
                        "clear-air depth** and the number is self-consistency, not accuracy.")
            with gr.Row():
                fog_source = gr.Radio([*core.SAMPLE_CONDITIONS, "my upload"], value="night",
                                      label="image", elem_id="fog-source")
                beta = gr.Slider(0.0, core.BETA_MAX, value=0.0, step=0.001, label="extinction β [1/m]",
                                 elem_id="beta")
                airlight = gr.ColorPicker(value=core.DEFAULT_AIRLIGHT, label="airlight A", elem_id="airlight")
            fog_note = gr.Markdown("", elem_id="fog-note")
            readout = gr.Markdown("Move the β slider.", elem_id="absrel-readout")
            with gr.Row():
                fogged = gr.Image(label="fogged input", interactive=False, elem_id="fogged", format="png")
                curve = gr.Image(label="AbsRel against β (the β values visited)", interactive=False,
                                 elem_id="curve", format="png")
            fog_depths = []
            with gr.Row():
                for i, m in enumerate(models):
                    fog_depths.append(gr.Image(label=f"depth on the fogged image — {m.label}", interactive=False,
                                               elem_id=f"fog-depth-{i}", format="png"))
            curve_state = gr.State(None)   # {"key": source key + airlight, "curves": {label: {β: AbsRel}}, "ref": depth}
            n_fog_out = 5 + k

            @_safe(n_fog_out, 1, sessions)
            def on_fog(which, b, colour, last_source, cache, request: gr.Request = None):
                if which == "my upload":
                    if last_source is None or last_source.has_gt:
                        raise UserError("no upload yet: upload a photo in the Image tab first")
                    source = last_source
                else:
                    source = core.sample(which, sample_size)
                key = f"{source.key}|{colour}"
                if not cache or cache.get("key") != key:
                    ref = None if source.has_gt else core.clear_air_depth(source, models[0])
                    cache = {"key": key, "curves": {}, "ref": ref}
                res = core.fog_lab(source, b, colour, models, cache["curves"], cache["ref"])
                return (res.fogged, res.note, res.readout, res.curve_image, cache, *res.depth_images)

            fog_inputs = [fog_source, beta, airlight, source_state, curve_state]
            fog_outputs = [fogged, fog_note, readout, curve, curve_state, *fog_depths]
            beta.change(on_fog, fog_inputs, fog_outputs, trigger_mode="always_last")
            fog_source.change(on_fog, fog_inputs, fog_outputs)
            airlight.change(on_fog, fog_inputs, fog_outputs, trigger_mode="always_last")

        # ------------------------------------------------------------------ Video
        with gr.Tab("Video", id="video"):
            gr.Markdown(f"Upload a clip: the first {max_video_frames} frames become an MP4 with RGB and "
                        f"depth ({labels[0]}) side by side, colour range fixed from the first frame.")
            clip = gr.File(label=f"Upload a video (MP4, AVI, MOV, MKV or WebM, up to {core.size_text(video_bytes)}, "
                                 f"frames up to {core.pixels_text(video_pixels)})", type="filepath",
                           file_types=["video"], elem_id="video-upload")
            run_video = gr.Button("Make the depth video", elem_id="video-run")
            video_status = gr.Markdown("", elem_id="video-status")
            video_out = gr.Video(label="RGB | depth", elem_id="video-out", interactive=False)
            video_file = gr.File(label="download (MP4)", interactive=False, elem_id="video-file")

            @_safe(3, 0, sessions)
            def on_video(path, progress=gr.Progress(), request: gr.Request = None):
                progress(0, desc="reading the clip")
                # Checked before a folder is made: a refused clip leaves nothing behind.
                core.check_upload(path, "video", video_bytes)
                playable, raw, n = core.depth_video(path, models[0], sessions.new(_session(request), "video"),
                                                    max_video_frames, progress=lambda f, text: progress(f, desc=text),
                                                    max_bytes=video_bytes, max_pixels=video_pixels)
                return (f"Wrote {n} frames ({labels[0]}).", str(playable), str(raw))

            # Its own lane (one clip at a time), so a long clip does not hold up the Image and
            # Fog lab panels; the queue's max_size still bounds what waits.
            run_video.click(on_video, clip, [video_status, video_out, video_file],
                            concurrency_limit=1, concurrency_id="video")

        def on_unload(request: gr.Request = None):
            sessions.remove(_session(request))

        demo.unload(on_unload)
    demo.physdepth_sessions = sessions   # for launch, tests and the load benchmark
    return demo


def default_session_root() -> Path:
    """`physdepth-sessions/` under Gradio's upload folder (GRADIO_TEMP_DIR, else <tmp>/gradio):
    files there are served as they are, not copied into Gradio's cache first."""
    from gradio.utils import get_upload_folder
    return Path(get_upload_folder()) / "physdepth-sessions"


def launch(models: list[DemoModel], notice: str = "", host: str = "127.0.0.1", port: int = 7860,
           block: bool = True, max_queue: int = core.DEFAULT_QUEUE_SIZE,
           session_minutes: float = core.DEFAULT_SESSION_MINUTES, session_root: str | os.PathLike | None = None,
           image_bytes: int = core.MAX_UPLOAD_BYTES, video_bytes: int = core.MAX_VIDEO_BYTES, **build_kwargs):
    """Build and serve the page; returns the Blocks (serving in a thread when block=False; its
    `physdepth_sessions` is the SessionFolders). With block=True the sessions this process made
    are removed when the server stops."""
    from starlette.middleware import Middleware
    from gradio.utils import get_upload_folder

    os.environ.setdefault("GRADIO_ANALYTICS_ENABLED", "False")
    if max_queue < 1:
        raise UserError(f"--max-queue {max_queue}: must be at least 1")
    age_s = float(session_minutes) * 60
    sessions = core.SessionFolders(session_root or default_session_root(), age_s, gradio_dir=get_upload_folder())
    sessions.sweep()   # what an earlier run (or a crash) left behind
    demo = build_app(models, notice, sessions=sessions, image_bytes=image_bytes, video_bytes=video_bytes,
                     **build_kwargs)
    # Gradio's own temporary files (uploads, the PNGs it writes for image outputs) age out on the
    # same clock; all of them go when the server stops.
    demo.delete_cache = (max(1, int(min(age_s, 600))), max(1, int(age_s)))
    demo.queue(default_concurrency_limit=1, max_size=int(max_queue))
    guard = Middleware(UploadGuard, upload_dir=get_upload_folder(), session_root=sessions.root,
                       image_bytes=image_bytes, video_bytes=video_bytes, forget=demo.upload_file_set.discard)
    try:
        demo.launch(server_name=host, server_port=int(port), prevent_thread_lock=not block, show_error=False,
                    quiet=not block, max_file_size=max(image_bytes, video_bytes), ssr_mode=False,
                    app_kwargs={"middleware": [guard]})
    finally:
        if block:
            sessions.close()
    return demo


__all__ = ["build_app", "launch", "np"]
