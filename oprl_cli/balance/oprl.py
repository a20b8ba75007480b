"""OP-RL's learned balancer (Sec. IV-C, V; Algorithm 1).

One iteration, driven by the trainer:
  1. the learner's exploring policy samples full trajectories into the buffer until it holds M
     (the first iteration samples M, later ones M - K; Algorithm 1 line 8);
  2. WeightUpdate: `weight_updates` steps of the Bradley-Terry cross-entropy (eqs. (8)-(9)) on
     batches of pairs that OP-Pareto orders strictly (lines 9-12);
  3. retain the top K trajectories (line 7 of the next iteration).
PolicyUpdate (lines 13-16) is the learner's own update schedule: every learner step scalarises
its batch with the CURRENT W, so the policy always optimises the latest balanced reward (eq. (6)).
With `policy_waits` (the default) the policy does not learn before the first WeightUpdate.
The fit itself is `preference.fit`; what each iteration did is logged by `diagnostics`, with the convex
reference of eq. (9) on the same pairs (`reference.py`): how far the fit is from eq. (9)'s optimum.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np
import torch
from gymnasium import spaces

from oprl_cli import obs as obs_util
from oprl_cli.balance import diagnostics
from oprl_cli.balance.base import RewardScheme, Trajectory
from oprl_cli.balance.buffer import Packed, TrajectoryBuffer
from oprl_cli.balance.diagnostics import BINS
from oprl_cli.balance.op_pareto import by_absolute_clause
from oprl_cli.balance.preference import fit, preference_loss
from oprl_cli.balance.reference import Reference, reference_optimum
from oprl_cli.balance.weight_net import WeightNet
from oprl_cli.config import OPRLConfig
from oprl_cli.env_info import EnvInfo


class OPRL(RewardScheme):
    def __init__(self, cfg: OPRLConfig, info: EnvInfo, rng: np.random.Generator):
        self.cfg = cfg
        self.info = info
        self.reward_dim = info.reward_dim
        self.rng = rng
        self.feature = diagnostics.state_feature(info.state_feature, info.feature_names, info.observation_space)
        self.net = self._new_net()
        self.optimizer = self._new_optimizer()
        self.buffer = TrajectoryBuffer(cfg.capacity)
        self.pending: list[Trajectory] = []  # episodes that ended after the buffer filled
        self.iteration = 0

    def _new_net(self) -> WeightNet:
        info, cfg = self.info, self.cfg
        assert isinstance(info.action_space, spaces.Discrete)  # registry.check_config refuses other actions
        return WeightNet(
            info.observation_space,
            int(info.action_space.n),
            info.reward_dim,
            cfg.hidden,
            initial_main_weight=cfg.initial_main_weight or None,
            cnn=cfg.cnn,
            logit_bound=cfg.logit_bound,
        )

    def _new_optimizer(self) -> torch.optim.Optimizer:
        if self.cfg.optimizer == "lbfgs":  # full batch: one step() runs the whole fit (preference.fit)
            return torch.optim.LBFGS(
                self.net.parameters(),
                lr=1.0,
                max_iter=self.cfg.weight_updates,
                max_eval=self.cfg.fit_evaluations or None,  # None: torch's 1.25 x max_iter
                history_size=20,
                tolerance_grad=1e-9,
                tolerance_change=1e-12,
                line_search_fn="strong_wolfe",
            )
        return torch.optim.Adam(
            self.net.parameters(), lr=self.cfg.learning_rate, weight_decay=self.cfg.weight_decay, fused=True
        )

    def modules(self) -> list[torch.nn.Module]:
        return [self.net]  # a refit loads a fresh init into this module: its layout stays

    def weights(self, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        weights: torch.Tensor = self.net(obs, actions)
        return weights

    def policy_may_learn(self) -> bool:
        return self.iteration > 0 or not self.cfg.policy_waits

    def observe_episode(self, trajectory: Trajectory) -> None:
        if self.buffer.full:
            self.pending.append(trajectory)
        else:
            self.buffer.add(trajectory)

    def ready(self) -> bool:
        return self.buffer.full

    def learned_returns(self, packed: Packed, ids: np.ndarray) -> torch.Tensor:
        """sum_t sum_i w_i(s_t, a_t) r_i(s_t, a_t) for the trajectories `ids` (the exponent of eq. (8))."""
        starts, ends = packed.offsets[ids], packed.offsets[ids + 1]
        counts = ends - starts
        seg = np.repeat(np.arange(len(ids)), counts)
        rows = np.repeat(starts - np.concatenate([[0], np.cumsum(counts)[:-1]]), counts) + np.arange(counts.sum())
        rows_t = torch.from_numpy(rows)
        per_step = (self.net(obs_util.index(packed.obs, rows_t), packed.actions[rows_t]) * packed.rewards[rows_t]).sum(
            -1
        )
        return torch.zeros(len(ids)).index_add(0, torch.from_numpy(seg), per_step)

    def update(self) -> dict[str, float]:
        t0 = time.perf_counter()
        pairs = self.buffer.ordered_pairs()
        packed = self.buffer.pack()
        returns = self.buffer.return_matrix()
        if self.cfg.refit and self.iteration > 0:  # a fresh init in the same module (the trainer holds it)
            self.net.load_state_dict(self._new_net().state_dict())
            self.optimizer = self._new_optimizer()
        metrics: dict[str, float] = {}
        fitted = self.fitted_pairs(returns, pairs)
        t_fit = time.perf_counter()
        if len(fitted):  # no strictly ordered pair, no loss (rather than a NaN that would read as divergence)
            metrics.update(
                fit(lambda ids: self.learned_returns(packed, ids), self.optimizer, fitted, self.cfg, self.rng)
            )
        metrics["perf/balancer_fit_seconds"] = time.perf_counter() - t_fit  # eq. (9)'s fit alone, no diagnostics
        with torch.no_grad():  # the fitted net's returns: its end-of-fit loss and its pair accuracy read them
            learned = self.learned_returns(packed, np.arange(len(self.buffer)))
        if len(fitted):
            end = preference_loss(learned[fitted[:, 0]], learned[fitted[:, 1]], self.cfg.label_noise).item()
            metrics["balancer/loss_end"] = end  # eq. (9) on the fitted pairs at the END of the fit
            metrics.update(self._reference(packed, fitted, end))
        n = len(returns)
        metrics.update(
            {
                "balancer/iteration": float(self.iteration),
                "balancer/pair_accuracy": pair_accuracy(learned.numpy(), pairs),
                "balancer/ordered_pair_share": len(pairs) / max(n * (n - 1) / 2, 1),
                "balancer/buffer_best_main": float(returns[:, 0].max()),
                "balancer/buffer_mean_main": float(returns[:, 0].mean()),
                **diagnostics.pair_clauses(returns, pairs),
                **self._weight_diagnostics(packed, returns, pairs),
            }
        )
        self.buffer.retain(self.cfg.retain)
        while self.pending and not self.buffer.full:
            self.buffer.add(self.pending.pop(0))
        self.iteration += 1
        metrics["perf/balancer_seconds"] = time.perf_counter() - t0
        return metrics

    def _reference(self, packed: Packed, fitted: np.ndarray, net_loss: float) -> dict[str, float]:
        """The convex reference of eq. (9) on the fitted pairs (`reference.py`), beside the net's loss."""
        ref = self.reference(packed, fitted)
        if ref is None:  # no ordered pair: no reference
            return {}
        return diagnostics.reference_metrics(ref, net_loss, self.feature, self.info.objective_names)

    def reference(self, packed: Packed, fitted: np.ndarray) -> Reference | None:
        """eq. (9)'s minimum over weights constant per (objective, bin of the state feature) on `fitted`."""
        rewards = packed.rewards.numpy()
        if self.feature is None:
            bins, n_bins = np.zeros(len(rewards), np.int64), 1
        else:
            bins, n_bins = diagnostics.state_bins(diagnostics.feature_values(packed, self.feature), self.feature), BINS
        return reference_optimum(rewards, packed.offsets, bins, n_bins, fitted, self.cfg.label_noise)

    def fitted_pairs(self, returns: np.ndarray, pairs: np.ndarray) -> np.ndarray:
        """The ordered pairs WeightUpdate fits: all of them, or one clause's (`clauses`). The diagnostics
        and `pair_accuracy` always read all of them."""
        if self.cfg.clauses == "op-pareto":
            return pairs
        absolute = by_absolute_clause(returns, pairs)
        fitted: np.ndarray = pairs[absolute if self.cfg.clauses == "absolute" else ~absolute]
        return fitted

    def _weight_diagnostics(self, packed: Packed, returns: np.ndarray, pairs: np.ndarray) -> dict[str, float]:
        """Logit gaps and, per state bin, the weights at the buffer's rewarding steps and each clause's
        contrasts (`diagnostics`)."""
        if not len(packed.actions):
            return {}
        with torch.no_grad():
            logits = self.net.logits(packed.obs, packed.actions)
        return diagnostics.of_fit(logits, packed, returns, pairs, self.feature, self.info.objective_names)

    def state_dict(self) -> dict[str, Any]:
        return {
            "net": self.net.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "buffer": self.buffer.state_dict(),
            "pending": self.pending,
            "iteration": self.iteration,
            "rng": self.rng.bit_generator.state,
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.net.load_state_dict(state["net"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.buffer.load_state_dict(state["buffer"])
        self.pending, self.iteration = state["pending"], state["iteration"]
        self.rng.bit_generator.state = state["rng"]


def pair_accuracy(learned: np.ndarray, pairs: np.ndarray) -> float:
    """Share of strictly ordered buffer pairs whose order the learned returns reproduce (strictly: a tie,
    equal learned returns, counts as wrong)."""
    if not len(pairs):
        return float("nan")
    return float(np.mean(learned[pairs[:, 0]] > learned[pairs[:, 1]]))
