"""A controlled test of which OP-Pareto clause moves which weight, apart from the RL loop.

One run's trajectory buffer (the M trajectories WeightUpdate fitted, saved from its checkpoint) is fitted
again from fresh nets: with every strictly ordered pair (Definition 2, the paper), with the absolute
clause's pairs only (a larger main return) and with the Pareto-only clause's (main returns tied), a few
torch seeds each. The weights learned at the rewarded steps, by bin of the env's state feature, show what
each clause alone asks of the net; the buffer's `balancer/contrast_*` metrics say why (`diagnostics`).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import pandas as pd
import torch

from oprl_cli.balance.buffer import TrajectoryBuffer
from oprl_cli.balance.op_pareto import by_absolute_clause
from oprl_cli.config import CLAUSES, ConfigError, OPRLConfig, RunConfig
from oprl_cli.obs import concat, index

if TYPE_CHECKING:
    from oprl_cli.balance.oprl import OPRL
    from oprl_cli.env_info import EnvInfo


def save_buffer(checkpoint: Path, out: Path) -> int:
    """Write the OP-RL buffer held by `checkpoint` (a run's ckpt-*.pt) to `out` (.npz, a few hundred kB);
    returns its env steps. The buffer's layout is the same in checkpoint formats 1 and 2."""
    try:
        state = torch.load(checkpoint, map_location="cpu", weights_only=False)
        buf = state["scheme"]["buffer"]
        obs, actions, rewards = (concat([row[k] for row in buf["rows"]]) for k in range(3))
        offsets = np.concatenate([[0], np.cumsum([len(row[1]) for row in buf["rows"]])])
        returns, env_steps = np.stack(buf["returns"]), int(state["env_steps"])
    except Exception as exc:
        raise ConfigError(f"{checkpoint}: not an OP-RL checkpoint ({type(exc).__name__}: {exc})") from None
    # a Dict observation (Doom's screen + features) is saved as one array per entry: obs/<key>
    entries = {f"obs/{k}": v for k, v in obs.items()} if isinstance(obs, dict) else {"obs": obs}
    np.savez_compressed(
        out, returns=returns, actions=actions, rewards=rewards, offsets=offsets, env_steps=env_steps, **entries
    )
    return env_steps


def load_buffer(path: Path) -> TrajectoryBuffer:
    """A full buffer (capacity = its size) from `save_buffer`'s file."""
    try:
        data = np.load(path)
        offsets = data["offsets"]
        keys = [k.removeprefix("obs/") for k in data.files if k.startswith("obs/")]
        obs = {k: data[f"obs/{k}"] for k in keys} if keys else data["obs"]
        actions, rewards = data["actions"], data["rewards"]
        rows = [
            (index(obs, slice(a, b)), actions[a:b], rewards[a:b])
            for a, b in zip(offsets[:-1], offsets[1:], strict=True)
        ]
        returns = list(data["returns"].astype(np.float64))
    except (OSError, KeyError, ValueError) as exc:
        raise ConfigError(f"{path}: not a saved OP-RL buffer ({exc})") from None
    buffer = TrajectoryBuffer(len(returns))
    buffer.load_state_dict({"returns": returns, "rows": rows, "born": list(range(len(returns))), "count": len(returns)})
    return buffer


def fresh_on_buffer(
    cfg: OPRLConfig, info: EnvInfo, path: Path, seed: int, channels_last: bool = RunConfig.channels_last
) -> OPRL:
    """A freshly initialised OP-RL scheme (torch and its pair RNG seeded with `seed`) holding a fresh copy
    of the buffer saved at `path`: its `update()` is one WeightUpdate of a new net on that buffer (and
    retains its top K afterwards, so every refit takes its own copy). Its net is laid out as a run's is
    (`channels_last`: RunConfig's default unless given; `assemble.build_population`)."""
    from oprl_cli.balance.oprl import OPRL
    from oprl_cli.learners.networks import set_layout

    torch.manual_seed(seed)
    scheme = OPRL(cfg, info, np.random.default_rng(seed))
    set_layout(scheme.net, channels_last)
    scheme.buffer = load_buffer(path)
    return scheme


def refit_by_clause(
    path: Path, env: str, seeds: int = 3, cfg: OPRLConfig | None = None, clause_settings: list[str] | None = None
) -> pd.DataFrame:
    """One row per (clauses, torch seed): the pairs fitted, the weights by state bin after one WeightUpdate
    of a fresh net on the buffer saved at `path`, the largest logit gap, the share of ALL ordered pairs the
    fit reproduces, and eq. (9) at the fit's end beside the convex reference on the same pairs (the gap in
    percent of the reference: above 0 the fit has not reached eq. (9)'s optimum). The net is built for
    `env` at its default settings (its observation bounds scale the net's input), as the runs of the
    shipped grids are; a buffer of a run with other env settings would be fitted with that run's inputs
    scaled differently."""
    from oprl_cli.registry import probe

    info, base = probe(env), cfg or OPRLConfig()
    buffer = load_buffer(path)
    pairs, returns = buffer.ordered_pairs(), buffer.return_matrix()
    absolute = by_absolute_clause(returns, pairs)
    rows = []
    for clauses in clause_settings or CLAUSES:
        for seed in range(seeds):
            scheme = fresh_on_buffer(dataclasses.replace(base, clauses=clauses), info, path, seed)
            metrics = scheme.update()
            fitted = {"op-pareto": len(pairs), "absolute": int(absolute.sum()), "pareto-only": int((~absolute).sum())}
            prefix = f"/{scheme.feature.name}_" if scheme.feature else "/"
            weights = {  # balancer/w_charges/battery_0-5 -> w_charges 0-5
                k.removeprefix("balancer/").replace(prefix, " "): v
                for k, v in metrics.items()
                if k.startswith("balancer/w_")
            }
            rows.append(
                {
                    "clauses": clauses,
                    "seed": seed,
                    "pairs fitted": fitted[clauses],
                    **weights,
                    "logit gap max": metrics.get("balancer/logit_gap_max", float("nan")),
                    "pair accuracy": metrics["balancer/pair_accuracy"],
                    # eq. (9) on the fitted pairs at the fit's end, and its convex reference (reference.py)
                    "loss end": metrics.get("balancer/loss_end", float("nan")),
                    "reference loss": metrics.get("balancer/reference_loss", float("nan")),
                    "gap %": 100 * metrics.get("balancer/reference_gap_rel", float("nan")),
                    "min rewarded w": f"{metrics.get('balancer/min_rewarded_w', float('nan')):.1e}",
                }
            )
    return pd.DataFrame(rows)
