"""The runs in the store and the children the grids expect of them, matched by config hash; the
statistics the tables print. Shared by `tables` and `ablation`."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pandas as pd

from oprl_cli.config import RunConfig
from oprl_cli.experiments import expand
from oprl_cli.runner import experiment_name
from oprl_cli.stats import MISSING
from oprl_cli.tracking import RunSource

__all__ = ["MISSING", "Cell", "Collected", "collect"]
RUN_COLUMNS = (
    "run_id",
    "run_name",
    "status",
    "scheme",
    "setting",
    "seed",
    "budget",
    "config_hash",
    "start_time",
    "env_steps",
    "wall_s",
    "sps",
)


# --- runs in the store ---------------------------------------------------------------------------


def runs_frame(
    tracker: RunSource, env: str, budget: str | None = None, status: str | None = "FINISHED"
) -> pd.DataFrame:
    """One row per child run of `env`: tags, wall time, env steps/s and every `eval/` metric."""
    rows = []
    for run in tracker.search_runs(experiment_name(env)):
        tags, metrics = run.data.tags, run.data.metrics
        if "config_hash" not in tags:  # a sweep's parent run
            continue
        if budget and tags.get("budget") != budget or status and run.info.status != status:
            continue
        row = {
            "run_id": run.info.run_id,
            "run_name": run.info.run_name,
            "status": run.info.status,
            "scheme": tags.get("scheme"),
            "setting": tags.get("setting"),
            "seed": int(tags.get("seed", -1)),
            "budget": tags.get("budget"),
            "config_hash": tags["config_hash"],
            "start_time": run.info.start_time,
            "env_steps": int(tags.get("env_steps", 0)),
            "wall_s": round(metrics.get("perf/wall_seconds", float("nan")), 1),
            "sps": round(metrics.get("perf/mean_sps", float("nan"))),
        }
        row.update({k.removeprefix("eval/"): v for k, v in sorted(metrics.items()) if k.startswith("eval/")})
        rows.append(row)
    if not rows:
        return pd.DataFrame(columns=list(RUN_COLUMNS))
    return pd.DataFrame(rows).sort_values(["scheme", "setting", "seed"]).reset_index(drop=True)


def summary_frame(runs: pd.DataFrame, objectives: tuple[str, ...]) -> pd.DataFrame:
    """Mean, min and max over seeds of each objective's greedy count, per scheme and setting."""
    cols = [o for o in objectives if o in runs.columns]
    out = runs.groupby(["scheme", "setting"])[cols].agg(["mean", "min", "max"])
    out.columns = [f"{o} {stat}" for o, stat in out.columns]
    out.insert(0, "seeds", runs.groupby(["scheme", "setting"]).size())
    return out.reset_index()


# --- statistics ----------------------------------------------------------------------------------


# --- the expected children and the runs found for them --------------------------------------------


@dataclass
class Cell:
    """One (grid, setting): its expected configs and the FINISHED runs found for them."""

    grid: str
    setting: str
    configs: list[RunConfig]
    runs: pd.DataFrame

    @property
    def missing(self) -> list[str]:
        found = set(self.runs["config_hash"]) if len(self.runs) else set()
        return [c.run_name for c in self.configs if c.config_hash not in found]

    def values(self, metric: str) -> list[float]:
        return [] if metric not in self.runs else [v for v in self.runs[metric].tolist() if not pd.isna(v)]

    def median_run(self, metric: str) -> pd.Series:
        """The run whose `metric` is nearest the median over this cell's runs (the lowest seed of a tie):
        a typical run's trace for a table or figure, not an arbitrary seed's (issue 35)."""
        values = self.runs[metric].astype(float)
        distance = (values - values.median()).abs().fillna(float("inf"))
        chosen: pd.Series = self.runs.assign(_distance=distance).sort_values(["_distance", "seed"]).iloc[0]
        return chosen.drop("_distance")


@dataclass
class Collected:
    env: str
    budget: str
    cells: dict[tuple[str, str], Cell]
    notes: list[str] = field(default_factory=list)

    def cell(self, grid: str, setting: str) -> Cell | None:
        return self.cells.get((grid, setting))

    def grid(self, grid: str) -> list[Cell]:
        return [c for (g, _), c in self.cells.items() if g == grid]


def collect(
    tracker: RunSource,
    env: str,
    budget: str,
    experiments: Path | None = None,
    overrides: dict[str, Any] | None = None,
    comparison: str = "baselines",
    seeds: int | None = None,
) -> Collected:
    """Match the env's expanded grids (of `comparison`; seeds 0..`seeds`-1 when given, as `oprl compare
    --seeds`, else the file's) against the FINISHED runs (the newest per config hash)."""
    runs = runs_frame(tracker, env, budget)
    if len(runs):
        runs = runs.sort_values("start_time").drop_duplicates("config_hash", keep="last")
    cells: dict[tuple[str, str], Cell] = {}
    for grid, cfg in expand(env, budget, seeds, experiments=experiments, overrides=overrides, comparison=comparison):
        key = (grid, cfg.setting)
        cell = cells.setdefault(key, Cell(grid, cfg.setting, [], runs.iloc[0:0]))
        cell.configs.append(cfg)
    for cell in cells.values():
        hashes = {c.config_hash for c in cell.configs}
        cell.runs = runs[runs["config_hash"].isin(hashes)] if len(runs) else runs
    out = Collected(env, budget, cells)
    for cell in cells.values():
        grid = "" if comparison == "baselines" else f" ({comparison} grid {cell.grid})"  # which row is missing it
        out.notes.extend(f"missing run: {name}{grid}" for name in cell.missing)
    return out
