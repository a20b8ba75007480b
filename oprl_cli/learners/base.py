"""The learner interface the trainer loop is typed against: a POPULATION of P independent members.

Every method names the member it acts on (`m`); `act` and `update` take all members at once, which is
where a population learner batches (DQN: learners/batched.py). A learner written for one member implements
`SingleLearner` and is lifted to a population of one by `SingleMember` (A2C on Doom: its cost is
arithmetic, not dispatch, so P stays 1). A new learner is one file implementing either protocol.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any, Protocol

import numpy as np
import torch

from oprl_cli import obs as obs_util
from oprl_cli.balance.base import RewardScheme


class Learner(Protocol):
    members: int

    def act(self, obs: Sequence[Any], env_steps: Sequence[int | None]) -> list[np.ndarray]:
        """Each member's actions for its envs; exploring at `env_steps[m]`, greedy where it is None."""
        ...

    def observe(self, members: list[int], obs: Any, actions: np.ndarray, step: Any) -> None:
        """Store the vector step of each member in `members` (every member whose envs stepped): obs,
        actions and the StepBatch's fields stacked [k, n_envs, ...], row i member members[i]."""
        ...

    def updates_due(self, m: int, steps_before: int, steps_after: int) -> int: ...

    def next_batch(self, m: int) -> Any: ...

    def update(self, batches: dict[int, Any], schemes: Sequence[RewardScheme]) -> dict[int, dict[str, float]]:
        """One gradient step for each member in `batches` (its scheme scalarises its batch)."""
        ...

    def log_extras(self, m: int, env_steps: int) -> dict[str, float]: ...

    def policy(self, m: int) -> Callable[[Any], int]: ...

    def policy_state(self, m: int) -> dict[str, torch.Tensor]: ...

    def load_policy_state(self, m: int, state: dict[str, torch.Tensor]) -> None: ...

    def member_state(self, m: int) -> dict[str, Any]: ...

    def load_member_state(self, m: int, state: dict[str, Any]) -> None: ...

    def restart_episodes(self, m: int) -> None: ...

    def bad_parameter(self, m: int) -> str | None:
        """The name of a non-finite parameter of member m, or None."""
        ...


class SingleLearner(Protocol):
    """One member's learner (A2C): the same methods without the member index."""

    def act(self, obs: Any, env_steps: int | None, rows: slice | None = None) -> np.ndarray:
        """The actions of the envs `rows` (all: None; `obs` theirs), drawn as one call on all would draw them."""
        ...

    def observe(self, obs: Any, actions: np.ndarray, step: Any) -> None: ...

    def updates_due(self, steps_before: int, steps_after: int) -> int: ...

    def next_batch(self) -> Any: ...

    def update(self, batch: Any, scheme: RewardScheme) -> dict[str, float]: ...

    def policy(self, deterministic: bool = True) -> Callable[[Any], int]: ...

    def policy_state(self) -> dict[str, torch.Tensor]: ...

    def load_policy_state(self, state: dict[str, torch.Tensor]) -> None: ...

    def state_dict(self) -> dict[str, Any]: ...

    def load_state_dict(self, state: dict[str, Any]) -> None: ...

    def restart_episodes(self) -> None: ...

    def module(self) -> torch.nn.Module: ...


class SingleMember:
    """A `SingleLearner` as a population of one."""

    members = 1

    def __init__(self, learner: SingleLearner):
        self.learner = learner

    def act(self, obs: Sequence[Any], env_steps: Sequence[int | None]) -> list[np.ndarray]:
        return [self.learner.act(obs[0], env_steps[0])]

    def act_rows(self, obs: Any, env_steps: int | None, rows: slice) -> np.ndarray:
        """The actions of the envs `rows` alone (`obs` theirs): double-buffered sampling (trainer.py)."""
        return self.learner.act(obs, env_steps, rows)

    def observe(self, members: list[int], obs: Any, actions: np.ndarray, step: Any) -> None:
        self.learner.observe(obs_util.index(obs, 0), actions[0], type(step)(*(obs_util.index(f, 0) for f in step)))

    def updates_due(self, m: int, steps_before: int, steps_after: int) -> int:
        return self.learner.updates_due(steps_before, steps_after)

    def next_batch(self, m: int) -> Any:
        return self.learner.next_batch()

    def update(self, batches: dict[int, Any], schemes: Sequence[RewardScheme]) -> dict[int, dict[str, float]]:
        return {m: self.learner.update(batch, schemes[m]) for m, batch in batches.items()}

    def log_extras(self, m: int, env_steps: int) -> dict[str, float]:
        return {}

    def policy(self, m: int) -> Callable[[Any], int]:
        return self.learner.policy()

    def policy_state(self, m: int) -> dict[str, torch.Tensor]:
        return self.learner.policy_state()

    def load_policy_state(self, m: int, state: dict[str, torch.Tensor]) -> None:
        self.learner.load_policy_state(state)

    def member_state(self, m: int) -> dict[str, Any]:
        return self.learner.state_dict()

    def load_member_state(self, m: int, state: dict[str, Any]) -> None:
        self.learner.load_state_dict(state)

    def restart_episodes(self, m: int) -> None:
        self.learner.restart_episodes()

    def bad_parameter(self, m: int) -> str | None:
        return first_bad_parameter(self.learner.module())


def first_bad_parameter(module: torch.nn.Module, member: int | None = None) -> str | None:
    """The name of `module`'s first parameter holding a NaN or Inf (only row `member` of each parameter
    when given: a stacked population network), or None."""
    for name, param in module.named_parameters():
        if not torch.isfinite(param if member is None else param[member]).all():
            return name
    return None
