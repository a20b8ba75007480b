"""Learning curves over seeds with bootstrap bands (stats.band), as figures."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from oprl_cli.collect import Cell
from oprl_cli.stats import band
from oprl_cli.tracking import RunSource, window_stats


def learning_curves(
    tracker: RunSource, cells: list[Cell], metric: str, bins: int = 40
) -> dict[str, tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]]:
    """Per cell: bin centres, mean over seeds of the per-seed binned metric, and its 95% bootstrap band
    (stats.band: resampled seeds, inside the metric's range)."""
    curves = {}
    for cell in cells:
        if not len(cell.runs):
            continue
        total = cell.configs[0].total_steps
        edges = np.linspace(0, total, bins + 1)
        per_seed = [binned(tracker, run_id, metric, total, bins)[0] for run_id in cell.runs["run_id"]]
        mean, low, high = band(np.array(per_seed))
        curves[f"{cell.grid} {cell.setting}"] = ((edges[:-1] + edges[1:]) / 2, mean, low, high)
    return curves


def binned(tracker: RunSource, run_id: str, metric: str, total: int, n: int) -> tuple[np.ndarray, bool]:
    """The mean of one run's logged `metric` points in each of `n` equal windows of its `total` env steps
    (`tracking.window_stats`; NaN where a window has none), and whether it is exact: False when the run
    comes from an archive that kept only a sample of the history (then the means are over that sample:
    ~200 evenly spaced points, the last 20, the minimum and the maximum)."""
    stats = tracker.metric_windows(run_id, metric, total, n)
    exact = stats is not None
    counts, sums = stats if stats is not None else window_stats(tracker.metric_history(run_id, metric), total, n)
    with np.errstate(invalid="ignore", divide="ignore"):
        means: np.ndarray = sums / counts
    return means, exact


def plot_curves(
    curves: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]], title: str, ylabel: str, path: Path
) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.2))
    for label, (x, mean, low, high) in curves.items():
        ax.plot(x, mean, label=label)
        ax.fill_between(x, low, high, alpha=0.2)
    ax.set_xlabel("env steps")
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.grid(alpha=0.3)
    if curves:
        ax.legend(fontsize=8)
    else:
        ax.text(0.5, 0.5, "no finished runs", ha="center", transform=ax.transAxes)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
