"""Batches of observations that are either arrays or dicts of arrays (a Dict space, e.g. Doom's
{"screen", "features"}). Every module that stacks, slices or converts observations goes through here."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
import torch

Obs = Any  # np.ndarray | torch.Tensor | dict[str, np.ndarray | torch.Tensor]


def tree_map(fn: Callable[[Any], Any], obs: Obs) -> Obs:
    """Applies `fn` to the array, or to each entry of a dict of arrays."""
    if isinstance(obs, dict):
        return {key: fn(value) for key, value in obs.items()}
    return fn(obs)


def stack(items: Sequence[Obs]) -> Obs:
    """Stacks single observations (or batches, along a new leading axis)."""
    if isinstance(items[0], dict):
        return {key: np.stack([item[key] for item in items]) for key in items[0]}
    return np.stack(items)


def stack_members(items: Sequence[Obs]) -> Obs:
    """Population members' batches stacked on a new leading member axis; one member's as a view (the
    population of one that a single run is pays no copy)."""
    if len(items) == 1:
        return tree_map(lambda value: np.asarray(value)[None], items[0])
    return stack(items)


def concat(items: Sequence[Obs]) -> Obs:
    """Concatenates batches along their leading axis."""
    if isinstance(items[0], dict):
        return {key: np.concatenate([item[key] for item in items]) for key in items[0]}
    return np.concatenate(items)


def index(obs: Obs, idx: Any) -> Obs:
    """obs[idx] of every entry."""
    return tree_map(lambda value: value[idx], obs)


def to_tensor(obs: Obs) -> Obs:
    """numpy -> torch without copying (uint8 screens stay uint8; the encoder scales them)."""
    return tree_map(torch.as_tensor, obs)
