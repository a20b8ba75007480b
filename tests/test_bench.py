"""`oprl bench`'s pieces that need no timing: the fitted growth exponent on planted timings, the cores-busy
share of a known load, an unknown section. The bench end to end (its cheapest section into a real store, the whole-sweep section) is in the
slow tier: tests/slow/test_bench_runs.py."""

import os
import time

import pytest
from conftest import one_line_error, oprl

from oprl_cli.bench import growth_exponent
from oprl_cli.bench_envs import _core_limit, _core_times


def test_the_growth_exponent_of_planted_timings_is_their_power():
    sizes = [100, 300, 1000, 3000]
    assert growth_exponent(sizes, [2e-7 * m**2 for m in sizes]) == pytest.approx(2.0)
    assert growth_exponent(sizes, [5e-3 * m for m in sizes]) == pytest.approx(1.0)
    assert growth_exponent(sizes, [0.25] * 4) == pytest.approx(0.0, abs=1e-12)


@pytest.mark.skipif(not os.path.exists("/proc/stat"), reason="cores busy is read from Linux's /proc/stat")
def test_cores_busy_counts_a_core_kept_busy():
    # this process pinned to one core and spinning: that core is busy nearly all of the window (other
    # processes on it only add to busy), and the share is a fraction of the window
    core = min(os.sched_getaffinity(0))
    before_affinity = os.sched_getaffinity(0)
    os.sched_setaffinity(0, {core})
    try:
        start = _core_times([core])
        assert start is not None
        end_at = time.perf_counter() + 0.5
        while time.perf_counter() < end_at:
            pass
        end = _core_times([core])
    finally:
        os.sched_setaffinity(0, before_affinity)
    assert end is not None
    busy, total = end[0] - start[0], end[1] - start[1]
    assert total > 0
    assert 0.8 <= busy / total <= 1.0


def test_the_core_limit_is_the_cores_over_the_summed_single_core_costs_of_an_env_step():
    # planted: an engine at 5,000 env steps/s (0.2 ms), an update worth 2,500 (0.4 ms), acting on 16 envs in
    # 3.2 ms (0.2 ms an env step): 0.8 ms of one core per env step, so 2 cores allow 2,500 env steps/s
    ceilings = {"torch_threads=2": 4000.0, "torch_threads=1": 2500.0}
    acts = {"torch_threads=2": 0.002, "torch_threads=1": 0.0032}
    limit, costs = _core_limit([0, 1], 5000.0, ceilings, acts, 16)
    assert limit == pytest.approx(2500.0)
    assert costs == "engine 0.200 ms, update 0.400 ms, act 0.200 ms"
    assert _core_limit([0, 1], 5000.0, {"torch_threads=2": 4000.0}, {"torch_threads=2": 0.002}, 16) is None


def test_bench_refuses_an_unknown_section(fresh_store):
    assert one_line_error(oprl("bench", "--only", "gpu", "--tracking-uri", fresh_store)) == (
        "error: --only 'gpu': unknown section; allowed: delivery, population, doom, balancer, tracking, memory, sweep"
    )
