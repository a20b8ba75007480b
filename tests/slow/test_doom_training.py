"""Doom training end to end (the slow tier): the modified "defend the line" on real ViZDoom, A2C with
OP-RL and main-only through the one trainer loop, as a sweep of two children in sweep worker processes that
each start their own env workers, then `oprl eval --record` and `oprl table --env doom` on those runs; and
one child's run the same, bit for bit, wherever the sweep places it. A Doom run resumed after SIGINT is in
test_faults.py, its env workers killed in test_env_workers.py; the scenario's rules are in tests/test_doom.py."""

import os
import re
import tomllib

import numpy as np
import pandas as pd
import pytest
import tomli_w
from conftest import EXPERIMENTS, flat, oprl
from mlflow.tracking import MlflowClient

from oprl_cli.backends.child import usable_cores
from oprl_cli.config import parse_set

DOOM_SETS = [
    "total_steps=1200",
    "n_envs=4",
    "env_workers=2",
    "a2c.n_steps=5",
    "eval_episodes=1",
    "log_interval=200",
    "doom.scenario.episode_steps=150",
    "scheme.oprl.capacity=4",
    "scheme.oprl.retain=2",
    "scheme.oprl.weight_updates=5",
]


def test_a_doom_sweep_trains_a2c_with_oprl_and_main_only_then_records_and_tabulates(store, tmp_path):
    # DOOM_SETS as a budget of the real grids, so that the table finds the runs as the grids' seed 0
    experiments = tmp_path / "experiments.toml"
    data = tomllib.loads(EXPERIMENTS.read_text())
    data["doom"]["seeds"] = [0]
    data["doom"]["budgets"]["tiny"] = dict(parse_set(item) for item in DOOM_SETS)
    experiments.write_text(tomli_w.dumps(data))
    common = ["--budget", "tiny", "--tracking-uri", store, "--experiments", str(experiments)]
    sweep = oprl("compare", "baselines", "--env", "doom", "--only", "main:gamma0.95", "--only", "oprl",
                 "--workers", "2", *common)  # fmt: skip
    assert sweep.returncode == 0, sweep.output
    assert "2 finished (0 of them resumed), 0 skipped" in flat(sweep.stdout)

    client = MlflowClient(store)
    exp = client.get_experiment_by_name("oprl-doom")
    runs = {r.info.run_name: r for r in client.search_runs([exp.experiment_id]) if "config_hash" in r.data.tags}
    assert sorted(runs) == ["doom__main__gamma0.95__s0", "doom__oprl__M4-K2__s0"]
    # sweep worker processes, not this one: placed by the cores they keep busy (2 each), the two children
    # ran side by side where the machine holds both, else one after the other in one worker; each child's
    # own env worker processes were alive at every log of its loop
    pids = {r.data.tags["pid"] for r in runs.values()}
    assert str(os.getpid()) not in pids
    assert len(pids) == (2 if usable_cores() >= 4 else 1), pids
    for run in runs.values():
        assert run.info.status == "FINISHED" and run.data.params["learner"] == "a2c"
        assert run.data.params["env_workers"] == "2" and run.data.params["n_envs"] == "4"
        alive = [m.value for m in client.get_metric_history(run.info.run_id, "perf/env_workers")]
        assert alive and set(alive) == {2.0}, (run.info.run_name, alive)
        metrics = run.data.metrics
        assert {"train/policy_loss", "train/value_loss", "rollout/kills", "eval/kills", "perf/sps"} <= set(metrics)
        shares = [v for k, v in metrics.items() if k.startswith("perf/share_")]
        assert shares and sum(shares) == pytest.approx(1.0, abs=1e-3)  # the loop's time, phase by phase
        steps = [m.step for m in client.get_metric_history(run.info.run_id, "train/policy_loss")]
        assert steps == sorted(set(steps)) and steps[-1] <= 1200  # step = env steps, each logged once
    oprl_run = runs["doom__oprl__M4-K2__s0"]
    assert oprl_run.data.params["scheme.oprl.capacity"] == "4" and "balancer/pair_accuracy" in oprl_run.data.metrics
    artifacts = {a.path for a in client.list_artifacts(oprl_run.info.run_id)}
    assert {"policy.pt", "weight_net.pt", "eval_trace.csv", "config.toml"} <= artifacts
    trace = pd.read_csv(client.download_artifacts(oprl_run.info.run_id, "eval_trace.csv", str(tmp_path)))
    assert {"health", "ammo", "w_kills", "w_clips", "w_medkits"} <= set(trace.columns)
    w = trace[["w_kills", "w_clips", "w_medkits"]].to_numpy()
    assert np.allclose(w.sum(axis=1), 1.0, atol=1e-5)  # softmax weights (eq. (4))

    recorded = oprl("eval", oprl_run.info.run_id, "--record", "--tracking-uri", store)
    assert recorded.returncode == 0, recorded.output
    local = client.download_artifacts(oprl_run.info.run_id, "eval/episode.gif", str(tmp_path))
    from PIL import Image

    gif = Image.open(local)
    assert gif.n_frames >= 2 and gif.size[0] == 480  # 160 px frames enlarged 3x, counters above

    out = tmp_path / "results"
    table = oprl("table", "--env", "doom", "--out", str(out), *common)
    assert table.returncode == 0, table.output
    table3 = (out / "doom" / "table3.md").read_text()
    assert "scripted reference agent" in table3 and "84" in table3  # the paper's OP-RL kills, beside ours
    assert all((out / "doom" / name).exists() for name in ("fig8a.png", "fig8b.png", "fig10.png", "README.md"))
    # OP-RL's weights per run, and its balancer diagnostics over training (issue 16, item 1)
    weights = (out / "doom" / "weights.md").read_text()
    row = re.search(r"\| M4-K2\s+\|\s+0 \|\s+(\d+) \|", weights)
    assert row and "corr(health, w_kills)" in weights, weights
    assert "fits within 2% of eq. (9)'s optimum" in weights and "last fit above it" in weights  # issue 35
    assert (out / "doom" / "balancer.png").exists()


def test_a_doom_child_gives_the_same_run_alone_and_in_a_1_or_2_worker_sweep(tmp_path):
    """Placement by cost (issue 36): a Doom child keeps its configured 2 torch threads wherever a sweep
    places it (a sweep used to cap them at its share of the cores, 1 in a 2-worker sweep on 2 cores, and
    the same seed gave another run), so main-only at seed 0 is the same run, bit for bit, alone, in a
    1-worker sweep and in a 2-worker sweep."""
    experiments = tmp_path / "experiments.toml"
    data = tomllib.loads(EXPERIMENTS.read_text())
    data["doom"]["budgets"]["tiny"] = dict(parse_set(item) for item in DOOM_SETS)
    experiments.write_text(tomli_w.dumps(data))
    stores = {name: f"sqlite:///{tmp_path / name}.db" for name in ("alone", "one", "two")}
    common = ["--env", "doom", "--budget", "tiny", "--experiments", str(experiments)]
    ran = [oprl("train", *common, "--scheme", "main", "--tracking-uri", stores["alone"])]
    for name, workers, seeds in (("one", "1", "1"), ("two", "2", "2")):
        sweep = ["compare", "baselines", *common, "--only", "main:gamma0.95", "--seeds", seeds]
        ran.append(oprl(*sweep, "--workers", workers, "--tracking-uri", stores[name]))
    assert all(result.returncode == 0 for result in ran), [r.output for r in ran]
    runs = {}
    for name, store in stores.items():
        client = MlflowClient(store)
        found = client.search_runs([client.get_experiment_by_name("oprl-doom").experiment_id])
        (run,) = [r for r in found if r.data.tags.get("seed") == "0" and "config_hash" in r.data.tags]
        histories = {
            key: [(m.step, m.value) for m in client.get_metric_history(run.info.run_id, key)]
            for key in ("train/policy_loss", "train/value_loss", "train/entropy")
        }
        runs[name] = (run.data.tags["config_hash"], run.data.params["torch_threads"], histories)
    assert runs["alone"][0] == runs["one"][0] == runs["two"][0]  # the same config
    assert runs["alone"][2]["train/policy_loss"]  # something was compared
    assert runs["alone"][2] == runs["one"][2] == runs["two"][2]
    assert runs["alone"][1] == runs["one"][1] == runs["two"][1] == "2"  # its threads, wherever it ran
