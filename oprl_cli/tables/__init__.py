"""Tables and figures regenerated from MLflow runs only (this package never trains).

One module per env family (delivery, doom, mo), the curves they share (figures), and rendering,
provenance and the README index (report); the statistics are in oprl_cli/stats.py.

What a table expects comes from the env's grids in `experiments.toml` (expanded exactly as the sweep
expands them); what it shows comes from the FINISHED runs whose `config_hash` matches. A missing run
shows as "—" and is listed in the notes. The paper's values come from `oprl_cli.paper`, in columns
labelled as the paper's.
"""

from __future__ import annotations

import functools
from typing import Any

from envs.mo import is_mo
from oprl_cli.tables.delivery import delivery_tables
from oprl_cli.tables.doom import doom_tables
from oprl_cli.tables.mo import mo_tables
from oprl_cli.tables.report import TableSet, latest_sweep, render, write

__all__ = ["BUILDERS", "TableSet", "builder", "delivery_tables", "folder", "latest_sweep", "render", "write"]

BUILDERS = {"delivery": delivery_tables, "doom": doom_tables}


def builder(env: str, overrides: dict[str, Any] | None = None):
    """The table builder of `env`: the paper's for delivery and doom, the generic one for `mo:` envs."""
    if is_mo(env):
        return functools.partial(mo_tables, env=env, overrides=overrides)
    return BUILDERS.get(env)


def folder(env: str, overrides: dict[str, Any] | None = None) -> str:
    """Where `env`'s tables go under the results folder (no ':' in paths; the main objective when chosen)."""
    name = env.replace(":", "-")
    main = (overrides or {}).get("mo.main")
    return f"{name}-main-{main}" if main not in (None, "0") else name
