"""The names a user may type for a closed choice: reward schemes, dynamic rules, comparisons, sweep
backends, table formats. Each is a `Literal` (what the CLI lists in `--help` and Typer validates) with
its tuple (what config files and library code check against), defined here once."""

from __future__ import annotations

import typing
from typing import Literal

SchemeName = Literal["main", "fixed", "dynamic", "oprl"]
"""Sec. VI's baselines (main only, fixed weights, the dynamic rules) and OP-RL."""
RuleName = Literal["eq10", "eq11", "eq12"]
"""The hand-designed dynamic rules: eq. (10) (charging & delivery), eqs. (11)-(12) (Doom)."""
Comparison = Literal["baselines", "ablation"]
"""`oprl compare <what>`: the paper's baselines (Sec. VI), or the ablation of OP-RL's fixes (issue 16)."""
Backend = Literal["local", "ray"]
TableFormat = Literal["markdown", "csv", "latex"]

SCHEME_NAMES: tuple[str, ...] = typing.get_args(SchemeName)
DYNAMIC_RULES: tuple[str, ...] = typing.get_args(RuleName)
COMPARISONS: tuple[str, ...] = typing.get_args(Comparison)
BACKENDS: tuple[str, ...] = typing.get_args(Backend)
FORMATS: tuple[str, ...] = typing.get_args(TableFormat)
