"""The deciding experiment's report: intervals, verdicts, tables and curves from run records."""
from __future__ import annotations

import math

import pytest

from physdepth.experiments.physics_report import format_physics_report, plot_curves, verdict
from physdepth.experiments.seeds import mean_ci


def _run(label: str, seed: int, cond: str, test: float, d_r: float | None = None) -> dict:
    r = {"table": "physics", "label": label, "seed": seed, "condition": cond,
         "test": {"abs_rel": test}, "study": {"score": 0.5, "n_scored": 4},
         "transfer": {"fog": {"abs_rel": test + 0.2}},
         "curve": [{"step": 249, "val_abs_rel": test + 0.05}, {"step": 499, "val_abs_rel": test}],
         "code": {"commit": "c" * 40, "dirty": False}}
    if d_r is not None:
        r["d_r"] = {"test": {"abs_rel": d_r}}
    return r


def test_mean_ci_uses_the_sample_std_and_t_quantile() -> None:
    mean, half = mean_ci([1.0, 2.0, 3.0])
    assert mean == 2.0 and half == pytest.approx(4.303 * 1.0 / math.sqrt(3))   # sd (ddof=1) = 1
    assert mean_ci([0.4]) == (0.4, None)


def test_verdict_reads_the_interval() -> None:
    assert verdict([-0.05, -0.06, -0.04]).startswith("better than base")
    assert verdict([0.05, 0.06, 0.04]).startswith("worse than base")
    assert verdict([-0.05, 0.06, 0.0]).startswith("not distinguishable")
    assert "no verdict" in verdict([-0.05])
    assert verdict([-0.05, -0.06, -0.04], "base (scratch)").startswith("better than base (scratch):")


def test_report_pairs_rows_with_base_by_seed_and_lists_references(tmp_path) -> None:
    results = [_run("base", 0, "night", 0.50), {**_run("base", 1, "night", 0.60), "resumed": True},
               _run("PhysDepth (attached)", 1, "night", 0.55, d_r=0.7),
               _run("PhysDepth (attached)", 0, "night", 0.45, d_r=0.8),
               {**_run("other table", 0, "night", 0.1), "table": "main"}]
    refs = {"night": {"abs_rel": 0.68}, "fog": {"abs_rel": 0.69}}
    text = format_physics_report(results, ("night", "fog"), refs, start={"night": {"abs_rel": 0.49}})
    row = next(line for line in text.splitlines() if line.startswith("| PhysDepth (attached)"))
    assert "| 0,1 |" in row and "0.500 ± " in row and "0.750 ± " in row    # test mean, d_R mean
    assert row.rstrip().endswith("-0.050 ± 0.000 |")                       # paired: −0.05, −0.05 (signed)
    assert "better than base" in text and "other table" not in text
    assert "per seed: s0 -0.050, s1 -0.050" in text                        # the pairs themselves
    # the transfer table pairs every split; the fog deltas are −0.05 too (test + 0.2 each)
    assert "| PhysDepth (attached) | 2 | **-0.050 ± 0.000** | **-0.050 ± 0.000** |" in text
    assert "| base | 0,1* |" in text                                      # the resumed seed is marked
    assert "*constant depth* | – | 0.680 | 0.690 |" in text and "0.490 | – |" in text
    png = plot_curves(results, tmp_path / "curves.png", {"night": 0.6})
    assert png.stat().st_size > 1000


def test_scratch_rows_pair_with_the_scratch_base_and_the_start_is_measured() -> None:
    results = [_run("base", 0, "night", 0.40), _run("base (scratch)", 0, "night", 0.52),
               _run("PhysDepth (detached) (scratch)", 0, "night", 0.47)]
    text = format_physics_report(results, ("night",), {"night": {"abs_rel": 0.68}})
    assert "PhysDepth (detached) (scratch) (vs base (scratch)): one seed (-0.050)" in text
    assert "base (scratch) vs base from the pretrained start: one seed (+0.120)" in text


def test_a_pair_across_code_versions_is_marked() -> None:
    same = {"code": {"commit": "a" * 40, "dirty": False}}
    results = [{**_run("base", 0, "night", 0.40), **same}, {**_run("PhysDepth (detached)", 0, "night", 0.35), **same},
               {k: v for k, v in _run("base", 1, "night", 0.40).items() if k != "code"},
               {**_run("PhysDepth mu fixed (detached)", 1, "night", 0.30), **same}]
    rows: dict[str, str] = {}
    for line in format_physics_report(results, ("night",), {"night": {"abs_rel": 0.68}}).splitlines():
        rows.setdefault(line.split(" | ")[0], line)                 # the main table's row, first
    assert rows["| PhysDepth (detached)"].rstrip().endswith("| -0.050 |")          # one code: a pair
    assert rows["| PhysDepth mu fixed (detached)"].rstrip().endswith("| -0.100 † |")  # base has no version


def test_records_without_a_code_version_are_refused_and_unknown_versions_never_pair(tmp_path) -> None:
    import json

    from physdepth.errors import UserError
    from physdepth.experiments.physics_report import load_records
    code = {"code": {"commit": "a" * 40, "dirty": False}}
    (tmp_path / "a.json").write_text(json.dumps({**_run("base", 0, "night", 0.4), **code}))
    assert [r["label"] for r in load_records(tmp_path)] == ["base"]
    no_code = {k: v for k, v in _run("PhysDepth (detached)", 0, "night", 0.3).items() if k != "code"}
    (tmp_path / "b.json").write_text(json.dumps(no_code))
    with pytest.raises(UserError) as err:
        load_records(tmp_path)
    assert str(tmp_path / "b.json") in str(err.value) and "'code'" in str(err.value)
    assert "\n" not in str(err.value)
    # Two records both without a commit (no git) are not the same version: None != None here.
    nogit = {"code": {"commit": None, "dirty": None}}
    text = format_physics_report([{**_run("base", 0, "night", 0.40), **nogit},
                                  {**_run("PhysDepth (detached)", 0, "night", 0.35), **nogit}],
                                 ("night",), {"night": {"abs_rel": 0.68}})
    assert "| -0.050 † |" in text


def test_pooled_verdict_rounds_the_unrounded_mean() -> None:
    """Night −0.0713 and fog −0.0720 (each printed −0.071, −0.072) pool to −0.0717: −0.072."""
    night = [-0.111464, -0.074819, -0.027706]
    fog = [-0.044860, -0.009726, -0.161562]
    results = []
    for cond, deltas in (("night", night), ("fog", fog)):
        for seed, d in enumerate(deltas):
            results += [_run("base", seed, cond, 0.4), _run("PhysDepth (detached)", seed, cond, 0.4 + d)]
    text = format_physics_report(results, ("night",), {"night": {"abs_rel": 0.68}})
    assert "not distinguishable from base: -0.071 ± 0.104" in text              # night alone
    line = next(l for l in text.splitlines() if "pooled over night, fog" in l)
    assert "(6 pairs; not a planned test): better than base: -0.072 ± 0.060" in line


def test_the_report_reads_another_transfer_table_when_named() -> None:
    results = [_run("base", 0, "night", 0.5), {**_run("base", 0, "night", 0.3), "table": "decide2"},
               {**_run("gated", 0, "night", 0.25), "table": "decide2"}]
    physics = format_physics_report(results, ("night",), {"night": {"abs_rel": 0.68}})
    decide2 = format_physics_report(results, ("night",), {"night": {"abs_rel": 0.68}}, table="decide2")
    assert "| gated |" not in physics and "| gated |" in decide2
    base_rows = lambda text: [ln for ln in text.splitlines() if ln.startswith("| base |")]  # noqa: E731
    assert "0.300" in base_rows(decide2)[0] and "0.300" not in base_rows(physics)[0]
