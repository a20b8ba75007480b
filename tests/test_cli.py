"""The CLI end to end on tiny budgets, asserting what the MLflow store holds afterwards."""

import os
import re
import subprocess
import sys
from pathlib import Path

import pandas as pd
import pytest
from conftest import EXPERIMENTS, TINY_GAME, free_port, one_line_error, oprl
from mlflow.tracking import MlflowClient

ANSI = re.compile(r"\x1b\[[0-9;]*m")
TINY_SETS = [f"{k}={v}".replace(" ", "") for k, v in TINY_GAME.items()] + [
    "total_steps=2500",
    "dqn.learning_starts=200",
    "log_interval=500",
    "scheme.oprl.capacity=20",
    "scheme.oprl.retain=10",
    "scheme.oprl.weight_updates=20",
]


def train_args(store, *extra):
    args = ["train", "--tracking-uri", store, "--experiments", str(EXPERIMENTS), *extra]
    for item in TINY_SETS:
        args += ["--set", item]
    return args


def runs(store):
    client = MlflowClient(store)
    exp = client.get_experiment_by_name("oprl-delivery")
    return client, ([] if exp is None else client.search_runs([exp.experiment_id]))


def test_help_lists_commands():
    result = oprl("--help")
    text = ANSI.sub("", result.stdout)
    assert result.returncode == 0 and "train" in text and "eval" in text


@pytest.mark.parametrize(
    ("command", "shown"),
    [
        (
            ["train"],
            ["<main|fixed|dynamic|oprl>", "<eq10|eq11|eq12>", "[default: main]", "[default: quick]", "Examples:"],
        ),
        (["compare"], ["<baselines|ablation>", "<local|ray>", "[default: 64]", "[default: delivery]", "Examples:"]),
        (["table"], ["<markdown|csv|latex>", "[default: markdown]", "--archive", "Examples:"]),
        (["export"], ["[default: quick]", "Example:"]),
    ],
)
def test_help_lists_choices_defaults_and_an_example(command, shown):
    result = oprl(*command, "--help", env={"COLUMNS": "200"})
    text = " ".join(ANSI.sub("", result.stdout).replace("│", " ").split())
    assert result.returncode == 0
    for needle in shown:
        assert needle in text, (needle, text)


def test_train_oprl_records_everything_in_mlflow(store):
    result = oprl(*train_args(store, "--scheme", "oprl", "--seed", "1"))
    assert result.returncode == 0, result.output
    assert f"mlflow ui --backend-store-uri {store}" in result.stdout
    client = MlflowClient(store)
    exp = client.get_experiment_by_name("oprl-delivery")
    link = f"http://127.0.0.1:5000/#/experiments/{exp.experiment_id}/runs?workflowType=machine_learning"
    assert link in " ".join(result.stdout.split())  # the runs view, not MLflow 3's GenAI pages
    assert exp.tags["mlflow.experimentKind"] == "custom_model_development"
    assert (
        "charging & delivery" in exp.tags["mlflow.note.content"]
        and "oprl table --env delivery" in exp.tags["mlflow.note.content"]
    )
    # not a terminal: plain progress lines (at most one per tenth of the budget), the last at 100%
    lines = [line for line in result.stdout.splitlines() if line.startswith("delivery__oprl__M20-K10__s1: ")]
    assert 1 <= len(lines) <= 10 and "2,500/2,500 env steps (100%)" in lines[-1], result.stdout
    assert all("env steps/s" in line and "deliveries" in line for line in lines)
    client, found = runs(store)
    assert len(found) == 1
    run = found[0]
    assert run.info.status == "FINISHED"
    assert run.info.run_name == "delivery__oprl__M20-K10__s1"
    tags = run.data.tags
    assert tags["env"] == "delivery" and tags["scheme"] == "oprl" and tags["seed"] == "1"
    assert tags["setting"] == "M20-K10" and len(tags["config_hash"]) == 16 and "git_commit" in tags
    params = run.data.params
    assert params["scheme.oprl.capacity"] == "20" and params["gamma"] == "0.95" and params["total_steps"] == "2500"
    metrics = run.data.metrics
    for key in (
        "rollout/deliveries",
        "rollout/charges",
        "rollout/ep_len",
        "rollout/balanced_return",
        "train/loss",
        "rollout/epsilon",
        "perf/sps",
        "balancer/loss",
        "balancer/pair_accuracy",
        "eval/deliveries",
        "eval/charges",
    ):
        assert key in metrics, key
    history = client.get_metric_history(run.info.run_id, "rollout/deliveries")
    steps = [m.step for m in history]
    assert len(history) > 10 and steps == sorted(steps) and steps[-1] <= 2500  # step = env steps
    assert len(client.get_metric_history(run.info.run_id, "balancer/pair_accuracy")) >= 2
    artifacts = {a.path for a in client.list_artifacts(run.info.run_id)}
    assert {"config.toml", "command.txt", "policy.pt", "weight_net.pt", "eval_trace.csv"} <= artifacts
    local = Path(client.download_artifacts(run.info.run_id, "eval_trace.csv"))
    trace = pd.read_csv(local)
    for col in ("tick", "cell", "battery", "action", "deliveries", "charges", "w_deliveries", "w_charges"):
        assert col in trace.columns
    assert (trace["w_deliveries"] + trace["w_charges"]).round(5).eq(1).all()
    assert trace["r_deliveries"].sum() == metrics["eval/deliveries"]


def test_eval_reloads_the_policy_and_logs_to_the_same_run(store):
    assert oprl(*train_args(store, "--scheme", "dynamic", "--delta", "5")).returncode == 0
    client, (run,) = runs(store)
    result = oprl("eval", run.info.run_id, "--episodes", "2", "--tracking-uri", store)
    assert result.returncode == 0, result.output
    history = client.get_metric_history(run.info.run_id, "eval/deliveries")
    assert len(history) == 2 and history[0].value == history[1].value  # deterministic game, same policy
    assert "eval/trace_2ep.csv" in {a.path for a in client.list_artifacts(run.info.run_id, "eval")}


# Each error text is asserted once, at the lowest level that makes it (test_config.py: settings,
# test_sweep.py: grids and experiments files, test_doom.py: the scenario). Here: the texts only the command
# line makes (Typer's choices, option parsing, the commands' own checks), and the mapping of a library
# error to one line once per kind (ConfigError from settings, from the env's own check, from an --only).
@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["--env", "mars"], "unknown env 'mars'; allowed: delivery"),
        (
            ["--scheme", "magic"],
            "Invalid value for '--scheme': 'magic' is not one of 'main', 'fixed', 'dynamic', 'oprl'",
        ),
        (["--scheme", "fixed", "--weights", "0.2,abc"], "--weights '0.2,abc': expected comma-separated numbers"),
        (["--set", "total_steps=0"], "total_steps: must be >= 1, got 0"),
        (["--gamma", "abc"], "Invalid value for '--gamma'"),
        (["--env", "doom", "--scheme", "dynamic", "--rule", "eq10"], "eq10 reads the feature(s) battery"),
        (["--env", "doom", "--scheme", "dynamic", "--rule", "eq13"], "'eq13' is not one of 'eq10', 'eq11', 'eq12'"),
        (
            ["--scheme", "dynamic", "--rule", "eq10", "--delta", "1e400"],
            "scheme.delta: must be a finite number, got inf",
        ),
    ],
)
def test_bad_input_exits_2_with_one_line_and_creates_no_run(tmp_path, fresh_store, args, needle):
    line = one_line_error(oprl("train", "--tracking-uri", fresh_store, *args))
    assert needle in line, line
    assert not (tmp_path / "mlruns").exists()  # no store, so no run


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["compare", "everything"], "'everything' is not one of 'baselines', 'ablation'"),
        (["compare", "baselines", "--backend", "slurm"], "'slurm' is not one of 'local', 'ray'"),
        (["compare", "baselines", "--workers", "0"], "--workers 0: must be >= 1"),
        (
            ["compare", "baselines", "--only", "main:gamma0.5"],
            "--only 'main:gamma0.5': grid 'main' has no setting 'gamma0.5'; allowed: gamma0.9, gamma0.95, gamma0.99",
        ),
        (["compare", "baselines", "--seeds", "0"], "--seeds 0: must be >= 1"),
        (["compare", "baselines", "--export", "runs.json"], "--export runs.json: an archive's name ends in .json.gz"),
        (["table", "--env", "mars"], "unknown env 'mars' for tables"),
        (["table", "--format", "docx"], "'docx' is not one of 'markdown', 'csv', 'latex'"),
        (["table", "--env", "doom", "--oprl", "oprl-lbfgs"], "--oprl 'oprl-lbfgs': for --env delivery only"),
    ],
)
def test_sweep_and_table_bad_input_is_one_line(tmp_path, fresh_store, args, needle):
    assert needle in one_line_error(oprl(*args, "--tracking-uri", fresh_store))
    assert not (tmp_path / "mlruns").exists()


def test_the_console_script_says_what_the_in_process_cli_says():
    """The tests run the CLI in this process (conftest.oprl); the installed `oprl` script is the same entry
    point: for a usage error, a refused setting and help, the same exit code and the same output."""
    script = str(Path(sys.executable).parent / "oprl")
    cases = (["train", "--scheme", "magic"], ["train", "--set", "total_steps=0", "--tracking-uri", "sqlite:////x/y"],
             ["compare", "--help"])  # fmt: skip
    for args in cases:
        proc = subprocess.run([script, *args], capture_output=True, text=True, timeout=120, env={
            **os.environ, "COLUMNS": "100"})  # fmt: skip
        here = oprl(*args, env={"COLUMNS": "100"})
        assert (proc.returncode, proc.stderr, proc.stdout) == (here.returncode, here.stderr, here.stdout), args
    assert proc.returncode == 0 and "Examples:" in proc.stdout


def test_an_unreachable_tracking_server_is_one_line_from_the_health_check(tmp_path):
    """The line is check_server's (a refused GET /health), not MLflow's client giving up after its
    retries: that text is the evidence of the fast path."""
    dead = f"http://127.0.0.1:{free_port()}"
    for args in (["table"], ["runs"], ["train", "--set", "total_steps=100"], ["eval", "abc"]):
        out = ["--out", str(tmp_path)] if args == ["table"] else []
        line = one_line_error(oprl(*args, *out, "--tracking-uri", dead))
        assert line == (
            f"error: tracking server {dead} is unreachable ([Errno 111] Connection refused); "
            "start it or fix --tracking-uri"
        ), args
    assert not list(tmp_path.iterdir())


def test_ray_refuses_a_local_store_for_a_remote_cluster(fresh_store):
    pytest.importorskip("ray", reason="Ray is not installed (the ray extra: pip install -e '.[ray]')")
    line = one_line_error(
        oprl("compare", "baselines", "--backend", "ray", "--ray-address", "203.0.113.7:6379", "--tracking-uri",
             fresh_store)
    )  # fmt: skip
    assert "is on this machine's disk, which Ray workers on other machines cannot write" in line
    assert "--tracking-uri http://HOST:5000" in line


def test_eval_of_an_unknown_run_id_is_one_line(store):
    line = one_line_error(oprl("eval", "0123456789abcdef", "--tracking-uri", store))
    assert line.startswith("error: unknown run id '0123456789abcdef'")


def test_runs_lists_finished_runs_from_the_store(store, tmp_path):
    for seed in ("0", "1"):
        assert oprl(*train_args(store, "--seed", seed)).returncode == 0
    out = tmp_path / "runs.md"
    result = oprl("runs", "--tracking-uri", store, "--out", str(out))
    assert result.returncode == 0, result.output
    text = out.read_text()
    assert "delivery__main__gamma0.95__s0" in text and "delivery__main__gamma0.95__s1" in text
    client, found = runs(store)
    evals = sorted(r.data.metrics["eval/deliveries"] for r in found)
    # the per-setting row aggregates the two seeds' greedy deliveries
    row = re.search(r"\| main\s+\| gamma0\.95\s+\|\s+2 \|\s+([\d.]+) \|", text)
    assert row and float(row.group(1)) == pytest.approx(sum(evals) / 2)
    empty = oprl("runs", "--budget", "paper", "--tracking-uri", store)
    assert empty.returncode == 1


def test_record_refuses_an_env_without_frames(store):
    assert oprl(*train_args(store, "--set", "total_steps=300")).returncode == 0
    _, (run,) = runs(store)
    assert "cannot render frames" in one_line_error(oprl("eval", run.info.run_id, "--record", "--tracking-uri", store))
