"""Interval estimates over seeds, the way rliable defines them (Agarwal et al., "Deep Reinforcement
Learning at the Edge of the Statistical Precipice", NeurIPS 2021): the mean, the interquartile mean (IQM,
the mean of the middle 50% of runs), 95% percentile-bootstrap confidence intervals, and the probability
of improvement P(X > Y). With one task per table the stratified bootstrap of rliable is the plain
bootstrap over runs (seeds). scipy's `bootstrap` does the resampling (rliable itself pins old arch and
seaborn releases, so it is not a dependency). A percentile interval of the mean never leaves the range
of the data: a count's interval never goes below 0.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable, Sequence

import numpy as np
from scipy import stats

MISSING = "—"
RESAMPLES = 2000
LEVEL = 0.95


def iqm(values: Sequence[float]) -> float:
    """Interquartile mean: the mean after dropping the lowest and highest 25% of runs."""
    x = np.asarray(values, dtype=float)
    return float(stats.trim_mean(x, 0.25)) if len(x) else float("nan")


def bootstrap_ci(
    values: Sequence[float], statistic: Callable[[np.ndarray], float] = np.mean, level: float = LEVEL, seed: int = 0
) -> tuple[float, float]:
    """Percentile-bootstrap interval of `statistic` over the runs (nan for fewer than 2 runs; a point
    when all runs agree). Seeded: the same runs always give the same interval."""
    x = np.asarray(values, dtype=float)
    if len(x) < 2:
        return float("nan"), float("nan")
    if np.all(x == x[0]):
        return float(x[0]), float(x[0])
    res = stats.bootstrap(
        (x,),
        lambda s, axis=-1: np.apply_along_axis(statistic, axis, s),
        confidence_level=level,
        n_resamples=RESAMPLES,
        method="percentile",
        random_state=np.random.default_rng(seed),
        vectorized=True,
    )
    return float(res.confidence_interval.low), float(res.confidence_interval.high)


def probability_of_improvement(x: Sequence[float], y: Sequence[float]) -> float:
    """P(X > Y) + P(X = Y) / 2 over all pairs of runs (the Mann-Whitney U statistic / (n m))."""
    a, b = np.asarray(x, dtype=float)[:, None], np.asarray(y, dtype=float)[None, :]
    if a.size == 0 or b.size == 0:
        return float("nan")
    return float(np.mean((a > b) + 0.5 * (a == b)))


def fmt_interval(values: Sequence[float]) -> str:
    """`mean [low, high]` (95% bootstrap CI of the mean); `mean` alone for one run; — for none."""
    if len(values) == 0:
        return MISSING
    mean = float(np.mean(values))
    low, high = bootstrap_ci(values)
    return f"{mean:.2f}" if math.isnan(low) else f"{mean:.2f} [{low:.2f}, {high:.2f}]"


def fmt_iqm(values: Sequence[float]) -> str:
    return MISSING if len(values) == 0 else f"{iqm(values):.2f}"


def fmt_probability(x: Sequence[float], y: Sequence[float]) -> str:
    p = probability_of_improvement(x, y)
    return MISSING if math.isnan(p) else f"{p:.2f}"


def band(per_seed: np.ndarray, level: float = LEVEL, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Curves [seeds, points] with NaN where a seed has no value: the mean over seeds and a percentile-
    bootstrap band of it per point (resampling seeds), which stays inside the values' range."""
    arr = np.asarray(per_seed, dtype=float)
    with warnings.catch_warnings(), np.errstate(invalid="ignore"):
        warnings.simplefilter("ignore", RuntimeWarning)  # points no seed reached
        mean = np.nanmean(arr, axis=0)
        if arr.shape[0] < 2:
            return mean, mean.copy(), mean.copy()
        rng = np.random.default_rng(seed)
        idx = rng.integers(0, arr.shape[0], size=(RESAMPLES, arr.shape[0]))
        means = np.nanmean(arr[idx], axis=1)  # [resamples, points]
        low = np.nanpercentile(means, 100 * (1 - level) / 2, axis=0)
        high = np.nanpercentile(means, 100 * (1 + level) / 2, axis=0)
    return mean, low, high
