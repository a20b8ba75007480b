"""Every member's envs, stepped together: the trainer's one env call per iteration (issue 17).

Members whose game has an array implementation (charging & delivery: envs/delivery_batch.py) and that
step their envs in this process share ONE `DeliveryBatch` per set of game settings, and a population's
env step costs about one member's; every other member keeps its own vector env (vec_env.py), stepped in
turn. Either way a member sees the same `StepBatch`, and a checkpoint holds the same pickled envs, so a
run resumes whichever way it is stepped.
"""

from __future__ import annotations

import pickle
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from envs.delivery import ChargingDeliveryEnv
from envs.delivery_batch import DeliveryBatch
from oprl_cli import obs as obs_util
from oprl_cli.config import RunConfig
from oprl_cli.registry import make_env
from oprl_cli.vec_env import ProcVecEnv, StepBatch, SyncVecEnv, make_vec_env


class _Shared:
    """Members stepped as one `DeliveryBatch`: member m owns the batch's copies `rows[m]`."""

    def __init__(self, game: ChargingDeliveryEnv, cfgs: dict[int, RunConfig]):
        self.cfgs, self.rows, start = cfgs, {}, 0
        for m, cfg in cfgs.items():
            self.rows[m] = range(start, start + cfg.n_envs)
            start += cfg.n_envs
        self.batch = DeliveryBatch(game, start)

    def step(self, actions: Sequence[np.ndarray], live: list[int]) -> dict[int, StepBatch]:
        step = self.batch.step(np.concatenate([actions[m] for m in self.rows]))
        out = {}
        for m in live:
            r = slice(self.rows[m].start, self.rows[m].stop)
            out[m] = StepBatch(
                step.obs[r], step.rewards[r], step.terminated[r], step.truncated[r], step.final_obs[r], step.ticks[r]
            )
        return out

    def reset(self, m: int) -> np.ndarray:
        rows = np.asarray(self.rows[m])
        self.batch.reset(rows)
        obs: np.ndarray = self.batch.observe()[rows]
        return obs

    def snapshot(self, m: int) -> bytes:
        """Member m's copies as the pickled `ChargingDeliveryEnv`s a `SyncVecEnv` snapshot holds."""
        envs = [make_env(self.cfgs[m]) for _ in self.rows[m]]
        for env, state in zip(envs, self.batch.states(self.rows[m]), strict=True):
            env.reset()  # the wrappers' reset-before-step check passes wherever the envs are restored
            env.unwrapped._state = state  # type: ignore[attr-defined]  # a ChargingDeliveryEnv (batchable)
        return pickle.dumps(envs)

    def restore(self, m: int, data: bytes) -> bool:
        envs = pickle.loads(data)
        states = [env.unwrapped._state for env in envs]
        if len(states) != len(self.rows[m]) or any(s is None for s in states):
            return False
        self.batch.set_states(self.rows[m], states)
        return True


def _game(cfg: RunConfig) -> ChargingDeliveryEnv | None:
    """The game of `cfg` when its envs can step as arrays in this process, else None."""
    if cfg.env_workers:
        return None
    env = make_env(cfg)
    game = env.unwrapped
    env.close()
    return game if type(game) is ChargingDeliveryEnv else None


def _settings(game: ChargingDeliveryEnv) -> tuple[Any, ...]:
    """What the dynamics and observations depend on (not the observation bounds: tight_bounds may differ)."""
    return (game.size, game.station, game.start, game.packages, game.capacity, game.charge_amount,
            game.charge_ticks, game.max_ticks)  # fmt: skip


class PopulationEnvs:
    """The envs of members 0..P-1: `step` takes every member's actions, returns each live member's batch
    (or the exception its envs raised: that member fails alone)."""

    def __init__(self, cfgs: Sequence[RunConfig]):
        self.own: dict[int, SyncVecEnv | ProcVecEnv] = {}
        groups: dict[tuple[Any, ...], tuple[ChargingDeliveryEnv, dict[int, RunConfig]]] = {}
        for m, cfg in enumerate(cfgs):
            game = _game(cfg)
            if game is None:
                self.own[m] = make_vec_env(cfg)
            else:
                groups.setdefault(_settings(game), (game, {}))[1][m] = cfg
        self.shared = [_Shared(game, members) for game, members in groups.values()]
        self.of = {m: g for g in self.shared for m in g.rows}

    def reset(self, m: int, seed: int) -> obs_util.Obs:
        """Member m's envs restarted (env i seeded seed + i); their first observations."""
        if m in self.of:
            return self.of[m].reset(m)
        return self.own[m].reset(seed)[0]

    def step(self, actions: Sequence[np.ndarray], live: list[int]) -> dict[int, StepBatch | BaseException]:
        """Step every live member's envs with its actions (`actions[m]` for every member m)."""
        out: dict[int, StepBatch | BaseException] = {}
        alive = set(live)
        for group in self.shared:
            mine = [m for m in live if m in group.rows]
            if mine:
                out.update(group.step(actions, mine))
        for m, venv in self.own.items():
            if m in alive:
                try:
                    out[m] = venv.step(actions[m])
                except Exception as exc:  # noqa: BLE001 -- this member's envs failed: it fails alone
                    out[m] = exc
        return out

    def parts(self, m: int) -> int:
        """The env worker processes member m's envs step in (0: in this process)."""
        venv = self.own.get(m)
        return len(venv.remotes) if isinstance(venv, ProcVecEnv) else 0

    def act_and_step(
        self, m: int, act: Callable[[slice], np.ndarray]
    ) -> tuple[np.ndarray | None, StepBatch | BaseException]:
        """Member m's envs stepped one worker at a time, `act(rows)` choosing each worker's actions as it
        goes (`ProcVecEnv.act_and_step`; `parts(m)` >= 1): all its actions and its step, or (None, the
        exception its envs raised). An error of `act` itself is raised, as `learner.act`'s is in `step`'s loop."""
        venv = self.own[m]
        assert isinstance(venv, ProcVecEnv)  # the trainer asks `parts` first
        acting_failed = False

        def acting(rows: slice) -> np.ndarray:
            nonlocal acting_failed
            try:
                return act(rows)
            except Exception:
                acting_failed = True
                raise

        try:
            return venv.act_and_step(acting)
        except Exception as exc:  # noqa: BLE001 -- this member's envs failed: it fails alone
            if acting_failed:
                raise
            return None, exc

    def snapshot(self, m: int) -> bytes | None:
        """Member m's envs pickled, or None when they cannot be (an engine process)."""
        return self.of[m].snapshot(m) if m in self.of else self.own[m].snapshot()

    def restore(self, m: int, data: bytes) -> bool:
        return self.of[m].restore(m, data) if m in self.of else self.own[m].restore(data)

    def live_workers(self, m: int) -> int:
        return 0 if m in self.of else self.own[m].live_workers()

    def close(self) -> None:
        for venv in self.own.values():
            venv.close()
