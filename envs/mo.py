"""Any MO-Gymnasium-style environment as an oprl env: `--env mo:<gymnasium id>`.

What oprl needs from such an env (MO-Gymnasium's conventions): `step()` returns a reward VECTOR and the
unwrapped env has a 1-D `reward_space` Box. oprl puts the chosen main objective first (every scheme and
table reads objective 0 as the main one, Sec. III-B) with `MainObjectiveFirst`; the others keep their
order as auxiliaries. Objective names come from the env's `objective_names` or `reward_names` when it
declares them, else `obj0..objN` in the env's own order, so a name always means the same objective.
"""

from __future__ import annotations

import importlib
import warnings
from collections.abc import Sequence

import gymnasium as gym
import numpy as np

PREFIX = "mo:"
DEFAULT_MAX_EPISODE_STEPS = 1_000
"""Time limit for an env registered without one (0 = keep the env's own)."""


class NotMultiObjective(Exception):
    """The env does not follow MO-Gymnasium's vector-reward convention."""


def is_mo(env: str) -> bool:
    return env.startswith(PREFIX) and len(env) > len(PREFIX)


def gym_id(env: str) -> str:
    return env[len(PREFIX) :]


def declared_names(base: gym.Env, dim: int) -> tuple[str, ...]:
    """The env's own objective names, else obj0..obj{dim-1}."""
    for attr in ("objective_names", "reward_names"):
        names = getattr(base, attr, None)
        if names is not None and len(names) == dim and all(isinstance(n, str) for n in names):
            return tuple(names)
    return tuple(f"obj{i}" for i in range(dim))


def main_index(main: str, names: Sequence[str]) -> int:
    """`main` is an objective name or an index; ValueError naming what is allowed otherwise."""
    if main in names:
        return list(names).index(main)
    if main.lstrip("-").isdigit():
        index = int(main)
        if 0 <= index < len(names):
            return index
        raise ValueError(f"main objective index {index} is out of range 0..{len(names) - 1} ({', '.join(names)})")
    raise ValueError(f"main objective {main!r} is not one of {', '.join(names)} (or an index 0..{len(names) - 1})")


class MainObjectiveFirst(gym.Wrapper):
    """Reorders the reward vector so the main objective comes first; exposes `reward_dim`, `reward_space`,
    `objective_names` (in the new order) and `feature_names` (none: the dynamic rules need named features)."""

    def __init__(self, env: gym.Env, main: str = "0"):
        super().__init__(env)
        base = env.unwrapped
        space = getattr(base, "reward_space", None)
        if not isinstance(space, gym.spaces.Box) or len(space.shape) != 1:
            raise NotMultiObjective(
                f"{env.spec.id if env.spec else type(base).__name__} is not a multi-objective env: its unwrapped env "
                "has no 1-D reward_space Box (MO-Gymnasium's convention for vector rewards)"
            )
        dim = int(space.shape[0])
        names = declared_names(base, dim)
        first = main_index(str(main), names)
        self.order = np.array([first, *(i for i in range(dim) if i != first)])
        self.reward_dim = dim
        self.objective_names = tuple(names[i] for i in self.order)
        self.feature_names: tuple[str, ...] = ()
        self.reward_space = gym.spaces.Box(space.low[self.order], space.high[self.order], dtype=np.float32)

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        vector = np.asarray(reward, dtype=np.float32).reshape(-1)
        if vector.shape != (self.reward_dim,):
            raise ValueError(f"step() returned a reward of shape {np.shape(reward)}, expected ({self.reward_dim},)")
        return obs, vector[self.order], terminated, truncated, info


def make(env: str, main: str = "0", max_episode_steps: int = 0, **kwargs) -> gym.Env:
    """Build `mo:<id>` (importing mo_gymnasium registers its ids) with the main objective first. An id of
    the form `module:id` imports `module` first, which registers `id` (Gymnasium's own convention for envs
    of one's own package; `gym.spec` alone does not follow it)."""
    import mo_gymnasium  # noqa: F401  (ImportError: the optional extra is missing; the caller says so)

    module, _, name = gym_id(env).rpartition(":")
    if module:
        importlib.import_module(module)  # ModuleNotFoundError: the caller names the module that is missing
    spec = gym.spec(name)
    limit = max_episode_steps or (None if spec.max_episode_steps else DEFAULT_MAX_EPISODE_STEPS)
    options = {"max_episode_steps": limit} if limit else {}
    with warnings.catch_warnings():  # several MO-Gymnasium envs build float32 Boxes from float64 bounds
        warnings.filterwarnings("ignore", message=".*precision lowered by casting", category=UserWarning)
        return MainObjectiveFirst(gym.make(gym_id(env), disable_env_checker=True, **options, **kwargs), main)
