"""oprl's environments, registered with Gymnasium at import (spawned workers import this too)."""

from gymnasium.envs.registration import register, registry

from envs.delivery import ChargingDeliveryEnv

__all__ = ["ChargingDeliveryEnv"]

if "oprl/ChargingDelivery-v0" not in registry:
    register(id="oprl/ChargingDelivery-v0", entry_point="envs.delivery:ChargingDeliveryEnv")
