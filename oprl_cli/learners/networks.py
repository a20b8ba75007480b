"""Network pieces shared by learners and the weight network; chosen from the observation space."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, TypeGuard

import numpy as np
import torch
from gymnasium import spaces
from torch import nn


class BoxScaler(nn.Module):
    """Maps a flat Box observation to [0, 1] per dimension using the space's finite bounds."""

    low: torch.Tensor
    scale: torch.Tensor

    def __init__(self, space: spaces.Box):
        super().__init__()
        low = np.where(np.isfinite(space.low), space.low, 0.0).astype(np.float32).reshape(-1)
        high = np.where(np.isfinite(space.high), space.high, 1.0).astype(np.float32).reshape(-1)
        self.register_buffer("low", torch.from_numpy(low))
        self.register_buffer("scale", torch.from_numpy(1.0 / np.maximum(high - low, 1e-6)))

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return (obs.flatten(1) - self.low) * self.scale


def set_layout(module: nn.Module, channels_last: bool) -> None:
    """Put `module`'s 4-D parameters (its convolutions') in torch's channels-last layout, or back in the
    contiguous one (`RunConfig.channels_last`); a module without convolutions is left as it is. A conv
    whose weight is channels-last takes its input in that layout too, with no change to the caller."""
    layout = torch.channels_last if channels_last else torch.contiguous_format
    module.to(memory_format=layout)  # type: ignore[call-overload]  # (torch's stubs omit memory_format)


CNNS = ("small", "nature")


def conv_stack(channels: int, cnn: str) -> nn.Sequential:
    """`small`: 2 conv layers (16, 32 filters), the cheap default (ARCHITECTURE.md, Measured facts: ~1,580
    env steps/s with an LSTM on 2 cores); `nature`: the 3-layer DQN-Nature CNN (~950 env steps/s)."""
    if cnn == "small":
        return nn.Sequential(
            nn.Conv2d(channels, 16, 8, stride=4), nn.ReLU(), nn.Conv2d(16, 32, 4, stride=2), nn.ReLU(), nn.Flatten()
        )
    if cnn == "nature":
        return nn.Sequential(
            nn.Conv2d(channels, 32, 8, stride=4), nn.ReLU(),
            nn.Conv2d(32, 64, 4, stride=2), nn.ReLU(),
            nn.Conv2d(64, 64, 3, stride=1), nn.ReLU(), nn.Flatten(),
        )  # fmt: skip
    raise ValueError(f"unknown cnn {cnn!r}; allowed: {', '.join(CNNS)}")


class ScreenAndFeatures(nn.Module):
    """A Dict observation {"screen": uint8 (C, H, W), "features": flat Box}: CNN on the screen (scaled to
    [0, 1]) -> `screen_dim` units, concatenated with the scaled game features (Appendix C-B)."""

    def __init__(self, space: spaces.Dict, cnn: str = "small", screen_dim: int = 256):
        super().__init__()
        screen, features = space["screen"], space["features"]
        assert isinstance(screen, spaces.Box) and isinstance(features, spaces.Box)  # Doom's layout (envs/doom)
        channels, height, width = screen.shape
        self.conv = conv_stack(channels, cnn)
        with torch.no_grad():
            flat = self.conv(torch.zeros(1, channels, height, width)).shape[1]
        self.fc = nn.Sequential(nn.Linear(flat, screen_dim), nn.ReLU())
        self.features = BoxScaler(features)
        self.out_dim = screen_dim + int(features.shape[0])

    def forward(self, obs: dict[str, torch.Tensor]) -> torch.Tensor:
        screen = obs["screen"].float() * (1.0 / 255.0)
        return torch.cat([self.fc(self.conv(screen)), self.features(obs["features"].float())], dim=-1)


def is_vector(space: spaces.Space[Any]) -> TypeGuard[spaces.Box]:
    """A flat Box observation: what the MLP encoder (and so DQN's replay of float vectors) takes."""
    return isinstance(space, spaces.Box) and len(space.shape) == 1


def image_layout(space: spaces.Box) -> str | None:
    """ "hw", "chw" or "hwc" for an image Box (2-D, or 3-D with at most 4 channels on one side), else None."""
    shape = space.shape
    if len(shape) == 2:
        return "hw"
    if len(shape) == 3 and shape[0] <= 4 < shape[-1]:
        return "chw"
    if len(shape) == 3 and shape[-1] <= 4 < shape[0]:
        return "hwc"
    return None


MIN_IMAGE_SIDE = {"small": 20, "nature": 36}
"""The smallest image side each screen encoder's strided convolutions accept."""


class ImageEncoder(nn.Module):
    """An image Box observation (H, W), (C, H, W) or (H, W, C) -> [0, 1] -> CNN -> `out_dim` units.
    uint8 images are divided by 255; other dtypes are scaled by the space's finite bounds."""

    def __init__(self, space: spaces.Box, cnn: str = "small", out_dim: int = 256):
        super().__init__()
        self.layout = image_layout(space)
        if self.layout is None:
            raise ValueError(f"observation shape {space.shape} is not an image (H, W), (C, H, W) or (H, W, C)")
        shape = space.shape
        channels, height, width = {
            "hw": (1, *shape),
            "chw": shape,
            "hwc": (shape[2], shape[0], shape[1]),
        }[self.layout]
        if min(height, width) < MIN_IMAGE_SIDE.get(cnn, 0):
            raise ValueError(
                f"image observations of {height}x{width} are too small for the {cnn!r} CNN "
                f"(it needs sides >= {MIN_IMAGE_SIDE[cnn]})"
            )
        low: np.floating[Any] | np.integer[Any] | float = np.min(space.low)
        high: np.floating[Any] | np.integer[Any] | float = np.max(space.high)
        if space.dtype == np.uint8 or not (np.isfinite(low) and np.isfinite(high)):
            low, high = (0.0, 255.0) if space.dtype == np.uint8 else (0.0, 1.0)
        self.offset, self.scale = float(low), 1.0 / max(float(high - low), 1e-6)
        self.conv = conv_stack(channels, cnn)
        with torch.no_grad():
            flat = self.conv(torch.zeros(1, channels, height, width)).shape[1]
        self.fc = nn.Sequential(nn.Linear(flat, out_dim), nn.ReLU())
        self.out_dim = out_dim

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        x = (obs.float() - self.offset) * self.scale
        if self.layout == "hw":
            x = x.unsqueeze(1)
        elif self.layout == "hwc":
            x = x.permute(0, 3, 1, 2)
        features: torch.Tensor = self.fc(self.conv(x))
        return features


class DictEncoder(nn.Module):
    """A Dict observation: each entry encoded by the encoder its own space calls for (flat Box -> scaler,
    image Box -> CNN), outputs concatenated in key order."""

    def __init__(self, space: spaces.Dict, cnn: str = "small"):
        super().__init__()
        self.keys = sorted(space.spaces)
        encoders = {key: obs_encoder(space[key], cnn) for key in self.keys}
        self.encoders = nn.ModuleDict({key: enc for key, (enc, _) in encoders.items()})
        self.out_dim = sum(dim for _, dim in encoders.values())

    def forward(self, obs: dict[str, torch.Tensor]) -> torch.Tensor:
        return torch.cat([self.encoders[key](obs[key].float()) for key in self.keys], dim=-1)


def obs_encoder(space: spaces.Space[Any], cnn: str = "small") -> tuple[nn.Module, int]:
    """Preprocessing chosen from the observation space, never from the env's name; returns (module, output
    size). Flat Box -> BoxScaler; image Box -> ImageEncoder (CNN); Dict -> one encoder per entry (Doom's
    {"screen", "features"} keeps its own module, ScreenAndFeatures)."""
    if is_vector(space):
        return BoxScaler(space), int(space.shape[0])
    if isinstance(space, spaces.Box) and image_layout(space) is not None:
        encoder = ImageEncoder(space, cnn)
        return encoder, encoder.out_dim
    if isinstance(space, spaces.Dict) and set(space.spaces) == {"screen", "features"}:
        screen_encoder = ScreenAndFeatures(space, cnn)
        return screen_encoder, screen_encoder.out_dim
    if isinstance(space, spaces.Dict) and all(isinstance(s, spaces.Box) for s in space.spaces.values()):
        dict_encoder = DictEncoder(space, cnn)
        return dict_encoder, dict_encoder.out_dim
    raise ValueError(
        f"no encoder for observation space {space}; supported: a flat Box (vector), an image Box "
        "(H, W), (C, H, W) or (H, W, C), or a Dict of those"
    )


def mlp(in_dim: int, hidden: Sequence[int], out_dim: int) -> nn.Sequential:
    layers: list[nn.Module] = []
    for size in hidden:
        layers += [nn.Linear(in_dim, size), nn.ReLU()]
        in_dim = size
    layers.append(nn.Linear(in_dim, out_dim))
    return nn.Sequential(*layers)


class QNetwork(nn.Module):
    """Q(s, .) for a discrete action space; 4-100-50-4 on the delivery game (Appendix C-A)."""

    def __init__(self, obs_space: spaces.Space[Any], n_actions: int, hidden: Sequence[int]):
        super().__init__()
        self.encoder, dim = obs_encoder(obs_space)
        self.head = mlp(dim, hidden, n_actions)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        q: torch.Tensor = self.head(self.encoder(obs))
        return q
