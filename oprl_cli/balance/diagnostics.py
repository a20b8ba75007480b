"""What one OP-RL iteration did, as `balancer/` metrics: the quantities that show the weight net
balancing or collapsing to the main objective over training.

- `pairs_absolute` / `pairs_pareto_only`: the strictly ordered pairs by the clause of Definition 2 that
  orders them (a larger main return, or Pareto dominance with the main returns tied).
- `logit_gap_max` / `logit_gap_mean`: max minus min of the weight net's pre-softmax outputs at the
  buffer's rewarding steps. Past a gap of ~20 the softmax saturates and its gradient vanishes, so a net
  that got there cannot move again.
- `contrast_<objective>/<clause>/<feature>_<lo>-<hi>`: over the pairs one clause orders, the mean of
  (reward of that objective collected in that bin by the better trajectory) minus (by the worse). It is
  the direction eq. (9) pulls the weight there: at a fit's start every pair pulls alike and the gradient
  on w_i at a state is minus this sum, so a positive contrast raises w_i in that bin. A reward both
  trajectories collect alike (a charge every trajectory needs) cancels and leaves its weight unlearned.
- `min_rewarded_w`: the smallest weight the net gives a rewarded objective at a rewarding step (below
  ~1e-6 the softmax is saturated there: its gradient w(1 - w) has vanished).
- `reference_loss`, `reference_accuracy`, `ref_w_<objective>/<feature>_<lo>-<hi>`: the convex reference
  of eq. (9) on the fitted pairs (`reference.py`): its loss per pair, its pair accuracy and its weights;
  `loss_end` is the net's eq. (9) loss on the same pairs at the END of the fit (`loss` is the mean over
  the fit's batches), `reference_gap` = loss_end - reference_loss and `reference_gap_rel` that gap over
  reference_loss: above 0 the net has not reached eq. (9)'s optimum.
- `w_<objective>/<feature>_<lo>-<hi>`: the mean learned weight of each objective at the buffer's steps
  where that objective was rewarded, binned by the env's state feature (battery on charging & delivery,
  health on Doom; the paper's Table II and Fig. 10 read the same quantity off one greedy episode).
"""

from __future__ import annotations

from typing import Any, NamedTuple

import numpy as np
import torch
from gymnasium import spaces

from oprl_cli.balance import reference
from oprl_cli.balance.buffer import Packed
from oprl_cli.balance.op_pareto import by_absolute_clause

BINS = 4


class StateFeature(NamedTuple):
    """The env's state feature the weights are shown against, and its bin edges."""

    name: str
    column: int
    """Its column in the flat observation (or in a Dict observation's `features`)."""
    edges: np.ndarray
    """BINS + 1 edges over the feature's range in the observation space."""


def state_feature(name: str | None, feature_names: tuple[str, ...], space: spaces.Space[Any]) -> StateFeature | None:
    """The feature `name` with bins over its observation-space bounds; None when the env names none."""
    if name is None:
        return None
    box = space["features"] if isinstance(space, spaces.Dict) else space
    assert isinstance(box, spaces.Box)  # the env's named features are a flat Box (or a Dict's `features`)
    column = feature_names.index(name)
    low, high = float(box.low.reshape(-1)[column]), float(box.high.reshape(-1)[column])
    return StateFeature(name, column, np.linspace(low, high, BINS + 1))


def feature_values(packed: Packed, feature: StateFeature) -> np.ndarray:
    """The state feature at each of the buffer's rewarding rows."""
    vec = packed.obs["features"] if isinstance(packed.obs, dict) else packed.obs
    values: np.ndarray = vec[:, feature.column].numpy()
    return values


def pair_clauses(returns: np.ndarray, pairs: np.ndarray) -> dict[str, float]:
    """Ordered pairs (better, worse) counted by the clause that orders them."""
    absolute = by_absolute_clause(returns, pairs)
    return {"balancer/pairs_absolute": float(absolute.sum()), "balancer/pairs_pareto_only": float((~absolute).sum())}


def logit_gaps(logits: torch.Tensor) -> dict[str, float]:
    """[N, d] pre-softmax outputs -> the largest and the mean gap between objectives."""
    if not len(logits):
        return {}
    gap = logits.max(-1).values - logits.min(-1).values
    return {"balancer/logit_gap_max": float(gap.max()), "balancer/logit_gap_mean": float(gap.mean())}


def state_bins(values: np.ndarray, feature: StateFeature) -> np.ndarray:
    """The bin (0..BINS-1) of each value of the feature."""
    bins: np.ndarray = np.clip(np.digitize(values, feature.edges[1:-1]), 0, BINS - 1)
    return bins


def bin_name(feature: StateFeature, b: int) -> str:
    return f"{feature.name}_{feature.edges[b]:g}-{feature.edges[b + 1]:g}"


def contrasts(
    returns: np.ndarray,
    pairs: np.ndarray,
    rewards: np.ndarray,
    offsets: np.ndarray,
    values: np.ndarray,
    feature: StateFeature,
    names: tuple[str, ...],
) -> dict[str, float]:
    """Per clause, objective and bin of the state feature: the better minus the worse trajectory's reward
    there, averaged over the clause's ordered pairs. `rewards`/`values` are the buffer's rows, trajectory
    i's at offsets[i]:offsets[i+1]; bins where the objective is never rewarded are left out."""
    bins = state_bins(values, feature)
    collected = reference.collected(rewards, offsets, bins, BINS)  # [trajectory, objective, bin]
    absolute = by_absolute_clause(returns, pairs)
    out = {}
    for clause, rows in (("absolute", absolute), ("pareto_only", ~absolute)):
        if not rows.any():
            continue
        diff = (collected[pairs[rows, 0]] - collected[pairs[rows, 1]]).mean(0)
        for i, objective in enumerate(names):
            for b in range(BINS):
                if np.any((rewards[:, i] != 0) & (bins == b)):
                    out[f"balancer/contrast_{objective}/{clause}/{bin_name(feature, b)}"] = float(diff[i, b])
    return out


def weights_by_state(
    weights: np.ndarray, rewards: np.ndarray, values: np.ndarray, feature: StateFeature, names: tuple[str, ...]
) -> dict[str, float]:
    """Mean w_i over the steps where objective i was rewarded, per bin of the state feature (empty bins
    are left out)."""
    bins = state_bins(values, feature)
    out = {}
    for i, objective in enumerate(names):
        rewarded = rewards[:, i] != 0
        for b in range(BINS):
            rows = rewarded & (bins == b)
            if rows.any():
                out[f"balancer/w_{objective}/{bin_name(feature, b)}"] = float(weights[rows, i].mean())
    return out


def rewarded_min(weights: np.ndarray, rewards: np.ndarray) -> dict[str, float]:
    """The smallest weight of a rewarded objective over the rewarding rows."""
    rewarded = rewards != 0
    return {"balancer/min_rewarded_w": float(weights[rewarded].min())} if rewarded.any() else {}


def reference_metrics(
    ref: reference.Reference, net_loss: float, feature: StateFeature | None, names: tuple[str, ...]
) -> dict[str, float]:
    """The convex reference beside the net's end-of-fit loss `net_loss` on the same pairs."""
    out = {
        "balancer/reference_loss": ref.loss,
        "balancer/reference_accuracy": ref.accuracy,
        "balancer/reference_gap": net_loss - ref.loss,
    }
    if ref.loss > 0:
        out["balancer/reference_gap_rel"] = (net_loss - ref.loss) / ref.loss
    for i, objective in enumerate(names):
        for b in range(ref.weights.shape[1]):
            if not np.isnan(ref.weights[i, b]):
                where = f"/{bin_name(feature, b)}" if feature is not None else ""
                out[f"balancer/ref_w_{objective}{where}"] = float(ref.weights[i, b])
    return out


def of_fit(
    logits: torch.Tensor,
    packed: Packed,
    returns: np.ndarray,
    pairs: np.ndarray,
    feature: StateFeature | None,
    names: tuple[str, ...],
) -> dict[str, float]:
    """The `balancer/` metrics of one fitted net: its logit gaps over the buffer's rewarding rows and,
    when the env names a state feature, the weights by bin and each clause's contrasts."""
    out = logit_gaps(logits)
    weights = torch.softmax(logits, -1).numpy()
    rewards = packed.rewards.numpy()
    out.update(rewarded_min(weights, rewards))
    if feature is not None:
        values = feature_values(packed, feature)
        out.update(weights_by_state(weights, rewards, values, feature, names))
        out.update(contrasts(returns, pairs, rewards, packed.offsets, values, feature, names))
    return out
