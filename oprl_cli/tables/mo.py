"""Any MO-Gymnasium env: per-setting counts, learned weights and curves."""

from __future__ import annotations

import io
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from oprl_cli.collect import MISSING, Collected, collect
from oprl_cli.env_info import env_info
from oprl_cli.registry import make_env
from oprl_cli.stats import fmt_interval
from oprl_cli.tables.figures import learning_curves, plot_curves
from oprl_cli.tables.report import TableSet, provenance, run_links
from oprl_cli.tracking import RunSource


def _last_episodes(tracker: RunSource, run_id: str, metric: str, n: int = 20) -> float:
    """Mean of a run's last `n` training-episode values of `metric` (nan when it logged none)."""
    values = [value for _, value in tracker.metric_history(run_id, metric)][-n:]
    return float(np.mean(values)) if values else float("nan")


def mo_baselines(tracker: RunSource, col: Collected, objectives: Sequence[str]) -> pd.DataFrame:
    """Every grid's settings: the greedy evaluation return of each objective (main first), mean [95% bootstrap CI]
    over seeds, the main objective's return over the last 20 TRAINING episodes (epsilon-greedy: a greedy
    policy can loop where the exploring one does not), the episode length and the training wall time."""
    rows = []
    main = objectives[0]
    for cell in col.cells.values():
        row = {"scheme": cell.grid, "setting": cell.setting, "seeds": f"{len(cell.runs)}/{len(cell.configs)}"}
        row.update(
            {
                f"{name}{' (main)' if i == 0 else ''}": fmt_interval(cell.values(name))
                for i, name in enumerate(objectives)
            }
        )
        train = [_last_episodes(tracker, run_id, f"rollout/{main}") for run_id in cell.runs["run_id"]]
        row[f"{main}, last 20 training episodes"] = fmt_interval([v for v in train if not math.isnan(v)])
        row["ep_len"] = fmt_interval(cell.values("ep_len"))
        row["train wall s"] = fmt_interval(cell.runs["wall_s"].dropna().tolist() if len(cell.runs) else [])
        rows.append(row)
    return pd.DataFrame(rows)


def mo_weights(tracker: RunSource, col: Collected, objectives: Sequence[str]) -> pd.DataFrame:
    """OP-RL's learned weights along its greedy evaluation episodes: per run, the mean weight of each
    objective over all steps and over the steps where that objective was rewarded ("how much, and where")."""
    rows = []
    for cell in col.grid("oprl"):
        for run in cell.runs.sort_values("seed").itertuples():
            trace = pd.read_csv(io.StringIO(tracker.download_text(run.run_id, "eval_trace.csv")))
            row: dict[str, Any] = {"run": run.run_name, "steps": len(trace)}
            for name in objectives:
                hit = trace[trace[f"r_{name}"] != 0]
                row[f"w_{name} (all steps)"] = round(float(trace[f"w_{name}"].mean()), 3)
                row[f"w_{name} (rewarded steps)"] = round(float(hit[f"w_{name}"].mean()), 3) if len(hit) else MISSING
            rows.append(row)
    return pd.DataFrame(rows) if rows else pd.DataFrame({"run": [MISSING]})


def mo_tables(
    tracker: RunSource,
    budget: str,
    out: Path,
    experiments: Path | None = None,
    env: str = "",
    overrides: dict[str, Any] | None = None,
    seeds: int | None = None,
) -> TableSet:
    col = collect(tracker, env, budget, experiments, overrides, seeds=seeds)
    cfg = next(iter(col.cells.values())).configs[0]
    objectives = env_info(make_env(cfg)).objective_names
    tables = {
        "baselines": (
            f"{env}: main objective {objectives[0]} only (gamma sweep), equal fixed weights, OP-RL "
            "(greedy evaluation return per objective, mean [95% bootstrap CI] over seeds)",
            mo_baselines(tracker, col, objectives),
        ),
        "weights": (
            "OP-RL's learned weights w(s, a) along its greedy evaluation episodes (mean per objective)",
            mo_weights(tracker, col, objectives),
        ),
    }
    out.mkdir(parents=True, exist_ok=True)
    plot_curves(
        learning_curves(tracker, list(col.cells.values()), f"rollout/{objectives[0]}"),
        f"{env}: training return of the main objective {objectives[0]}",
        f"{objectives[0]} per episode (training)",
        out / "curves.png",
    )
    figures = {
        "curves.png": f"training {objectives[0]} per episode, every setting (mean and 95% bootstrap band over seeds)"
    }
    main = (overrides or {}).get("mo.main")
    flags = f" --main {main}" if main is not None else ""
    return TableSet(env, budget, tables, figures, col.notes, provenance(tracker, col), flags, run_links(tracker, col))
