"""`physdepth demo`: a local web page (Gradio) to see and use a model — depth with a colour bar,
the PPM's d_R map, a fog slider with AbsRel against β, and depth video.

`physdepth.demo.core` holds the work (no web framework needed); `physdepth.demo.app` the page.
Install with ``pip install -e ".[demo]"``."""
from __future__ import annotations

from physdepth.demo.core import DemoModel, analyse, fog_lab, load_upload, resolve_models, sample  # noqa: F401
