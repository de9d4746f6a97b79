"""constraints.txt pins every dependency pyproject.toml declares (core, dev, demo, openvino) to a
version its specifier allows, and CI runs on exactly those versions."""
from __future__ import annotations

import os
import tomllib
from importlib import metadata
from pathlib import Path

from packaging.requirements import Requirement
from packaging.utils import canonicalize_name
from packaging.version import Version

ROOT = Path(__file__).resolve().parents[1]
EXTRAS_IN_CI = ("dev", "demo", "openvino")        # nuscenes-devkit is optional and untested here


def _pins() -> dict[str, Version]:
    pins = {}
    for line in (ROOT / "constraints.txt").read_text().splitlines():
        line = line.split("#", 1)[0].strip()
        if line:
            name, _, version = line.partition("==")
            assert version, f"constraints.txt: {line!r} is not pinned with =="
            pins[canonicalize_name(name)] = Version(version)
    return pins


def _requirements() -> list[Requirement]:
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    reqs = [Requirement(r) for r in project["dependencies"]]
    for extra in EXTRAS_IN_CI:
        reqs += [Requirement(r) for r in project["optional-dependencies"][extra]]
    return reqs


def test_every_declared_dependency_is_pinned_within_its_range() -> None:
    pins = _pins()
    for req in _requirements():
        name = canonicalize_name(req.name)
        assert name in pins, f"{req.name} is in pyproject.toml but not pinned in constraints.txt"
        assert req.specifier.contains(pins[name], prereleases=True), \
            f"constraints.txt pins {req.name}=={pins[name]}, outside pyproject's {req.specifier}"


def test_ci_installs_the_pinned_versions() -> None:
    """.ci/run installs with the constraints; there the installed versions are the pinned ones
    (elsewhere a user may run other versions, so only the pins' presence is checked)."""
    ci_script = (ROOT / ".ci" / "run").read_text()
    assert "-c constraints.txt" in ci_script
    if os.environ.get("CI") == "true":
        pins = _pins()
        for req in _requirements():
            installed = Version(metadata.version(req.name))
            pinned = pins[canonicalize_name(req.name)]
            assert installed.release == pinned.release, f"{req.name} {installed} installed, {pinned} pinned"
