"""The vocabulary of `oprl bench`'s sections (bench.py, bench_envs.py, bench_population.py): a `Figure`
(median of repeats beside its limit), the `Sizes` of each measurement, and the helpers they share."""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from oprl_cli.config import RunConfig


@dataclass
class Figure:
    section: str
    name: str
    unit: str
    values: list[float]
    limit: str = ""
    """What the figure is measured against (the ratio's denominator), when it has one."""
    limit_value: float | None = None
    notes: str = ""

    @property
    def median(self) -> float:
        return float(statistics.median(self.values))

    @property
    def ratio(self) -> float | None:
        return self.median / self.limit_value if self.limit_value else None

    def row(self) -> dict[str, Any]:
        return {
            "section": self.section,
            "figure": self.name,
            "median": round(self.median, 4),
            "min": round(min(self.values), 4),
            "max": round(max(self.values), 4),
            "unit": self.unit,
            "repeats": len(self.values),
            "against": self.limit,
            "limit": None if self.limit_value is None else round(self.limit_value, 4),
            "ratio": None if self.ratio is None else round(self.ratio, 3),
            "notes": self.notes,
        }


@dataclass
class Sizes:
    """How much each measurement does (`quick` keeps the whole bench to a couple of minutes)."""

    repeats: int = 3
    env_steps: int = 20_000
    train_steps: int = 20_000
    doom_env_steps: int = 5_000
    doom_train_steps: int = 40_000
    doom_oprl_steps: int = 120_000
    """OP-RL's Doom loop: at M = 500 its first WeightUpdate comes after ~50-60k env steps, the next ones
    every M - K = 350 episodes (~35k env steps while the episodes are short)."""
    update_repeats: int = 200
    buffer_sizes: tuple[int, ...] = (100, 300, 1000, 3000)
    weight_updates: int = 200
    """Bradley-Terry steps per WeightUpdate phase (delivery's setting in experiments.toml)."""
    population_steps: int = 6_000
    """Env steps per member in the population section (learning starts at 1,000)."""
    sweep_budget: str = "paper"
    sweep_seeds: int = 3
    sweep_only: tuple[str, ...] = ()
    """The sweep section's `oprl compare baselines --env delivery` (default: the 45 paper children)."""

    @classmethod
    def quick(cls) -> Sizes:
        return cls(
            repeats=3,
            env_steps=5_000,
            train_steps=5_000,
            doom_env_steps=2_000,
            doom_train_steps=8_000,
            doom_oprl_steps=8_000,
            update_repeats=50,
            buffer_sizes=(100, 300, 1000, 3000),
            weight_updates=20,
            population_steps=2_000,
            sweep_budget="quick",
            sweep_seeds=1,
            sweep_only=("main:gamma0.95", "fixed:w0.5-0.5"),
        )


def median_time(fn: Callable[[], Any], repeats: int) -> list[float]:
    out = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        out.append(time.perf_counter() - start)
    return out


def delivery_cfg(sizes: Sizes, scheme: str, **overrides: Any) -> RunConfig:
    from oprl_cli.experiments import resolve  # experiments sits above the benches' vocabulary

    return resolve("delivery", "quick", {"scheme.name": scheme, "total_steps": sizes.train_steps, **overrides})
