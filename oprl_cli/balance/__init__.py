"""Reward schemes: main-only, fixed weights, dynamic rules (eqs. (10)-(12)) and learned OP-RL."""

from __future__ import annotations

from typing import Protocol, TypeGuard

import numpy as np
import torch

from oprl_cli.balance.base import RewardScheme, Trajectory
from oprl_cli.balance.rules import RULES, DynamicRule, FixedWeights, main_only
from oprl_cli.config import SchemeConfig
from oprl_cli.env_info import EnvInfo, check_weights, feature

__all__ = ["RewardScheme", "Trajectory", "make_scheme"]


def make_scheme(cfg: SchemeConfig, info: EnvInfo, rng: np.random.Generator) -> RewardScheme:
    if cfg.name == "main":
        return main_only(info.reward_dim)
    if cfg.name == "fixed":
        check_weights(cfg.weights, info)
        return FixedWeights(cfg.weights)
    if cfg.name == "dynamic":
        return DynamicRule(
            RULES[cfg.rule].factory, cfg.delta, cfg.m, lambda obs, name: feature(obs, info, name), info.reward_dim
        )
    if cfg.name == "oprl":
        from oprl_cli.balance.oprl import OPRL

        return OPRL(cfg.oprl, info, rng)
    raise ValueError(f"unknown scheme {cfg.name!r}")


class NetworkScheme(Protocol):
    """A scheme with a learned weight network (OP-RL): `has_network` narrows a `RewardScheme` to it."""

    @property
    def net(self) -> torch.nn.Module: ...


def has_network(scheme: RewardScheme) -> TypeGuard[NetworkScheme]:
    return isinstance(getattr(scheme, "net", None), torch.nn.Module)
