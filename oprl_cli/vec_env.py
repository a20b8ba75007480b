"""A synchronous vectorised env that carries reward VECTORS (Gymnasium's SyncVectorEnv cannot).

Autoreset happens in the same step: `obs` holds the first observation of the new episode and
`final_obs` the true last observation of the finished one, so learners bootstrap on truncation
from the real next state (SB3 issue #633) and no extra reset step is ever taken.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any, NamedTuple

import gymnasium as gym
import numpy as np


class StepBatch(NamedTuple):
    obs: np.ndarray
    """Next observations; the reset observation where an episode just ended."""
    rewards: np.ndarray
    """[n_envs, reward_dim] float32 reward vectors."""
    terminated: np.ndarray
    truncated: np.ndarray
    final_obs: np.ndarray
    """The true next observation of every env (the terminal one where an episode ended)."""
    infos: list[dict[str, Any]]
    """Each env's info of this step (of the last step where an episode ended)."""
    reset_infos: list[dict[str, Any] | None]
    """The reset info where an episode ended, else None."""


class SyncVecEnv:
    """Steps `n` envs in lock-step in this process."""

    def __init__(self, env_fns: Sequence[Callable[[], gym.Env]]):
        self.envs = [fn() for fn in env_fns]
        self.num_envs = len(self.envs)

    def reset(self, seed: int) -> tuple[np.ndarray, list[dict[str, Any]]]:
        results = [env.reset(seed=seed + i) for i, env in enumerate(self.envs)]
        return np.stack([o for o, _ in results]), [i for _, i in results]

    def step(self, actions: np.ndarray) -> StepBatch:
        obs, final, rewards, terms, truncs, infos, resets = [], [], [], [], [], [], []
        for env, action in zip(self.envs, actions, strict=True):
            o, r, term, trunc, info = env.step(action)
            final.append(o)
            reset_info = None
            if term or trunc:
                o, reset_info = env.reset()
            obs.append(o)
            rewards.append(r)
            terms.append(term)
            truncs.append(trunc)
            infos.append(info)
            resets.append(reset_info)
        return StepBatch(
            np.stack(obs),
            np.asarray(rewards, dtype=np.float32),
            np.asarray(terms, dtype=bool),
            np.asarray(truncs, dtype=bool),
            np.stack(final),
            infos,
            resets,
        )

    def close(self) -> None:
        for env in self.envs:
            env.close()
