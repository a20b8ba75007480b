"""Greedy evaluation of one member's policy: per-objective means, a step-by-step trace of the state,
the action, the weights of the run's scheme and the reward vector (Table II and Fig. 10 read it), and
optionally the frames of the first episode (`oprl eval --record`)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, cast

import numpy as np
import pandas as pd
import torch

from oprl_cli import obs as obs_util
from oprl_cli.balance import RewardScheme
from oprl_cli.config import RunConfig
from oprl_cli.env_info import EnvInfo
from oprl_cli.learners.base import Learner
from oprl_cli.registry import make_env


@dataclass
class EvalResult:
    metrics: dict[str, float]
    """`eval/<objective>` means over episodes, plus `eval/ep_len` and `eval/balanced_return`."""
    trace: pd.DataFrame
    """One row per step: state at the decision, action, weight per objective, reward vector."""
    frames: list[np.ndarray] | None = None
    """With `record`: the RGB frame before each step of episode 0, and the last one."""


def evaluate(
    cfg: RunConfig,
    info: EnvInfo,
    learner: Learner,
    scheme: RewardScheme,
    episodes: int,
    record: bool = False,
    member: int = 0,
) -> EvalResult:
    """Greedy episodes of `learner`'s `member` (no exploration); returns per-objective means, a step-by-step
    trace and, with `record`, the frames of the first episode."""
    env = make_env(cfg, render_mode="rgb_array" if record else None)
    frames: list[np.ndarray] | None = [] if record else None
    names = info.objective_names
    rows: list[dict[str, Any]] = []
    totals, lengths, balanced = [], [], []
    try:
        for episode in range(episodes):
            obs, state = env.reset(seed=cfg.seed + 10_000 + episode)
            policy = learner.policy(member)
            done, t, ret_w = False, 0, 0.0
            total = np.zeros(info.reward_dim)
            while not done:
                if frames is not None and episode == 0:
                    # render_mode="rgb_array": one RGB array per call (Gymnasium types the return of every mode)
                    frames.append(cast(np.ndarray, env.render()))
                action = policy(obs)
                with torch.no_grad():
                    batch = obs_util.to_tensor(obs_util.stack([obs]))
                    w = scheme.weights(batch, torch.tensor([action]))[0].numpy()
                next_obs, step_reward, term, trunc, next_state = env.step(action)
                reward = np.asarray(step_reward)  # a reward VECTOR (MO-Gymnasium); Gymnasium types it a scalar
                described = _scalars(state)
                if not described and isinstance(obs, np.ndarray) and obs.ndim == 1:  # e.g. an mo: env
                    described = {f"obs{i}": v.item() for i, v in enumerate(obs)}
                row = {"episode": episode, "step": t, **described, "action": action}
                row.update({f"w_{n}": float(v) for n, v in zip(names, w, strict=True)})
                row.update({f"r_{n}": float(v) for n, v in zip(names, reward, strict=True)})
                rows.append(row)
                total += reward
                ret_w += float(np.dot(w, reward))
                obs, state, done, t = next_obs, next_state, term or trunc, t + 1
            if frames is not None and episode == 0:
                frames.append(cast(np.ndarray, env.render()))
            totals.append(total)
            lengths.append(t)
            balanced.append(ret_w)
    finally:
        env.close()
    mean = np.mean(totals, axis=0)
    metrics = {f"eval/{n}": float(v) for n, v in zip(names, mean, strict=True)}
    metrics["eval/ep_len"] = float(np.mean(lengths))
    metrics["eval/balanced_return"] = float(np.mean(balanced))
    return EvalResult(metrics, pd.DataFrame(rows), frames)


def _scalars(info: dict[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in info.items() if np.isscalar(v)}
