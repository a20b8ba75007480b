"""Network pieces shared by learners and the weight network; chosen from the observation space."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from gymnasium import spaces
from torch import nn


class BoxScaler(nn.Module):
    """Maps a flat Box observation to [0, 1] per dimension using the space's finite bounds."""

    def __init__(self, space: spaces.Box):
        super().__init__()
        low = np.where(np.isfinite(space.low), space.low, 0.0).astype(np.float32).reshape(-1)
        high = np.where(np.isfinite(space.high), space.high, 1.0).astype(np.float32).reshape(-1)
        self.register_buffer("low", torch.from_numpy(low))
        self.register_buffer("scale", torch.from_numpy(1.0 / np.maximum(high - low, 1e-6)))

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return (obs.flatten(1) - self.low) * self.scale


def obs_encoder(space: spaces.Space) -> tuple[nn.Module, int]:
    """Preprocessing chosen from the observation space; returns (module, output size)."""
    if isinstance(space, spaces.Box) and len(space.shape) == 1:
        return BoxScaler(space), int(space.shape[0])
    raise ValueError(f"no encoder for observation space {space}; flat Box spaces are supported")


def mlp(in_dim: int, hidden: Sequence[int], out_dim: int) -> nn.Sequential:
    layers: list[nn.Module] = []
    for size in hidden:
        layers += [nn.Linear(in_dim, size), nn.ReLU()]
        in_dim = size
    layers.append(nn.Linear(in_dim, out_dim))
    return nn.Sequential(*layers)


class QNetwork(nn.Module):
    """Q(s, .) for a discrete action space; 4-100-50-4 on the delivery game (Appendix C-A)."""

    def __init__(self, obs_space: spaces.Space, n_actions: int, hidden: Sequence[int]):
        super().__init__()
        self.encoder, dim = obs_encoder(obs_space)
        self.head = mlp(dim, hidden, n_actions)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.head(self.encoder(obs))
