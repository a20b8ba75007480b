"""Networks and Adam over a MEMBER axis: P independent MLP Q-networks evaluated in one pass.

A small MLP's update on CPU is bound by op dispatch (~65 aten ops, 0.7 ms for the 4-100-50-4 net at batch
64), not arithmetic: stacking P members' weights as [P, in, out] and using `baddbmm` (CORL's
`VectorizedLinear`) makes a population's update cost about one member's. Each member is initialised
exactly as a single run's `QNetwork` (built under its own seed, then copied in), its slice can be read
out as that network's `state_dict`, and everything per member stays per member: the loss is a sum of
per-member means, gradient clipping uses each member's own norm, and Adam keeps a step count per member
(a member whose scheme holds its policy back, Algorithm 1, takes no step at all).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn

from oprl_cli.learners.networks import BoxScaler, QNetwork


class BatchedQ(nn.Module):
    """P copies of `QNetwork` on a flat Box: a BoxScaler, then Linear+ReLU layers, over [P, N, obs_dim]."""

    def __init__(self, templates: Sequence[QNetwork]):
        super().__init__()
        for net in templates:
            if not isinstance(net.encoder, BoxScaler):
                raise ValueError("population training needs flat vector observations (a Box of one dimension)")
        self.register_buffer("low", torch.stack([t.encoder.low for t in templates])[:, None])
        self.register_buffer("scale", torch.stack([t.encoder.scale for t in templates])[:, None])
        linears = [[m for m in t.head if isinstance(m, nn.Linear)] for t in templates]
        self.weights = nn.ParameterList(
            nn.Parameter(torch.stack([layers[i].weight.detach().t() for layers in linears]).contiguous())
            for i in range(len(linears[0]))
        )
        self.biases = nn.ParameterList(
            nn.Parameter(torch.stack([layers[i].bias.detach()[None] for layers in linears]))
            for i in range(len(linears[0]))
        )
        self.keys = [k for k in templates[0].state_dict() if k.startswith("head.")]

    @property
    def members(self) -> int:
        return self.low.shape[0]

    def forward(self, obs: torch.Tensor, members: slice | None = None) -> torch.Tensor:
        """[P', N, obs_dim] -> [P', N, n_actions] for the members in `members` (default all)."""
        sel = members if members is not None else slice(None)
        h = (obs - self.low[sel]) * self.scale[sel]
        last = len(self.weights) - 1
        for i, (w, b) in enumerate(zip(self.weights, self.biases, strict=True)):
            h = torch.baddbmm(b[sel], h, w[sel])
            if i < last:
                h = torch.relu(h)
        return h

    def member_state(self, m: int) -> dict[str, torch.Tensor]:
        """Member m as a `QNetwork.state_dict()` (what a single run saves as policy.pt)."""
        state = {"encoder.low": self.low[m, 0].clone(), "encoder.scale": self.scale[m, 0].clone()}
        pairs = zip(self.weights, self.biases, strict=True)
        for i, (w, b) in enumerate(pairs):
            wkey, bkey = self.keys[2 * i], self.keys[2 * i + 1]
            state[wkey], state[bkey] = w[m].detach().t().clone(), b[m, 0].detach().clone()
        return state

    @torch.no_grad()
    def load_member_state(self, m: int, state: dict[str, torch.Tensor]) -> None:
        self.low[m, 0], self.scale[m, 0] = state["encoder.low"], state["encoder.scale"]
        for i, (w, b) in enumerate(zip(self.weights, self.biases, strict=True)):
            w[m] = state[self.keys[2 * i]].t()
            b[m, 0] = state[self.keys[2 * i + 1]]

    @torch.no_grad()
    def copy_member_from(self, other: BatchedQ, m: int) -> None:
        for mine, theirs in zip(self.parameters(), other.parameters(), strict=True):
            mine[m] = theirs[m]


def clip_member_grads(params: Sequence[torch.Tensor], max_norm: torch.Tensor) -> None:
    """`clip_grad_norm_` per member: each member's gradients scaled by min(1, max_norm / (its norm + 1e-6))."""
    grads = [p.grad for p in params if p.grad is not None]
    norms = torch.stack([g.pow(2).flatten(1).sum(1) for g in grads]).sum(0).sqrt()
    coef = (max_norm / (norms + 1e-6)).clamp(max=1.0)[:, None, None]
    for g in grads:
        g.mul_(coef)


class MemberAdam:
    """Adam (Kingma & Ba; torch's defaults betas (0.9, 0.999), eps 1e-8) over stacked [P, ...] parameters,
    with a step count and a learning rate per member; members outside `active` are left as they are."""

    def __init__(self, params: Sequence[torch.Tensor], lr: torch.Tensor, betas=(0.9, 0.999), eps: float = 1e-8):
        self.params = list(params)
        self.lr = lr.reshape(-1, 1, 1).float()
        self.b1, self.b2, self.eps = betas[0], betas[1], eps
        self.steps = torch.zeros(len(self.lr), 1, 1)
        self.exp_avg = [torch.zeros_like(p) for p in self.params]
        self.exp_avg_sq = [torch.zeros_like(p) for p in self.params]

    @torch.no_grad()
    def step(self, active: torch.Tensor) -> None:
        a = active.reshape(-1, 1, 1).float()
        self.steps += a
        steps = self.steps.clamp(min=1.0)
        c1 = 1.0 - (1.0 - self.b1) * a  # b1 where active, 1 where not (and the grads there are 0)
        c2 = 1.0 - (1.0 - self.b2) * a
        step_size = self.lr * a / (1.0 - self.b1**steps)
        root_bias2 = (1.0 - self.b2**steps).sqrt()
        for p, m, v in zip(self.params, self.exp_avg, self.exp_avg_sq, strict=True):
            g = p.grad
            m.mul_(c1).add_(g, alpha=1.0 - self.b1)
            v.mul_(c2).addcmul_(g, g, value=1.0 - self.b2)
            p.sub_(step_size * m / (v.sqrt() / root_bias2 + self.eps))

    def zero_grad(self) -> None:
        for p in self.params:
            p.grad = None

    def member_state(self, m: int) -> dict[str, object]:
        return {
            "step": float(self.steps[m]),
            "exp_avg": [t[m].clone() for t in self.exp_avg],
            "exp_avg_sq": [t[m].clone() for t in self.exp_avg_sq],
        }

    def load_member_state(self, m: int, state: dict[str, object]) -> None:
        self.steps[m] = state["step"]
        for t, saved in zip(self.exp_avg, state["exp_avg"], strict=True):
            t[m] = saved
        for t, saved in zip(self.exp_avg_sq, state["exp_avg_sq"], strict=True):
            t[m] = saved
