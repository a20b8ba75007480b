"""`oprl bench`'s doom section, its balancer part: one OP-RL WeightUpdate on the committed Doom buffer with
each Doom grid's fit (issue 36: the balancer's cost on Doom)."""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path

from oprl_cli.bench_base import Figure, Sizes
from oprl_cli.config import RunConfig

BUFFER = Path(__file__).resolve().parent.parent / "results" / "doom" / "buffers" / "oprl-s1.npz"
"""A Doom OP-RL buffer (392 trajectories, 1,343 rewarding steps; results/doom/buffers/README.md)."""


CONTIGUOUS = ", channels_last=false"
"""The label of the WeightUpdate timed in the layout runs had before `RunConfig.channels_last`."""

GRIDS = ("oprl", "oprl-lbfgs")
"""Doom's OP-RL grids in experiments.toml: the Adam fit and the L-BFGS one (issue 35)."""


def _fit_seconds(cfg: RunConfig, repeats: int) -> tuple[list[float], dict[str, float]]:
    """Seconds of one WeightUpdate (`OPRL.update`: pairs, the fit, the diagnostics, the convex reference,
    retention) of a fresh net on the committed buffer with `cfg`'s OP-RL settings."""
    from oprl_cli.balance.probe import fresh_on_buffer
    from oprl_cli.registry import probe

    info = probe("doom")
    times, fits, metrics = [], [], {}
    for seed in range(repeats):
        scheme = fresh_on_buffer(cfg.scheme.oprl, info, BUFFER, seed, cfg.channels_last)
        start = time.perf_counter()
        metrics = scheme.update()
        times.append(time.perf_counter() - start)
        fits.append(metrics["perf/balancer_fit_seconds"])
    return times, {**metrics, "fit_share": sum(fits) / sum(times)}


def bench_doom_fit(sizes: Sizes) -> list[Figure]:
    import numpy as np
    import torch

    from oprl_cli.balance.probe import load_buffer
    from oprl_cli.experiments import expand

    buffer = load_buffer(BUFFER)
    size = f"{len(buffer):,} trajectories, {len(buffer.pack().actions):,} rewarding steps"
    figures: list[Figure] = []
    medians: dict[tuple[str, str], float] = {}
    before = torch.get_num_threads()
    try:
        runs = [(grid, "", cfg) for grid, cfg in expand("doom", "medium", 1, only=list(GRIDS))]
        first, first_cfg = runs[0][0], runs[0][2]
        if first_cfg.channels_last:  # the first grid's fit in the contiguous layout too (the same arithmetic)
            runs.append((first, CONTIGUOUS, dataclasses.replace(first_cfg, channels_last=False)))
        for grid, layout, cfg in runs:
            torch.set_num_threads(cfg.torch_threads)  # the trainer's threads: the balancer runs with them
            times, metrics = _fit_seconds(cfg, sizes.repeats)
            oprl = cfg.scheme.oprl
            fit = f"{oprl.optimizer}, {oprl.weight_updates} " + ("iterations" if oprl.optimizer == "lbfgs" else "steps")
            evaluations = metrics.get("balancer/fit_evaluations")
            figures.append(
                Figure(
                    "doom",
                    f"OP-RL WeightUpdate on the committed Doom buffer, grid {grid} ({fit}{layout})",
                    "s",
                    times,
                    notes=f"{size}; {cfg.torch_threads} torch threads"
                    + (f"; {evaluations:.0f} loss evaluations" if evaluations else "")
                    + f"; the fit itself {metrics['fit_share']:.0%} of it (the rest: pairs, diagnostics, reference)",
                )
            )
            medians[grid, layout] = float(np.median(times))
    finally:
        torch.set_num_threads(before)
    if (first, CONTIGUOUS) in medians:
        figures.append(
            Figure(
                "doom",
                f"OP-RL WeightUpdate speed-up, grid {first}: channels_last over channels_last=false",
                "ratio",
                [medians[first, CONTIGUOUS] / medians[first, ""]],
                notes="medians of the WeightUpdates above",
            )
        )
    return figures
