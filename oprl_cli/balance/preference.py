"""WeightUpdate (Algorithm 1, lines 9-12): fitting the weight net to OP-Pareto-ordered trajectory pairs
with the Bradley-Terry model of eqs. (8)-(9), and the regularisers that keep its margins bounded.

Unregularised, the fit pushes every ordered pair's learned-return gap up without end: warm-started across
iterations, the net's pre-softmax gaps reached 10-37 on charging & delivery, where the softmax saturates
and the net can no longer move (see `diagnostics.logit_gaps`). The settings, each off by default:
- label noise (Christiano et al. 2017, the paper's source for eqs. (8)-(9), assume 10%): the preference
  is taken as right with probability 1 - eps and a coin flip otherwise, so a pair ordered with a large
  margin stops pulling;
- weight decay (Adam's L2 term) on the net's parameters;
- refit: a freshly initialised net (and optimiser) at each iteration instead of a warm start;
- early stopping: a share of the pairs held out, the fit stopped once their loss stops improving.

The optimiser is a setting too (`optimizer`): Adam on batches of pairs, or full-batch L-BFGS, which on
the committed Doom buffer leaves the saturated corner where Adam stalls above eq. (9)'s convex reference
(`reference.py`, results/doom/buffers/README.md).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import torch
from torch.nn import functional as F

from oprl_cli.config import OPRLConfig

CHECK_EVERY = 20
"""WeightUpdate steps between two held-out evaluations (early stopping)."""
PATIENCE = 2
"""Held-out evaluations without improvement before the fit stops."""


def preference_loss(better: torch.Tensor, worse: torch.Tensor, label_noise: float = 0.0) -> torch.Tensor:
    """Mean of eq. (9), -log P[tau1 > tau2], with P from eq. (8) = sigmoid(R(tau1) - R(tau2)), mixed with
    a uniform response of probability `label_noise`: P_eps = (1 - eps) P + eps / 2."""
    if label_noise == 0:
        return F.softplus(worse - better).mean()  # -log sigmoid(better - worse), stably
    p = (1 - label_noise) * torch.sigmoid(better - worse) + label_noise / 2
    return -torch.log(p).mean()


def fit(
    returns_of: Callable[[np.ndarray], torch.Tensor],
    optimizer: torch.optim.Optimizer,
    pairs: np.ndarray,
    cfg: OPRLConfig,
    rng: np.random.Generator,
) -> dict[str, float]:
    """Up to `cfg.weight_updates` Adam steps on batches of `pairs` ([P, 2], better first); `returns_of(ids)`
    gives the learned returns of trajectories `ids` (differentiable). Returns `balancer/` metrics (`loss`:
    the mean over the steps' batches; eq. (9) at the fit's end is the scheme's, `OPRL.update`)."""
    if isinstance(optimizer, torch.optim.LBFGS):
        return _fit_full_batch(returns_of, optimizer, pairs, cfg)
    held = np.zeros((0, 2), dtype=pairs.dtype)
    if cfg.holdout > 0 and len(pairs) >= 10:
        order = rng.permutation(len(pairs))
        cut = max(1, int(round(cfg.holdout * len(pairs))))
        held, pairs = pairs[order[:cut]], pairs[order[cut:]]
    losses: list[float] = []
    best, stale, steps = float("inf"), 0, 0
    for step in range(cfg.weight_updates):
        batch = pairs[rng.integers(0, len(pairs), size=cfg.pair_batch)]
        loss = _loss(returns_of, batch, cfg.label_noise)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        losses.append(loss.item())
        steps = step + 1
        if len(held) and steps % CHECK_EVERY == 0:
            with torch.no_grad():
                now = _loss(returns_of, held, cfg.label_noise).item()
            best, stale = (now, 0) if now < best - 1e-4 else (best, stale + 1)
            if stale >= PATIENCE:
                break
    metrics = {"balancer/loss": float(np.mean(losses)), "balancer/fit_steps": float(steps)}
    if len(held):
        metrics["balancer/heldout_loss"] = best
    return metrics


def _fit_full_batch(
    returns_of: Callable[[np.ndarray], torch.Tensor], optimizer: torch.optim.LBFGS, pairs: np.ndarray, cfg: OPRLConfig
) -> dict[str, float]:
    """`scheme.oprl.optimizer = "lbfgs"`: eq. (9) on every pair at each evaluation, one L-BFGS step() of at
    most `weight_updates` iterations and `fit_evaluations` evaluations, then up to `fit_restarts` more from
    where it stopped with an empty curvature memory while they lower the loss. No pair is sampled: no RNG
    is drawn."""
    losses: list[float] = []
    params = [p for group in optimizer.param_groups for p in group["params"]]

    def closure() -> torch.Tensor:
        optimizer.zero_grad(set_to_none=True)
        loss = _loss(returns_of, pairs, cfg.label_noise)
        loss.backward()
        for p in params:  # torch's L-BFGS flattens each grad with view(-1): a channels-last one cannot be
            if p.grad is not None and not p.grad.is_contiguous():
                p.grad = p.grad.contiguous()
        losses.append(loss.item())
        return loss

    iterations, restarts, best = 0, 0, float("inf")
    for attempt in range(1 + cfg.fit_restarts):
        if attempt:  # a restart keeps the parameters, not the curvature memory of where the last one stalled
            optimizer.state.clear()
        optimizer.step(closure)  # type: ignore[no-untyped-call]  # (torch leaves LBFGS.step unannotated)
        iterations += optimizer.state[optimizer.param_groups[0]["params"][0]].get("n_iter", 0)
        if not cfg.fit_restarts:
            break
        with torch.no_grad():  # the loss where step() left the parameters (its last evaluation may be a trial)
            end = _loss(returns_of, pairs, cfg.label_noise).item()
        if end >= best - 1e-9:  # this restart found nothing lower: the fit has converged
            break
        best, restarts = end, attempt
    return {
        "balancer/loss": float(np.mean(losses)),
        "balancer/fit_steps": float(iterations),
        "balancer/fit_evaluations": float(len(losses)),
        "balancer/fit_restarts": float(restarts),
    }


def _loss(returns_of: Callable[[np.ndarray], torch.Tensor], batch: np.ndarray, label_noise: float) -> torch.Tensor:
    ids, inverse = np.unique(batch, return_inverse=True)  # NumPy >= 2: `inverse` keeps batch's [n, 2] shape
    ret = returns_of(ids)
    return preference_loss(ret[inverse[:, 0]], ret[inverse[:, 1]], label_noise)
