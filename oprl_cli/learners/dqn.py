"""Deep Q-learning (Mnih et al.; the paper's learner on charging & delivery, Sec. VI-B)."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import torch
from torch.nn import functional as F

from oprl_cli.balance.base import RewardScheme
from oprl_cli.buffers import ReplayBuffer, ReplaySamples
from oprl_cli.config import DQNConfig
from oprl_cli.learners.networks import QNetwork
from oprl_cli.registry import EnvInfo
from oprl_cli.vec_env import step_ticks


class DQN:
    """Q-network + target network, epsilon-greedy acting, replay of reward VECTORS.

    The scheme scalarises each sampled batch at update time with its current weights, and the
    TD target bootstraps on truncation but not on termination.
    """

    def __init__(
        self,
        cfg: DQNConfig,
        info: EnvInfo,
        gamma: float,
        total_steps: int,
        rng: np.random.Generator,
        discount_ticks: bool = True,
    ):
        self.cfg, self.gamma, self.total_steps, self.rng = cfg, gamma, total_steps, rng
        self.discount_ticks = discount_ticks
        self.n_actions = int(info.action_space.n)
        self.q = QNetwork(info.observation_space, self.n_actions, cfg.hidden)
        self.target = QNetwork(info.observation_space, self.n_actions, cfg.hidden)
        self.target.load_state_dict(self.q.state_dict())
        self.target.requires_grad_(False)
        # fused Adam and foreach clipping: ~1.5x faster updates of this small net on CPU
        self.optimizer = torch.optim.Adam(self.q.parameters(), lr=cfg.learning_rate, fused=True)
        self.replay = ReplayBuffer(cfg.buffer_size, info.observation_space.shape, info.reward_dim)
        self.n_updates = 0

    def epsilon(self, env_steps: int) -> float:
        c = self.cfg
        frac = min(1.0, env_steps / (c.exploration_fraction * self.total_steps))
        return c.exploration_initial_eps + frac * (c.exploration_final_eps - c.exploration_initial_eps)

    def act(self, obs: np.ndarray, env_steps: int | None) -> np.ndarray:
        """Epsilon-greedy at training step `env_steps`; greedy when `env_steps` is None."""
        with torch.no_grad():
            greedy = self.q(torch.from_numpy(obs)).argmax(-1).numpy()
        if env_steps is None:
            return greedy
        explore = self.rng.random(len(greedy)) < self.epsilon(env_steps)
        return np.where(explore, self.rng.integers(0, self.n_actions, size=len(greedy)), greedy)

    def observe(self, obs: np.ndarray, actions: np.ndarray, step) -> None:
        """Store the vector step (a `StepBatch`) that followed `act(obs)`; s' is the TRUE next state."""
        ticks = step_ticks(step.infos) if self.discount_ticks else np.ones(len(actions), np.float32)
        self.replay.add(obs, actions, step.rewards, step.final_obs, step.terminated, ticks)

    def policy(self, deterministic: bool = True) -> Callable[[np.ndarray], int]:
        """The greedy single-env policy used by evaluation."""
        return lambda obs: int(self.act(obs[None], None)[0])

    def updates_due(self, steps_before: int, steps_after: int) -> int:
        """Gradient steps to run after the env steps (steps_before, steps_after]."""
        c = self.cfg
        if steps_after < c.learning_starts or self.replay.size < c.batch_size:
            return 0
        return (steps_after // c.train_freq - steps_before // c.train_freq) * c.gradient_steps

    def next_batch(self) -> ReplaySamples:
        return self.replay.sample(self.cfg.batch_size, self.rng)

    def update(self, batch: ReplaySamples, scheme: RewardScheme) -> dict[str, float]:
        reward = scheme.scalarize(batch.obs, batch.actions, batch.rewards)
        with torch.no_grad():
            next_q = self.target(batch.next_obs).max(-1).values
            target = reward + self.gamma**batch.ticks * (1.0 - batch.terminated) * next_q
        q = self.q(batch.obs).gather(1, batch.actions[:, None]).squeeze(1)
        loss = F.smooth_l1_loss(q, target)
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(self.q.parameters(), self.cfg.max_grad_norm, foreach=True)
        self.optimizer.step()
        self.n_updates += 1
        if self.n_updates % self.cfg.target_update_interval == 0:
            self.target.load_state_dict(self.q.state_dict())
        return {"train/loss": loss.item(), "train/q_mean": q.mean().item(), "train/reward_mean": reward.mean().item()}

    def policy_state(self) -> dict[str, torch.Tensor]:
        return self.q.state_dict()

    def load_policy_state(self, state: dict[str, torch.Tensor]) -> None:
        self.q.load_state_dict(state)
        self.target.load_state_dict(state)

    def state_dict(self) -> dict[str, object]:
        return {
            "q": self.q.state_dict(),
            "target": self.target.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "replay": self.replay.state_dict(),
            "n_updates": self.n_updates,
            "rng": self.rng.bit_generator.state,
        }

    def load_state_dict(self, state: dict[str, object]) -> None:
        self.q.load_state_dict(state["q"])
        self.target.load_state_dict(state["target"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.replay.load_state_dict(state["replay"])
        self.n_updates = state["n_updates"]
        self.rng.bit_generator.state = state["rng"]

    def restart_episodes(self) -> None:
        """The envs restarted (resume without saved envs): nothing to do, the replay holds whole transitions."""
