"""Interval estimates (oprl_cli/stats.py) on samples with known answers."""

import math

import numpy as np
import pytest

from oprl_cli.stats import band, bootstrap_ci, fmt_interval, iqm, probability_of_improvement


def test_iqm_drops_the_outer_quarters():
    assert iqm([1.0, 2.0, 3.0, 100.0]) == 2.5
    assert iqm(list(range(8))) == np.mean([2, 3, 4, 5])


def test_probability_of_improvement_counts_ties_as_half():
    assert probability_of_improvement([2, 3], [1, 3]) == 0.625  # (1 + 0 + 1 + 0.5) / 4
    assert probability_of_improvement([12] * 3, [0] * 3) == 1.0
    assert probability_of_improvement([5, 5], [5, 5]) == 0.5


def test_bootstrap_interval_degenerate_cases_and_determinism():
    assert all(math.isnan(v) for v in bootstrap_ci([7.0]))
    assert bootstrap_ci([5.0, 5.0, 5.0]) == (5.0, 5.0)
    assert bootstrap_ci([1.0, 4.0, 9.0]) == bootstrap_ci([1.0, 4.0, 9.0])
    assert fmt_interval([]) == "—" and fmt_interval([3.0]) == "3.00"


def test_a_count_interval_never_leaves_the_datas_range():
    """The t interval of (0, 0, 13) goes below 0 deliveries; the percentile bootstrap cannot."""
    low, high = bootstrap_ci([0.0, 0.0, 13.0])
    assert 0.0 <= low < np.mean([0.0, 0.0, 13.0]) < high <= 13.0
    curves = np.array([[0.0, 1.0, np.nan], [0.0, 12.0, 5.0], [1.0, 0.0, 3.0]])
    mean, lo, hi = band(curves)
    assert np.all(lo >= np.nanmin(curves, axis=0)) and np.all(hi <= np.nanmax(curves, axis=0))
    assert np.all(lo <= mean) and np.all(mean <= hi)


def test_bootstrap_interval_covers_a_known_mean_about_95_percent_of_the_time():
    rng = np.random.default_rng(0)
    covered = 0
    for i in range(200):
        sample = rng.normal(5.0, 1.0, 20)
        low, high = bootstrap_ci(sample, seed=i)
        covered += low <= 5.0 <= high
    assert covered / 200 == pytest.approx(0.95, abs=0.04)  # percentile intervals run a little narrow at n = 20
