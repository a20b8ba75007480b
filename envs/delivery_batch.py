"""The charging & delivery game (envs/delivery.py) for B copies at once, as NumPy arrays.

A population of P members steps P copies of the game per iteration; one `ChargingDeliveryEnv.step` costs
~20 us of Python, so stepping them one by one cost more than the members' batched update of all P
(issue 17). `DeliveryBatch` applies `ChargingDeliveryEnv.transition` and `observe` to every copy in a
few array operations, with the same-step autoreset of `oprl_cli.vec_env` (a finished copy restarts in
the step that ended it). It reads every setting from a built `ChargingDeliveryEnv`, so the rules of the
game live in one place; tests/test_delivery.py steps both side by side through many episodes.
"""

from __future__ import annotations

import itertools
from typing import NamedTuple

import numpy as np

from envs.delivery import MOVES, ChargingDeliveryEnv, DeliveryState


class BatchStep(NamedTuple):
    obs: np.ndarray
    """[B, 4] next observations; a restarted copy's first observation where its episode just ended."""
    final_obs: np.ndarray
    """[B, 4] the true next observations (the terminal one where an episode ended)."""
    rewards: np.ndarray
    """[B, 2] float32 (delivered, charged)."""
    terminated: np.ndarray
    truncated: np.ndarray
    ticks: np.ndarray
    """[B] float32: the time steps each action took (`info["ticks"]`)."""


class DeliveryBatch:
    """B copies of one game (one set of settings), stepped through the game's own `transition` TABULATED.

    `transition` depends on the tick and the charges count only by adding to them (1 + charge_ticks
    ticks for a charge, one more charge) and by the truncation test `tick >= max_ticks`; everything
    else is a function of (cell, battery, package, action). So the table holds `transition` of every
    such quadruple, taken at tick 0 with no charges, and a step of all copies is one lookup plus the
    two additions and the test: the rules of the game stay in envs/delivery.py alone.
    """

    COLUMNS = ("cell", "battery", "package", "delivered", "charged", "terminated", "ticks")

    def __init__(self, game: ChargingDeliveryEnv, copies: int):
        self.game, self.copies = game, copies
        self.n_cells, self.n_battery, self.n_packages = game.size**2, game.capacity + 1, len(game.packages)
        self.table = self._tabulate(game)
        packages = np.array(game.packages, dtype=np.int64)
        # package index -> its cell; index n_packages (all delivered) -> -1
        self.package_cell = np.append(packages[:, 0] * game.size + packages[:, 1], -1).astype(np.float32)
        start = game.initial_state()
        self.start = (start.row * game.size + start.col, start.battery, start.package)
        self.tick = np.zeros(copies, dtype=np.int64)
        self.cell = np.zeros(copies, dtype=np.int64)
        self.battery = np.zeros(copies, dtype=np.int64)
        self.package = np.zeros(copies, dtype=np.int64)
        self.charges = np.zeros(copies, dtype=np.int64)
        self.reset(np.arange(copies))

    def _tabulate(self, game: ChargingDeliveryEnv) -> np.ndarray:
        """[cells x battery levels x packages x actions, COLUMNS] int64: `transition` from tick 0."""
        rows = []
        for cell, battery, package, action in itertools.product(
            range(self.n_cells), range(self.n_battery), range(self.n_packages + 1), range(len(MOVES))
        ):
            s = DeliveryState(0, cell // game.size, cell % game.size, battery, package, 0)
            if package == self.n_packages:  # all delivered: the episode has ended, never stepped from
                rows.append((cell, battery, package, 0, 0, 1, 1))
                continue
            nxt, (delivered, charged), terminated, _ = game.transition(s, action)
            rows.append((nxt.row * game.size + nxt.col, nxt.battery, nxt.package, delivered, charged,
                         int(terminated), nxt.tick))  # fmt: skip
        return np.array(rows, dtype=np.int64)

    def reset(self, copies: np.ndarray) -> None:
        """Put `copies` (indices) at the game's initial state."""
        self.tick[copies], self.charges[copies] = 0, 0
        self.cell[copies], self.battery[copies], self.package[copies] = self.start

    def observe(self) -> np.ndarray:
        """[B, 4] float32 observations (`ChargingDeliveryEnv.observe` of every copy)."""
        obs = np.empty((self.copies, 4), dtype=np.float32)
        obs[:, 0], obs[:, 1], obs[:, 2], obs[:, 3] = (
            self.cell,
            self.battery,
            self.package_cell[self.package],
            self.charges,
        )
        return obs

    def step(self, actions: np.ndarray) -> BatchStep:
        """`ChargingDeliveryEnv.transition` for every copy, then the autoreset of the copies that ended."""
        key = ((self.cell * self.n_battery + self.battery) * (self.n_packages + 1) + self.package) * len(MOVES)
        cell, battery, package, delivered, charged, terminated, ticks = self.table[key + actions].T
        self.tick += ticks
        self.cell, self.battery, self.package = cell, battery, package
        self.charges += charged
        terminated = terminated.astype(bool)
        truncated = ~terminated & (self.tick >= self.game.max_ticks)
        final_obs = self.observe()
        rewards = np.stack([delivered, charged], axis=1).astype(np.float32)
        ended = np.flatnonzero(terminated | truncated)
        obs = final_obs
        if len(ended):
            self.reset(ended)
            obs = final_obs.copy()
            obs[ended] = self.observe()[ended]
        return BatchStep(obs, final_obs, rewards, terminated, truncated, ticks.astype(np.float32))

    def states(self, copies: range) -> list[DeliveryState]:
        """The `DeliveryState` of each copy in `copies` (what a `ChargingDeliveryEnv` holds)."""
        size = self.game.size
        return [
            DeliveryState(
                int(self.tick[c]),
                int(self.cell[c]) // size,
                int(self.cell[c]) % size,
                int(self.battery[c]),
                int(self.package[c]),
                int(self.charges[c]),
            )  # fmt: skip
            for c in copies
        ]

    def set_states(self, copies: range, states: list[DeliveryState]) -> None:
        for c, s in zip(copies, states, strict=True):
            self.tick[c], self.cell[c], self.battery[c] = s.tick, s.row * self.game.size + s.col, s.battery
            self.package[c], self.charges[c] = s.package, s.charges
