"""The day-pretrained start lives in the git history, not the tree: scripts/restore_pretrained_start.py
puts it back byte for byte (checked against SHA256SUMS) or writes nothing; the tracked tree stays
within its 30 MB budget, and the weights shipped in the package (physdepth/models/shipped: the
lite day start and the shipped model, at most 15 MB each) within theirs."""
from __future__ import annotations

import hashlib
import importlib.util
import json
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
spec = importlib.util.spec_from_file_location("restore_start", ROOT / "scripts" / "restore_pretrained_start.py")
restore_start = importlib.util.module_from_spec(spec)
spec.loader.exec_module(restore_start)

BUDGET_BYTES = 30 * 1000 * 1000
SHIPPED = "physdepth/models/shipped/"
SHIPPED_BUDGET_BYTES = 30 * 1000 * 1000


def _git(repo: Path, *args: str) -> str:
    return subprocess.run(["git", "-C", str(repo), *args], check=True, capture_output=True, text=True).stdout


def _repo_with_start(tmp_path: Path) -> tuple[Path, bytes]:
    """A git repo whose history holds a weight file that the tree no longer has."""
    repo = tmp_path / "repo"
    record = repo / "bench" / "results" / "pretrain"
    record.mkdir(parents=True)
    _git(repo, "init", "-q")
    _git(repo, "config", "user.email", "t@example.com")
    _git(repo, "config", "user.name", "t")
    weights = bytes(range(256)) * 64
    (record / "encoder.safetensors").write_bytes(weights)
    (record / "pretrain.json").write_text(json.dumps({"encoder": "resnet18"}))
    _git(repo, "add", ".")
    _git(repo, "commit", "-qm", "start")
    commit = _git(repo, "rev-parse", "HEAD").strip()
    _git(repo, "rm", "-q", "--cached", "bench/results/pretrain/encoder.safetensors")
    (record / "encoder.safetensors").unlink()
    digest = hashlib.sha256(weights).hexdigest()
    (record / "SHA256SUMS").write_text(f"# commit {commit}\n{digest}  encoder.safetensors\n")
    return repo, weights


def test_restores_the_bytes_of_the_history(tmp_path) -> None:
    repo, weights = _repo_with_start(tmp_path)
    out = tmp_path / "start"
    written = restore_start.restore(repo, out)
    assert [p.name for p in written] == ["encoder.safetensors"]
    assert (out / "encoder.safetensors").read_bytes() == weights
    assert json.loads((out / "pretrain.json").read_text()) == {"encoder": "resnet18"}


def test_a_checksum_that_differs_writes_nothing(tmp_path) -> None:
    repo, _ = _repo_with_start(tmp_path)
    sums = repo / "bench" / "results" / "pretrain" / "SHA256SUMS"
    sums.write_text(sums.read_text().replace(sums.read_text().split("\n")[1][:8], "00000000"))
    out = tmp_path / "start"
    with pytest.raises(SystemExit, match="encoder.safetensors: sha256"):
        restore_start.restore(repo, out)
    assert not out.exists()


def test_a_commit_without_the_file_is_named(tmp_path) -> None:
    repo, _ = _repo_with_start(tmp_path)
    sums = repo / "bench" / "results" / "pretrain" / "SHA256SUMS"
    sums.write_text(sums.read_text().replace("encoder.safetensors", "ppm.safetensors"))
    with pytest.raises(SystemExit, match="ppm.safetensors: not in the git history"):
        restore_start.restore(repo, tmp_path / "start")


def test_the_projects_sums_name_the_files_its_record_lists() -> None:
    commit, sums = restore_start.read_sums(ROOT / "bench" / "results" / "pretrain" / "SHA256SUMS")
    record = json.loads((ROOT / "bench" / "results" / "pretrain" / "pretrain.json").read_text())
    assert set(sums) == set(record["files"].values())
    assert len(commit) == 40 and all(len(d) == 64 for d in sums.values())


def test_the_tracked_tree_fits_its_budget() -> None:
    names = [n for n in _git(ROOT, "ls-files", "-z").split("\0") if n and (ROOT / n).is_file()]
    total = sum((ROOT / n).stat().st_size for n in names if not n.startswith(SHIPPED))
    assert total <= BUDGET_BYTES, f"{total / 1e6:.1f} MB tracked, budget {BUDGET_BYTES / 1e6:.0f} MB"
    shipped = sum((ROOT / n).stat().st_size for n in names if n.startswith(SHIPPED))
    assert 0 < shipped <= SHIPPED_BUDGET_BYTES, f"{shipped / 1e6:.1f} MB of shipped weights"
