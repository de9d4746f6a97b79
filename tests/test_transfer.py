"""The scene-type transfer study (physdepth/experiments/transfer.py) at a toy budget: one row
trained on two scene types, scored on every scene type x condition, resumed without training,
the tables marked with what each model saw, and `ablate --scenes` reaching the data."""
from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

import physdepth.experiments.ablation as ablate
import physdepth.experiments.transfer as transfer
from physdepth.data.synth.scenes import SCENE_TYPES
from physdepth.experiments.ablation import BASE, Budget

sys.path.insert(0, str(Path(__file__).parent))
from test_ablate import SMALL_DATA, _no_training, _train_in_this_process  # noqa: E402

TOY = Budget(steps=2, height=32, width=96, seeds=(0,), **SMALL_DATA)


@pytest.fixture(scope="module")
def studied(tmp_path_factory):
    """base trained on rural+tunnel at night, two steps, scored on 1-image sets."""
    out = tmp_path_factory.mktemp("transfer")
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(transfer, "SCORE_CLIPS", 1)
        mp.setattr(transfer, "SCORE_FRAMES", 3)
        mp.setattr(transfer, "TRANSFER_ROWS", (("base", BASE),))
        mp.setattr(ablate.subprocess, "run", _train_in_this_process)
        budget = Budget(**{**TOY.__dict__, "record": str(out / "record")})
        summary = transfer.run_transfer(out, budget, ("rural+tunnel",), ("night",), jobs=1, threads=1,
                                        log=lambda line: None)
    return out, budget, summary


def test_every_cell_is_scored_and_the_references_beside_them(studied) -> None:
    out, budget, summary = studied
    cells = {transfer.cell(s, c) for s in SCENE_TYPES for c in transfer.SCORE_CONDITIONS}
    (result,) = summary["results"]
    assert result["scenes"] == "rural+tunnel" and result["label"] == "base"
    assert set(result["scene_transfer"]) == cells
    assert set(summary["references"]["constant"]) == cells == set(summary["references"]["dcp"])
    assert result["code"]["commit"]            # the code version it was trained and scored with
    on_disk = json.loads((out / "transfer.json").read_text())
    assert on_disk["results"][0]["scene_transfer"] == result["scene_transfer"]
    record = json.loads((Path(budget.record) / "night-rural-tunnel-transfer-base-s0.json").read_text())
    assert record["scene_transfer"] == result["scene_transfer"]


def test_the_training_data_hold_the_named_scene_types_and_the_scored_streets_are_new(studied) -> None:
    out, budget, _ = studied
    train = out / "data" / "night-rural-tunnel-96x32"
    kinds = {json.loads(m.read_text())["scene"] for m in train.glob("seq*/meta.json")}
    assert kinds == {"rural", "tunnel"}
    score = out / "data" / "score-rural-night-96x32"
    assert json.loads((score / "seq000" / "meta.json").read_text())["scene"] == "rural"
    scored = np.asarray(Image.open(score / "seq000" / "rgb" / "000001.png"))
    for png in train.glob("seq*/rgb/*.png"):
        assert not np.array_equal(np.asarray(Image.open(png)), scored), png


def test_a_cell_is_the_metric_of_the_trained_model_on_that_set(studied) -> None:
    from physdepth.runtime import load as runtime_load
    out, budget, summary = studied
    (result,) = summary["results"]
    model = runtime_load.load(out / "runs" / "night-rural-tunnel-transfer-base-s0")
    root = out / "data" / "score-canyon-fog-96x32"
    again = ablate._score(model, root, "test", budget)
    assert again["abs_rel"] == pytest.approx(result["scene_transfer"]["canyon fog"]["abs_rel"], rel=1e-6)
    const = summary["references"]["constant"]["canyon fog"]["abs_rel"]
    assert const == pytest.approx(ablate.constant_reference(root, budget)["abs_rel"], rel=1e-6)


def test_a_second_call_trains_nothing_and_gives_the_same_table(studied, monkeypatch) -> None:
    out, budget, summary = studied
    monkeypatch.setattr(transfer, "SCORE_CLIPS", 1)
    monkeypatch.setattr(transfer, "SCORE_FRAMES", 3)
    monkeypatch.setattr(transfer, "TRANSFER_ROWS", (("base", BASE),))
    monkeypatch.setattr(ablate.subprocess, "run", _no_training)
    again = transfer.run_transfer(out, budget, ("rural+tunnel",), ("night",), jobs=1, threads=1,
                                  log=lambda line: None)
    assert again["results"][0]["scene_transfer"] == summary["results"][0]["scene_transfer"]
    assert transfer.format_transfer(again) == transfer.format_transfer(summary)


def test_the_table_marks_the_scene_types_a_model_was_trained_on(studied) -> None:
    _, _, summary = studied
    text = transfer.format_transfer(summary)
    night = text.split("**Scored in night**")[1].split("**Scored in")[0]
    row = next(line for line in night.splitlines() if line.startswith("| base |"))
    cells = [c.strip() for c in row.strip("|").split("|")][3:]
    marked = {s for s, c in zip(SCENE_TYPES, cells) if c.endswith("*")}
    assert marked == {"rural", "tunnel"}
    value = summary["results"][0]["scene_transfer"]["rural night"]["abs_rel"]
    assert cells[SCENE_TYPES.index("rural")] == f"{value:.3f}*"
    assert sum(line.startswith("| constant map |") for line in text.splitlines()) == len(transfer.SCORE_CONDITIONS)


def test_seeds_of_one_model_are_one_row_with_their_mean(studied) -> None:
    _, _, summary = studied
    (run,) = summary["results"]
    other = json.loads(json.dumps(run))
    other["seed"] = 1
    for scores in other["scene_transfer"].values():
        scores["abs_rel"] += 0.1
    text = transfer.format_transfer({**summary, "results": [run, other]})
    night = text.split("**Scored in night**")[1].split("**Scored in")[0]
    (row,) = [line for line in night.splitlines() if line.startswith("| base |")]
    cells = [c.strip() for c in row.strip("|").split("|")]
    assert cells[2] == "2"
    mean = run["scene_transfer"]["canyon night"]["abs_rel"] + 0.05
    assert cells[3] == f"{mean:.3f}"


def test_ablate_scenes_names_its_data_and_runs_apart_from_the_canyon(tmp_path) -> None:
    row = ablate.select("night:main:base")[0]
    assert ablate._row_dir(tmp_path, row, 0).name == "night-main-base-s0"      # recorded names kept
    assert ablate._row_dir(tmp_path, row, 0, "mix").name == "night-mix-main-base-s0"
    budget = Budget(height=16, width=48, sequences=3, frames=3, scenes="curve")
    root = ablate.prepare_data(tmp_path, "fog", budget)
    assert root.name == "fog-curve-48x16"
    assert {json.loads(m.read_text())["scene"] for m in root.glob("seq*/meta.json")} == {"curve"}


def test_ablate_refuses_an_unknown_scene_type_before_writing(tmp_path, capsys) -> None:
    from physdepth.cli import main
    code = main(["ablate", "--out", str(tmp_path / "a"), "--rows", "night:main:base", "--scenes", "moon"])
    assert code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "moon" in err[0]
    assert not (tmp_path / "a").exists()
