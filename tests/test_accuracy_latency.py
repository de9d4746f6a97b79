"""Issue 16's accuracy condition as bench/accuracy_latency.py judges it."""
from __future__ import annotations

import importlib.util
import math
import statistics
from pathlib import Path

import pytest

BENCH = Path(__file__).resolve().parents[1] / "bench" / "accuracy_latency.py"


@pytest.fixture(scope="module")
def al():
    spec = importlib.util.spec_from_file_location("accuracy_latency", BENCH)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


REF = {0: 0.30, 1: 0.34, 2: 0.32}     # mean 0.32, sample std 0.02


def test_paired_delta_and_interval(al):
    cand = {0: 0.32, 1: 0.37, 2: 0.36}
    out = al.against_reference(cand, REF)
    diffs = [0.02, 0.03, 0.04]
    assert out["paired_seeds"] == [0, 1, 2]
    assert out["delta"] == pytest.approx(0.03)
    # 95 % t-interval with 2 degrees of freedom, sample std (ddof = 1)
    assert out["delta_ci95"] == pytest.approx(4.303 * statistics.stdev(diffs) / math.sqrt(3))
    assert out["verdict"] == "worse"          # mean 0.35 > 0.32 + 0.02, interval above 0


def test_verdicts(al):
    assert al.against_reference({0: 0.31, 1: 0.35, 2: 0.31}, REF)["verdict"] == "within spread"
    # inside the spread on the mean, but worse by the same amount on every seed: a paired loss
    assert al.against_reference({0: 0.31, 1: 0.35, 2: 0.33}, REF)["verdict"] == "worse"
    assert al.against_reference({0: 0.20, 1: 0.25, 2: 0.22}, REF)["verdict"] == "better"
    # one paired seed is not a spread
    assert al.against_reference({0: 0.10}, REF)["verdict"] == "too few seeds"
