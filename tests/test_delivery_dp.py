"""envs/delivery_dp.py: the exact optimal policy of a balanced reward on charging & delivery, checked against
the game's own optimum and against every action sequence of a small game."""

import itertools

import numpy as np
import pytest

from envs.delivery import ChargingDeliveryEnv
from envs.delivery_dp import solve_balanced

SMALL = dict(
    size=3, station=(0, 2), start=(0, 0), packages=((2, 2), (1, 0), (2, 0)), capacity=3, charge_amount=3,
    charge_ticks=1, max_ticks=7,
)  # fmt: skip


def constant(w):
    return lambda obs, actions: np.tile(np.asarray(w, dtype=float), (len(obs), 1))


def reads_the_state(obs, actions):
    """A planted reward that depends on the observation and the action: charging pays only at battery <= 1
    and more with each earlier charge, a delivery pays less when the action is "down"."""
    w_c = np.where(obs[:, 1] <= 1, 0.5 + 0.25 * obs[:, 3], 0.0)
    w_d = np.where(actions == 1, 0.6, 1.0)
    return np.stack([w_d, w_c], axis=1)


def discounted(game, actions, weights, gamma, discount_ticks):
    """The balanced return of one action sequence, played in the game itself."""
    s, total, k = game.initial_state(), 0.0, 0
    for a in actions:
        w = weights(game.observe(s)[None], np.array([a]))[0]
        nxt, (delivered, charged), term, trunc = game.transition(s, a)
        total += gamma ** (s.tick if discount_ticks else k) * (w[0] * delivered + w[1] * charged)
        s, k = nxt, k + 1
        if term or trunc:
            return total, True
    return total, False


def best_by_enumeration(game, weights, gamma, discount_ticks):
    best = -np.inf
    for length in range(1, game.max_ticks + 1):
        for actions in itertools.product(range(4), repeat=length):
            total, ended = discounted(game, actions, weights, gamma, discount_ticks)
            if ended:  # a sequence that ends the episode at its last action (shorter ones are prefixes)
                best = max(best, total)
    return best


@pytest.mark.parametrize("discount_ticks", [True, False])
@pytest.mark.parametrize("weights", [constant((1.0, 0.3)), reads_the_state], ids=["constant", "state-dependent"])
def test_the_value_is_the_best_of_every_action_sequence_of_a_small_game(weights, discount_ticks):
    game = ChargingDeliveryEnv(**SMALL)
    solved = solve_balanced(game, weights, 0.9, discount_ticks)
    assert solved.value == pytest.approx(best_by_enumeration(game, weights, 0.9, discount_ticks))
    # its greedy episode, played in the game, earns that value and the counts reported
    total, ended = discounted(game, solved.actions, weights, 0.9, discount_ticks)
    assert ended and total == pytest.approx(solved.value)


def test_undiscounted_main_only_reaches_the_games_optimum_and_charging_only_charges_all_it_can():
    game = ChargingDeliveryEnv()
    main = solve_balanced(game, constant((1.0, 0.0)), 1.0)
    assert main.deliveries == game.solve_optimal()[0] == main.value
    farming = solve_balanced(game, constant((0.0, 1.0)), 1.0)
    assert farming.charges == game.max_charges() == farming.value


def test_bad_gamma_or_weights_are_refused():
    game = ChargingDeliveryEnv(**SMALL)
    with pytest.raises(ValueError, match="gamma"):
        solve_balanced(game, constant((1.0, 0.0)), 1.5)
    with pytest.raises(ValueError, match="finite"):
        solve_balanced(game, constant((np.nan, 0.0)), 0.9)
