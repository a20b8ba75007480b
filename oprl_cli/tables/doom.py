"""Doom: Table III, the baselines, Figs. 8 and 10 (Sec. VI-C)."""

from __future__ import annotations

import io
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from oprl_cli import paper
from oprl_cli.ablation import REFERENCE_TOLERANCE, plot_balancer, reference_fits
from oprl_cli.collect import MISSING, Cell, Collected, collect
from oprl_cli.config import RunConfig
from oprl_cli.stats import fmt_interval
from oprl_cli.tables.figures import binned, learning_curves, plot_curves
from oprl_cli.tables.report import TableSet, provenance, run_links
from oprl_cli.tracking import RunSource

DOOM_OBJECTIVES = ("kills", "clips", "medkits")
OPRL_GRIDS = ("oprl", "oprl-lbfgs")
"""OP-RL's grids: the paper's SGD-style Adam fit, and the L-BFGS fit that reaches eq. (9)'s optimum on the
committed buffer (issue 35; experiments.toml)."""


def _oprl_cells(col: Collected) -> list[Cell]:
    return [cell for grid in OPRL_GRIDS for cell in col.grid(grid)]


def _counts_row(
    label: str, cell: Cell | None, paper_values: tuple[int, ...] | None, n_configs: int | None = None
) -> dict:
    row: dict[str, Any] = {"setting": label}
    row["seeds"] = f"{len(cell.runs)}/{len(cell.configs)}" if cell is not None else (n_configs or MISSING)
    for name in DOOM_OBJECTIVES:
        row[name] = fmt_interval(cell.values(name)) if cell is not None else MISSING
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
        row[name] = fmt_interval(scripted[name])
    for name, value in zip(DOOM_OBJECTIVES, paper.TABLE3_HUMAN, strict=True):
        row[f"{name} (paper)"] = str(value)
    rows.append(row)
    for cell in _oprl_cells(col):
        rows.append(_counts_row(f"OP-RL ({cell.setting})", cell, paper.TABLE3_OPRL))
    # not in the paper's table: main-only at OP-RL's gamma, and the control held back as long as OP-RL's
    # policy waits for its first WeightUpdate (grid main-late): what balancing adds beyond the late start
    gammas = {cell.configs[0].gamma for cell in _oprl_cells(col)}
    for grid, label in (("main", "main-only"), ("main-late", "control: main-only, late start")):
        for cell in col.grid(grid):
            if cell.configs[0].gamma in gammas:
                rows.append(_counts_row(f"{label} ({cell.setting}; not in the paper's table)", cell, None))
    return pd.DataFrame(rows)


def doom_baselines(col: Collected) -> pd.DataFrame:
    """Main-only gamma sweep, its late-start control, fixed weights and OP-RL: greedy counts (mean [95% bootstrap CI]) and the paper's claims."""
    rows = []
    for grid in ("main", "main-late", "fixed", *OPRL_GRIDS):
        for cell in col.grid(grid):
            row = {"scheme": grid, "setting": cell.setting, "seeds": f"{len(cell.runs)}/{len(cell.configs)}"}
            row.update({name: fmt_interval(cell.values(name)) for name in DOOM_OBJECTIVES})
            row["ep_len"] = fmt_interval(cell.values("ep_len"))
            row["paper's claim"] = paper.DOOM_BASELINE_CLAIMS.get((grid, cell.setting), MISSING)
            rows.append(row)
    return pd.DataFrame(rows)


def doom_weights(tracker: RunSource, col: Collected) -> pd.DataFrame:
    """Per OP-RL run, the learned weights along its greedy episodes (issue 16's Doom targets: weights that
    are not constant, std >= 0.1 over the rewarded steps; w_km rising with health, as in Fig. 10), with
    how close its fits came to eq. (9)'s convex reference (issue 35): the share of its WeightUpdates within
    2%, and the last one's gap (the fit whose weights the greedy episodes read)."""
    rows = []
    for cell in _oprl_cells(col):
        for _, run in cell.runs.sort_values("seed").iterrows():
            trace = pd.read_csv(io.StringIO(tracker.download_text(run["run_id"], "eval_trace.csv")))
            hit = trace[(trace[[f"r_{name}" for name in DOOM_OBJECTIVES]] > 0).any(axis=1)]
            low, high = hit[hit["health"] < 50]["w_kills"], hit[hit["health"] >= 50]["w_kills"]
            # weights flat to two decimals (a saturated softmax) have no trend to read: no correlation
            flat = len(hit) <= 2 or hit["w_kills"].std() < 0.01
            corr = float("nan") if flat else hit["health"].corr(hit["w_kills"])
            row: dict[str, Any] = {"setting": cell.setting, "seed": int(run["seed"]), "rewarded steps": len(hit)}
            for name in DOOM_OBJECTIVES:
                row[f"w_{name} mean"] = _two(hit[f"w_{name}"].mean())
                row[f"w_{name} std"] = _two(hit[f"w_{name}"].std(ddof=0))
            row["w_kills, health < 50"] = _two(low.mean())
            row["w_kills, health >= 50"] = _two(high.mean())
            row["corr(health, w_kills)"] = _two(corr)
            share, last = reference_fits(tracker, run["run_id"])
            row[f"fits within {REFERENCE_TOLERANCE:.0%} of eq. (9)'s optimum"] = _two(share)
            row["last fit above it"] = MISSING if pd.isna(last) else f"{last:+.1%}"
            rows.append(row)
    return pd.DataFrame(rows) if rows else pd.DataFrame({"setting": [MISSING]})


CURVE_WINDOWS = 8
"""Windows of the training-curve table: eighths of a run's budget (250k env steps at the medium one)."""


def doom_curves(tracker: RunSource, col: Collected) -> pd.DataFrame:
    """Per run, training kills per episode (`rollout/kills`, the exploring policy's episodes) averaged over
    each eighth of its budget: when a run takes off, seed by seed (the numbers behind Fig. 8)."""
    rows = []
    for grid in ("main", "main-late", "fixed", *OPRL_GRIDS, "dynamic11", "dynamic12"):
        for cell in col.grid(grid):
            total = cell.configs[0].total_steps
            edges = np.linspace(0, total, CURVE_WINDOWS + 1)
            labels = [f"{lo / 1e6:g}-{hi / 1e6:g}M" for lo, hi in zip(edges[:-1], edges[1:], strict=True)]
            for _, run in cell.runs.sort_values("seed").iterrows():
                row: dict[str, Any] = {"scheme": grid, "setting": cell.setting, "seed": int(run["seed"])}
                windows, exact = binned(tracker, run["run_id"], "rollout/kills", total, CURVE_WINDOWS)
                mark = "" if exact else "~"  # an old archive's sample of the history, not every episode
                row.update({label: mark + _two(value) for label, value in zip(labels, windows, strict=True)})
                row["greedy kills"] = _two(float(run["kills"]))
                rows.append(row)
    return pd.DataFrame(rows) if rows else pd.DataFrame({"setting": [MISSING]})


def _two(value: float) -> str:
    return MISSING if pd.isna(value) else f"{value:.2f}"


def plot_weights_vs_state(tracker: RunSource, col: Collected, path: Path) -> str:
    """Fig. 10 analogue: OP-RL's learned w_km, w_cc, w_cm against health (colour: ammo) along its greedy
    evaluation episodes, at the steps where that objective was rewarded (grey: every step)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cells = [c for c in _oprl_cells(col) if len(c.runs)]
    fig, axes = plt.subplots(1, 3, figsize=(12, 3.8), sharey=True)
    caption = "no OP-RL run"
    if cells:  # the last OP-RL grid with runs (the L-BFGS fit's, once it has some), its median seed by kills
        run = cells[-1].median_run("kills")
        trace = pd.read_csv(io.StringIO(tracker.download_text(run["run_id"], "eval_trace.csv")))
        caption = (
            f"run {run['run_name']} ({run['run_id'][:8]}; {float(run['kills']):g} kills, the median seed of "
            f"{len(cells[-1].runs)}), {trace['episode'].nunique()} greedy episodes"
        )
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


def doom_tables(
    tracker: RunSource, budget: str, out: Path, experiments: Path | None = None, seeds: int | None = None
) -> TableSet:
    col = collect(tracker, "doom", budget, experiments, seeds=seeds)
    episodes = 20
    scripted = scripted_reference(next(iter(col.cells.values())).configs[0], episodes)
    tables = {
        "table3": (
            "Table III: eqs. (11)-(12) per setting, the scripted reference agent, OP-RL, and main-only with its "
            "late-start control (greedy evaluation, mean [95% bootstrap CI] over seeds)",
            doom_table3(col, scripted, episodes),
        ),
        "baselines": (
            "Baselines: main-only gamma sweep and its late-start control, fixed weights [w_km, w_cc, w_cm], OP-RL "
            "(greedy evaluation)",
            doom_baselines(col),
        ),
        "weights": (
            "OP-RL's learned weights at the rewarded steps of its greedy episodes, per run (the paper's Fig. 10: "
            "w_km rises with health, w_cm falls)",
            doom_weights(tracker, col),
        ),
        "curves": (
            "Training kills per episode (the exploring policy's episodes, `rollout/kills`) averaged over each "
            "eighth of the budget, per run, beside its greedy kills: the numbers behind Figs. 8a and 8b (~: "
            "over the ~220 episodes an older archive kept of the run's history, not over every episode)",
            doom_curves(tracker, col),
        ),
    }
    out.mkdir(parents=True, exist_ok=True)
    plot_curves(
        learning_curves(tracker, col.grid("main") + col.grid("main-late") + _oprl_cells(col), "rollout/kills"),
        "Fig. 8a: OP-RL vs main reward only",
        "kills per episode (training)",
        out / "fig8a.png",
    )
    plot_curves(
        learning_curves(tracker, col.grid("fixed") + _oprl_cells(col), "rollout/kills"),
        "Fig. 8b: OP-RL vs fixed weights",
        "kills per episode (training)",
        out / "fig8b.png",
    )
    fig10 = plot_weights_vs_state(tracker, col, out / "fig10.png")
    balanced = plot_balancer(tracker, _oprl_cells(col), out / "balancer.png", "kills", "health")
    figures = {
        "fig8a.png": "Fig. 8a: training kills per episode, OP-RL vs main-only gammas and the late-start control "
        "(mean and 95% bootstrap band over seeds)",
        "fig8b.png": "Fig. 8b: training kills per episode, OP-RL vs fixed weights",
        "fig10.png": "Fig. 10 analogue: OP-RL's weights against health (colour: ammo) at kills, clips and medkits; "
        + fig10,
    }
    if balanced:
        figures["balancer.png"] = (
            "OP-RL's balancer over training (seed 0 of " + balanced + "): the Pareto-only share of the ordered "
            "pairs, the largest logit gap, and w_kills at the buffer's kills by health"
        )
    return TableSet("doom", budget, tables, figures, col.notes, provenance(tracker, col), links=run_links(tracker, col))


# --- any MO-Gymnasium env (`mo:<id>`, issue 9): per-objective returns, OP-RL's weights, learning curves -----
