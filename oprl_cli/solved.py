"""`oprl solve`: what each reward asks of the policy on charging & delivery, solved exactly.

A learner's result mixes two things: the reward it maximises and how well it maximises it. On the delivery
game the second can be taken out: `envs/delivery_dp.py` gives the exact optimal policy of any balanced
reward w(s, a) . r(s, a) at the learner's discount (eq. (6)). This module feeds it the rewards of the
paper's baselines (each grid setting's own scheme, at its gamma), and OP-RL's rewards on saved buffers:
- eq. (9)'s convex optimum over weights constant per (objective, battery bin) (`reference.py`): the reward
  a perfect WeightUpdate with that state feature would hand the policy;
- the weight net refitted on the buffer from fresh nets with a grid's fit (the `oprl` grid's Adam, the
  `lbfgs` and `lbfgs-evals` grids' L-BFGS): the reward the loop's WeightUpdate does hand it.
Beside each, the DQN's greedy deliveries of the runs in an archive: where the exact policy of a reward
and the learner's result agree, the learner did its job and the reward decides the outcome.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import torch

from envs.delivery import ChargingDeliveryEnv
from envs.delivery_dp import Solved, Weights, solve_balanced
from oprl_cli.balance import make_scheme
from oprl_cli.balance.base import RewardScheme
from oprl_cli.balance.diagnostics import bin_name, state_bins
from oprl_cli.balance.oprl import OPRL
from oprl_cli.balance.probe import fresh_on_buffer, load_buffer
from oprl_cli.collect import Collected
from oprl_cli.config import ConfigError, RunConfig
from oprl_cli.registry import built_info, make_env
from oprl_cli.stats import fmt_interval

MISSING = "—"
OPRL_FITS = ("oprl", "lbfgs", "lbfgs-evals")
"""The grids whose WeightUpdate settings refit the buffers: the paper's Adam fit and the L-BFGS ones."""


def scheme_weights(scheme: RewardScheme) -> Weights:
    """A scheme's w(s, a) as the DP reads it (NumPy in and out)."""

    def weights(obs: np.ndarray, actions: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            out: np.ndarray = scheme.weights(torch.from_numpy(obs), torch.from_numpy(actions)).double().numpy()
        return out

    return weights


def binned_weights(table: np.ndarray, scheme: OPRL, fill: float) -> Weights:
    """w[i, bin of the state feature at s] from `table` [objectives, bins] (eq. (9)'s reference); `fill`
    where the buffer never rewards an objective in a bin (the reference does not pin those weights)."""
    feature = scheme.feature
    assert feature is not None  # the delivery game names its feature (battery)
    filled = np.where(np.isnan(table), fill, table)

    def weights(obs: np.ndarray, actions: np.ndarray) -> np.ndarray:
        return filled[:, state_bins(obs[:, feature.column], feature)].T

    return weights


def _solve(cfg: RunConfig, weights: Weights) -> Solved:
    game = make_env(cfg).unwrapped
    assert isinstance(game, ChargingDeliveryEnv)  # `oprl solve` refuses other envs
    return solve_balanced(game, weights, cfg.gamma, cfg.discount_ticks)


def _row(
    label: str, grid: str, cfg: RunConfig, solved: Sequence[Solved], col: Collected | None, gaps: Sequence[float] = ()
) -> dict[str, Any]:
    cell = col.cell(grid, cfg.setting) if col is not None and grid else None
    ran = cell is not None and len(cell.runs) > 0
    return {
        "reward": label,
        "gamma": cfg.gamma,
        "eq. (9) above its optimum, %": ", ".join(f"{100 * g:+.1f}" for g in gaps) or MISSING,
        "exact policy: deliveries": ", ".join(str(s.deliveries) for s in solved) or MISSING,
        "exact policy: charges": ", ".join(str(s.charges) for s in solved) or MISSING,
        "DQN seeds": len(cell.runs) if cell is not None and ran else MISSING,
        "DQN deliveries": fmt_interval(cell.values("deliveries")) if cell is not None and ran else MISSING,
        "DQN charges": fmt_interval(cell.values("charges")) if cell is not None and ran else MISSING,
    }


def baseline_rows(configs: list[tuple[str, RunConfig]], col: Collected | None) -> list[dict[str, Any]]:
    """One row per setting of the baselines' grids: a hand-designed reward (main-only, fixed weights, eq.
    (10)) solved exactly, beside what DQN learned from it; OP-RL's reward is learned and moves with every
    WeightUpdate, so its row has the DQN runs only (its rewards on saved buffers follow, `buffer_rows`)."""
    rows = []
    for grid, cfg in configs:
        if cfg.scheme.name == "oprl":
            rows.append(_row(f"{grid} {cfg.setting} (learned in the loop)", grid, cfg, [], col))
            continue
        scheme = make_scheme(cfg.scheme, built_info(cfg), np.random.default_rng(0))
        rows.append(_row(f"{grid} {cfg.setting}", grid, cfg, [_solve(cfg, scheme_weights(scheme))], col))
    return rows


def buffer_rows(
    buffer: Path, fits: dict[str, RunConfig], refit_seeds: int
) -> tuple[list[dict[str, Any]], dict[str, float]]:
    """eq. (9)'s reference on `buffer` (the weights it leaves free at 0 and at 1) and the nets of each fit
    refitted on it from `refit_seeds` fresh inits, solved exactly; and the reference's weights by bin."""
    base = fits["oprl"]
    info = built_info(base)
    scheme = OPRL(base.scheme.oprl, info, np.random.default_rng(0))
    scheme.buffer = load_buffer(buffer)
    buf = scheme.buffer
    ref = scheme.reference(buf.pack(), scheme.fitted_pairs(buf.return_matrix(), buf.ordered_pairs()))
    if ref is None or scheme.feature is None:
        raise ConfigError(f"{buffer}: no strictly ordered pair, so eq. (9) has no optimum to solve for")
    rows = [
        _row(f"eq. (9)'s optimum on {buffer.name}, unpinned weights {fill:g}", "", base, [solved], None, [0.0])
        for fill in (0.0, 1.0)
        for solved in [_solve(base, binned_weights(ref.weights, scheme, fill))]
    ]
    for grid, cfg in fits.items():
        solved, gaps = [], []
        for seed in range(refit_seeds):
            net = fresh_on_buffer(cfg.scheme.oprl, info, buffer, seed, cfg.channels_last)
            gaps.append(net.update()["balancer/reference_gap_rel"])  # one WeightUpdate of a fresh net
            solved.append(_solve(cfg, scheme_weights(net)))
        rows.append(_row(f"{grid} fit on {buffer.name} ({refit_seeds} fresh nets)", "", cfg, solved, None, gaps))
    feature = scheme.feature
    weights = {
        f"{buffer.name}: w_{name} at {bin_name(feature, b)}": float(ref.weights[i, b])
        for i, name in enumerate(info.objective_names)
        for b in range(ref.weights.shape[1])
    }
    return rows, weights


def solved_frames(
    configs: list[tuple[str, RunConfig]],
    fits: dict[str, RunConfig],
    buffers: Sequence[Path],
    col: Collected | None,
    refit_seeds: int = 3,
) -> tuple[pd.DataFrame, pd.DataFrame]:
    """`oprl solve`'s table, and eq. (9)'s optimal weights by battery bin on each buffer."""
    for buffer in buffers:  # a file that is not a saved buffer is refused before anything is solved
        load_buffer(buffer)
    rows = baseline_rows(configs, col)
    weights: dict[str, float] = {}
    for buffer in buffers:
        more, found = buffer_rows(buffer, fits, refit_seeds)
        rows.extend(more)
        weights.update(found)
    table = pd.DataFrame(
        [{"weight": k, "eq. (9)'s optimum": "free" if np.isnan(v) else f"{v:.2f}"} for k, v in weights.items()],
        columns=["weight", "eq. (9)'s optimum"],
    )
    return pd.DataFrame(rows), table


def fit_configs(configs: list[tuple[str, RunConfig]]) -> dict[str, RunConfig]:
    """The seed-0 config of each grid of OPRL_FITS among `configs` (the baselines' and the ablation's)."""
    found: dict[str, RunConfig] = {}
    for grid, cfg in configs:
        if grid in OPRL_FITS:
            found.setdefault(grid, cfg)
    return {grid: found[grid] for grid in OPRL_FITS if grid in found}
