"""The ablation of OP-RL's fixes (issue 16) and the balancer's diagnostics over training, from the runs.

`oprl compare ablation` runs the grids of experiments.toml marked `comparison = "ablation"` (OP-RL before
the fixes, each fix alone, all of them); `oprl table` then writes `ablation.md` and `balancer.png` beside
the env's other tables. Everything is read from MLflow: greedy evaluation (`eval/`), the per-iteration
`balancer/` metrics of `balance/diagnostics.py`, and the greedy trace (`eval_trace.csv`).
"""

from __future__ import annotations

import io
import math
import re
from pathlib import Path

import numpy as np
import pandas as pd

from oprl_cli import paper
from oprl_cli.collect import MISSING, Cell, Collected
from oprl_cli.config import DeliveryConfig
from oprl_cli.stats import fmt_interval
from oprl_cli.tracking import RunSource

LOW_BATTERY = 9
REFERENCE_TOLERANCE = 0.02
"""Issue 35's target: the net's eq. (9) loss at the fit's end within 2% of the convex reference, or below it."""
"""Table II's "charging at low battery": a charge taken with at most this much battery left."""


def _history_max(tracker: RunSource, run_id: str, key: str) -> float:
    return max((value for _, value in tracker.metric_history(run_id, key)), default=float("nan"))


def reference_fits(tracker: RunSource, run_id: str) -> tuple[float, float]:
    """From the run's `balancer/reference_gap_rel` (NaN, NaN for runs made before it was logged): the share
    of its WeightUpdates whose fit ended within REFERENCE_TOLERANCE of eq. (9)'s convex reference, or below
    it, and how far above it the LAST one ended (the fit whose weights the greedy evaluation reads)."""
    history = sorted(tracker.metric_history(run_id, "balancer/reference_gap_rel"))
    if not history:
        return math.nan, math.nan
    gaps = [value for _, value in history]
    return float(np.mean([gap <= REFERENCE_TOLERANCE for gap in gaps])), float(gaps[-1])


def _greedy_charge_weights(tracker: RunSource, run_id: str, capacity: int) -> tuple[float, float, float]:
    """Mean w_charges over the greedy episodes' charges: all of them, those taken at battery <= LOW_BATTERY,
    and those at full battery (a bump on the station: the battery after the step is the capacity and was at
    least capacity - 1)."""
    trace = pd.read_csv(io.StringIO(tracker.download_text(run_id, "eval_trace.csv")))  # every FINISHED run has it
    charges = trace[trace["r_charges"] > 0]
    # the trace's `battery` is the state before the step (the decision's battery)
    low = charges[charges["battery"] <= LOW_BATTERY]["w_charges"]
    full = charges[charges["battery"] >= capacity - 1]["w_charges"]
    return _mean(charges["w_charges"]), _mean(low), _mean(full)


def _mean(values: pd.Series) -> float:
    return float(values.mean()) if len(values) else math.nan


def _fmt(values: list[float]) -> str:
    values = [v for v in values if not math.isnan(v)]
    return fmt_interval(values) if values else MISSING


def paper_row() -> dict[str, object]:
    """The paper's OP-RL in the ablation's columns, from Table II's greedy trajectory (one episode, so no
    interval): a charge is an event where the process's j grows, at the battery Table II lists for it
    (15, 5, 7, 5, 8); the last event's i/j are the deliveries and charges. The paper reports no logit gaps.
    Full battery: our env's default capacity (DeliveryConfig, 20; the paper gives 20 units per charge)."""
    done = [tuple(int(x) for x in p.split("/")) for p in paper.TABLE2["process"]]
    grew = [k for k in range(len(done)) if done[k][1] > (done[k - 1][1] if k else 0)]
    battery, w_c = paper.TABLE2["battery"], paper.TABLE2["w_c"]
    every = [w_c[k] for k in grew]
    low = [w_c[k] for k in grew if battery[k] <= LOW_BATTERY]
    full = [w_c[k] for k in grew if battery[k] >= DeliveryConfig().capacity - 1]
    return {
        "configuration": "the paper (Table II)",
        "seeds": MISSING,
        "deliveries": str(done[-1][0]),
        "charges": str(done[-1][1]),
        "w_c at charges": f"{np.mean(every):.2f}",
        f"w_c at charges, battery <= {LOW_BATTERY}": f"{np.mean(low):.2f}" if low else MISSING,
        "w_c at charges, full battery": f"{np.mean(full):.2f}" if full else MISSING,
        "largest logit gap": MISSING,
        "fits within 2% of eq. (9)'s optimum": MISSING,
    }


def ablation_table(tracker: RunSource, col: Collected) -> pd.DataFrame:
    """One row per ablation grid: greedy deliveries and charges, the weights at greedy charges, the
    largest logit gap over training and the share of WeightUpdates whose fit reached eq. (9)'s convex
    reference (mean [95% bootstrap CI] over seeds); last, the paper's OP-RL (`paper_row`) for reference."""
    rows: list[dict[str, object]] = []
    for cell in col.cells.values():
        ids = list(cell.runs["run_id"]) if len(cell.runs) else []
        capacity = cell.configs[0].delivery.capacity
        weights = [_greedy_charge_weights(tracker, run_id, capacity) for run_id in ids]
        rows.append(
            {
                "configuration": cell.grid,
                "seeds": len(ids),
                "deliveries": fmt_interval(cell.values("deliveries")),
                "charges": fmt_interval(cell.values("charges")),
                "w_c at charges": _fmt([w[0] for w in weights]),
                f"w_c at charges, battery <= {LOW_BATTERY}": _fmt([w[1] for w in weights]),
                "w_c at charges, full battery": _fmt([w[2] for w in weights]),
                "largest logit gap": _fmt([_history_max(tracker, r, "balancer/logit_gap_max") for r in ids]),
                "fits within 2% of eq. (9)'s optimum": _fmt([reference_fits(tracker, r)[0] for r in ids]),
            }
        )
    return pd.DataFrame([*rows, paper_row()])


def _first_runs(cells: list[Cell]) -> list[tuple[str, str]]:
    """(grid, run id of its lowest seed) per cell with runs, each run once (the ablation's all-fixes grid
    and the baselines' oprl grid hold the same runs)."""
    seen: dict[str, str] = {}
    for cell in cells:
        if len(cell.runs):
            seen.setdefault(str(cell.runs.sort_values("seed").iloc[0]["run_id"]), cell.grid)
    return [(grid, run_id) for run_id, grid in seen.items()]


def _low_edge(key: str) -> float:
    """The low edge of a bin's metric key `..._<lo>-<hi>`."""
    low = re.match(r"-?[^-]+", key.rsplit("_", 1)[1])
    assert low is not None  # a bin name has its edges (diagnostics.bin_name)
    return float(low[0])


def plot_balancer(tracker: RunSource, cells: list[Cell], path: Path, objective: str, feature: str) -> str | None:
    """Per cell (one line each, seed 0's run): ordered pairs by clause, the largest logit gap, and the weight
    of `objective` at its rewarded steps per bin of `feature`, over env steps; for runs that logged the
    convex reference of eq. (9), its weights (dashed) and a fourth panel, the net's end-of-fit loss beside
    the reference's. None when no run has them."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    runs = _first_runs(cells)
    if not runs:
        return None
    histories = {
        run_id: {k: np.asarray(tracker.metric_history(run_id, k)).reshape(-1, 2) for k in tracker.metric_keys(run_id)}
        for _, run_id in runs
    }
    # runs since the convex reference of eq. (9) (balance/reference.py) also get its panel and its weights
    with_reference = any("balancer/reference_loss" in h for h in histories.values())
    fig, axes = plt.subplots(1, 4 if with_reference else 3, figsize=(20 if with_reference else 15, 4))
    for label, run_id in runs:
        history = histories[run_id]
        pareto, absolute = history.get("balancer/pairs_pareto_only"), history.get("balancer/pairs_absolute")
        if pareto is not None and absolute is not None and len(pareto) == len(absolute):
            axes[0].plot(pareto[:, 0], pareto[:, 1] / np.maximum(pareto[:, 1] + absolute[:, 1], 1), label=label)
        if "balancer/logit_gap_max" in history:
            axes[1].plot(*history["balancer/logit_gap_max"].T, label=label)
        bins = [k for k in history if k.startswith(f"balancer/w_{objective}/{feature}_")]
        for key in sorted(bins, key=_low_edge):
            (line,) = axes[2].plot(*history[key].T, label=f"{label}: {key.rsplit('/', 1)[1]}")
            ref = history.get(key.replace("balancer/w_", "balancer/ref_w_", 1))
            if ref is not None:  # the reference's weight in the same bin, dashed in the same colour
                axes[2].plot(*ref.T, ls="--", color=line.get_color())
        if with_reference and "balancer/reference_loss" in history:
            (line,) = axes[3].plot(*history["balancer/loss_end"].T, label=f"{label}: net")
            axes[3].plot(
                *history["balancer/reference_loss"].T, ls="--", color=line.get_color(), label=f"{label}: reference"
            )
    axes[0].set(title="Pareto-only share of the ordered pairs", xlabel="env steps")
    axes[1].set(title="largest logit gap (softmax saturates past ~20)", xlabel="env steps")
    axes[2].set(title=f"w_{objective} at its rewarded steps, by {feature}", xlabel="env steps", ylim=(-0.02, 1.02))
    if with_reference:
        axes[2].set_title(f"w_{objective} at its rewarded steps, by {feature}\n(dashed: eq. (9)'s convex reference)")
        axes[3].set(
            title="eq. (9) per pair at the fit's end:\nnet (solid) vs convex reference (dashed)", xlabel="env steps"
        )
    for ax in axes:
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return ", ".join(label for label, _ in runs)


def plot_contrasts(tracker: RunSource, cells: list[Cell], path: Path, objective: str, feature: str) -> str | None:
    """Per cell whose seed-0 run logged them (one row each), the `balancer/contrast_<objective>/<clause>/`
    metrics over env steps, one line per bin of `feature`: where each clause of OP-Pareto pulls the weight
    of `objective` (above 0: up). None when no run has them (runs made before the metric existed)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    clauses = ("absolute", "pareto_only")
    rows = []
    for grid, run_id in _first_runs(cells):
        keys = [k for k in tracker.metric_keys(run_id) if k.startswith(f"balancer/contrast_{objective}/")]
        if keys:
            rows.append((grid, run_id, keys))
    if not rows:
        return None
    fig, axes = plt.subplots(len(rows), 2, figsize=(11, 3.2 * len(rows)), squeeze=False)
    for (label, run_id, keys), row in zip(rows, axes, strict=True):
        for clause, ax in zip(clauses, row, strict=True):
            prefix = f"balancer/contrast_{objective}/{clause}/{feature}_"
            for key in sorted(
                (k for k in keys if k.startswith(prefix)), key=lambda k: float(k[len(prefix) :].split("-")[0])
            ):
                history = np.asarray(tracker.metric_history(run_id, key)).reshape(-1, 2)
                ax.plot(*history.T, label=f"{feature} {key[len(prefix) :]}")
            ax.axhline(0, color="grey", lw=0.6)
            ax.set(
                title=f"{label}: {clause.replace('_', '-')} pairs",
                xlabel="env steps",
                ylabel=f"contrast of {objective}",
            )
            ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return ", ".join(label for label, _, _ in rows)
