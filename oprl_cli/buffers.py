"""Transition storage for learners. Rewards are stored as VECTORS, one column per objective
(as morl-baselines' `common/buffer.py` does): OP-RL's weights change between iterations, so the
scalar reward is computed at learning time with the current weights, never at storage time."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import torch


class ReplaySamples(NamedTuple):
    obs: torch.Tensor
    actions: torch.Tensor
    rewards: torch.Tensor
    """[batch, reward_dim] reward vectors."""
    next_obs: torch.Tensor
    terminated: torch.Tensor
    """1.0 where the episode terminated (no bootstrap); truncation is not termination."""
    ticks: torch.Tensor
    """Time steps the action took (the TD target discounts s' by gamma^ticks)."""


class ReplayBuffer:
    """Fixed-capacity ring buffer of (s, a, r_vec, s', terminated, ticks)."""

    def __init__(self, capacity: int, obs_shape: tuple[int, ...], reward_dim: int):
        self.capacity = capacity
        self.obs = np.zeros((capacity, *obs_shape), dtype=np.float32)
        self.next_obs = np.zeros((capacity, *obs_shape), dtype=np.float32)
        self.actions = np.zeros(capacity, dtype=np.int64)
        self.rewards = np.zeros((capacity, reward_dim), dtype=np.float32)
        self.terminated = np.zeros(capacity, dtype=np.float32)
        self.ticks = np.ones(capacity, dtype=np.float32)  # ones: a checkpoint saved without ticks loads as before
        self.pos = 0
        self.size = 0

    def add(self, obs, actions, rewards, next_obs, terminated, ticks) -> None:
        """Add one transition per env (leading axis = envs)."""
        for i in range(len(actions)):
            p = self.pos
            self.obs[p], self.next_obs[p] = obs[i], next_obs[i]
            self.actions[p], self.rewards[p], self.terminated[p] = actions[i], rewards[i], terminated[i]
            self.ticks[p] = ticks[i]
            self.pos = (p + 1) % self.capacity
            self.size = min(self.size + 1, self.capacity)

    def sample(self, batch_size: int, rng: np.random.Generator) -> ReplaySamples:
        idx = rng.integers(0, self.size, size=batch_size)
        return ReplaySamples(
            torch.from_numpy(self.obs[idx]),
            torch.from_numpy(self.actions[idx]),
            torch.from_numpy(self.rewards[idx]),
            torch.from_numpy(self.next_obs[idx]),
            torch.from_numpy(self.terminated[idx]),
            torch.from_numpy(self.ticks[idx]),
        )

    def state_dict(self) -> dict[str, object]:
        return {
            k: getattr(self, k) for k in ("obs", "next_obs", "actions", "rewards", "terminated", "ticks", "pos", "size")
        }

    def load_state_dict(self, state: dict[str, object]) -> None:
        for key, value in state.items():
            setattr(self, key, value)
