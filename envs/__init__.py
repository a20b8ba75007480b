"""oprl's environments, registered with Gymnasium at import (spawned workers import this too).

The Doom env is registered by entry point, so importing `envs` does not start (or import) ViZDoom.
"""

import time

import numpy as np
from gymnasium.envs.registration import register, registry

from envs.delivery import ChargingDeliveryEnv

__all__ = ["ChargingDeliveryEnv", "random_policy_rate"]


def random_policy_rate(env, steps: int, seed: int = 0, barrier=None) -> float:
    """Env steps per second of a uniform random policy on `env` (episodes reset as they end; closes it).
    With `barrier`, the timed loop starts when every party is ready (processes measured together)."""
    actions = np.random.default_rng(seed).integers(int(env.action_space.n), size=steps)
    env.reset(seed=seed)
    if barrier is not None:
        barrier.wait()
    start = time.perf_counter()
    for action in actions:
        _, _, terminated, truncated, _ = env.step(int(action))
        if terminated or truncated:
            env.reset()
    elapsed = time.perf_counter() - start
    env.close()
    return steps / elapsed


if "oprl/ChargingDelivery-v0" not in registry:
    register(id="oprl/ChargingDelivery-v0", entry_point="envs.delivery:ChargingDeliveryEnv")
if "oprl/DoomDefendLineAcid-v0" not in registry:
    # No TimeLimit wrapper: the env truncates itself at scenario.episode_steps (1000 by default).
    register(id="oprl/DoomDefendLineAcid-v0", entry_point="envs.doom.env:DoomDefendLineAcidEnv")
