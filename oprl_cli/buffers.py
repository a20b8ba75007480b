"""Transition storage for learners. Rewards are stored as VECTORS, one column per objective
(as morl-baselines' `common/buffer.py` does): OP-RL's weights change between iterations, so the
scalar reward is computed at learning time with the current weights, never at storage time.

The replay has a leading MEMBER axis (population training, README "Population training"): member m's transitions live
in row m of every array, each member has its own write position, and a batch gathers each member's own
indices. One member's state is the same dict a single run saves, so checkpoints do not depend on P."""

from __future__ import annotations

from typing import Any, NamedTuple

import numpy as np
import torch


class ReplaySamples(NamedTuple):
    """A batch; with a population, every field has a leading member axis ([P, batch, ...])."""

    obs: torch.Tensor
    actions: torch.Tensor
    rewards: torch.Tensor
    """[batch, reward_dim] reward vectors."""
    next_obs: torch.Tensor
    terminated: torch.Tensor
    """1.0 where the episode terminated (no bootstrap); truncation is not termination."""
    ticks: torch.Tensor
    """Time steps the action took (the TD target discounts s' by gamma^ticks)."""


FIELDS = ReplaySamples._fields


class ReplayBuffer:
    """Fixed-capacity ring buffers of (s, a, r_vec, s', terminated, ticks), one per member."""

    def __init__(self, capacity: int, obs_shape: tuple[int, ...], reward_dim: int, members: int = 1):
        self.capacity, self.members = capacity, members
        self.obs = np.zeros((members, capacity, *obs_shape), dtype=np.float32)
        self.next_obs = np.zeros((members, capacity, *obs_shape), dtype=np.float32)
        self.actions = np.zeros((members, capacity), dtype=np.int64)
        self.rewards = np.zeros((members, capacity, reward_dim), dtype=np.float32)
        self.terminated = np.zeros((members, capacity), dtype=np.float32)
        self.ticks = np.ones((members, capacity), dtype=np.float32)  # ones: a checkpoint without ticks loads
        self.pos = np.zeros(members, dtype=np.int64)
        self.size = np.zeros(members, dtype=np.int64)

    def add(self, member: int, obs, actions, rewards, next_obs, terminated, ticks) -> None:
        """Add one transition per env (leading axis = envs) to `member`'s buffer."""
        n, start = len(actions), int(self.pos[member])
        # a slice where the rows do not wrap (~5x cheaper than fancy indexing: a population writes one
        # row per member and step), the wrapped index list otherwise
        rows = slice(start, start + n) if start + n <= self.capacity else (start + np.arange(n)) % self.capacity
        self.obs[member, rows], self.next_obs[member, rows] = obs, next_obs
        self.actions[member, rows], self.rewards[member, rows] = actions, rewards
        self.terminated[member, rows], self.ticks[member, rows] = terminated, ticks
        self.pos[member] = (start + n) % self.capacity
        self.size[member] = min(self.size[member] + n, self.capacity)

    def indices(self, member: int, batch_size: int, rng: np.random.Generator) -> np.ndarray:
        """`member`'s batch indices, drawn from its own RNG (the same draws as a single run's)."""
        return rng.integers(0, self.size[member], size=batch_size)

    def gather(self, idx: np.ndarray) -> ReplaySamples:
        """The batch of `idx` [P, batch] (row m: member m's indices): fields [P, batch, ...]."""
        rows = np.arange(self.members)[:, None]
        return ReplaySamples(*(torch.from_numpy(getattr(self, f)[rows, idx]) for f in FIELDS))

    def member_state(self, member: int) -> dict[str, Any]:
        state: dict[str, Any] = {f: getattr(self, f)[member].copy() for f in FIELDS}
        state.update(pos=int(self.pos[member]), size=int(self.size[member]))
        return state

    def load_member_state(self, member: int, state: dict[str, Any]) -> None:
        for f in FIELDS:
            if f in state:
                getattr(self, f)[member] = state[f]
        self.pos[member], self.size[member] = state["pos"], state["size"]
