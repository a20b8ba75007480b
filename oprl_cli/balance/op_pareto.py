"""OP-Pareto dominance (Definition 2) between trajectory return vectors, and the ranking used by the
elitist retention buffer (Sec. V-A). Objectives are maximised and the main objective is column 0.

Names and semantics follow morl-baselines: `pareto_dominates(a, b)` is all(a >= b) and any(a > b).

OP-Pareto: tau1 >_pf tau2 iff tau1's main return is strictly larger (absolute dominance) or tau1
Pareto-dominates tau2. The relation is a strict partial order (irreflexive; antisymmetric because
Pareto dominance implies a main return >= the other's; transitive by cases), and two trajectories
with different main returns are always comparable. So every non-dominated front holds trajectories
of one main return that are mutually Pareto-incomparable on the auxiliaries, and the fronts are
sorted by main return first.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt


def pareto_dominates(a: np.ndarray, b: np.ndarray) -> bool:
    """Definition 1: a is no worse in every objective and strictly better in one."""
    return bool(np.all(a >= b) and np.any(a > b))


def op_pareto_dominates(a: np.ndarray, b: np.ndarray) -> bool:
    """Definition 2: absolute dominance on the main objective (index 0), or Pareto dominance."""
    return bool(a[0] > b[0] or pareto_dominates(a, b))


def dominance_matrix(returns: np.ndarray) -> np.ndarray:
    """D[i, j] = (trajectory i >_pf trajectory j), for all pairs at once.

    Args:
        returns: [N, d] undiscounted return vectors, main objective first.

    Returns:
        [N, N] bool matrix; O(N^2 d) memory and time, vectorised.
    """
    a, b = returns[:, None, :], returns[None, :, :]
    pareto: npt.NDArray[np.bool_] = np.all(a >= b, axis=-1) & np.any(a > b, axis=-1)
    return (returns[:, None, 0] > returns[None, :, 0]) | pareto


def by_absolute_clause(returns: np.ndarray, pairs: np.ndarray) -> np.ndarray:
    """For [P, 2] strictly ordered pairs (better, worse): True where the absolute clause orders the pair
    (a larger main return), False where only Pareto dominance does (main returns tied)."""
    if not len(pairs):
        return np.zeros(0, dtype=bool)
    absolute: npt.NDArray[np.bool_] = returns[pairs[:, 0], 0] > returns[pairs[:, 1], 0]
    return absolute


def front_ranks(dominance: np.ndarray) -> np.ndarray:
    """Non-dominated sorting: rank 0 for trajectories no one dominates, rank 1 once those are
    removed, and so on (NSGA-II fronts under OP-Pareto)."""
    n = len(dominance)
    ranks = np.full(n, -1, dtype=np.int64)
    remaining = np.ones(n, dtype=bool)
    rank = 0
    while remaining.any():
        dominated = (dominance[remaining][:, remaining]).any(axis=0)
        idx = np.flatnonzero(remaining)[~dominated]
        ranks[idx] = rank
        remaining[idx] = False
        rank += 1
    return ranks


def top_k(returns: np.ndarray, k: int, age: np.ndarray) -> np.ndarray:
    """Indices of the K "preference optimal" trajectories (Sec. V-A, Algorithm 1 line 7).

    Whole fronts are kept in rank order; the last front that does not fit entirely is cut by
    preferring the newest trajectories (smallest `age`), which reflect the current policy.
    """
    ranks = front_ranks(dominance_matrix(returns))
    order = np.lexsort((age, ranks))  # primary: rank ascending, then age ascending
    return np.sort(order[:k])
