"""Deep Q-learning (Mnih et al.; the paper's learner on charging & delivery, Sec. VI-B), for a POPULATION
of P independent members trained in lockstep (a single run is P = 1).

Each member has its own settings (gamma, epsilon schedule, learning rate, target interval, discounting of
ticks), its own RNG for exploration and replay sampling, its own replay rows, Q and target networks and
Adam state; the networks of all members are stacked (learners/batched.py), so one update costs about
what one member's does.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from gymnasium import spaces
from torch.nn import functional as F

from oprl_cli.balance.base import RewardScheme
from oprl_cli.balance.rules import DynamicRule, stacked_weights
from oprl_cli.buffers import ReplayBuffer, ReplaySamples
from oprl_cli.config import DQNConfig
from oprl_cli.env_info import EnvInfo
from oprl_cli.learners.base import first_bad_parameter
from oprl_cli.learners.batched import BatchedQ, MemberAdam, StackedWeightNets, clip_member_grads, stackable_weight_net
from oprl_cli.learners.networks import QNetwork
from oprl_cli.vec_env import StepBatch

SHARED = ("buffer_size", "batch_size", "hidden")
"""DQN settings every member of one population must share (they shape the stacked arrays)."""


@dataclass
class DQNMember:
    """What one member brings: its settings, its RNG and its initial Q-network (built under its seed)."""

    cfg: DQNConfig
    gamma: float
    total_steps: int
    rng: np.random.Generator
    discount_ticks: bool
    init: QNetwork


class DQN:
    """Q-networks + target networks, epsilon-greedy acting, replay of reward VECTORS, for P members.

    The scheme of each member scalarises that member's sampled batch at update time with its current
    weights, and the TD target bootstraps on truncation but not on termination.
    """

    def __init__(self, members: Sequence[DQNMember], info: EnvInfo):
        first = members[0].cfg
        for mem in members:
            for key in SHARED:
                if getattr(mem.cfg, key) != getattr(first, key):
                    raise ValueError(f"population members differ in dqn.{key}; they must share {', '.join(SHARED)}")
        self.cfgs = [mem.cfg for mem in members]
        self.total_steps = [mem.total_steps for mem in members]
        self.rngs = [mem.rng for mem in members]
        self.discount_ticks = np.array([mem.discount_ticks for mem in members])
        self.members = len(members)
        assert isinstance(info.action_space, spaces.Discrete)  # registry.check_config refuses other actions
        self.n_actions = int(info.action_space.n)
        self.q = BatchedQ([mem.init for mem in members])
        self.target = BatchedQ([mem.init for mem in members])
        self.target.requires_grad_(False)
        self.gamma = torch.tensor([mem.gamma for mem in members], dtype=torch.float32)[:, None]
        self.max_grad_norm = torch.tensor([c.max_grad_norm for c in self.cfgs], dtype=torch.float32)
        self.optimizer = MemberAdam(list(self.q.parameters()), torch.tensor([c.learning_rate for c in self.cfgs]))
        assert isinstance(info.observation_space, spaces.Box)  # BatchedQ refused other observations
        self.replay = ReplayBuffer(first.buffer_size, info.observation_space.shape, info.reward_dim, self.members)
        self.n_updates = np.zeros(self.members, dtype=np.int64)
        self._constant: tuple[np.ndarray, torch.Tensor] | None = None  # see _scalarize
        self._weight_nets = StackedWeightNets()

    def epsilon(self, m: int, env_steps: int) -> float:
        c = self.cfgs[m]
        frac = min(1.0, env_steps / (c.exploration_fraction * self.total_steps[m]))
        return c.exploration_initial_eps + frac * (c.exploration_final_eps - c.exploration_initial_eps)

    def act(self, obs: Sequence[np.ndarray], env_steps: Sequence[int | None]) -> list[np.ndarray]:
        """Epsilon-greedy per member at its training step; greedy where `env_steps[m]` is None."""
        with torch.no_grad():
            greedy = self.q(torch.from_numpy(np.stack(obs))).argmax(-1).numpy()
        n = greedy.shape[1]
        for m, steps in enumerate(env_steps):
            if steps is None:
                continue
            rng, eps = self.rngs[m], self.epsilon(m, steps)
            if n == 1:  # scalar draws: the same stream as arrays of one, ~5x cheaper (a population's case)
                explore, action = rng.random() < eps, rng.integers(0, self.n_actions)
                if explore:
                    greedy[m, 0] = action
                continue
            explore = rng.random(n) < eps
            greedy[m] = np.where(explore, rng.integers(0, self.n_actions, size=n), greedy[m])
        return list(greedy)

    def observe(self, members: list[int], obs: np.ndarray, actions: np.ndarray, step: StepBatch) -> None:
        """Store the vector step of every member in `members` (fields [k, n_envs, ...], row i: member
        members[i]) in one write; s' is the TRUE next state, and a member that does not discount ticks
        stores 1 tick."""
        rows = np.asarray(members, dtype=np.int64)
        ticks = np.where(self.discount_ticks[rows, None], step.ticks, np.float32(1.0))
        self.replay.add(rows, obs, actions, step.rewards, step.final_obs, step.terminated, ticks)

    def policy(self, m: int) -> Callable[[np.ndarray], int]:
        """Member m's greedy single-env policy (evaluation)."""

        def act(obs: np.ndarray) -> int:
            with torch.no_grad():
                q = self.q(torch.from_numpy(np.asarray(obs, np.float32))[None, None], slice(m, m + 1))
            return int(q.argmax(-1)[0, 0])

        return act

    def updates_due(self, m: int, steps_before: int, steps_after: int) -> int:
        """Member m's gradient steps after its env steps (steps_before, steps_after]."""
        c = self.cfgs[m]
        if steps_after < c.learning_starts or self.replay.size[m] < c.batch_size:
            return 0
        return (steps_after // c.train_freq - steps_before // c.train_freq) * c.gradient_steps

    def next_batch(self, m: int) -> np.ndarray:
        """Member m's batch indices (the rows are gathered for all members at once in `update`)."""
        return self.replay.indices(m, self.cfgs[m].batch_size, self.rngs[m])

    def update(self, batches: dict[int, np.ndarray], schemes: Sequence[RewardScheme]) -> dict[int, dict[str, float]]:
        """One gradient step of every member in `batches`; the others' parameters and Adam state stay."""
        members = sorted(batches)
        if not members:
            return {}
        idx = np.zeros((self.members, len(batches[members[0]])), dtype=np.int64)
        for m in members:
            idx[m] = batches[m]
        active = torch.zeros(self.members, dtype=torch.bool)
        active[members] = True
        batch = self.replay.gather(idx)
        reward = self._scalarize(batch, schemes, members)
        with torch.no_grad():
            next_q = self.target(batch.next_obs).max(-1).values
            target = reward + self.gamma**batch.ticks * (1.0 - batch.terminated) * next_q
        q = self.q(batch.obs).gather(2, batch.actions[..., None]).squeeze(2)
        losses = F.smooth_l1_loss(q, target, reduction="none").mean(1)
        self.optimizer.zero_grad()
        torch.where(active, losses, torch.zeros(())).sum().backward()
        clip_member_grads(self.optimizer.params, self.max_grad_norm)
        self.optimizer.step(active)
        self.n_updates[members] += 1
        stats = torch.stack([losses.detach(), q.detach().mean(1), reward.mean(1)]).tolist()
        out = {}
        for m in members:
            if self.n_updates[m] % self.cfgs[m].target_update_interval == 0:
                self.target.copy_member_from(self.q, m)
            out[m] = {"train/loss": stats[0][m], "train/q_mean": stats[1][m], "train/reward_mean": stats[2][m]}
        return out

    def _scalarize(self, batch: ReplaySamples, schemes: Sequence[RewardScheme], members: list[int]) -> torch.Tensor:
        """[P, batch] balanced rewards r_w = sum_i w_i(s, a) r_i (eq. (4)), each member's batch through its
        own scheme, computed on every row (a zero reward vector gives 0 whatever w is): members with
        constant weights (main-only, fixed) in one product, OP-RL members' weight nets stacked
        (learners/batched.py), the dynamic rules stacked per rule (balance/rules.py), any other scheme
        member by member."""
        if self._constant is None:
            weights = [s.constant_weights() for s in schemes]
            mask = np.array([w is not None for w in weights])
            stacked = torch.stack([w if w is not None else torch.zeros(batch.rewards.shape[2]) for w in weights])
            self._constant = (mask, stacked[:, None, :])
        mask, constant = self._constant
        out = (batch.rewards * constant).sum(-1) if mask.any() else torch.zeros(batch.rewards.shape[:2])
        varying = [m for m in members if not mask[m]]
        nets = {m: net for m in varying if stackable_weight_net(net := getattr(schemes[m], "net", None))}
        if nets:
            rows = torch.tensor(list(nets))
            w = self._weight_nets(list(nets.values()), batch.obs[rows], batch.actions[rows])
            out[rows] = (w * batch.rewards[rows]).sum(-1)
        by_rule: dict[Any, dict[int, DynamicRule]] = {}
        for m in varying:
            if isinstance(rule := schemes[m], DynamicRule):
                by_rule.setdefault(rule.factory, {})[m] = rule
        with torch.no_grad():
            for group in by_rule.values():
                rows = torch.tensor(list(group))
                w = stacked_weights(list(group.values()), batch.obs[rows])
                out[rows] = (w * batch.rewards[rows]).sum(-1)
            for m in varying:
                if m not in nets and not isinstance(schemes[m], DynamicRule):
                    out[m] = (schemes[m].weights(batch.obs[m], batch.actions[m]) * batch.rewards[m]).sum(-1)
        return out

    def log_extras(self, m: int, env_steps: int) -> dict[str, float]:
        return {"rollout/epsilon": self.epsilon(m, env_steps)}

    def policy_state(self, m: int) -> dict[str, torch.Tensor]:
        return self.q.member_state(m)

    def load_policy_state(self, m: int, state: dict[str, torch.Tensor]) -> None:
        self.q.load_member_state(m, state)
        self.target.load_member_state(m, state)

    def member_state(self, m: int) -> dict[str, Any]:
        return {
            "q": self.q.member_state(m),
            "target": self.target.member_state(m),
            "optimizer": self.optimizer.member_state(m),
            "replay": self.replay.member_state(m),
            "n_updates": int(self.n_updates[m]),
            "rng": self.rngs[m].bit_generator.state,
        }

    def load_member_state(self, m: int, state: dict[str, Any]) -> None:
        self.q.load_member_state(m, state["q"])
        self.target.load_member_state(m, state["target"])
        self.optimizer.load_member_state(m, state["optimizer"])
        self.replay.load_member_state(m, state["replay"])
        self.n_updates[m] = state["n_updates"]
        self.rngs[m].bit_generator.state = state["rng"]

    def restart_episodes(self, m: int) -> None:
        """The envs restarted (resume without saved envs): nothing to do, the replay holds whole transitions."""

    def bad_parameter(self, m: int) -> str | None:
        return first_bad_parameter(self.q, m)
