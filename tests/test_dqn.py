"""DQN: hand-computed TD targets (bootstrap on truncation, not termination), determinism; learnability is in
tests/slow/test_learnability.py."""

import numpy as np
import pytest
import torch
from conftest import tiny

from oprl_cli.assemble import build
from oprl_cli.config import TICKING_ENVS
from oprl_cli.registry import make_env
from oprl_cli.trainer import train


def test_td_target_bootstraps_on_truncation_but_not_termination():
    cfg = tiny(gamma=0.5)
    _, scheme, dqn = build(cfg)
    obs = np.array([[0.0, 30, 8, 0], [0.0, 30, 8, 0]], np.float32)
    next_obs = np.array([[1.0, 29, 8, 0], [1.0, 29, 8, 0]], np.float32)
    rewards, ones = np.array([[1.0, 0.0], [1.0, 0.0]], np.float32), np.ones(2, np.float32)
    dqn.replay.add(
        np.array([0]), obs[None], np.array([[3, 3]]), rewards[None], next_obs[None], np.array([[0.0, 1.0]]), ones[None]
    )
    with torch.no_grad():
        next_max = dqn.target(torch.from_numpy(next_obs)[None]).max(-1).values[0]
        q = dqn.q(torch.from_numpy(obs)[None])[0, :, 3]
    expected = torch.nn.functional.smooth_l1_loss(q, torch.tensor([1.0 + 0.5 * next_max[0].item(), 1.0]))
    metrics = dqn.update({0: np.array([0, 1])}, [scheme])[0]
    assert abs(metrics["train/loss"] - expected.item()) < 1e-6


def test_a_step_that_took_six_ticks_discounts_the_next_state_by_gamma_to_the_sixth():
    """A charge takes 1 + charge_ticks = 6 time steps (Sec. VI-A): its TD target is r + gamma^6 max Q(s')."""
    cfg = tiny(gamma=0.5, **{"dqn.learning_rate": 1e-12})  # a negligible step: the target net stays put
    env = make_env(cfg)
    env.reset(seed=0)
    *_, info = env.step(3)  # right: onto (0, 1), an ordinary step
    assert info["ticks"] == 1
    *_, info = env.step(3)  # onto the station (0, 2): a charge
    assert info["ticks"] == 1 + cfg.delivery.charge_ticks == 6 and "delivery" in TICKING_ENVS
    _, scheme, dqn = build(cfg)
    obs, next_obs = np.array([[1.0, 28, 8, 0]], np.float32), np.array([[2.0, 30, 8, 1]], np.float32)
    with torch.no_grad():
        next_max = dqn.target(torch.from_numpy(next_obs)[None]).max(-1).values.item()
        q = dqn.q(torch.from_numpy(obs)[None])[0, 0, 3].item()
    for row, ticks in enumerate((1.0, 6.0)):
        dqn.replay.add(
            np.array([0]),
            obs[None],
            np.array([[3]]),
            np.array([[[0.0, 1.0]]]),
            next_obs[None],
            np.zeros((1, 1)),
            np.array([[ticks]]),
        )
        expected = torch.nn.functional.smooth_l1_loss(torch.tensor([q]), torch.tensor([0.5**ticks * next_max]))
        loss = dqn.update({0: np.array([row])}, [scheme])[0]["train/loss"]
        assert loss == pytest.approx(expected.item(), abs=1e-6)


def test_epsilon_decays_linearly_to_a_positive_floor():
    cfg = tiny(total_steps=1000)
    _, _, dqn = build(cfg)
    assert dqn.epsilon(0, 0) == 1.0
    assert dqn.epsilon(0, 150) == pytest.approx(1.0 - 0.5 * 0.95)  # half-way through 0.3 * 1000 steps
    assert dqn.epsilon(0, 10**9) == pytest.approx(cfg.dqn.exploration_final_eps) and cfg.dqn.exploration_final_eps > 0


def test_same_seed_same_result():
    a, b = train(tiny(seed=3, total_steps=1200)), train(tiny(seed=3, total_steps=1200))  # 900 updates each
    assert a.evaluation.trace.equals(b.evaluation.trace)
    for (ka, va), (kb, vb) in zip(a.learner.q.state_dict().items(), b.learner.q.state_dict().items(), strict=True):
        assert ka == kb and torch.equal(va, vb)
    c = train(tiny(seed=4, total_steps=1200))
    assert not all(
        torch.equal(x, y)
        for x, y in zip(a.learner.q.state_dict().values(), c.learner.q.state_dict().values(), strict=True)
    )
    assert np.isfinite(a.evaluation.metrics["eval/balanced_return"])


def test_policy_start_holds_every_update_back_until_that_env_step():
    """`policy_start` (issue 35's control for OP-RL's late start): no update before it, then the learner's
    own schedule: the Q-net of a run held back for its whole budget is its initial net."""
    initial = build(tiny(seed=3, total_steps=1200))[2].q.state_dict()
    held = train(tiny(seed=3, total_steps=1200, policy_start=1200)).learner.q.state_dict()
    assert all(torch.equal(initial[k], v) for k, v in held.items())
    late = train(tiny(seed=3, total_steps=1200, policy_start=600)).learner.q.state_dict()
    assert not all(torch.equal(initial[k], v) for k, v in late.items())  # it learns once the start is past
