"""The convex reference of eq. (9) (oprl_cli/balance/reference.py) on planted buffers whose optimum is
known by hand, and the WeightUpdate metrics that set the weight net's loss beside it."""

import dataclasses
import math

import numpy as np
import pytest
import torch
from gymnasium import spaces

from oprl_cli.balance import Trajectory
from oprl_cli.balance.oprl import OPRL
from oprl_cli.balance.reference import bt_loss, reference_optimum
from oprl_cli.config import OPRLConfig
from oprl_cli.env_info import EnvInfo


def softplus(x: float) -> float:
    return math.log1p(math.exp(x))


# Three trajectories of rewarding rows (main, aux): A collects main 1; B collects aux 1 only; C collects
# main 1 and aux 1. OP-Pareto orders A > B and C > B (a larger main return) and C > A (main tied, C
# Pareto-dominates). With weights (w_m, w_a) the margins are w_m - w_a, w_m and w_a: the loss falls in w_m
# everywhere (w_m = 1), and in w_a it is softplus(w_a - 1) + softplus(-w_a), smallest at w_a = 1/2.
ROWS = {"A": [(1.0, 0.0)], "B": [(0.0, 1.0)], "C": [(1.0, 0.0), (0.0, 1.0)]}
PAIRS = np.array([[0, 1], [2, 1], [2, 0]])


def planted(bin_of_aux: dict[str, int]):
    rewards = np.array([r for name in "ABC" for r in ROWS[name]])
    offsets = np.array([0, 1, 2, 4])
    bins = np.array([0, bin_of_aux["B"], 0, bin_of_aux["C"]])
    return rewards, offsets, bins


def test_one_bin_the_optimum_is_full_main_weight_and_half_the_auxiliary():
    rewards, offsets, bins = planted({"B": 0, "C": 0})
    ref = reference_optimum(rewards, offsets, bins, 1, PAIRS)
    np.testing.assert_allclose(ref.weights[:, 0], [1.0, 0.5], atol=1e-5)
    assert ref.loss == pytest.approx((2 * softplus(-0.5) + softplus(-1.0)) / 3, abs=1e-9)
    assert ref.accuracy == 1.0


def test_bins_apart_the_auxiliary_weight_goes_to_each_bins_own_optimum():
    """B's aux in bin 0, C's in bin 1: margins w_m - w_a0, w_m + w_a1 - w_a0 and w_a1: w_a0 = 0, w_a1 = 1;
    a bin where main is never rewarded has no weight to learn (nan)."""
    rewards, offsets, bins = planted({"B": 0, "C": 1})
    ref = reference_optimum(rewards, offsets, bins, 2, PAIRS)
    np.testing.assert_allclose(ref.weights[1], [0.0, 1.0], atol=1e-6)
    assert ref.weights[0, 0] == pytest.approx(1.0) and np.isnan(ref.weights[0, 1])
    assert ref.loss == pytest.approx((softplus(-1.0) + softplus(-2.0) + softplus(-1.0)) / 3, abs=1e-9)


def test_a_tie_counts_as_wrong():
    """One pair whose two trajectories collect the same: margin 0 at any weights, loss log 2, accuracy 0."""
    rewards, offsets = np.array([[1.0, 0.0], [1.0, 0.0]]), np.array([0, 1, 2])
    ref = reference_optimum(rewards, offsets, np.zeros(2, np.int64), 1, np.array([[0, 1]]))
    assert ref.loss == pytest.approx(math.log(2)) and ref.accuracy == 0.0


def test_a_step_rewarding_two_objectives_keeps_its_weights_on_one_simplex():
    """A > B: A's one step rewards both objectives (1, 1), B collects nothing. Free weights would take the
    margin to 2; on the step's simplex w_0 + w_1 <= 1 it is 1, so the optimum is softplus(-1). A step
    rewarding one objective elsewhere keeps its own free weight: C's main step (2, 0) against B reaches
    w = 1, margin 2, independently of A's step."""
    rewards = np.array([[1.0, 1.0], [2.0, 0.0]])
    offsets = np.array([0, 1, 1, 2])  # A: row 0; B: no rows; C: row 1
    ref = reference_optimum(rewards, offsets, np.zeros(2, np.int64), 1, np.array([[0, 1], [2, 1]]))
    assert ref.loss == pytest.approx((softplus(-1.0) + softplus(-2.0)) / 2, abs=1e-7)
    assert ref.weights[0, 0] == pytest.approx(1.0, abs=1e-6) and np.isnan(ref.weights[1, 0])
    assert ref.accuracy == 1.0


def test_the_loss_and_its_slope_are_eq_9_with_label_noise():
    margins = np.array([-1.0, 0.0, 2.0])
    for eps in (0.0, 0.1):
        p = (1 - eps) / (1 + np.exp(-margins)) + eps / 2
        loss, slope = bt_loss(margins, eps)
        assert loss == pytest.approx(float(-np.log(p).mean()))
        h = 1e-6
        numeric = [(bt_loss(margins + h * np.eye(3)[k], eps)[0] - loss) / h for k in range(3)]
        np.testing.assert_allclose(slope, numeric, atol=1e-5)


def test_a_weight_update_logs_the_nets_end_loss_beside_the_reference_it_cannot_beat():
    """Every rewarding row at the same (s, a): the net gives one weight vector to all of them, a point of
    the one-bin reference's feasible set, so its end-of-fit loss is at or above the reference's."""
    info = EnvInfo(spaces.Box(0.0, 1.0, (2,), np.float32), spaces.Discrete(2), 2, ("main", "aux"), ())
    torch.manual_seed(0)
    scheme = OPRL(OPRLConfig(capacity=3, retain=1, weight_updates=300), info, np.random.default_rng(0))
    for name in "ABC":
        rewards = np.array(ROWS[name], np.float32)
        scheme.observe_episode(
            Trajectory(np.full((len(rewards), 2), 0.5, np.float32), np.zeros(len(rewards), np.int64), rewards)
        )
    metrics = scheme.update()
    assert metrics["balancer/reference_loss"] == pytest.approx((2 * softplus(-0.5) + softplus(-1.0)) / 3, abs=1e-6)
    assert metrics["balancer/ref_w_aux"] == pytest.approx(0.5, abs=1e-4)
    assert metrics["balancer/loss_end"] >= metrics["balancer/reference_loss"] - 1e-6
    gap = metrics["balancer/loss_end"] - metrics["balancer/reference_loss"]
    assert metrics["balancer/reference_gap"] == pytest.approx(gap)
    assert 0.0 < metrics["balancer/min_rewarded_w"] < 1.0
    # the fit's own time is a part of the WeightUpdate's (what `oprl bench` splits the balancer's cost by)
    assert 0.0 < metrics["perf/balancer_fit_seconds"] <= metrics["perf/balancer_seconds"]


def _planted_two_state_fit(cfg: OPRLConfig, seed: int) -> tuple[OPRL, dict[str, float]]:
    """One WeightUpdate from torch seed `seed` on a planted buffer where main and aux are rewarded in two
    different states (obs 0.2 and 0.8), so the net can meet the one-bin reference."""
    info = EnvInfo(spaces.Box(0.0, 1.0, (2,), np.float32), spaces.Discrete(2), 2, ("main", "aux"), ())
    torch.manual_seed(seed)
    scheme = OPRL(cfg, info, np.random.default_rng(0))
    for name in "ABC":
        rewards = np.array(ROWS[name], np.float32)
        obs = np.where(rewards[:, :1] > 0, 0.2, 0.8).repeat(2, axis=1).astype(np.float32)
        scheme.observe_episode(Trajectory(obs, np.zeros(len(rewards), np.int64), rewards))
    return scheme, scheme.update()


def test_full_batch_lbfgs_reaches_the_reference_or_the_gap_says_it_stalled():
    """`scheme.oprl.optimizer = "lbfgs"` on the planted buffer with main and aux rewarded in two states (the
    softmax no longer ties them, so the net can meet the one-bin reference: w_m -> 1 in the first state,
    w_a = 1/2 in the second, the logit bound 4 capping w_m at 0.9997). From torch seed 1's init it does;
    from seed 0's the first line search saturates the softmax and the fit stalls in its corner (w_a -> 0),
    which the reference gap reports. The fit draws nothing from the scheme's RNG, and the optimiser's state
    survives a checkpoint's state_dict round trip."""
    cfg = OPRLConfig(capacity=3, retain=1, weight_updates=100, optimizer="lbfgs", logit_bound=4.0)
    gaps = {}
    for seed in (0, 1):
        scheme, metrics = _planted_two_state_fit(cfg, seed)
        assert scheme.rng.bit_generator.state == np.random.default_rng(0).bit_generator.state
        assert 1 <= metrics["balancer/fit_steps"] <= 100
        gaps[seed] = metrics["balancer/reference_gap"]
    assert gaps[1] == pytest.approx(0.0, abs=1e-3) and gaps[0] > 0.01, gaps
    again = OPRL(cfg, scheme.info, np.random.default_rng(1))
    again.load_state_dict(scheme.state_dict())
    assert isinstance(again.optimizer, torch.optim.LBFGS)
    assert again.optimizer.state_dict()["state"].keys() == scheme.optimizer.state_dict()["state"].keys()


def test_lbfgs_evaluations_cap_the_fit_and_restarts_finish_a_fit_its_iterations_cut_short():
    """`fit_evaluations` caps the loss evaluations of the step; `fit_restarts` starts L-BFGS again from where
    it stopped: from torch seed 1, 10 iterations leave the fit 1% above the reference, and restarts reach it."""
    base = OPRLConfig(capacity=3, retain=1, weight_updates=10, optimizer="lbfgs", logit_bound=4.0)
    _, capped = _planted_two_state_fit(dataclasses.replace(base, weight_updates=100, fit_evaluations=3), 1)
    assert capped["balancer/fit_evaluations"] == 3
    _, short = _planted_two_state_fit(base, 1)
    _, restarted = _planted_two_state_fit(dataclasses.replace(base, fit_restarts=5), 1)
    assert short["balancer/reference_gap"] > 0.01 > 1e-3 > restarted["balancer/reference_gap"], (short, restarted)
    assert short["balancer/fit_restarts"] == 0 < restarted["balancer/fit_restarts"] <= 5
