"""Tables and figures regenerated from MLflow runs only (this module never trains).

What a table expects comes from the env's grids in `experiments.toml` (expanded exactly as the sweep
expands them); what it shows comes from the FINISHED runs whose `config_hash` matches. A missing run
shows as "—" and is listed in the notes. The paper's values come from `oprl_cli.paper`, in columns
labelled as the paper's.
"""

from __future__ import annotations

import datetime as dt
import functools
import io
import math
import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from scipy import stats

from envs.mo import is_mo
from oprl_cli import paper
from oprl_cli.ablation import ablation_table, plot_balancer
from oprl_cli.collect import MISSING, Cell, Collected, collect, fmt_ci
from oprl_cli.config import ConfigError, RunConfig, from_toml
from oprl_cli.registry import env_info, make_env
from oprl_cli.runner import experiment_name
from oprl_cli.tracking import Tracker

FORMATS = ("markdown", "csv", "latex")


# --- charging & delivery: Tables I, II, the baselines, Figs. 6 and 7 --------------------------------


def delivery_table1(col: Collected) -> pd.DataFrame:
    """Table I: eq. (10) per delta, OP-RL, and the exact optimum, with the paper's values."""
    rows = []
    for cell in sorted(col.grid("dynamic"), key=lambda c: c.configs[0].scheme.delta):
        delta = cell.configs[0].scheme.delta
        p = paper.TABLE1_DYNAMIC.get(delta)
        rows.append(_t1_row(f"eq. (10), δ = {delta:g}", cell, p))
    for cell in col.grid("oprl"):
        rows.append(_t1_row(f"OP-RL ({cell.setting})", cell, paper.TABLE1_OPRL))
    cfg = next(iter(col.cells.values())).configs[0]
    best, actions = make_env(cfg).unwrapped.solve_optimal()
    charges = _count_charges(cfg, actions)
    rows.append(
        {
            "setting": "exact optimum (DP)",
            "seeds": MISSING,
            "deliveries": str(best),
            "charges": str(charges),
            "deliveries (paper)": MISSING,
            "charges (paper)": MISSING,
        }
    )
    return pd.DataFrame(rows)


def _t1_row(label: str, cell: Cell, paper_values: tuple[int, int] | None) -> dict[str, Any]:
    return {
        "setting": label,
        "seeds": f"{len(cell.runs)}/{len(cell.configs)}",
        "deliveries": fmt_ci(cell.values("deliveries")),
        "charges": fmt_ci(cell.values("charges")),
        "deliveries (paper)": MISSING if paper_values is None else str(paper_values[0]),
        "charges (paper)": MISSING if paper_values is None else str(paper_values[1]),
    }


def _count_charges(cfg: RunConfig, actions: list[int]) -> int:
    env = make_env(cfg).unwrapped
    s, charges = env.initial_state(), 0
    for a in actions:
        s, (_, charged), *_ = env.transition(s, a)
        charges += charged
    return charges


def delivery_table2(tracker: Tracker, col: Collected) -> tuple[pd.DataFrame, str | None]:
    """Table II: OP-RL's learned weights at each delivery and charge of its greedy episode (the
    lowest-seed OP-RL run), beside the paper's columns."""
    cells = [c for c in col.grid("oprl") if len(c.runs)]
    ours = pd.DataFrame(columns=["battery", "process", "w_c", "w_d"])
    run_name = None
    if cells:
        run = cells[0].runs.sort_values("seed").iloc[0]
        run_name = run["run_name"]
        trace = pd.read_csv(io.StringIO(tracker.download_text(run["run_id"], "eval_trace.csv")))
        trace = trace[trace["episode"] == 0]
        events = trace[(trace["r_deliveries"] > 0) | (trace["r_charges"] > 0)]
        ours = pd.DataFrame(
            {
                "battery": events["battery"].astype(int).tolist(),
                "process": [
                    f"{d + int(rd)}/{c + int(rc)}"
                    for d, c, rd, rc in zip(
                        events["deliveries"],
                        events["charges"],
                        events["r_deliveries"],
                        events["r_charges"],
                        strict=True,
                    )
                ],
                "w_c": events["w_charges"].round(2).tolist(),
                "w_d": events["w_deliveries"].round(2).tolist(),
            }
        )
    n = max(len(ours), len(paper.TABLE2["battery"]))
    table = pd.DataFrame({"event": range(1, n + 1)})
    for key in ("battery", "process", "w_c", "w_d"):
        table[f"{key} (ours)"] = _pad(ours[key].tolist(), n)
    for key in ("battery", "process", "w_c", "w_d"):
        table[f"{key} (paper)"] = _pad(paper.TABLE2[key], n)
    return table, run_name


def _pad(values: list[Any], n: int) -> list[Any]:
    return [*values, *([MISSING] * (n - len(values)))]


def delivery_baselines(col: Collected) -> pd.DataFrame:
    """Main-only gamma sweep and fixed weights (and OP-RL): final greedy counts, mean ± 95% CI."""
    rows = []
    for grid in ("main", "fixed", "oprl"):
        for cell in col.grid(grid):
            rows.append(
                {
                    "scheme": grid,
                    "setting": cell.setting,
                    "seeds": f"{len(cell.runs)}/{len(cell.configs)}",
                    "deliveries": fmt_ci(cell.values("deliveries")),
                    "charges": fmt_ci(cell.values("charges")),
                    "paper's claim": paper.BASELINE_CLAIMS.get((grid, cell.setting), MISSING),
                }
            )
    return pd.DataFrame(rows)


def learning_curves(
    tracker: Tracker, cells: list[Cell], metric: str, bins: int = 40
) -> dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Per cell: bin centres, mean over seeds of the per-seed binned metric, and the 95% CI half-width."""
    curves = {}
    for cell in cells:
        if not len(cell.runs):
            continue
        total = cell.configs[0].total_steps
        edges = np.linspace(0, total, bins + 1)
        per_seed = []
        for run_id in cell.runs["run_id"]:
            hist = tracker.metric_history(run_id, metric)
            steps = np.array([step for step, _ in hist])
            values = np.array([value for _, value in hist])
            idx = np.clip(np.digitize(steps, edges) - 1, 0, bins - 1)
            sums, counts = np.bincount(idx, values, bins), np.bincount(idx, minlength=bins)
            with np.errstate(invalid="ignore"):
                per_seed.append(sums / counts)
        arr = np.array(per_seed)
        n = np.sum(~np.isnan(arr), axis=0)
        with warnings.catch_warnings(), np.errstate(invalid="ignore", divide="ignore"):
            warnings.simplefilter("ignore", RuntimeWarning)  # bins no seed reached, single seeds
            mean = np.nanmean(arr, axis=0)
            half = np.where(
                n > 1, stats.t.ppf(0.975, np.maximum(n - 1, 1)) * np.nanstd(arr, axis=0, ddof=1) / np.sqrt(n), 0.0
            )
        curves[f"{cell.grid} {cell.setting}"] = ((edges[:-1] + edges[1:]) / 2, mean, np.nan_to_num(half))
    return curves


def plot_curves(
    curves: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]], title: str, ylabel: str, path: Path
) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.2))
    for label, (x, mean, half) in curves.items():
        ax.plot(x, mean, label=label)
        ax.fill_between(x, mean - half, mean + half, alpha=0.2)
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


def policy_map(
    tracker: Tracker, run_id: str, batteries: Sequence[int], package: int = 1, charges: int = 1
) -> np.ndarray:
    """Greedy action of a run's Q-network on every cell, per battery level: [len(batteries), size, size]."""
    from oprl_cli.trainer import build

    cfg = from_toml(tracker.download_text(run_id, "config.toml"))
    _, _, learner = build(cfg)
    learner.load_policy_state(0, tracker.download_torch(run_id, "policy.pt"))
    d = cfg.delivery
    pkg_cell = d.packages[package][0] * d.size + d.packages[package][1]
    obs = np.array(
        [[cell, b, pkg_cell, charges] for b in batteries for cell in range(d.size * d.size)], dtype=np.float32
    )
    actions = learner.act([obs], [None])[0]
    return actions.reshape(len(batteries), d.size, d.size)


def plot_policy_maps(tracker: Tracker, col: Collected, path: Path, batteries: Sequence[int] = (18, 10, 4)) -> list[str]:
    """Fig. 7 analogue: the greedy action on every cell at a few battery levels for a high-w_d and a
    high-w_c fixed scheme, the dynamic rule (delta 9) and OP-RL (each the lowest-seed run)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    wanted = [
        ("fixed", "w0.9-0.1", "high w_d (0.9, 0.1)"),
        ("fixed", "w0.1-0.9", "high w_c (0.1, 0.9)"),
        ("dynamic", "eq10-delta9", "eq. (10), δ = 9"),
        ("oprl", None, "OP-RL"),
    ]
    rows = []
    for grid, setting, label in wanted:
        cells = [c for c in col.grid(grid) if (setting is None or c.setting == setting) and len(c.runs)]
        if cells:
            rows.append((label, cells[0].runs.sort_values("seed").iloc[0]))
    arrows = {0: (0, 0.35), 1: (0, -0.35), 2: (-0.35, 0), 3: (0.35, 0)}
    fig, axes = plt.subplots(
        max(len(rows), 1), len(batteries), figsize=(3 * len(batteries), 3 * max(len(rows), 1)), squeeze=False
    )
    cfg = next(iter(col.cells.values())).configs[0].delivery
    shown = []
    for r, (label, run) in enumerate(rows):
        maps = policy_map(tracker, run["run_id"], batteries)
        shown.append(f"{label}: {run['run_name']} ({run['run_id']})")
        for c, battery in enumerate(batteries):
            ax = axes[r][c]
            ax.set_xlim(-0.5, cfg.size - 0.5)
            ax.set_ylim(cfg.size - 0.5, -0.5)
            ax.set_xticks(range(cfg.size))
            ax.set_yticks(range(cfg.size))
            ax.grid(alpha=0.3)
            ax.add_patch(plt.Rectangle((cfg.station[1] - 0.5, cfg.station[0] - 0.5), 1, 1, color="gold", alpha=0.5))
            pr, pc = cfg.packages[1]
            ax.add_patch(plt.Rectangle((pc - 0.5, pr - 0.5), 1, 1, color="tab:blue", alpha=0.3))
            for row in range(cfg.size):
                for colm in range(cfg.size):
                    dx, dy = arrows[int(maps[c, row, colm])]
                    ax.arrow(colm - dx / 2, row + dy / 2, dx, -dy, head_width=0.15, length_includes_head=True)
            ax.set_title(f"{label}\nbattery {battery}", fontsize=9)
    if not rows:
        axes[0][0].text(0.5, 0.5, "no finished runs", ha="center", transform=axes[0][0].transAxes)
    fig.suptitle("greedy action per cell (gold: station, blue: current package)", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return shown


# --- writing ---------------------------------------------------------------------------------------


def render(frame: pd.DataFrame, fmt: str) -> str:
    if fmt == "markdown":
        return frame.to_markdown(index=False)
    if fmt == "csv":
        return frame.to_csv(index=False)
    return frame.to_latex(index=False)


@dataclass
class TableSet:
    env: str
    budget: str
    tables: dict[str, tuple[str, pd.DataFrame]]
    """file stem -> (title, table)"""
    figures: dict[str, str]
    """file name -> caption"""
    notes: list[str]
    provenance: dict[str, str]
    flags: str = ""
    """Extra flags of the regenerating command (`--main` of an mo: env)."""


def latest_sweep(tracker: Tracker, env: str, budget: str | None = None) -> Any | None:
    """The newest sweep parent run of `env` (of `budget` if given), or None."""
    sweeps = [
        r
        for r in tracker.search_runs(experiment_name(env))
        if r.data.tags.get("sweep") and (budget is None or r.data.tags.get("budget") == budget)
    ]
    return max(sweeps, key=lambda r: r.info.start_time) if sweeps else None


def _provenance(tracker: Tracker, col: Collected) -> dict[str, str]:
    sweep = latest_sweep(tracker, col.env, col.budget)
    commits = sorted(
        {
            r.data.tags.get("git_commit", "?")
            for r in tracker.search_runs(experiment_name(col.env))
            if r.data.tags.get("budget") == col.budget
        }
    )
    seeds = sorted({int(s) for c in col.cells.values() for s in c.runs["seed"]} if col.cells else set())
    return {
        "tracking store": tracker.uri,
        "budget": col.budget,
        "latest sweep run": sweep.info.run_id if sweep else MISSING,
        "git commits of the runs": ", ".join(commits) or MISSING,
        "seeds found": ", ".join(map(str, seeds)) or MISSING,
        "generated": dt.datetime.now(dt.UTC).strftime("%Y-%m-%d %H:%M UTC"),
    }


def delivery_tables(tracker: Tracker, budget: str, out: Path, experiments: Path | None = None) -> TableSet:
    col = collect(tracker, "delivery", budget, experiments)
    t2, t2_run = delivery_table2(tracker, col)
    tables = {
        "table1": (
            "Table I: eq. (10) per delta, OP-RL and the exact optimum (greedy evaluation, mean ± 95% CI over seeds)",
            delivery_table1(col),
        ),
        "table2": (
            f"Table II: learned weights along OP-RL's greedy episode ({t2_run or 'no OP-RL run'}) at each delivery and charge",
            t2,
        ),
        "baselines": (
            "Baselines: main-only gamma sweep, fixed weights [w_d, w_c], OP-RL (greedy evaluation, mean ± 95% CI)",
            delivery_baselines(col),
        ),
    }
    out.mkdir(parents=True, exist_ok=True)
    main = [c for c in col.grid("main")] + col.grid("oprl")
    fixed = [c for c in col.grid("fixed")] + col.grid("oprl")
    plot_curves(
        learning_curves(tracker, main, "rollout/deliveries"),
        "Fig. 6a: OP-RL vs main reward only",
        "deliveries per episode (training)",
        out / "fig6a.png",
    )
    plot_curves(
        learning_curves(tracker, fixed, "rollout/deliveries"),
        "Fig. 6b: OP-RL vs fixed weights",
        "deliveries per episode (training)",
        out / "fig6b.png",
    )
    maps = plot_policy_maps(tracker, col, out / "fig7.png")
    notes = list(col.notes)
    ablation = _ablation(tracker, col, experiments)
    if ablation is not None:
        tables["ablation"] = (
            "Ablation of OP-RL's fixes (issue 16): greedy evaluation and the learned weights, mean ± 95% CI over seeds",
            ablation_table(tracker, ablation),
        )
        notes += ablation.notes
    balanced = plot_balancer(
        tracker,
        col.grid("oprl") + (list(ablation.cells.values()) if ablation else []),
        out / "balancer.png",
        "charges",
        "battery",
    )
    figures = {
        "fig6a.png": "Fig. 6a: training deliveries per episode, OP-RL vs main-only gammas (mean and 95% CI band over seeds)",
        "fig6b.png": "Fig. 6b: training deliveries per episode, OP-RL vs fixed weights",
        "fig7.png": "Fig. 7 analogue: greedy action per cell at battery 18, 10, 4 (package 2 showing, 1 charge so far); "
        + "; ".join(maps),
    }
    if balanced:
        figures["balancer.png"] = (
            "OP-RL's balancer over training (seed 0 of each configuration: " + balanced + "): the Pareto-only share "
            "of the ordered pairs, the largest logit gap, and w_charges at the buffer's charges by battery"
        )
    provenance = _provenance(tracker, col)
    return TableSet("delivery", budget, tables, figures, notes, provenance)


def _ablation(tracker: Tracker, baselines: Collected, experiments: Path | None) -> Collected | None:
    """The ablation grids' runs, when the experiments file has such grids and one that is not also a
    baseline (the ablation's all-fixes grid is the `oprl` grid) has runs."""
    try:
        found = collect(tracker, baselines.env, baselines.budget, experiments, comparison="ablation")
    except ConfigError:  # no ablation grids in this experiments file
        return None
    shared = {c.config_hash for cell in baselines.cells.values() for c in cell.configs}
    ran = {h for cell in found.cells.values() if len(cell.runs) for h in cell.runs["config_hash"]}
    return found if ran - shared else None


# --- Doom: Table III, the baselines, Figs. 8 and 10 -------------------------------------------------

DOOM_OBJECTIVES = ("kills", "clips", "medkits")


def _counts_row(
    label: str, cell: Cell | None, paper_values: tuple[int, ...] | None, n_configs: int | None = None
) -> dict:
    row: dict[str, Any] = {"setting": label}
    row["seeds"] = f"{len(cell.runs)}/{len(cell.configs)}" if cell is not None else (n_configs or MISSING)
    for name in DOOM_OBJECTIVES:
        row[name] = fmt_ci(cell.values(name)) if cell is not None else MISSING
    for name, value in zip(DOOM_OBJECTIVES, paper_values or (MISSING,) * 3, strict=True):
        row[f"{name} (paper)"] = str(value)
    return row


def scripted_reference(cfg: RunConfig, episodes: int = 20) -> dict[str, list[float]]:
    """The scripted reference agent (`envs/doom/scripted.py`) on the evaluation's seeds of `cfg`."""
    from envs.doom.env import DoomDefendLineAcidEnv
    from envs.doom.scripted import ScriptedAgent, play

    env = DoomDefendLineAcidEnv(cfg.doom.scenario, screen_size=cfg.doom.screen_size, privileged=True)
    agent = ScriptedAgent(env.scenario)
    try:
        rows = [play(env, agent, seed=10_000 + i) for i in range(episodes)]
    finally:
        env.close()
    return {name: [r[name] for r in rows] for name in DOOM_OBJECTIVES}


def doom_table3(col: Collected, scripted: dict[str, list[float]], episodes: int) -> pd.DataFrame:
    """Table III: eqs. (11) and (12) per setting, OP-RL, and the scripted reference agent, beside the paper's."""
    rows = []
    for grid, key in (
        ("dynamic11", lambda c: c.configs[0].scheme.delta),
        ("dynamic12", lambda c: c.configs[0].scheme.m),
    ):
        for cell in sorted(col.grid(grid), key=key):
            rows.append(_counts_row(f"eq. ({grid[-2:]}), {cell.setting}", cell, paper.TABLE3.get(cell.setting)))
    row = {
        "setting": f"scripted reference agent ({episodes} episodes; the paper's row: human players)",
        "seeds": MISSING,
    }
    for name in DOOM_OBJECTIVES:
        row[name] = fmt_ci(scripted[name])
    for name, value in zip(DOOM_OBJECTIVES, paper.TABLE3_HUMAN, strict=True):
        row[f"{name} (paper)"] = str(value)
    rows.append(row)
    for cell in col.grid("oprl"):
        rows.append(_counts_row(f"OP-RL ({cell.setting})", cell, paper.TABLE3_OPRL))
    return pd.DataFrame(rows)


def doom_baselines(col: Collected) -> pd.DataFrame:
    """Main-only gamma sweep, fixed weights and OP-RL: greedy counts (mean ± 95% CI) and the paper's claims."""
    rows = []
    for grid in ("main", "fixed", "oprl"):
        for cell in col.grid(grid):
            row = {"scheme": grid, "setting": cell.setting, "seeds": f"{len(cell.runs)}/{len(cell.configs)}"}
            row.update({name: fmt_ci(cell.values(name)) for name in DOOM_OBJECTIVES})
            row["ep_len"] = fmt_ci(cell.values("ep_len"))
            row["paper's claim"] = paper.DOOM_BASELINE_CLAIMS.get((grid, cell.setting), MISSING)
            rows.append(row)
    return pd.DataFrame(rows)


def plot_weights_vs_state(tracker: Tracker, col: Collected, path: Path) -> str:
    """Fig. 10 analogue: OP-RL's learned w_km, w_cc, w_cm against health (colour: ammo) along its greedy
    evaluation episodes, at the steps where that objective was rewarded (grey: every step)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cells = [c for c in col.grid("oprl") if len(c.runs)]
    fig, axes = plt.subplots(1, 3, figsize=(12, 3.8), sharey=True)
    caption = "no OP-RL run"
    if cells:
        run = cells[0].runs.sort_values("seed").iloc[0]
        trace = pd.read_csv(io.StringIO(tracker.download_text(run["run_id"], "eval_trace.csv")))
        caption = f"run {run['run_name']} ({run['run_id'][:8]}), {trace['episode'].nunique()} greedy episodes"
        for ax, name, title in zip(axes, DOOM_OBJECTIVES, ("(a) killing", "(b) clips", "(c) medkits"), strict=True):
            ax.scatter(trace["health"], trace[f"w_{name}"], s=3, c="0.8", label="every step")
            hit = trace[trace[f"r_{name}"] > 0]
            points = ax.scatter(hit["health"], hit[f"w_{name}"], s=18, c=hit["ammo"], cmap="viridis", vmin=0, vmax=5)
            ax.set_title(f"{title}: w_{name} ({len(hit)} events)")
            ax.set_xlabel("health")
            ax.grid(alpha=0.3)
        axes[0].set_ylabel("learned weight")
        fig.colorbar(points, ax=axes, label="ammo", shrink=0.8)
    else:
        axes[1].text(0.5, 0.5, "no finished OP-RL run", ha="center", transform=axes[1].transAxes)
    fig.savefig(path, dpi=120, bbox_inches="tight")
    plt.close(fig)
    return caption


def doom_tables(tracker: Tracker, budget: str, out: Path, experiments: Path | None = None) -> TableSet:
    col = collect(tracker, "doom", budget, experiments)
    episodes = 20
    scripted = scripted_reference(next(iter(col.cells.values())).configs[0], episodes)
    tables = {
        "table3": (
            "Table III: eqs. (11)-(12) per setting, the scripted reference agent and OP-RL "
            "(greedy evaluation, mean ± 95% CI over seeds)",
            doom_table3(col, scripted, episodes),
        ),
        "baselines": (
            "Baselines: main-only gamma sweep, fixed weights [w_km, w_cc, w_cm], OP-RL (greedy evaluation)",
            doom_baselines(col),
        ),
    }
    out.mkdir(parents=True, exist_ok=True)
    plot_curves(
        learning_curves(tracker, col.grid("main") + col.grid("oprl"), "rollout/kills"),
        "Fig. 8a: OP-RL vs main reward only",
        "kills per episode (training)",
        out / "fig8a.png",
    )
    plot_curves(
        learning_curves(tracker, col.grid("fixed") + col.grid("oprl"), "rollout/kills"),
        "Fig. 8b: OP-RL vs fixed weights",
        "kills per episode (training)",
        out / "fig8b.png",
    )
    fig10 = plot_weights_vs_state(tracker, col, out / "fig10.png")
    figures = {
        "fig8a.png": "Fig. 8a: training kills per episode, OP-RL vs main-only gammas (mean and 95% CI band over seeds)",
        "fig8b.png": "Fig. 8b: training kills per episode, OP-RL vs fixed weights",
        "fig10.png": "Fig. 10 analogue: OP-RL's weights against health (colour: ammo) at kills, clips and medkits; "
        + fig10,
    }
    return TableSet("doom", budget, tables, figures, col.notes, _provenance(tracker, col))


# --- any MO-Gymnasium env (`mo:<id>`, issue 9): per-objective returns, OP-RL's weights, learning curves -----


def _last_episodes(tracker: Tracker, run_id: str, metric: str, n: int = 20) -> float:
    """Mean of a run's last `n` training-episode values of `metric` (nan when it logged none)."""
    values = [value for _, value in tracker.metric_history(run_id, metric)][-n:]
    return float(np.mean(values)) if values else float("nan")


def mo_baselines(tracker: Tracker, col: Collected, objectives: Sequence[str]) -> pd.DataFrame:
    """Every grid's settings: the greedy evaluation return of each objective (main first), mean ± 95% CI
    over seeds, the main objective's return over the last 20 TRAINING episodes (epsilon-greedy: a greedy
    policy can loop where the exploring one does not), the episode length and the training wall time."""
    rows = []
    main = objectives[0]
    for cell in col.cells.values():
        row = {"scheme": cell.grid, "setting": cell.setting, "seeds": f"{len(cell.runs)}/{len(cell.configs)}"}
        row.update(
            {f"{name}{' (main)' if i == 0 else ''}": fmt_ci(cell.values(name)) for i, name in enumerate(objectives)}
        )
        train = [_last_episodes(tracker, run_id, f"rollout/{main}") for run_id in cell.runs["run_id"]]
        row[f"{main}, last 20 training episodes"] = fmt_ci([v for v in train if not math.isnan(v)])
        row["ep_len"] = fmt_ci(cell.values("ep_len"))
        row["train wall s"] = fmt_ci(cell.runs["wall_s"].dropna().tolist() if len(cell.runs) else [])
        rows.append(row)
    return pd.DataFrame(rows)


def mo_weights(tracker: Tracker, col: Collected, objectives: Sequence[str]) -> pd.DataFrame:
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
    tracker: Tracker,
    budget: str,
    out: Path,
    experiments: Path | None = None,
    env: str = "",
    overrides: dict[str, Any] | None = None,
) -> TableSet:
    col = collect(tracker, env, budget, experiments, overrides)
    cfg = next(iter(col.cells.values())).configs[0]
    objectives = env_info(make_env(cfg)).objective_names
    tables = {
        "baselines": (
            f"{env}: main objective {objectives[0]} only (gamma sweep), equal fixed weights, OP-RL "
            "(greedy evaluation return per objective, mean ± 95% CI over seeds)",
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
    figures = {"curves.png": f"training {objectives[0]} per episode, every setting (mean and 95% CI band over seeds)"}
    main = (overrides or {}).get("mo.main")
    flags = f" --main {main}" if main is not None else ""
    return TableSet(env, budget, tables, figures, col.notes, _provenance(tracker, col), flags)


BUILDERS = {"delivery": delivery_tables, "doom": doom_tables}


def builder(env: str, overrides: dict[str, Any] | None = None):
    """The table builder of `env`: the paper's for delivery and doom, the generic one for `mo:` envs."""
    if is_mo(env):
        return functools.partial(mo_tables, env=env, overrides=overrides)
    return BUILDERS.get(env)


def folder(env: str, overrides: dict[str, Any] | None = None) -> str:
    """Where `env`'s tables go under the results folder (no ':' in paths; the main objective when chosen)."""
    name = env.replace(":", "-")
    main = (overrides or {}).get("mo.main")
    return f"{name}-main-{main}" if main not in (None, "0") else name


def write(ts: TableSet, out: Path, fmt: str) -> list[Path]:
    """Write the tables in `fmt` and a README.md index with provenance; returns the files."""
    ext = {"markdown": "md", "csv": "csv", "latex": "tex"}[fmt]
    files = []
    for stem, (_, frame) in ts.tables.items():
        path = out / f"{stem}.{ext}"
        path.write_text(render(frame, fmt) + "\n")
        files.append(path)
    lines = [
        f"# {ts.env}: tables and figures ({ts.budget} budget)",
        "",
        f"Regenerate: `oprl table --env {ts.env}{ts.flags} --budget {ts.budget} --format {fmt} --out {out.parent} --tracking-uri {ts.provenance['tracking store']}`",
        "",
        "## Provenance",
        "",
    ]
    lines += [f"- {k}: {v}" for k, v in ts.provenance.items()]
    for stem, (title, frame) in ts.tables.items():
        lines += ["", f"## {title}", "", f"File: `{stem}.{ext}`", "", frame.to_markdown(index=False)]
    lines += ["", "## Figures", ""] + [f"- `{name}`: {caption}" for name, caption in ts.figures.items()]
    lines += ["", "## Notes", ""] + ([f"- {n}" for n in ts.notes] or ["- every expected run was found"])
    readme = out / "README.md"
    readme.write_text("\n".join(lines) + "\n")
    return [*files, readme]
