"""isapf.stats against known cases: Wilson intervals, t quantiles, Kaplan-Meier medians."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from isapf import stats


def test_wilson_all_none_half_completed():
    z2 = stats.Z95**2
    assert stats.wilson(10, 10) == pytest.approx((10 / (10 + z2), 1.0))  # n / (n + z^2)
    assert stats.wilson(0, 10) == pytest.approx((0.0, z2 / (10 + z2)))
    assert stats.wilson(5, 10) == pytest.approx((0.236593, 0.763407), abs=1e-6)
    assert stats.wilson(1, 1) == pytest.approx((1 / (1 + z2), 1.0))
    assert stats.wilson(0, 0) is None
    with pytest.raises(ValueError):
        stats.wilson(3, 2)


def test_wilson_covers_a_seeded_binomial_about_95_percent():
    gen = np.random.default_rng(12345)
    p, n, trials = 0.3, 40, 4000
    ks = gen.binomial(n, p, trials)
    cover = np.mean([lo <= p <= hi for lo, hi in (stats.wilson(int(k), n) for k in ks)])
    assert 0.93 <= cover <= 0.97, cover


@given(st.integers(1, 500).flatmap(lambda n: st.tuples(st.integers(0, n), st.just(n))))
def test_wilson_is_an_interval_around_the_fraction(kn):
    k, n = kn
    lo, hi = stats.wilson(k, n)
    assert 0.0 <= lo <= k / n <= hi <= 1.0


def test_t95_against_scipy():
    sp = pytest.importorskip("scipy.stats")
    for df in [*range(1, 60), 80, 100, 200, 1000, 10**6]:
        assert stats.t95(df) == pytest.approx(sp.t.ppf(0.975, df), rel=2e-6), df
    with pytest.raises(ValueError):
        stats.t95(0)


def test_mean_ci_known_case_and_small_samples():
    m = stats.mean_ci([1, 2, 3, 4, 5])
    s = math.sqrt(2.5)
    h = 2.776445 * s / math.sqrt(5)
    assert m["n"] == 5 and m["mean"] == 3.0 and m["median"] == 3.0
    assert m["std"] == pytest.approx(s)
    assert m["ci95"] == pytest.approx([3 - h, 3 + h], rel=1e-6)
    assert stats.mean_ci([]) == {"n": 0, "mean": None, "std": None, "median": None, "ci95": None}
    one = stats.mean_ci([7.0])
    assert one["mean"] == 7.0 and one["ci95"] is None and one["std"] is None


def test_kaplan_meier_median_hand_computed_censored_case():
    # times and whether the mission completed there (False: censored, e.g. capped)
    t = [2, 3, 3, 5, 6, 8, 8, 10]
    e = [True, True, False, True, False, True, True, False]
    # by hand: S(2) = 7/8 = 0.875; S(3) = 0.875 * 6/7 = 0.75 (7 at risk, 1 event, 1 censored);
    # S(5) = 0.75 * 4/5 = 0.6; S(8) = 0.6 * (1 - 2/3) = 0.2 -> the median is 8
    times, surv = stats.kaplan_meier(t, e)
    assert list(times) == [2, 3, 5, 8]
    assert surv == pytest.approx([0.875, 0.75, 0.6, 0.2])
    assert stats.km_median(t, e) == 8.0
    # the naive median of the completed missions' times is 5 (2, 3, 5, 8, 8)
    assert float(np.median([x for x, d in zip(t, e) if d])) == 5.0


def test_kaplan_meier_not_reached_when_most_are_censored():
    assert stats.km_median([1, 5, 5, 5], [True, False, False, False]) is None
    assert stats.km_median([], []) is None


@given(st.lists(st.integers(1, 2000), min_size=1, max_size=60))
def test_kaplan_meier_without_censoring_is_the_lower_median(times):
    want = sorted(times)[math.ceil(len(times) / 2) - 1]
    assert stats.km_median(times, [True] * len(times)) == want


def _row(steps, completed, capped=None, crb=1.0):
    return {
        "steps": steps,
        "completed": completed,
        "capped": (not completed) if capped is None else capped,
        "crb_min": crb,
        "crb_mean": 2 * crb,
        "final_error": 0.5,
    }


def test_cell_stats_all_completed():
    s = stats.cell_stats([_row(x, True) for x in (100, 200, 300, 400)])
    assert s["completed"] == 4 and s["capped"] == 0 and s["capped_frac"] == 0.0
    assert s["completed_ci95"][1] == 1.0
    assert s["steps_completed"]["mean"] == 250.0 and s["steps_completed"]["n"] == 4
    assert s["steps_km_median"] == 200.0 and s["steps_km_median_reached"] is True
    assert s["final_rmse"]["rmse"] == pytest.approx(0.5)


def test_cell_stats_none_completed_never_averages_capped_missions():
    s = stats.cell_stats([_row(1500, False) for _ in range(5)])
    assert s["completed"] == 0 and s["capped"] == 5 and s["completed_ci95"][0] == 0.0
    assert s["steps_completed"] == {"n": 0, "mean": None, "std": None, "median": None, "ci95": None}
    assert s["steps_km_median"] is None and s["steps_km_median_reached"] is False
    assert s["crb_min_completed"]["n"] == 0


def test_cell_stats_mixed_uses_completed_only_for_durations():
    rows = [_row(500, True), _row(700, True), _row(1500, False), _row(600, True)]
    s = stats.cell_stats(rows)
    assert s["steps_completed"]["mean"] == 600.0  # the capped 1500 is not averaged in
    assert s["steps_km_median"] == 600.0  # S(500)=.75, S(600)=.5
    assert s["capped"] == 1
