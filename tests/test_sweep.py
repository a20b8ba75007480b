"""Grid expansion and validation, and real sweeps on the local process pool with a real store."""

import os
import subprocess
import sys
from types import SimpleNamespace

import pytest
from conftest import EXPERIMENTS, ROOT, child_runs, children_of, tiny_experiments
from mlflow.tracking import MlflowClient

from oprl_cli.backends import LocalBackend
from oprl_cli.config import ConfigError
from oprl_cli.experiments import expand, resolve
from oprl_cli.sweep import run_sweep
from oprl_cli.tracking import Tracker


def test_the_papers_grid_expands_to_15_settings_times_3_seeds():
    children = expand("delivery", "quick", experiments=EXPERIMENTS)
    assert len(children) == 45
    settings = {(g, c.setting) for g, c in children}
    assert {s for g, s in settings if g == "main"} == {"gamma0.9", "gamma0.95", "gamma0.99"}
    assert {s for g, s in settings if g == "fixed"} == {"w0.9-0.1", "w0.7-0.3", "w0.5-0.5", "w0.3-0.7", "w0.1-0.9"}
    assert sorted(c.scheme.delta for g, c in children if g == "dynamic" and c.seed == 0) == [5, 7, 9, 11, 13, 15]
    assert {c.seed for _, c in children} == {0, 1, 2}
    oprl = [c for g, c in children if g == "oprl"]
    assert len(oprl) == 3 and all(c.gamma == 0.95 and c.scheme.oprl.capacity == 300 for c in oprl)
    assert len(expand("delivery", "quick", seeds=1, only=["dynamic"], experiments=EXPERIMENTS)) == 6


@pytest.mark.parametrize(
    ("grid", "message"),
    [
        (
            {"scheme": "fixed", "sweep": {"scheme.weights": [[0.5, 0.3, 0.2]]}},
            "[delivery.grids.bad] scheme.weights: got 3 weights",
        ),
        (
            {"scheme": "dynamic", "sweep": {"scheme.delta": [5, -1]}},
            "[delivery.grids.bad] scheme.delta: must be >= 0, got -1.0",
        ),
        (
            {"scheme": "oprl", "set": {"scheme.oprl.retain": 400}},
            "[delivery.grids.bad] scheme.oprl.retain: K must be < M",
        ),
        ({"scheme": "main", "sweep": {"gamma": [0.9, 1.5]}}, "[delivery.grids.bad] gamma: must be in (0, 1], got 1.5"),
        ({"scheme": "main", "sweep": {"gamma": "0.9"}}, "[delivery.grids.bad] sweep.gamma: expected a non-empty list"),
        ({"scheme": "main", "sweep": {"gama": [0.9]}}, "unknown key 'gama'; did you mean 'gamma'?"),
        ({"scheme": "main", "swep": {"gamma": [0.9]}}, "unknown key 'swep'; did you mean 'sweep'?"),
        ({"scheme": "magic"}, "scheme: unknown scheme 'magic'"),
        ({"scheme": "main", "sweep": {"dqn.batch_size": ["big"]}}, "dqn.batch_size: expected int, got 'big'"),
    ],
)
def test_bad_grids_name_the_file_the_key_and_what_is_allowed(tmp_path, grid, message):
    path = tiny_experiments(tmp_path / "experiments.toml", extra_grids={"bad": grid})
    with pytest.raises(ConfigError) as exc:
        expand("delivery", "tiny", experiments=path)
    assert str(path) in str(exc.value) and message in str(exc.value)


def test_duplicate_seeds_and_unknown_grid_are_refused(tmp_path):
    path = tiny_experiments(tmp_path / "experiments.toml", seeds=(0, 0))
    with pytest.raises(ConfigError, match="duplicate seeds"):
        expand("delivery", "tiny", experiments=path)
    with pytest.raises(
        ConfigError, match="--only 'nope': unknown grid for env 'delivery'; allowed: main, fixed, dynamic, oprl"
    ):
        expand("delivery", "quick", only=["nope"], experiments=EXPERIMENTS)


def test_sweep_is_idempotent_and_children_have_the_parent(tmp_path, store):
    children = children_of(tmp_path, ["main"])
    tracker = Tracker(store)
    events = []
    first = run_sweep("baselines", "delivery", "tiny", children, tracker, LocalBackend(2), "test", events.append)
    assert [r.status for r in first.results] == ["FINISHED"] * 6
    assert {e["kind"] for e in events} >= {"start", "progress", "end"}
    client = MlflowClient(store)
    runs = client.search_runs([client.get_experiment_by_name("oprl-delivery").experiment_id])
    kids = [r for r in runs if "config_hash" in r.data.tags]
    assert len(kids) == 6 and all(r.data.tags["mlflow.parentRunId"] == first.parent_run_id for r in kids)
    assert client.get_run(first.parent_run_id).info.status == "FINISHED"
    second = run_sweep("baselines", "delivery", "tiny", children, tracker, LocalBackend(2), "test")
    assert [r.status for r in second.results] == ["SKIPPED"] * 6  # no child started
    runs = client.search_runs([client.get_experiment_by_name("oprl-delivery").experiment_id])
    assert len([r for r in runs if "config_hash" in r.data.tags]) == 6


def test_a_rerun_ends_the_sweep_runs_whose_driver_died_on_this_host_and_only_those(tmp_path, store):
    """A driver killed outright (kill -9, a session ending) leaves its sweep run RUNNING; the next sweep of
    the env ends it KILLED. A parent whose driver lives, one from another host (no way to judge it from
    here) and one without process tags (code before 2026-12-17) stay as they are."""
    import socket

    from oprl_cli.runner import process_identity

    tracker = Tracker(store)
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    here = process_identity()
    planted = {
        "dead": {**here, "pid": str(dead.pid)},
        "alive": here,
        "elsewhere": {**here, "host": socket.gethostname() + "-other", "pid": str(dead.pid)},
        "legacy": {},
    }
    ids = {}
    for name, tags in planted.items():
        handle = tracker.start_run("oprl-delivery", f"delivery__sweep__{name}", {"sweep": "baselines", **tags}, {})
        ids[name] = handle.run_id
    result = run_sweep("baselines", "delivery", "tiny", [], tracker, LocalBackend(1), "test")
    client = MlflowClient(store)
    status = {name: client.get_run(run_id).info.status for name, run_id in ids.items()}
    assert status == {"dead": "KILLED", "alive": "RUNNING", "elsewhere": "RUNNING", "legacy": "RUNNING"}
    assert client.get_run(ids["dead"]).data.tags["error"] == "its driver process ended before the sweep did"
    new = client.get_run(result.parent_run_id)
    assert new.info.status == "FINISHED" and new.data.tags["pid"] == str(os.getpid())


def test_children_are_packed_by_what_they_can_share_one_pack_per_worker_at_least():
    from oprl_cli.sweep import pack_populations

    cfgs = [c for _, c in expand("delivery", "quick", experiments=EXPERIMENTS)]
    members = [(c, {"name": c.run_name}) for c in cfgs]
    packs = pack_populations(members, 64, 2)
    assert [len(p) for p in packs] == [23, 22]
    assert sorted(m["name"] for p in packs for m in p) == sorted(c.run_name for c in cfgs)
    assert [len(p) for p in pack_populations(members, 10, 2)] == [8, 8, 8, 7, 7, 7]  # 3 whole waves of 2
    assert [len(p) for p in pack_populations(members * 3 + members[:15], 64, 2)] == [38, 38, 37, 37]
    assert [len(p) for p in pack_populations(members, 1, 2)] == [1] * 45
    doom = [(c, {}) for _, c in expand("doom", "quick", experiments=EXPERIMENTS)][:4]
    assert [len(p) for p in pack_populations(doom, 64, 2)] == [1] * 4  # A2C children always run alone


def test_a_child_that_raises_is_failed_and_the_others_finish(tmp_path, store):
    broken = {"broken": {"scheme": "main", "set": {"fail_at_step": 50}}}
    children = children_of(tmp_path, ["broken", "oprl"], seeds=(0,), extra_grids=broken)
    result = run_sweep("baselines", "delivery", "tiny", children, Tracker(store), LocalBackend(2), "test")
    status = {r.grid: r.status for r in result.results}
    assert status == {"broken": "FAILED", "oprl": "FINISHED"}
    assert "fail_at_step=50 reached" in result.failed[0].error
    client = MlflowClient(store)
    runs = {
        r.info.run_name: r for r in client.search_runs([client.get_experiment_by_name("oprl-delivery").experiment_id])
    }
    failed = runs["delivery__main__gamma0.95__s0"]
    assert failed.info.status == "FAILED" and "fail_at_step=50" in failed.data.tags["error"]
    assert client.get_run(result.parent_run_id).info.status == "FAILED"
    # a rerun retries the failed child only
    again = run_sweep("baselines", "delivery", "tiny", children, Tracker(store), LocalBackend(1), "test")
    assert {r.grid: r.status for r in again.results} == {"broken": "FAILED", "oprl": "SKIPPED"}


def test_workers_running_other_code_than_the_driver_run_nothing_and_a_rerun_picks_the_children_up(
    tmp_path, store, monkeypatch
):
    """An edited checkout under a running sweep once failed its later children mid-import (a module read
    after the edit met a config built by the old code). Each payload now carries the driver's code
    fingerprint; here the driver's is planted (as if the checkout had changed since it started), the real
    spawned workers refuse, no run is made, and a rerun under matching code trains them."""
    import oprl_cli.sweep as sweep

    children = children_of(tmp_path, ["main"], seeds=(0,))[:1]
    monkeypatch.setattr(sweep, "source_fingerprint", lambda: "0" * 16)
    first = run_sweep("baselines", "delivery", "tiny", children, Tracker(store), LocalBackend(1), "test")
    assert [r.status for r in first.results] == ["FAILED"]
    assert "is not the sweep driver's (0000000000000000)" in first.results[0].error
    assert "checkout changed after the sweep started" in first.results[0].error
    assert child_runs(store)[1] == {}  # no half-made child run
    monkeypatch.undo()
    again = run_sweep("baselines", "delivery", "tiny", children, Tracker(store), LocalBackend(1), "test")
    assert [r.status for r in again.results] == ["FINISHED"]


def test_a_worker_loads_all_the_code_a_child_can_need_up_front_and_no_front_end():
    probe = (
        "import sys; from oprl_cli.backends.child import source_fingerprint, worker_code; fp = worker_code(); "
        "need = ['oprl_cli.balance.oprl', 'oprl_cli.balance.weight_net', 'oprl_cli.recording', 'envs.doom.env']; "
        "print(all(m in sys.modules for m in need), 'oprl_cli.cli' in sys.modules, fp == source_fingerprint())"
    )
    result = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert result.returncode == 0, result.stderr
    assert result.stdout.split() == ["True", "False", "True"]


def test_the_papers_doom_grid_expands_to_14_settings_and_3_controls_times_3_seeds():
    children = expand("doom", "quick", experiments=EXPERIMENTS)
    assert len(children) == 51
    settings = {c.setting for _, c in children}
    assert {"gamma0.9", "gamma0.95", "gamma0.99", "w0.6-0.2-0.2", "w0.4-0.2-0.4", "M500-K150"} <= settings
    # not in the paper: the late-start control and the L-BFGS fit (issue 35), the reward-scale control
    assert {"gamma0.95-start60000", "M500-K150-lbfgs", "w3-1-1"} <= settings and len(settings) == 17
    assert {f"eq11-delta{d}" for d in (5, 8, 10, 12, 20)} <= settings
    assert {f"eq12-M{m}-delta10" for m in (1, 3, 5)} <= settings
    assert all(c.learner == "a2c" and c.env_workers == 2 for _, c in children)


def test_children_are_placed_by_the_cores_they_keep_busy():
    """A Doom child keeps 2 cores busy (2 env workers, 2 torch threads), a delivery child 1; a sweep starts a
    child only while the cores left hold it, or when nothing runs (one bigger than the machine runs alone)."""
    assert resolve("doom", "quick", {}, EXPERIMENTS).cores == 2
    assert resolve("delivery", "quick", {}, EXPERIMENTS).cores == 1
    backend = LocalBackend(4)
    backend.cores = 2

    def slot(cores):
        return SimpleNamespace(payload=None if cores is None else {"cores": cores})

    assert backend._fits([], {"cores": 2}) and backend._fits([], {"cores": 5})
    assert not backend._fits([slot(2)], {"cores": 1})
    assert backend._fits([slot(1), slot(None)], {"cores": 1})
    assert not backend._fits([slot(1), slot(1)], {"cores": 1})
