"""Run listings read from MLflow only (never trains): what `oprl runs` prints and writes."""

from __future__ import annotations

import pandas as pd

from oprl_cli.runner import experiment_name
from oprl_cli.tracking import Tracker

COLUMNS = ("run_name", "status", "scheme", "setting", "seed", "budget", "env_steps", "wall_s", "sps")


def runs_frame(tracker: Tracker, env: str, budget: str | None = None, status: str | None = "FINISHED") -> pd.DataFrame:
    """One row per run of `env`: tags, wall time, env steps/s and every `eval/` metric."""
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
            "env_steps": int(tags.get("env_steps", 0)),
            "wall_s": round(metrics.get("perf/wall_seconds", float("nan")), 1),
            "sps": round(metrics.get("perf/mean_sps", float("nan"))),
        }
        row.update({k.removeprefix("eval/"): v for k, v in sorted(metrics.items()) if k.startswith("eval/")})
        rows.append(row)
    frame = pd.DataFrame(rows)
    return frame.sort_values(["scheme", "setting", "seed"]).reset_index(drop=True) if rows else frame


def summary_frame(runs: pd.DataFrame, objectives: tuple[str, ...]) -> pd.DataFrame:
    """Mean, min and max over seeds of each objective's greedy count, per scheme and setting."""
    cols = [o for o in objectives if o in runs.columns]
    grouped = runs.groupby(["scheme", "setting"])[cols]
    out = grouped.agg(["mean", "min", "max"])
    out.columns = [f"{o} {stat}" for o, stat in out.columns]
    out.insert(0, "seeds", runs.groupby(["scheme", "setting"]).size())
    return out.reset_index()
