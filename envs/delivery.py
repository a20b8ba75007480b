"""The charging & delivery grid world of the OP-RL paper (Sec. VI-A.1, Fig. 4, Appendix C-A)."""

from __future__ import annotations

import functools
import itertools
import math
from typing import Any, NamedTuple

import gymnasium as gym
import numpy as np
from gymnasium import spaces

# Appendix C-A: the packages appear in this order.
PAPER_PACKAGES: tuple[tuple[int, int], ...] = (
    (1, 4), (4, 0), (2, 0), (4, 4), (0, 2), (4, 3), (0, 0), (4, 2), (2, 4), (4, 1), (3, 3), (2, 0),
)  # fmt: skip

# Action index -> (row delta, col delta); row 0 is the top row.
MOVES: tuple[tuple[int, int], ...] = ((-1, 0), (1, 0), (0, -1), (0, 1))
ACTION_NAMES: tuple[str, ...] = ("up", "down", "left", "right")


class DeliveryState(NamedTuple):
    """Full (Markov) state of the game; `charges` only feeds the observation."""

    tick: int
    row: int
    col: int
    battery: int
    package: int  # index into the package sequence; == len(packages) when all are delivered
    charges: int


def check_settings(
    size: int,
    station: tuple[int, int],
    start: tuple[int, int],
    packages: tuple[tuple[int, int], ...],
    capacity: int,
    charge_amount: int,
    charge_ticks: int,
    max_ticks: int,
) -> None:
    """ValueError naming the first constructor setting the game cannot be played with (the one place these
    rules live: the config layer calls it too, before any env is built)."""
    cells = [tuple(station), tuple(start), *map(tuple, packages)]
    if any(len(c) != 2 for c in cells):
        raise ValueError(f"station, start and packages are (row, col) pairs, got {cells}")
    if size < 2 or any(not (0 <= r < size and 0 <= c < size) for r, c in cells):
        raise ValueError(f"every cell must lie on the {size}x{size} grid, got {cells}")
    if tuple(station) in map(tuple, packages):
        raise ValueError(f"a package may not lie on the station {tuple(station)}")
    if any(a == b for a, b in itertools.pairwise(map(tuple, packages))) or not packages:
        raise ValueError("packages must be non-empty and consecutive packages distinct")
    if min(capacity, charge_amount, max_ticks) < 1 or charge_ticks < 0:
        raise ValueError("capacity, charge_amount and max_ticks must be >= 1, charge_ticks >= 0")


class ChargingDeliveryEnv(gym.Env):
    """A UAV delivers packages on a grid and must recharge at a station to keep flying.

    The agent must weigh delivering (the main objective) against charging (the auxiliary one):
    charging restores the battery but costs extra ticks inside a fixed time budget.

    ## Observation Space
    `Box(4,)` float32: `[cell, battery, package, charges]` where `cell = row * size + col` is the
    agent's cell, `battery` the remaining charge, `package` the cell index of the current package
    (-1 once all are delivered) and `charges` the number of charges so far (Appendix C-A). Bounds:
    the grid's cells, `capacity`, and for `charges` the most one episode can hold (`max_charges`; with
    `tight_bounds=False`, `max_ticks`).

    ## Action Space
    `Discrete(4)`: 0 up, 1 down, 2 left, 3 right. A move into the border leaves the agent in place.
    Every action costs one unit of battery and one tick.

    ## Reward Space
    `Box(2,)` float32, main objective first: `[delivery, charging]`. Delivery is 1 when the agent
    enters the current package's cell; charging is 1 when an action ends on the station cell (also
    by bumping the border while on it), which sets `battery = min(capacity, battery + charge_amount)`
    and makes `charge_ticks` extra ticks pass.

    ## Starting State
    The agent at `start` with a full battery, the first package showing.

    ## Episode Termination
    Terminated when the last package is delivered or the battery reaches 0 off the station.
    Truncated once `max_ticks` ticks have passed (a charge started before the limit completes first).
    `info["ticks"]` is the number of ticks the step took (1, or 1 + charge_ticks for a charge): learners
    discount what follows by gamma^ticks (`discount_ticks`).

    ## Arguments
    Every number of the game is a constructor setting; the defaults are the paper's game.
    """

    metadata = {"render_modes": ["ansi"]}
    objective_names: tuple[str, ...] = ("deliveries", "charges")
    feature_names: tuple[str, ...] = ("cell", "battery", "package", "charges")
    state_feature = "battery"  # what OP-RL's weights are shown against (Table II: charging at low battery)

    def __init__(
        self,
        size: int = 5,
        station: tuple[int, int] = (0, 4),
        start: tuple[int, int] = (0, 0),
        packages: tuple[tuple[int, int], ...] = PAPER_PACKAGES,
        capacity: int = 20,
        charge_amount: int = 20,
        charge_ticks: int = 5,
        max_ticks: int = 100,
        tight_bounds: bool = True,
        render_mode: str | None = None,
    ):
        check_settings(size, station, start, packages, capacity, charge_amount, charge_ticks, max_ticks)
        self.size = size
        self.station = tuple(station)
        self.start = (start[0], start[1])  # a cell: two coordinates (checked above)
        self.packages = tuple(tuple(p) for p in packages)
        self.capacity = capacity
        self.charge_amount = charge_amount
        self.charge_ticks = charge_ticks
        self.max_ticks = max_ticks
        self.render_mode = render_mode

        n_cells = size * size
        self.observation_space = spaces.Box(
            low=np.array([0, 0, -1, 0], dtype=np.float32),
            high=np.array([n_cells - 1, capacity, n_cells - 1, self.max_charges(tight_bounds)], dtype=np.float32),
            dtype=np.float32,
        )
        self.action_space = spaces.Discrete(4)
        self.reward_space = spaces.Box(low=0.0, high=1.0, shape=(2,), dtype=np.float32)
        self.reward_dim = 2
        self._state: DeliveryState | None = None

    def max_charges(self, tight: bool = True) -> int:
        """The charges feature's upper bound: the most charges one episode can hold (each takes
        1 + charge_ticks ticks, and one started before max_ticks completes), or max_ticks if not `tight`."""
        return math.ceil(self.max_ticks / (1 + self.charge_ticks)) if tight else self.max_ticks

    # --- dynamics (pure functions of the state, shared by step() and the DP solver) ---

    def initial_state(self) -> DeliveryState:
        return DeliveryState(0, *self.start, self.capacity, 0, 0)

    def transition(self, s: DeliveryState, action: int) -> tuple[DeliveryState, tuple[int, int], bool, bool]:
        """Apply `action` to `s`; returns (next state, (delivered, charged), terminated, truncated)."""
        dr, dc = MOVES[action]
        row = min(max(s.row + dr, 0), self.size - 1)
        col = min(max(s.col + dc, 0), self.size - 1)
        battery, tick, charges, package = s.battery - 1, s.tick + 1, s.charges, s.package
        charged = (row, col) == self.station
        if charged:
            battery = min(self.capacity, battery + self.charge_amount)
            tick += self.charge_ticks
            charges += 1
        delivered = (row, col) == self.packages[package]
        if delivered:
            package += 1
        terminated = package == len(self.packages) or (battery <= 0 and not charged)
        truncated = not terminated and tick >= self.max_ticks
        return (
            DeliveryState(tick, row, col, battery, package, charges),
            (int(delivered), int(charged)),
            terminated,
            truncated,
        )

    def observe(self, s: DeliveryState) -> np.ndarray:
        pkg = -1 if s.package == len(self.packages) else self._cell(*self.packages[s.package])
        return np.array([self._cell(s.row, s.col), s.battery, pkg, s.charges], dtype=np.float32)

    def _cell(self, row: int, col: int) -> int:
        return row * self.size + col

    # --- Gymnasium API ---

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)  # the game is deterministic; seeding is kept for the API contract
        self._state = self.initial_state()
        return self.observe(self._state), self._info(self._state)

    def step(self, action):
        if self._state is None:
            raise RuntimeError("call reset() before step()")
        before = self._state.tick
        self._state, (delivered, charged), terminated, truncated = self.transition(self._state, int(action))
        reward = np.array([delivered, charged], dtype=np.float32)
        # a charge "consumes five time steps" (Sec. VI-A): learners discount the next state by gamma^ticks
        info = {**self._info(self._state), "ticks": self._state.tick - before}
        return self.observe(self._state), reward, terminated, truncated, info

    def _info(self, s: DeliveryState) -> dict[str, Any]:
        return {
            "tick": s.tick,
            "cell": self._cell(s.row, s.col),
            "battery": s.battery,
            "deliveries": s.package,
            "charges": s.charges,
        }

    def render(self) -> str | None:
        if self.render_mode != "ansi" or self._state is None:
            return None
        s = self._state
        grid = [["." for _ in range(self.size)] for _ in range(self.size)]
        grid[self.station[0]][self.station[1]] = "C"
        if s.package < len(self.packages):
            pr, pc = self.packages[s.package]
            grid[pr][pc] = "P"
        grid[s.row][s.col] = "A"
        head = f"tick {s.tick} battery {s.battery} delivered {s.package} charges {s.charges}"
        return "\n".join([head, *("".join(r) for r in grid)])

    # --- the physical limit ---

    def solve_optimal(self, allow_charging: bool = True) -> tuple[int, list[int]]:
        """Exact dynamic programming over (tick, cell, battery, package).

        Returns the maximum number of deliveries any policy can achieve from the initial state and
        one action sequence that achieves it (the tables' "physical limit" row). With
        `allow_charging=False`, actions that end on the station are forbidden.
        """

        # Values are (deliveries, -actions): most deliveries, then the shortest way to them, so the
        # returned sequence has no idle bumps.
        @functools.cache
        def value(tick: int, row: int, col: int, battery: int, package: int) -> tuple[tuple[int, int], int]:
            s = DeliveryState(tick, row, col, battery, package, 0)
            best, best_action = (0, 0), -1
            for a in range(len(MOVES)):
                nxt, (delivered, charged), term, trunc = self.transition(s, a)
                if charged and not allow_charging:
                    continue
                future = (0, 0) if term or trunc else value(nxt.tick, nxt.row, nxt.col, nxt.battery, nxt.package)[0]
                candidate = (delivered + future[0], future[1] - 1)
                if best_action < 0 or candidate > best:
                    best, best_action = candidate, a
            return best, best_action

        s = self.initial_state()
        total = value(s.tick, s.row, s.col, s.battery, s.package)[0][0]
        actions: list[int] = []
        done = False
        while not done:
            a = value(s.tick, s.row, s.col, s.battery, s.package)[1]
            if a < 0:  # no allowed action (only possible with allow_charging=False)
                break
            actions.append(a)
            s, _, term, trunc = self.transition(s, a)
            done = term or trunc
        return total, actions
