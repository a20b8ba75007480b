"""Transition storage for learners. Rewards are stored as VECTORS, one column per objective
(as morl-baselines' `common/buffer.py` does): OP-RL's weights change between iterations, so the
scalar reward is computed at learning time with the current weights, never at storage time.

The replay has a leading MEMBER axis (population training, docs/operations.md "Population training"): member m's transitions live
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
    """Fixed-capacity ring buffers of (s, a, r_vec, s', terminated, ticks), one per member.

    A transition is ONE float32 row of `data` [P, capacity, width] (s | s' | a | r_vec | terminated | ticks,
    actions stored exactly as floats): a batch is then one gather of P x batch rows, where six arrays
    cost six cache misses per sampled transition (the gather was 2.2 of a 45-member update's 17 ms,
    measured; ~0.3 packed)."""

    def __init__(self, capacity: int, obs_shape: tuple[int, ...], reward_dim: int, members: int = 1):
        self.capacity, self.members, self.obs_shape = capacity, members, tuple(obs_shape)
        d = int(np.prod(obs_shape))
        widths = {"obs": d, "next_obs": d, "actions": 1, "rewards": reward_dim, "terminated": 1, "ticks": 1}
        ends = np.cumsum(list(widths.values()))
        self.columns = {f: slice(int(e - w), int(e)) for (f, w), e in zip(widths.items(), ends, strict=True)}
        self.data = np.zeros((members, capacity, int(ends[-1])), dtype=np.float32)
        self.data[..., self.columns["ticks"]] = 1.0  # ones: a checkpoint without ticks loads
        self.pos = np.zeros(members, dtype=np.int64)
        self.size = np.zeros(members, dtype=np.int64)

    def field(self, name: str) -> np.ndarray:
        """Field `name` of every member's rows, a view [P, capacity, ...] (obs as their shape, scalars 1-D)."""
        cols = self.data[..., self.columns[name]]
        if name in ("obs", "next_obs"):
            return cols.reshape(self.members, self.capacity, *self.obs_shape)
        return cols if name == "rewards" else cols[..., 0]

    def add(self, members: np.ndarray, obs, actions, rewards, next_obs, terminated, ticks) -> None:
        """Add n transitions to each of `members` [k]: every field [k, n, ...] (row i: member members[i]'s
        envs), written as one block of rows (a population adds one row per member and step)."""
        k, n = np.shape(actions)
        block = np.empty((k, n, self.data.shape[2]), dtype=np.float32)
        c = self.columns
        block[..., c["obs"]] = np.reshape(obs, (k, n, -1))
        block[..., c["next_obs"]] = np.reshape(next_obs, (k, n, -1))
        block[..., c["rewards"]] = rewards
        block[..., c["actions"].start] = actions
        block[..., c["terminated"].start] = terminated
        block[..., c["ticks"].start] = ticks
        rows = (self.pos[members][:, None] + np.arange(n)) % self.capacity
        self.data[np.asarray(members)[:, None], rows] = block
        self.pos[members] = (rows[:, -1] + 1) % self.capacity
        self.size[members] = np.minimum(self.size[members] + n, self.capacity)

    def indices(self, member: int, batch_size: int, rng: np.random.Generator) -> np.ndarray:
        """`member`'s batch indices, drawn from its own RNG (the same draws as a single run's)."""
        return rng.integers(0, self.size[member], size=batch_size)

    def gather(self, idx: np.ndarray) -> ReplaySamples:
        """The batch of `idx` [P, batch] (row m: member m's indices): fields [P, batch, ...]."""
        p, b = idx.shape
        flat = (np.arange(p)[:, None] * self.capacity + idx).ravel()
        rows = torch.from_numpy(np.take(self.data.reshape(p * self.capacity, -1), flat, axis=0)).view(p, b, -1)
        c = self.columns
        return ReplaySamples(
            rows[..., c["obs"]].reshape(p, b, *self.obs_shape),
            rows[..., c["actions"].start].long(),
            rows[..., c["rewards"]],
            rows[..., c["next_obs"]].reshape(p, b, *self.obs_shape),
            rows[..., c["terminated"].start],
            rows[..., c["ticks"].start],
        )

    def member_state(self, member: int) -> dict[str, Any]:
        """Member `member`'s rows as one array per field (the format every checkpoint has had)."""
        state: dict[str, Any] = {f: self.field(f)[member].copy() for f in FIELDS}
        state["actions"] = state["actions"].astype(np.int64)
        state.update(pos=int(self.pos[member]), size=int(self.size[member]))
        return state

    def load_member_state(self, member: int, state: dict[str, Any]) -> None:
        for f in FIELDS:
            if f in state:
                self.field(f)[member] = state[f]
        self.pos[member], self.size[member] = state["pos"], state["size"]
