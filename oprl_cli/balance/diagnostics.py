"""What one OP-RL iteration did, as `balancer/` metrics: the quantities that show the weight net
balancing or collapsing to the main objective over training.

- `pairs_absolute` / `pairs_pareto_only`: the strictly ordered pairs by the clause of Definition 2 that
  orders them (a larger main return, or Pareto dominance with the main returns tied).
- `logit_gap_max` / `logit_gap_mean`: max minus min of the weight net's pre-softmax outputs at the
  buffer's rewarding steps. Past a gap of ~20 the softmax saturates and its gradient vanishes, so a net
  that got there cannot move again.
- `w_<objective>/<feature>_<lo>-<hi>`: the mean learned weight of each objective at the buffer's steps
  where that objective was rewarded, binned by the env's state feature (battery on charging & delivery,
  health on Doom; the paper's Table II and Fig. 10 read the same quantity off one greedy episode).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import torch
from gymnasium import spaces

BINS = 4


class StateFeature(NamedTuple):
    """The env's state feature the weights are shown against, and its bin edges."""

    name: str
    index: int
    """Its column in the flat observation (or in a Dict observation's `features`)."""
    edges: np.ndarray
    """BINS + 1 edges over the feature's range in the observation space."""


def state_feature(name: str | None, feature_names: tuple[str, ...], space: spaces.Space) -> StateFeature | None:
    """The feature `name` with bins over its observation-space bounds; None when the env names none."""
    if name is None:
        return None
    box = space["features"] if isinstance(space, spaces.Dict) else space
    index = feature_names.index(name)
    low, high = float(box.low.reshape(-1)[index]), float(box.high.reshape(-1)[index])
    return StateFeature(name, index, np.linspace(low, high, BINS + 1))


def pair_clauses(returns: np.ndarray, pairs: np.ndarray) -> dict[str, float]:
    """Ordered pairs (better, worse) counted by the clause that orders them."""
    absolute = returns[pairs[:, 0], 0] > returns[pairs[:, 1], 0] if len(pairs) else np.zeros(0, bool)
    return {"balancer/pairs_absolute": float(absolute.sum()), "balancer/pairs_pareto_only": float((~absolute).sum())}


def logit_gaps(logits: torch.Tensor) -> dict[str, float]:
    """[N, d] pre-softmax outputs -> the largest and the mean gap between objectives."""
    if not len(logits):
        return {}
    gap = logits.max(-1).values - logits.min(-1).values
    return {"balancer/logit_gap_max": float(gap.max()), "balancer/logit_gap_mean": float(gap.mean())}


def weights_by_state(
    weights: np.ndarray, rewards: np.ndarray, values: np.ndarray, feature: StateFeature, names: tuple[str, ...]
) -> dict[str, float]:
    """Mean w_i over the steps where objective i was rewarded, per bin of the state feature (empty bins
    are left out)."""
    bins = np.clip(np.digitize(values, feature.edges[1:-1]), 0, BINS - 1)
    out = {}
    for i, objective in enumerate(names):
        rewarded = rewards[:, i] != 0
        for b in range(BINS):
            rows = rewarded & (bins == b)
            if rows.any():
                lo, hi = feature.edges[b], feature.edges[b + 1]
                out[f"balancer/w_{objective}/{feature.name}_{lo:g}-{hi:g}"] = float(weights[rows, i].mean())
    return out
