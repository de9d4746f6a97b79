"""PhysDepth: self-supervised monocular depth with a Physical Prior Module and the Red Channel
Attenuation loss, for night, rain and fog."""
from __future__ import annotations

import os

# Never reach a model hub at run time: a missing local weight file must fail at once.
os.environ.setdefault("HF_HUB_OFFLINE", "1")

__version__ = "0.1.0"
