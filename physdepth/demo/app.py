"""The Gradio page of `physdepth demo`: Image, Fog lab and Video panels around
`physdepth.demo.core`. Every handler returns a message for the page instead of raising, so a bad
upload never shows a traceback and the server keeps serving."""
from __future__ import annotations

import functools
import logging
import os

import numpy as np

from ..errors import UserError
from . import core
from .core import DemoModel, Source

log = logging.getLogger(__name__)

INTRO = """# PhysDepth demo
Self-supervised monocular depth with a Physical Prior Module (red channel) and the Red Channel
Attenuation loss. **Image**: depth (colour bar in metres, or *relative* for a model without
metric scale), the PPM's physical depth d_R, downloads. **Fog lab**: add fog
I·t + A(1 − t), t = exp(−β·D), and watch the depth and its error. **Video**: a side-by-side depth MP4."""


def _message(exc: BaseException) -> str:
    if isinstance(exc, UserError):
        return f"⚠️ **Error:** {exc}"
    log.exception("demo handler failed")
    return f"⚠️ **Error:** something went wrong ({type(exc).__name__}: {str(exc)[:200]}); the server is still running."


def _safe(n_outputs: int, status_index: int):
    """Wrap a handler: on any exception return empty outputs and the error in the status box."""
    def wrap(fn):
        @functools.wraps(fn)
        def inner(*args, **kwargs):
            try:
                return fn(*args, **kwargs)
            except Exception as exc:  # noqa: BLE001 (the page shows it; the server keeps serving)
                out = [None] * n_outputs
                out[status_index] = _message(exc)
                return tuple(out)
        return inner
    return wrap


def build_app(models: list[DemoModel], notice: str = "", sample_size: tuple[int, int] = core.SAMPLE_SIZE,
              max_video_frames: int = core.MAX_VIDEO_FRAMES):
    """The gr.Blocks app for `models` (one or two, shown side by side)."""
    try:
        import gradio as gr
    except ImportError as exc:  # pragma: no cover - checked by the command first
        raise UserError("the demo needs Gradio: pip install -e \".[demo]\"") from exc
    if not models:
        raise UserError("the demo needs at least one model")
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
                upload = gr.File(label="Upload a photo (PNG, JPEG, …; EXIF orientation is applied)",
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

            def _image_outputs(source: Source):
                results = core.analyse(source, models, core.session_dir())
                text = f"**{source.name}** ({source.rgb.shape[1]}×{source.rgb.shape[0]})  \n" + \
                    "  \n".join(r.summary for r in results)
                outs = [text, source.rgb, source]
                for r in results:
                    outs += [r.depth_image, r.physics_image, r.files]
                return tuple(outs)

            @_safe(n_img_out, 0)
            def on_upload(path):
                if path is None:
                    return tuple([gr.update()] * n_img_out)
                return _image_outputs(core.load_upload(path))

            @_safe(n_img_out, 0)
            def on_pick(condition):
                if not condition:
                    return tuple([gr.update()] * n_img_out)
                return _image_outputs(core.sample(condition, sample_size))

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

            @_safe(n_fog_out, 1)
            def on_fog(which, b, colour, last_source, cache):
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
            clip = gr.File(label="Upload a video (MP4, AVI, MOV, MKV, WebM)", type="filepath",
                           file_types=["video"], elem_id="video-upload")
            run_video = gr.Button("Make the depth video", elem_id="video-run")
            video_status = gr.Markdown("", elem_id="video-status")
            video_out = gr.Video(label="RGB | depth", elem_id="video-out", interactive=False)
            video_file = gr.File(label="download (MP4)", interactive=False, elem_id="video-file")

            @_safe(3, 0)
            def on_video(path, progress=gr.Progress()):
                progress(0, desc="reading the clip")
                playable, raw, n = core.depth_video(path, models[0], core.session_dir(), max_video_frames,
                                                    progress=lambda f, text: progress(f, desc=text))
                return (f"Wrote {n} frames ({labels[0]}).", str(playable), str(raw))

            run_video.click(on_video, clip, [video_status, video_out, video_file])
    return demo


def launch(models: list[DemoModel], notice: str = "", host: str = "127.0.0.1", port: int = 7860,
           block: bool = True, **build_kwargs):
    """Build and serve the page; returns the Blocks (serving in a thread when block=False)."""
    os.environ.setdefault("GRADIO_ANALYTICS_ENABLED", "False")
    demo = build_app(models, notice, **build_kwargs)
    demo.queue(default_concurrency_limit=1)
    demo.launch(server_name=host, server_port=int(port), prevent_thread_lock=not block, show_error=False,
                quiet=not block, max_file_size=core.MAX_VIDEO_BYTES, ssr_mode=False)
    return demo


__all__ = ["build_app", "launch", "np"]
