"""oprl's environments, registered with Gymnasium at import (spawned workers import this too).

The Doom env is registered by entry point, so importing `envs` does not start (or import) ViZDoom.
"""

from gymnasium.envs.registration import register, registry

from envs.delivery import ChargingDeliveryEnv

__all__ = ["ChargingDeliveryEnv"]

if "oprl/ChargingDelivery-v0" not in registry:
    register(id="oprl/ChargingDelivery-v0", entry_point="envs.delivery:ChargingDeliveryEnv")
if "oprl/DoomDefendLineAcid-v0" not in registry:
    # No TimeLimit wrapper: the env truncates itself at scenario.episode_steps (1000 by default).
    register(id="oprl/DoomDefendLineAcid-v0", entry_point="envs.doom.env:DoomDefendLineAcidEnv")
