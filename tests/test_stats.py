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


def test_bootstrap_interval_degenerate_cases():
    assert all(math.isnan(v) for v in bootstrap_ci([7.0]))
    assert bootstrap_ci([5.0, 5.0, 5.0]) == (5.0, 5.0)
    assert fmt_interval([]) == "—" and fmt_interval([3.0]) == "3.00"


def test_a_bootstrap_interval_of_three_runs_is_the_exact_bootstrap_distributions_quantiles():
    """Three runs have 27 equally likely resamples; the mean's 2.5% and 97.5% quantiles over them are the
    smallest and largest value (each resample of one value thrice has mass 1/27 = 3.7% > 2.5%)."""
    import itertools

    runs = [1.0, 4.0, 9.0]
    means = np.array([np.mean(r) for r in itertools.product(runs, repeat=3)])
    exact = (np.quantile(means, 0.025, method="inverted_cdf"), np.quantile(means, 0.975, method="inverted_cdf"))
    assert exact == (1.0, 9.0)
    for seed in (0, 1, 2):
        assert bootstrap_ci(runs, seed=seed) == exact


def test_the_interval_depends_on_its_seed_only_not_on_the_global_random_state():
    """Tables rebuild byte for byte: an interval is a function of the runs and its seed."""
    import random

    sample = np.random.default_rng(3).normal(5.0, 1.0, 20)
    first = bootstrap_ci(sample)
    np.random.seed(123)
    random.seed(123)
    np.random.random(1000)
    assert bootstrap_ci(sample) == first
    assert bootstrap_ci(sample, seed=1) != first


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


def test_learning_curves_bin_each_seeds_history_and_band_the_seeds_inside_their_range():
    """The data behind Figs. 6a/6b/8: planted histories of 2 seeds, 4 bins of 100 env steps each."""
    import dataclasses

    import pandas as pd

    from oprl_cli.collect import Cell
    from oprl_cli.config import RunConfig
    from oprl_cli.tables.figures import learning_curves

    histories = {  # (step, value): seed a climbs 0 -> 3, seed b stays at 1; bin 3 of seed b has no point
        "a": [(10, 0.0), (60, 0.0), (150, 1.0), (250, 2.0), (399, 3.0)],
        "b": [(20, 1.0), (120, 1.0), (180, 1.0), (240, 1.0)],
    }

    class Planted:
        def metric_history(self, run_id, metric):
            assert metric == "rollout/deliveries"
            return histories[run_id]

        def metric_windows(self, run_id, metric, total, n):
            return None  # a source that keeps no window statistics: the curve bins its history

    cfg = dataclasses.replace(RunConfig(), total_steps=400)
    cell = Cell("main", "gamma0.95", [cfg, cfg], pd.DataFrame({"run_id": ["a", "b"]}))
    empty = Cell("fixed", "w0.5-0.5", [cfg], pd.DataFrame({"run_id": []}))
    curves = learning_curves(Planted(), [cell, empty], "rollout/deliveries", bins=4)
    assert list(curves) == ["main gamma0.95"]  # a cell without runs draws no curve
    x, mean, low, high = curves["main gamma0.95"]
    np.testing.assert_allclose(x, [50, 150, 250, 350])
    np.testing.assert_allclose(mean, [0.5, 1.0, 1.5, 3.0])  # bin 3: seed a alone
    assert np.all(low <= mean) and np.all(mean <= high)
    assert np.all(low >= [0, 1, 1, 3]) and np.all(high <= [1, 1, 2, 3])  # inside the seeds' range per bin
