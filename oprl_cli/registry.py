"""Environment names known to the CLI, how to build them, and what the rest of oprl reads off them."""

from __future__ import annotations

import dataclasses
import functools
from dataclasses import dataclass
from typing import Any

import gymnasium as gym

import envs  # noqa: F401  (registers the oprl/* ids, also in spawned workers)
from envs import mo
from oprl_cli.balance.rules import RULES
from oprl_cli.balance.weight_net import initial_main_bias
from oprl_cli.config import ConfigError, RunConfig
from oprl_cli.env_info import EnvInfo, check_weights, env_info
from oprl_cli.learners.networks import is_vector, obs_encoder


class EnvStartError(RuntimeError):
    """The env's engine failed to start (ViZDoom's own exception types, a missing display, ...): not a bad
    setting, so `oprl` reports it with the engine's message and exit code 1 (bad settings are exit 2)."""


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


def settings_field(env: str) -> str:
    """The RunConfig field holding `env`'s constructor settings."""
    return "mo" if mo.is_mo(env) else ENV_SPECS[env].settings_field


def make_env(cfg: RunConfig, render_mode: str | None = None) -> gym.Env:
    """Build `cfg.env` with its constructor settings from `cfg`."""
    kwargs = dataclasses.asdict(getattr(cfg, settings_field(cfg.env)))
    if render_mode is not None:
        kwargs["render_mode"] = render_mode
    if mo.is_mo(cfg.env):
        return mo.make(cfg.env, **kwargs)
    # The passive checker expects scalar rewards; ours are vectors (MO-Gymnasium convention).
    return gym.make(ENV_SPECS[cfg.env].gym_id, disable_env_checker=True, **kwargs)


@functools.lru_cache(maxsize=32)
def probe(env: str) -> EnvInfo:
    """Build `env` once with default settings and read its spaces (ConfigError when it cannot be built)."""
    return built_info(RunConfig(env=env))


def built_info(cfg: RunConfig) -> EnvInfo:
    """The EnvInfo of `cfg.env` built with `cfg`'s constructor settings: built once per process for the same
    env and settings (make_checked's ConfigError or EnvStartError otherwise, raised again on every call)."""
    try:
        settings = getattr(cfg, settings_field(cfg.env))
    except KeyError:  # an unknown env name: make_checked reports it (EnvStartError), as it did before the cache
        settings = None
    return _built_info(cfg.env, settings)


# Memoised because every check_config built the env, for Doom an engine start each time. Measured on 2 busy
# CPUs: expand("doom", "quick") made 42 builds (9-14 s of 11-16 s), `oprl table --env doom` on an empty store
# 168 (41-55 s of 68-88 s); all share one Doom setting: now 1 build, 2.1 s and 26-33 s in all. Keyed by the
# env name and its frozen, hashable settings (Doom's nests a frozen Scenario); lru_cache does not cache a raise.
@functools.lru_cache(maxsize=16)
def _built_info(env: str, settings: Any) -> EnvInfo:
    cfg = RunConfig(env=env) if settings is None else RunConfig(env=env, **{settings_field(env): settings})
    built = make_checked(cfg)
    info = env_info(built)
    built.close()
    return info


def mo_auto_settings(env: str) -> dict[str, Any]:
    """The learner an `mo:` env's spaces call for (Sec. VI: DQN on vector states, A2C on screens): DQN for a
    flat vector observation, A2C with 8 envs for images or Dicts (check_config refuses what neither handles)."""
    if is_vector(probe(env).observation_space):
        return {"learner": "dqn", "eval_episodes": 5}
    return {"learner": "a2c", "n_envs": 8, "eval_episodes": 5}


def make_checked(cfg: RunConfig) -> gym.Env:
    """make_env, with every way it can fail turned into one line: a ConfigError for what the user can fix in
    the settings or the install, an EnvStartError for an engine that fails to start."""
    try:
        return make_env(cfg)
    except gym.error.Error as exc:  # an unknown or unregistered id (NameNotFound, VersionNotFound, ...)
        raise ConfigError(f"env {cfg.env!r}: {str(exc).strip().splitlines()[0]}") from None
    except mo.NotMultiObjective as exc:
        raise ConfigError(f"env {cfg.env!r}: {exc}") from None
    except ValueError as exc:
        raise ConfigError(f"{settings_field(cfg.env)}: {exc}") from None
    except ImportError as exc:
        if mo.is_mo(cfg.env) and getattr(exc, "name", "") == "mo_gymnasium":
            raise ConfigError(
                f"env {cfg.env!r} needs MO-Gymnasium, an optional extra: pip install -e '.[mo]' "
                "(or pip install mo-gymnasium)"
            ) from None
        # e.g. ViZDoom not installed (or its shared library not loadable)
        raise ConfigError(
            f"env {cfg.env!r} cannot be imported ({exc}); install the project's dependencies: pip install -e ."
        ) from None
    except Exception as exc:  # the engine failed to start (ViZDoom raises its own exception types)
        message = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
        raise EnvStartError(f"env {cfg.env!r} failed to start: {type(exc).__name__}: {message}") from None


def check_config(cfg: RunConfig) -> EnvInfo:
    """Checks that need the environment itself: it builds (once per env and settings: built_info), and fixed
    weights match its objectives."""
    info = built_info(cfg)
    if not isinstance(info.action_space, gym.spaces.Discrete):
        raise ConfigError(
            f"env {cfg.env!r} has a {type(info.action_space).__name__} action space {info.action_space}; oprl's "
            "learners (DQN, A2C) need Discrete actions: continuous actions are not supported yet"
        )
    try:
        obs_encoder(info.observation_space, cfg.a2c.cnn)
    except ValueError as exc:
        raise ConfigError(f"env {cfg.env!r}: {exc}") from None
    if cfg.scheme.name == "fixed":
        check_weights(cfg.scheme.weights, info)
    if cfg.scheme.name == "dynamic":
        missing = [n for n in RULES[cfg.scheme.rule].reads if n not in info.feature_names]
        if missing:
            raise ConfigError(
                f"scheme.rule: {cfg.scheme.rule} reads the feature(s) {', '.join(missing)}, which env {cfg.env!r} "
                f"does not have (it has {', '.join(info.feature_names) or 'none'})"
            )
    oprl = cfg.scheme.oprl
    if cfg.scheme.name == "oprl" and oprl.initial_main_weight and oprl.logit_bound and info.reward_dim > 1:
        initial_main_bias(oprl.initial_main_weight, info.reward_dim, oprl.logit_bound)
    if cfg.learner == "dqn" and not is_vector(info.observation_space):
        raise ConfigError(f"learner: dqn needs a flat vector observation; env {cfg.env!r} has images: use a2c")
    return info
