"""Environment names known to the CLI, how to build them, and what the rest of oprl reads off them."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, NamedTuple

import gymnasium as gym
import numpy as np

import envs  # noqa: F401  (registers the oprl/* ids, also in spawned workers)

if TYPE_CHECKING:
    from oprl_cli.config import RunConfig


@dataclass(frozen=True)
class EnvSpec:
    """A named environment: its Gymnasium id, the RunConfig field holding its constructor settings,
    and the learner that suits it by default."""

    name: str
    gym_id: str
    settings_field: str
    learner: str


ENV_SPECS: dict[str, EnvSpec] = {
    "delivery": EnvSpec("delivery", "oprl/ChargingDelivery-v0", settings_field="delivery", learner="dqn"),
    "doom": EnvSpec("doom", "oprl/DoomDefendLineAcid-v0", settings_field="doom", learner="a2c"),
}


class EnvInfo(NamedTuple):
    """What schemes and learners need to know about an environment (MO-Gymnasium conventions)."""

    observation_space: gym.Space
    action_space: gym.Space
    reward_dim: int
    objective_names: tuple[str, ...]
    feature_names: tuple[str, ...]


def make_env(cfg: RunConfig, render_mode: str | None = None) -> gym.Env:
    """Build `cfg.env` with its constructor settings from `cfg`."""
    spec = ENV_SPECS[cfg.env]
    kwargs = dataclasses.asdict(getattr(cfg, spec.settings_field))
    if render_mode is not None:
        kwargs["render_mode"] = render_mode
    # The passive checker expects scalar rewards; ours are vectors (MO-Gymnasium convention).
    return gym.make(spec.gym_id, disable_env_checker=True, **kwargs)


def env_info(env: gym.Env) -> EnvInfo:
    base = env.unwrapped
    dim = int(base.reward_dim)
    names = tuple(getattr(base, "objective_names", None) or (f"obj{i}" for i in range(dim)))
    return EnvInfo(env.observation_space, env.action_space, dim, names, tuple(getattr(base, "feature_names", ())))


def feature(obs: Any, info: EnvInfo, name: str) -> Any:
    """Column `name` of a batch of observations (a flat vector, or the `features` entry of a Dict)."""
    if name not in info.feature_names:
        raise KeyError(f"the environment has no feature {name!r}; it has {', '.join(info.feature_names)}")
    vec = obs["features"] if isinstance(obs, dict) else obs
    return vec[..., info.feature_names.index(name)]


def check_config(cfg: RunConfig) -> EnvInfo:
    """Checks that need the environment itself: it builds, and fixed weights match its objectives."""
    from oprl_cli.config import ConfigError

    try:
        env = make_env(cfg)
    except ValueError as exc:
        raise ConfigError(f"{ENV_SPECS[cfg.env].settings_field}: {exc}") from None
    except ImportError as exc:  # e.g. ViZDoom not installed (or its shared library not loadable)
        raise ConfigError(
            f"env {cfg.env!r} cannot be imported ({exc}); install the project's dependencies: pip install -e ."
        ) from None
    except Exception as exc:  # the engine failed to start (ViZDoom raises its own exception types)
        message = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
        raise ConfigError(f"env {cfg.env!r} failed to start: {type(exc).__name__}: {message}") from None
    info = env_info(env)
    env.close()
    if cfg.scheme.name == "fixed":
        check_weights(cfg.scheme.weights, info)
    if cfg.scheme.name == "dynamic":
        needs = {"eq10": ("battery",), "eq11": ("health",), "eq12": ("health", "ammo")}[cfg.scheme.rule]
        missing = [n for n in needs if n not in info.feature_names]
        if missing:
            raise ConfigError(
                f"scheme.rule: {cfg.scheme.rule} reads the feature(s) {', '.join(missing)}, which env {cfg.env!r} "
                f"does not have (it has {', '.join(info.feature_names) or 'none'})"
            )
    if cfg.learner == "dqn" and not (
        isinstance(info.observation_space, gym.spaces.Box) and len(info.observation_space.shape) == 1
    ):
        raise ConfigError(f"learner: dqn needs a flat vector observation; env {cfg.env!r} has images: use a2c")
    return info


def check_weights(weights: tuple[float, ...], info: EnvInfo) -> None:
    """Fixed weights must give one finite number per objective."""
    from oprl_cli.config import ConfigError

    if len(weights) != info.reward_dim:
        raise ConfigError(
            f"scheme.weights: got {len(weights)} weights {list(weights)}, the env has {info.reward_dim} "
            f"objectives ({', '.join(info.objective_names)})"
        )
    if not np.all(np.isfinite(weights)):
        raise ConfigError(f"scheme.weights: must be finite numbers, got {list(weights)}")
