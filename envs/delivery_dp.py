"""The exact optimal policy of charging & delivery under ANY reward w(s, a) . r(s, a), by dynamic programming.

`ChargingDeliveryEnv.solve_optimal` answers "how many deliveries can any policy make"; this answers "what does
a policy that maximises THIS balanced reward do": the discounted return of eq. (6) with the weights a reward
scheme gives (main-only, fixed weights, eq. (10), OP-RL's weight net or eq. (9)'s convex reference), solved
exactly, so that what a reward asks of the policy is told apart from what a learner (DQN) makes of it.

The game is finite and its clock only runs forward (every action takes 1 or 1 + charge_ticks ticks), so
backward induction over the tick is exact: V_t(s) = max_a [w(s, a) . r(s, a) + gamma^k V_{t+k}(s')], with
k the action's ticks (gamma per action without `discount_ticks`), no future after termination or past
max_ticks (a truncated episode ends there: the game is over, nothing is bootstrapped). A state is (tick,
cell, battery, package, charges): the charges count feeds the observation, so a weight function of the
observation may read it. Transitions come from `DeliveryBatch`'s table of the game's own `transition`.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import numpy as np

from envs.delivery import MOVES, ChargingDeliveryEnv
from envs.delivery_batch import DeliveryBatch

Weights = Callable[[np.ndarray, np.ndarray], np.ndarray]
"""(observations [N, 4] float32, actions [N] int64) -> weights [N, 2] (deliveries, charges)."""


class Solved(NamedTuple):
    """The greedy episode of the exact optimal Q of one reward, from the game's initial state."""

    deliveries: int
    charges: int
    value: float
    """The optimal discounted balanced return of the initial state."""
    actions: list[int]


def solve_balanced(game: ChargingDeliveryEnv, weights: Weights, gamma: float, discount_ticks: bool = True) -> Solved:
    """The exact optimal policy of the reward `weights(obs, a) . r(s, a)` discounted by `gamma` per tick
    (`discount_ticks`, as the learners do) or per action. Ties between actions go to the lowest index."""
    if not 0.0 <= gamma <= 1.0:
        raise ValueError(f"gamma must lie in [0, 1], got {gamma}")
    table = DeliveryBatch(game, 1)
    n_cells, n_battery, n_pk, n_a = table.n_cells, table.n_battery, table.n_packages + 1, len(MOVES)
    n_charges = game.max_charges() + 1
    # [cells, battery, packages, actions] columns of the game's transition (DeliveryBatch.COLUMNS)
    nxt_cell, nxt_battery, nxt_package, delivered, charged, terminated, ticks = (
        table.table[:, i].reshape(n_cells, n_battery, n_pk, n_a) for i in range(7)
    )
    cell, battery, package, charges = np.meshgrid(
        np.arange(n_cells), np.arange(n_battery), np.arange(n_pk), np.arange(n_charges), indexing="ij"
    )
    obs = np.stack([cell, battery, table.package_cell[package], charges], axis=-1).astype(np.float32).reshape(-1, 4)
    w = np.asarray(weights(np.repeat(obs, n_a, axis=0), np.tile(np.arange(n_a), len(obs))), dtype=np.float64)
    if w.shape != (len(obs) * n_a, 2) or not np.isfinite(w).all():
        raise ValueError(f"weights must be finite, one pair per (observation, action); got shape {w.shape}")
    w = w.reshape(n_cells, n_battery, n_pk, n_charges, n_a, 2)
    shape = w.shape[:-1]  # [cells, battery, packages, charges, actions]: every array below

    def full(x: np.ndarray) -> np.ndarray:
        return np.broadcast_to(x[:, :, :, None, :], shape)

    reward = w[..., 0] * full(delivered) + w[..., 1] * full(charged)
    steps = full(ticks)
    discount = gamma ** (steps if discount_ticks else np.ones(shape))
    alive = full(terminated) == 0
    successor = (
        full(nxt_cell),
        full(np.clip(nxt_battery, 0, n_battery - 1)),  # a battery of -1 ends the game: never read as a state
        full(nxt_package),
        np.minimum(charges[..., None] + full(charged), n_charges - 1),
    )
    values = np.zeros((game.max_ticks + int(ticks.max()) + 1, n_cells, n_battery, n_pk, n_charges))

    def q_at(tick: int, where: tuple[int, ...] | tuple[()] = ()) -> np.ndarray:
        """Q at `tick` for every state, or for the one state `where` (cell, battery, package, charges)."""
        t_next = tick + steps[where]
        future = values[(t_next, *(i[where] for i in successor))]
        return reward[where] + np.where(alive[where] & (t_next < game.max_ticks), discount[where] * future, 0.0)

    for tick in reversed(range(game.max_ticks)):
        values[tick] = q_at(tick).max(axis=-1)
    s = game.initial_state()
    start_value = float(values[s.tick, s.row * game.size + s.col, s.battery, s.package, s.charges])
    actions, deliveries, done = [], 0, False
    while not done:
        action = int(np.argmax(q_at(s.tick, (s.row * game.size + s.col, s.battery, s.package, s.charges))))
        actions.append(action)
        s, (got, _), term, trunc = game.transition(s, action)  # the game itself, not the table
        deliveries, done = deliveries + got, term or trunc
    return Solved(deliveries, s.charges, start_value, actions)
