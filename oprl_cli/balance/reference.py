"""The convex reference of eq. (9): the lowest Bradley-Terry loss any weights constant per (objective, bin
of the state feature) reach on a buffer's ordered pairs, found exactly.

Why it exists: where every rewarding step rewards ONE objective (charging & delivery, the Doom scenario),
a step's softmax weights enter the learned return of eq. (8) only through the rewarded objective's w_i,
and the softmax ties objectives together only at the same (s, a). Free weights w[i, b] in [0, 1], one per
objective i and state bin b, then make the learned return of trajectory j LINEAR in w,

    R_j(w) = sum_{i, b} w[i, b] * C[j, i, b]    (C: reward of objective i that j collected in bin b),

so eq. (9), the mean of softplus(R_worse - R_better) over the ordered pairs, is convex in w, and
L-BFGS-B with bounds finds its minimum. The weight net sees more than the bins (the whole state and the
action), so a net at eq. (9)'s optimum scores this or lower; one that scores higher has not reached it
(a saturated softmax, a stalled fit). With label noise the loss is no longer convex in the margin: the
value found is then a local minimum, not a bound.

Where a rewarding step rewards several objectives S at once (a kill and a pickup in one Doom step),
their weights share that step's simplex: such steps get weights of their own per (S, bin), one per
objective of S, with sum_{i in S} w[S, b, i] <= 1 (the softmax's sum over S, reached as the others go to
0). Returns stay linear and the constraints linear, so eq. (9) stays convex; SLSQP solves it then
(L-BFGS-B takes bounds only). `Reference.weights` reports the one-objective groups.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from scipy.optimize import minimize
from scipy.special import expit


class Reference(NamedTuple):
    """The minimum of eq. (9) over weights constant per (objective, state bin)."""

    loss: float
    """Mean eq. (9) over the pairs at the optimum (nats per pair)."""
    accuracy: float
    """Share of pairs whose order the optimal weights reproduce strictly (a tie counts as wrong)."""
    weights: np.ndarray
    """[objectives, bins]: the optimal weights; nan where an objective is never rewarded in a bin."""


def columns(rewards: np.ndarray, bins: np.ndarray, n_bins: int) -> tuple[np.ndarray, list[list[int]]]:
    """[rows, objectives]: the weight each row's reward of each objective is multiplied by (-1: none),
    and the groups of columns whose weights share a step's simplex. Columns i * n_bins + b are the
    one-objective groups (objective i rewarded alone in bin b); after them, for each (set S of objectives
    rewarded together, bin b) in order of first appearance, one column per objective of S."""
    d = rewards.shape[1]
    hit = rewards != 0
    col = _plain_columns(rewards, bins, n_bins)
    shared: dict[tuple[int, tuple[int, ...]], list[int]] = {}
    next_col = d * n_bins
    for row in np.flatnonzero(hit.sum(axis=1) > 1):
        objectives = tuple(int(i) for i in np.flatnonzero(hit[row]))
        key = (int(bins[row]), objectives)
        if key not in shared:
            shared[key] = list(range(next_col, next_col + len(objectives)))
            next_col += len(objectives)
        col[row, list(objectives)] = shared[key]
    return col, list(shared.values())


def _plain_columns(rewards: np.ndarray, bins: np.ndarray, n_bins: int) -> np.ndarray:
    """[rows, objectives]: column i * n_bins + b for each reward of objective i in bin b (-1: none)."""
    return np.where(rewards != 0, np.arange(rewards.shape[1])[None, :] * n_bins + bins[:, None], -1)


def collected(rewards: np.ndarray, offsets: np.ndarray, bins: np.ndarray, n_bins: int) -> np.ndarray:
    """[trajectories, objectives, bins]: the reward of each objective each trajectory collected in each bin
    (trajectory j's rows are offsets[j]:offsets[j+1]), whatever else its steps rewarded."""
    d = rewards.shape[1]
    by_column = collected_by_column(rewards, offsets, _plain_columns(rewards, bins, n_bins), d * n_bins)
    return by_column.reshape(len(offsets) - 1, d, n_bins)


def collected_by_column(rewards: np.ndarray, offsets: np.ndarray, col: np.ndarray, n_cols: int) -> np.ndarray:
    """[trajectories, columns]: the reward each trajectory collected under each weight of the reference
    (`col` from `columns`)."""
    n = len(offsets) - 1
    owner = np.repeat(np.arange(n), np.diff(offsets))
    out = np.zeros((n, n_cols))
    rows, objectives = np.nonzero(col >= 0)
    np.add.at(out, (owner[rows], col[rows, objectives]), rewards[rows, objectives])
    return out


def bt_loss(margins: np.ndarray, label_noise: float = 0.0) -> tuple[float, np.ndarray]:
    """Mean of eq. (9) over pairs with learned-return margins R_better - R_worse, and its derivative in each
    margin (the same mixture with a uniform response as `preference.preference_loss`)."""
    n = max(len(margins), 1)
    if label_noise == 0:
        return float(np.logaddexp(0.0, -margins).sum() / n), -expit(-margins) / n
    p = (1 - label_noise) * expit(margins) + label_noise / 2
    slope = (1 - label_noise) * expit(margins) * expit(-margins)
    return float(-np.log(p).sum() / n), -slope / p / n


def reference_optimum(
    rewards: np.ndarray,
    offsets: np.ndarray,
    bins: np.ndarray,
    n_bins: int,
    pairs: np.ndarray,
    label_noise: float = 0.0,
) -> Reference | None:
    """The convex reference on a buffer's rewarding rows (`rewards` [rows, objectives], `bins` [rows] the
    state bin of each row) and its ordered pairs ([P, 2], better first). None when there is no pair."""
    if not len(pairs):
        return None
    d = rewards.shape[1]
    col, simplices = columns(rewards, bins, n_bins)
    n_cols = d * n_bins + sum(len(group) for group in simplices)
    c = collected_by_column(rewards, offsets, col, n_cols)
    free = np.flatnonzero(np.bincount(col[col >= 0], minlength=n_cols) > 0)  # a weight never used adds nothing
    a = (c[pairs[:, 0]] - c[pairs[:, 1]])[:, free]  # margin = a @ w
    position = {int(k): j for j, k in enumerate(free)}

    def objective(w: np.ndarray) -> tuple[float, np.ndarray]:
        loss, slope = bt_loss(a @ w, label_noise)
        return loss, a.T @ slope

    bounds = [(0.0, 1.0)] * len(free)
    start = np.full(len(free), 0.5)
    if not simplices:
        solved = minimize(
            objective, start, jac=True, method="L-BFGS-B", bounds=bounds,
            options={"maxiter": 1000, "ftol": 1e-12, "gtol": 1e-9},
        )  # fmt: skip
    else:
        rows = np.zeros((len(simplices), len(free)))
        for g, group in enumerate(simplices):
            rows[g, [position[k] for k in group]] = 1.0
        start[[position[k] for group in simplices for k in group]] = 0.0  # feasible: 0.5 * |S| may exceed 1
        constraint = {"type": "ineq", "fun": lambda w: 1.0 - rows @ w, "jac": lambda w: -rows}
        solved = minimize(
            objective, start, jac=True, method="SLSQP", bounds=bounds, constraints=[constraint],
            options={"maxiter": 1000, "ftol": 1e-12},
        )  # fmt: skip
    w = np.full(n_cols, np.nan)
    w[free] = solved.x
    margins = a @ solved.x
    weights = w[: d * n_bins].reshape(d, n_bins)
    return Reference(float(bt_loss(margins, label_noise)[0]), float(np.mean(margins > 0)), weights)
