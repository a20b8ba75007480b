"""The elitist retention buffer of trajectories (Sec. V-A).

Each trajectory is stored by its return vector and its REWARDING transitions only: a transition
whose reward vector is zero adds nothing to the learned return sum_t w(s_t, a_t) . r_t of eq. (8),
whatever its weight, so dropping it changes neither the loss nor its gradient and keeps the
buffer small (a Doom trajectory of 1000 frames has a few dozen rewarding ones).
"""

from __future__ import annotations

from typing import Any, NamedTuple

import numpy as np
import torch

from oprl_cli import obs as obs_util
from oprl_cli.balance.base import Trajectory
from oprl_cli.balance.op_pareto import dominance_matrix, top_k


class Packed(NamedTuple):
    """The buffer's rewarding transitions, concatenated, as tensors."""

    obs: obs_util.Obs
    """A tensor, or a dict of tensors for Dict observation spaces."""
    actions: torch.Tensor
    rewards: torch.Tensor
    offsets: np.ndarray
    """offsets[i]:offsets[i+1] are trajectory i's rows."""


class TrajectoryBuffer:
    """At most `capacity` (M) trajectories; `retain(k)` keeps the top K under OP-Pareto."""

    def __init__(self, capacity: int):
        self.capacity = capacity
        self.returns: list[np.ndarray] = []
        self.rows: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
        self.born: list[int] = []
        self._count = 0

    def __len__(self) -> int:
        return len(self.returns)

    @property
    def full(self) -> bool:
        return len(self) >= self.capacity

    def add(self, traj: Trajectory) -> None:
        if self.full:
            raise RuntimeError("trajectory buffer is full; retain() before adding")
        keep = np.flatnonzero(np.any(traj.rewards != 0, axis=1))
        self.returns.append(traj.rewards.sum(axis=0).astype(np.float64))
        self.rows.append((obs_util.index(traj.obs, keep), traj.actions[keep], traj.rewards[keep]))
        self.born.append(self._count)
        self._count += 1

    def return_matrix(self) -> np.ndarray:
        return np.stack(self.returns)

    def ordered_pairs(self) -> np.ndarray:
        """[P, 2] index pairs (i, j) with trajectory i >_pf trajectory j (strict order)."""
        return np.argwhere(dominance_matrix(self.return_matrix()))

    def retain(self, k: int) -> None:
        """Keep the top K trajectories (Algorithm 1, line 7)."""
        if len(self) <= k:
            return
        age = self._count - np.asarray(self.born)
        keep = top_k(self.return_matrix(), k, age)
        self.returns = [self.returns[i] for i in keep]
        self.rows = [self.rows[i] for i in keep]
        self.born = [self.born[i] for i in keep]

    def pack(self) -> Packed:
        counts = np.array([len(a) for _, a, _ in self.rows])
        offsets = np.concatenate([[0], np.cumsum(counts)])
        # screens stay uint8 (the encoder scales them); everything else becomes float32
        obs = obs_util.tree_map(
            lambda a: torch.from_numpy(a if a.dtype == np.uint8 else a.astype(np.float32)),
            obs_util.concat([o for o, _, _ in self.rows]),
        )
        actions = torch.from_numpy(np.concatenate([a for _, a, _ in self.rows]).astype(np.int64))
        rewards = torch.from_numpy(np.concatenate([r for _, _, r in self.rows]).astype(np.float32))
        return Packed(obs, actions, rewards, offsets)

    def state_dict(self) -> dict[str, Any]:
        return {"returns": self.returns, "rows": self.rows, "born": self.born, "count": self._count}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.returns, self.rows, self.born = state["returns"], state["rows"], state["born"]
        self._count = state["count"]
