"""Config resolution and validation: every bad value gets a ConfigError naming it."""

import dataclasses
import tomllib

import pytest
import tomli_w
from conftest import EXPERIMENTS

from oprl_cli.config import _OPERATIONAL, HASH_BASELINE, ConfigError, RunConfig, from_toml, parse_set, settings_hash
from oprl_cli.experiments import expand, resolve


def test_budget_then_overrides_win():
    cfg = resolve("delivery", "paper", {"scheme.name": "oprl", "gamma": 0.9, "scheme.oprl.retain": 100}, EXPERIMENTS)
    assert cfg.total_steps == 400_000 and cfg.budget == "paper"
    assert cfg.gamma == 0.9 and cfg.scheme.oprl.retain == 100 and cfg.scheme.oprl.capacity == 300
    assert cfg.run_name == "delivery__oprl__M300-K100__s0"
    assert from_toml(cfg.to_toml()) == cfg


def test_run_names_and_config_hash():
    main = resolve("delivery", "quick", {}, EXPERIMENTS)
    assert main.run_name == "delivery__main__gamma0.95__s0"
    fixed = resolve("delivery", "quick", {"scheme.name": "fixed", "scheme.weights": (0.7, 0.3), "seed": 2}, EXPERIMENTS)
    assert fixed.run_name == "delivery__fixed__w0.7-0.3__s2"
    assert main.config_hash != fixed.config_hash
    assert main.config_hash == resolve("delivery", "quick", {}, EXPERIMENTS).config_hash


@pytest.mark.parametrize(
    ("item", "expected"),
    [
        ("dqn.batch_size=128", ("dqn.batch_size", 128)),
        ("dqn.learning_rate=3e-4", ("dqn.learning_rate", 3e-4)),
        ("scheme.name=oprl", ("scheme.name", "oprl")),
        ("dqn.hidden=[64, 64]", ("dqn.hidden", [64, 64])),
    ],
)
def test_parse_set(item, expected):
    assert parse_set(item) == expected


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        ({"scheme.name": "magic"}, "unknown scheme 'magic'; allowed: main, fixed, dynamic, oprl"),
        ({"scheme.name": "oprl", "scheme.oprl.retain": 400}, "K must be < M"),
        ({"gamma": 1.5}, "gamma: must be in (0, 1], got 1.5"),
        ({"gamma": 0.0}, "gamma: must be in (0, 1]"),
        ({"total_steps": 0}, "total_steps: must be >= 1, got 0"),
        ({"total_steps": -5}, "total_steps: must be >= 1, got -5"),
        ({"scheme.delta": -1.0}, "scheme.delta: must be >= 0"),
        (
            {"scheme.name": "fixed", "scheme.weights": (0.2, 0.3, 0.5)},
            "got 3 weights [0.2, 0.3, 0.5], the env has 2 objectives",
        ),
        ({"scheme.name": "fixed"}, "the fixed scheme needs weights"),
        ({"dqn.batch_size": "big"}, "dqn.batch_size: expected int, got 'big'"),
        ({"dqn.exploration_final_eps": 0.0}, "exploration_final_eps: must be in (0, 1]"),
        ({"delivery.station": [7, 7]}, "every cell must lie on the 5x5 grid"),
        # the env's own rules (envs/delivery.py: check_settings), checked before any env is built
        ({"delivery.station": [1, 4]}, "delivery: a package may not lie on the station (1, 4)"),
        ({"delivery.packages": [[1, 1], [1, 1]]}, "delivery: packages must be non-empty and consecutive packages"),
        ({"dqn.learning_rate": float("inf")}, "dqn.learning_rate: must be a finite number, got inf"),
        ({"scheme.oprl.label_noise": float("nan")}, "scheme.oprl.label_noise: must be a finite number, got nan"),
        ({"scheme.oprl.logit_bound": -1.0}, "scheme.oprl.logit_bound: must be >= 0 (0: unbounded), got -1.0"),
        (
            {"scheme.oprl.clauses": "both"},
            "scheme.oprl.clauses: unknown clauses 'both'; allowed: op-pareto, absolute, pareto-only",
        ),
        ({"scheme.oprl.optimizer": "sgd"}, "scheme.oprl.optimizer: unknown optimizer 'sgd'; allowed: adam, lbfgs"),
        (
            {"scheme.oprl.optimizer": "lbfgs", "scheme.oprl.holdout": 0.2},
            "scheme.oprl.holdout: lbfgs fits every pair: holdout must be 0",
        ),
        (
            {"scheme.oprl.fit_restarts": 2},
            "scheme.oprl.fit_restarts: an lbfgs setting: must be 0 with 'adam'",
        ),
        ({"scheme.oprl.fit_evaluations": -1}, "scheme.oprl.fit_evaluations: must be >= 0, got -1"),
    ],
)
def test_bad_values_are_named(overrides, message):
    with pytest.raises(ConfigError) as exc:
        resolve("delivery", "quick", overrides, EXPERIMENTS)
    assert message in str(exc.value)
    assert "\n" not in str(exc.value)


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        ({"env_workers": 99}, "env_workers: must be in 0..n_envs (16), got 99"),
        ({"a2c.cnn": "resnet"}, "unknown cnn 'resnet'; allowed: small, nature"),
        ({"learner": "dqn"}, "dqn needs a flat vector observation"),
        ({"doom.scenario.acid_dmg": 1}, "did you mean 'doom.scenario.acid_damage'"),
    ],
)
def test_bad_doom_values_are_named(overrides, message):
    with pytest.raises(ConfigError) as exc:
        resolve("doom", "quick", overrides, EXPERIMENTS)
    assert message in str(exc.value) and "\n" not in str(exc.value)


def test_a_non_finite_fixed_weight_is_named_by_its_index():
    with pytest.raises(ConfigError, match=r"scheme.weights\[1\]: must be a finite number, got inf"):
        resolve("delivery", "quick", {"scheme.name": "fixed", "scheme.weights": (0.5, float("inf"))}, EXPERIMENTS)


def test_unknown_key_suggests_the_closest():
    with pytest.raises(ConfigError, match=r"unknown key 'dqn.batch_sise'; did you mean 'dqn.batch_size'\?"):
        parse_set("dqn.batch_sise=3")
    with pytest.raises(ConfigError, match="expected path=value"):
        parse_set("dqn.batch_size")


def test_unknown_env_and_budget():
    with pytest.raises(ConfigError, match="unknown env 'doom2'; allowed: delivery"):
        resolve("doom2", "quick", {}, EXPERIMENTS)
    with pytest.raises(
        ConfigError, match="unknown budget 'huge' for env 'delivery'; allowed: quick, medium, first-look, paper"
    ):
        resolve("delivery", "huge", {}, EXPERIMENTS)


def test_only_picks_whole_grids_or_single_settings():
    names = [
        cfg.run_name
        for _, cfg in expand("delivery", "quick", 2, ["main:gamma0.95", "dynamic:eq10-delta9", "oprl"], EXPERIMENTS)
    ]
    assert names == [
        "delivery__main__gamma0.95__s0",
        "delivery__main__gamma0.95__s1",
        "delivery__dynamic__eq10-delta9__s0",
        "delivery__dynamic__eq10-delta9__s1",
        "delivery__oprl__M300-K150__s0",
        "delivery__oprl__M300-K150__s1",
    ]
    # a whole grid named beside one of its settings runs the whole grid
    assert len(expand("delivery", "quick", 1, ["main:gamma0.9", "main"], EXPERIMENTS)) == 3
    with pytest.raises(ConfigError, match="grid 'fixed' has no setting 'w0.6-0.4'; allowed: w0.9-0.1, w0.7-0.3"):
        expand("delivery", "quick", 1, ["fixed:w0.6-0.4"], EXPERIMENTS)
    with pytest.raises(ConfigError, match="grid 'main' has no setting 'nope'"):  # named with its grid too
        expand("delivery", "quick", 1, ["main:nope", "main"], EXPERIMENTS)
    with pytest.raises(ConfigError, match="--only 'main:': no setting after ':'"):
        expand("delivery", "quick", 1, ["main:"], EXPERIMENTS)


def test_seed_runs_exactly_the_seeds_named():
    # a third seed for a sweep whose first two seeds live in another store or archive: only seed 2 runs
    names = [cfg.run_name for _, cfg in expand("delivery", "quick", only=["main:gamma0.95"], seed_only=[2, 2])]
    assert names == ["delivery__main__gamma0.95__s2"]
    with pytest.raises(ConfigError, match="--seeds 3 and --seed 2: give one of them, not both"):
        expand("delivery", "quick", 3, seed_only=[2])
    with pytest.raises(ConfigError, match="--seed -1: must be >= 0"):
        expand("delivery", "quick", seed_only=[-1])


def test_experiments_file_errors_name_the_file_and_line(tmp_path):
    bad = tmp_path / "experiments.toml"
    bad.write_text("[delivery.budgets.quick]\ntotal_steps = = 3\n")
    with pytest.raises(ConfigError, match=r"experiments.toml: TOML syntax error: .*line 2"):
        resolve("delivery", "quick", {}, bad)
    bad.write_text("[delivery.budgets.quick]\ntotal_stepz = 3\n")
    with pytest.raises(
        ConfigError, match=r"\[delivery.budgets.quick\] unknown key 'total_stepz'; did you mean 'total_steps'"
    ):
        resolve("delivery", "quick", {}, bad)
    bad.write_text("[delivery.budgets.quick]\ntotal_steps = 'many'\n")
    with pytest.raises(ConfigError, match="total_steps: expected int, got 'many'"):
        resolve("delivery", "quick", {}, bad)


def _with(path, value):
    """experiments.toml with one key set (path = list of table keys)."""

    def edit(data):
        table = data
        for key in path[:-1]:
            table = table.setdefault(key, {})
        table[path[-1]] = value
        return data

    return edit


@pytest.mark.parametrize(
    ("content", "needle", "where"),
    [
        ("[delivery.grids.main]\nscheme = 'main'\n[delivery.grids.main]\nscheme = 'oprl'\n", "TOML syntax error", "line 3"),
        (_with(["delivery", "defaults", "gama"], 0.9), "unknown key 'gama'; did you mean 'gamma'?", "[delivery.defaults]"),
        (_with(["delivery", "defaults", "gamma"], "high"), "gamma: expected float, got 'high'", "[delivery.defaults]"),
        (_with(["delivery", "defaults", "gamma"], 1.5), "gamma: must be in (0, 1], got 1.5", "[delivery.defaults]"),
    ],
    ids=["a grid named twice", "unknown key", "wrong type", "out of range"],
)  # fmt: skip
def test_a_bad_experiments_file_names_the_file_and_the_place(tmp_path, content, needle, where):
    """What every command reads first (`oprl train`, `compare`, `table`: the CLI's mapping of this error to
    one line is checked once, in test_reliability.py)."""
    bad = tmp_path / "experiments.toml"
    bad.write_text(tomli_w.dumps(content(tomllib.loads(EXPERIMENTS.read_text()))) if callable(content) else content)
    for read in (lambda: resolve("delivery", "quick", {}, bad), lambda: expand("delivery", "quick", experiments=bad)):
        with pytest.raises(ConfigError) as exc:
            read()
        assert str(bad) in str(exc.value) and needle in str(exc.value) and where in str(exc.value), str(exc.value)


def test_defaults_are_the_papers():
    cfg = RunConfig()
    assert cfg.gamma == 0.95 and cfg.dqn.hidden == (100, 50)
    assert (cfg.scheme.oprl.capacity, cfg.scheme.oprl.retain) == (300, 150)


def test_config_hash_ignores_settings_left_at_their_default():
    base = RunConfig()
    assert RunConfig(fail_at_step=0).config_hash == base.config_hash  # a field at its default adds nothing
    assert RunConfig(fail_at_step=5).config_hash != base.config_hash
    assert RunConfig(budget="paper").config_hash == base.config_hash  # the budget label is not identity


def test_a_changed_default_changes_the_hash_of_every_run_it_affects():
    """The trap of hashing against the current defaults: a default changed from 1,000 to 0 would give a
    run under the new default the same hash as the runs made under the old one (a sweep would skip it)."""
    baseline = {"dqn.learning_starts": 1000, "gamma": 0.95}
    before = settings_hash({"dqn.learning_starts": 1000, "gamma": 0.95}, baseline)  # a run under the old default
    after = settings_hash({"dqn.learning_starts": 0, "gamma": 0.95}, baseline)  # the same command, new default
    assert after != before
    # a run that set the old value explicitly is the old run
    assert settings_hash({"dqn.learning_starts": 1000, "gamma": 0.95}, baseline) == before


def test_a_new_setting_at_its_old_behaviour_value_leaves_every_hash_alone():
    baseline = {"gamma": 0.95, "time_discount": False}  # the new setting, entered at its old behaviour
    old_run = settings_hash({"gamma": 0.95}, baseline)  # made before the setting existed
    assert settings_hash({"gamma": 0.95, "time_discount": False}, baseline) == old_run
    assert settings_hash({"gamma": 0.95, "time_discount": True}, baseline) != old_run
    # a setting nobody entered in the baseline always counts: forgetting it cannot hide a change
    assert settings_hash({"gamma": 0.95, "forgotten": 0}, baseline) != old_run


def test_every_hashed_setting_is_in_the_hash_baseline():
    flat = {k: v for k, v in RunConfig().flat().items() if k != "budget" and not k.startswith(_OPERATIONAL)}
    missing = sorted(set(flat) - set(HASH_BASELINE))
    assert not missing, f"add {missing} to oprl_cli/hash_baseline.json at the value that reproduces the old behaviour"


BEFORE_FIXES = {
    "discount_ticks": False,
    "delivery.tight_bounds": False,
    "scheme.oprl.policy_waits": False,
    "scheme.oprl.refit": False,
}
"""The behaviour before issue 16's fixes (experiments.toml's `before-fixes` grid)."""


def test_the_settings_before_the_fixes_give_back_the_hashes_of_the_runs_made_then():
    """Known answers, computed before the fixes became defaults: those runs are that configuration's."""
    assert resolve("delivery", "paper", BEFORE_FIXES, EXPERIMENTS).config_hash == "25681296cc3e1ae2"
    oprl = {**BEFORE_FIXES, "scheme.name": "oprl"}
    assert resolve("delivery", "paper", oprl, EXPERIMENTS).config_hash == "427b4de5ad0c179e"
    assert resolve("delivery", "paper", {"scheme.name": "oprl"}, EXPERIMENTS).config_hash != "427b4de5ad0c179e"
    # a Doom main-only run reads none of them (no OP-RL settings; Doom reports no ticks): its hash stays,
    # although Doom's defaults set scheme.oprl.capacity = 500 for every run
    assert resolve("doom", "medium", {}, EXPERIMENTS).config_hash == "cf883583c07a586d"


def test_a_stored_config_without_a_newer_setting_keeps_the_behaviour_it_ran_with():
    cfg = resolve("delivery", "paper", {"scheme.name": "oprl"}, EXPERIMENTS)
    data = tomllib.loads(cfg.to_toml())
    # a config.toml written before the settings existed
    del data["scheme"]["oprl"]["policy_waits"], data["scheme"]["oprl"]["refit"]
    del data["discount_ticks"], data["delivery"]["tight_bounds"]
    old = from_toml(tomli_w.dumps(data))
    assert old.scheme.oprl.policy_waits is False and old.config_hash == "427b4de5ad0c179e"
    assert from_toml(cfg.to_toml()) == cfg


def test_each_dynamic_rule_is_registered_once_and_the_cli_names_the_same_rules():
    """balance/rules.py's RULES holds every rule with the features it reads (registry.check_config reads
    them from there); names.RuleName, which the CLI lists and Typer validates, must name the same rules."""
    from oprl_cli.balance.rules import RULES
    from oprl_cli.names import DYNAMIC_RULES

    assert tuple(RULES) == DYNAMIC_RULES
    assert RULES["eq10"].reads == ("battery",) and RULES["eq12"].reads == ("health", "ammo")
    with pytest.raises(ConfigError, match="eq11 reads the feature.s. health, which env 'delivery' does not have"):
        resolve("delivery", "quick", {"scheme.name": "dynamic", "scheme.rule": "eq11"}, EXPERIMENTS)


def test_every_child_of_a_comparison_has_its_own_run_name_and_the_grid_label_is_not_hashed():
    """The ablation's grids all run OP-RL at M300-K150: its children are named after their grid; the
    baselines' grids carry their scheme's name, so their run names stay CleanRL's; `grid` is a label."""
    ablation = expand("delivery", "paper", comparison="ablation", experiments=EXPERIMENTS)
    names = [cfg.run_name for _, cfg in ablation]
    assert len(set(names)) == len(names)
    assert "delivery__oprl-all-fixes__M300-K150__s0" in names
    baselines = expand("delivery", "paper", only=["main:gamma0.95", "oprl"], experiments=EXPERIMENTS)
    assert [cfg.run_name for _, cfg in baselines][:2] == [
        "delivery__main__gamma0.95__s0",
        "delivery__main__gamma0.95__s1",
    ]
    same = {grid: cfg for grid, cfg in [*ablation, *baselines] if cfg.seed == 0 and grid in ("oprl", "all-fixes")}
    assert same["oprl"].config_hash == same["all-fixes"].config_hash  # one run serves both rows
    assert dataclasses.replace(same["oprl"], grid="").config_hash == same["oprl"].config_hash
