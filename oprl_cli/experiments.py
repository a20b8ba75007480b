"""experiments.toml: the named grids and budgets of each env, and resolving a run's settings from them.

Resolution order of a run's settings (later wins): dataclass defaults (config.py), the environment's entry
in `experiments.toml` (`[<env>.defaults]`), the chosen budget (`[<env>.budgets.<name>]`), CLI flags, then
`--set path=value`. Every resolved config is validated twice: its values (config.py) and against the env
itself (registry.check_config: it builds, fixed weights match its objectives). This module sits above
both config.py and registry.py, so that neither imports the other's way up (ARCHITECTURE.md).
"""

from __future__ import annotations

import dataclasses
import itertools
import os
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from envs.mo import is_mo
from oprl_cli.config import (
    ENV_CHOICES,
    ConfigError,
    RunConfig,
    build,
    field_paths,
    flatten,
    known_env,
    merge,
    nest,
    unknown_key,
)
from oprl_cli.names import COMPARISONS, SCHEME_NAMES


def default_experiments_path() -> Path:
    """`$OPRL_EXPERIMENTS`, else `./experiments.toml`, else the copy beside the package sources."""
    if env := os.environ.get("OPRL_EXPERIMENTS"):
        return Path(env)
    here = Path.cwd() / "experiments.toml"
    return here if here.exists() else Path(__file__).resolve().parent.parent / "experiments.toml"


@dataclass(frozen=True)
class Grid:
    """A named experiment grid: one scheme, fixed settings, and lists of values to sweep."""

    name: str
    scheme: str
    set: dict[str, Any]
    sweep: dict[str, list[Any]]
    comparison: str = "baselines"
    """The `oprl compare <comparison>` that runs it (COMPARISONS)."""

    def points(self) -> list[dict[str, Any]]:
        """The cartesian product of the sweep lists, as override dicts (one per setting)."""
        keys = list(self.sweep)
        return [dict(zip(keys, values, strict=True)) for values in itertools.product(*self.sweep.values())]


@dataclass(frozen=True)
class EnvExperiments:
    """One environment's table of `experiments.toml`."""

    env: str
    source: Path
    seeds: tuple[int, ...]
    defaults: dict[str, Any]
    budgets: dict[str, dict[str, Any]]
    grids: dict[str, Grid]


_ENV_KEYS = ("seeds", "defaults", "budgets", "grids")
_GRID_KEYS = ("scheme", "set", "sweep", "comparison")


def _flat_layer(table: Any, where: str) -> dict[str, Any]:
    """A settings table as {dotted path: value}; accepts nested tables and quoted dotted keys."""
    if not isinstance(table, dict):
        raise ConfigError(f"{where}: expected a table, got {table!r}")
    flat = flatten(table)
    allowed = field_paths(RunConfig)
    for path in flat:
        if path not in allowed:
            raise unknown_key(path, allowed, f"{where} ")
    return flat


def load_experiments(path: Path) -> dict[str, EnvExperiments]:
    """Read and check `experiments.toml`; every error names the file and the key's path."""
    try:
        text = path.read_text()
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read experiments file ({exc.strerror})") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: TOML syntax error: {exc}") from None
    out: dict[str, EnvExperiments] = {}
    for env, table in data.items():
        if not known_env(env):
            raise ConfigError(f"{path}: unknown environment table {env!r}; allowed: {ENV_CHOICES}")
        for key in table:
            if key not in _ENV_KEYS:
                raise unknown_key(f"{env}.{key}", [f"{env}.{k}" for k in _ENV_KEYS], f"{path}: ")
        seeds = table.get("seeds", [0])
        if not isinstance(seeds, list) or not seeds or not all(type(x) is int and x >= 0 for x in seeds):
            raise ConfigError(f"{path}: {env}.seeds: expected a non-empty list of integers >= 0, got {seeds!r}")
        if len(set(seeds)) != len(seeds):
            raise ConfigError(f"{path}: {env}.seeds: duplicate seeds in {seeds!r}")
        budgets = table.get("budgets", {})
        if not isinstance(budgets, dict):
            raise ConfigError(f"{path}: {env}.budgets: expected a table of budgets")
        grids: dict[str, Grid] = {}
        for name, g in table.get("grids", {}).items():
            where = f"{path}: [{env}.grids.{name}]"
            if not isinstance(g, dict):
                raise ConfigError(f"{where}: expected a table")
            for key in g:
                if key not in _GRID_KEYS:
                    raise unknown_key(key, list(_GRID_KEYS), f"{where} ")
            scheme = g.get("scheme")
            if scheme not in SCHEME_NAMES:
                raise ConfigError(f"{where} scheme: unknown scheme {scheme!r}; allowed: {', '.join(SCHEME_NAMES)}")
            sweep = _flat_layer(g.get("sweep", {}), f"{where} sweep:")
            for key, values in sweep.items():
                if not isinstance(values, list) or not values:
                    raise ConfigError(f"{where} sweep.{key}: expected a non-empty list of values, got {values!r}")
            comparison = g.get("comparison", "baselines")
            if comparison not in COMPARISONS:
                raise ConfigError(f"{where} comparison: unknown {comparison!r}; allowed: {', '.join(COMPARISONS)}")
            grids[name] = Grid(name, scheme, _flat_layer(g.get("set", {}), f"{where} set:"), sweep, comparison)
        out[env] = EnvExperiments(
            env,
            path,
            tuple(seeds),
            _flat_layer(table.get("defaults", {}), f"{path}: [{env}.defaults]"),
            {b: _flat_layer(t, f"{path}: [{env}.budgets.{b}]") for b, t in budgets.items()},
            grids,
        )
    return out


def _env_experiments(env: str, experiments: Path | None) -> EnvExperiments:
    if not known_env(env):
        raise ConfigError(f"unknown env {env!r}; allowed: {ENV_CHOICES}")
    path = experiments or default_experiments_path()
    found = load_experiments(path).get(env)
    if is_mo(env):  # the built-in default grid, under whatever the env's own table sets
        default = mo_default_experiments(env)
        if found is None:
            return default
        return dataclasses.replace(
            found,
            defaults={**default.defaults, **found.defaults},
            budgets={**default.budgets, **found.budgets},
            grids=found.grids or default.grids,
        )
    if found is None:
        raise ConfigError(f"{path}: no [{env}] table")
    return found


MO_DEFAULTS = Path("<oprl's default grid for mo: envs>")
"""The `source` of the built-in experiments of an `mo:` env that has no table in experiments.toml."""


def mo_default_experiments(env: str) -> EnvExperiments:
    """The default comparison for an MO-Gymnasium env (issue 9): main objective only with the paper's gamma
    sweep (Sec. VI-B.2), equal fixed weights (Sec. VI-B.3), and OP-RL with a smaller buffer (M = 100,
    K = 50: these envs' episodes are short, and the quick budget should see several WeightUpdate phases)."""
    from oprl_cli.registry import probe

    dim = probe(env).reward_dim
    equal = tuple(round(1.0 / dim, 6) for _ in range(dim))
    return EnvExperiments(
        env,
        MO_DEFAULTS,
        (0, 1, 2),
        {"scheme.oprl.capacity": 100, "scheme.oprl.retain": 50},
        {
            "quick": {"total_steps": 30_000, "dqn.exploration_fraction": 0.5},
            "medium": {"total_steps": 200_000},
        },
        {
            "main": Grid("main", "main", {}, {"gamma": [0.9, 0.95, 0.99]}),
            "fixed": Grid("fixed", "fixed", {"scheme.weights": equal}, {}),
            "oprl": Grid("oprl", "oprl", {}, {}),
        },
    )


def _resolve(exp: EnvExperiments, budget: str, layers: list[tuple[dict[str, Any], str]]) -> RunConfig:
    if budget not in exp.budgets:
        allowed = ", ".join(exp.budgets) or "none defined"
        raise ConfigError(f"unknown budget {budget!r} for env {exp.env!r}; allowed: {allowed} (from {exp.source})")
    base = [
        (exp.defaults, f"{exp.source}: [{exp.env}.defaults] "),
        (exp.budgets[budget], f"{exp.source}: [{exp.env}.budgets.{budget}] "),
    ]
    if is_mo(exp.env):  # the learner and its env count follow the spaces, below every other layer
        from oprl_cli.registry import mo_auto_settings

        base.insert(0, (mo_auto_settings(exp.env), f"{exp.env} (chosen from its spaces): "))
    data: dict[str, Any] = {"env": exp.env, "budget": budget}
    for layer, source in base + layers:
        nested = nest(layer)
        build(RunConfig, nested, source=source)  # type-check each layer against its own source
        data = merge(data, nested)
    cfg = build(RunConfig, data)
    try:
        cfg.validate()
    except ConfigError as exc:
        # name the file and table that set the bad value (the last layer that sets it wins)
        setters = [source for layer, source in base + layers if exc.path and _sets(layer, exc.path)]
        if setters and setters[-1]:
            raise ConfigError(setters[-1] + str(exc), exc.path) from None
        raise
    from oprl_cli.registry import check_config  # imports gymnasium and the envs

    check_config(cfg)
    return cfg


def _sets(layer: dict[str, Any], path: str) -> bool:
    """Does this layer (flat dotted keys or nested tables) set `path` or something inside it?"""
    keys = flatten(nest(layer))
    return any(k == path or k.startswith(path + ".") or path.startswith(k + ".") for k in keys)


def resolve(env: str, budget: str, overrides: dict[str, Any], experiments: Path | None = None) -> RunConfig:
    """Resolve and validate one run's configuration (see the module docstring for the order)."""
    return _resolve(_env_experiments(env, experiments), budget, [(overrides, "")])


def expand(
    env: str,
    budget: str,
    seeds: int | None = None,
    only: list[str] | None = None,
    experiments: Path | None = None,
    overrides: dict[str, Any] | None = None,
    comparison: str = "baselines",
    seed_only: list[int] | None = None,
) -> list[tuple[str, RunConfig]]:
    """Every (grid name, config) of the env's grids of `comparison` x settings x seeds, validated up front.

    Args:
        seeds: use seeds 0..seeds-1 instead of the file's seed list.
        only: the grids to run (default: all), each `GRID` (every setting) or `GRID:SETTING` (one setting,
            named as in run names and tables: gamma0.95, w0.5-0.5, eq10-delta9, M300-K150).
        overrides: settings applied to every child, above the grids (the CLI's `--main`).
        seed_only: run exactly these seeds instead (the CLI's repeatable `--seed`): e.g. a third seed of a
            sweep whose first two live in another store or an archive.
    """
    exp = _env_experiments(env, experiments)
    grids = {name: g for name, g in exp.grids.items() if g.comparison == comparison}
    if not grids:
        raise ConfigError(
            f"{exp.source}: no {comparison} grids for env {env!r} (add [{env}.grids.<name>] tables"
            + ("" if comparison == "baselines" else f' with comparison = "{comparison}"')
            + ")"
        )
    asked: dict[str, set[str]] = {}  # grid -> the settings named with it (every one is checked below)
    whole: set[str] = set()  # grids named alone: all their settings run
    for item in only or []:
        name, colon, setting = item.partition(":")
        if name not in grids:
            raise ConfigError(f"--only {item!r}: unknown grid for env {env!r}; allowed: {', '.join(grids)}")
        if colon and not setting:
            raise ConfigError(f"--only {item!r}: no setting after ':'; give GRID or GRID:SETTING")
        if setting:
            asked.setdefault(name, set()).add(setting)
        else:
            whole.add(name)
    if seeds is not None and seeds < 1:
        raise ConfigError(f"--seeds {seeds}: must be >= 1")
    seed_list = exp.seeds if seeds is None else tuple(range(seeds))
    if seed_only is not None:
        if seeds is not None:
            raise ConfigError(f"--seeds {seeds} and --seed {seed_only[0]}: give one of them, not both")
        bad = [s for s in seed_only if s < 0]
        if bad:
            raise ConfigError(f"--seed {bad[0]}: must be >= 0")
        seed_list = tuple(dict.fromkeys(seed_only))
    children = []
    for name, grid in grids.items():
        if only and name not in whole | set(asked):
            continue
        source = f"{exp.source}: [{env}.grids.{name}] "
        mine = []
        for point in grid.points():
            for seed in seed_list:
                layer = {**grid.set, "scheme.name": grid.scheme, **point, "seed": seed}
                if comparison != "baselines":  # the ablation's grids share scheme and setting: label the runs
                    layer["grid"] = name
                try:
                    mine.append((name, _resolve(exp, budget, [(layer, source), (overrides or {}, "")])))
                except ConfigError as exc:
                    text = str(exc)
                    raise ConfigError(text if text.startswith(str(exp.source)) else source + text) from None
        settings = asked.get(name, set())
        known = list(dict.fromkeys(cfg.setting for _, cfg in mine))
        missing = sorted(settings - set(known))
        if missing:
            raise ConfigError(
                f"--only {name + ':' + missing[0]!r}: grid {name!r} has no setting {missing[0]!r}; "
                f"allowed: {', '.join(known)}"
            )
        if settings and name not in whole:
            mine = [(n, cfg) for n, cfg in mine if cfg.setting in settings]
        children.extend(mine)
    return children


def check_experiments(env: str, experiments: Path | None = None, overrides: dict[str, Any] | None = None) -> None:
    """Validate every grid of `env` under every budget (what `oprl table` may read), raising ConfigError."""
    for budget in _env_experiments(env, experiments).budgets:
        expand(env, budget, experiments=experiments, overrides=overrides)
