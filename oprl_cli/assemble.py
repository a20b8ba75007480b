"""Building what a run trains: its scheme and its learner (a population of members), seeded as a single run
is, with the networks laid out for the CPU (`RunConfig.channels_last`). The trainer (trainer.py) drives what
this returns; `oprl eval` and the benches build through it too."""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from gymnasium import spaces

from oprl_cli.allocator import keep_freed_memory
from oprl_cli.balance import RewardScheme, make_scheme
from oprl_cli.config import RunConfig
from oprl_cli.env_info import EnvInfo, env_info
from oprl_cli.learners.a2c import A2C
from oprl_cli.learners.base import Learner, SingleMember
from oprl_cli.learners.dqn import DQN, DQNMember
from oprl_cli.learners.networks import QNetwork, set_layout
from oprl_cli.registry import make_env


def population_key(cfg: RunConfig) -> tuple[Any, ...] | None:
    """Runs with the same key can train as one population; None for a run that trains alone (A2C, image
    observations: their cost is arithmetic, not op dispatch)."""
    if cfg.learner != "dqn":
        return None
    d = cfg.dqn
    return (cfg.env, cfg.n_envs, d.buffer_size, d.batch_size, tuple(d.hidden), cfg.torch_threads)


def build(cfg: RunConfig) -> tuple[EnvInfo, RewardScheme, Learner]:
    """Seed torch and build the scheme and the learner (a population of one) for `cfg` (also `oprl eval`)."""
    info, schemes, learner, _ = build_population([cfg])
    return info, schemes[0], learner


def build_population(cfgs: list[RunConfig]) -> tuple[EnvInfo, list[RewardScheme], Learner, list[torch.Tensor]]:
    """Each member built as a single run builds it: torch seeded with its seed, its scheme (OP-RL's weight
    net draws from torch's RNG), then its Q-network. Returns also each member's torch RNG state after that
    (a population keeps one per member; a population of one uses torch's global RNG as it goes)."""
    torch.set_num_threads(cfgs[0].torch_threads)
    keep_freed_memory()  # allocator.py: an update's tensors reused, not page-faulted in afresh
    probe = make_env(cfgs[0])
    info = env_info(probe)
    probe.close()
    schemes, inits, rngs = [], [], []
    for i, cfg in enumerate(cfgs):
        mine = info if i == 0 else member_info(cfg)
        torch.manual_seed(cfg.seed)
        schemes.append(make_scheme(cfg.scheme, mine, np.random.default_rng([cfg.seed, 1])))
        for module in schemes[-1].modules():
            set_layout(module, cfg.channels_last)
        if cfg.learner == "dqn":
            assert isinstance(info.action_space, spaces.Discrete)  # registry.check_config refuses other actions
            q_net = QNetwork(mine.observation_space, int(info.action_space.n), cfg.dqn.hidden)
            set_layout(q_net, cfg.channels_last)
            inits.append(DQNMember(
                cfg.dqn, cfg.gamma, cfg.total_steps, np.random.default_rng([cfg.seed, 0]), cfg.discount_ticks, q_net
            ))  # fmt: skip
        rngs.append(torch.get_rng_state())
    if cfgs[0].learner == "a2c":
        if len(cfgs) > 1:
            raise ValueError("A2C trains one run per process (population_key is None for it)")
        cfg = cfgs[0]
        a2c = A2C(cfg.a2c, info, cfg.gamma, cfg.n_envs, cfg.discount_ticks)
        set_layout(a2c.module(), cfg.channels_last)  # in place: the optimiser keeps the same parameters
        learner: Learner = SingleMember(a2c)
    else:
        learner = DQN(inits, info)
    return info, schemes, learner, rngs


def member_info(cfg: RunConfig) -> EnvInfo:
    """The env info of one member: the members of a population share shapes, not necessarily bounds
    (e.g. delivery.tight_bounds changes the charges feature's range)."""
    probe = make_env(cfg)
    try:
        return env_info(probe)
    finally:
        probe.close()
