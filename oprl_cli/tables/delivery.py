"""Charging & delivery: Tables I and II, the baselines, the ablation, Figs. 6 and 7 (Sec. VI-B)."""

from __future__ import annotations

import dataclasses
import io
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from envs.delivery import ChargingDeliveryEnv
from oprl_cli import paper
from oprl_cli.ablation import ablation_table, plot_balancer, plot_contrasts
from oprl_cli.collect import MISSING, Cell, Collected, collect
from oprl_cli.config import ConfigError, RunConfig, from_toml
from oprl_cli.registry import make_env
from oprl_cli.stats import fmt_interval, fmt_iqm, fmt_probability
from oprl_cli.tables.figures import learning_curves, plot_curves
from oprl_cli.tables.report import TableSet, provenance, run_links
from oprl_cli.tracking import RunSource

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
    env = make_env(cfg).unwrapped
    assert isinstance(env, ChargingDeliveryEnv)  # the delivery tables' env
    best, actions = env.solve_optimal()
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
        "deliveries": fmt_interval(cell.values("deliveries")),
        "charges": fmt_interval(cell.values("charges")),
        "deliveries (paper)": MISSING if paper_values is None else str(paper_values[0]),
        "charges (paper)": MISSING if paper_values is None else str(paper_values[1]),
    }


def _count_charges(cfg: RunConfig, actions: list[int]) -> int:
    env = make_env(cfg).unwrapped
    assert isinstance(env, ChargingDeliveryEnv)
    s, charges = env.initial_state(), 0
    for a in actions:
        s, (_, charged), *_ = env.transition(s, a)
        charges += charged
    return charges


def delivery_table2(tracker: RunSource, col: Collected) -> tuple[pd.DataFrame, str | None]:
    """Table II: OP-RL's learned weights at each delivery and charge of its greedy episode, beside the
    paper's columns. The run is the seed whose greedy deliveries are nearest the median over seeds
    (`Cell.median_run`); its name and deliveries go into the table's title."""
    cells = [c for c in col.grid("oprl") if len(c.runs)]
    ours = pd.DataFrame(columns=["battery", "process", "w_c", "w_d"])
    run_name = None
    if cells:
        run = cells[0].median_run("deliveries")
        run_name = (
            f"{run['run_name']}: {float(run['deliveries']):g} deliveries; median over "
            f"{len(cells[0].runs)} seeds {cells[0].runs['deliveries'].median():g}"
        )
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
    """Main-only gamma sweep, fixed weights, eq. (10) per delta and OP-RL: final greedy counts, mean
    [95% bootstrap CI] and IQM over seeds, and the probability that OP-RL delivers more than the row."""
    oprl = [v for c in col.grid("oprl") for v in c.values("deliveries")]
    rows = []
    for grid in ("main", "fixed", "dynamic", "oprl"):
        for cell in col.grid(grid):
            deliveries = cell.values("deliveries")
            rows.append(
                {
                    "scheme": grid,
                    "setting": cell.setting,
                    "seeds": f"{len(cell.runs)}/{len(cell.configs)}",
                    "deliveries": fmt_interval(deliveries),
                    "deliveries IQM": fmt_iqm(deliveries),
                    "charges": fmt_interval(cell.values("charges")),
                    "P(OP-RL delivers more)": MISSING if grid == "oprl" else fmt_probability(oprl, deliveries),
                    "paper's claim": paper.BASELINE_CLAIMS.get((grid, cell.setting), MISSING),
                }
            )
    return pd.DataFrame(rows)


def policy_map(
    tracker: RunSource, run_id: str, batteries: Sequence[int], package: int = 1, charges: int = 1
) -> np.ndarray:
    """Greedy action of a run's Q-network on every cell, per battery level: [len(batteries), size, size].
    The observations are the env's own (`observe` of each state), so the map follows its encoding."""
    from envs.delivery import DeliveryState
    from oprl_cli.assemble import build

    cfg = from_toml(tracker.download_text(run_id, "config.toml"))
    _, _, learner = build(cfg)
    learner.load_policy_state(0, tracker.download_torch(run_id, "policy.pt"))
    env = make_env(cfg).unwrapped
    assert isinstance(env, ChargingDeliveryEnv)  # the delivery tables' env
    cells = [(row, col) for row in range(env.size) for col in range(env.size)]
    obs = np.stack([env.observe(DeliveryState(0, r, c, b, package, charges)) for b in batteries for r, c in cells])
    actions = learner.act([obs], [None])[0]
    return actions.reshape(len(batteries), env.size, env.size)


def plot_policy_maps(
    tracker: RunSource, col: Collected, path: Path, batteries: Sequence[int] = (18, 10, 4)
) -> list[str]:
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


def delivery_tables(
    tracker: RunSource,
    budget: str,
    out: Path,
    experiments: Path | None = None,
    seeds: int | None = None,
    oprl: str = "oprl",
) -> TableSet:
    """`oprl` names the grid whose runs stand for OP-RL in Tables I-II, the baselines (their P column) and
    Figs. 6: the paper's configuration (`oprl`, the default) or an ablation grid, e.g. a fit chosen by its
    gap to eq. (9)'s optimum (issue 35: the Table II trace of the chosen fit's median seed)."""
    col = collect(tracker, "delivery", budget, experiments, seeds=seeds)
    ablation = _ablation(tracker, col, experiments, seeds, keep=oprl != "oprl")
    if oprl != "oprl":
        col = _standing_for_oprl(col, ablation, oprl)
    t2, t2_run = delivery_table2(tracker, col)
    tables = {
        "table1": (
            "Table I: eq. (10) per delta, OP-RL and the exact optimum (greedy evaluation, mean [95% bootstrap CI] over seeds)",
            delivery_table1(col),
        ),
        "table2": (
            f"Table II: learned weights along OP-RL's greedy episode ({t2_run or 'no OP-RL run'}) at each delivery and charge",
            t2,
        ),
        "baselines": (
            "Baselines: main-only gamma sweep, fixed weights [w_d, w_c], eq. (10), OP-RL (greedy evaluation, "
            "mean [95% bootstrap CI] and IQM over seeds; P(OP-RL delivers more) = P(X_OP-RL > X_row) + P(=)/2)",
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
    if ablation is not None:
        tables["ablation"] = (
            "Ablation of OP-RL's fixes (issue 16): greedy evaluation and the learned weights, mean [95% bootstrap CI] over seeds",
            ablation_table(tracker, ablation),
        )
        notes += ablation.notes
    # with --oprl the chosen grid's runs are drawn under their own grid's name (it is among the ablation's)
    balancer_cells = (col.grid("oprl") if oprl == "oprl" else []) + (list(ablation.cells.values()) if ablation else [])
    balanced = plot_balancer(
        tracker,
        balancer_cells,
        out / "balancer.png",
        "charges",
        "battery",
    )
    contrasted = plot_contrasts(
        tracker,
        balancer_cells,
        out / "clauses.png",
        "charges",
        "battery",
    )
    figures = {
        "fig6a.png": "Fig. 6a: training deliveries per episode, OP-RL vs main-only gammas (mean and 95% bootstrap band over seeds)",
        "fig6b.png": "Fig. 6b: training deliveries per episode, OP-RL vs fixed weights",
        "fig7.png": "Fig. 7 analogue: greedy action per cell at battery 18, 10, 4 (package 2 showing, 1 charge so far); "
        + "; ".join(maps),
    }
    if balanced:
        figures["balancer.png"] = (
            "OP-RL's balancer over training (seed 0 of each configuration: " + balanced + "): the Pareto-only share "
            "of the ordered pairs, the largest logit gap, and w_charges at the buffer's charges by battery"
        )
    if contrasted:
        figures["clauses.png"] = (
            "Where each clause of OP-Pareto pulls w_charges (seed 0 of " + contrasted + "): per WeightUpdate, the "
            "better minus the worse trajectory's charges per battery bin, averaged over the absolute and the "
            "Pareto-only pairs (above 0: the fit raises w_charges there)"
        )
    return TableSet("delivery", budget, tables, figures, notes, provenance(tracker, col), links=run_links(tracker, col))


def _ablation(
    tracker: RunSource, baselines: Collected, experiments: Path | None, seeds: int | None = None, keep: bool = False
) -> Collected | None:
    """The ablation grids' runs, when the experiments file has such grids and one that is not also a
    baseline (the ablation's all-fixes grid is the `oprl` grid) has runs (with `keep`, whenever the file
    has ablation grids)."""
    try:
        found = collect(tracker, baselines.env, baselines.budget, experiments, comparison="ablation", seeds=seeds)
    except ConfigError:  # no ablation grids in this experiments file
        return None
    shared = {c.config_hash for cell in baselines.cells.values() for c in cell.configs}
    ran = {h for cell in found.cells.values() if len(cell.runs) for h in cell.runs["config_hash"]}
    return found if keep or ran - shared else None


def _standing_for_oprl(baselines: Collected, ablation: Collected | None, grid: str) -> Collected:
    """`baselines` with the ablation grid `grid`'s cells in place of the `oprl` grid's (`--oprl`); a
    ConfigError naming the allowed grids when the experiments file has no such ablation grid, or when it
    has no finished run (a table of OP-RL rows all "—" would read as a result)."""
    grids = sorted({c.grid for c in ablation.cells.values()}) if ablation else []
    chosen = [c for c in ablation.cells.values() if c.grid == grid] if ablation else []
    if not chosen:
        raise ConfigError(f"--oprl {grid!r}: no such ablation grid; allowed: oprl, {', '.join(grids) or '(none)'}")
    if not any(len(c.runs) for c in chosen):
        raise ConfigError(f"--oprl {grid!r}: the grid has no finished run at this budget and these seeds")
    cells = {key: cell for key, cell in baselines.cells.items() if key[0] != "oprl"}
    cells.update({("oprl", c.setting): dataclasses.replace(c, grid="oprl") for c in chosen})
    replaced = {f"missing run: {name}" for cell in baselines.grid("oprl") for name in cell.missing}
    notes = [n for n in baselines.notes if n not in replaced]  # the chosen grid's are the ablation's notes
    return dataclasses.replace(baselines, cells=cells, notes=notes)


# --- Doom: Table III, the baselines, Figs. 8 and 10 -------------------------------------------------
