"""BENCHMARKS.md is what `python bench/make_benchmarks.py` writes from the records (no training)."""
from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_benchmarks_md_is_generated_from_the_records(tmp_path):
    out = tmp_path / "BENCHMARKS.md"
    subprocess.run([sys.executable, str(ROOT / "bench" / "make_benchmarks.py"), "--out", str(out)],
                   check=True, capture_output=True, cwd=tmp_path)
    assert out.read_bytes() == (ROOT / "BENCHMARKS.md").read_bytes(), (
        "BENCHMARKS.md differs from the generated one: run `python bench/make_benchmarks.py`")


def test_user_docs_cite_nothing_outside_the_repository():
    """No issue numbers, work-log remarks, LaTeX labels or outside specs in the user docs."""
    pattern = re.compile(r"\bissue \d+|\bsession \d+|\bthis session\b|\btab:|SPEC\.md|shared/", re.I)
    files = [ROOT / "README.md", ROOT / "BENCHMARKS.md", ROOT / "CHANGELOG.md", *(ROOT / "docs").rglob("*.md")]
    hits = [f"{f.relative_to(ROOT)}:{i}: {m.group(0)}" for f in files
            for i, line in enumerate(f.read_text(encoding="utf-8").splitlines(), 1)
            if (m := pattern.search(line))]
    assert not hits, "\n".join(hits)


def test_records_hold_no_path_of_the_machine_that_wrote_them():
    """Paths in bench/results are repository-relative (or named by a runs folder's last part)."""
    absolute = re.compile(r"^/[^/\s]+/")

    def paths(obj):
        if isinstance(obj, dict):
            yield from (p for v in obj.values() for p in paths(v))
        elif isinstance(obj, list):
            yield from (p for v in obj for p in paths(v))
        elif isinstance(obj, str) and absolute.match(obj):
            yield obj

    hits = [f"{f.relative_to(ROOT)}: {p}" for f in sorted((ROOT / "bench" / "results").rglob("*.json"))
            for p in paths(json.loads(f.read_text(encoding="utf-8")))]
    assert not hits, "\n".join(hits[:20])
