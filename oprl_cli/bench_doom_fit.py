"""`oprl bench`'s doom section, its balancer part: OP-RL's WeightUpdate on the committed Doom buffer (issue
36: the balancer's cost on Doom), and the screen CNN's forward + backward pass in the two memory orders
(`networks.ConvStack`) at the sizes the loop runs it: the A2C update's rollout and that buffer's
rewarding steps."""

from __future__ import annotations

import copy
import time
from pathlib import Path

import numpy as np

from oprl_cli.bench_base import Figure, Sizes

BUFFER = Path(__file__).resolve().parent.parent / "results" / "doom" / "buffers" / "oprl-s1.npz"
"""A Doom OP-RL buffer (392 trajectories, 1,343 rewarding steps; results/doom/buffers/README.md)."""


def _fit_seconds(overrides: dict[str, object], repeats: int) -> tuple[list[float], dict[str, float]]:
    """Seconds of one WeightUpdate (`OPRL.update`: pairs, the fit, the diagnostics, the convex reference,
    retention) of a fresh net on the committed buffer, with the doom grid's settings plus `overrides`."""
    import torch

    from oprl_cli.balance.oprl import OPRL
    from oprl_cli.balance.probe import load_buffer
    from oprl_cli.experiments import resolve
    from oprl_cli.registry import probe

    cfg = resolve("doom", "quick", {"scheme.name": "oprl", **overrides})
    info = probe("doom")
    times, metrics = [], {}
    for seed in range(repeats):
        torch.manual_seed(seed)
        scheme = OPRL(cfg.scheme.oprl, info, np.random.default_rng(seed))
        scheme.buffer = load_buffer(BUFFER)
        start = time.perf_counter()
        metrics = scheme.update()
        times.append(time.perf_counter() - start)
    return times, metrics


def _conv_seconds(rows: int, repeats: int, backward: bool = True) -> tuple[list[float], list[float]]:
    """(channels-last, default order) seconds of the small CNN's forward (+ backward) pass on `rows` Doom
    screens, interleaved so that a slower spell of the machine hits both alike."""
    import torch
    from torch import nn

    from oprl_cli.learners.networks import conv_stack, in_memory_order

    fast = conv_stack(1, "small")
    plain = in_memory_order(nn.Sequential(*copy.deepcopy(list(fast))), torch.contiguous_format)
    screens = torch.randint(0, 256, (rows, 1, 84, 84), dtype=torch.uint8)

    def once(net: nn.Module) -> float:
        start = time.perf_counter()
        net.zero_grad(set_to_none=True)
        with torch.set_grad_enabled(backward):
            out = net(screens.float() * (1.0 / 255.0)).sum()
        if backward:
            out.backward()
        return time.perf_counter() - start

    once(fast), once(plain)  # warm-up: oneDNN's first call of a shape picks its kernels
    pairs = [(once(fast), once(plain)) for _ in range(repeats)]
    return [a for a, _ in pairs], [b for _, b in pairs]


def bench_doom_fit(sizes: Sizes) -> list[Figure]:
    import torch

    from oprl_cli.experiments import resolve

    threads = resolve("doom", "quick", {}).torch_threads  # the trainer's threads, the balancer's too
    before = torch.get_num_threads()
    torch.set_num_threads(threads)
    figures = []
    try:
        for rows, backward, what in (
            (16, False, "acting: one vector step of 16 envs"),
            (80, True, "the A2C update's rollout (5 steps x 16 envs)"),
            (1343, True, "the buffer's rewarding steps"),
        ):
            fast, plain = _conv_seconds(rows, max(3, sizes.repeats * (1 if rows > 1000 else 20)), backward)
            figures.append(
                Figure(
                    "doom",
                    f"screen CNN forward{' + backward' if backward else ''}, {rows} screens, "
                    "channels-last / default order",
                    "s",
                    fast,
                    "default memory order",
                    float(np.median(plain)),
                    f"{what}; {threads} torch threads; below 1: channels-last is faster",
                )
            )
        for grid, overrides in (
            ("oprl (Adam, 100 steps of 64 pairs)", {}),
            (
                "oprl-lbfgs (L-BFGS, 40 iterations)",
                {
                    "scheme.oprl.optimizer": "lbfgs",
                    "scheme.oprl.weight_updates": 40,
                    "scheme.oprl.logit_bound": 4.0,
                    "scheme.oprl.initial_main_weight": 0.3334,
                },
            ),
        ):
            times, metrics = _fit_seconds(overrides, sizes.repeats)
            evaluations = metrics.get("balancer/fit_evaluations")
            figures.append(
                Figure(
                    "doom",
                    f"OP-RL WeightUpdate on the committed Doom buffer, grid {grid}",
                    "s",
                    times,
                    notes=f"392 trajectories, 1,343 rewarding steps; {threads} torch threads"
                    + (f"; {evaluations:.0f} loss evaluations" if evaluations else ""),
                )
            )
    finally:
        torch.set_num_threads(before)
    return figures
