"""Hand-designed schemes: main reward only, fixed weights, and the dynamic rules of the paper."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import torch

from oprl_cli.balance.base import RewardScheme


class FixedWeights(RewardScheme):
    """w(s, a) = a constant vector; main-only is (1, 0, ..., 0)."""

    def __init__(self, weights: tuple[float, ...]):
        self.reward_dim = len(weights)
        self._w = torch.tensor(weights, dtype=torch.float32)

    def weights(self, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        return self._w.expand(len(actions), -1)

    def constant_weights(self) -> torch.Tensor | None:
        return self._w


def main_only(reward_dim: int) -> FixedWeights:
    return FixedWeights((1.0,) + (0.0,) * (reward_dim - 1))


class DynamicRule(RewardScheme):
    """Weights given by a rule of named state features (eqs. (10)-(12) of Sec. VI).

    `feature(obs, name)` returns the named column of a batch of observations, so a rule reads
    "battery" or "health" without knowing the observation layout. The rule is `factory(delta, m)`:
    kept apart so that a population evaluates all its members of one rule at once (`stacked_weights`).
    """

    def __init__(
        self,
        factory: Callable[[Any, Any], Rule],
        delta: float,
        m: float,
        feature: Callable[[torch.Tensor, str], torch.Tensor],
        reward_dim: int,
    ):
        self.factory, self.delta, self.m = factory, delta, m
        self.rule, self.feature, self.reward_dim = factory(delta, m), feature, reward_dim

    def weights(self, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        return self.rule(lambda name: self.feature(obs, name))


def stacked_weights(rules: Sequence[DynamicRule], obs: torch.Tensor) -> torch.Tensor:
    """[G, B, reward_dim] weights of G rules of ONE factory, rule g on obs[g] ([G, B, ...]), in the
    operations of one: every rule below is elementwise, so [G, 1] columns of the rules' (delta, m)
    broadcast against the [G, B] features and give what each rule gives alone."""
    delta = torch.tensor([r.delta for r in rules], dtype=torch.float32)[:, None]
    m = torch.tensor([r.m for r in rules], dtype=torch.float32)[:, None]
    first = rules[0]
    return first.factory(delta, m)(lambda name: first.feature(obs, name))


def eq10(delta: Any, m: Any = 1.0) -> Callable[[Callable[[str], torch.Tensor]], torch.Tensor]:
    """Eq. (10): w_d = 1, w_c = -1 if battery >= delta, else w_d = -1, w_c = 1.

    The battery is the one at which the action is taken (w is a function of (s, a)).
    """

    def rule(feature: Callable[[str], torch.Tensor]) -> torch.Tensor:
        high = feature("battery") >= delta
        w_d = torch.where(high, 1.0, -1.0)
        return torch.stack([w_d, -w_d], dim=-1)

    return rule


def eq11(delta: Any, m: Any = 1.0) -> Callable[[Callable[[str], torch.Tensor]], torch.Tensor]:
    """Eq. (11) (Doom): w_km = w_cc = -w_cm = 1 if health > delta, else -1."""

    def rule(feature: Callable[[str], torch.Tensor]) -> torch.Tensor:
        sign = torch.where(feature("health") > delta, 1.0, -1.0)
        return torch.stack([sign, sign, -sign], dim=-1)

    return rule


def eq12(delta: Any, m: Any = 1.0) -> Callable[[Callable[[str], torch.Tensor]], torch.Tensor]:
    """Eq. (12) (Doom): if health h > delta: w_km = M, w_cc = 2 / (c + 1), w_cm = -1;
    else w_km = -M, w_cc = -1, w_cm = 10 / (h + 1), with c the ammo."""

    def rule(feature: Callable[[str], torch.Tensor]) -> torch.Tensor:
        h, c = feature("health").float(), feature("ammo").float()
        high = h > delta
        w_km = torch.where(high, m, -m)
        w_cc = torch.where(high, 2.0 / (c + 1.0), -1.0)
        w_cm = torch.where(high, -1.0, 10.0 / (h + 1.0))
        return torch.stack([w_km, w_cc, w_cm], dim=-1)

    return rule


Rule = Callable[[Callable[[str], torch.Tensor]], torch.Tensor]


@dataclass(frozen=True)
class RuleSpec:
    """A dynamic rule, registered once: its factory `(delta, m) -> rule` and the state features it reads
    (registry.check_config refuses an env that lacks one)."""

    factory: Callable[[float, float], Rule]
    reads: tuple[str, ...]


RULES: dict[str, RuleSpec] = {
    "eq10": RuleSpec(eq10, ("battery",)),
    "eq11": RuleSpec(eq11, ("health",)),
    "eq12": RuleSpec(eq12, ("health", "ammo")),
}
"""Every dynamic rule by the name `scheme.rule` takes; names.RuleName lists the same names for the CLI
(tests/test_config.py checks that they agree)."""
