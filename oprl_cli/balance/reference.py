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

Where a rewarding step rewards two objectives at once their weights share the step's simplex and the
relaxation above no longer holds: `reference_optimum` says so by returning None.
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


def separable(rewards: np.ndarray) -> bool:
    """Every rewarding row rewards exactly one objective (the condition under which the reference holds)."""
    return bool(np.all((rewards != 0).sum(axis=1) <= 1))


def collected(rewards: np.ndarray, offsets: np.ndarray, bins: np.ndarray, n_bins: int) -> np.ndarray:
    """[trajectories, objectives, bins]: the reward of each objective each trajectory collected in each bin
    (trajectory j's rows are offsets[j]:offsets[j+1])."""
    n, d = len(offsets) - 1, rewards.shape[1]
    owner = np.repeat(np.arange(n), np.diff(offsets))
    out = np.zeros((n, d, n_bins))
    for i in range(d):
        np.add.at(out[:, i], (owner, bins), rewards[:, i])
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
    state bin of each row) and its ordered pairs ([P, 2], better first). None when a row rewards two
    objectives at once or there is no pair."""
    if not len(pairs) or not separable(rewards):
        return None
    c = collected(rewards, offsets, bins, n_bins)
    d = c.shape[1]
    diff = (c[pairs[:, 0]] - c[pairs[:, 1]]).reshape(len(pairs), d * n_bins)  # margin = diff @ w
    rewarded = np.zeros((d, n_bins), bool)
    for i in range(d):
        rewarded[i] = np.bincount(bins[rewards[:, i] != 0], minlength=n_bins)[:n_bins] > 0
    free = np.flatnonzero(rewarded.reshape(-1))  # a group never rewarded adds nothing to any return
    a = diff[:, free]

    def objective(w: np.ndarray) -> tuple[float, np.ndarray]:
        loss, slope = bt_loss(a @ w, label_noise)
        return loss, a.T @ slope

    solved = minimize(
        objective, np.full(len(free), 0.5), jac=True, method="L-BFGS-B", bounds=[(0.0, 1.0)] * len(free),
        options={"maxiter": 1000, "ftol": 1e-12, "gtol": 1e-9},
    )  # fmt: skip
    w = np.full(d * n_bins, np.nan)
    w[free] = solved.x
    margins = a @ solved.x
    return Reference(float(bt_loss(margins, label_noise)[0]), float(np.mean(margins > 0)), w.reshape(d, n_bins))
