"""Charging & delivery: hand-computed transitions, the Gymnasium checker, and the DP solver."""

import itertools

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import envs  # noqa: F401
from envs.delivery import PAPER_PACKAGES, ChargingDeliveryEnv, DeliveryState

UP, DOWN, LEFT, RIGHT = range(4)


def run(env, actions):
    env.reset(seed=0)
    out = []
    for a in actions:
        out.append(env.step(a))
    return out


def test_registered_and_mo_gymnasium_conventions():
    env = gym.make("oprl/ChargingDelivery-v0", disable_env_checker=True)
    base = env.unwrapped
    assert base.reward_dim == 2 and base.reward_space.shape == (2,)
    assert base.objective_names == ("deliveries", "charges")
    obs, info = env.reset(seed=0)
    assert obs.dtype == np.float32 and obs.tolist() == [0, 20, 9, 0]  # cell 0, full, package (1,4)=9
    assert info == {"tick": 0, "cell": 0, "battery": 20, "deliveries": 0, "charges": 0}


@pytest.mark.filterwarnings("ignore:.*reward returned by `step\\(\\)` must be a float")
def test_gymnasium_env_checker_passes():
    # the checker warns about the vector reward, which is the MO-Gymnasium convention
    check_env(ChargingDeliveryEnv(), skip_render_check=True)


def test_move_costs_one_battery_and_one_tick_and_border_bump_stays():
    env = ChargingDeliveryEnv()
    ((obs, r, term, trunc, info),) = run(env, [UP])  # bump the top border at (0, 0)
    assert obs.tolist() == [0, 19, 9, 0] and r.tolist() == [0, 0] and not term and not trunc
    assert info["tick"] == 1
    obs, *_ = run(env, [DOWN])[0]
    assert obs[0] == 5  # (1, 0)


def test_charging_caps_battery_and_takes_five_extra_ticks():
    env = ChargingDeliveryEnv()
    steps = run(env, [RIGHT] * 4)  # (0,0) -> (0,4), the station
    obs, r, term, trunc, info = steps[-1]
    assert r.tolist() == [0.0, 1.0]
    assert info["battery"] == 20  # 16 - 1 + 20 capped at 20
    assert info["tick"] == 4 + 5 and info["charges"] == 1 and obs[3] == 1
    # bumping the border while on the station charges again
    obs, r, *_, info = env.step(UP)
    assert r.tolist() == [0.0, 1.0] and info["tick"] == 15 and info["charges"] == 2


def test_delivery_reward_and_package_order():
    env = ChargingDeliveryEnv(station=(4, 4), packages=((0, 1), (0, 0), (1, 0)))
    steps = run(env, [RIGHT, LEFT, DOWN])
    rewards = [s[1].tolist() for s in steps]
    assert rewards == [[1, 0], [1, 0], [1, 0]]
    assert [s[0][2] for s in steps[:2]] == [0, 5]  # next package cell shown after each delivery
    assert steps[-1][2] is True  # last package terminates
    assert steps[-1][0][2] == -1


def test_paper_package_order_is_the_default():
    assert ChargingDeliveryEnv().packages == PAPER_PACKAGES


def test_death_at_zero_battery_off_station():
    env = ChargingDeliveryEnv(station=(1, 1))
    steps = run(env, [UP] * 20)
    assert all(not s[2] for s in steps[:19])
    obs, r, term, trunc, info = steps[-1]
    assert term and not trunc and info["battery"] == 0


def test_truncation_at_100_ticks_and_a_late_charge_completes():
    env = ChargingDeliveryEnv()
    env.reset(seed=0)
    s = DeliveryState(tick=97, row=0, col=3, battery=5, package=0, charges=0)
    nxt, (delivered, charged), term, trunc = env.transition(s, RIGHT)
    assert charged == 1 and nxt.tick == 103 and nxt.battery == 20 and trunc and not term
    s = DeliveryState(tick=99, row=2, col=2, battery=5, package=0, charges=0)
    assert env.transition(s, LEFT)[3] is True


def test_same_seed_same_episode():
    rng = np.random.default_rng(0)
    actions = rng.integers(0, 4, size=60)
    a, b = ChargingDeliveryEnv(), ChargingDeliveryEnv()
    ra, rb = run(a, actions), run(b, actions)
    for x, y in zip(ra, rb, strict=True):
        assert np.array_equal(x[0], y[0]) and np.array_equal(x[1], y[1]) and x[2:4] == y[2:4]


def test_bad_constructor_settings_are_refused():
    with pytest.raises(ValueError, match="grid"):
        ChargingDeliveryEnv(station=(5, 5))
    with pytest.raises(ValueError, match="station"):
        ChargingDeliveryEnv(packages=((0, 4),))


def brute_force(env: ChargingDeliveryEnv, allow_charging: bool = True) -> int:
    best = 0
    for seq in itertools.product(range(4), repeat=env.max_ticks):
        s, total = env.initial_state(), 0
        for a in seq:
            s, (d, c), term, trunc = env.transition(s, a)
            if c and not allow_charging:
                break
            total += d
            if term or trunc:
                break
        best = max(best, total)
    return best


@pytest.mark.parametrize("allow_charging", [True, False])
def test_dp_matches_brute_force_on_a_reduced_horizon(allow_charging):
    env = ChargingDeliveryEnv(
        size=3,
        station=(0, 2),
        packages=((1, 2), (2, 0), (0, 1), (2, 2)),
        capacity=4,
        charge_amount=4,
        charge_ticks=1,
        max_ticks=8,
    )
    best, actions = env.solve_optimal(allow_charging=allow_charging)
    assert best == brute_force(env, allow_charging)
    # the returned sequence achieves it
    s, total = env.initial_state(), 0
    for a in actions:
        s, (d, c), term, trunc = env.transition(s, a)
        assert allow_charging or not c
        total += d
    assert total == best


def test_dp_optimum_of_the_paper_game():
    env = ChargingDeliveryEnv()
    assert env.solve_optimal()[0] == 12
    assert env.solve_optimal(allow_charging=False)[0] == 4


@pytest.mark.parametrize("settings", [{}, {"size": 3, "station": (0, 2), "packages": ((2, 2), (1, 0)), "capacity": 4,
                                       "charge_amount": 3, "charge_ticks": 2, "max_ticks": 30}])  # fmt: skip
def test_the_array_game_steps_as_the_game_through_many_episodes(settings):
    """envs/delivery_batch.py (a population's envs) against ChargingDeliveryEnv with the same-step
    autoreset, copy by copy, step by step: observations (the next and the true final), rewards, ends and
    ticks, and the states a checkpoint reads back."""
    from envs.delivery_batch import DeliveryBatch

    copies, rng = 6, np.random.default_rng(0)
    games = [ChargingDeliveryEnv(**settings) for _ in range(copies)]
    batch = DeliveryBatch(games[0], copies)
    obs = np.stack([g.reset()[0] for g in games])
    assert np.array_equal(batch.observe(), obs)
    episodes = 0
    for _ in range(1500):
        actions = rng.integers(0, 4, size=copies)
        step = batch.step(actions)
        for c, game in enumerate(games):
            o, r, term, trunc, info = game.step(int(actions[c]))
            assert np.array_equal(step.final_obs[c], o) and np.array_equal(step.rewards[c], r)
            assert (step.terminated[c], step.truncated[c], step.ticks[c]) == (term, trunc, info["ticks"])
            if term or trunc:
                o, _ = game.reset()
                episodes += 1
            assert np.array_equal(step.obs[c], o)
        assert batch.states(range(copies)) == [g._state for g in games]
    assert episodes > 50 and step.obs.dtype == np.float32 and step.rewards.dtype == np.float32
    # a checkpoint's states, written back into a fresh batch, continue the same episodes
    other = DeliveryBatch(games[0], copies)
    other.set_states(range(copies), batch.states(range(copies)))
    actions = rng.integers(0, 4, size=copies)
    for a, b in zip(batch.step(actions), other.step(actions), strict=True):
        assert np.array_equal(a, b)
