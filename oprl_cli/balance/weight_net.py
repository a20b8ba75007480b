"""The weight estimation network W(s, a) -> w (Sec. V-B, Fig. 3)."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import torch
from gymnasium import spaces
from torch import nn
from torch.nn import functional as F

from oprl_cli.config import ConfigError
from oprl_cli.learners.networks import mlp, obs_encoder


def initial_main_bias(weight: float, reward_dim: int, logit_bound: float = 0.0) -> float:
    """The output bias of the main objective that starts the net at w_main = `weight` (the others' 0):
    the log-odds log(p (d - 1) / (1 - p)), taken back through the bound b * tanh(z / b) when there is one.
    A ConfigError when the bound cannot reach it (registry.check_config asks before a run starts)."""
    logit = math.log(weight * (reward_dim - 1) / (1 - weight))
    if logit_bound <= 0:
        return logit
    if abs(logit) >= logit_bound:
        raise ConfigError(
            f"scheme.oprl.initial_main_weight: {weight} needs a logit of {logit:.2f}, beyond "
            f"scheme.oprl.logit_bound = {logit_bound:g} ({reward_dim} objectives); lower one or raise the other"
        )
    return logit_bound * math.atanh(logit / logit_bound)


class WeightNet(nn.Module):
    """Shaped like the policy network with the (one-hot) action appended to the state
    (Appendix C-A); a softmax output keeps w_i in [0, 1] with sum_i w_i = 1 (eq. (4))."""

    def __init__(
        self,
        obs_space: spaces.Space[Any],
        n_actions: int,
        reward_dim: int,
        hidden: Sequence[int],
        initial_main_weight: float | None = None,
        cnn: str = "small",
        logit_bound: float = 0.0,
    ):
        super().__init__()
        self.n_actions = n_actions
        self.logit_bound = logit_bound
        # on Doom: the policy's CNN + features encoder (without its LSTM: the buffer keeps single rewarding
        # steps, not sequences; Sec. V-A)
        self.encoder, dim = obs_encoder(obs_space, cnn)
        self.head = mlp(dim + n_actions, hidden, reward_dim)
        if initial_main_weight is not None and reward_dim > 1:
            # Start from w = (p, (1-p)/(d-1), ...) in every state: the balanced reward begins close
            # to the main reward and the learned comparisons move it from there.
            last = self.head[-1]
            assert isinstance(last, nn.Linear)  # mlp() ends with the output layer
            nn.init.zeros_(last.weight)
            bias = torch.zeros(reward_dim)
            bias[0] = initial_main_bias(initial_main_weight, reward_dim, logit_bound)
            last.bias.data.copy_(bias)

    def logits(self, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """The pre-softmax outputs (their spread is the margin `diagnostics.logit_gaps` watches). With a
        `logit_bound` b > 0 each is b * tanh(z / b), in (-b, b): the gap between two objectives stays
        below 2b whatever the fit does, so no w_i goes below 1 / (1 + (d - 1) e^(2b)) (b = 4: 0.03%)."""
        x = torch.cat([self.encoder(obs), F.one_hot(actions.long(), self.n_actions).float()], dim=-1)
        logits: torch.Tensor = self.head(x)
        if self.logit_bound > 0:
            logits = self.logit_bound * torch.tanh(logits / self.logit_bound)
        return logits

    def forward(self, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        return torch.softmax(self.logits(obs, actions), dim=-1)
