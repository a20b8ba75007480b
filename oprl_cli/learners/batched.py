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

import warnings
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any, TypeGuard, cast

import torch
from torch import nn

from oprl_cli.learners.networks import BoxScaler, QNetwork

if TYPE_CHECKING:
    from oprl_cli.balance.weight_net import WeightNet


# BatchedQ's layer leaves are strided views (a member's row of `flat`), so their view gradients cannot
# obey autograd's layout contract; the in-place accumulation into them is what we want (checked
# bit for bit against slicing `flat` in the graph by tests/test_population.py).
warnings.filterwarnings(
    "ignore", message="grad and param do not obey the gradient layout contract", module="torch.autograd"
)


def stacked_mlp(h: torch.Tensor, layers: Sequence[tuple[torch.Tensor, torch.Tensor]]) -> torch.Tensor:
    """G stacked MLPs on h [G, N, in]: `baddbmm` per (weight [G, in, out], bias [G, 1, out]) layer, ReLU
    between layers, none after the last."""
    for i, (w, b) in enumerate(layers):
        h = torch.baddbmm(b, h, w)
        if i < len(layers) - 1:
            h = torch.relu(h)
    return h


class BatchedQ(nn.Module):
    """P copies of `QNetwork` on a flat Box: a BoxScaler, then Linear+ReLU layers, over [P, N, obs_dim].

    All of a member's weights live in one row of ONE parameter `flat` [P, n_params] (layer weights as
    [in, out] blocks, then biases), so Adam and gradient clipping are a handful of operations on one
    tensor whatever the depth; the layers are views of it.

    Gradients: the layers autograd sees are leaf VIEWS of `flat`'s storage whose `.grad` are views of
    `flat.grad` (one preallocated buffer, zeroed in place by `zero_grad`), so the backward pass writes each
    layer's gradient straight into its block. Slicing `flat` inside the graph instead made autograd
    build a zero [P, n_params] tensor per layer and sum them (SliceBackward: 1.4 of 12 ms an update
    at P = 21, measured with torch.profiler). So never deepcopy, `.to()` or torch.save the module itself:
    a copy would not share the storage; checkpoints go through `member_state` / `load_member_state`."""

    low: torch.Tensor
    scale: torch.Tensor

    def __init__(self, templates: Sequence[QNetwork]):
        super().__init__()
        scalers: list[BoxScaler] = []
        for net in templates:
            if not isinstance(net.encoder, BoxScaler):
                raise ValueError("population training needs flat vector observations (a Box of one dimension)")
            scalers.append(net.encoder)
        self.register_buffer("low", torch.stack([s.low for s in scalers])[:, None])
        self.register_buffer("scale", torch.stack([s.scale for s in scalers])[:, None])
        linears = [[m for m in t.head if isinstance(m, nn.Linear)] for t in templates]
        self.shapes = [(lin.in_features, lin.out_features) for lin in linears[0]]
        rows = []
        for layers in linears:
            parts = [lin.weight.detach().t().reshape(-1) for lin in layers] + [lin.bias.detach() for lin in layers]
            rows.append(torch.cat(parts))
        self.flat = nn.Parameter(torch.stack(rows))
        self.flat.grad = torch.zeros_like(self.flat)
        self.keys = [k for k in templates[0].state_dict() if k.startswith("head.")]
        self.leaves = self.layers(self.flat.detach())  # share flat's storage (and its version counter)
        for (w, b), (gw, gb) in zip(self.leaves, self.layers(self.flat.grad), strict=True):
            w.requires_grad_(True).grad, b.requires_grad_(True).grad = gw, gb

    def zero_grad(self, set_to_none: bool = False) -> None:
        """Zero `flat.grad` in place (the layers' gradients are views of it; never set to None)."""
        assert self.flat.grad is not None
        self.flat.grad.zero_()

    def layers(self, flat: torch.Tensor) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """(weight [P', in, out], bias [P', 1, out]) views of `flat` [P', n_params], layer by layer."""
        out, offset, weights = [], 0, []
        for n_in, n_out in self.shapes:
            weights.append(flat[:, offset : offset + n_in * n_out].view(-1, n_in, n_out))
            offset += n_in * n_out
        for w, (_, n_out) in zip(weights, self.shapes, strict=True):
            out.append((w, flat[:, offset : offset + n_out].view(-1, 1, n_out)))
            offset += n_out
        return out

    def forward(self, obs: torch.Tensor, members: slice | None = None) -> torch.Tensor:
        """[P', N, obs_dim] -> [P', N, n_actions] for the members in `members` (default all)."""
        grad = self.flat.requires_grad and torch.is_grad_enabled()
        layers = self.leaves if grad else self.layers(self.flat.detach())
        if members is None:
            return stacked_mlp((obs - self.low) * self.scale, layers)
        layers = [(w[members], b[members]) for w, b in layers]
        return stacked_mlp((obs - self.low[members]) * self.scale[members], layers)

    def member_state(self, m: int) -> dict[str, torch.Tensor]:
        """Member m as a `QNetwork.state_dict()` (what a single run saves as policy.pt)."""
        state = {"encoder.low": self.low[m, 0].clone(), "encoder.scale": self.scale[m, 0].clone()}
        for i, (w, b) in enumerate(self.layers(self.flat.detach()[m : m + 1])):
            state[self.keys[2 * i]], state[self.keys[2 * i + 1]] = w[0].t().clone(), b[0, 0].clone()
        return state

    @torch.no_grad()
    def load_member_state(self, m: int, state: dict[str, torch.Tensor]) -> None:
        self.low[m, 0], self.scale[m, 0] = state["encoder.low"], state["encoder.scale"]
        for i, (w, b) in enumerate(self.layers(self.flat[m : m + 1])):
            w[0] = state[self.keys[2 * i]].t()
            b[0, 0] = state[self.keys[2 * i + 1]]

    @torch.no_grad()
    def copy_member_from(self, other: BatchedQ, m: int) -> None:
        self.flat[m] = other.flat[m]


def stackable_weight_net(module: object) -> TypeGuard[WeightNet]:
    """A weight net whose members can be evaluated stacked: a BoxScaler encoder, an MLP head."""
    head = getattr(module, "head", None)
    return isinstance(getattr(module, "encoder", None), BoxScaler) and isinstance(head, nn.Sequential)


class StackedWeightNets:
    """softmax(W_g(s, a)) of G weight nets (balance/weight_net.py) in about the operations of one net.
    Their parameters are stacked once and again only after one of them changed (a WeightUpdate): the
    key is the in-place version counter of every parameter."""

    def __init__(self) -> None:
        self.key: tuple[int, ...] | None = None
        self.stacked: tuple[torch.Tensor, torch.Tensor, list[tuple[torch.Tensor, torch.Tensor]]] | None = None

    @torch.no_grad()
    def __call__(self, nets: Sequence[WeightNet], obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """Net g on row g of obs [G, B, d] and actions [G, B]: weights [G, B, reward_dim]."""
        key = tuple(x for n in nets for p in n.parameters() for x in (id(p), p._version))
        if key != self.key or self.stacked is None:
            linears = [[m for m in n.head if isinstance(m, nn.Linear)] for n in nets]
            layers = [
                (
                    torch.stack([ls[i].weight for ls in linears]).transpose(1, 2).contiguous(),
                    torch.stack([ls[i].bias for ls in linears])[:, None],
                )
                for i in range(len(linears[0]))
            ]
            scalers = [cast(BoxScaler, n.encoder) for n in nets]  # stackable_weight_net checked each
            low = torch.stack([s.low for s in scalers])[:, None]
            scale = torch.stack([s.scale for s in scalers])[:, None]
            self.key, self.stacked = key, (low, scale, layers)
        low, scale, layers = self.stacked
        onehot = torch.nn.functional.one_hot(actions.long(), nets[0].n_actions).float()
        return torch.softmax(stacked_mlp(torch.cat([(obs - low) * scale, onehot], dim=-1), layers), dim=-1)


def clip_member_grads(params: Sequence[torch.Tensor], max_norm: torch.Tensor) -> None:
    """`clip_grad_norm_` per member: each member's gradients scaled by min(1, max_norm / (its norm + 1e-6))."""
    grads = [p.grad for p in params if p.grad is not None]
    norms = torch.stack([g.pow(2).flatten(1).sum(1) for g in grads]).sum(0).sqrt()
    coef = (max_norm / (norms + 1e-6)).clamp(max=1.0)
    for g in grads:
        g.mul_(coef.view(-1, *([1] * (g.dim() - 1))))


class MemberAdam:
    """Adam (Kingma & Ba; torch's defaults betas (0.9, 0.999), eps 1e-8) over stacked [P, ...] parameters,
    with a step count and a learning rate per member; members outside `active` are left as they are.

    The step is torch's own fused CPU Adam kernel (what `torch.optim.Adam(fused=True)` calls) on each
    active member's rows, one call per learning rate: 0.17 ms for 45 members of the delivery Q-network,
    where the same update as ten whole-tensor operations took 2.2 ms (measured, one thread).
    tests/test_population.py checks it against `torch.optim.Adam` member by member."""

    def __init__(
        self,
        params: Sequence[torch.Tensor],
        lr: torch.Tensor,
        betas: tuple[float, float] = (0.9, 0.999),
        eps: float = 1e-8,
    ):
        self.params = list(params)
        self.lr = lr.reshape(-1).float()
        self._lr_of = self.lr.tolist()
        self.b1, self.b2, self.eps = betas[0], betas[1], eps
        self.steps = torch.zeros(len(self.lr), 1)
        self.exp_avg = [torch.zeros_like(p) for p in self.params]
        self.exp_avg_sq = [torch.zeros_like(p) for p in self.params]
        members = range(len(self.lr))
        # each member's rows, once: the kernel updates these views in place
        self._rows = [[(p[m], m1[m], v[m]) for p, m1, v in zip(self.params, self.exp_avg, self.exp_avg_sq, strict=True)]
                      for m in members]  # fmt: skip
        self._step_of = [self.steps[m, 0] for m in members]
        self._grad_key: tuple[int, ...] | None = None
        self._grad_row_cache: list[list[torch.Tensor]] = []

    @torch.no_grad()
    def step(self, active: torch.Tensor) -> None:
        by_lr: dict[float, list[int]] = {}
        for m in active.nonzero().flatten().tolist():
            by_lr.setdefault(self._lr_of[m], []).append(m)
        grad_rows = self._grad_rows()
        for lr, members in by_lr.items():
            torch._foreach_add_([self._step_of[m] for m in members], 1.0)
            rows = [row for m in members for row in self._rows[m]]
            grads = [g for m in members for g in grad_rows[m]]
            torch._fused_adam_(
                [r[0] for r in rows], grads, [r[1] for r in rows], [r[2] for r in rows], [],
                [self._step_of[m] for m in members for _ in self.params],
                amsgrad=False, lr=lr, beta1=self.b1, beta2=self.b2, weight_decay=0.0, eps=self.eps, maximize=False,
            )  # fmt: skip

    def _grad_rows(self) -> list[list[torch.Tensor]]:
        """Each member's rows of the gradients (made again only when a parameter's `.grad` is a new tensor:
        BatchedQ keeps one buffer)."""
        grads = [p.grad for p in self.params]
        if any(g is None for g in grads):
            raise RuntimeError("MemberAdam.step before a backward pass: a parameter has no gradient")
        key = tuple(id(g) for g in grads)
        if self._grad_key != key:
            self._grad_key = key
            self._grad_row_cache = [[g[m] for g in grads if g is not None] for m in range(len(self._lr_of))]
        return self._grad_row_cache

    def zero_grad(self) -> None:
        for p in self.params:
            if p.grad is not None:
                p.grad.zero_()  # in place: BatchedQ's layer gradients are views of it

    def member_state(self, m: int) -> dict[str, Any]:
        return {
            "step": float(self.steps[m, 0]),
            "exp_avg": [t[m].clone() for t in self.exp_avg],
            "exp_avg_sq": [t[m].clone() for t in self.exp_avg_sq],
        }

    def load_member_state(self, m: int, state: dict[str, Any]) -> None:
        self.steps[m] = state["step"]
        for t, saved in zip(self.exp_avg, state["exp_avg"], strict=True):
            t[m] = saved
        for t, saved in zip(self.exp_avg_sq, state["exp_avg_sq"], strict=True):
            t[m] = saved
