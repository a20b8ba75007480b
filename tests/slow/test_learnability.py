"""Learnability on the tiny game (the slow tier): each learner, through the one trainer loop, reaches a
known answer, the DP optimum of the 3x3 game (SB3's test_identity.py in spirit)."""

from conftest import tiny

from oprl_cli.registry import make_env
from oprl_cli.trainer import train


def test_dqn_learns_the_tiny_game_to_its_dp_optimum():
    cfg = tiny(total_steps=6000, gamma=0.9, **{"dqn.exploration_fraction": 0.5})
    optimum, _ = make_env(cfg).unwrapped.solve_optimal()
    assert optimum == 3
    result = train(cfg)
    assert result.evaluation.metrics["eval/deliveries"] == optimum


def test_a2c_learns_the_tiny_game():
    cfg = tiny(
        learner="a2c", n_envs=8, total_steps=40_000, gamma=0.9,
        **{"a2c.n_steps": 5, "a2c.lstm_hidden": 32, "a2c.learning_rate": 2e-3},
    )  # fmt: skip
    result = train(cfg)
    # the DP optimum is 3 deliveries; a uniform random policy makes ~0.3
    assert result.evaluation.metrics["eval/deliveries"] >= 2
