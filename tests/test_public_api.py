"""The public API keeps its names wherever the modules behind them live: every name
`physdepth/__init__.py` exports resolves, the main calls do what they say, and both ways of
starting the command line work (`python -m physdepth`, the `physdepth.cli:main` entry point)."""
from __future__ import annotations

import inspect
import os
import subprocess
import sys
import tomllib
from pathlib import Path

import numpy as np
import torch

import physdepth

ROOT = Path(__file__).resolve().parents[1]


def test_every_exported_name_resolves_and_is_listed():
    for name in physdepth.__all__:
        assert getattr(physdepth, name) is not None, name
    assert {"load", "create_model", "compute_losses", "attenuate", "attenuation_study",
            "depth_metrics", "FusionPlugin", "RefinePlugin", "build_plugged", "Predictor",
            "export_onnx", "OnnxPredictor", "OpenVinoPredictor", "UserError"} <= set(physdepth.__all__)
    assert physdepth.__version__ == tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["version"]


def test_the_main_calls_run():
    model = physdepth.create_model()
    assert isinstance(model, physdepth.PhysDepth)
    image = np.full((3, 8, 8), 0.5, dtype=np.float32)
    depth = np.full((8, 8), 10.0, dtype=np.float32)
    foggy = physdepth.attenuate(image, depth, 0.05)
    np.testing.assert_allclose(foggy, 0.5 * np.exp(-0.5) + 0.1 * (1 - np.exp(-0.5)), rtol=1e-6)
    metrics = physdepth.depth_metrics(torch.full((1, 8, 8), 10.0), torch.full((1, 8, 8), 10.0))
    assert metrics["abs_rel"] == 0.0
    assert "models" in inspect.signature(physdepth.attenuation_study).parameters
    assert callable(physdepth.compute_losses) and callable(physdepth.load)


def test_the_entry_point_named_in_pyproject_is_importable():
    target = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["scripts"]["physdepth"]
    module, _, attr = target.partition(":")
    main = getattr(__import__(module, fromlist=[attr]), attr)
    assert main([]) == 0                      # no command: the help, exit 0


def test_python_dash_m_physdepth_runs():
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}
    out = subprocess.run([sys.executable, "-m", "physdepth", "--version"], capture_output=True,
                         text=True, env=env, timeout=120)
    assert out.returncode == 0 and out.stdout.strip() == f"physdepth {physdepth.__version__}"
