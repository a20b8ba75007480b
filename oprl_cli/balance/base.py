"""The reward-scheme interface: reward vectors in, the learner's scalar reward out."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import torch


class Trajectory(NamedTuple):
    """One full episode as the trainer saw it."""

    obs: np.ndarray
    """[T, *obs_shape] observations at which each action was taken."""
    actions: np.ndarray
    """[T] actions."""
    rewards: np.ndarray
    """[T, reward_dim] reward vectors."""


class RewardScheme:
    """Turns reward vectors into the scalar the learner optimises via weights w(s, a) (Sec. III-B).

    `scalarize` is called at LEARNING time on stored vectors, so a scheme whose weights change
    (OP-RL) always trains the learner on its current weights.
    """

    reward_dim: int

    def weights(self, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """[batch, reward_dim] weights of each state-action pair."""
        raise NotImplementedError

    def scalarize(self, obs: torch.Tensor, actions: torch.Tensor, rewards: torch.Tensor) -> torch.Tensor:
        """r_w(s, a) = sum_i w_i(s, a) * r_i(s, a), the balanced reward of eq. (4)."""
        with torch.no_grad():
            return (self.weights(obs, actions) * rewards).sum(-1)

    def observe_episode(self, trajectory: Trajectory) -> None:
        """Called by the trainer with every finished episode."""

    def ready(self) -> bool:
        """True when `update()` is due."""
        return False

    def update(self) -> dict[str, float]:
        """One balancing phase; returns `balancer/` metrics."""
        return {}

    def state_dict(self) -> dict[str, object]:
        return {}

    def load_state_dict(self, state: dict[str, object]) -> None:
        """Restore what `state_dict` returned."""
