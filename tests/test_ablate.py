"""The ablation runner end to end at a toy budget: rows train, score, resume and report."""
from __future__ import annotations

import json

import pytest

from physdepth.ablate import ROWS, Budget, format_report, paired_deltas, run_ablation, select
from physdepth.errors import UserError

TOY = Budget(steps=2, height=32, width=96, batch_size=2, sequences=2, frames=5, eval_images=2,
             study_images=2, seeds=(0, 1))


def test_every_paper_table_has_rows_and_rows_differ() -> None:
    tables = {r.table for r in ROWS}
    assert tables == {"main", "channel", "attenuation", "fr", "mu_lambda", "g", "blds", "plugin"}
    assert {r.condition for r in ROWS if r.table == "main"} == {"night", "fog", "day"}
    keys = [r.key for r in ROWS]
    assert len(keys) == len(set(keys))
    overrides = [(r.condition, r.overrides) for r in ROWS]
    assert len(overrides) == len(set(overrides))         # no two rows train the same thing
    with pytest.raises(UserError, match="unknown table or condition"):
        select("main,nope")


def test_run_ablation_trains_scores_resumes_and_reports(tmp_path, monkeypatch) -> None:
    monkeypatch.setenv("OMP_NUM_THREADS", "1")
    rows = [r for r in select("main") if r.condition == "night" and r.label == "base"]
    results = run_ablation(tmp_path, rows, TOY, jobs=1)
    assert [r["seed"] for r in results] == [0, 1]        # the main table repeats over seeds
    for res in results:
        assert set(res) >= {"val", "test", "study", "train_seconds"}
        assert 0 < res["test"]["abs_rel"] < 10 and -1 <= res["study"]["score"] <= 1
    saved = json.loads((tmp_path / "ablation.json").read_text())
    assert saved["constant"]["night"]["abs_rel"] > 0
    # A second call finds every result on disk and trains nothing.
    mtimes = [p.stat().st_mtime for p in sorted(tmp_path.rglob("result.json"))]
    assert run_ablation(tmp_path, rows, TOY, jobs=1) == results
    assert [p.stat().st_mtime for p in sorted(tmp_path.rglob("result.json"))] == mtimes
    report = format_report(results, TOY, saved["constant"])
    assert "| base | 2 |" in report and " ± " in report and "constant depth (reference)" in report


def test_paired_deltas_match_rows_by_seed() -> None:
    def res(label: str, seed: int, abs_rel: float) -> dict:
        return {"label": label, "seed": seed, "test": {"abs_rel": abs_rel}}
    rows = {"base": [res("base", 0, 0.50), res("base", 1, 0.60)],
            "PhysDepth": [res("PhysDepth", 1, 0.45), res("PhysDepth", 0, 0.52)],
            "other seed": [res("other seed", 2, 0.1)]}
    deltas = paired_deltas(rows)
    assert list(deltas) == ["PhysDepth"]                 # no shared seed: no pair
    assert [s for s, _ in deltas["PhysDepth"]] == [0, 1]
    assert deltas["PhysDepth"][0][1] == pytest.approx(0.02)
    assert deltas["PhysDepth"][1][1] == pytest.approx(-0.15)
    assert paired_deltas({"PhysDepth": rows["PhysDepth"]}) == {}
