"""registry.check_config builds an env once per env and settings in a process (a Doom build is an engine start)."""

import pytest
from conftest import EXPERIMENTS

from oprl_cli import registry
from oprl_cli.config import ConfigError, DeliveryConfig, RunConfig
from oprl_cli.experiments import resolve


@pytest.fixture
def builds(monkeypatch):
    """The configs registry.make_env is called with, from an empty probe cache."""
    calls = []
    make_env = registry.make_env

    def counting(cfg, *args, **kwargs):
        calls.append(cfg)
        return make_env(cfg, *args, **kwargs)

    monkeypatch.setattr(registry, "make_env", counting)
    registry._built_info.cache_clear()
    yield calls
    registry._built_info.cache_clear()


def test_the_same_env_settings_are_built_once_and_other_settings_again(builds):
    first = resolve("delivery", "quick", {}, EXPERIMENTS)
    again = resolve("delivery", "quick", {"seed": 3, "scheme.name": "main"}, EXPERIMENTS)
    assert len(builds) == 1 and again.delivery == first.delivery
    bigger = resolve("delivery", "quick", {"delivery.capacity": 30}, EXPERIMENTS)
    assert bigger.delivery != first.delivery and len(builds) == 2
    assert [cfg.delivery.capacity for cfg in builds] == [first.delivery.capacity, 30]
    resolve("delivery", "quick", {"delivery.capacity": 30, "seed": 1}, EXPERIMENTS)
    assert len(builds) == 2
    # what the cached probe returns is what a fresh build reads off the env
    env = registry.make_env(bigger)
    assert registry.check_config(bigger) == registry.env_info(env)
    env.close()


def test_a_bad_env_setting_raises_the_same_config_error_on_every_call(builds):
    bad = RunConfig(delivery=DeliveryConfig(capacity=0))  # not validated: the env's constructor refuses it
    messages = []
    for _ in range(2):
        with pytest.raises(ConfigError) as caught:
            registry.check_config(bad)
        messages.append(str(caught.value))
    assert messages == ["delivery: capacity, charge_amount and max_ticks must be >= 1, charge_ticks >= 0"] * 2
    assert len(builds) == 2  # a raise is not cached: every call tries the build again
    registry.check_config(RunConfig())  # and the good settings still build
    assert len(builds) == 3
