"""The seed statistics (physdepth.experiments.seeds) that bench/noise_floor.py and the reports
read seed counts and intervals from: the Student-t quantile, the power formula and the interval
sizing, against published values and against a simulation; and noise_floor's pairing."""
from __future__ import annotations

import importlib.util
import math
import random
from pathlib import Path

import pytest

BENCH = Path(__file__).resolve().parents[1] / "bench" / "noise_floor.py"
spec = importlib.util.spec_from_file_location("noise_floor", BENCH)
nf = importlib.util.module_from_spec(spec)
spec.loader.exec_module(nf)
import physdepth.experiments.seeds as st  # noqa: E402

# t(0.975) from the standard tables
T975 = {1: 12.706, 2: 4.303, 3: 3.182, 4: 2.776, 5: 2.571, 9: 2.262, 10: 2.228, 12: 2.179,
        20: 2.086, 30: 2.042, 60: 2.000}


@pytest.mark.parametrize("df", sorted(T975))
def test_t_quantile_matches_the_tables(df: int) -> None:
    assert st.t_quantile_975(df) == pytest.approx(T975[df], abs=6e-4)


def test_t_coverage_is_a_distribution_function() -> None:
    for df in (1, 2, 7, 8):
        values = [st.t_two_sided_coverage(t, df) for t in (0.0, 0.5, 1.0, 2.0, 5.0, 500.0)]
        assert values[0] == pytest.approx(0.0) and values[-1] > 0.99
        assert values == sorted(values)
    assert st.t_two_sided_coverage(1.0, 1) == pytest.approx(0.5)     # Cauchy: P(|T| <= 1) = 1/2


def test_pairs_for_power_gives_the_asked_power_in_a_simulation() -> None:
    sd, effect = 0.057, 0.05
    n = st.pairs_for_power(sd, effect)
    assert n == 13                    # the count the training issue quotes for sd 0.057, effect 0.05
    rng = random.Random(0)
    t = st.t_quantile_975(n - 1)

    def rejects(k: int) -> bool:
        d = [rng.gauss(effect, sd) for _ in range(k)]
        m = sum(d) / k
        s = math.sqrt(sum((x - m) ** 2 for x in d) / (k - 1))
        return abs(m) / (s / math.sqrt(k)) > st.t_quantile_975(k - 1)
    power = sum(rejects(n) for _ in range(4000)) / 4000
    power_less = sum(rejects(n - 2) for _ in range(4000)) / 4000
    assert 0.78 <= power <= 0.88 and power_less < 0.8
    assert t > 2.0


def test_pairs_for_interval_is_the_smallest_n() -> None:
    sd, h = 0.05, 0.03
    n = st.pairs_for_interval(sd, h)
    assert st.t_quantile_975(n - 1) * sd / math.sqrt(n) <= h
    assert st.t_quantile_975(n - 2) * sd / math.sqrt(n - 1) > h


def test_paired_matches_rows_by_seed_condition_and_start() -> None:
    def rec(label, seed, value, cond="night", scratch=False):
        return {"label": label, "seed": seed, "condition": cond, "scratch": scratch,
                "test": {"abs_rel": value}, "code": {"commit": "x"}}
    records = [rec("base", 0, 0.5), rec("base", 1, 0.6), rec("row", 1, 0.55), rec("row", 0, 0.45),
               rec("row", 2, 0.1), rec("base", 0, 9.0, cond="fog"), rec("base", 0, 9.0, scratch=True)]
    pairs = nf.paired(records, "night", "row", "base")
    assert [p["seed"] for p in pairs] == [0, 1]
    assert [round(p["diff"], 6) for p in pairs] == [-0.05, -0.05]
    summary = nf.summarise("x", pairs)
    assert summary["sd"] == pytest.approx(0.0, abs=1e-12) and summary["records_without_code"] == 0


def test_mean_ci_uses_students_t_beyond_the_table() -> None:
    values = [0.1 * i for i in range(11)]                 # df 10: t = 2.228, not the normal 1.96
    mean, half = st.mean_ci(values)
    sd = math.sqrt(sum((v - mean) ** 2 for v in values) / 10)
    assert half == pytest.approx(2.2281 * sd / math.sqrt(11), rel=1e-4)
    assert st.mean_ci([0.1, 0.3])[1] == pytest.approx(12.706 * math.sqrt(0.02) / math.sqrt(2))


def _bench(name: str):
    path = BENCH.parent / f"{name}.py"
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_noise_by_sequence_tells_a_global_shift_from_a_few_scenes() -> None:
    nbs = _bench("noise_by_sequence")
    names = [f"seq{s:03d}/{i:06d}" for s in (48, 49, 50) for i in range(4)]
    base = [(n, 0.3 + 0.01 * k) for k, n in enumerate(names)]
    shifted = [(n, v - 0.05) for n, v in base]                       # better everywhere by 0.05
    one_scene = [(n, v - (0.15 if n.startswith("seq048") else 0.0)) for n, v in base]
    glob = nbs.pair_summary(shifted, base, first=4)
    assert glob["diff_all"] == pytest.approx(-0.05) and glob["sd_across_sequences"] == pytest.approx(0, abs=1e-12)
    assert glob["sequences"] == 3 and glob["images"] == 12
    local = nbs.pair_summary(one_scene, base, first=4)
    assert local["diff_first"] == pytest.approx(-0.15) and local["diff_all"] == pytest.approx(-0.05)
    assert local["sd_across_sequences"] == pytest.approx(0.0866, abs=1e-4)   # sd of (-0.15, 0, 0)
    with pytest.raises(AssertionError, match="different images"):
        nbs.pair_summary(shifted[1:], base[1:][::-1], first=4)
