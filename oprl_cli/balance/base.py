"""The reward-scheme interface: reward vectors in, the learner's scalar reward out."""

from __future__ import annotations

from typing import Any, NamedTuple

import numpy as np
import torch

from oprl_cli import obs as obs_util


class Trajectory(NamedTuple):
    """One full episode as the trainer saw it."""

    obs: Any
    """[T, *obs_shape] observations at which each action was taken (a dict of arrays for Dict spaces)."""
    actions: np.ndarray
    """[T] actions."""
    rewards: np.ndarray
    """[T, reward_dim] reward vectors."""
    length: int = -1
    """Steps in the episode. The trainer passes only its REWARDING steps as rows (a zero reward vector
    adds nothing to sum_t w(s_t, a_t) . r_t, eq. (8)), so `length` may exceed the rows; -1 = the rows."""

    @property
    def returns(self) -> np.ndarray:
        returns: np.ndarray = self.rewards.sum(axis=0)
        return returns


class RewardScheme:
    """Turns reward vectors into the scalar the learner optimises via weights w(s, a) (Sec. III-B).

    `scalarize` is called at LEARNING time on stored vectors, so a scheme whose weights change
    (OP-RL) always trains the learner on its current weights.
    """

    reward_dim: int

    def weights(self, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """[batch, reward_dim] weights of each state-action pair."""
        raise NotImplementedError

    def scalarize(self, obs: obs_util.Obs, actions: torch.Tensor, rewards: torch.Tensor) -> torch.Tensor:
        """r_w(s, a) = sum_i w_i(s, a) * r_i(s, a), the balanced reward of eq. (4).

        Weights are computed only where the reward vector is non-zero (elsewhere r_w = 0 whatever w is):
        Doom's rewards are sparse, so OP-RL's CNN weight net runs on a few rows per rollout, not all.
        """
        with torch.no_grad():
            rows = rewards.ne(0).any(-1).nonzero().squeeze(-1)
            out = torch.zeros(len(rewards))
            if len(rows):
                w = self.weights(obs_util.index(obs, rows), actions[rows])
                out[rows] = (w * rewards[rows]).sum(-1)
            return out

    def modules(self) -> list[torch.nn.Module]:
        """The networks the scheme learns (OP-RL's weight net), laid out when a run is built (`assemble`)."""
        return []

    def constant_weights(self) -> torch.Tensor | None:
        """[reward_dim] weights when they never depend on (s, a) or on training (main-only, fixed), else
        None: a population scalarises all such members' batches in one operation."""
        return None

    def policy_may_learn(self) -> bool:
        """False while the policy must not learn yet (OP-RL before its first WeightUpdate, Algorithm 1)."""
        return True

    def observe_episode(self, trajectory: Trajectory) -> None:
        """Called by the trainer with every finished episode."""

    def ready(self) -> bool:
        """True when `update()` is due."""
        return False

    def update(self) -> dict[str, float]:
        """One balancing phase; returns `balancer/` metrics."""
        return {}

    def state_dict(self) -> dict[str, Any]:
        return {}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore what `state_dict` returned."""
