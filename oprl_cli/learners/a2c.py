"""Advantage actor-critic (Mnih et al. 2016; the paper's learner on Doom, Sec. VI-C.1, Appendix C-B).

A CNN on the screen, the game-feature vector as extra input, an LSTM for partial observability, and
policy and value heads. Synchronous: every `n_steps` vector steps the rollout (reward VECTORS) is
scalarised by the CURRENT scheme (eq. (4)), then n-step returns are computed from the balanced rewards,
bootstrapping from the value of the true final observation on truncation and not on termination.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import numpy as np
import torch
from gymnasium import spaces
from torch import nn
from torch.nn import functional as F

from oprl_cli import obs as obs_util
from oprl_cli.balance.base import RewardScheme
from oprl_cli.config import A2CConfig
from oprl_cli.env_info import EnvInfo
from oprl_cli.learners.networks import obs_encoder
from oprl_cli.vec_env import StepBatch

State = tuple[torch.Tensor, torch.Tensor]


class RecurrentActorCritic(nn.Module):
    """encoder -> LSTM -> (policy logits, value). The LSTM state is zeroed where an episode starts."""

    def __init__(self, obs_space: spaces.Space[Any], n_actions: int, cnn: str, lstm_hidden: int):
        super().__init__()
        self.encoder, dim = obs_encoder(obs_space, cnn)
        self.lstm = nn.LSTM(dim, lstm_hidden)
        self.pi = nn.Linear(lstm_hidden, n_actions)
        self.v = nn.Linear(lstm_hidden, 1)
        # SB3's A2C initialisation: a near-uniform initial policy, unit-gain value head
        nn.init.orthogonal_(self.pi.weight, gain=0.01)
        nn.init.zeros_(self.pi.bias)
        nn.init.orthogonal_(self.v.weight, gain=1.0)
        nn.init.zeros_(self.v.bias)

    def initial_state(self, n: int) -> State:
        zeros = torch.zeros(1, n, self.lstm.hidden_size)
        return zeros, zeros.clone()

    def step(self, obs: obs_util.Obs, state: State, starts: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, State]:
        """One time step for a batch of envs: logits [N, A], values [N], the next state."""
        keep = (1.0 - starts).view(1, -1, 1)
        out, state = self.lstm(self.encoder(obs)[None], (state[0] * keep, state[1] * keep))
        return self.pi(out[0]), self.v(out[0]).squeeze(-1), state

    def sequence(self, obs: obs_util.Obs, state: State, starts: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """A rollout: obs flattened over [T * N], starts [T, N] -> logits [T, N, A], values [T, N]."""
        steps, n = starts.shape
        x = self.encoder(obs).view(steps, n, -1)  # one CNN batch for the whole rollout
        h, c = state
        outs = []
        for t in range(steps):
            keep = (1.0 - starts[t]).view(1, -1, 1)
            out, (h, c) = self.lstm(x[t : t + 1], (h * keep, c * keep))
            outs.append(out[0])
        out = torch.stack(outs)
        return self.pi(out), self.v(out).squeeze(-1)


class Rollout(NamedTuple):
    """`n_steps` x `n_envs` transitions with reward VECTORS, as the update receives them."""

    obs: object
    """Observations flattened over [T * N] (a tensor or a dict of tensors)."""
    actions: torch.Tensor
    """[T, N]"""
    rewards: torch.Tensor
    """[T, N, reward_dim] reward vectors."""
    starts: torch.Tensor
    """[T, N] 1.0 where step t is the first of an episode (the LSTM state is reset there)."""
    dones: torch.Tensor
    """[T, N] 1.0 where the episode ended after step t (terminated or truncated)."""
    truncation_values: torch.Tensor
    """[T, N] V(true final observation) where the episode was truncated after step t, else 0."""
    ticks: torch.Tensor
    """[T, N] time steps action t took (what follows it is discounted by gamma^ticks)."""
    initial_state: State
    last_obs: object
    last_starts: torch.Tensor


class RolloutStorage:
    """Fixed [n_steps, n_envs] arrays filled one vector step at a time."""

    def __init__(self, n_steps: int, n_envs: int, obs_space: spaces.Space[Any], reward_dim: int):
        self.n_steps, self.n_envs = n_steps, n_envs

        def alloc(space: spaces.Space[Any]) -> np.ndarray:
            assert isinstance(space, spaces.Box)  # networks.obs_encoder accepted it: Boxes (or a Dict of them) only
            return np.zeros((n_steps, n_envs, *space.shape), dtype=space.dtype)

        self.obs = (
            {k: alloc(s) for k, s in obs_space.spaces.items()}
            if isinstance(obs_space, spaces.Dict)
            else alloc(obs_space)
        )
        self.actions = np.zeros((n_steps, n_envs), np.int64)
        self.rewards = np.zeros((n_steps, n_envs, reward_dim), np.float32)
        self.starts = np.zeros((n_steps, n_envs), np.float32)
        self.dones = np.zeros((n_steps, n_envs), np.float32)
        self.truncation_values = np.zeros((n_steps, n_envs), np.float32)
        self.ticks = np.ones((n_steps, n_envs), np.float32)
        self.initial_state: State | None = None
        self.pos = 0

    @property
    def full(self) -> bool:
        return self.pos >= self.n_steps

    def add(
        self,
        obs: obs_util.Obs,
        actions: np.ndarray,
        rewards: np.ndarray,
        starts: np.ndarray,
        dones: np.ndarray,
        truncation_values: np.ndarray,
        ticks: np.ndarray,
    ) -> None:
        p = self.pos
        if isinstance(self.obs, dict):
            for key, value in obs.items():
                self.obs[key][p] = value
        else:
            self.obs[p] = obs
        self.actions[p], self.rewards[p], self.starts[p] = actions, rewards, starts
        self.dones[p], self.truncation_values[p], self.ticks[p] = dones, truncation_values, ticks
        self.pos += 1

    def get(self, last_obs: obs_util.Obs, last_starts: np.ndarray) -> Rollout:
        assert self.initial_state is not None  # A2C.act sets it at the rollout's first step
        flat = obs_util.tree_map(lambda a: torch.from_numpy(a.reshape(-1, *a.shape[2:])), self.obs)
        rollout = Rollout(
            flat,
            torch.from_numpy(self.actions),
            torch.from_numpy(self.rewards),
            torch.from_numpy(self.starts),
            torch.from_numpy(self.dones),
            torch.from_numpy(self.truncation_values),
            torch.from_numpy(self.ticks),
            self.initial_state,
            obs_util.to_tensor(last_obs),
            torch.from_numpy(last_starts),
        )
        self.pos = 0
        return rollout


def n_step_returns(
    rewards: torch.Tensor, dones: torch.Tensor, last_value: torch.Tensor, gamma: float | torch.Tensor
) -> torch.Tensor:
    """R_t = r_t + gamma_t (1 - done_t) R_{t+1}, R_T = V(s_T): the returns of A2C ([T, N]); `gamma` is one
    factor or [T, N] (gamma^ticks of each step)."""
    gammas = torch.as_tensor(gamma, dtype=rewards.dtype).expand_as(rewards)
    returns = torch.empty_like(rewards)
    running = last_value
    for t in range(len(rewards) - 1, -1, -1):
        running = rewards[t] + gammas[t] * (1.0 - dones[t]) * running
        returns[t] = running
    return returns


class A2C:
    """Synchronous A2C over `n_envs` envs; the trainer drives it (act -> observe -> update when due)."""

    def __init__(self, cfg: A2CConfig, info: EnvInfo, gamma: float, n_envs: int, discount_ticks: bool = True):
        self.cfg, self.gamma, self.n_envs, self.discount_ticks = cfg, gamma, n_envs, discount_ticks
        assert isinstance(info.action_space, spaces.Discrete)  # registry.check_config refuses other actions
        self.net = RecurrentActorCritic(info.observation_space, int(info.action_space.n), cfg.cnn, cfg.lstm_hidden)
        self.optimizer = torch.optim.RMSprop(self.net.parameters(), lr=cfg.learning_rate, alpha=0.99, eps=1e-5)
        self.storage = RolloutStorage(cfg.n_steps, n_envs, info.observation_space, info.reward_dim)
        self.state = self.net.initial_state(n_envs)
        self.starts = np.ones(n_envs, np.float32)
        self.last_obs: obs_util.Obs = None
        self.n_updates = 0

    # -- acting -------------------------------------------------------------------------------------------
    def act(self, obs: obs_util.Obs, env_steps: int | None, rows: slice | None = None) -> np.ndarray:
        """Sample an action per env from the current policy (and advance the LSTM state); with `rows`, for
        those envs only (`obs` theirs), the others' states untouched: double-buffered sampling acts on one
        env worker's envs at a time, in row order, and so draws what one call on all envs would."""
        if self.storage.pos == 0 and (rows is None or rows.start == 0):
            self.storage.initial_state = (self.state[0].clone(), self.state[1].clone())
        with torch.no_grad():
            starts = torch.from_numpy(self.starts if rows is None else self.starts[rows])
            if rows is None:
                logits, _, self.state = self.net.step(obs_util.to_tensor(obs), self.state, starts)
            else:
                state = (self.state[0][:, rows], self.state[1][:, rows])
                logits, _, (h, c) = self.net.step(obs_util.to_tensor(obs), state, starts)
                self.state = (self.state[0].clone(), self.state[1].clone())  # never write into a saved state
                self.state[0][:, rows], self.state[1][:, rows] = h, c
            actions: np.ndarray = torch.distributions.Categorical(logits=logits).sample().numpy()
            return actions

    def observe(self, obs: obs_util.Obs, actions: np.ndarray, step: StepBatch) -> None:
        """Store the vector step (a `StepBatch`) that followed `act(obs)`."""
        truncation_values = np.zeros(self.n_envs, np.float32)
        cut = np.flatnonzero(step.truncated & ~step.terminated)
        if len(cut):
            # bootstrap on truncation from the TRUE final observation (SB3 issue #633), same LSTM state
            with torch.no_grad():
                final = obs_util.to_tensor(obs_util.index(step.final_obs, cut))
                state = (self.state[0][:, cut], self.state[1][:, cut])
                _, value, _ = self.net.step(final, state, torch.zeros(len(cut)))
            truncation_values[cut] = value.numpy()
        dones = (step.terminated | step.truncated).astype(np.float32)
        ticks = step.ticks if self.discount_ticks else np.ones(self.n_envs, np.float32)
        self.storage.add(obs, actions, step.rewards, self.starts, dones, truncation_values, ticks)
        self.starts = dones
        self.last_obs = step.obs

    def policy(self, deterministic: bool = True) -> Callable[[object], int]:
        """A fresh single-env policy for one evaluation episode (its own LSTM state)."""
        state = self.net.initial_state(1)
        starts = torch.zeros(1)

        def act(obs: obs_util.Obs) -> int:
            nonlocal state
            with torch.no_grad():
                batch = obs_util.to_tensor(obs_util.stack([obs]))
                logits, _, state = self.net.step(batch, state, starts)
            if deterministic:
                return int(logits.argmax(-1)[0])
            return int(torch.distributions.Categorical(logits=logits).sample()[0])

        return act

    # -- learning -----------------------------------------------------------------------------------------
    def updates_due(self, steps_before: int, steps_after: int) -> int:
        return int(self.storage.full)

    def next_batch(self) -> Rollout:
        return self.storage.get(self.last_obs, self.starts)

    def update(self, batch: Rollout, scheme: RewardScheme) -> dict[str, float]:
        steps, n = batch.actions.shape
        flat_actions = batch.actions.reshape(-1)
        # eq. (4) with the scheme's CURRENT weights, then the n-step returns (Sec. VI-C.1)
        balanced = scheme.scalarize(batch.obs, flat_actions, batch.rewards.reshape(steps * n, -1)).view(steps, n)
        gammas = self.gamma**batch.ticks
        balanced = balanced + gammas * batch.truncation_values
        with torch.no_grad():
            _, last_value, _ = self.net.step(batch.last_obs, self.state, batch.last_starts)
        returns = n_step_returns(balanced, batch.dones, last_value, gammas)

        logits, values = self.net.sequence(batch.obs, batch.initial_state, batch.starts)
        dist = torch.distributions.Categorical(logits=logits)
        advantages = (returns - values).detach()
        policy_loss = -(advantages * dist.log_prob(batch.actions)).mean()
        value_loss = F.mse_loss(values, returns)
        entropy = dist.entropy().mean()
        loss = policy_loss + self.cfg.vf_coef * value_loss - self.cfg.ent_coef * entropy
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(self.net.parameters(), self.cfg.max_grad_norm, foreach=True)
        self.optimizer.step()
        self.n_updates += 1
        variance = returns.var()
        explained = 1.0 - (returns - values.detach()).var() / variance if variance > 0 else torch.tensor(float("nan"))
        return {
            "train/policy_loss": policy_loss.item(),
            "train/value_loss": value_loss.item(),
            "train/entropy": entropy.item(),
            "train/explained_variance": float(explained),
            "train/reward_mean": balanced.mean().item(),
        }

    # -- checkpoints --------------------------------------------------------------------------------------
    def policy_state(self) -> dict[str, torch.Tensor]:
        return self.net.state_dict()

    def load_policy_state(self, state: dict[str, torch.Tensor]) -> None:
        self.net.load_state_dict(state)

    def state_dict(self) -> dict[str, Any]:
        """Everything, including the unfinished rollout and the envs' LSTM states (exact resume)."""
        return {
            "net": self.net.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "n_updates": self.n_updates,
            "rollout": vars(self.storage).copy(),
            "state": self.state,
            "starts": self.starts,
            "last_obs": self.last_obs,
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.net.load_state_dict(state["net"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.n_updates = state["n_updates"]
        vars(self.storage).update(state["rollout"])
        self.state, self.starts, self.last_obs = state["state"], state["starts"], state["last_obs"]

    def module(self) -> nn.Module:
        return self.net

    def restart_episodes(self) -> None:
        """The envs restarted (resume without saved envs): drop the unfinished rollout, zero the LSTM states."""
        self.storage.pos = 0
        self.state = self.net.initial_state(self.n_envs)
        self.starts = np.ones(self.n_envs, np.float32)
        self.last_obs = None
