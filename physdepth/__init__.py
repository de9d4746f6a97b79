"""PhysDepth: self-supervised monocular depth with a Physical Prior Module and the Red Channel
Attenuation loss, for night, rain and fog.

    import physdepth
    model = physdepth.create_model()                  # the default (lite) network to train or plug in
    predictor = physdepth.load("runs/physdepth")      # a trained model
    depth = predictor.predict(image)                  # (H, W) float32 metres
"""
from __future__ import annotations

import importlib
import os
from typing import Any

# Never reach a model hub at run time: a missing local weight file must fail at once.
os.environ.setdefault("HF_HUB_OFFLINE", "1")

from physdepth.constants import VERSION as __version__  # noqa: E402

# Public names → the module that defines them (imported on first use, so `import physdepth`
# and the CLI start fast and the rooms can import each other without cycles).
_EXPORTS = {
    "Config": "config", "load_config": "config",
    "PhysDepth": "models.physdepth", "create_model": "models.physdepth",
    "DepthOutput": "models.output", "PhysicalPriorModule": "models.ppm", "PoseNet": "models.pose",
    "FusionPlugin": "models.plugin", "RefinePlugin": "models.plugin", "build_plugged": "models.plugin",
    "Monodepth2ResNet18": "models.hosts",
    "compute_losses": "losses.objective", "photometric_loss": "losses.photometric",
    "rca_loss": "losses.rca", "rca_depth": "physics.attenuation",
    "attenuation_forward": "physics.attenuation",
    "velocity_loss": "losses.velocity", "smoothness_loss": "losses.smoothness",
    "attenuate": "physics.attenuation", "attenuation_study": "evaluation.study",
    "plot_study": "evaluation.study",
    "depth_metrics": "evaluation.metrics", "evaluate": "evaluation.evaluate",
    "Protocol": "evaluation.evaluate",
    "load": "runtime.load", "Predictor": "runtime.pytorch",
    "load_model": "models.checkpoint", "save_weights": "models.checkpoint",
    "export_onnx": "export.onnx", "OnnxPredictor": "runtime.onnxruntime",
    "quantize_onnx": "export.quantize", "OpenVinoPredictor": "runtime.openvino",
    "SyntheticDataset": "data.synth.dataset", "write_synthetic": "data.synth.dataset",
    "FolderDataset": "data.readers.folder", "build_dataset": "data.registry",
    "UserError": "errors",
}
__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    if name in _EXPORTS:
        value = getattr(importlib.import_module(f".{_EXPORTS[name]}", __name__), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'physdepth' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(list(globals()) + __all__)
