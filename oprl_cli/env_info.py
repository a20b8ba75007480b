"""What schemes and learners read off an environment, without building one: its `EnvInfo` (spaces,
objective and feature names, MO-Gymnasium conventions), a named feature column of a batch of
observations, and the check that fixed weights fit its objectives. Env construction is registry.py's;
this module sits below it so that balance/ and learners/ need not import the registry (ARCHITECTURE.md,
Rooms)."""

from __future__ import annotations

from typing import Any, NamedTuple

import gymnasium as gym
import numpy as np

from oprl_cli.config import ConfigError


class EnvInfo(NamedTuple):
    """What schemes and learners need to know about an environment (MO-Gymnasium conventions)."""

    observation_space: gym.Space
    action_space: gym.Space
    reward_dim: int
    objective_names: tuple[str, ...]
    feature_names: tuple[str, ...]
    state_feature: str | None = None
    """The feature OP-RL's learned weights are shown against (`balance/diagnostics.py`), if the env names one."""


def _attr(env: gym.Env, name: str, default: Any) -> Any:
    """An attribute of the outermost wrapper that has it, else of the base env (Gymnasium 1.x wrappers do
    not forward attribute access)."""
    try:
        return env.get_wrapper_attr(name)
    except AttributeError:
        return default


def env_info(env: gym.Env) -> EnvInfo:
    dim = int(_attr(env, "reward_dim", 0))
    names = tuple(_attr(env, "objective_names", None) or (f"obj{i}" for i in range(dim)))
    features = tuple(_attr(env, "feature_names", ()))
    state = _attr(env, "state_feature", None)
    return EnvInfo(env.observation_space, env.action_space, dim, names, features, state)


def feature(obs: Any, info: EnvInfo, name: str) -> Any:
    """Column `name` of a batch of observations (a flat vector, or the `features` entry of a Dict)."""
    if name not in info.feature_names:
        raise KeyError(f"the environment has no feature {name!r}; it has {', '.join(info.feature_names)}")
    vec = obs["features"] if isinstance(obs, dict) else obs
    return vec[..., info.feature_names.index(name)]


def check_weights(weights: tuple[float, ...], info: EnvInfo) -> None:
    """Fixed weights must give one finite number per objective."""
    if len(weights) != info.reward_dim:
        raise ConfigError(
            f"scheme.weights: got {len(weights)} weights {list(weights)}, the env has {info.reward_dim} "
            f"objectives ({', '.join(info.objective_names)})"
        )
    if not np.all(np.isfinite(weights)):
        raise ConfigError(f"scheme.weights: must be finite numbers, got {list(weights)}")
