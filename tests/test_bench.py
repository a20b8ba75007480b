"""`oprl bench`'s pieces that need no timing: the fitted growth exponent on planted timings, an unknown
section. The bench end to end (its cheapest section into a real store, the whole-sweep section) is in the
slow tier: tests/slow/test_bench_runs.py."""

import pytest
from conftest import one_line_error, oprl

from oprl_cli.bench import growth_exponent


def test_the_growth_exponent_of_planted_timings_is_their_power():
    sizes = [100, 300, 1000, 3000]
    assert growth_exponent(sizes, [2e-7 * m**2 for m in sizes]) == pytest.approx(2.0)
    assert growth_exponent(sizes, [5e-3 * m for m in sizes]) == pytest.approx(1.0)
    assert growth_exponent(sizes, [0.25] * 4) == pytest.approx(0.0, abs=1e-12)


def test_bench_refuses_an_unknown_section(fresh_store):
    assert one_line_error(oprl("bench", "--only", "gpu", "--tracking-uri", fresh_store)) == (
        "error: --only 'gpu': unknown section; allowed: delivery, population, doom, balancer, tracking, memory, sweep"
    )
